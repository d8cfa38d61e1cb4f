"""The retarget table (issue 14): takes solved onto characters of other
proportions, the pose compared with the truth's (mocap7.truth.evaluate.
evaluate_retarget: MPSAE without the feet, foot skate, feet below the floor,
jitter over the truth's, hand-contact distance error).

Takes: the independent captures in shared/data/captures (raw .fob imported
as bench/accuracy.py's run_capture does), and simulated takes (`mocap7
simulate`, realistic noise) of clips the captures do not hold, played by the
clip's own actor and by an actor of other proportions (1.1x taller, arms
0.9x: scaled_character + motion_on). Every take is solved onto every
character of CHARACTERS with --retarget pose, and onto each with reach too.
"""
from __future__ import annotations

import os
import tempfile
from concurrent.futures import ProcessPoolExecutor

import numpy as np

#: (key, label, what): what is a dict of scaled_character parts applied to the
#: actor's own rig, or a character spec for load_character ("default", a path
#: under the data dir).
CHARACTERS = [
    ("actor", "the actor's own rig", {}),
    ("default", "the embedded default (1.75 m)", "default"),
    ("long_arms", "the actor's rig, arms 1.2x", {"arms": 1.2}),
    ("tall", "the actor's rig, 1.2x taller", {"scale": 1.2}),
    ("long_legs", "legs 1.2x, spine 0.9x", {"legs": 1.2, "spine": 0.9}),
    ("stocky", "stocky: limbs 0.85x, shoulders 1.3x wider", {"arms": 0.85, "legs": 0.85, "shoulders": 1.3}),
    ("robot", "RobotExpressive (glTF)", "characters/RobotExpressive.glb"),
    ("thigh_shank", "thighs 1.4x, shanks 0.8x", {"thigh": 1.4, "shank": 0.8}),
    ("big_head", "head 1.4x, shoulders and hips 0.8x", {"head": 1.4, "shoulders": 0.8, "hips_width": 0.8}),
]
#: clips simulated (none of them among the captures' clips), seeds by position
SIM_CLIPS = ["walk_proud_001", "run_normal_001", "punch_normal_002", "bow_normal_001", "guide_normal_001",
             "walk-right_sad_001"]
#: the actors playing them: the clip's own, and one of other proportions
SIM_ACTORS = [("clip", {}), ("taller_short_arms", {"scale": 1.1, "arms": 0.9})]
METRICS = ("mpsae_deg", "foot_skate_cm_s", "feet_below_floor_cm", "jitter_ratio", "hand_contact_cm",
           "foot_skate_truth_cm_s", "feet_below_floor_truth_cm")
BOUNDS = {"mpsae_deg": 4.0, "foot_skate_cm_s": 1.0, "feet_below_floor_cm": 0.2, "jitter_ratio": 1.5}


def _characters(truth, data_dir):
    from mocap7.character.load import load_character
    from mocap7.character.model import character_from_skeleton
    from mocap7.character.variants import scaled_character
    own = character_from_skeleton(truth.skeleton, name="actor", source="truth", motion=truth)
    out = {}
    for key, _, what in CHARACTERS:
        if isinstance(what, dict):
            out[key] = scaled_character(own, **what) if what else own
        else:
            out[key] = load_character(what if what == "default" else os.path.join(data_dir, what))
    return out


def _solve_all(streams, truth, data_dir, modes_for, label):
    from mocap7.solve.options import SolveOptions
    from mocap7.solve.pipeline import solve_streams
    from mocap7.truth.evaluate import evaluate_retarget
    rows = []
    for key, ch in _characters(truth, data_dir).items():
        for mode in modes_for:
            res = solve_streams(streams, ch, SolveOptions(retarget=mode, workers=1))
            e = evaluate_retarget(res.motion, truth, ch.roles)
            rows.append({**label, "character": key, "mode": mode,
                         **{k: (None if e.get(k) is None else float(e[k])) for k in METRICS},
                         "mpsae_per_segment_deg": e["mpsae_per_segment_deg"]})
    return rows


def run_capture_take(args):
    base, data_dir = args
    from accuracy import capture_streams          # bench/accuracy.py (bench/ is on the path)
    truth, streams = capture_streams(base)
    name = os.path.basename(base)[10:]
    return _solve_all(streams, truth, data_dir, ("pose", "reach"), {"take": name, "set": "captures", "actor": "capture"})


def run_sim_take(args):
    clip_path, actor_key, actor_parts, seed, data_dir = args
    from mocap7.character.model import character_from_skeleton
    from mocap7.character.variants import motion_on, scaled_character
    from mocap7.formats import bvh
    from mocap7.take import m7log
    from mocap7.truth.simulate import simulate
    clip = bvh.load(clip_path)
    if actor_parts:
        own = character_from_skeleton(clip.skeleton, name="clip", source=clip_path, motion=clip)
        clip = motion_on(scaled_character(own, **actor_parts), own, clip)
    sim = simulate(clip, noise="realistic", seed=seed, source=os.path.basename(clip_path))
    with tempfile.TemporaryDirectory() as d:
        take = os.path.join(d, "t.m7")
        m7log.write_synthetic(take, sim.header, sim.data, sim.rate_hz, sim.markers)
        streams = m7log.read_streams(take)
    name = os.path.basename(clip_path)[10:-4]
    return _solve_all(streams, sim.truth, data_dir, ("pose",), {"take": name, "set": "simulated", "actor": actor_key})


def run(data_dir: str, jobs: int) -> dict:
    cap_dir = os.path.join(data_dir, "captures")
    caps = sorted(os.path.join(cap_dir, f[:-4]) for f in os.listdir(cap_dir) if f.endswith(".fob"))
    sims = [(os.path.join(data_dir, "bandai-namco-1", f"dataset-1_{c}.bvh"), a, parts, 2000 + i, data_dir)
            for i, c in enumerate(SIM_CLIPS) for a, parts in SIM_ACTORS]
    with ProcessPoolExecutor(jobs) as ex:
        futs = [ex.submit(run_capture_take, (c, data_dir)) for c in caps]
        futs += [ex.submit(run_sim_take, s) for s in sims]
        rows = [r for f in futs for r in f.result()]
    return {"rows": rows, "summary": summarize(rows)}


def _mean(rows, k):
    v = [r[k] for r in rows if r.get(k) is not None and np.isfinite(r[k])]
    return float(np.mean(v)) if v else None


def summarize(rows) -> dict:
    """Per character: the means over the takes of each set (pose), and the
    captures' hand-contact error and MPSAE with reach."""
    out = {}
    for key, label, _ in CHARACTERS:
        mine = [r for r in rows if r["character"] == key]
        pose = [r for r in mine if r["mode"] == "pose"]
        caps = [r for r in pose if r["set"] == "captures"]
        sims = [r for r in pose if r["set"] == "simulated"]
        reach = [r for r in mine if r["mode"] == "reach"]
        skates = [r["foot_skate_cm_s"] for r in caps + sims if r.get("foot_skate_cm_s") is not None]
        out[key] = {"label": label, "skate_median": float(np.median(skates)) if skates else None,
                    "captures": {k: _mean(caps, k) for k in METRICS},
                    "simulated": {k: _mean(sims, k) for k in METRICS},
                    "all": {k: _mean(caps + sims, k) for k in METRICS},
                    "reach_captures": {k: _mean(reach, k) for k in METRICS}}
    return out


def _f(v, nd=2):
    return "-" if v is None else f"{v:.{nd}f}"


def markdown(result: dict) -> str:
    s = result["summary"]
    own = s["actor"]["all"]["mpsae_deg"]
    out = ["## Retarget (issue 14): onto characters of other proportions\n",
           "Made by `bench/tables/retarget.py`: the 12 shared captures and "
           f"{len(SIM_CLIPS) * len(SIM_ACTORS)} simulated takes ({len(SIM_CLIPS)} clips, each by its own actor and by "
           "one 1.1x taller with arms 0.9x), solved onto each character (`--retarget pose`), compared with the truth "
           "at its scale (`evaluate_retarget`). MPSAE without the feet (deg), foot skate (cm/s), feet below the "
           "floor (cm, mean over frames), jitter / truth; hand contact: mean error of the hand-to-hand and "
           "hand-to-head distances where the truth's hands touch (cm), with pose and with reach "
           f"({result.get('seconds', '?')} s).\n",
           "| character | MPSAE captures | MPSAE simulated | MPSAE all | skate captures | skate simulated | "
           "skate median | below floor | jitter / truth | hand contact pose | hand contact reach | MPSAE reach |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, _, _ in CHARACTERS:
        c = s[key]
        a = c["all"]
        out.append(f"| {c['label']} | {_f(c['captures']['mpsae_deg'])} | {_f(c['simulated']['mpsae_deg'])} | "
                   f"{_f(a['mpsae_deg'])} | {_f(c['captures']['foot_skate_cm_s'])} | "
                   f"{_f(c['simulated']['foot_skate_cm_s'])} | {_f(c['skate_median'])} | "
                   f"{_f(a['feet_below_floor_cm'], 3)} | "
                   f"{_f(a['jitter_ratio'])} | {_f(c['captures']['hand_contact_cm'])} | "
                   f"{_f(c['reach_captures']['hand_contact_cm'])} | {_f(c['reach_captures']['mpsae_deg'])} |")
    t = s["actor"]
    out.append(f"| *the truth itself* | | | | {_f(t['captures']['foot_skate_truth_cm_s'])} | "
               f"{_f(t['simulated']['foot_skate_truth_cm_s'])} | | {_f(t['all']['feet_below_floor_truth_cm'], 3)} | "
               "1 | | | |")
    out.append("\nThe skate means are the runs' (run_happy_001 captured 3 m from the transmitter, run_normal_001): "
               "the foot lock finds few of a run's short contacts, on the actor's own rig as on any (8 and 15-17 "
               "cm/s there); the median over the takes is the typical take's.")
    broken = []
    for key, _, _ in CHARACTERS:
        a = s[key]["all"]
        for k, b in BOUNDS.items():
            if a[k] is not None and a[k] > b:
                broken.append(f"{key} {k} {a[k]:.2f} > {b:g}")
        if a["mpsae_deg"] is not None and own is not None and a["mpsae_deg"] > own + 1.0:
            broken.append(f"{key} MPSAE {a['mpsae_deg']:.2f} more than 1 deg over the actor's own rig ({own:.2f})")
    out.append("\nBounds (issue 14, pose): MPSAE <= 4 deg on every character and within 1 deg of the actor's own "
               "rig, foot skate <= 1 cm/s, feet below the floor <= 0.2 cm, jitter <= 1.5x truth. "
               + ("All met." if not broken else "Not met: " + "; ".join(broken) + "."))
    out.append("\n### Per take (pose, MPSAE deg)\n")
    takes = sorted({(r["set"], r["take"], r["actor"]) for r in result["rows"]})
    out.append("| take | " + " | ".join(k for k, _, _ in CHARACTERS) + " |")
    out.append("|---|" + "---|" * len(CHARACTERS))
    for st, t, a in takes:
        cells = []
        for key, _, _ in CHARACTERS:
            r = [x for x in result["rows"] if (x["set"], x["take"], x["actor"], x["character"], x["mode"])
                 == (st, t, a, key, "pose")]
            cells.append(_f(r[0]["mpsae_deg"]) if r else "-")
        out.append(f"| {t}{'' if a in ('capture', 'clip') else ' (' + a + ')'} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"
