"""Shared pieces of the click layer: error mapping, option helpers."""
from __future__ import annotations

import functools
import sys
from typing import NoReturn

import click

from mocap7.errors import EXIT_INTERRUPTED, Mocap7Error


class Ctx:
    quiet: bool = False
    verbose: bool = False
    config: dict = {}


STATE = Ctx()


def say(msg: str) -> None:
    """A message for the user on stderr (suppressed by --quiet)."""
    if not STATE.quiet:
        click.echo(msg, err=True)


def fail(msg: str, code: int) -> NoReturn:
    click.echo(f"mocap7: error: {msg}", err=True)
    sys.exit(code)


def domain_errors(fn):
    """Turn library errors into one line on stderr and a documented exit code."""
    @functools.wraps(fn)
    def wrapper(*a, **kw):
        try:
            return fn(*a, **kw)
        except Mocap7Error as e:
            fail(str(e), e.exit_code)
        except KeyboardInterrupt:
            fail("interrupted", EXIT_INTERRUPTED)
        except BrokenPipeError:
            sys.exit(1)
        except MemoryError:
            fail("out of memory", 1)
    return wrapper
