"""Solved motion against ground truth: the metrics of `shared/docs/evaluation.md`.

Conventions of this module:
  * both motions are `skeleton.Motion`s; joints are matched by *role*
    (`character.find_roles` on each skeleton), so the two may be different
    files or joint names of one rig; proportions must agree (a solve is made
    with the truth's own skeleton as the character);
  * world Y up; positions are converted to metres with each skeleton's
    `units_m` and reported in centimetres;
  * frame i of the solve is compared with frame i of the truth; when the
    frame counts differ the common prefix is compared and a warning says so;
  * frames compared: from `from_s` seconds (default 3.0 = the 2 s
    calibration hold plus the 1 s blend of `mocap7 simulate`) to the end;
  * before comparing, the whole solve is moved by ONE rigid transform -- a
    rotation about the vertical (Y) axis plus a translation -- fitted in
    closed form by least squares over all compared joints and frames;
  * the time offset (lag) is searched over +-3 frames: ``lag_frames = d``
    means solved frame t + d matches truth frame t best (d > 0: the solve is
    late). The other metrics are computed at offset 0.

`evaluate(...)` returns a dict with stable keys (see docs/evaluate.md).
"""
from __future__ import annotations

import math

import numpy as np

from .. import quat as Q
from ..errors import CharacterError, DataError, GateError, UsageError
from ..skeleton import Motion, fk_motion

#: Roles compared, in report order (upper arm = shoulder joint, forearm =
#: elbow, hand = wrist, upper leg = hip joint, lower leg = knee, foot = ankle).
COMPARED_ROLES = (
    "hips", "spine", "chest", "neck", "head",
    "left_upper_arm", "right_upper_arm", "left_forearm", "right_forearm",
    "left_hand", "right_hand",
    "left_upper_leg", "right_upper_leg", "left_lower_leg", "right_lower_leg",
    "left_foot", "right_foot", "left_toes", "right_toes",
)

#: Joint groups of the limb errors.
LIMB_GROUPS = {
    "elbow_cm": ("left_forearm", "right_forearm"),
    "knee_cm": ("left_lower_leg", "right_lower_leg"),
    "arms_cm": ("left_forearm", "right_forearm", "left_hand", "right_hand"),
    "legs_cm": ("left_lower_leg", "right_lower_leg", "left_foot", "right_foot"),
}

#: Segments of MPSAE: name -> (from role, to role).
SEGMENTS = {
    "left_upper_arm": ("left_upper_arm", "left_forearm"),
    "right_upper_arm": ("right_upper_arm", "right_forearm"),
    "left_forearm": ("left_forearm", "left_hand"),
    "right_forearm": ("right_forearm", "right_hand"),
    "left_thigh": ("left_upper_leg", "left_lower_leg"),
    "right_thigh": ("right_upper_leg", "right_lower_leg"),
    "left_shank": ("left_lower_leg", "left_foot"),
    "right_shank": ("right_lower_leg", "right_foot"),
    "left_foot": ("left_foot", "left_toes"),
    "right_foot": ("right_foot", "right_toes"),
    "pelvis_chest": ("hips", "chest"),
    "chest_head": ("chest", "head"),
}

#: Limb roles a skeleton must have to be evaluated at all.
_LIMB_ROLES = ("left_forearm", "right_forearm", "left_hand", "right_hand",
               "left_lower_leg", "right_lower_leg", "left_foot", "right_foot")

DEFAULT_FROM_S = 3.0      # calibration hold (2 s) + blend (1 s)
DEFAULT_CALIB_S = 2.0
LAG_SEARCH = 3            # frames, each way
LAG_WINDOW_FRAMES = 18000  # the lag is searched on (at most) the first 18000 compared frames
PLANT_SPEED_M_S = 0.05    # a true ankle slower than this ...
PLANT_HEIGHT_M = 0.05     # ... and within this of its low height is planted
PLANT_LOW_PERCENTILE = 5.0
SKELETON_TOLERANCE = 0.10  # relative bone-length difference that means "another skeleton"

#: Keys `--max` may bound (all "lower is better"; lag_frames by magnitude).
GATE_KEYS = ("mpjpe_cm", "root_mpjpe_cm", "elbow_cm", "knee_cm", "arms_cm", "legs_cm",
             "p95_cm", "mpsae_deg", "rot_err_deg", "jitter", "jitter_ratio",
             "foot_skate_cm_s", "lag_frames", "calib_mpjpe_cm")


# ---------------------------------------------------------------- alignment

def fit_yaw_translation(src: np.ndarray, dst: np.ndarray):
    """Least-squares rotation about +Y plus translation taking src to dst.

    src, dst: (N, 3) corresponding points (metres, Y up).
    Returns (yaw radians, R (3, 3), t (3,)) with dst ~ src @ R.T + t.
    Closed form: centre both clouds; the best yaw maximises
    sum(dst_c . R src_c), i.e. theta = atan2(B, A) with
    A = sum(gx sx + gz sz), B = sum(gx sz - gz sx)."""
    ms = src.mean(axis=0)
    md = dst.mean(axis=0)
    s = src - ms
    d = dst - md
    A = float(np.sum(d[:, 0] * s[:, 0] + d[:, 2] * s[:, 2]))
    B = float(np.sum(d[:, 0] * s[:, 2] - d[:, 2] * s[:, 0]))
    theta = math.atan2(B, A) if (A != 0.0 or B != 0.0) else 0.0
    R = yaw_matrix(theta)
    t = md - R @ ms
    return theta, R, t


def yaw_matrix(theta: float) -> np.ndarray:
    """(3, 3) rotation by theta (radians) about +Y (x -> -z for +90 deg)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# ---------------------------------------------------------------- role matching

def _find_roles(skel, label: str) -> dict:
    from ..character.model import find_roles
    try:
        roles = find_roles(skel, required=False)   # roles absent here are skipped
    except CharacterError as e:
        raise CharacterError(f"{label}: no recognizable limbs ({e})") from None
    missing = [r for r in _LIMB_ROLES if r not in roles]
    if "hips" in roles and missing and len(missing) < len(_LIMB_ROLES):
        raise CharacterError(f"{label}: no {', '.join(missing)} joint (the metrics need both arms and legs)")
    if "hips" not in roles or len(missing) == len(_LIMB_ROLES):
        raise CharacterError(f"{label}: no recognizable limbs (joints {', '.join(skel.names[:6])}"
                             f"{'...' if skel.n > 6 else ''}; expected a humanoid skeleton)")
    return roles


def match_roles(solved_skel, truth_skel, labels=("solved", "truth")):
    """Roles present in both skeletons -> (roles, solved joint idx, truth joint idx)."""
    rs = _find_roles(solved_skel, labels[0])
    rt = _find_roles(truth_skel, labels[1])
    roles = [r for r in COMPARED_ROLES if r in rs and r in rt]
    return roles, np.array([rs[r] for r in roles], dtype=int), np.array([rt[r] for r in roles], dtype=int)


def same_skeleton(a, b) -> bool:
    """Same joints, hierarchy and offsets (so the same bone frames)."""
    if a.names != b.names or not np.array_equal(a.parents, b.parents):
        return False
    oa = a.offsets * a.units_m
    ob = b.offsets * b.units_m
    return bool(np.allclose(oa, ob, atol=1e-3, rtol=1e-3))


def _check_proportions(roles, ps, pt, labels):
    """Raise DataError when matched limb segments differ clearly in length."""
    idx = {r: k for k, r in enumerate(roles)}
    worst = None
    for name in ("left_upper_arm", "right_upper_arm", "left_forearm", "right_forearm",
                 "left_thigh", "right_thigh", "left_shank", "right_shank"):
        a, b = SEGMENTS[name]
        if a not in idx or b not in idx:
            continue
        ls = float(np.median(np.linalg.norm(ps[:, idx[b]] - ps[:, idx[a]], axis=-1)))
        lt = float(np.median(np.linalg.norm(pt[:, idx[b]] - pt[:, idx[a]], axis=-1)))
        rel = abs(ls - lt) / max(lt, 1e-6)
        if rel > SKELETON_TOLERANCE and abs(ls - lt) > 0.02 and (worst is None or rel > worst[0]):
            worst = (rel, name, ls, lt)
    if worst is not None:
        _, name, ls, lt = worst
        raise DataError(f"{labels[0]} and {labels[1]} have different skeletons "
                        f"({name.replace('_', ' ')} {ls * 100:.1f} cm vs {lt * 100:.1f} cm); "
                        f"evaluate compares a solve made with the truth's own skeleton")


# ---------------------------------------------------------------- metrics

def _dist(a, b):
    return np.linalg.norm(a - b, axis=-1)


def _mean_or_none(x):
    x = np.asarray(x, dtype=float)
    return float(np.mean(x)) if x.size else None


def geodesic(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (radians) of the rotation between quaternions a and b (..., 4):
    4 atan2(|a - b|, |a + b|) on the same hemisphere (exactly 0 when a == b)."""
    a = Q.normalize(a)
    b = Q.normalize(b)
    b = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -b, b)
    return 4.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))


def jitter(p: np.ndarray, fps: float) -> float | None:
    """Mean over frames and joints of |p[t+3] - 3p[t+2] + 3p[t+1] - p[t]| * fps^3.

    p: (F, J, 3) metres -> m/s^3 (None with fewer than 4 frames)."""
    if p.shape[0] < 4:
        return None
    d3 = p[3:] - 3.0 * p[2:-1] + 3.0 * p[1:-2] - p[:-3]
    return float(np.mean(np.linalg.norm(d3, axis=-1)) * fps ** 3)


def planted(p_ankle: np.ndarray, fps: float) -> np.ndarray:
    """(F, A, 3) true ankle positions (metres, Y up) -> (F, A) bool planted:
    3-D speed < 5 cm/s and height within 5 cm of the ankle's 5th-percentile height."""
    if p_ankle.shape[0] < 2:
        return np.zeros(p_ankle.shape[:2], dtype=bool)
    v = np.linalg.norm(np.gradient(p_ankle, axis=0), axis=-1) * fps
    h = p_ankle[..., 1]
    low = np.percentile(h, PLANT_LOW_PERCENTILE, axis=0)
    return (v < PLANT_SPEED_M_S) & (h <= low + PLANT_HEIGHT_M)


def foot_skate(p_ankle: np.ndarray, plant: np.ndarray, fps: float) -> float | None:
    """Mean horizontal speed (cm/s) of ankles (F, A, 3 metres) over planted frames."""
    if p_ankle.shape[0] < 2 or not plant.any():
        return None
    v = np.gradient(p_ankle[..., [0, 2]], axis=0) * fps
    return float(np.mean(np.linalg.norm(v, axis=-1)[plant]) * 100.0)


def _lag_search(ps, pt, a, n_s, n_t, max_lag=LAG_SEARCH):
    """MPJPE (cm) for solved frame t + d against truth frame t, d in -max_lag..max_lag
    (each offset aligned on its own), over at most LAG_WINDOW_FRAMES frames from a."""
    out = {}
    for d in range(-max_lag, max_lag + 1):
        lo = max(a, -d)
        hi = min(n_t, n_s - d, a + LAG_WINDOW_FRAMES)
        if hi - lo < 1:
            continue
        s = ps[lo + d:hi + d].reshape(-1, 3)
        g = pt[lo:hi].reshape(-1, 3)
        _, R, t = fit_yaw_translation(s, g)
        out[d] = float(np.mean(_dist(s @ R.T + t, g)) * 100.0)
    return out


def evaluate(solved: Motion, truth: Motion, from_s: float | None = None, skip_s: float | None = None,
             calib_s: float = DEFAULT_CALIB_S, labels=("solved", "truth"), strict: bool = True) -> dict:
    """All metrics of evaluation.md for `solved` against `truth`.

    solved, truth: Motions (any units, Y up), frame i against frame i.
    from_s: first compared time in seconds (default 3.0); `skip_s` is an alias.
    calib_s: length of the calibration hold (frames [0, calib_s) give
    calib_mpjpe_cm, through the same alignment).
    labels: names used in messages (file names in the CLI).
    strict: refuse skeletons whose limb lengths differ by > 10 %.
    Returns a JSON-ready dict (cm, degrees, m/s^3, cm/s; None where a
    metric does not apply)."""
    if from_s is None:
        from_s = skip_s if skip_s is not None else DEFAULT_FROM_S
    if not (from_s >= 0 and math.isfinite(from_s)):
        raise UsageError(f"--from must be a time >= 0 in seconds, got {from_s}")
    fps_s, fps_t = solved.fps, truth.fps
    if abs(fps_s - fps_t) > 0.01 * fps_t:
        raise DataError(f"{labels[0]} runs at {fps_s:.4g} frames/s but {labels[1]} at {fps_t:.4g}: "
                        f"resample the solve to the truth's rate first")
    fps = fps_t
    roles, js, jt = match_roles(solved.skeleton, truth.skeleton, labels)
    warnings = []
    n_s, n_t = solved.frames, truth.frames
    n = min(n_s, n_t)
    if n_s != n_t:
        warnings.append(f"frame counts differ ({labels[0]} {n_s}, {labels[1]} {n_t}): "
                        f"compared the first {n}")
    a = int(round(from_s * fps))
    if a >= n:
        raise DataError(f"nothing to compare after {from_s:g} s: the common part of the clips "
                        f"is {n / fps:.2f} s ({n} frames)")

    gs_all, ps_all = fk_motion(solved)
    gt_all, pt_all = fk_motion(truth)
    ps_full = ps_all[:, js] * solved.skeleton.units_m     # (Fs, R, 3) metres
    pt_full = pt_all[:, jt] * truth.skeleton.units_m
    for lab, arr in ((labels[0], ps_full), (labels[1], pt_full)):
        bad = ~np.isfinite(arr).all(axis=(1, 2))
        if bad.any():
            raise DataError(f"{lab}: frame {int(np.argmax(bad))} has values that are not finite numbers")
    if strict:
        _check_proportions(roles, ps_full[:n], pt_full[:n], labels)

    ps = ps_full[:n]
    pt = pt_full[:n]
    yaw, R, t = fit_yaw_translation(ps[a:].reshape(-1, 3), pt[a:].reshape(-1, 3))
    pa = ps @ R.T + t                                      # aligned solve (n, R, 3)
    s, g = pa[a:], pt[a:]
    d = _dist(s, g)                                        # (F, R) metres
    ridx = {r: k for k, r in enumerate(roles)}

    res: dict = {}
    res["mpjpe_cm"] = float(np.mean(d) * 100.0)
    if "hips" in ridx:
        h = ridx["hips"]
        rel = _dist(s - s[:, h:h + 1], g - g[:, h:h + 1])
        others = [k for k in range(len(roles)) if k != h]
        res["root_mpjpe_cm"] = float(np.mean(rel[:, others]) * 100.0) if others else None
    else:
        res["root_mpjpe_cm"] = None
    for key, group in LIMB_GROUPS.items():
        ks = [ridx[r] for r in group if r in ridx]
        res[key] = float(np.mean(d[:, ks]) * 100.0) if ks else None
    res["p95_cm"] = float(np.percentile(d, 95.0) * 100.0)
    res["mpjpe_per_joint_cm"] = {r: float(np.mean(d[:, k]) * 100.0) for r, k in ridx.items()}

    seg = {}
    for name, (ra, rb) in SEGMENTS.items():
        if ra in ridx and rb in ridx:
            us = s[:, ridx[rb]] - s[:, ridx[ra]]
            ug = g[:, ridx[rb]] - g[:, ridx[ra]]
            seg[name] = np.degrees(np.arctan2(np.linalg.norm(np.cross(us, ug), axis=-1),
                                              np.sum(us * ug, axis=-1)))
    res["mpsae_deg"] = float(np.mean(np.stack(list(seg.values())))) if seg else None
    res["mpsae_per_segment_deg"] = {k: float(np.mean(v)) for k, v in seg.items()}

    if same_skeleton(solved.skeleton, truth.skeleton):
        qa = Q.from_matrix(R)
        grs = Q.mul(qa, gs_all[a:n][:, js])
        grt = gt_all[a:n][:, jt]
        ang = np.degrees(geodesic(grs, grt))
        per = {r: float(np.mean(ang[:, k])) for r, k in ridx.items()}
        res["rot_err_deg"] = float(np.mean(ang))
        res["rot_err_per_joint_deg"] = per
    else:
        res["rot_err_deg"] = None
        res["rot_err_per_joint_deg"] = None
        warnings.append("skeletons are not identical: rotation errors not computed")

    res["jitter"] = jitter(s, fps)
    res["jitter_truth"] = jitter(g, fps)
    res["jitter_ratio"] = (res["jitter"] / res["jitter_truth"]
                           if res["jitter"] is not None and res["jitter_truth"] else None)

    ank = [ridx[r] for r in ("left_foot", "right_foot") if r in ridx]
    if ank:
        plant = planted(g[:, ank], fps)
        res["foot_skate_cm_s"] = foot_skate(s[:, ank], plant, fps)
        res["foot_skate_truth_cm_s"] = foot_skate(g[:, ank], plant, fps)
        res["planted_frames"] = int(plant.sum())
    else:
        res["foot_skate_cm_s"] = res["foot_skate_truth_cm_s"] = None
        res["planted_frames"] = 0

    lags = _lag_search(ps_full, pt_full[:n_t], a, n_s, n_t)
    best = min(lags, key=lambda k: (round(lags[k], 9), abs(k), k))
    res["lag_frames"] = int(best)
    res["lag_mpjpe_cm"] = {str(k): v for k, v in sorted(lags.items())}
    if best != 0:
        warnings.append(f"the solve is offset by {best:+d} frames against the truth")

    c = min(int(round(calib_s * fps)), n)
    res["calib_mpjpe_cm"] = float(np.mean(_dist(pa[:c], pt[:c])) * 100.0) if c > 0 else None

    res["frames_solved"] = int(n_s)
    res["frames_truth"] = int(n_t)
    res["frames_compared"] = int(n - a)
    res["from_s"] = float(from_s)
    res["fps"] = float(fps)
    res["joints"] = list(roles)
    res["alignment"] = {"yaw_deg": float(np.degrees(yaw)), "translation_cm": [float(x) * 100.0 for x in t]}
    res["warnings"] = warnings
    return res


# ---------------------------------------------------------------- on another character

#: Segments of the retarget MPSAE: the body's without ankle -> toes (that
#: direction follows the character's own foot shape).
RETARGET_SEGMENTS = tuple(k for k in SEGMENTS if not k.endswith("_foot"))

#: Hand contacts of the retarget metrics: name -> (role, role, metres): the
#: frames where the truth's two joints are nearer than that.
CONTACT_PAIRS = {
    "hand_hand": ("left_hand", "right_hand", 0.15),
    "left_hand_head": ("left_hand", "head", 0.20),
    "right_hand_head": ("right_hand", "head", 0.20),
}


def bone_path_m(skel, a: int, b: int) -> float:
    """Length (metres) of the bones on the path from joint a to joint b
    (through their common ancestor): the sum of the offsets' lengths."""
    ca, cb = skel.chain(a), skel.chain(b)
    k = 0
    while k < min(len(ca), len(cb)) and ca[k] == cb[k]:
        k += 1
    joints = ca[k:] + cb[k:]
    return float(np.sum(np.linalg.norm(skel.offsets[joints], axis=-1)) * skel.units_m)


def head_to_ankle_m(skel, roles: dict) -> float:
    """The skeleton's size for comparing characters: the bones from the head
    to each ankle, mean of the two sides (metres)."""
    return float(np.mean([bone_path_m(skel, roles["head"], roles[f"{s}_foot"]) for s in ("left", "right")]))


def fit_yaw_directions(src: np.ndarray, dst: np.ndarray) -> float:
    """The rotation about +Y (radians, as yaw_matrix) that best turns the
    directions src (N, 3) onto dst (N, 3) (least squares, closed form; as
    fit_yaw_translation without the centring)."""
    A = float(np.sum(dst[:, 0] * src[:, 0] + dst[:, 2] * src[:, 2]))
    B = float(np.sum(dst[:, 0] * src[:, 2] - dst[:, 2] * src[:, 0]))
    return math.atan2(B, A) if (A != 0.0 or B != 0.0) else 0.0


def feet_below_floor_cm(p: np.ndarray, hold: int, a: int) -> float | None:
    """Mean over frames a.. of the deepest of the joints p (F, K, 3, metres;
    ankles and toes) under its own median height in frames [0, hold) (the
    calibration hold), in cm (None without a hold or compared frames)."""
    if hold < 1 or a >= p.shape[0] or p.shape[1] == 0:
        return None
    ref = np.median(p[:hold, :, 1], axis=0)
    depth = np.maximum(ref - p[a:, :, 1], 0.0).max(axis=1)
    return float(np.mean(depth) * 100.0)


def evaluate_retarget(solved: Motion, truth: Motion, solved_roles: dict | None = None,
                      truth_roles: dict | None = None, from_s: float | None = None,
                      calib_s: float = DEFAULT_CALIB_S, labels=("solved", "truth")) -> dict:
    """The metrics of a solve on another character (evaluation.md, "On
    another character"): what carries over is the pose, not the positions.

    The solve is compared at the truth's scale: its positions times
    head_to_ankle_m(truth) / head_to_ankle_m(solved) (1 for the same
    skeleton). Joints by role (solved_roles / truth_roles: role -> joint
    index, e.g. a Character's roles; default: found by name). Frames from
    from_s (default 3.0 s) as in `evaluate`; the calibration hold is
    [0, calib_s). One rotation about +Y, fitted on the segments' directions,
    turns the solve to the truth (translations do not matter here).

    Keys: mpsae_deg (RETARGET_SEGMENTS), mpsae_per_segment_deg, scale,
    foot_skate_cm_s (the solved ankles' horizontal speed where the true ones
    are planted, as in `evaluate`) and foot_skate_truth_cm_s,
    feet_below_floor_cm (feet_below_floor_cm of the ankles and toes) and
    its _truth, jitter_ratio (at the truth's scale, the joints of both),
    hand_contact_cm (mean |solved - true| distance of CONTACT_PAIRS over the
    frames the truth's pair is in contact; None without any),
    hand_contact_per_pair_cm, hand_contact_frames, frames_compared, yaw_deg."""
    if from_s is None:
        from_s = DEFAULT_FROM_S
    if not (from_s >= 0 and math.isfinite(from_s)):
        raise UsageError(f"--from must be a time >= 0 in seconds, got {from_s}")
    if abs(solved.fps - truth.fps) > 0.01 * truth.fps:
        raise DataError(f"{labels[0]} runs at {solved.fps:.4g} frames/s but {labels[1]} at {truth.fps:.4g}: "
                        f"resample the solve to the truth's rate first")
    fps = truth.fps
    rs = dict(solved_roles) if solved_roles is not None else _find_roles(solved.skeleton, labels[0])
    rt = dict(truth_roles) if truth_roles is not None else _find_roles(truth.skeleton, labels[1])
    for lab, r in ((labels[0], rs), (labels[1], rt)):
        missing = [x for x in ("head",) + _LIMB_ROLES if x not in r]
        if missing:
            raise CharacterError(f"{lab}: no {', '.join(missing)} joint (the metrics need both arms and legs)")
    n = min(solved.frames, truth.frames)
    a = int(round(from_s * fps))
    if a >= n:
        raise DataError(f"nothing to compare after {from_s:g} s: the common part of the clips "
                        f"is {n / fps:.2f} s ({n} frames)")
    scale = head_to_ankle_m(truth.skeleton, rt) / max(head_to_ankle_m(solved.skeleton, rs), 1e-9)
    _, ps_all = fk_motion(Motion(solved.skeleton, solved.rotations[:n], solved.translations[:n], solved.frame_time))
    _, pt_all = fk_motion(Motion(truth.skeleton, truth.rotations[:n], truth.translations[:n], truth.frame_time))
    ps_all = ps_all * (solved.skeleton.units_m * scale)
    pt_all = pt_all * truth.skeleton.units_m
    for lab, arr in ((labels[0], ps_all), (labels[1], pt_all)):
        bad = ~np.isfinite(arr).all(axis=(1, 2))
        if bad.any():
            raise DataError(f"{lab}: frame {int(np.argmax(bad))} has values that are not finite numbers")

    def joint(p, r, role):
        return p[:, r[role]]

    segs = [k for k in RETARGET_SEGMENTS if all(x in rs and x in rt for x in SEGMENTS[k])]
    us = {k: joint(ps_all, rs, SEGMENTS[k][1])[a:] - joint(ps_all, rs, SEGMENTS[k][0])[a:] for k in segs}
    ug = {k: joint(pt_all, rt, SEGMENTS[k][1])[a:] - joint(pt_all, rt, SEGMENTS[k][0])[a:] for k in segs}
    unit = lambda v: v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)   # noqa: E731
    yaw = fit_yaw_directions(np.concatenate([unit(us[k]) for k in segs]),
                             np.concatenate([unit(ug[k]) for k in segs]))
    R = yaw_matrix(yaw)
    seg = {}
    for k in segs:
        s_, g_ = us[k] @ R.T, ug[k]
        seg[k] = np.degrees(np.arctan2(np.linalg.norm(np.cross(s_, g_), axis=-1), np.sum(s_ * g_, axis=-1)))
    res: dict = {"scale": float(scale), "yaw_deg": float(np.degrees(yaw))}
    res["mpsae_deg"] = float(np.mean(np.stack(list(seg.values()))))
    res["mpsae_per_segment_deg"] = {k: float(np.mean(v)) for k, v in seg.items()}

    ank_s = np.stack([joint(ps_all, rs, f"{x}_foot") for x in ("left", "right")], axis=1)
    ank_t = np.stack([joint(pt_all, rt, f"{x}_foot") for x in ("left", "right")], axis=1)
    plant = planted(ank_t[a:], fps)
    res["foot_skate_cm_s"] = foot_skate(ank_s[a:], plant, fps)
    res["foot_skate_truth_cm_s"] = foot_skate(ank_t[a:], plant, fps)
    hold = min(int(round(calib_s * fps)), n)
    for key, p, r in (("feet_below_floor_cm", ps_all, rs), ("feet_below_floor_truth_cm", pt_all, rt)):
        feet = [r[f"{x}_{k}"] for x in ("left", "right") for k in ("foot", "toes") if f"{x}_{k}" in r]
        res[key] = feet_below_floor_cm(p[:, feet], hold, a)

    common = [x for x in COMPARED_ROLES if x in rs and x in rt]
    js_, jt_ = [rs[x] for x in common], [rt[x] for x in common]
    res["jitter"] = jitter(ps_all[a:, js_], fps)
    res["jitter_truth"] = jitter(pt_all[a:, jt_], fps)
    res["jitter_ratio"] = (res["jitter"] / res["jitter_truth"]
                           if res["jitter"] is not None and res["jitter_truth"] else None)

    errs, per, frames = [], {}, {}
    for name, (ra, rb, thr) in CONTACT_PAIRS.items():
        dt = _dist(joint(pt_all, rt, ra), joint(pt_all, rt, rb))[a:]
        ds = _dist(joint(ps_all, rs, ra), joint(ps_all, rs, rb))[a:]
        on = dt < thr
        frames[name] = int(on.sum())
        if on.any():
            e = np.abs(ds[on] - dt[on]) * 100.0
            per[name] = float(np.mean(e))
            errs.append(e)
    res["hand_contact_cm"] = float(np.mean(np.concatenate(errs))) if errs else None
    res["hand_contact_per_pair_cm"] = per
    res["hand_contact_frames"] = frames
    res["frames_compared"] = int(n - a)
    res["from_s"] = float(from_s)
    return res


def evaluate_files(solved_path: str, truth_path: str, **kw) -> dict:
    """`evaluate` on two BVH files (labels are the paths)."""
    from ..formats import bvh
    solved = bvh.load(solved_path)
    truth = bvh.load(truth_path)
    kw.setdefault("labels", (solved_path, truth_path))
    return evaluate(solved, truth, **kw)


# ---------------------------------------------------------------- gates and text

def parse_bounds(items) -> dict:
    """["mpjpe_cm=5", "lag_frames=0"] -> {"mpjpe_cm": 5.0, "lag_frames": 0.0}."""
    out = {}
    for it in items or ():
        key, sep, val = str(it).partition("=")
        key = key.strip()
        if not sep or not key:
            raise UsageError(f"--max expects METRIC=VALUE, got {it!r}")
        if key not in GATE_KEYS:
            raise UsageError(f"--max: unknown metric {key!r} (one of {', '.join(GATE_KEYS)})")
        try:
            v = float(val)
        except ValueError:
            raise UsageError(f"--max {key}: {val!r} is not a number") from None
        if not math.isfinite(v):
            raise UsageError(f"--max {key}: {val!r} is not a finite number")
        out[key] = v
    return out


def broken_bounds(metrics: dict, bounds: dict) -> list[str]:
    """The bounds a metrics dict breaks, as 'key value > bound' strings
    (lag_frames by magnitude). A metric that could not be computed (None)
    breaks its bound: a gate cannot pass on what it could not measure."""
    out = []
    for k, lim in bounds.items():
        v = metrics.get(k)
        if v is None:
            out.append(f"{k} n/a (bound {lim:g})")
            continue
        vv = abs(v) if k == "lag_frames" else v
        if vv > lim:
            out.append(f"{k} {v:.4g} > {lim:g}")
    return out


def check_bounds(result: dict, bounds: dict) -> None:
    """Raise GateError naming the broken bounds (see broken_bounds)."""
    broken = broken_bounds(result, bounds)
    if broken:
        raise GateError("bound broken: " + "; ".join(broken))


def format_text(res: dict) -> str:
    """A short human-readable report."""
    def f(v, unit="", nd=2):
        return "n/a" if v is None else f"{v:.{nd}f}{unit}"
    lines = [
        f"frames            {res['frames_solved']} solved, {res['frames_truth']} truth, "
        f"{res['frames_compared']} compared from {res['from_s']:g} s",
        f"MPJPE             {f(res['mpjpe_cm'], ' cm')}   root-relative {f(res['root_mpjpe_cm'], ' cm')}"
        f"   p95 {f(res['p95_cm'], ' cm')}",
        f"limbs             elbows {f(res['elbow_cm'], ' cm')}  knees {f(res['knee_cm'], ' cm')}  "
        f"arms {f(res['arms_cm'], ' cm')}  legs {f(res['legs_cm'], ' cm')}",
        f"MPSAE             {f(res['mpsae_deg'], ' deg')}",
        f"rotation error    {f(res['rot_err_deg'], ' deg')}",
        f"jitter            {f(res['jitter'], ' m/s^3', 1)} (truth {f(res['jitter_truth'], ' m/s^3', 1)}, "
        f"ratio {f(res['jitter_ratio'])})",
        f"foot skating      {f(res['foot_skate_cm_s'], ' cm/s')} (truth {f(res['foot_skate_truth_cm_s'], ' cm/s')})",
        f"lag               {res['lag_frames']:+d} frames",
        f"calibration hold  {f(res['calib_mpjpe_cm'], ' cm')}",
        f"alignment         yaw {res['alignment']['yaw_deg']:.2f} deg",
    ]
    for w in res.get("warnings", []):
        lines.append(f"warning: {w}")
    return "\n".join(lines) + "\n"
