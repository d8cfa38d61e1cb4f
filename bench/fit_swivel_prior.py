"""Fit the elbow's swivel prior (mocap7/swivel_prior.py) on real motion capture.

    .venv/bin/python bench/fit_swivel_prior.py [--shared ../shared] [--check]

Reads the Bandai-Namco clips in shared/data/bandai-namco-1, leaves out every
clip the accuracy bench evaluates on (bench/accuracy.py's simulated clips
and the clips behind shared/data/captures) and every other take of the same
content and style (walk_proud_001 goes out with walk_proud_002), and fits
the regression of the elbow's direction on the hand's place and turn in the
chest's frame from the clips' own joints. Frames are weighed by how far the
elbow is off the shoulder-wrist axis (a straight arm has no direction to
learn; the weight is that distance over the upper arm's length).
Writes mocap7/data/swivel_prior.json; --check only reports, on the fitted
and on the left-out clips: the mean elbow error (cm) when the elbow is put
where the prior alone says.
"""
from __future__ import annotations

import argparse
import datetime
import glob
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

OUT = os.path.join(ROOT, "mocap7", "data", "swivel_prior.json")


def _content(name: str) -> str:
    """'walk_proud_002' -> 'walk_proud' (the content and style of a take)."""
    return name.rsplit("_", 1)[0]


def held_out(shared: str) -> set[str]:
    """The contents the accuracy bench and the regression fixtures evaluate on."""
    from accuracy import CLIPS
    caps = glob.glob(os.path.join(shared, "data", "captures", "*.fob"))
    names = list(CLIPS) + [os.path.basename(c)[len("dataset-1_"):-len(".fob")] for c in caps]
    # the regression fixtures (fixtures/NAME.expect.json: NAME is a content and style)
    fixtures = [os.path.basename(f)[:-len(".expect.json")]
                for f in glob.glob(os.path.join(ROOT, "fixtures", "*.expect.json"))]
    return {_content(n) for n in names} | set(fixtures)


def arm_samples(path: str, character=None):
    """(phi (N, 44), target (N, 3), weight (N,), elbow data) of both arms of a clip."""
    from mocap7 import bvh, quat as Q
    from mocap7 import swivel_prior as SP
    from mocap7.character import character_from_skeleton
    from mocap7.skeleton import fk_motion
    from mocap7.solve import BEND_MOTION, _tpose_m

    m = bvh.load(path)
    ch = character or character_from_skeleton(m.skeleton, motion=m)
    grot_T, gpos_T = _tpose_m(ch)
    g, p = fk_motion(m)
    p = p * m.skeleton.units_m
    r = ch.roles
    D_c = Q.mul(g[:, r["chest"]], Q.conj(grot_T[r["chest"]]))
    out = []
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        a, b, c = r[f"{side}_upper_arm"], r[f"{side}_forearm"], r[f"{side}_hand"]
        L1 = float(np.linalg.norm(gpos_T[b] - gpos_T[a]))
        L2 = float(np.linalg.norm(gpos_T[c] - gpos_T[b]))
        d1 = (gpos_T[b] - gpos_T[a]) / L1
        d2 = (gpos_T[c] - gpos_T[b]) / L2
        hinge = np.cross(d1, BEND_MOTION["arm"])
        hinge /= np.linalg.norm(hinge)
        D_hand = Q.mul(g[:, c], Q.conj(grot_T[c]))
        phi = SP.arm_features(D_c, p[:, a], p[:, c], D_hand, L1 + L2, d2, hinge, sgn)
        u = p[:, c] - p[:, a]
        u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
        e = p[:, b] - p[:, a]
        e = e - np.sum(e * u, axis=-1, keepdims=True) * u
        off = np.linalg.norm(e, axis=-1)
        t = Q.inv_rotate(D_c, e / np.maximum(off, 1e-12)[:, None])
        if sgn < 0:
            t = t * SP.MIRROR
        out.append(dict(phi=phi, target=t, weight=off / L1, off=off, D_c=D_c, side=sgn))
    return out


def prior_error_cm(W, samples) -> float:
    """Mean elbow error (cm) with the elbow put in the prior's direction."""
    from mocap7 import swivel_prior as SP
    errs = []
    for s in samples:
        pr = SP.predict(W, s["phi"], s["D_c"], s["side"])
        # the elbow's offset from the axis: off * direction; the prior's direction in the world
        from mocap7 import quat as Q
        t = Q.rotate(s["D_c"], s["target"] * (1.0 if s["side"] > 0 else SP.MIRROR))
        d = pr / np.maximum(np.linalg.norm(pr, axis=-1, keepdims=True), 1e-12)
        errs.append(np.mean(s["off"] * np.linalg.norm(d - t, axis=-1)))
    return float(np.mean(errs) * 100.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", default=os.path.join(ROOT, "..", "shared"))
    ap.add_argument("--check", action="store_true", help="report only; do not write the model")
    a = ap.parse_args(argv)
    from mocap7 import bvh
    from mocap7 import swivel_prior as SP
    from mocap7.character import character_from_skeleton

    files = sorted(glob.glob(os.path.join(a.shared, "data", "bandai-namco-1", "*.bvh")))
    if not files:
        print(f"fit_swivel_prior: no clips in {a.shared}/data/bandai-namco-1", file=sys.stderr)
        return 1
    out_contents = held_out(a.shared)
    first = bvh.load(files[0])
    ch = character_from_skeleton(first.skeleton, motion=first)
    fit_s, test_s, used = [], [], []
    for f in files:
        name = os.path.basename(f)[len("dataset-1_"):-len(".bvh")]
        s = arm_samples(f, ch)
        if _content(name) in out_contents:
            test_s += s
        else:
            fit_s += s
            used.append(name)
    phi = np.concatenate([s["phi"] for s in fit_s])
    W = SP.fit(phi, np.concatenate([s["target"] for s in fit_s]), np.concatenate([s["weight"] for s in fit_s]))
    e_fit, e_test = prior_error_cm(W, fit_s), prior_error_cm(W, test_s)
    print(f"fitted on {len(used)} clips ({len(phi)} arm frames); left out {len(test_s) // 2} clips "
          f"of {len(out_contents)} evaluated contents")
    print(f"elbow error with the prior alone: fitted clips {e_fit:.2f} cm, left-out clips {e_test:.2f} cm")
    if a.check:
        return 0
    doc = {
        "what": "mocap7 elbow swivel prior: elbow direction from the hand's place and turn in the chest frame "
                "(see mocap7/swivel_prior.py)",
        "features": "h monomials to degree 3 (20), f, n (6), f*h_i, n*h_i (18)",
        "fitted_by": "bench/fit_swivel_prior.py",
        "fitted_on": {"source": "shared/data/bandai-namco-1", "clips": len(used), "arm_frames": int(len(phi)),
                      "left_out_contents": sorted(out_contents),
                      "elbow_error_cm": {"fitted": round(e_fit, 3), "left_out": round(e_test, 3)},
                      "date": datetime.date.today().isoformat()},
        "coefficients": np.round(W, 6).tolist(),
    }
    from mocap7.fileio import atomic_output
    with atomic_output(OUT) as fh:
        fh.write((json.dumps(doc, indent=1) + "\n").encode())
    print(f"wrote {os.path.relpath(OUT, ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
