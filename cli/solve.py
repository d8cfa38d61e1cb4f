"""`mocap7 solve`: takes -> BVH or skinned glTF on a character (one take, or a batch)."""
from __future__ import annotations

import glob
import json
import os
import sys

import click

from .common import STATE, domain_errors, hold_options, say


def _parse_smooth(v: str | None):
    if v is None:
        return 6.0
    if v.lower() in ("off", "none", "0"):
        return None
    try:
        f = float(v)
    except ValueError:
        raise click.BadParameter(f"{v!r}: expected a cutoff in Hz or 'off'") from None
    if f <= 0:
        raise click.BadParameter(f"{v!r}: the cutoff must be > 0 Hz (or 'off')")
    return f


def _parse_maps(maps):
    out = {}
    for m in maps:
        if "=" not in m:
            raise click.BadParameter(f"{m!r}: expected role=JointName", param_hint="--map")
        k, v = m.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _expand(takes, from_list):
    paths = []
    if from_list:
        paths += [ln.strip() for ln in sys.stdin if ln.strip()]
    for t in takes:
        if t != "-" and any(c in t for c in "*?[") and not os.path.exists(t):
            hits = sorted(glob.glob(t))
            if not hits:
                raise click.BadParameter(f"{t!r} matches no file", param_hint="TAKE")
            paths += hits
        else:
            paths.append(t)
    return paths


_STAGES = {"read": 0, "clean": 10, "calibrate": 25, "ik": 30, "write": 85, "done": 100}


def _stage_bar():
    """A progress bar over the solve's stages on stderr (only on a terminal)."""
    bar = click.progressbar(length=100, label="solving", file=sys.stderr)
    state = {"pos": 0}

    def tick(stage, frac):
        base = _STAGES.get(stage, 0)
        span = 55 if stage == "ik" else 0
        pos = int(base + span * frac)
        if pos > state["pos"]:
            bar.update(pos - state["pos"])
            state["pos"] = pos
        if stage == "done":
            bar.render_finish()
    return tick


@click.command("solve")
@click.argument("takes", nargs=-1, metavar="TAKE.m7...")
@click.option("-o", "--output", "out", required=True,
              help="Output file (.bvh, .glb, .gltf; '-' = BVH on stdout), or a directory for many takes.")
@click.option("--character", "character", default=None, metavar="CHAR",
              help="Character: a .bvh, .json, .glb/.gltf, or 'default' (the embedded 1.75 m human).")
@click.option("--map", "maps", multiple=True, metavar="ROLE=JOINT", help="Map a role to a joint name (repeatable).")
@click.option("--map-file", type=click.Path(dir_okay=False), default=None, help="JSON file of role -> joint name.")
@hold_options()
@click.option("--from", "from_s", type=click.FloatRange(min=0), default=None, help="Cut: first second written.")
@click.option("--to", "to_s", type=click.FloatRange(min=0), default=None, help="Cut: last second written.")
@click.option("--fps", type=click.FloatRange(min=0, min_open=True), default=None, help="Resample the output to N frames/s.")
@click.option("--smooth", default=None, metavar="HZ|off", help="Zero-phase low-pass cutoff [default: 6 Hz].")
@click.option("--no-foot-lock", is_flag=True, help="Do not pin planted feet.")
@click.option("--retarget", "retarget", type=click.Choice(["pose", "reach"]), default=None,
              help="Onto a character of other proportions: pose keeps the actor's joint angles, reach keeps "
                   "the hands where they touch the body or each other [default: pose, or mocap7.toml's].")
@click.option("--report", "report", default=None, metavar="REPORT.json", help="Write the solve report (JSON).")
@click.option("--json", "as_json", is_flag=True, help="One JSON summary object on stdout (not with -o -).")
@click.option("--format", "fmt", type=click.Choice(["bvh", "glb", "gltf"]), default=None,
              help="Output format for a directory of outputs (default: from the extension, or bvh).")
@click.option("--name", default=None, help="glTF animation name (default: the take's name).")
@click.option("--embed", is_flag=True, help="glTF: embed the buffer in the .gltf.")
@click.option("--replace-animations", is_flag=True, help="glTF character: drop its own animations.")
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=1, show_default=True, help="Parallel processes for many takes.")
@click.option("--from-list", is_flag=True, help="Read take paths from stdin, one per line.")
@click.option("--scheduler", default=None, metavar="ADDRESS", help="Send the takes to a Dask scheduler (mocap7[dask]).")
@click.option("--rate", "raw_rate", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Measurement rate of a raw .fob capture given instead of a log (Hz).")
@domain_errors
def solve_cmd(takes, out, character, maps, map_file, calibration, calibration_pose, sites, from_s, to_s, fps, smooth, no_foot_lock,
              retarget, report, as_json, fmt, name, embed, replace_animations, jobs, from_list, scheduler, raw_rate):
    """Filter, calibrate and solve takes into animation on a character.

    \b
    mocap7 solve take01.m7 -o take01.bvh
    mocap7 solve take01.m7 --character hero.glb -o take01.glb
    mocap7 record ... -o - | mocap7 solve - -o - > take.bvh
    mocap7 solve session/*.m7 -o out/ --jobs 2
    mocap7 solve capture.fob --rate 30 -o capture.bvh
    """
    from mocap7.jobs.solve_take import solve_take
    from mocap7.solve.options import SolveOptions

    cfg = STATE.config or {}
    character = character or cfg.get("character")
    fmt = fmt or cfg.get("format")
    retarget = retarget or cfg.get("retarget") or "pose"
    calibration_pose = calibration_pose or cfg.get("calibration_pose") or "auto"
    if sites is not None:
        from mocap7.solve.setup import parse_sites
        try:
            parse_sites(sites, None)
        except Exception as e:       # a DataError: the same one line as the solve would give
            raise click.BadParameter(str(e), param_hint="--sites") from None
    if fmt and out != "-" and not (os.path.isdir(out) or out.endswith(os.sep)) and len(takes) <= 1 and not from_list:
        ext = os.path.splitext(out)[1].lower().lstrip(".")
        if ext and ext != fmt:
            raise click.BadParameter(f"--format {fmt} but the output is {out}", param_hint="--format")
    smooth_hz = _parse_smooth(smooth)
    m = _parse_maps(maps)
    if from_s is not None and to_s is not None and to_s <= from_s:
        raise click.BadParameter("--to must be after --from", param_hint="--to")
    opts = dict(calibration=calibration, calibration_pose=calibration_pose, sites=sites, smooth_hz=smooth_hz, foot_lock=not no_foot_lock,
                from_s=from_s, to_s=to_s, fps=fps, retarget=retarget)
    paths = _expand(takes, from_list)
    if not paths:
        raise click.UsageError("no take given (TAKE.m7, '-' for stdin, or --from-list)")
    many = len(paths) > 1 or os.path.isdir(out) or out.endswith(os.sep) or from_list
    if not many:
        from mocap7.character.load import load_character
        ch = load_character(character, m or None, map_file)
        s = solve_take(paths[0], out, ch, SolveOptions(**opts), report_path=report, name=name,
                       embed=embed, replace_animations=replace_animations, fmt=fmt,
                       progress=_stage_bar() if (not STATE.quiet and sys.stderr.isatty()) else None,
                       raw_rate_hz=raw_rate)
        for n in s.get("notices", []):
            say(f"mocap7: note: {n}")
        for w in s["warnings"]:
            say(f"mocap7: warning: {w}")
        if as_json:
            click.echo(json.dumps(s, sort_keys=True, default=str))
        elif out != "-":
            say(f"{paths[0]}: {s['frames']} frames at {s['fps']:g} fps -> {out} "
                f"({s['report']['timings_s']['total']:.2f} s)")
        return
    # ---- batch
    from mocap7.jobs import batch
    if out == "-":
        raise click.BadParameter("many takes need an output directory, not '-'", param_hint="-o")
    if "-" in paths:
        raise click.BadParameter("'-' (stdin) is one take; use --from-list to read paths from stdin")
    os.makedirs(out, exist_ok=True) if not os.path.exists(out) else None
    if not os.path.isdir(out):
        raise click.BadParameter(f"{out} is not a directory", param_hint="-o")
    fmt = fmt or "bvh"
    plan = batch.plan(paths, out, fmt, character=character, maps=m, map_file=map_file, options=opts,
                      embed=embed, replace_animations=replace_animations, raw_rate_hz=raw_rate)
    if report:
        say("mocap7: warning: --report is per take; in a batch each take's report is written beside its output")
        for j in plan:
            j.report = os.path.splitext(j.output)[0] + ".report.json"
    show = not STATE.quiet and sys.stderr.isatty()
    bar = click.progressbar(length=len(plan), label="solving", file=sys.stderr) if show else None
    done = []

    def on_done(r):
        done.append(r)
        if bar is not None:
            bar.update(1)
        elif not STATE.quiet and not as_json:
            pass

    if bar is not None:
        with bar:
            results = batch.run_batch(plan, workers=jobs, scheduler=scheduler, on_done=on_done)
    else:
        results = batch.run_batch(plan, workers=jobs, scheduler=scheduler, on_done=on_done)
    summ = batch.summary(results)
    if as_json:
        click.echo(json.dumps(summ, sort_keys=True, default=str))
    else:
        w = max(len(os.path.basename(r["take"])) for r in results)
        click.echo(f"{'take':<{w}}  {'status':<6}  {'frames':>7}  {'s':>6}  output / error")
        for r in results:
            st = "ok" if r["ok"] else "FAILED"
            click.echo(f"{os.path.basename(r['take']):<{w}}  {st:<6}  {r['frames']:>7}  {r['seconds']:>6.2f}  "
                       f"{r['output'] if r['ok'] else r['error']}")
        click.echo(f"{summ['ok']} of {summ['takes']} takes solved, {summ['failed']} failed")
    if summ["failed"]:
        sys.exit(1)


COMMANDS = [solve_cmd]
