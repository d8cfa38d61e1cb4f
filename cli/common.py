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


def hold_options(prefix: str = ""):
    """The options that say how a take was set up: --calibration, --calibration-pose, --sites
    (their help prefixed, e.g. "--setup: " where they go with another option)."""
    def h(text):
        return prefix + text[0].lower() + text[1:] if prefix else text

    opts = [
        click.option("--calibration", default="auto", show_default=True, metavar="auto|marker|START-END",
                     help=h("The calibration hold: auto-detected (a T-pose or an N-pose), the record marker, "
                            "or seconds (e.g. 0-2).")),
        click.option("--calibration-pose", "calibration_pose",
                     type=click.Choice(["auto", "T", "N"], case_sensitive=False), default=None,
                     help=h("The pose held for calibration: T (arms out), N (arms down) [default: auto, read off "
                            "the hold].")),
        click.option("--sites", "sites", default=None, metavar="SITE,SITE,...",
                     help=h("The site of each bird in bird order, when the take cannot tell (default: read off "
                            "the take).")),
    ]

    def apply(fn):
        for o in reversed(opts):
            fn = o(fn)
        return fn
    return apply
