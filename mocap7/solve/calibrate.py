"""Calibration: the world frame, the sensors' mounts on their bones, the
actor's measures, from the T-pose hold and from the feet over the take.

Conventions:
  * input: cleaned `SensorStreams` (metres, transmitter frame, every sample
    filled); a `Character` whose T-pose (`character.tpose`) is the pose the
    actor holds at calibration;
  * the world: Y up, floor at y = 0, actor facing +Z at calibration, left
    hand towards +X, metres: ``p_world = rotate(R_wt, p_tx) + t_wt``,
    ``q_world = R_wt * q_tx``;
  * a mount: the sensor's rotation and offset on its bone:
    ``q_bone = q_sensor_world * conj(mount_rot)`` and
    ``p_joint = p_sensor_world - rotate(q_bone, mount_off)`` (mount_off in
    metres in the bone's frame).
Everything fitted here is a small, printable `Calibration` value.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import quat as Q
from ..errors import CalibrationError, CharacterError, UsageError
from ..take.streams import SensorStreams
from .filters import moving_mean
from .rig import character_floor, tpose_m

# sensor site -> character role of the bone it is strapped to
SITE_BONE = {
    "hip": "hips", "chest": "chest", "head": "head",
    "left_hand": "left_hand", "right_hand": "right_hand",
    "left_foot": "left_foot", "right_foot": "right_foot",
}

# Where each sensor is strapped (docs/hardware.md), as an offset from its
# joint in the world T-pose frame (x: actor's left, y: up, z: forward), in
# metres for a 1.75 m actor (scaled with the actor's height). These are
# priors: the calibration only uses their mean to place the skeleton among
# the sensors, the individual mounts are measured.
SITE_PRIOR = {
    "hip": (0.0, 0.04, -0.11),         # on the back of the pelvis, on the belt
    "chest": (0.0, 0.10, 0.10),        # on the sternum
    "head": (0.0, 0.11, -0.04),        # on top of the head, towards the back
    "left_hand": (0.05, 0.03, 0.0),    # on the back of the hand
    "right_hand": (-0.05, 0.03, 0.0),
    "left_foot": (0.0, 0.06, 0.05),    # on the instep
    "right_foot": (0.0, 0.06, 0.05),
}


# The same strap sites as distances, for a 1.75 m actor: (along the bone's
# axis from its joint, away from that axis). Only the angle around the axis
# varies with how a strap sits, so seven sensors with these two numbers each
# place the skeleton among them (3 unknowns, 14 equations) far better than
# the mean of the offsets above. Axes: hip, chest, head: up; hands: along the
# arm; feet: along the foot towards the toes.
SITE_DISTANCE = {
    "hip": (0.04, 0.11),
    "chest": (0.10, 0.10),
    "head": (0.11, 0.04),
    "left_hand": (0.05, 0.03),
    "right_hand": (0.05, 0.03),
    "left_foot": (0.027, 0.075),
    "right_foot": (0.027, 0.075),
}
SITE_SIGMA = (0.01, 0.015)   # metres: how well straps keep to those distances


DISTORTION_CM_PER_M2 = 0.45   # how far a magnetic tracker's field bends positions at range r: ~0.45 cm * r^2


def blend_with_site(off: np.ndarray, axis: np.ndarray, site: str, scale: float, r_m: float) -> np.ndarray:
    """A measured sensor offset (world T-pose frame, metres) with its
    distances along and away from the bone axis pulled towards the strap
    site's, by their precisions: the measurement's error grows with the
    square of the range (field distortion), the strap site's is SITE_SIGMA.
    The angle around the axis stays as measured."""
    a0, r0 = np.asarray(SITE_DISTANCE[site]) * scale
    sa, sr = SITE_SIGMA
    sm = 0.002 + DISTORTION_CM_PER_M2 * 0.01 * r_m ** 2
    along = float(off @ axis)
    perp = off - along * axis
    rad = float(np.linalg.norm(perp))
    wa = (1 / sm ** 2) / (1 / sm ** 2 + 1 / sa ** 2)
    wr = (1 / sm ** 2) / (1 / sm ** 2 + 1 / sr ** 2)
    along2 = wa * along + (1 - wa) * a0
    rad2 = wr * rad + (1 - wr) * r0
    return along2 * axis + (perp / rad * rad2 if rad > 1e-6 else 0.0)


@dataclass
class Calibration:
    window: tuple[int, int]
    R_wt: np.ndarray                 # (4,) world-from-transmitter rotation
    t_wt: np.ndarray                 # (3,) metres
    mount_rot: np.ndarray            # (S, 4)
    mount_off: np.ndarray            # (S, 3) metres, bone frame
    sites: tuple[str, ...]
    bones: list[int]                 # joint index per sensor
    actor: dict = field(default_factory=dict)
    ratios: dict = field(default_factory=dict)
    up_source: str = "prior"
    notes: list = field(default_factory=list)

    def to_world(self, pos_tx: np.ndarray, quat_tx: np.ndarray):
        return Q.rotate(self.R_wt, pos_tx) + self.t_wt, Q.mul(self.R_wt, quat_tx)

    def as_dict(self) -> dict:
        return {
            "window_frames": [int(self.window[0]), int(self.window[1])],
            "world_from_transmitter_wxyz": np.round(self.R_wt, 6).tolist(),
            "world_translation_m": np.round(self.t_wt, 4).tolist(),
            "up_source": self.up_source,
            "tilt_deg": float(np.round(np.degrees(np.arccos(np.clip(-Q.rotate(Q.conj(self.R_wt), np.array([0, 1.0, 0]))[2], -1, 1))), 3)),
            "mounts": {s: {"offset_m": np.round(self.mount_off[k], 4).tolist(),
                           "rotation_wxyz": np.round(self.mount_rot[k], 5).tolist()}
                       for k, s in enumerate(self.sites)},
            "actor": {k: (v if isinstance(v, dict) else round(float(v), 4)) for k, v in self.actor.items()},
            "ratios": {k: round(float(v), 4) for k, v in self.ratios.items()},
            "notes": list(self.notes),
        }


# ------------------------------------------------------------------ window

def parse_window(spec: str, rate_hz: float, frames: int) -> tuple[int, int]:
    """'START-END' in seconds -> frame range."""
    try:
        a, b = (float(x) for x in spec.split("-", 1))
    except ValueError:
        raise UsageError(f"--calibration {spec!r}: expected auto, marker or START-END in seconds (e.g. 0-2)") from None
    if not (0 <= a < b):
        raise UsageError(f"--calibration {spec!r}: START must be >= 0 and below END")
    fa, fb = int(round(a * rate_hz)), int(round(b * rate_hz))
    if fa >= frames:
        raise CalibrationError(f"--calibration {spec!r}: starts after the take ends ({frames / rate_hz:.2f} s)")
    return fa, min(fb, frames)


def _runs(mask: np.ndarray, min_len: float) -> list:
    """(start, end) of the runs of True in mask at least min_len long."""
    edges = np.nonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))[0].reshape(-1, 2)
    return [(int(a), int(b)) for a, b in edges if b - a >= min_len]


def find_tpose(pos: np.ndarray, sites, rate_hz: float, min_s: float = 0.6, near: int | None = None) -> tuple[int, int] | None:
    """Auto-detect a T-pose hold: all sensors still, hands spread wide at
    about shoulder height, upright. pos: (F, S, 3) transmitter frame.
    Returns the qualifying window (frames) containing frame `near` (a
    calibration marker) if given and found, else the longest, or None."""
    F = pos.shape[0]
    if F < 3:
        return None
    lh, rh = sites.index("left_hand"), sites.index("right_hand")
    hip, head = sites.index("hip"), sites.index("head")
    feet = [sites.index("left_foot"), sites.index("right_foot")]
    span = np.linalg.norm(pos[:, lh] - pos[:, rh], axis=-1)
    height = np.linalg.norm(pos[:, head] - 0.5 * (pos[:, feet[0]] + pos[:, feet[1]]), axis=-1)
    # arms spread: span at least 80 % of the body height (a T-pose's span ~ height)
    spread = span > 0.8 * height
    # hands at the level of the chest line: hand-to-hand line roughly perpendicular to hip->head
    ax = pos[:, head] - pos[:, hip]
    hv = pos[:, lh] - pos[:, rh]
    cosang = np.abs(np.sum(ax * hv, -1)) / np.maximum(np.linalg.norm(ax, axis=-1) * span, 1e-9)
    level = cosang < 0.3
    # still: every sensor's positions within a 0.5 s window scatter by < 2.5 cm
    # (robust to the tracker's noise, which grows with range); only looked at where the
    # arms are spread and level long enough, with the filter's context around it
    n = max(3, int(round(0.5 * rate_hz)))
    ok = np.zeros(F, dtype=bool)
    for a, b in _runs(spread & level, min_s * rate_hz):
        lo, hi = max(0, a - n), min(F, b + n)
        seg = pos[lo:hi]
        m1 = moving_mean(seg, n)
        m2 = moving_mean(seg * seg, n)
        sd = np.sqrt(np.maximum(np.sum(m2 - m1 * m1, axis=-1), 0.0))   # (frames, S) metres
        ok[a:b] = np.max(sd[a - lo:b - lo], axis=1) < 0.025
    wins = _runs(ok, min_s * rate_hz)
    if near is not None:
        # the hold that contains the marker, or the first one starting within 2 s after it
        for w in wins:
            if w[0] - 2 <= near < w[1] or 0 <= w[0] - near <= 2 * rate_hz:
                return w
    if not wins:
        return None
    return max(wins, key=lambda w: w[1] - w[0])


# ------------------------------------------------------------------ up / heading

def _stances(pos: np.ndarray, quat: np.ndarray, rate_hz: float, v_max=0.12, w_max_deg=40.0, min_len=4):
    """Still segments of one foot sensor: list of (a, b) frame ranges."""
    v = np.linalg.norm(np.gradient(pos, axis=0), axis=-1) * rate_hz
    dq = Q.angle_between(quat[1:], quat[:-1]) * rate_hz
    w = np.degrees(np.concatenate([dq[:1], dq]))
    still = (v < v_max) & (w < w_max_deg)
    edges = np.diff(np.concatenate([[0], still.astype(int), [0]]))
    a = np.nonzero(edges == 1)[0]
    b = np.nonzero(edges == -1)[0]
    return [(int(x), int(y)) for x, y in zip(a, b) if y - x >= min_len]


PRIOR_TILT_RAD = np.radians(2.5)   # the transmitter is levelled by eye: Z down to within a few degrees
FLOOR_SIGMA_M = 0.01               # scatter of a planted foot sensor's height
STANCE_PITCH_RAD = np.radians(3.0)  # how flat "flat" is between two stances


def estimate_up(pos: np.ndarray, quat: np.ndarray, sites, window, rate_hz: float, notes: list):
    """Up (transmitter frame) from the feet over the take, with the
    transmitter's -Z as the prior (it stands roughly level, Z down).

    Evidence, each weighted by its precision (a least-squares problem whose
    solution is the smallest eigenvector of a 3x3 form):
      * the floor: a planted foot's sensor keeps its height, so the stance
        positions of each foot lie on a plane normal to up (strong when the
        actor travels: 1 m of travel and 1 cm of scatter fix up to 0.6 deg);
      * turning: a flat foot at two stances differs by a rotation about the
        vertical, so the rotation axes between stances give up (strong when
        the actor turns);
      * the prior: -Z of the transmitter, good to a few degrees.
    With neither travel nor turns the prior stands."""
    u0 = np.array([0.0, 0.0, -1.0])
    M = (np.eye(3) - np.outer(u0, u0)) / PRIOR_TILT_RAD ** 2
    n_rot, n_pos, spread = 0, 0, 0.0
    for side in ("left_foot", "right_foot"):
        k = sites.index(side)
        segs = _stances(pos[:, k], quat[:, k], rate_hz)
        pts, qs = [], []
        for (s0, s1) in segs:
            m = (s0 + s1) // 2
            lo, hi = max(s0, m - 3), min(s1, m + 4)
            qs.append(Q.normalize(np.mean(Q.unroll(quat[lo:hi, k]), axis=0)))
            pts.append(np.median(pos[lo:hi, k], axis=0))
        if len(pts) >= 2:
            P = np.array(pts)
            D = P - P.mean(axis=0)
            M += np.einsum("ni,nj->ij", D, D) / FLOOR_SIGMA_M ** 2
            n_pos += len(pts)
            spread = max(spread, float(np.max(np.linalg.norm(D, axis=-1))))
        # rotations between consecutive stances (and to the first)
        for i in range(1, len(qs)):
            for ref in {0, i - 1}:
                rel = Q.mul(qs[i], Q.conj(qs[ref]))
                rel = rel if rel[0] >= 0 else -rel
                v = rel[1:]
                sh = np.linalg.norm(v)          # sin(angle / 2)
                if sh < np.sin(np.radians(10) / 2):
                    continue
                a_ = v / sh
                w = (2 * sh) ** 2 / STANCE_PITCH_RAD ** 2 / 4
                M -= w * np.outer(a_, a_)
                M += w * np.eye(3)
                n_rot += 1
    _, V = np.linalg.eigh(M)
    up = V[:, 0]
    if up @ u0 < 0:
        up = -up
    src = "feet" if (n_rot or spread > 0.3) else "prior"
    notes.append(f"up from {n_rot} stance rotations and {n_pos} stance positions (spread {spread:.2f} m), "
                 f"{np.degrees(np.arccos(np.clip(up @ u0, -1, 1))):.2f} deg from the transmitter's -Z")
    return up / np.linalg.norm(up), src


def world_frame(cal_pos: np.ndarray, sites, up: np.ndarray) -> np.ndarray:
    """R_wt from up and the T-pose's left-right hand line. cal_pos: (S, 3)."""
    lat = cal_pos[sites.index("left_hand")] - cal_pos[sites.index("right_hand")]
    lat = lat - (lat @ up) * up
    if np.linalg.norm(lat) < 0.3:
        raise CalibrationError("calibration pose: the hands are not spread (is the actor in a T-pose?)")
    x = lat / np.linalg.norm(lat)
    z = np.cross(x, up)
    M = np.stack([x, up, z])  # rows: world axes in transmitter coordinates
    return Q.from_matrix(M)


# ------------------------------------------------------------------ actor proportions

CHAINS = ("leg", "arm", "spine")
RATIO_PRIOR_SIGMA = 0.15      # actor/character ratios are near 1 unless the data says otherwise
FIT_TRUST_SIGMA = 3.0         # an actor fit worse than this (rms of the strap sites' residuals) measures no proportions
RATIO_SNAP = 0.12             # at most 12 %: the character's own proportions (the sensors cannot tell finer:
                              # field distortion far from the transmitter bends a T-pose by several cm)


def snap_tolerance(range_m: float) -> float:
    """(retarget, issue 14) How far apart measured chain ratios of a body
    that is not the character's own may be and still mean one: 2.5 % +
    0.25 % r^2 at the hold's mean range r (m) from the transmitter (the
    shared captures on their own skeleton measure within 1.5 % to 2 m and
    3 % at 3 m on most; a chain snapped that is not the actor's costs its
    limb's angles: legs 0.93x the character's, snapped at 3 m, 10 deg)."""
    return float(np.clip(0.025 + 0.0025 * range_m ** 2, 0.025, RATIO_SNAP))


def chain_of_joints(skel, roles: dict) -> np.ndarray:
    """Chain index (0 leg, 1 arm, 2 spine) of each joint's bone (parent -> joint).

    Leg: the root down to the hips (the hips' height) and the leg bones; arm:
    the upper arm and forearm bones (their lengths end at the forearm and hand
    joints); spine: the rest (spine, neck, head, clavicles). Joints without a
    role take their parent's chain."""
    J = skel.n
    leg = {roles.get(f"{s}_{r}") for s in ("left", "right") for r in ("upper_leg", "lower_leg", "foot", "toes")}
    arm = {roles.get(f"{s}_{r}") for s in ("left", "right") for r in ("forearm", "hand")}
    hips = roles["hips"]
    up_to_hips = set(skel.chain(hips))
    role_joints = set(roles.values())
    out = np.full(J, 2, dtype=int)
    for j in range(J):
        if j in up_to_hips or j in leg:
            out[j] = 0
        elif j in arm:
            out[j] = 1
        elif j not in role_joints and skel.parents[j] >= 0:
            p = skel.parents[j]
            # hand/foot children (fingers, toes' ends) scale with their limb
            out[j] = out[p] if p not in up_to_hips else 2
    return out


def chain_matrix(gpos_T, parents, chain) -> np.ndarray:
    """A (3, J, 3): per chain, the sum of that chain's T-pose bone vectors on
    each joint's path from the root, so that positions = c + sum_k r_k A[k]."""
    J = gpos_T.shape[0]
    A = np.zeros((3, J, 3))
    for j in range(J):
        p = parents[j]
        v = gpos_T[j] - (gpos_T[p] if p >= 0 else 0.0)
        if p >= 0:
            A[:, j] = A[:, p]
        A[chain[j], j] += v
    return A


YAW_PRIOR_RAD = 0.03   # the hand line gives the heading to a few degrees; the strap sites refine it


def place_actor(cal_pos, bones, sites, axes, gpos_T, parents, chain, scale, c0, fit_ratios=True, iters=20,
                r0: float = 1.0, fit_yaw: bool = False):
    """Fit the actor at calibration: the skeleton's placement c and the
    actor/character ratios of legs, arms and spine, from the sensors and the
    strap sites' distances (least squares, Gauss-Newton).

    cal_pos (S, 3) sensor positions (world, metres); bones (S,) joint per
    sensor; axes (S, 3) bone axes; gpos_T (J, 3) character T-pose positions
    (metres); chain (J,) chain index per joint. With fit_yaw the heading is
    refined too: the sensors turn about the vertical through their centroid
    by -yaw. Returns (c, ratios (3,), actor T-pose positions (J, 3) without
    c, rms, A) -- and the yaw (radians) last when fit_yaw."""
    A = chain_matrix(gpos_T, parents, chain)
    a_r = np.array([SITE_DISTANCE[s] for s in sites]) * scale
    sa, sr = SITE_SIGMA
    bones = np.asarray(bones)

    centre = cal_pos.mean(axis=0)

    def residual(x):
        c, r = x[:3], x[3:6]
        pos = cal_pos
        if fit_yaw:
            cy, sy = np.cos(-x[6]), np.sin(-x[6])
            d = cal_pos - centre
            pos = centre + np.stack([cy * d[:, 0] + sy * d[:, 2], d[:, 1], -sy * d[:, 0] + cy * d[:, 2]], -1)
        P = np.einsum("k,kjd->jd", r, A)
        v = pos - c - P[bones]
        along = np.sum(v * axes, axis=-1)
        rad = np.linalg.norm(v - along[:, None] * axes, axis=-1)
        res = [(along - a_r[:, 0]) / sa, (rad - a_r[:, 1]) / sr]
        # each chain near the actor/character height ratio r0 unless the sensors say otherwise
        res.append((r - r0) / ((RATIO_PRIOR_SIGMA * r0) if fit_ratios else 1e-6))
        if fit_yaw:
            res.append(np.array([x[6] / YAW_PRIOR_RAD]))
        return np.concatenate(res)

    x = np.concatenate([np.asarray(c0, dtype=float), np.full(3, float(r0))] + ([np.zeros(1)] if fit_yaw else []))
    # -- retarget (issue 14): scipy's Levenberg-Marquardt instead of a clipped Gauss-Newton of `iters`
    # steps, which overshot into a worse basin on bodies of other proportions (a 0.915 leg ratio fitted
    # as 0.934 at 3.7 sigma, so the fit was not trusted; LM: 0.914 at 0.3 sigma from the same start)
    from scipy.optimize import least_squares
    x = least_squares(residual, x, method="lm", max_nfev=100 * (x.size + 1)).x
    # -- end retarget
    res = residual(x)
    c, r = x[:3], x[3:6]
    n_site = 2 * len(sites)
    out = (c, r, np.einsum("k,kjd->jd", r, A), float(np.sqrt(np.mean(res[:n_site] ** 2))), A)
    return out + (float(x[6]),) if fit_yaw else out


# ------------------------------------------------------------------ the calibration of a take

def calibrate(cs: SensorStreams, character, window, chest_ok: bool = True, own_body: bool = True) -> Calibration:
    """own_body (retarget): the character is built as a person in every
    proportion (it may be the actor's own rig; retarget.actor_template
    returned it unchanged), so its chains within RATIO_SNAP are its own."""
    sites = list(cs.sites)
    notes: list = []
    a, b = window
    if b - a < 2:
        raise CalibrationError("the calibration window is shorter than 2 frames")
    up, src = estimate_up(cs.pos, cs.quat, sites, window, cs.rate_hz, notes)
    cal_pos_tx = np.median(cs.pos[a:b], axis=0)
    R_wt = world_frame(cal_pos_tx, sites, up)
    cal_pos = Q.rotate(R_wt, cal_pos_tx)
    cal_q = Q.normalize(np.mean(Q.unroll(Q.mul(np.broadcast_to(R_wt, cs.quat[a:b].shape), cs.quat[a:b])), axis=0))
    roles = character.roles
    grot_T, gpos_T = tpose_m(character)
    bones = []
    for s in sites:
        role = SITE_BONE.get(s)
        if role is None or role not in roles:
            if s == "chest" and role in (None,) or (s == "chest" and "chest" not in roles):
                bones.append(-1)
                continue
            raise CharacterError(f"the character has no {role} joint for the {s} sensor")
        bones.append(roles[role])
    # the actor's size from the sensors: head sensor above the foot sensors
    # (1.46 m for a 1.75 m actor with the documented strap sites); the strap
    # distances scale with the actor, the first guess of the ratios is the
    # actor/character height ratio
    i_h, i_l, i_r = sites.index("head"), sites.index("left_foot"), sites.index("right_foot")
    span_v = float(cal_pos[i_h, 1] - 0.5 * (cal_pos[i_l, 1] + cal_pos[i_r, 1]))
    scale = max(span_v / 1.46, 0.3)
    height_T = float(gpos_T[roles["head"], 1] - min(gpos_T[roles["left_foot"], 1], gpos_T[roles["right_foot"], 1]))
    r0 = float(np.clip(scale * 1.40 / height_T, 0.05, 20.0)) if height_T > 0 else 1.0
    chain = chain_of_joints(character.skeleton, roles)
    A0 = chain_matrix(gpos_T, character.skeleton.parents, chain)
    P0 = _scaled_tpose(A0, [r0, r0, r0])
    # place the actor's T-pose among the sensors: c = mean(sensor - joint - prior offset)
    diffs = []
    for k, s in enumerate(sites):
        if bones[k] < 0 or (s == "chest" and not chest_ok):
            continue
        prior = np.asarray(SITE_PRIOR.get(s, (0, 0, 0))) * scale
        diffs.append(cal_pos[k] - P0[bones[k]] - prior)
    c = np.mean(diffs, axis=0)
    # fit the actor (placement and leg/arm/spine ratios) with the strap sites' distances
    use = [k for k, s in enumerate(sites) if bones[k] >= 0 and s in SITE_DISTANCE
           and not (s == "chest" and not chest_ok)]
    axes = np.array([_site_axis(character, sites[k], grot_T, gpos_T) for k in use])
    # the heading: the hand line's, refined by all the strap sites (an asymmetric hand
    # strap turns the hand line by a degree or two); the world turns with it
    *_, yaw = place_actor(cal_pos[use], [bones[k] for k in use], [sites[k] for k in use], axes,
                            gpos_T, character.skeleton.parents, chain, scale, c, r0=r0, fit_yaw=True)
    q_yaw = Q.from_axis_angle(np.array([0.0, 1.0, 0.0]), -yaw)
    centre = cal_pos[use].mean(axis=0)
    R_wt = Q.mul(q_yaw, R_wt)
    cal_pos = Q.rotate(q_yaw, cal_pos - centre) + centre
    cal_q = Q.mul(np.broadcast_to(q_yaw, cal_q.shape), cal_q)
    # the rotation about the centroid also shifts the origin: fold it into the translation below
    shift = centre - Q.rotate(q_yaw, centre)
    notes.append(f"heading refined by {np.degrees(yaw):+.2f} deg from the hand line")
    c, r_fit, _, rms, A = place_actor(cal_pos[use], [bones[k] for k in use], [sites[k] for k in use], axes,
                                        gpos_T, character.skeleton.parents, chain, scale, c, r0=r0)
    # -- retarget (issue 14): a person's body whose three ratios are all within RATIO_SNAP of 1 is
    # taken as the actor's own (as before: the sensors far from the transmitter or in a harsh field
    # measure up to 10 % off); otherwise within what the sensors can tell at the hold's range
    # (snap_tolerance): all three near their mean, the character's proportions at the actor's size
    # (1 when the mean is near 1); else each chain near 1 is the character's own, the others measured
    snap = snap_tolerance(float(np.mean(np.linalg.norm(cal_pos_tx[use], axis=-1))))
    r_common = float(np.mean(r_fit))
    if own_body and np.all(np.abs(r_fit - 1.0) < RATIO_SNAP):
        r_used = np.ones_like(r_fit)
    elif np.all(np.abs(r_fit - r_common) < snap):
        r_used = np.full_like(r_fit, 1.0 if abs(r_common - 1.0) < snap else r_common)
    else:
        r_used = np.where(np.abs(r_fit - 1.0) < snap, 1.0, r_fit)
    # -- end retarget
    if rms > FIT_TRUST_SIGMA:
        # the sensors do not sit where any actor in a T-pose would put them (a hold far from
        # the transmitter, a noisy or moving one): its proportions are not a measurement
        r_used = np.ones_like(r_fit)
        notes.append(f"the calibration pose fits the actor poorly (strap-site residual rms {rms:.2f} sigma, "
                     f"more than {FIT_TRUST_SIGMA:g}): the character's own proportions are used")
    if np.any(r_used != r_fit):
        # re-place with the snapped ratios held fixed
        c, _, _, rms, _ = place_actor(cal_pos[use], [bones[k] for k in use], [sites[k] for k in use], axes,
                                        _scaled_tpose(A, r_used), character.skeleton.parents, chain, scale, c,
                                        fit_ratios=False)
    P_act = _scaled_tpose(A, r_used)
    notes.append(f"actor fitted among the sensors (strap-site residual rms {rms:.2f} sigma); "
                 f"ratios leg/arm/spine measured {r_fit[0]:.3f}/{r_fit[1]:.3f}/{r_fit[2]:.3f}, "
                 f"used {r_used[0]:.3f}/{r_used[1]:.3f}/{r_used[2]:.3f}")
    mount_off = np.zeros((len(sites), 3))
    mount_rot = np.tile(Q.IDENTITY, (len(sites), 1))
    for k, s in enumerate(sites):
        j = bones[k]
        if j < 0:
            continue
        off_w = cal_pos[k] - c - P_act[j]                    # world T-pose frame
        if s in SITE_DISTANCE:
            # far from the transmitter the field's distortion bends the T-pose: weigh the
            # measured distances along / away from the bone against the strap site's
            r_tx = float(np.linalg.norm(cal_pos_tx[k]))
            off_w = blend_with_site(off_w, _site_axis(character, s, grot_T, gpos_T), s, scale, r_tx)
        mount_off[k] = Q.inv_rotate(grot_T[j], off_w)
        mount_rot[k] = Q.mul(Q.conj(grot_T[j]), cal_q[k])
    # floor: the character's own floor (its T-pose as defined) unless its feet are below y = 0,
    # scaled with the actor's legs
    floor = character_floor(character, gpos_T, grot_T)
    dy = -floor * r_used[0]
    t_wt = -c + shift + np.array([0.0, dy, 0.0])
    actor = {"height_m": float(character.height_m * r_used[0]) if hasattr(character, "height_m") else 0.0,
             "fit_rms_sigma": round(float(rms), 3),
             "leg_ratio_measured": float(r_fit[0]), "arm_ratio_measured": float(r_fit[1]),
             "spine_ratio_measured": float(r_fit[2]),
             "hand_sensor_span_m": float(np.linalg.norm(cal_pos[sites.index("left_hand")] - cal_pos[sites.index("right_hand")]))}
    ratios = {"leg": float(r_used[0]), "arm": float(r_used[1]), "spine": float(r_used[2])}
    cal_obj = Calibration(window=(a, b), R_wt=R_wt, t_wt=t_wt, mount_rot=mount_rot, mount_off=mount_off,
                            sites=tuple(sites), bones=bones, actor=actor, ratios=ratios, up_source=src, notes=notes)
    return cal_obj



def _scaled_tpose(A, r):
    return np.einsum("k,kjd->jd", np.asarray(r, dtype=float), A)


def _site_axis(character, site, grot_T, gpos_T) -> np.ndarray:
    """The bone axis a strap site's distances are measured along (T-pose world)."""
    r = character.roles
    if site in ("hip", "chest", "head"):
        return np.array([0.0, 1.0, 0.0])
    side = site.split("_")[0]
    if site.endswith("hand"):
        d = gpos_T[r[f"{side}_hand"]] - gpos_T[r[f"{side}_forearm"]]
    else:
        toe = r.get(f"{side}_toes")
        foot = r[f"{side}_foot"]
        if toe is not None:
            d = gpos_T[toe] - gpos_T[foot]
        else:
            d = np.array([0.0, -0.5, 1.0])
    return d / max(np.linalg.norm(d), 1e-9)
