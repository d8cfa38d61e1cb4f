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

import itertools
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
# Where else people strap them (docs/calibration.md), as the same two distances: by kind of site,
# place -> (along, away). The first place is the documented one. A strap around the wrist sits on
# the forearm 2.5 cm above the wrist, around the ankle on the shank at the outer ankle bone: a
# sensor there may ride on the bone above (mounts.py); its distances are measured from the joint.
# The heel and the outer ankle are where they sit by a foot standing flat (FOOT_PLACE_M), made
# into distances along each skeleton's own foot bone, whose lean differs (place_distance).
PLACES = {
    "hip": {"back": (0.04, 0.11), "side": (0.04, 0.15), "front": (0.04, 0.12)},
    "chest": {"sternum": (0.10, 0.10), "back": (0.10, 0.12)},
    "head": {"top": (0.11, 0.04), "forehead": (0.075, 0.095)},
    "hand": {"back": (0.05, 0.03), "wrist": (-0.025, 0.03)},
    "foot": {"instep": (0.027, 0.075), "ankle": (0.0, 0.049), "heel": (-0.05, 0.055)},
}
DEFAULT_PLACE = {"hip": "back", "chest": "sternum", "head": "top", "hand": "back", "foot": "instep"}  # the docs'
LOWER_PLACE = {"hand": "wrist", "foot": "ankle"}
PLACE_SWITCH_CHI2 = 4.0   # another place must explain the hold this much better (chi-square) than the one assumed
PLACE_SWITCH_SHARE = 0.6  # ... and leave at most this share of its residual (a distorted field leaves much)
HAND_TIE_CHI2 = 0.5       # the hands' place switched with another kind's that explains less than this on its own: a tie


#: the instep, the heel and the outer ankle from the ankle joint of a foot standing flat (metres,
#: 1.75 m actor: up, out to the side, forward). The instep is PLACES's (0.027, 0.075) on the
#: Bandai-Namco rig's foot bone (39 deg below horizontal), where the strap distances were set:
#: read along the bone itself, a flatter foot bone (the embedded default's, 18 deg) put the
#: actor's ankle 2.2 cm lower and 2 cm nearer under the sensor, and the ankle's target swung
#: with the foot's pitch (onto the default, the walk capture's legs 6.2 -> 3.6 deg MPSAE)
FOOT_PLACE_M = {"heel": (-0.035, 0.0, -0.065), "ankle": (0.02, 0.045, 0.0), "instep": (0.0406, 0.0, 0.0686)}


def place_distance(kind: str, place: str, axis: np.ndarray) -> tuple:
    """A place's (along, away) distances from its bone axis (T-pose world, unit; metres for a
    1.75 m actor): PLACES's, but for the feet's from where they sit by the foot (FOOT_PLACE_M)
    against this skeleton's foot axis."""
    if kind == "foot" and place in FOOT_PLACE_M:
        up, out, fwd = FOOT_PLACE_M[place]
        v = np.array([out, up, fwd])
        along = float(v @ axis)
        return (along, float(np.sqrt(max(v @ v - along ** 2, 0.0))))
    return PLACES[kind][place]


def site_kind(site: str) -> str:
    """"left_hand" -> "hand", "hip" -> "hip"."""
    return site.split("_")[-1]


DISTORTION_CM_PER_M2 = 0.45   # how far a magnetic tracker's field bends positions at range r: ~0.45 cm * r^2


def blend_with_site(off: np.ndarray, axis: np.ndarray, site: str, scale: float, r_m: float,
                    distance=None) -> np.ndarray:
    """A measured sensor offset (world T-pose frame, metres) with its
    distances along and away from the bone axis pulled towards the strap
    site's (distance: its (along, away) for a 1.75 m actor; default the documented site's,
    SITE_DISTANCE), by their precisions: the measurement's error grows with the
    square of the range (field distortion), the strap site's is SITE_SIGMA.
    The angle around the axis stays as measured."""
    a0, r0 = np.asarray(SITE_DISTANCE[site] if distance is None else distance) * scale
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
    joints_m: np.ndarray | None = None   # (J, 3) the actor's joints in the hold, world metres (the actor model)
    lower: dict = field(default_factory=dict)   # site -> joint (index) of the bone above the site's joint the sensor rides on
    places: dict = field(default_factory=dict)  # site -> where it was found strapped (PLACES)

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
                           "rotation_wxyz": np.round(self.mount_rot[k], 5).tolist(),
                           "place": self.places.get(s),
                           "bone": "above" if s in self.lower else "own"}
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
    """Still segments of one foot sensor: arrays (starts, ends) of frame ranges."""
    v = np.linalg.norm(np.gradient(pos, axis=0), axis=-1) * rate_hz
    dq = Q.angle_between(quat[1:], quat[:-1]) * rate_hz
    w = np.degrees(np.concatenate([dq[:1], dq]))
    still = (v < v_max) & (w < w_max_deg)
    edges = np.diff(np.concatenate([[0], still.astype(int), [0]]))
    a = np.nonzero(edges == 1)[0]
    b = np.nonzero(edges == -1)[0]
    keep = b - a >= min_len
    return a[keep], b[keep]


def _stance_middles(pos: np.ndarray, quat: np.ndarray, s0: np.ndarray, s1: np.ndarray):
    """Per stance, its middle (up to 7 frames about the centre): the mean
    orientation, sign-continuous and normalized (n, 4), and the median
    position (n, 3). The stances grouped by the middle's length (4 to 7
    frames), each group as one array: the numbers of np.mean / np.median
    of each stance alone."""
    m = (s0 + s1) // 2
    lo, hi = np.maximum(s0, m - 3), np.minimum(s1, m + 4)
    qs, pts = np.empty((s0.size, 4)), np.empty((s0.size, 3))
    for n in np.flatnonzero(np.bincount(hi - lo, minlength=1)):   # the lengths present (np.unique loads numpy.ma)
        sel = np.nonzero(hi - lo == n)[0]
        idx = lo[sel, None] + np.arange(n)                  # (stances, n)
        qs[sel] = Q.normalize(np.mean(Q.unroll(quat[idx], axis=1), axis=1))
        pts[sel] = np.median(pos[idx], axis=1)
    return qs, pts


def _turn_terms(qs: np.ndarray):
    """The turning evidence of consecutive stances of one foot: each stance
    i >= 1 against the first and (from i = 2) the one before, in that order.
    Returns the (2n, 3, 3) terms added to the form one after the other
    (-w a a^T, then w I, per pair that turned more than 10 degrees; a the
    rotation axis, w its weight) and the number of such pairs."""
    n = qs.shape[0]
    if n < 2:
        return np.zeros((0, 3, 3)), 0
    cur = np.concatenate([[1], np.repeat(np.arange(2, n), 2)])
    ref = np.concatenate([[0], np.stack([np.zeros(n - 2, dtype=int), np.arange(1, n - 1)], axis=1).ravel()])
    rel = Q.mul(qs[cur], Q.conj(qs[ref]))
    rel = np.where(rel[:, :1] >= 0, rel, -rel)
    v = rel[:, 1:]
    sh = np.sqrt((v[:, None, :] @ v[:, :, None])[:, 0, 0])   # sin(angle / 2), with np.linalg.norm's own dot
    turned = ~(sh < np.sin(np.radians(10) / 2))
    v, sh = v[turned], sh[turned]
    a_ = v / sh[:, None]
    w = (np.float_power(2 * sh, 2) / STANCE_PITCH_RAD ** 2 / 4)[:, None, None]   # float_power: libm pow, as a scalar's **
    terms = np.empty((2 * sh.size, 3, 3))
    terms[0::2] = -(w * (a_[:, :, None] * a_[:, None, :]))
    terms[1::2] = w * np.eye(3)
    return terms, int(sh.size)


PRIOR_TILT_RAD = np.radians(2.5)   # the transmitter is levelled by eye: Z down to within a few degrees
FLOOR_SIGMA_M = 0.01               # scatter of a planted foot sensor's height
STANCE_PITCH_RAD = np.radians(3.0)  # how flat "flat" is between two stances


STANCE_TURN_ANY_DEG = 250.0   # the heights' stances: still in place, at any turn rate below this
TURN_AXIS_COS = float(np.cos(np.radians(45.0)))   # a foot whose stance-to-stance turns lean further from the
                                                 # transmitter's -Z than this (their median) is not turning flat


def _up_form(pos: np.ndarray, quat: np.ndarray, sites, rate_hz: float, u0: np.ndarray):
    """estimate_up's 3x3 form (prior, floor, turns) and its counts (turns,
    stance positions, spread of the stances in metres). Every stance at once
    (a 1-hour take has thousands); the terms are summed one after the other
    in a fixed order (np.add.accumulate), so the numbers do not depend on how
    the stances are grouped."""
    terms = [((np.eye(3) - np.outer(u0, u0)) / PRIOR_TILT_RAD ** 2)[None]]
    n_rot, n_pos, spread = 0, 0, 0.0
    for side in ("left_foot", "right_foot"):
        k = sites.index(side)
        s0, s1 = _stances(pos[:, k], quat[:, k], rate_hz)
        qs, P = _stance_middles(pos[:, k], quat[:, k], s0, s1)
        if len(P) < 3 or np.ptp(P, axis=0).max() < 0.3:
            # too few stances to span the floor: where the sensor stands still however it turns (one
            # strapped round the ankle pitches with the shank while its foot stands), when they do
            l0, l1 = _stances(pos[:, k], quat[:, k], rate_hz, w_max_deg=STANCE_TURN_ANY_DEG)
            L = _stance_middles(pos[:, k], quat[:, k], l0, l1)[1]
            if len(L) >= 3 and np.ptp(L, axis=0).max() >= 0.3:
                P = L
        if len(P) >= 2:
            D = P - P.mean(axis=0)
            terms.append((np.einsum("ni,nj->ij", D, D) / FLOOR_SIGMA_M ** 2)[None])
            n_pos += len(P)
            spread = max(spread, float(np.max(np.linalg.norm(D, axis=-1))))
        # rotations between consecutive stances (and to the first)
        turns, n = _turn_terms(qs)
        if n:
            # |axis . u0| of each turn, from its pair of terms (-w a a^T, w I)
            cos = np.sqrt(np.maximum(-np.einsum("i,nij,j->n", u0, turns[0::2], u0) / turns[1::2, 0, 0], 0.0))
            if np.median(cos) < TURN_AXIS_COS:
                # most turn about a level axis: no flat foot turning on the floor but a sensor strapped
                # round the ankle, pitching with the shank -- its turns say nothing of up
                turns, n = turns[:0], 0
        terms.append(turns)
        n_rot += n
    return np.add.accumulate(np.concatenate(terms), axis=0)[-1], n_rot, n_pos, spread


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
        the actor turns); a foot whose turns mostly lean far from the prior's
        axis is not turning flat (a sensor strapped round the ankle pitches with
        the shank): its turns are left out;
      * the prior: -Z of the transmitter, good to a few degrees.
    With neither travel nor turns the prior stands (the form: _up_form)."""
    u0 = np.array([0.0, 0.0, -1.0])
    M, n_rot, n_pos, spread = _up_form(pos, quat, sites, rate_hz, u0)
    _, V = np.linalg.eigh(M)
    up = V[:, 0]
    if up @ u0 < 0:
        up = -up
    src = "feet" if (n_rot or spread > 0.3) else "prior"
    notes.append(f"up from {n_rot} stance rotations and {n_pos} stance positions (spread {spread:.2f} m), "
                 f"{np.degrees(np.arccos(np.clip(up @ u0, -1, 1))):.2f} deg from the transmitter's -Z")
    return up / np.linalg.norm(up), src


def world_frame(cal_pos: np.ndarray, sites, up: np.ndarray, pose: str = "T") -> np.ndarray:
    """R_wt from up and the hold's left-right line: the hand line of a T-pose; in an N-pose
    (hands only a shoulder's width apart) the hand line and the feet's together. cal_pos: (S, 3)."""
    lat = cal_pos[sites.index("left_hand")] - cal_pos[sites.index("right_hand")]
    if pose == "N":
        lat = lat + cal_pos[sites.index("left_foot")] - cal_pos[sites.index("right_foot")]
    lat = lat - (lat @ up) * up
    if np.linalg.norm(lat) < (0.3 if pose == "T" else 0.15):
        raise CalibrationError(f"calibration pose: the hands are not {'spread' if pose == 'T' else 'apart'} "
                               f"(is the actor in {'a T-pose' if pose == 'T' else 'an N-pose'}?)")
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
SHOULDER_LIFT_SIGMA = 0.03    # metres: how far a person's shoulders may sit above or below a character's on the
                              # trunk (rigs place them 0.74-0.79 of the hips-to-head height: 2.5 cm on a 1.7 m actor)
SHOULDER_LIFT_SNAP = 0.015    # metres: a person's body (maybe the actor's own rig) keeps its own shoulders within this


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


def levenberg_marquardt(fun, x0, iters: int = 200, tol: float = 1e-10):
    """x minimising |fun(x)|^2 (fun: residual vector) by Levenberg-Marquardt with a forward-
    difference Jacobian: a step that does not lower the cost is damped and tried again."""
    x = np.array(x0, dtype=float)
    r = fun(x)
    c, lam = float(r @ r), 1e-3
    for _ in range(iters):
        J = np.empty((r.size, x.size))
        for i in range(x.size):
            h = 1e-6 * max(1.0, abs(x[i]))
            dx = x.copy()
            dx[i] += h
            J[:, i] = (fun(dx) - r) / h
        g, H = J.T @ r, J.T @ J
        d = np.diag(H).copy() + 1e-12
        while True:
            step = np.linalg.solve(H + lam * np.diag(d), -g)
            r2 = fun(x + step)
            c2 = float(r2 @ r2)
            if c2 < c or lam > 1e10:
                break
            lam *= 10.0
        if c2 >= c:
            break
        x, r, c, lam = x + step, r2, c2, lam * 0.3
        if np.linalg.norm(step) < tol * (1.0 + np.linalg.norm(x)):
            break
    return x


def place_actor(cal_pos, bones, sites, axes, gpos_T, parents, chain, scale, c0, fit_ratios=True, iters=20,
                r0: float = 1.0, fit_yaw: bool = False, distances=None, return_cost: bool = False, lift=None):
    """Fit the actor at calibration: the skeleton's placement c and the
    actor/character ratios of legs, arms and spine, from the sensors and the
    strap sites' distances (least squares, Gauss-Newton).

    cal_pos (S, 3) sensor positions (world, metres); bones (S,) joint per
    sensor; axes (S, 3) bone axes; gpos_T (J, 3) character T-pose positions
    (metres); chain (J,) chain index per joint. With fit_yaw the heading is
    refined too: the sensors turn about the vertical through their centroid
    by -yaw. distances (S, 2): each sensor's strap distances (along, away from its bone's axis,
    for a 1.75 m actor) when not SITE_DISTANCE's. return_cost: return only the fit's whole
    chi-square (strap sites and priors). The ratios are not held to
    one another: the character's proportions are not the actor's (the default character's arms
    are 8 % longer against its legs than the shared clips' actor's, its trunk 17 %; holding them
    to the legs' made every solve onto another character worse). Returns (c, ratios (3,), actor T-pose positions (J, 3) without
    c, rms, A) -- and the yaw (radians) when fit_yaw, then the lift (metres) when lift is given.
    lift (J,) bool: the joints the arms' height moves (arm_lift_joints): the shoulders' height on
    the trunk is fitted too (SHOULDER_LIFT_SIGMA about the character's), from the hand sensors'
    distances off the arms' line; the positions returned include it."""
    A = chain_matrix(gpos_T, parents, chain)
    a_r = np.array(distances if distances is not None else [SITE_DISTANCE[s] for s in sites]) * scale
    sa, sr = SITE_SIGMA
    bones = np.asarray(bones)

    centre = cal_pos.mean(axis=0)
    i_lift = 6 + int(fit_yaw)
    lift = None if lift is None else np.asarray(lift, dtype=bool)
    lifted = None if lift is None else lift[bones]

    def residual(x):
        c, r = x[:3], x[3:6]
        pos = cal_pos
        if fit_yaw:
            cy, sy = np.cos(-x[6]), np.sin(-x[6])
            d = cal_pos - centre
            pos = centre + np.stack([cy * d[:, 0] + sy * d[:, 2], d[:, 1], -sy * d[:, 0] + cy * d[:, 2]], -1)
        v = pos - c - np.einsum("k,kjd->jd", r, A)[bones]
        if lifted is not None:
            v[lifted, 1] -= x[i_lift]
        along = np.sum(v * axes, axis=-1)
        rad = np.linalg.norm(v - along[:, None] * axes, axis=-1)
        res = [(along - a_r[:, 0]) / sa, (rad - a_r[:, 1]) / sr]
        # each chain near the actor/character height ratio r0 unless the sensors say otherwise
        res.append((r - r0) / ((RATIO_PRIOR_SIGMA * r0) if fit_ratios else 1e-6))
        if fit_yaw:
            res.append(np.array([x[6] / YAW_PRIOR_RAD]))
        if lift is not None:
            res.append(np.array([x[i_lift] / SHOULDER_LIFT_SIGMA]))
        return np.concatenate(res)

    x = np.concatenate([np.asarray(c0, dtype=float), np.full(3, float(r0))] + ([np.zeros(1)] if fit_yaw else [])
                       + ([np.zeros(1)] if lift is not None else []))
    # Levenberg-Marquardt (a clipped Gauss-Newton overshot into a worse basin on bodies of other
    # proportions: a 0.915 leg ratio fitted as 0.934 at 3.7 sigma)
    x = levenberg_marquardt(residual, x)
    res = residual(x)
    if return_cost:
        return float(res @ res)
    c, r = x[:3], x[3:6]
    n_site = 2 * len(sites)
    P = np.einsum("k,kjd->jd", r, A)
    if lift is not None:
        P[lift, 1] += x[i_lift]
    out = (c, r, P, float(np.sqrt(np.mean(res[:n_site] ** 2))), A)
    out = out + (float(x[6]),) if fit_yaw else out
    return out + (float(x[i_lift]),) if lift is not None else out


def arm_lift_joints(skel, roles: dict) -> np.ndarray:
    """(J,) bool: the joints that rise with the shoulders (both upper arms and all below them)."""
    ua = [roles[f"{s}_upper_arm"] for s in ("left", "right")]
    return np.array([any(u in skel.chain(j) for u in ua) for j in range(skel.n)])


# ------------------------------------------------------------------ the calibration of a take

def calibrate(cs: SensorStreams, character, window, chest_ok: bool = True, pose: str = "T",
              lower: dict | None = None, own_body: bool = True, places: dict | None = None) -> Calibration:
    """The calibration of a take from its hold (frames `window`): the world frame, the actor
    placed among the sensors, each sensor's mount on its bone. pose: the pose held, "T" (the
    character's T-pose) or "N" (its arms hanging at the sides, palms in: the T-pose's arms
    turned down to where the hand sensors hang, measured). lower: site -> role of the bone above
    the site's joint that its sensor rides on (a strap around the wrist: "left_forearm"; around
    the ankle: "left_lower_leg"; mounts.which_bones finds them): its mount is that bone's, its
    offset measured from the site's joint (the wrist, the ankle). places: site -> strap place
    (PLACES) to use instead of choosing them (Calibration.places of a calibration made before).
    own_body (retarget): the
    character is built as a person in every proportion (it may be the actor's own rig;
    retarget.actor_template returned it unchanged), so its chains within RATIO_SNAP are its own."""
    lower = dict(lower or {})
    sites = list(cs.sites)
    notes: list = []
    a, b = window
    if b - a < 2:
        raise CalibrationError("the calibration window is shorter than 2 frames")
    if pose not in ("T", "N"):
        raise CalibrationError(f"unknown calibration pose {pose!r} (expected T or N)")
    up, src = estimate_up(cs.pos, cs.quat, sites, window, cs.rate_hz, notes)
    cal_pos_tx = np.median(cs.pos[a:b], axis=0)
    R_wt = world_frame(cal_pos_tx, sites, up, pose)
    cal_pos = Q.rotate(R_wt, cal_pos_tx)
    cal_q = Q.normalize(np.mean(Q.unroll(Q.mul(np.broadcast_to(R_wt, cs.quat[a:b].shape), cs.quat[a:b])), axis=0))
    roles = character.roles
    grot_T, gpos_T = tpose_m(character)
    turns = {}
    if pose == "N":
        # first guess: the arms turned down about the forward axis as people hang them
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            turns[side] = Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), -sgn * np.radians(N_POSE_DOWN_DEG))
        grot_T, gpos_T = arms_turned(character, grot_T, gpos_T, turns)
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
    # (1.46 m for a 1.75 m actor with the documented strap sites): the first
    # guess of the ratios is the actor/character height ratio
    i_h, i_l, i_r = sites.index("head"), sites.index("left_foot"), sites.index("right_foot")
    span_v = float(cal_pos[i_h, 1] - 0.5 * (cal_pos[i_l, 1] + cal_pos[i_r, 1]))
    scale = max(span_v / 1.46, 0.3)
    height_T = float(gpos_T[roles["head"], 1] - min(gpos_T[roles["left_foot"], 1], gpos_T[roles["right_foot"], 1]))
    r0 = float(np.clip(scale * 1.40 / height_T, 0.05, 20.0)) if height_T > 0 else 1.0
    # ... but a strap sits as far from its joint on a small actor as on a tall one (the body's
    # depth and the pads hardly follow the height): the sites' distances stay the 1.75 m actor's
    # (scaled, the chains read 0.3-1 % long: captures 1.40 -> 1.35 cm unscaled)
    scale = 1.0
    chain = chain_of_joints(character.skeleton, roles)
    A0 = chain_matrix(gpos_T, character.skeleton.parents, chain)
    P0 = _scaled_tpose(A0, [r0, r0, r0])
    # place the actor's T-pose among the sensors: c = mean(sensor - joint - prior offset)
    diffs = []
    for k, s in enumerate(sites):
        if bones[k] < 0 or (s == "chest" and not chest_ok):
            continue
        prior = np.asarray(SITE_PRIOR.get(s, (0, 0, 0))) * scale
        if s.endswith("_hand") and s.split("_")[0] in turns:
            prior = Q.rotate(turns[s.split("_")[0]], prior)
        diffs.append(cal_pos[k] - P0[bones[k]] - prior)
    c = np.mean(diffs, axis=0)
    # fit the actor (placement and leg/arm/spine ratios) with the strap sites' distances
    use = [k for k, s in enumerate(sites) if bones[k] >= 0 and s in SITE_DISTANCE
           and not (s == "chest" and not chest_ok)]
    axes = np.array([_site_axis(character, sites[k], grot_T, gpos_T) for k in use])
    if places is None:
        places = _choose_places(cal_pos[use], [bones[k] for k in use], [sites[k] for k in use], axes, gpos_T,
                                character.skeleton.parents, chain, scale, c, r0, lower)
    dist = [place_distance(site_kind(sites[k]), places[sites[k]], axes[i]) for i, k in enumerate(use)]
    notes.append("strap sites: " + ", ".join(f"{x} {places[x]}" for x in (sites[k] for k in use)))

    def place(gpos, c0, **kw):
        """place_actor of the strap sites in use, their distances, as the hold and axes are now."""
        return place_actor(cal_pos[use], [bones[k] for k in use], [sites[k] for k in use], axes, gpos,
                           character.skeleton.parents, chain, scale, c0, distances=dist, **kw)

    # the heading: the hand line's, refined by all the strap sites (an asymmetric hand
    # strap turns the hand line by a degree or two); the world turns with it
    *_, yaw = place(gpos_T, c, r0=r0, fit_yaw=True)
    q_yaw = Q.from_axis_angle(np.array([0.0, 1.0, 0.0]), -yaw)
    centre = cal_pos[use].mean(axis=0)
    R_wt = Q.mul(q_yaw, R_wt)
    cal_pos = Q.rotate(q_yaw, cal_pos - centre) + centre
    cal_q = Q.mul(np.broadcast_to(q_yaw, cal_q.shape), cal_q)
    # the rotation about the centroid also shifts the origin: fold it into the translation below
    shift = centre - Q.rotate(q_yaw, centre)
    notes.append(f"heading refined by {np.degrees(yaw):+.2f} deg from the hand line")
    c, r_fit, _, rms, A = place(gpos_T, c, r0=r0)
    # the shoulders' height on the trunk, where the body is not the character's own: the hand sensors
    # say it where the arms are held out level (a T-pose; hanging, in an N-pose, their height is the
    # arms' turn, measured below). Rigs place them 0.74-0.79 of the hips-to-head height: onto the
    # embedded default, the shared captures' actor's read 2.2-3.3 cm higher than the default's (their
    # MPSAE onto it 5.49 -> 4.92 deg); on the actor's own rig within 0.4 cm (1.0 at 3 m)
    lift, lift_fit = arm_lift_joints(character.skeleton, roles), 0.0
    if pose == "T" and rms <= FIT_TRUST_SIGMA and not (own_body and np.all(np.abs(r_fit - 1.0) < RATIO_SNAP)):
        c, r_fit, _, rms, A, lift_fit = place(gpos_T, c, r0=r0, lift=lift)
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
    lift_used = 0.0 if own_body and abs(lift_fit) < SHOULDER_LIFT_SNAP else lift_fit
    if rms > FIT_TRUST_SIGMA:
        # the sensors do not sit where any actor in a T-pose would put them (a hold far from
        # the transmitter, a noisy or moving one): its proportions are not a measurement
        r_used = np.ones_like(r_fit)
        lift_used = 0.0
        notes.append(f"the calibration pose fits the actor poorly (strap-site residual rms {rms:.2f} sigma, "
                     f"more than {FIT_TRUST_SIGMA:g}): the character's own proportions are used")

    def scaled(A, r):
        P = _scaled_tpose(A, r)
        if lift_used:
            P[lift, 1] += lift_used
        return P

    if np.any(r_used != r_fit) or lift_used != lift_fit:
        # re-place with the snapped ratios (and the shoulders' height) held fixed
        c, _, _, rms, _ = place(scaled(A, r_used), c, fit_ratios=False)
    P_act = scaled(A, r_used)
    # the arms as they are held: each turned from the T-pose to point at its hand sensor (the
    # sensor sits a few centimetres off the arm's line, on the back of the hand: the turn is
    # corrected by that angle), then the actor placed again with them. Hanging (an N-pose), always;
    # held out (a T-pose) where they are off level by more than T_TURN_MIN_DEG and the shoulders'
    # height is the character's (not lifted: a lift and a droop read the same from the hold)
    measured = {}
    for side in ("left", "right"):
        ua = roles[f"{side}_upper_arm"]
        to_s = cal_pos[sites.index(f"{side}_hand")] - c - P_act[ua]
        away = PLACES["hand"][places[f"{side}_hand"]][1] if f"{side}_hand" in places else \
            SITE_DISTANCE[f"{side}_hand"][1]
        measured[side] = (np.arctan2(-to_s[1], abs(to_s[0])) + np.arctan2(away * scale, np.linalg.norm(to_s)),
                          np.arctan2(to_s[2], np.hypot(to_s[0], to_s[1])))
    t_turn = (pose == "T" and not lift_used
              and max(abs(x) for v in measured.values() for x in v) > np.radians(T_TURN_MIN_DEG))
    held: dict = {}
    if pose == "N" or t_turn:
        grot_T0, gpos_T0 = tpose_m(character)
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            down, fwd = measured[side]
            q = Q.mul(Q.from_axis_angle(np.array([-1.0, 0.0, 0.0]), fwd),
                      Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), -sgn * down))
            turns[side] = q
            notes.append(f"{side} arm {'hangs' if pose == 'N' else 'held'} {np.degrees(down):.1f} deg below "
                         f"horizontal, {np.degrees(fwd):+.1f} deg forward")
            held[side] = {"down": round(float(np.degrees(down)), 1), "forward": round(float(np.degrees(fwd)), 1)}
        grot_T, gpos_T = arms_turned(character, grot_T0, gpos_T0, turns)
        A = chain_matrix(gpos_T, character.skeleton.parents, chain)
        axes = np.array([_site_axis(character, sites[k], grot_T, gpos_T) for k in use])
        c, _, _, rms, _ = place(scaled(A, r_used), c, fit_ratios=False)
        P_act = scaled(A, r_used)
    notes.append(f"actor fitted among the sensors (strap-site residual rms {rms:.2f} sigma); "
                 f"ratios leg/arm/spine measured {r_fit[0]:.3f}/{r_fit[1]:.3f}/{r_fit[2]:.3f}, "
                 f"used {r_used[0]:.3f}/{r_used[1]:.3f}/{r_used[2]:.3f}"
                 + (f"; shoulders {lift_used * 100:+.1f} cm on the trunk" if lift_used else ""))
    mount_off = np.zeros((len(sites), 3))
    mount_rot = np.tile(Q.IDENTITY, (len(sites), 1))
    for k, s in enumerate(sites):
        j = bones[k]
        if j < 0:
            continue
        off_w = cal_pos[k] - c - P_act[j]                    # world T-pose frame
        if s in lower:
            # on the bone above: its rotation, the offset from the site's own joint
            jr = roles[lower[s]]
            mount_off[k] = Q.inv_rotate(grot_T[jr], off_w)
            mount_rot[k] = Q.mul(Q.conj(grot_T[jr]), cal_q[k])
            continue
        if s in SITE_DISTANCE:
            # far from the transmitter the field's distortion bends the T-pose: weigh the
            # measured distances along / away from the bone against the strap site's
            r_tx = float(np.linalg.norm(cal_pos_tx[k]))
            ax = _site_axis(character, s, grot_T, gpos_T)
            off_w = blend_with_site(off_w, ax, s, scale, r_tx,
                                    distance=place_distance(site_kind(s), places[s], ax) if s in places else None)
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
             "shoulder_lift_measured_m": float(lift_fit), "shoulder_lift_m": float(lift_used),
             **({"arms_held_deg": held} if held else {}),
             "hand_sensor_span_m": float(np.linalg.norm(cal_pos[sites.index("left_hand")] - cal_pos[sites.index("right_hand")]))}
    ratios = {"leg": float(r_used[0]), "arm": float(r_used[1]), "spine": float(r_used[2])}
    cal_obj = Calibration(window=(a, b), R_wt=R_wt, t_wt=t_wt, mount_rot=mount_rot, mount_off=mount_off,
                          sites=tuple(sites), bones=bones, actor=actor, ratios=ratios, up_source=src, notes=notes,
                          joints_m=c + P_act + t_wt, lower={s: roles[r] for s, r in lower.items()},
                          places=dict(places))
    return cal_obj



def _choose_places(cal_pos, bones, sites, axes, gpos_T, parents, chain, scale, c, r0, lower) -> dict:
    """Where each sensor is strapped on its segment (PLACES): the documented places unless others
    explain the hold clearly better (by PLACE_SWITCH_CHI2 of the whole fit's chi-square, and to
    PLACE_SWITCH_SHARE of it). Hands, feet and head are tried together (two straps read wrong at
    once each explain only part of the misfit), hip and chest after; both hands alike, both feet
    alike; a sensor riding on the bone above its joint is at the wrist / ankle; the hands'
    switch, made with another kind's, explains the hold better on its own (HAND_TIE_CHI2).
    Returns {site: place}."""
    def doc(x):
        return LOWER_PLACE[site_kind(x)] if x in lower else next(iter(PLACES[site_kind(x)]))

    def chi2(pl):
        # the whole fit's, the body's ratios free: a place that fits only with the character's own proportions is
        # not preferred for it (onto a character whose arms are 1.2x the actor's, a hand on the back
        # of the hand reads as one on the wrist at the character's proportions: 2 of the 12 shared
        # captures, its MPSAE 4.0 -> 5.1 deg; on the actor's own rig that reading would find wrist
        # straps the free fit misses -- the setups table's hands-wrist 1.78 against 1.14 cm)
        d = [place_distance(site_kind(x), pl[x], axes[i]) for i, x in enumerate(sites)]
        return place_actor(cal_pos, bones, sites, axes, gpos_T, parents, chain, scale, c, r0=r0, distances=d,
                           return_cost=True)

    cur = {x: doc(x) for x in sites}
    best = chi2(cur)

    def options(kind):
        free = [x for x in sites if site_kind(x) == kind and x not in lower]
        return [(free, p) for p in PLACES[kind]] if free else [([], None)]

    for group in (("hand", "foot", "head"), ("hip",), ("chest",)):
        trials = []
        for combo in itertools.product(*(options(k) for k in group)):
            trial = dict(cur)
            for free, place in combo:
                trial.update({x: place for x in free})
            if trial != cur:
                trials.append(trial)
        scored = [(chi2(t), t) for t in trials]
        if scored:
            c2, t = min(scored, key=lambda z: z[0])
            if c2 < best - PLACE_SWITCH_CHI2 and c2 < PLACE_SWITCH_SHARE * best:
                # the hands' switch must hold on its own: the arm's ratio takes up their strap's
                # distance along the arm, so with another kind's switch they ride along by a hair of
                # chi-square (a forehead head strap found, the hands went to the wrist with it by
                # 0.07: onto the default the arms read 17 % long, MPSAE 4.87 -> 9.41 deg; real wrist
                # straps explain 1.1-2.7 of it on their own)
                back = dict(t, **{x: cur[x] for x in sites if site_kind(x) == "hand"})
                if back != t and back != cur:
                    cb = chi2(back)
                    if cb < c2 + HAND_TIE_CHI2:
                        t, c2 = back, cb
                cur, best = t, c2
    return cur


N_POSE_DOWN_DEG = 80.0   # the first guess of how far below horizontal an N-pose's arms hang
T_TURN_MIN_DEG = 4.0     # a T-pose's arms held further than this off level (down, up or forward) are turned so


def arms_turned(character, grot: np.ndarray, gpos: np.ndarray, turns: dict):
    """A pose (global rotations (J, 4), positions (J, 3)) with each arm in `turns` (side ->
    world rotation (4,)) turned about its shoulder (upper-arm joint): every joint of the arm's
    subtree keeps its place on the arm."""
    sk = character.skeleton
    grot, gpos = np.array(grot, dtype=float), np.array(gpos, dtype=float)
    for side, q in turns.items():
        ua = character.roles[f"{side}_upper_arm"]
        base = gpos[ua].copy()
        sub = [j for j in range(sk.n) if ua in sk.chain(j)]
        gpos[sub] = base + Q.rotate(q, gpos[sub] - base)
        grot[sub] = Q.mul(q, grot[sub])
    return grot, gpos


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
        d = gpos_T[toe] - gpos_T[foot] if toe is not None else np.array([0.0, -0.5, 1.0])
    return d / max(np.linalg.norm(d), 1e-9)
