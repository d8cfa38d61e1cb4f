"""The live solve (`mocap7 live`) against the offline solve of the same takes.

Accuracy: every take of the bench (the realistic simulated clips, seeds as
bench/accuracy.py's, and the shared captures) solved offline
(solve_streams) and by the live solve replayed frame by frame as it would
arrive (mocap7.jobs.live.replay: the same causal solve, without the clock),
both evaluated against the truth.

Latency, and the whole loop in real time: a few clips simulated at 100 Hz
(the flock's rate with 7 birds), played by `mocap7 emulate` on a pty, taken
by `mocap7 live --bvh - --report`, the streamed BVH evaluated against the
truth; the end-to-end latency is from a record's arrival (the recorder's
read) to its frame written to the stream, median and p99 over the frames.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(HERE))

KEYS = ("mpjpe_cm", "elbow_cm", "knee_cm", "jitter_ratio", "foot_skate_cm_s", "lag_frames")
BOUNDS = {"mpjpe_ratio": 1.3, "jitter_ratio": 1.5, "lag_frames": 2}
REALTIME = ["kick_normal_001", "punch_normal_002", "walk-right_sad_001"]   # simulated at 100 Hz, played in real time
REALTIME_RATE = 100.0


def _row(e):
    return {k: (None if e.get(k) is None else float(e[k])) for k in KEYS}


def _both(streams, raw, ch, truth, rate):
    from mocap7.jobs.live import replay
    from mocap7.solve.pipeline import solve_streams
    from mocap7.truth.evaluate import evaluate
    off = solve_streams(streams, ch).motion
    t0 = time.perf_counter()
    m, solver = replay(raw, ch, rate, sites=streams.sites)
    dt = time.perf_counter() - t0
    live = _row(evaluate(m, truth)) if m is not None else None
    return {"offline": _row(evaluate(off, truth)), "live": live, "replay_s": round(dt, 2),
            "calibrations": solver.status()["calibrations"], "refinements": solver.status()["refinements"]}


def run_sim(args):
    clip_path, seed = args
    from accuracy import sim_streams              # bench/accuracy.py (bench/ is on the path)
    from mocap7.character.model import character_from_skeleton
    clip, sim, streams = sim_streams(clip_path, "realistic", seed)
    ch = character_from_skeleton(clip.skeleton, name="clip", source=clip_path, motion=clip)
    return _both(streams, sim.data, ch, sim.truth, sim.rate_hz)


def run_capture(args):
    base, = args
    from accuracy import capture_streams
    from mocap7.character.model import character_from_skeleton
    truth, streams = capture_streams(base)
    with open(base + ".fob", "rb") as f:
        raw = f.read()
    with open(base + ".json") as f:
        rate = float(json.load(f)["rate_hz"])
    ch = character_from_skeleton(truth.skeleton, name="truth", source=base, motion=truth)
    return _both(streams, raw, ch, truth, rate)


def _streamed_motion(text: bytes, first: int, frames: int):
    """The streamed BVH as a Motion of `frames` frames, frame i = sample i (the
    frames before the first streamed one hold it)."""
    from mocap7.formats import bvh
    from mocap7.skeleton import Motion
    head, _, rest = text.partition(b"Frame Time:")
    ft_line, _, body = rest.partition(b"\n")
    lines = [ln for ln in body.split(b"\n") if ln.strip()]
    head = head.replace(b"Frames: 0", f"Frames: {len(lines)}".encode())
    m = bvh.parse((head + b"Frame Time:" + ft_line + b"\n" + b"\n".join(lines) + b"\n").decode())
    n = min(frames, first + m.frames)
    rot = np.concatenate([np.repeat(m.rotations[:1], first, axis=0), m.rotations])[:n]
    tr = np.concatenate([np.repeat(m.translations[:1], first, axis=0), m.translations])[:n]
    return Motion(m.skeleton, rot, tr, m.frame_time)


def run_realtime(clip_path: str, seed: int, work: str) -> dict:
    """simulate (100 Hz) -> emulate on a pty -> mocap7 live --bvh - -> evaluate the stream."""
    from mocap7.formats import bvh
    from mocap7.truth.evaluate import evaluate
    cli = [sys.executable, "-m", "mocap7.cli.main", "-q"]
    name = os.path.basename(clip_path)[10:-4]
    take, truth = os.path.join(work, f"{name}.m7"), os.path.join(work, f"{name}.truth.bvh")
    subprocess.run(cli + ["simulate", clip_path, "-o", take, "--truth", truth, "--rate", str(REALTIME_RATE),
                          "--seed", str(seed), "--force"], check=True)
    link = os.path.join(work, "flock")
    em = subprocess.Popen(cli + ["emulate", take, "--link", link], stdout=subprocess.PIPE,
                          stderr=subprocess.DEVNULL)
    em.stdout.readline()
    t = bvh.load(truth)
    out, rep = os.path.join(work, f"{name}.live.m7"), os.path.join(work, f"{name}.live.json")
    try:
        p = subprocess.run(cli + ["live", "--port", link, "-o", out, "--force", "--bvh", "-", "--character", truth,
                                  "--rate", f"{REALTIME_RATE:g}", "--report", rep,
                                  "--duration", f"{t.frames / REALTIME_RATE + 1.0:.1f}"],
                           capture_output=True, timeout=120)
    finally:
        em.terminate()
        em.wait(10)
    r = json.load(open(rep))["live"]
    res = {"clip": name, "frames": t.frames, "rate_hz": r["rate_hz"], "latency_ms": r["latency_ms"],
           "solver_latency_ms": r["solver_latency_ms"], "handover_ms": r.get("handover_ms"),
           "smoother_lag_frames": r["smoother_lag_frames"], "frames_solved": r["frames_solved"],
           "frames_dropped": r["frames_dropped"] + r.get("tap_dropped_frames", 0), "rc": p.returncode}
    if p.returncode == 0 and res["frames_dropped"] == 0 and r["first_solved_frame"] is not None:
        m = _streamed_motion(p.stdout, r["first_solved_frame"], t.frames)
        res.update(_row(evaluate(m, t)))
    return res


def _mean(rows, k):
    v = [abs(r[k]) if k == "lag_frames" else r[k] for r in rows if r is not None and r.get(k) is not None]
    return float(np.mean(v)) if v else None


def run(data_dir: str, jobs: int) -> dict:
    from accuracy import CLIPS
    sims = [(os.path.join(data_dir, "bandai-namco-1", f"dataset-1_{c}.bvh"), 1000 + i) for i, c in enumerate(CLIPS)]
    cap_dir = os.path.join(data_dir, "captures")
    caps = sorted(os.path.join(cap_dir, f[:-4]) for f in os.listdir(cap_dir) if f.endswith(".fob"))
    with ProcessPoolExecutor(jobs) as ex:
        sim_rows = list(ex.map(run_sim, sims))
        cap_rows = list(ex.map(run_capture, [(c,) for c in caps]))
    out = {"simulated": [], "captures": [], "means": {}, "realtime": []}
    for (p, seed), r in zip(sims, sim_rows):
        out["simulated"].append({"clip": os.path.basename(p)[10:-4], "seed": seed, **r})
    for c, r in zip(caps, cap_rows):
        out["captures"].append({"clip": os.path.basename(c)[10:], **r})
    for name, rows in (("realistic", out["simulated"]), ("capture", out["captures"])):
        m = {w: {k: _mean([r[w] for r in rows], k) for k in KEYS} for w in ("offline", "live")}
        m["mpjpe_ratio"] = m["live"]["mpjpe_cm"] / m["offline"]["mpjpe_cm"]
        m["uncalibrated"] = sum(r["live"] is None for r in rows)
        out["means"][name] = m
    with tempfile.TemporaryDirectory() as work:
        for i, c in enumerate(REALTIME):
            out["realtime"].append(run_realtime(os.path.join(data_dir, "bandai-namco-1", f"dataset-1_{c}.bvh"),
                                                2000 + i, work))
    lat = [r["latency_ms"] for r in out["realtime"] if r.get("latency_ms")]
    out["latency_ms"] = {"median": float(np.median([x["median"] for x in lat])) if lat else None,
                         "p99": float(np.max([x["p99"] for x in lat])) if lat else None}
    return out


def _f(v, nd=2):
    return "-" if v is None else (f"{v:.0f}" if nd == 0 else f"{v:.{nd}f}")


def markdown(res: dict) -> str:
    lines = ["## Live (`mocap7 live`): the causal solve against the offline solve\n",
             "Made by `bench/tables/live.py`. The live solve replayed frame by frame as the frames would "
             "arrive (mocap7.jobs.live.replay: the same solve, no clock) on the bench's takes, each "
             "against its truth; units cm, ratio, cm/s, frames. Bounds (issue 15): live MPJPE within "
             f"{BOUNDS['mpjpe_ratio']}x the offline solve's, jitter within {BOUNDS['jitter_ratio']}x the "
             f"truth's, lag within {BOUNDS['lag_frames']} frames.\n",
             "| set | solve | MPJPE | elbows | knees | jitter / truth | foot skate | lag | live / offline MPJPE |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, m in res["means"].items():
        for w in ("offline", "live"):
            r = m[w]
            lines.append(f"| {name} | {w} | {_f(r['mpjpe_cm'])} | {_f(r['elbow_cm'])} | {_f(r['knee_cm'])} | "
                         f"{_f(r['jitter_ratio'])} | {_f(r['foot_skate_cm_s'])} | {_f(r['lag_frames'], 0)} | "
                         + (f"{m['mpjpe_ratio']:.2f}" if w == "live" else "") + " |")
    lines += ["", "Per take (MPJPE offline / live, cm):", "",
              "| take | offline | live | live jitter / truth | calibrations + refinements |", "|---|---|---|---|---|"]
    for r in res["captures"] + res["simulated"]:
        lv = r["live"] or {}
        lines.append(f"| {r['clip']} | {_f(r['offline']['mpjpe_cm'])} | {_f(lv.get('mpjpe_cm'))} | "
                     f"{_f(lv.get('jitter_ratio'))} | {r['calibrations']} + {r['refinements']} |")
    lines += ["", f"In real time: simulated at {REALTIME_RATE:g} Hz -> `mocap7 emulate` on a pty -> "
              "`mocap7 live --bvh -` -> the streamed BVH evaluated against the truth. Latency from a "
              "record's arrival (the recorder's read) to its frame written to the stream; the solver's own "
              "from the arrival of the record that let the frame be solved (the smoother waits "
              "`smoother lag` frames for it).", "",
              "| clip | MPJPE | jitter / truth | lag | latency median / p99 ms | solver's own median / p99 ms | "
              "smoother lag | solved | dropped |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["realtime"]:
        la, ls = r.get("latency_ms") or {}, r.get("solver_latency_ms") or {}
        lines.append(f"| {r['clip']} | {_f(r.get('mpjpe_cm'))} | {_f(r.get('jitter_ratio'))} | "
                     f"{_f(r.get('lag_frames'), 0)} | {_f(la.get('median'), 1)} / {_f(la.get('p99'), 1)} | "
                     f"{_f(ls.get('median'), 1)} / {_f(ls.get('p99'), 1)} | {r['smoother_lag_frames']} | "
                     f"{r['frames_solved']} | {r['frames_dropped']} |")
    return "\n".join(lines) + "\n"
