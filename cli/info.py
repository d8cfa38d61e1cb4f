"""`mocap7 info TAKE.m7 [--json]`: what is in a log and how good it is."""
from __future__ import annotations

import json

import click

from .common import domain_errors, hold_options, say


@click.command("info")
@click.argument("take", metavar="TAKE.m7")
@click.option("--json", "as_json", is_flag=True,
              help="One JSON object on stdout (frames, rate_hz, birds, duration_s, missing_records, "
                   "resyncs, markers, valid_fraction, dropouts, suspected_spikes, hemisphere_flips, "
                   "bytes_discarded, gaps, ...).")
@click.option("--setup", "setup", is_flag=True,
              help="The setup check before a session: the site found for each bird, where each sensor "
                   "sits, the calibration's distance from the transmitter and the take's range, dead, "
                   "frozen or loose sensors, and what to fix (exit 6 when something needs fixing).")
@click.option("--character", "character", default=None, metavar="CHAR",
              help="--setup: the character the take will be solved on (default: the embedded one).")
@hold_options("--setup: ")
@click.option("--plot", "plot", default=None, metavar="OUT.png",
              help="Also draw per-sensor position traces and a validity strip (.png, .svg, .pdf).")
@domain_errors
def info_cmd(take: str, as_json: bool, setup: bool, character: str | None, calibration: str,
             calibration_pose: str | None, sites: str | None, plot: str | None) -> None:
    """Duration, measured rate, birds and sites, per-bird data quality (valid
    fraction, dropouts, suspected spikes, hemisphere flips), resyncs, bytes
    discarded, gaps and markers of a log ('-' = stdin).

    \b
    mocap7 info take01.m7
    mocap7 info take01.m7 --json | jq .missing_records
    mocap7 info take01.m7 --plot take01.png
    mocap7 info check.m7 --setup            # after strapping the actor, before the session
    """
    if setup:
        _setup_check(take, as_json, character, calibration, calibration_pose, sites)
        return
    if character or sites or calibration_pose or calibration != "auto":
        raise click.UsageError("--character, --calibration, --calibration-pose and --sites go with --setup")
    from mocap7.take import info, m7log
    if plot:
        from mocap7 import fileio
        from mocap7.export import plots
        plots.plot_format(plot)
        fileio.check_output_path(plot)

    if plot:
        s = m7log.read_streams(take)
        d = info.take_stats(s)
    else:
        d = info.log_stats(take)          # bounded memory for long takes
    if d["torn_tail_bytes"]:
        say(f"mocap7: warning: {take}: torn tail ({d['torn_tail_bytes']} bytes after the last "
            f"complete chunk ignored)")
    if as_json:
        click.echo(json.dumps(d, sort_keys=True))
    else:
        click.echo(info.format_stats(d))
    if plot:
        plots.plot_take(s, d, plot, title=take)


def _setup_check(take, as_json, character, calibration, calibration_pose, sites) -> None:
    import sys

    from mocap7.errors import EXIT_GATE
    from mocap7.jobs.setup_check import check_take, format_check
    from mocap7.solve.options import SolveOptions

    from .common import STATE
    cfg = STATE.config or {}
    ch = None
    character = character or cfg.get("character")
    if character:
        from mocap7.character.load import load_character
        ch = load_character(character)
    opts = SolveOptions(calibration=calibration, sites=sites,
                        calibration_pose=calibration_pose or cfg.get("calibration_pose") or "auto")
    d = check_take(take, ch, opts)
    if as_json:
        click.echo(json.dumps(d, sort_keys=True))
    else:
        click.echo(format_check(d))
    if not d["ok"]:
        sys.exit(EXIT_GATE)


COMMANDS = [info_cmd]
