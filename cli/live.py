"""`mocap7 live --port PORT -o TAKE.m7`: record and solve at once, streaming the character."""
from __future__ import annotations

import sys

import click

from .common import STATE, domain_errors
from .record import keyboard, record_options, record_settings


@click.command("live")
@record_options
@click.option("--character", "character", default=None, metavar="CHAR",
              help="Character: a .bvh, .json, .glb/.gltf, or 'default' (the embedded 1.75 m human).")
@click.option("--vmc", default=None, metavar="HOST:PORT",
              help="Send the VMC protocol (OSC over UDP) to this receiver, e.g. 127.0.0.1:39539.")
@click.option("--bvh", default=None, metavar="-|tcp://HOST:PORT",
              help="Stream BVH: the hierarchy, then a line per frame, to stdout (-) or to TCP clients.")
@click.option("--calibration-pose", "pose", type=click.Choice(["auto", "T", "N"], case_sensitive=False),
              default=None, help="The pose the actor holds to calibrate [default: mocap7.toml's "
              "calibration_pose, else auto].")
@click.option("--report", default=None, metavar="REPORT.json",
              help="Write the recording's and the live solve's summary (counters, latencies).")
@domain_errors
def live_cmd(character, vmc, bvh, pose, report, **kw):
    """Record the flock exactly as `record` does (the same log, markers,
    reconnects) and solve the take as it comes: the character goes out
    live over the VMC protocol and/or as a BVH stream.

    Start in the calibration pose: the status line says "stand still in a
    T-pose" until the hold is found (or press Enter in the pose); Enter
    later recalibrates on a new hold. The solve never holds the recording
    up: if it falls behind it drops frames of the stream, never of the take.

    \b
    mocap7 live --port /dev/ttyUSB0 -o take01.m7 --vmc 127.0.0.1:39539
    mocap7 live --port /tmp/flock -o t.m7 --bvh - | tee live.bvh
    mocap7 live --port /tmp/flock -o t.m7 --bvh tcp://127.0.0.1:7001 --character hero.glb
    """
    from mocap7.character.load import load_character
    from mocap7.errors import UsageError
    from mocap7.jobs.live import LiveSettings, run_live

    if kw["out"] == "-" and sys.stdout.isatty():
        raise UsageError("refusing to write a binary log to a terminal (redirect stdout or use -o FILE)")
    if not vmc and not bvh:
        raise UsageError("nothing to stream: give --vmc HOST:PORT and/or --bvh -|tcp://HOST:PORT "
                         "(`mocap7 record` records without solving)")
    cfg = record_settings(**kw)
    ch = load_character(character or (STATE.config or {}).get("character"))
    pose = pose or (STATE.config or {}).get("calibration_pose") or "auto"
    ls = LiveSettings(record=cfg, vmc=vmc, bvh=bvh, pose=pose, report=report)
    run_live(ls, ch, status=None if STATE.quiet else sys.stderr, stdin=keyboard())


COMMANDS = [live_cmd]
