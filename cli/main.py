"""`mocap7` command group. Each command lives in its own module of cli/ and
is registered here."""
from __future__ import annotations

import sys

import click

from mocap7 import __version__

from .common import STATE


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, "--version", prog_name="mocap7")
@click.option("-q", "--quiet", is_flag=True, help="No messages or progress on stderr.")
@click.option("-v", "--verbose", is_flag=True, help="More detail on stderr.")
@click.option("--config", "config_file", default=None, metavar="FILE",
              help="Defaults from this mocap7.toml (default: ./mocap7.toml if present; 'none' = no file).")
@click.pass_context
def cli(ctx: click.Context, quiet: bool, verbose: bool, config_file: str | None) -> None:
    """Seven 6-DoF magnetic trackers to full-body character animation.

    \b
    mocap7 record --port /dev/ttyUSB0 -o take01.m7
    mocap7 info take01.m7
    mocap7 solve take01.m7 -o take01.bvh
    """
    STATE.quiet = quiet
    STATE.verbose = verbose
    from mocap7 import config
    from mocap7.errors import Mocap7Error

    from .common import fail
    try:
        STATE.config = config.load(config.find(config_file))
    except Mocap7Error as e:
        fail(str(e), e.exit_code)
    ctx.default_map = {**config.command_defaults(STATE.config), **(ctx.default_map or {})}


def _register() -> None:
    import importlib
    for mod in ("record", "live", "importcmd", "info", "emulate", "simulate", "evaluate",
                "solve", "character", "preview", "check"):
        try:
            m = importlib.import_module(f"mocap7.cli.{mod}")
        except ModuleNotFoundError as e:
            if e.name == f"mocap7.cli.{mod}":
                continue
            raise
        for c in getattr(m, "COMMANDS", []):
            cli.add_command(c)


_register()


def main() -> None:
    try:
        cli.main(prog_name="mocap7", standalone_mode=True)
    except KeyboardInterrupt:
        click.echo("mocap7: error: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
