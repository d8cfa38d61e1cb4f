"""Accuracy benchmark: simulate -> solve -> evaluate on real motion.

    .venv/bin/python bench/accuracy.py [--shared ../shared] [--noise clean,realistic,harsh] [--jobs 2]

Part 1: a fixed list of Bandai-Namco clips (every content) simulated by
`mocap7 simulate` at each noise level (seed fixed per clip), solved with the
clip's own skeleton as the character, compared with the truth.
Part 2: the independent captures in shared/data/captures (raw .fob imported,
solved against the .truth.bvh skeleton).
Writes bench/results/accuracy.md and accuracy.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

# one or more clips of every content; seeds are fixed by position
CLIPS = [
    "walk_normal_002", "walk_tired_001", "walk_proud_002", "walk-back_normal_001", "walk-left_happy_001",
    "walk-right_sad_001", "run_normal_001", "run_old_001", "dash_proud_001", "dash_feminine_001",
    "kick_normal_001", "punch_normal_002", "slash_normal_002", "dance-short_normal_001",
    "bow_normal_001", "bow_sad_001", "bye_happy_001", "byebye_normal_001", "guide_normal_001",
    "call_normal_001", "respond_normal_001", "bye_old_001",
]
METRICS = ("mpjpe_cm", "root_mpjpe_cm", "elbow_cm", "knee_cm", "p95_cm", "mpsae_deg", "jitter_ratio",
           "foot_skate_cm_s", "lag_frames")
BOUNDS = {  # issue "Solve": realistic noise
    "realistic": {"mpjpe_cm": 2.0, "elbow_cm": 3.5, "knee_cm": 2.0, "p95_cm": 5.0, "mpsae_deg": 4.0,
                  "jitter_ratio": 1.3, "foot_skate_cm_s": 2.0, "lag_frames": 0},
    "clean": {"mpjpe_cm": 1.0},
    "harsh": {"mpjpe_cm": 3.5},
}


def _row(e: dict) -> dict:
    return {k: (None if e.get(k) is None else float(e[k])) for k in METRICS}


def sim_streams(clip_path, noise, seed):
    """(the clip, its SimResult, SensorStreams) of a clip simulated at `noise`
    with `seed` and read back from the log, as the bench solves it."""
    from mocap7.formats import bvh
    from mocap7.take import m7log
    from mocap7.truth.simulate import simulate
    clip = bvh.load(clip_path)
    sim = simulate(clip, noise=noise, seed=seed, source=os.path.basename(clip_path))
    with tempfile.TemporaryDirectory() as d:
        take = os.path.join(d, "t.m7")
        m7log.write_synthetic(take, sim.header, sim.data, sim.rate_hz, sim.markers)
        return clip, sim, m7log.read_streams(take)


def run_sim(args):
    clip_path, noise, seed = args
    from mocap7.character.model import character_from_skeleton
    from mocap7.solve.options import SolveOptions
    from mocap7.solve.pipeline import solve_streams
    from mocap7.truth.evaluate import evaluate
    clip, sim, streams = sim_streams(clip_path, noise, seed)
    ch = character_from_skeleton(clip.skeleton, name="clip", source=clip_path, motion=clip)
    t0 = time.perf_counter()
    res = solve_streams(streams, ch, SolveOptions())
    dt = time.perf_counter() - t0
    e = evaluate(res.motion, sim.truth)
    return _row(e) | {"frames": res.motion.frames, "solve_s": round(dt, 3)}


def capture_streams(base):
    """(truth Motion, SensorStreams) of a shared capture BASE (.fob imported with
    the settings of its .json, as `mocap7 import` does)."""
    from mocap7.formats import bvh
    from mocap7.take import importer, m7log
    meta = json.load(open(base + ".json"))
    truth = bvh.load(base + ".truth.bvh")
    with tempfile.TemporaryDirectory() as d:
        take = os.path.join(d, "t.m7")
        importer.import_fob(base + ".fob", take, rate_hz=meta["rate_hz"], birds=meta["birds"],
                            full_scale_in=meta["full_scale_in"], sites=meta["sites"])
        return truth, m7log.read_streams(take)


def run_capture(args):
    base, = args
    from mocap7.character.model import character_from_skeleton
    from mocap7.solve.options import SolveOptions
    from mocap7.solve.pipeline import solve_streams
    from mocap7.truth.evaluate import evaluate
    truth, streams = capture_streams(base)
    ch = character_from_skeleton(truth.skeleton, name="truth", source=base, motion=truth)
    t0 = time.perf_counter()
    res = solve_streams(streams, ch, SolveOptions())
    dt = time.perf_counter() - t0
    e = evaluate(res.motion, truth)
    return _row(e) | {"frames": res.motion.frames, "solve_s": round(dt, 3)}


def _mean(rows, k):
    v = [r[k] for r in rows if r.get(k) is not None and np.isfinite(r[k])]
    return float(np.mean(np.abs(v) if k == "lag_frames" else v)) if v else None


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=os.path.join(os.path.dirname(HERE), "..", "shared"))
    ap.add_argument("--noise", default="clean,realistic,harsh")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--clips", default=None, help="comma-separated subset of the clip list")
    ap.add_argument("--tables", default=None,
                    help="comma-separated extra tables of bench/tables/ (default: all; 'none': only the means)")
    a = ap.parse_args()
    data = os.path.join(a.shared, "data")
    if not os.path.isdir(data):
        print(f"bench: {data} not found (needs ../shared)", file=sys.stderr)
        return 2
    clips = a.clips.split(",") if a.clips else CLIPS
    t0 = time.time()
    sims = [(os.path.join(data, "bandai-namco-1", f"dataset-1_{c}.bvh"), n, 1000 + i)
            for n in a.noise.split(",") for i, c in enumerate(clips)]
    caps = sorted(f[:-4] for f in (os.path.join(data, "captures", x) for x in os.listdir(os.path.join(data, "captures")))
                  if f.endswith(".fob"))
    with ProcessPoolExecutor(a.jobs) as ex:
        sim_rows = list(ex.map(run_sim, sims))
        cap_rows = list(ex.map(run_capture, [(c,) for c in caps]))
    results = {"simulated": [], "captures": [], "means": {}}
    for (p, n, seed), r in zip(sims, sim_rows):
        results["simulated"].append({"clip": os.path.basename(p)[10:-4], "noise": n, "seed": seed, **r})
    for c, r in zip(caps, cap_rows):
        results["captures"].append({"clip": os.path.basename(c)[10:], "noise": "capture", **r})
    for n in a.noise.split(",") + ["capture"]:
        rows = [r for r in results["simulated"] + results["captures"] if r["noise"] == n]
        results["means"][n] = {k: _mean(rows, k) for k in METRICS}
    md_extra = []
    for name, mod in _tables(a.tables):
        t1 = time.time()
        res = mod.run(data, a.jobs)
        res["seconds"] = round(time.time() - t1, 1)
        results.setdefault("tables", {})[name] = res
        md_extra.append(mod.markdown(res))
    results["seconds"] = round(time.time() - t0, 1)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "accuracy.json"), "w") as f:
        json.dump(results, f, indent=1)
    md = _markdown(results, a) + "".join("\n" + m for m in md_extra)
    with open(os.path.join(a.out, "accuracy.md"), "w") as f:
        f.write(md)
    print(md)
    return 0


def _tables(spec):
    """The extra tables' modules (bench/tables/NAME.py, each with run(data_dir, jobs) -> dict and
    markdown(result) -> str), in name order."""
    import importlib
    names = sorted(f[:-3] for f in os.listdir(os.path.join(HERE, "tables"))
                   if f.endswith(".py") and not f.startswith("_"))
    if spec:
        want = [] if spec == "none" else spec.split(",")
        unknown = [w for w in want if w not in names]
        if unknown:
            raise SystemExit(f"bench: no table {', '.join(unknown)} (have: {', '.join(names) or 'none'})")
        names = want
    sys.path.insert(0, HERE)
    return [(n, importlib.import_module(f"tables.{n}")) for n in names]


def _fmt(v, k):
    if v is None:
        return "-"
    return f"{v:.0f}" if k == "lag_frames" else f"{v:.2f}"


def _markdown(res, a) -> str:
    head = "| clip | noise | " + " | ".join(METRICS) + " |\n|" + "---|" * (len(METRICS) + 2) + "\n"
    out = ["# Accuracy (simulate -> solve -> evaluate)\n",
           "Made by `make bench-accuracy` (`bench/accuracy.py`), "
           f"{res['seconds']} s. Units: cm, deg, ratio, cm/s, frames.\n",
           "## Means\n", "| set | " + " | ".join(METRICS) + " |\n|" + "---|" * (len(METRICS) + 1)]
    for n, m in res["means"].items():
        out.append(f"| {n} | " + " | ".join(_fmt(m[k], k) for k in METRICS) + " |")
    out.append("\nBounds (issue 'Solve'): realistic MPJPE <= 2.0, elbows <= 3.5, knees <= 2.0, p95 <= 5, "
               "MPSAE <= 4, jitter <= 1.3x truth, foot skate <= 2 cm/s, lag 0; clean MPJPE <= 1.0; harsh <= 3.5; "
               "captures within the realistic bounds.\n")
    out.append("## Shared captures (independent generator)\n")
    out.append(head.rstrip())
    for r in res["captures"]:
        out.append(f"| {r['clip']} | capture | " + " | ".join(_fmt(r[k], k) for k in METRICS) + " |")
    out.append("\n## Simulated clips\n")
    out.append(head.rstrip())
    for r in res["simulated"]:
        out.append(f"| {r['clip']} | {r['noise']} | " + " | ".join(_fmt(r[k], k) for k in METRICS) + " |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    sys.exit(main())
