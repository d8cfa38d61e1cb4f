"""Speed and memory benchmark: a 1-hour take at 100 Hz (360,000 frames) -> BVH,
the same under real faults, and the start-up of a short solve.

    .venv/bin/python bench/speed.py [--minutes 60] [--rate 100] [--keep] [--shared ../shared]

1. The walk on the spot: builds the take once (bench/work/long_*.m7,
   simulated from the shipped fixture walk played back and forth), then runs
   the solve stage by stage in a fresh process and prints frames/s per stage
   (read and decode, clean, calibrate, the actor's shoulders measured,
   IK, retarget onto the default character, write), the real-time factor and
   the peak memory (ru_maxrss); and `mocap7 solve` on it end to end.
2. Start-up: `mocap7 solve fixtures/walk_normal.m7 -o x.bvh` and `mocap7
   --help` as fresh processes, warm (disk cache and bytecode), best of N.
3. The faults hour: the shared capture dataset-1_dance-short_normal_001.fob
   (raw Flock bytes, 30 Hz; a dance that turns, so hemisphere flips every few
   frames, a dropout, spikes) repeated 181 times and imported at 100 Hz:
   `mocap7 solve TAKE -o out.bvh --calibration 0-0.55` end to end, from
   process start to the file closed, best of N, with the stages' times from
   its --report and the peak memory of the process tree (wait4's ru_maxrss).
   Skipped (and said so) without ../shared.
Writes bench/results/speed.md and speed.json.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
MOCAP7 = os.path.join(ROOT, ".venv", "bin", "mocap7")
FAULTS_CAPTURE = "dataset-1_dance-short_normal_001.fob"
FAULTS_REPEAT = 181           # x 1,990 frames of the 30 Hz capture = an hour at 100 Hz
FAULTS_CALIBRATION = "0-0.55"  # the capture's 2 s T-pose at 30 Hz is 0.6 s at 100 Hz


def build_take(path: str, minutes: float, rate: float) -> None:
    import numpy as np

    from mocap7.formats import bvh
    from mocap7.skeleton import Motion
    from mocap7.take import m7log
    from mocap7.truth.simulate import simulate
    src = bvh.load(os.path.join(ROOT, "fixtures", "walk_normal.truth.bvh"))
    clip = Motion(src.skeleton, src.rotations[90:], src.translations[90:], src.frame_time)
    # back and forth (ping-pong) until the take is long enough
    fwd = np.arange(clip.frames)
    idx = np.concatenate([fwd, fwd[::-1][1:-1]])
    need = int(minutes * 60 / clip.frame_time) + 2
    idx = np.resize(idx, need)
    trans = clip.translations[idx].copy()
    # walk on the spot (the capture volume is a few metres): keep each
    # position channel's horizontal place of the first frame
    for j in range(clip.skeleton.n):
        if clip.skeleton.has_position(j):
            trans[:, j, [0, 2]] = trans[0, j, [0, 2]]
    long = Motion(clip.skeleton, clip.rotations[idx], trans, clip.frame_time)
    sim = simulate(long, noise="realistic", seed=7, rate_hz=rate, source="walk ping-pong")
    m7log.write_synthetic(path, sim.header, sim.data, sim.rate_hz, sim.markers, force=True)
    print(f"built {path}: {sim.frames} frames at {rate:g} Hz ({os.path.getsize(path) / 1e6:.1f} MB)"
          f"{' (cropped at range!)' if sim.cropped_at_range else ''}", file=sys.stderr)


def run_stages(take: str, out: str) -> dict:
    from mocap7.character.model import default_character
    from mocap7.formats import bvh
    from mocap7.solve import clean as CL
    from mocap7.solve import retarget as RT
    from mocap7.solve.body_ik import solve_ik
    from mocap7.solve.calibrate import calibrate
    from mocap7.solve.options import SolveOptions
    from mocap7.solve import pipeline as PL
    from mocap7.take import m7log

    t = {}
    t0 = time.perf_counter()
    s = m7log.read_streams(take)
    t["read_decode"] = time.perf_counter() - t0
    opts = SolveOptions()
    t0 = time.perf_counter()
    PL.site_map(s, opts)                       # which bird is where (the log's order here)
    t["sites"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cs, rep, _ = CL.clean(s, smooth_hz=opts.smooth_hz)
    t["clean"] = time.perf_counter() - t0
    ch = default_character()
    t0 = time.perf_counter()
    w, _, pose = PL.calibration_window(cs, opts)
    template = RT.actor_template(ch)
    own = template is ch
    cal = calibrate(cs, template, w, pose=pose, own_body=own)
    wpos, wquat = cal.to_world(cs.pos, cs.quat)
    cal, wpos, wquat, _ = PL.strap_bones(cs, template, cal, wpos, wquat, True, pose, own)
    actor = RT.actor_of(template, cal)
    t["calibrate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    actor, _ = PL.measured_actor(actor, cal, cs, wpos, wquat)
    t["measure"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    contacts: dict = {}
    rot, trans, irep = solve_ik(actor, cal, wpos, wquat, cs.rate_hz, opts, contacts_out=contacts)
    t["ik"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rot, trans, _ = RT.retarget(actor, ch, rot, trans, contacts, cs.rate_hz, opts)
    t["retarget"] = time.perf_counter() - t0
    from mocap7.skeleton import Motion
    t0 = time.perf_counter()
    bvh.write(out, Motion(ch.skeleton, rot, trans, 1.0 / cs.rate_hz))
    t["write"] = time.perf_counter() - t0
    return {"frames": int(s.frames), "rate_hz": float(s.rate_hz), "seconds": t, "ik_workers": irep.get("ik_workers", 1),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "bvh_mb": os.path.getsize(out) / 1e6}


def _quiet_env() -> dict:
    """The environment of the measured commands: Python's default bytecode caching
    (a shell may set PYTHONDONTWRITEBYTECODE; an installed package has its .pyc)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def startup(work: str, repeat: int) -> dict:
    """Wall time of a short solve and of --help as fresh processes, warm, the
    two alternated; best and all runs (seconds)."""
    env = _quiet_env()
    cmds = {"solve": [MOCAP7, "-q", "solve", os.path.join(ROOT, "fixtures", "walk_normal.m7"), "-o",
                      os.path.join(work, "startup.bvh")],
            "help": [MOCAP7, "--help"]}
    for c in cmds.values():                                # warm: disk cache, bytecode
        subprocess.run(c, env=env, stdout=subprocess.DEVNULL, check=True)
    runs = {k: [] for k in cmds}
    load = os.getloadavg()[0]
    for _ in range(max(1, repeat)):
        for k, c in cmds.items():
            t0 = time.perf_counter()
            subprocess.run(c, env=env, stdout=subprocess.DEVNULL, check=True)
            runs[k].append(round(time.perf_counter() - t0, 3))
    return ({f"{k}_s": min(v) for k, v in runs.items()} | {f"{k}_runs_s": v for k, v in runs.items()}
            | {"load_average_before": load})


def build_faults_take(path: str, shared: str) -> bool:
    """The faults hour (module docstring) at `path`; False without the capture."""
    src = os.path.join(shared, "data", "captures", FAULTS_CAPTURE)
    if not os.path.exists(src):
        return False
    with open(src, "rb") as f:
        raw = f.read()
    fob = path + ".fob"
    with open(fob, "wb") as f:
        for _ in range(FAULTS_REPEAT):
            f.write(raw)
    try:
        subprocess.run([MOCAP7, "-q", "import", fob, "-o", path, "--rate", "100", "--force"], check=True)
    finally:
        os.unlink(fob)
    print(f"built {path} ({os.path.getsize(path) / 1e6:.1f} MB)", file=sys.stderr)
    return True


def faults_runs(take: str, work: str, repeat: int) -> dict:
    """`mocap7 solve` of the faults hour end to end, best of `repeat`: wall
    seconds from process start to exit (the file closed), the report's stage
    times and clean counts, the peak memory of the process tree."""
    out, rep = os.path.join(work, "faults.bvh"), os.path.join(work, "faults.report.json")
    runs = []
    load = os.getloadavg()[0]
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        p = subprocess.Popen([MOCAP7, "-q", "solve", take, "-o", out, "--calibration", FAULTS_CALIBRATION,
                              "--report", rep], env=_quiet_env())
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        if status != 0:
            raise SystemExit(f"bench: mocap7 solve {take} failed (status {status})")
        with open(rep) as f:
            report = json.load(f)
        runs.append({"wall_s": round(wall, 3), "user_s": round(ru.ru_utime, 2), "sys_s": round(ru.ru_stime, 2),
                     "peak_rss_mb": round(ru.ru_maxrss / 1024.0), "bvh_mb":
                     round(os.path.getsize(out) / 1e6), "timings_s": report["timings_s"],
                     "frames": report["frames_take"], "rate_hz": report["rate_hz"],
                     "clean": {k: report["clean"][k] for k in ("hemisphere_flips", "missing_records", "spikes",
                                                               "filled_records", "gaps")}})
    best = min(runs, key=lambda r: r["wall_s"])
    return dict(best, walls_of_runs_s=[r["wall_s"] for r in runs],
                peak_rss_of_runs_mb=[r["peak_rss_mb"] for r in runs], load_average_before=load)


def _startup_md(st: dict) -> list:
    return ["\n## Start-up (a short take)\n",
            "Fresh processes, warm (disk cache, bytecode), alternated, best of "
            f"{len(st['solve_runs_s'])}: `mocap7 solve fixtures/walk_normal.m7 -o x.bvh` "
            f"**{st['solve_s']:.2f} s** (runs {', '.join(f'{t:.2f}' for t in st['solve_runs_s'])}; "
            f"target 0.5 s), `mocap7 --help` **{st['help_s']:.2f} s** "
            f"(runs {', '.join(f'{t:.2f}' for t in st['help_runs_s'])}; target 0.15 s); load average "
            f"{st['load_average_before']:.2f} before.\n"]


def _faults_md(fr: dict) -> list:
    if not fr:
        return ["\n## The faults hour\n", "Skipped: needs ../shared (data/captures/" + FAULTS_CAPTURE + ").\n"]
    F, t, c = fr["frames"], fr["timings_s"], fr["clean"]
    lines = ["\n## The faults hour (real faults, 1 hour)\n",
             f"`{FAULTS_CAPTURE}` (shared captures: raw Flock bytes of a dance, 30 Hz) repeated "
             f"{FAULTS_REPEAT} times and imported at 100 Hz: {F:,} frames ({F / fr['rate_hz'] / 3600:.2f} h) "
             f"with {c['hemisphere_flips']:,} hemisphere flips, {c['missing_records']:,} missing records, "
             f"{c['spikes']:,} spikes. `mocap7 solve TAKE -o out.bvh --calibration {FAULTS_CALIBRATION}` "
             f"({fr['bvh_mb']} MB of BVH), from process start to the file closed:\n",
             "| stage | seconds | frames/s |", "|---|---|---|"]
    for k, v in t.items():
        if k != "total":
            lines.append(f"| {k.replace('_', ' ')} | {v:.2f} | {F / max(v, 1e-9):,.0f} |")
    lines.append(f"| **process, end to end** | **{fr['wall_s']:.2f}** | **{F / fr['wall_s']:,.0f}** |")
    lines.append(f"\nBest of {len(fr['walls_of_runs_s'])} runs (walls "
                 f"{', '.join(f'{w:.2f}' for w in fr['walls_of_runs_s'])} s; targets 10 s and 2 GB); "
                 f"peak memory {fr['peak_rss_mb']:,} MB (the largest process of the solve's tree, "
                 f"wait4's ru_maxrss; runs {', '.join(str(m) for m in fr['peak_rss_of_runs_mb'])} MB); "
                 f"load average {fr['load_average_before']:.2f} before. The best run's CPU: "
                 f"{fr['user_s']:.2f} s user, {fr['sys_s']:.2f} s system (the process tree; on this VM the "
                 "system time is mostly the host backing fresh memory pages).\n")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--keep", action="store_true", help="keep the BVH written")
    ap.add_argument("--repeat", type=int, default=3, help="measured runs (the fastest is reported)")
    ap.add_argument("--stages", metavar="TAKE", help=argparse.SUPPRESS)
    ap.add_argument("--build", metavar="TAKE", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--shared", default=os.path.join(ROOT, "..", "shared"), help="for the faults hour")
    ap.add_argument("--startup-repeat", type=int, default=5)
    a = ap.parse_args()
    work = os.path.join(HERE, "work")
    os.makedirs(work, exist_ok=True)
    if a.build:
        build_take(a.build, a.minutes, a.rate)
        return 0
    if a.stages:
        print(json.dumps(run_stages(a.stages, os.path.join(work, "long.bvh"))))
        return 0
    take = os.path.join(work, f"long_{a.minutes:g}min_{a.rate:g}hz.m7")
    if not os.path.exists(take):
        # in its own process: the high-water mark of memory survives fork + exec
        subprocess.run([sys.executable, __file__, "--build", take, "--minutes", str(a.minutes),
                        "--rate", str(a.rate)], check=True)
    # the measured runs: each a fresh process (peak memory is its own); the fastest is
    # reported, the others' totals beside it (other work on the machine only slows a run down)
    load = os.getloadavg()[0]
    runs = []
    for _ in range(max(1, a.repeat)):
        r = subprocess.run([sys.executable, __file__, "--stages", take], capture_output=True, text=True, check=True)
        runs.append(json.loads(r.stdout.strip().splitlines()[-1]))
    res = min(runs, key=lambda x: sum(x["seconds"].values()))
    res["totals_of_runs_s"] = [round(sum(x["seconds"].values()), 3) for x in runs]
    res["load_average_before"] = load
    # the end-to-end command a user runs
    t0 = time.perf_counter()
    subprocess.run([MOCAP7, "-q", "solve", take, "-o", os.path.join(work, "long_cli.bvh")], env=_quiet_env(),
                   check=True)
    res["cli_end_to_end_s"] = time.perf_counter() - t0
    F = res["frames"]
    dur = F / res["rate_hz"]
    total = sum(res["seconds"].values())
    res["total_s"] = total
    res["realtime_factor"] = dur / total
    lines = ["# Speed (1-hour take, 7 sensors)\n",
             f"Made by `make bench-speed` (`bench/speed.py`): {F:,} frames at {res['rate_hz']:g} Hz "
             f"({dur / 3600:.2f} h), default character, BVH out ({res['bvh_mb']:.0f} MB).\n",
             "| stage | seconds | frames/s |", "|---|---|---|"]
    for k, v in res["seconds"].items():
        lines.append(f"| {k.replace('_', ' ')} | {v:.2f} | {F / v:,.0f} |")
    lines.append(f"| **total** | **{total:.2f}** | **{F / total:,.0f}** |")
    st = startup(work, a.startup_repeat)
    faults = os.path.join(work, f"faults_{FAULTS_REPEAT}x.m7")
    fr = {}
    if os.path.exists(faults) or build_faults_take(faults, a.shared):
        fr = faults_runs(faults, work, a.repeat)
    res["startup"], res["faults_hour"] = st, fr
    lines.append(f"\nReal-time factor {res['realtime_factor']:.0f}x; peak memory {res['peak_rss_mb']:.0f} MB; "
                 f"`mocap7 solve` end to end (process start to file closed): {res['cli_end_to_end_s']:.2f} s. "
                 f"IK on {res.get('ik_workers', 1)} processes. Fastest of {len(runs)} runs "
                 f"(totals {', '.join(f'{t:.2f}' for t in res['totals_of_runs_s'])} s; "
                 f"load average {load:.2f} before).\n")
    lines += _startup_md(st) + _faults_md(fr)
    md = "\n".join(lines) + "\n"
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "speed.md"), "w") as f:
        f.write(md)
    with open(os.path.join(a.out, "speed.json"), "w") as f:
        json.dump(res, f, indent=1)
    print(md)
    if not a.keep:
        for p in ("long.bvh", "long_cli.bvh", "faults.bvh", "startup.bvh"):
            if os.path.exists(os.path.join(work, p)):
                os.unlink(os.path.join(work, p))
    return 0


if __name__ == "__main__":
    sys.exit(main())
