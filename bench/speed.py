"""Speed and memory benchmark: a 1-hour take at 100 Hz (360,000 frames) -> BVH.

    .venv/bin/python bench/speed.py [--minutes 60] [--rate 100] [--keep]

Builds the take once (bench/work/long.m7, simulated from the shipped fixture
walk played back and forth), then runs the solve stage by stage in a fresh
process and prints frames/s per stage (read and decode, clean, calibrate,
IK, retarget onto the default character, write), the real-time factor and
the peak memory (ru_maxrss). Writes
bench/results/speed.md and speed.json.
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
    from mocap7.solve.pipeline import calibration_window as _calibration_window
    from mocap7.take import m7log

    t = {}
    t0 = time.perf_counter()
    s = m7log.read_streams(take)
    t["read_decode"] = time.perf_counter() - t0
    opts = SolveOptions()
    t0 = time.perf_counter()
    cs, rep, _ = CL.clean(s, smooth_hz=opts.smooth_hz)
    t["clean"] = time.perf_counter() - t0
    ch = default_character()
    t0 = time.perf_counter()
    w, _ = _calibration_window(cs, opts)
    template = RT.actor_template(ch)
    cal = calibrate(cs, template, w, own_body=template is ch)
    actor = RT.actor_model(template, cal.ratios)
    wpos, wquat = cal.to_world(cs.pos, cs.quat)
    t["calibrate"] = time.perf_counter() - t0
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


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--keep", action="store_true", help="keep the BVH written")
    ap.add_argument("--repeat", type=int, default=3, help="measured runs (the fastest is reported)")
    ap.add_argument("--stages", metavar="TAKE", help=argparse.SUPPRESS)
    ap.add_argument("--build", metavar="TAKE", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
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
    subprocess.run([os.path.join(ROOT, ".venv", "bin", "mocap7"), "-q", "solve", take, "-o",
                    os.path.join(work, "long_cli.bvh")], check=True)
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
    lines.append(f"\nReal-time factor {res['realtime_factor']:.0f}x; peak memory {res['peak_rss_mb']:.0f} MB; "
                 f"`mocap7 solve` end to end (process start to file closed): {res['cli_end_to_end_s']:.2f} s. "
                 f"IK on {res.get('ik_workers', 1)} processes. Fastest of {len(runs)} runs "
                 f"(totals {', '.join(f'{t:.2f}' for t in res['totals_of_runs_s'])} s; "
                 f"load average {load:.2f} before).\n")
    md = "\n".join(lines) + "\n"
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "speed.md"), "w") as f:
        f.write(md)
    with open(os.path.join(a.out, "speed.json"), "w") as f:
        json.dump(res, f, indent=1)
    print(md)
    if not a.keep:
        for p in ("long.bvh", "long_cli.bvh"):
            if os.path.exists(os.path.join(work, p)):
                os.unlink(os.path.join(work, p))
    return 0


if __name__ == "__main__":
    sys.exit(main())
