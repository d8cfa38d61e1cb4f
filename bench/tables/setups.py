"""The "setups" table of `make bench-accuracy`: takes set up as real sessions go -- birds plugged
in another order, other strap sites, an N-pose, no marker, a short hold, a hold far from the
transmitter in a harsh field, a loose strap -- each alone and several combined, simulated from the
shared Bandai-Namco clips, solved with the clip's own skeleton, compared with the truth.

    .venv/bin/python bench/accuracy.py --tables setups --noise clean --clips walk_normal_002
    .venv/bin/python bench/tables/setups.py [--only NAME,...] [--jobs 2]     (this table alone)

A take "as plugged right" is the same take with its birds in the documented order: a take whose
birds are swapped must solve within 0.2 cm of it. "Documented setup" is the same clip, noise,
seed and hold length with everything as the docs say (plug order, strap sites, T-pose, marker,
hold distance): what the variation costs.
"""
from __future__ import annotations

import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor

import numpy as np

METRICS = ("mpjpe_cm", "elbow_cm", "knee_cm", "p95_cm", "mpsae_deg", "jitter_ratio", "foot_skate_cm_s",
           "lag_frames")
BOUNDS = {"mpjpe_cm": 2.0, "elbow_cm": 3.5, "knee_cm": 2.0, "p95_cm": 5.0, "mpsae_deg": 4.0,
          "foot_skate_cm_s": 2.0, "lag_frames": 0}
TAKE_BOUND_MPJPE = 3.0

SWAP_HANDS = "hip,chest,head,right_hand,left_hand,left_foot,right_foot"
SWAP_FEET = "hip,chest,head,left_hand,right_hand,right_foot,left_foot"
SHUFFLED = "left_foot,head,right_hand,hip,right_foot,left_hand,chest"
SHUFFLED2 = "right_hand,left_foot,chest,right_foot,hip,head,left_hand"

def _seed(clip: str) -> int:
    """The clip's seed in bench/accuracy.py (1000 + its place in CLIPS): each take here is a take of
    the documented bench set up another way, so its documented setup is the bench's own row."""
    bench = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if bench not in sys.path:
        sys.path.insert(0, bench)
    from accuracy import CLIPS
    return 1000 + CLIPS.index(clip)


#: name -> (clip, noise, setup keywords (mocap7.truth.simulate.Setup), calibration hold s); each
#: variation alone, then several combined
TAKES = {
    "swap-hands": ("walk_normal_002", "realistic", dict(plug=SWAP_HANDS), 2.0),
    "swap-feet-standing": ("bow_normal_001", "realistic", dict(plug=SWAP_FEET), 2.0),
    "shuffled": ("dance-short_normal_001", "realistic", dict(plug=SHUFFLED), 2.0),
    "n-pose": ("punch_normal_002", "realistic", dict(pose="N"), 2.0),
    "n-pose-no-marker": ("walk-right_sad_001", "realistic", dict(pose="N", marker=False), 2.0),
    "no-marker": ("call_normal_001", "realistic", dict(marker=False), 2.0),
    "hip-side": ("walk-left_happy_001", "realistic", dict(straps={"hip": "side"}), 2.0),
    "hip-front": ("kick_normal_001", "realistic", dict(straps={"hip": "front"}), 2.0),
    "chest-back": ("slash_normal_002", "realistic", dict(straps={"chest": "back"}), 2.0),
    "head-forehead": ("byebye_normal_001", "realistic", dict(straps={"head": "forehead"}), 2.0),
    "hands-wrist": ("guide_normal_001", "realistic", dict(straps={"hand": "wrist"}), 2.0),
    "feet-ankle": ("run_normal_001", "realistic", dict(straps={"foot": "ankle"}), 2.0),
    "feet-heel": ("walk-back_normal_001", "realistic", dict(straps={"foot": "heel"}), 2.0),
    "short-hold": ("bye_old_001", "realistic", dict(), 1.5),
    "short-hold-wrist": ("bye_happy_001", "realistic", dict(straps={"hand": "wrist"}), 1.5),
    "n-swap-wrist-heel-side": ("walk_tired_001", "realistic",
                               dict(pose="N", plug=SWAP_HANDS, straps={"hand": "wrist", "foot": "heel",
                                                                       "hip": "side"}), 2.0),
    "shuffled-back-forehead-ankle": ("bow_sad_001", "realistic",
                                     dict(plug=SHUFFLED2, straps={"chest": "back", "head": "forehead",
                                                                  "foot": "ankle"}), 2.0),
    "n-shuffled-front-no-marker": ("run_old_001", "realistic",
                                   dict(pose="N", plug=SHUFFLED, straps={"hip": "front"}, marker=False), 2.0),
    "swap-feet-ankle-forehead": ("walk_proud_002", "realistic",
                                 dict(plug=SWAP_FEET, straps={"foot": "ankle", "head": "forehead"}), 2.0),
    "n-back-wrist-short": ("respond_normal_001", "realistic",
                           dict(pose="N", straps={"chest": "back", "hand": "wrist"}), 1.5),
    "loose-foot": ("dance-short_normal_001", "realistic", dict(loose={"right_foot": 20.0}), 2.0),
    # far from the transmitter in a harsh field: a separate section (the harsh bench's bound)
    "far-harsh": ("walk-left_happy_001", "harsh", dict(hold_distance_m=3.3), 2.0),
    "far-harsh-wrist-short": ("kick_normal_001", "harsh", dict(hold_distance_m=3.3, straps={"hand": "wrist"}),
                              1.5),
    "far-harsh-n": ("bow_sad_001", "harsh", dict(hold_distance_m=3.3, pose="N"), 2.0),
}
HARSH = tuple(n for n, t in TAKES.items() if t[1] == "harsh")
#: the takes compared with the same take plugged right
SWAPPED = ("swap-hands", "swap-feet-standing", "shuffled")


def _setup(kw: dict):
    from mocap7.truth.simulate import Setup
    kw = dict(kw)
    if "plug" in kw:
        kw["plug"] = tuple(kw["plug"].split(","))
    return Setup(**kw)


def simulated_take(name: str, data_dir: str, variant: str = ""):
    """TAKES[name] simulated as set up (variant ""), plugged right ("right") or all as documented
    ("doc"; a far-harsh take: the same take, its hold given by hand). Returns (clip, sim, streams,
    the calibration option given or None)."""
    from mocap7.formats import bvh
    from mocap7.take import m7log
    from mocap7.truth.simulate import simulate
    clip_name, noise, kw, hold = TAKES[name]
    kw = dict(kw)
    given = None
    if variant == "right":
        kw.pop("plug", None)
    elif variant == "doc" and name in HARSH:
        given = f"0-{hold:g}"          # the same far take, its hold given by hand
    elif variant == "doc":
        kw = {}
    clip = bvh.load(os.path.join(data_dir, "bandai-namco-1", f"dataset-1_{clip_name}.bvh"))
    sim = simulate(clip, noise=noise, seed=_seed(clip_name), source=clip_name, setup=_setup(kw), calibration_s=hold)
    with tempfile.TemporaryDirectory() as d:
        take = os.path.join(d, "t.m7")
        m7log.write_synthetic(take, sim.header, sim.data, sim.rate_hz, sim.markers)
        streams = m7log.read_streams(take)
    return clip, sim, streams, given


def run_take(args) -> dict:
    name, data_dir, variant = args        # variant: "" (as set up), "right" (plugged right), "doc" (all documented)
    from mocap7.character.model import character_from_skeleton
    from mocap7.errors import Mocap7Error
    from mocap7.solve.options import SolveOptions
    from mocap7.solve.pipeline import solve_streams
    from mocap7.truth.evaluate import evaluate
    clip_name, noise, kw, hold = TAKES[name]
    clip, sim, streams, given = simulated_take(name, data_dir, variant)
    out = {"take": name, "clip": clip_name, "noise": noise, "frames": sim.frames,
           "hold_range_m": round(float(np.linalg.norm(sim.pos_tx[:max(1, sim.calibration_frames[1])], axis=-1)
                                       .max()), 2)}
    ch = character_from_skeleton(sim.truth.skeleton, motion=clip)
    try:
        res = solve_streams(streams, ch, SolveOptions(calibration=given or "auto"))
    except Mocap7Error as e:
        out["error"] = str(e)
        return out
    try:
        ev = evaluate(res.motion, sim.truth, from_s=hold + 1.0)
    except Mocap7Error as e:
        out["error"] = f"evaluate: {e}"
        return out
    out.update({k: (None if ev.get(k) is None else float(ev[k])) for k in METRICS})
    out["warnings"] = list(res.report.get("warnings", []))
    out["sites"] = res.report.get("sites", {})
    from mocap7.truth.simulate import SITES
    plug = tuple(kw["plug"].split(",")) if "plug" in kw and variant == "" else tuple(SITES)   # (as simulated)
    out["sites_right"] = tuple(out["sites"].get("sites", ())) == plug
    cal = res.report["calibration"]
    out["hold"] = f"{cal['pose']} {cal['window_source']} {cal['window_s'][0]:.1f}-{cal['window_s'][1]:.1f} s"
    return out


def _means(rows: list) -> dict:
    ok = [r for r in rows if "mpjpe_cm" in r]
    return {k: (float(np.mean([abs(r[k]) if k == "lag_frames" else r[k] for r in ok if r.get(k) is not None]))
                if ok else None) for k in METRICS}


def run(data_dir: str, jobs: int = 2, only=None) -> dict:
    names = [n for n in TAKES if not only or n in only]
    args = ([(n, data_dir, "") for n in names] + [(n, data_dir, "right") for n in names if n in SWAPPED]
            + [(n, data_dir, "doc") for n in names])
    with ProcessPoolExecutor(jobs) as ex:
        rows = list(ex.map(run_take, args))
    takes = rows[:len(names)]
    k = len(names) + sum(n in SWAPPED for n in names)
    right = {r["take"]: r for r in rows[len(names):k]}
    doc = {r["take"]: r for r in rows[k:]}
    for r in takes:
        if r["take"] in right and "mpjpe_cm" in r and "mpjpe_cm" in right[r["take"]]:
            r["plugged_right_mpjpe_cm"] = right[r["take"]]["mpjpe_cm"]
        if "mpjpe_cm" in r and "mpjpe_cm" in doc[r["take"]]:
            r["documented_mpjpe_cm"] = doc[r["take"]]["mpjpe_cm"]
    sets = {"realistic": [r for r in takes if r["take"] not in HARSH],
            "far-harsh": [r for r in takes if r["take"] in HARSH]}
    return {"takes": takes,
            "means": {n: _means(v) for n, v in sets.items() if v},
            "documented_means": {n: _means([doc[r["take"]] for r in v]) for n, v in sets.items() if v},
            "failed": [r["take"] for r in takes if "error" in r]}


def _f(v, k=""):
    if v is None:
        return "-"
    return f"{v:.0f}" if k == "lag_frames" else f"{v:.2f}"


def markdown(res: dict) -> str:
    out = ["## Setups (sessions set up as people do: bench/tables/setups.py)\n",
           "Takes of the realistic bench (the same clip, seed and noise) set up another way, solved with the "
           "clip's own skeleton. \"plugged right\": the same take with its birds in the documented order; "
           "\"documented\": everything as the docs say (the bench's own row; for the far-harsh takes: the same "
           "take with its hold given by hand). Bounds: each take MPJPE "
           f"<= {TAKE_BOUND_MPJPE} cm; the means within the realistic bounds (MPJPE <= 2.0, elbows <= 3.5, "
           "knees <= 2.0, p95 <= 5, MPSAE <= 4, foot skate <= 2 cm/s, lag 0); a swapped take within 0.2 cm of "
           "the same take plugged right. The far-harsh takes (the hold 3.3 m from the transmitter in a "
           "harsh field) are held to their hold being found: they solve as with the hold given by hand.\n",
           "| take | clip | hold found | sites right | " + " | ".join(METRICS)
           + " | plugged right | documented | note |",
           "|" + "---|" * (len(METRICS) + 7)]
    for r in res["takes"]:
        note = r.get("error") or "; ".join(r.get("warnings", []))[:140]
        out.append(f"| {r['take']} | {r['clip']} | {r.get('hold', '-')} | {'yes' if r.get('sites_right') else 'NO'} | "
                   + " | ".join(_f(r.get(k), k) for k in METRICS)
                   + f" | {_f(r.get('plugged_right_mpjpe_cm'))} | {_f(r.get('documented_mpjpe_cm'))} | {note} |")
    for n, m in res["means"].items():
        d = res["documented_means"][n]
        out.append(f"| **mean {n}** | | | | " + " | ".join(_f(m.get(k), k) for k in METRICS) + " | | | |")
        out.append(f"| *documented {n}* | | | | " + " | ".join(_f(d.get(k), k) for k in METRICS) + " | | | |")
    return "\n".join(out) + "\n"


def main() -> int:
    import argparse
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, os.path.dirname(os.path.dirname(here)))
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=os.path.join(os.path.dirname(os.path.dirname(here)), "..", "shared"))
    ap.add_argument("--only", default=None)
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    res = run(os.path.join(a.shared, "data"), a.jobs, a.only.split(",") if a.only else None)
    print(markdown(res))
    return 1 if res["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
