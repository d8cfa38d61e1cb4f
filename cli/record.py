"""`mocap7 record --port PORT -o TAKE.m7`: capture a flock into a crash-safe log."""
from __future__ import annotations

import sys

import click

from .common import STATE, domain_errors

# The options `record` and `live` share: the port, the flock, the take (record_options).
_OPTIONS = [
    click.option("--port", required=True, metavar="PORT",
                 help="Serial device of the flock's master bird, e.g. /dev/ttyUSB0."),
    click.option("-o", "--output", "out", required=True, metavar="TAKE.m7", help="Log to write ('-' = stdout)."),
    click.option("--baud", type=click.Choice(["2400", "4800", "9600", "19200", "38400", "57600", "115200"]),
                 default="115200", show_default=True, help="Line rate (set on the unit's DIP switches)."),
    click.option("--birds", type=click.IntRange(1, 14), default=7, show_default=True, help="Birds in the flock."),
    click.option("--map", "site_map", default="hip,chest,head,left_hand,right_hand,left_foot,right_foot",
                 show_default=True, metavar="SITES", help="Body site of each bird, in address order."),
    click.option("--rate", type=click.FloatRange(min=1.0, max=255.0), default=None, metavar="HZ",
                 help="Set the measurement rate (default: the unit's own; recorded in the header)."),
    click.option("--full-scale", type=click.Choice(["36", "72", "144"]), default="144", show_default=True,
                 help="Position full scale in inches (144: extended-range transmitter)."),
    click.option("--hemisphere", type=click.Choice(["forward", "aft", "upper", "lower", "left", "right"]),
                 default="forward", show_default=True, help="Hemisphere of operation."),
    click.option("--duration", type=click.FloatRange(min=0.0, min_open=True), default=None, metavar="S",
                 help="Stop after S seconds (default: until Ctrl-C / SIGTERM)."),
    click.option("--calibrate-countdown", type=click.FloatRange(min=0.0), default=None, metavar="S",
                 help="Count down S seconds on stderr, then mark 'calibration pose now'."),
    click.option("--meta", multiple=True, metavar="KEY=VALUE", help="Take metadata (repeatable)."),
    click.option("--no-reset", is_flag=True, help="Do not pulse RTS to reset the flock first."),
    click.option("--force", is_flag=True, help="Overwrite an existing output."),
]


def record_options(fn):
    """Add the options `record` and `live` share (see record_settings)."""
    for opt in reversed(_OPTIONS):
        fn = opt(fn)
    return fn


def record_settings(port, out, baud, birds, site_map, rate, full_scale, hemisphere, duration, calibrate_countdown,
                    meta, no_reset, force):
    """The shared options' values -> a RecordSettings."""
    from mocap7.device.recorder import RecordSettings
    from mocap7.take import importer

    sites = importer.parse_map(site_map, birds)
    return RecordSettings(port=port, out=out, baud=int(baud), birds=birds, sites=sites, rate_hz=rate,
                          full_scale_in=float(full_scale), hemisphere=hemisphere, duration=duration,
                          meta=importer.parse_meta(meta), force=force,
                          calibrate_countdown=calibrate_countdown, reset=not no_reset)


def keyboard():
    """stdin for Enter marks (None when closed)."""
    return sys.stdin if (sys.stdin is not None and not sys.stdin.closed) else None


@click.command("record")
@record_options
@domain_errors
def record_cmd(**kw):
    """Configure the flock (group mode, POSITION/QUATERNION), stream and
    write every raw byte with host timestamps into one log.

    A live status line goes to stderr. Press Enter to mark the calibration
    pose. Ctrl-C or SIGTERM stop cleanly with a summary. If the port vanishes
    or goes silent for 2 s, a gap is marked and the port is reopened until it
    comes back (or --duration ends); the take continues in the same file.

    \b
    mocap7 record --port /dev/ttyUSB0 -o take01.m7 --calibrate-countdown 5
    mocap7 record --port /dev/ttyUSB0 -o - --duration 60 | mocap7 info -
    """
    from mocap7.device.recorder import Recorder
    from mocap7.errors import UsageError

    if kw["out"] == "-" and sys.stdout.isatty():
        raise UsageError("refusing to write a binary log to a terminal (redirect stdout or use -o FILE)")
    cfg = record_settings(**kw)
    Recorder(cfg, status=None if STATE.quiet else sys.stderr, stdin=keyboard()).record()


COMMANDS = [record_cmd]
