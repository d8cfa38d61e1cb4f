"""A BVH clip -> a synthetic 7-sensor Flock of Birds capture plus its ground truth.

What is simulated (docs/simulate.md has the numbers):
  * the actor: the clip's own skeleton; a T-pose hold (the character
    module's rule, facing the clip's start heading, standing on the floor
    where the clip starts), a smooth blend (slerp of local rotations, root
    translation eased) into the clip, then the clip. Frame i of the truth is
    sample i of the stream;
  * seven sensors (birds 1..7 = hip, chest, head, left hand, right hand,
    left foot, right foot) strapped on the skin of their bones with seeded
    offsets and arbitrary mounting rotations;
  * a transmitter on a stand 1 m high, 40-80 cm beside the actor's path,
    facing it, levelled by eye (its +Z axis within `tilt_deg` of down);
  * everything the real unit does: the transmitter frame (+X forward, +Y
    right, +Z down), inches, 14-bit words (`fob.encode_frames`), the
    conjugate scalar-first quaternion, FORWARD hemisphere flips (a sensor at
    x < 0 is reported at -p), white noise growing with the square of the
    range, smooth field distortion, spikes, a dropout of one bird, bit errors;
  * the take ends when a sensor leaves the range (`RANGE_LIMIT_M`).

Conventions: world Y up, floor y = 0, metres inside (the truth stays in the
clip's units); quaternions (w, x, y, z) (quat.py); arrays (F, S, ...);
``transmitter_rot`` (3, 3) has the transmitter's axes in world coordinates
as its *columns*, so ``p_tx = R.T @ (p_world - transmitter_pos)`` (the
shared captures' ``axes_in_world`` is this same matrix).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from .. import quat as Q
from ..errors import CharacterError, DataError, UsageError
from ..skeleton import Motion, fk
from ..take.streams import INCH, SITES

FULL_SCALE_IN = 144.0
#: A take ends at the first frame where a sensor is farther than this from the transmitter.
RANGE_LIMIT_M = 132 * INCH
STAND_HEIGHT_M = 1.0
FLOOR_Y = 0.0            # metres, world (the clips' floor)
STAND_BESIDE_M = (0.40, 0.80)
MAX_ALONG_M = 2.9          # the stand is at most this far along the path from the start
HOLD_RANGE_M = 0.9 * RANGE_LIMIT_M   # the calibration hold stays well within range

#: Noise levels of `--noise`. Per-axis standard deviations are at 1 m range
#: and grow with the square of the range (r / 1 m)^2.
NOISE_LEVELS = {
    "clean": dict(pos_cm=0.0, rot_deg=0.0, glitch_rate=0.0, dropouts=0, corrupt_rate=0.0,
                  distort_cm=0.0, tilt_deg=2.0),
    "realistic": dict(pos_cm=0.08, rot_deg=0.15, glitch_rate=1.0 / 1500, dropouts=1,
                      corrupt_rate=2e-5, distort_cm=0.8, tilt_deg=2.0),
    "harsh": dict(pos_cm=0.25, rot_deg=0.5, glitch_rate=1.0 / 300, dropouts=3,
                  corrupt_rate=1e-4, distort_cm=2.0, tilt_deg=6.0),
}
GLITCH_CM = (5.0, 30.0)        # spike size, uniform, random direction
GLITCH_FRAMES = (1, 3)         # spike length, frames (inclusive)
DROPOUT_S = (0.13, 0.33)       # dropout length, seconds (4..10 frames at 30 Hz)

#: Role of each bird's bone, in bird order.
SITE_ROLES = {"hip": "hips", "chest": "chest", "head": "head", "left_hand": "left_hand",
              "right_hand": "right_hand", "left_foot": "left_foot", "right_foot": "right_foot"}

#: Nominal sensor offset from its joint, metres, in the character's T-pose
#: world frame (Y up, facing +Z, left at +X): on the skin, not in the joint.
#: And the axis (same frame) the offset is randomly turned about.
_MOUNT_NOMINAL = {
    "hip": ((0.0, 0.04, -0.11), (0, 1, 0), 15.0),        # belt at the lower back
    "chest": ((0.0, 0.10, 0.10), (0, 1, 0), 12.0),       # sternum
    "head": ((0.0, 0.11, -0.04), (0, 1, 0), 12.0),       # top-back of the head
    "left_hand": ((0.05, 0.03, 0.0), None, 12.0),        # back of the hand
    "right_hand": ((-0.05, 0.03, 0.0), None, 12.0),
    "left_foot": ((0.0, 0.04, 0.07), None, 12.0),        # instep
    "right_foot": ((0.0, 0.04, 0.07), None, 12.0),
}


#: Other strap sites people use (docs/calibration.md): site -> place -> (bone role, nominal offset
#: from that bone's joint in the T-pose world frame, metres, for a 1.75 m actor; the axis the offset is
#: randomly turned about (None: a random axis); spread, degrees). "wrist" and "ankle" straps sit on the
#: distal forearm / shank (above the joint: they turn with the forearm / shank, not with the hand /
#: foot); their offset is measured from the joint below (the wrist / ankle) and moved onto the bone
#: above by make_mounts. x is the actor's left: the right side's x is negated.
STRAPS = {
    "hip": {"back": ("hips", (0.0, 0.04, -0.11), (0, 1, 0), 15.0),
            "side": ("hips", (0.15, 0.04, 0.0), (0, 1, 0), 12.0),
            "front": ("hips", (0.0, 0.04, 0.12), (0, 1, 0), 12.0)},
    "chest": {"sternum": ("chest", (0.0, 0.10, 0.10), (0, 1, 0), 12.0),
              "back": ("chest", (0.0, 0.10, -0.12), (0, 1, 0), 12.0)},
    "head": {"top": ("head", (0.0, 0.11, -0.04), (0, 1, 0), 12.0),
             "forehead": ("head", (0.0, 0.075, 0.095), (0, 1, 0), 10.0)},
    "hand": {"back": ("hand", (0.05, 0.03, 0.0), None, 12.0),
             "wrist": ("forearm", (-0.025, 0.03, 0.0), (1, 0, 0), 15.0)},
    "foot": {"instep": ("foot", (0.0, 0.04, 0.07), None, 12.0),
             "ankle": ("lower_leg", (0.045, 0.02, 0.0), (0, 1, 0), 15.0),
             "heel": ("foot", (0.0, -0.035, -0.065), (0, 1, 0), 12.0)},
}
DEFAULT_STRAPS = {"hip": "back", "chest": "sternum", "head": "top", "hand": "back", "foot": "instep"}
POSES = ("T", "N")
N_POSE_DEG = (78.0, 3.0)      # arms hanging beside the thighs: the angle below horizontal, mean and spread
N_POSE_ELBOW_DEG = (0.0, 8.0)  # a relaxed elbow's bend in the N-pose, uniform range


def strap_kind(site: str) -> str:
    """The STRAPS key of a sensor site ("left_hand" -> "hand")."""
    return site.split("_")[-1] if site.endswith(("_hand", "_foot")) else site


@dataclass
class Setup:
    """How the session was set up: which site each bird is strapped to (birds 1..7 in `plug`;
    the log still says SITES, as a user who plugged them so would record), where on its segment
    each sensor sits (`straps`: site or kind -> place of STRAPS, e.g. {"hand": "wrist",
    "left_foot": "heel"}), the calibration pose ("T" or "N"), loose straps (site -> degrees per
    minute the mount turns after the hold) and the calibration hold's distance from the
    transmitter (metres; None: the usual placement); marker: whether the log has a calibration
    marker at the hold (an operator who forgot to press Enter: False); frozen: a bird that stops
    measuring and repeats its last record (site -> (start, end) seconds, end None: to the end)."""
    plug: tuple = SITES
    straps: dict = field(default_factory=dict)
    pose: str = "T"
    loose: dict = field(default_factory=dict)
    hold_distance_m: float | None = None
    marker: bool = True
    frozen: dict = field(default_factory=dict)   # site -> (start_s, end_s or None): its bird repeats one record
    arms_down_deg: float = 0.0                   # a T-pose's arms held this far below horizontal (people droop them)

    def place(self, site: str) -> str:
        return self.straps.get(site, self.straps.get(strap_kind(site), DEFAULT_STRAPS[strap_kind(site)]))

    def check(self) -> None:
        if sorted(self.plug) != sorted(SITES):
            raise UsageError(f"--plug: expected the seven sites {', '.join(SITES)} in some order, "
                             f"got {', '.join(self.plug)}")
        for k, v in self.straps.items():
            kind = strap_kind(k)
            if kind not in STRAPS or v not in STRAPS[kind]:
                opts = ", ".join(f"{a}={'|'.join(b)}" for a, b in STRAPS.items())
                raise UsageError(f"--strap {k}={v}: unknown (expected {opts}, or a sensor site for one side)")
        if self.pose not in POSES:
            raise UsageError(f"--pose {self.pose!r}: expected T or N")
        if not (-30.0 <= self.arms_down_deg <= 30.0) or (self.arms_down_deg and self.pose != "T"):
            raise UsageError(f"--arms-down {self.arms_down_deg:g}: a T-pose's arms within 30 deg of horizontal "
                             "(--pose T)")
        for k in self.loose:
            if k not in SITES:
                raise UsageError(f"--loose {k}: expected a sensor site ({', '.join(SITES)})")
        for k, v in self.frozen.items():
            if k not in SITES:
                raise UsageError(f"--frozen {k}: expected a sensor site ({', '.join(SITES)})")
            a, b = v
            if a < 0 or (b is not None and b <= a):
                raise UsageError(f"--frozen {k}={a}-{b}: expected START-END seconds, START < END")

    def as_dict(self) -> dict:
        return {"plug": list(self.plug), "straps": {s: self.place(s) for s in SITES}, "pose": self.pose,
                "loose_deg_per_min": dict(self.loose), "hold_distance_m": self.hold_distance_m,
                "marker": self.marker, "arms_down_deg": self.arms_down_deg,
                **({"frozen_s": {k: list(v) for k, v in self.frozen.items()}} if self.frozen else {})}


@dataclass
class SimResult:
    """A simulated take.

    truth: Motion (clip units), hold + blend + clip, cropped with the stream.
    data: the raw group-mode byte stream (faults included).
    header: partial log header for `m7log.write_synthetic`; markers: list of
    (time_s, kind, text). rate_hz: samples per second.
    sensor_pos (F, 7, 3) metres / sensor_quat (F, 7, 4): true sensor poses,
    world frame. noisy_pos / noisy_quat: the same with noise, distortion and
    spikes, before hemisphere folding and encoding (world frame).
    pos_tx (F, 7, 3) metres / quat_tx (F, 7, 4): the noisy poses in the
    transmitter frame as reported (hemisphere folded; NaN where dropped).
    flipped (F, 7) bool: reported at -p. valid (F, 7): a record was sent.
    transmitter_pos (3,) metres world; transmitter_rot (3, 3) columns = its
    axes in world; transmitter_quat (4,) the same rotation.
    mounts: site -> {"bone", "joint", "offset" (3,) clip units in the bone
    frame, "rotation" (4,) bone -> sensor}.
    glitches / dropouts: [frame, bird index 0..6, frames]; corrupted_bytes:
    byte offsets of flipped bits in `data`.
    """
    truth: Motion
    data: bytes
    header: dict
    markers: list
    rate_hz: float
    sensor_pos: np.ndarray
    sensor_quat: np.ndarray
    noisy_pos: np.ndarray
    noisy_quat: np.ndarray
    pos_tx: np.ndarray
    quat_tx: np.ndarray
    flipped: np.ndarray
    valid: np.ndarray
    transmitter_pos: np.ndarray
    transmitter_rot: np.ndarray
    transmitter_quat: np.ndarray
    mounts: dict
    glitches: list
    dropouts: list
    corrupted_bytes: list
    calibration_frames: tuple
    blend_frames: tuple
    source_frames: int
    cropped_at_range: bool
    max_range_m: float
    noise: str
    noise_params: dict
    seed: int
    clip_name: str = ""
    sites: tuple = SITES
    extra: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return self.truth.frames

    @property
    def setup(self) -> "Setup":
        return self.extra.get("setup") or Setup()

    @property
    def hemisphere_flips(self) -> int:
        """Samples (bird x frame) with the sensor behind the transmitter (x < 0),
        dropped records included (as the shared captures count them)."""
        return int(np.sum(self.flipped))

    def sidecar(self) -> dict:
        """Settings and injected faults, shaped like the shared captures' NAME.json."""
        u = self.truth.skeleton.units_m * 100.0
        mounts = {}
        for s in self.sites:
            m = self.mounts[s]
            mounts[s] = {"bone": m["bone"],
                         "place": m.get("place", DEFAULT_STRAPS[strap_kind(s)]),
                         "offset_local_cm": [round(float(x) * u, 3) for x in m["offset"]],
                         "rotation_local_xyzw": [round(float(x), 6) for x in Q.to_xyzw(m["rotation"])]}
        a, b = self.calibration_frames
        return {
            "clip": self.clip_name,
            "rate_hz": self.rate_hz,
            "frames": self.frames,
            "birds": len(self.sites),
            "sites": list(self.sites),
            "record": "POSITION/QUATERNION group mode",
            "full_scale_in": FULL_SCALE_IN,
            "hemisphere": "FORWARD",
            "calibration_s": [a / self.rate_hz, b / self.rate_hz],
            "blend_s": (self.blend_frames[1] - self.blend_frames[0]) / self.rate_hz,
            "calibration_pose": f"{self.setup.pose}-pose facing the clip's start heading",
            "setup": self.setup.as_dict(),
            "noise": self.noise,
            "noise_params": dict(self.noise_params),
            "seed": self.seed,
            "transmitter": {"position_cm": [round(float(x) * 100, 2) for x in self.transmitter_pos],
                            "axes_in_world": [[round(float(x), 6) for x in row] for row in self.transmitter_rot]},
            "mounts": mounts,
            "source_frames": self.source_frames,
            "cropped_at_range": self.cropped_at_range,
            "max_range_cm": round(self.max_range_m * 100, 1),
            "glitches": [list(map(int, g)) for g in self.glitches],
            "dropouts": [list(map(int, d)) for d in self.dropouts],
            "corrupted_bytes": len(self.corrupted_bytes),
            "hemisphere_flips": self.hemisphere_flips,
            "generator": "mocap7 simulate",
        }


# ---------------------------------------------------------------- helpers

def noise_params(noise: str) -> dict:
    if noise not in NOISE_LEVELS:
        raise UsageError(f"unknown noise level {noise!r} (expected {', '.join(NOISE_LEVELS)})")
    return dict(NOISE_LEVELS[noise])


def resample(motion: Motion, rate_hz: float) -> Motion:
    """The clip at `rate_hz`: local rotations slerped, translations linear.
    Samples at k / rate_hz for every k within the clip's duration."""
    F = motion.frames
    dt = motion.frame_time
    if abs(rate_hz * dt - 1.0) < 1e-9 or F < 2:
        return motion
    dur = (F - 1) * dt
    n = int(math.floor(dur * rate_hz + 1e-9)) + 1
    x = np.arange(n) / rate_hz / dt
    i0 = np.minimum(np.floor(x).astype(int), F - 2)
    w = (x - i0)
    r0, r1 = motion.rotations[i0], motion.rotations[i0 + 1]
    rot = Q.slerp(r0, r1, np.broadcast_to(w[:, None], r0.shape[:2]))
    t0, t1 = motion.translations[i0], motion.translations[i0 + 1]
    tr = t0 + (t1 - t0) * w[:, None, None]
    return Motion(motion.skeleton, rot, tr, 1.0 / rate_hz)


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _yaw_of(q):
    """Heading angle (radians about +Y) of rotations q (..., 4): the twist about Y."""
    return 2.0 * np.arctan2(q[..., 2], q[..., 0])


def _random_rotations(rng, n):
    """n uniformly random unit quaternions (w, x, y, z), w >= 0."""
    q = Q.normalize(rng.normal(size=(n, 4)))
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def _character(motion: Motion, source: str):
    from ..character.model import character_from_skeleton
    try:
        ch = character_from_skeleton(motion.skeleton, source=source, motion=motion)
    except CharacterError as e:
        raise CharacterError(f"{source}: no recognizable limbs ({e})") from None
    missing = [r for r in SITE_ROLES.values() if r not in ch.roles]
    if missing:
        raise CharacterError(f"{source}: no recognizable limbs for the sensors "
                             f"(missing {', '.join(missing)})")
    return ch


# ---------------------------------------------------------------- the actor

def build_truth(motion: Motion, character, rate_hz: float, calibration_s: float, blend_s: float,
                pose: str = "T", rng=None, arms_down_deg: float = 0.0):
    """Hold + blend + clip as one Motion at rate_hz. pose: the hold's pose, "T" (the
    character's T-pose, its arms arms_down_deg below horizontal) or "N" (arms hanging at the
    sides, palms in: the T-pose's arms turned
    down about the forward axis by N_POSE_DEG, elbows relaxed by up to N_POSE_ELBOW_DEG; rng
    draws those angles).

    Returns (truth Motion, hold frames H, blend frames B)."""
    clip = resample(motion, rate_hz)
    skel = clip.skeleton
    J = skel.n
    H = int(round(calibration_s * rate_hz))
    B = int(round(blend_s * rate_hz))
    h = character.roles["hips"]
    tp_local = np.asarray(character.tpose, dtype=float)
    if pose == "N":
        tp_local = n_pose(character, tp_local, rng if rng is not None else np.random.default_rng(0))
    elif arms_down_deg:
        tp_local = n_pose(character, tp_local, None, down_deg=arms_down_deg)
    tp_g, _ = fk(skel, tp_local[None], skel.offsets[None])
    tp_g = tp_g[0]

    R0 = clip.rotations[0]
    T0 = clip.translations[0]
    g0, p0 = fk(skel, R0[None], T0[None])
    g0, p0 = g0[0], p0[0]
    # heading: the yaw taking the T-pose hips (facing +Z) to the clip's start hips
    rel = Q.mul(g0[h], Q.conj(tp_g[h]))
    yaw = float(_yaw_of(rel))
    qy = Q.from_axis_angle(np.array([0.0, 1.0, 0.0]), yaw)

    anc = set(skel.chain(h)[:-1])
    hold_r = tp_local.copy()
    for a in anc:
        hold_r[a] = R0[a]
    par = int(skel.parents[h])
    g_par = g0[par] if par >= 0 else Q.IDENTITY
    # ancestors of the hips keep the clip's frame-0 values, so their globals are g0's
    hold_r[h] = Q.mul(Q.conj(g_par), Q.mul(qy, tp_g[h]))
    hold_t = T0.copy()
    _, ph = fk(skel, hold_r[None], hold_t[None])
    ph = ph[0]
    _, tp_p = fk(skel, tp_local[None], skel.offsets[None])
    # the hips subtree of the hold is the T-pose's turned about +Y: same heights
    lowest = ph[h, 1] + (tpose_floor(character) - tp_p[0, h, 1])
    delta = np.array([p0[h, 0] - ph[h, 0], FLOOR_Y / skel.units_m - lowest, p0[h, 2] - ph[h, 2]])
    hold_t[h] = hold_t[h] + Q.inv_rotate(g_par, delta)

    F = H + B + clip.frames
    rot = np.empty((F, J, 4))
    tr = np.empty((F, J, 3))
    rot[:H] = hold_r
    tr[:H] = hold_t
    if B:
        w = _smoothstep((np.arange(H, H + B) - (H - 1)) / (B + 1.0))
        rot[H:H + B] = Q.slerp(np.broadcast_to(hold_r, (B, J, 4)), np.broadcast_to(R0, (B, J, 4)),
                               np.broadcast_to(w[:, None], (B, J)))
        tr[H:H + B] = hold_t + (T0 - hold_t) * w[:, None, None]
    rot[H + B:] = clip.rotations
    tr[H + B:] = clip.translations
    return Motion(skel, rot, tr, 1.0 / rate_hz), H, B


def n_pose(character, tp_local: np.ndarray, rng, down_deg: float | None = None) -> np.ndarray:
    """The character's local rotations (J, 4) in an N-pose: each arm turned down from its T-pose
    about the forward axis (+Z) by an angle drawn from N_POSE_DEG (palms turn in with it), the
    elbow bent forward by up to N_POSE_ELBOW_DEG; down_deg: both arms turned down by that angle,
    the elbows straight (a T-pose held with the arms drooping)."""
    skel = character.skeleton
    r = character.roles
    out = np.array(tp_local, dtype=float)
    g, _ = fk(skel, out[None], skel.offsets[None])
    g = g[0]
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        ua, fa = r[f"{side}_upper_arm"], r[f"{side}_forearm"]
        down = np.radians(rng.normal(*N_POSE_DEG) if down_deg is None else down_deg)
        q = Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), -sgn * down)
        par = skel.parents[ua]
        g_ua = Q.mul(q, g[ua])
        out[ua] = Q.mul(Q.conj(g[par]), g_ua) if par >= 0 else g_ua
        # the elbow: the forearm turns forward about the (turned) hinge, the lateral axis of the T-pose
        bend = np.radians(rng.uniform(*N_POSE_ELBOW_DEG)) if down_deg is None else 0.0
        hinge = Q.rotate(q, np.array([0.0, sgn * 1.0, 0.0]))     # T-pose: +Y x arm = forward bend
        g2, _ = fk(skel, out[None], skel.offsets[None])
        g_fa = Q.mul(Q.from_axis_angle(hinge, bend), g2[0][fa])
        out[fa] = Q.mul(Q.conj(g2[0][skel.parents[fa]]), g_fa)
    return out


def tpose_floor(character) -> float:
    """Height of the floor under the character's T-pose, in `tpose_fk`
    coordinates (skeleton units): the character's own floor where its rig
    profile knows the flat-stance ankle height (so the feet stand as in the
    rig's clips), else the lowest joint or non-zero end site below the hips."""
    prof = character.info.get("profile") if isinstance(getattr(character, "info", None), dict) else None
    if prof and prof.get("ankle_height"):
        return float(character.floor_y)
    skel = character.skeleton
    g, p = fk(skel, np.asarray(character.tpose, dtype=float)[None], skel.offsets[None])
    g, p = g[0], p[0]
    h = character.roles["hips"]
    below = [j for j in range(skel.n) if h in skel.chain(j)]
    ys = [p[j, 1] for j in below]
    ys += [(p[j] + Q.rotate(g[j], e))[1] for j, e in skel.end_sites.items()
           if j in below and np.linalg.norm(e) > 0]
    return float(min(ys))


def make_mounts(skel, character, rng, sites=SITES, setup: "Setup | None" = None) -> dict:
    """Seeded sensor mounts: site -> bone, offset (bone frame, skeleton units), rotation.
    setup.straps chooses each sensor's place on its segment (STRAPS; default: the documented
    sites); a strap above the wrist or the ankle rides on the forearm or shank."""
    tp_g, tp_p = fk(skel, np.asarray(character.tpose, dtype=float)[None], skel.offsets[None])
    tp_g, tp_p = tp_g[0], tp_p[0]
    rots = _random_rotations(rng, len(sites))
    out = {}
    for k, s in enumerate(sites):
        place = setup.place(s) if setup is not None else DEFAULT_STRAPS[strap_kind(s)]
        kind = strap_kind(s)
        side = s.split("_")[0] if s.endswith(("_hand", "_foot")) else ""
        role, nominal, axis, spread = STRAPS[kind][place]
        v = np.asarray(nominal, dtype=float).copy()
        if side == "right" or (kind == "hip" and place == "side" and rng.random() < 0.5):
            v[0] = -v[0]
        j_end = int(character.roles[SITE_ROLES[s]])
        j = int(character.roles[f"{side}_{role}" if side else role])
        ang = np.radians(np.clip(rng.normal(0.0, spread), -3 * spread, 3 * spread))
        ax = np.asarray(axis, dtype=float) if axis is not None else Q.normalize(rng.normal(size=3))
        v = Q.rotate(Q.from_axis_angle(ax, ang), v)
        if j != j_end:                       # on the bone above: from the joint below, moved to the bone's own
            v = v + (tp_p[j_end] - tp_p[j]) * skel.units_m
        off = Q.inv_rotate(tp_g[j], v) / skel.units_m
        out[s] = {"bone": skel.names[j], "joint": j, "offset": off, "rotation": rots[k], "place": place}
    return out


def sensor_poses(skel, grot, gpos, mounts, sites=SITES, loose: dict | None = None, rate_hz: float = 30.0,
                 start: int = 0, rng=None):
    """World sensor poses from FK: (F, S, 3) metres, (F, S, 4). loose: site -> degrees per
    minute a loose strap's mount turns (about a random axis of the bone, from frame `start`),
    carrying its offset with it."""
    js = [mounts[s]["joint"] for s in sites]
    off = np.stack([mounts[s]["offset"] for s in sites])
    rq = np.stack([mounts[s]["rotation"] for s in sites])
    g = grot[:, js]
    F = g.shape[0]
    offs = np.broadcast_to(off, g.shape[:-1] + (3,))
    rqs = np.broadcast_to(rq, g.shape)
    if loose:
        rng = rng if rng is not None else np.random.default_rng(0)
        offs, rqs = offs.copy(), rqs.copy()
        t = np.maximum(np.arange(F) - start, 0) / rate_hz / 60.0          # minutes after the hold
        for k, s in enumerate(sites):
            if s in loose:
                ax = Q.normalize(rng.normal(size=3))
                drift = Q.from_axis_angle(np.broadcast_to(ax, (F, 3)), np.radians(loose[s]) * t)
                offs[:, k] = Q.rotate(drift, off[k])
                rqs[:, k] = Q.mul(drift, rq[k])
    p = (gpos[:, js] + Q.rotate(g, offs)) * skel.units_m
    q = Q.normalize(Q.mul(g, rqs))
    return p, q


# ---------------------------------------------------------------- the transmitter

def place_transmitter(hips_xz: np.ndarray, tilt_deg: float, rng, floor_y: float = 0.0,
                      hold_pts: np.ndarray | None = None):
    """A stand 1 m high, 40-80 cm beside the path, facing it, tilted up to tilt_deg.

    hips_xz: (F, 2) metres, the actor's path (world x, z); floor_y: metres.
    hold_pts: (N, 3) metres, the sensors during the calibration hold; the
    stand goes where all of them are well within range.
    Returns (position (3,), R (3, 3) columns = transmitter axes in world)."""
    c = hips_xz.mean(axis=0)
    u, sv, vt = np.linalg.svd(hips_xz - c, full_matrices=False)
    spread = sv[0] / math.sqrt(max(len(hips_xz), 1))
    best = None
    for _ in range(40):
        beside = rng.uniform(*STAND_BESIDE_M)
        if spread > 0.3:
            ax = vt[0]
            s = (hips_xz - c) @ ax
            start = s[0]
            toward_mid = 0.5 * (s.min() + s.max()) - start
            along = rng.uniform(0.0, 0.8) * toward_mid
            along = float(np.clip(along, -MAX_ALONG_M, MAX_ALONG_M))
            k = int(np.argmin(np.abs(s - (start + along))))
            base = hips_xz[k]
            side = np.array([-ax[1], ax[0]]) * rng.choice([-1.0, 1.0])
        else:
            base = c
            az = rng.uniform(0, 2 * math.pi)
            side = np.array([math.sin(az), math.cos(az)])
        pos = base + beside * side
        dmin = float(np.min(np.linalg.norm(hips_xz - pos, axis=1)))
        score = abs(dmin - beside) if dmin >= STAND_BESIDE_M[0] else 10.0 + STAND_BESIDE_M[0] - dmin
        if hold_pts is not None:
            p3 = np.array([pos[0], floor_y + STAND_HEIGHT_M, pos[1]])
            reach = float(np.max(np.linalg.norm(hold_pts - p3, axis=-1)))
            if reach > HOLD_RANGE_M:
                score += 100.0 + reach
        if best is None or score < best[0]:
            best = (score, pos)
        if score < 0.02:
            break
    pos2 = best[1]
    k = int(np.argmin(np.linalg.norm(hips_xz - pos2, axis=1)))
    look = hips_xz[k] - pos2 if spread > 0.3 else c - pos2
    look_yaw = math.atan2(look[0], look[1]) + math.radians(rng.normal(0.0, 6.0))
    fwd = np.array([math.sin(look_yaw), 0.0, math.cos(look_yaw)])
    down = np.array([0.0, -1.0, 0.0])
    right = np.cross(down, fwd)
    R = np.stack([fwd, right, down], axis=1)
    tilt = math.radians(rng.uniform(0.0, tilt_deg))
    az = rng.uniform(0, 2 * math.pi)
    qt = Q.from_axis_angle(np.array([math.cos(az), 0.0, math.sin(az)]), tilt)
    R = Q.to_matrix(qt) @ R
    return np.array([pos2[0], floor_y + STAND_HEIGHT_M, pos2[1]]), R


def place_transmitter_at(hips_xz: np.ndarray, hold_pts: np.ndarray, distance_m: float, tilt_deg: float, rng,
                         floor_y: float = 0.0, path_xz: np.ndarray | None = None):
    """A stand 1 m high, so far from the hold that the farthest sensor of the hold is
    `distance_m` away (metres), facing the actor, tilted up to tilt_deg: in a random direction,
    or, when the actor travels (path_xz (F, 2), the hips), ahead of the way the actor goes (so the
    take does not end at once). hips_xz (2,): the hips at the hold.
    Returns (position (3,), R (3, 3) columns = axes)."""
    az = rng.uniform(0, 2 * math.pi)
    d2 = np.array([math.sin(az), math.cos(az)])
    if path_xz is not None and len(path_xz):
        far = path_xz[int(np.argmax(np.linalg.norm(path_xz - hips_xz, axis=-1)))] - hips_xz
        if np.linalg.norm(far) > 0.3:
            d2 = far / np.linalg.norm(far)

    def stand(r):
        xz = hips_xz + r * d2
        return np.array([xz[0], floor_y + STAND_HEIGHT_M, xz[1]])

    lo, hi = 0.0, distance_m
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if np.max(np.linalg.norm(hold_pts - stand(mid), axis=-1)) < distance_m:
            lo = mid
        else:
            hi = mid
    pos = stand(lo)
    look = hips_xz - pos[[0, 2]]
    look_yaw = math.atan2(look[0], look[1]) + math.radians(rng.normal(0.0, 6.0))
    fwd = np.array([math.sin(look_yaw), 0.0, math.cos(look_yaw)])
    down = np.array([0.0, -1.0, 0.0])
    R = np.stack([fwd, np.cross(down, fwd), down], axis=1)
    tilt = math.radians(rng.uniform(0.0, tilt_deg))
    taz = rng.uniform(0, 2 * math.pi)
    R = Q.to_matrix(Q.from_axis_angle(np.array([math.cos(taz), 0.0, math.sin(taz)]), tilt)) @ R
    return pos, R


# ---------------------------------------------------------------- the device

class _Field:
    """A smooth random distortion field: a few plane waves in space, unit-ish rms."""

    def __init__(self, rng, waves: int = 5):
        k = rng.normal(size=(waves, 3))
        k /= np.linalg.norm(k, axis=1, keepdims=True)
        lam = rng.uniform(1.5, 4.0, size=(waves, 1))
        self.k = 2 * math.pi * k / lam
        self.phase = rng.uniform(0, 2 * math.pi, size=waves)
        self.amp = rng.normal(size=(waves, 3)) * math.sqrt(2.0 / waves) * 0.36

    def __call__(self, p):
        arg = p @ self.k.T + self.phase
        return np.sin(arg) @ self.amp


def _noise(p_tx, q_tx, par, rng, H, B):
    """Noise, distortion, spikes and dropouts, in the transmitter frame.

    p_tx (F, S, 3) metres, q_tx (F, S, 4). Returns the noisy copies and the
    fault lists (glitches, dropouts, dropped mask)."""
    F, S = p_tx.shape[:2]
    r2 = np.sum(p_tx ** 2, axis=-1, keepdims=True)            # (r / 1 m)^2
    p = p_tx.copy()
    q = q_tx.copy()
    if par["distort_cm"] > 0:
        p += par["distort_cm"] * 0.01 * r2 * _Field(rng)(p_tx)
    if par["pos_cm"] > 0:
        p += rng.normal(size=p.shape) * (par["pos_cm"] * 0.01) * r2
    if par["rot_deg"] > 0:
        rv = rng.normal(size=(F, S, 3)) * np.radians(par["rot_deg"]) * r2
        q = Q.mul(Q.from_rotvec(rv), q)
    glitches = []
    if par["glitch_rate"] > 0:
        n = int(rng.poisson(par["glitch_rate"] * F * S))
        for _ in range(n):
            f0 = int(rng.integers(0, F))
            b = int(rng.integers(0, S))
            ln = int(min(rng.integers(GLITCH_FRAMES[0], GLITCH_FRAMES[1] + 1), F - f0))
            d = Q.normalize(rng.normal(size=3)) * rng.uniform(*GLITCH_CM) * 0.01
            p[f0:f0 + ln, b] += d
            glitches.append([f0, b, ln])
        glitches.sort()
    dropped = np.zeros((F, S), dtype=bool)
    dropouts = []
    rate = par.get("_rate", 30.0)
    for _ in range(int(par["dropouts"])):
        ln = int(round(rng.uniform(*DROPOUT_S) * rate))
        ln = max(1, ln)
        lo, hi = H + B, F - ln - 1
        if hi <= lo:
            break
        f0 = int(rng.integers(lo, hi))
        b = int(rng.integers(0, S))
        dropped[f0:f0 + ln, b] = True
        dropouts.append([f0, b, ln])
    dropouts.sort()
    return p, Q.normalize(q), glitches, dropouts, dropped


def _corrupt(data: bytes, rate: float, rng) -> tuple[bytes, list]:
    """Flip one random bit in each of ~rate * len(data) random bytes."""
    if rate <= 0 or not data:
        return data, []
    n = int(rng.binomial(len(data), rate))
    if n == 0:
        return data, []
    arr = np.frombuffer(data, dtype=np.uint8).copy()
    where = np.sort(rng.choice(len(arr), size=n, replace=False))
    arr[where] ^= (1 << rng.integers(0, 8, size=n)).astype(np.uint8)
    return arr.tobytes(), [int(w) for w in where]


# ---------------------------------------------------------------- simulate

def simulate(motion: Motion, noise: str = "realistic", seed: int = 0, rate_hz: float | None = None,
             calibration_s: float = 2.0, blend_s: float = 1.0, source: str = "clip",
             progress=None, character=None, setup: Setup | None = None) -> SimResult:
    """Simulate a take of `motion` (see the module docstring).

    motion: the clip (any units, Y up). noise: "clean" | "realistic" | "harsh".
    seed: everything random (mounts, transmitter, noise, faults) follows it.
    rate_hz: output sample rate (None: the clip's). calibration_s / blend_s:
    the T-pose hold and the blend, seconds. source: the clip's name for
    messages and the sidecar. progress: optional callable(stage: str, done: int,
    total: int), called after each of the 6 stages. character: the clip
    skeleton's `Character` when the caller has it (default: built by rule,
    `character_from_skeleton(skel, motion=motion)`). setup: how the session was set up (Setup:
    bird order, strap sites, calibration pose, loose straps, the hold's distance from the
    transmitter; default: as the docs say). The default setup draws the same numbers as before
    setups existed, so its takes are unchanged.
    """
    from ..formats import fob

    par = noise_params(noise)
    if motion.frames < 1:
        raise DataError(f"{source}: the clip has no frames")
    if rate_hz is None:
        rate_hz = motion.fps
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise UsageError(f"--rate must be a positive number of samples per second, got {rate_hz}")
    if not (calibration_s >= 0 and blend_s >= 0):
        raise UsageError("--calibration-s and --blend-s must be >= 0")
    steps = 6

    def step(name, k):
        if progress is not None:
            progress(name, k, steps)

    rng = np.random.default_rng(seed)
    rng_mount, rng_tx, rng_noise, rng_bits = (np.random.default_rng(s) for s in rng.integers(0, 2 ** 63, 4))
    rng_setup = np.random.default_rng(rng.integers(0, 2 ** 63))
    setup = setup or Setup()
    setup.check()
    ch = _character(motion, source) if character is None else character
    if any(r not in ch.roles for r in SITE_ROLES.values()):
        raise CharacterError(f"{source}: the character lacks a joint for a sensor site")
    truth, H, B = build_truth(motion, ch, float(rate_hz), calibration_s, blend_s, pose=setup.pose, rng=rng_setup,
                              arms_down_deg=setup.arms_down_deg)
    step("pose", 1)
    skel = truth.skeleton
    grot, gpos = fk(skel, truth.rotations, truth.translations)
    mounts = make_mounts(skel, ch, rng_mount, setup=setup)
    sp, sq = sensor_poses(skel, grot, gpos, mounts, loose=setup.loose, rate_hz=float(rate_hz), start=H + B,
                          rng=rng_setup)
    if tuple(setup.plug) != tuple(SITES):
        # birds plugged in another order: bird b carries the sensor strapped to setup.plug[b]
        cols = [SITES.index(x) for x in setup.plug]
        sp, sq = sp[:, cols], sq[:, cols]
    step("sensors", 2)
    h = ch.roles["hips"]
    hips = gpos[:, h] * skel.units_m
    hold_pts = sp[:max(H, 1)].reshape(-1, 3)
    if setup.hold_distance_m:
        T, R = place_transmitter_at(hips[0, [0, 2]], hold_pts, setup.hold_distance_m, par["tilt_deg"], rng_tx,
                                    FLOOR_Y, path_xz=hips[:, [0, 2]])
    else:
        T, R = place_transmitter(hips[:, [0, 2]], par["tilt_deg"], rng_tx, FLOOR_Y, hold_pts=hold_pts)
    qR = Q.from_matrix(R)

    # range crop
    p_tx = (sp - T) @ R                                        # (F, S, 3) = R^T (p - T)
    rng_m = np.linalg.norm(p_tx, axis=-1).max(axis=1)
    out = np.nonzero(rng_m > RANGE_LIMIT_M)[0]
    source_frames = truth.frames
    cropped = bool(out.size)
    if cropped:
        end = int(out[0])
        if end <= H:
            raise DataError(f"{source}: the actor is out of the transmitter's range "
                            f"{'during the calibration hold' if H else 'from the start'}")
        truth = Motion(skel, truth.rotations[:end], truth.translations[:end], truth.frame_time)
        grot, gpos, sp, sq, p_tx = grot[:end], gpos[:end], sp[:end], sq[:end], p_tx[:end]
    F = truth.frames
    q_tx = Q.normalize(Q.mul(Q.conj(qR), sq))
    max_range = float(np.linalg.norm(p_tx, axis=-1).max())
    step("transmitter", 3)

    par_i = dict(par, _rate=float(rate_hz))
    pn, qn, glitches, dropouts, dropped = _noise(p_tx, q_tx, par_i, rng_noise, H, B)
    noisy_pos = pn @ R.T + T
    noisy_quat = Q.normalize(Q.mul(qR, qn))
    flipped = pn[..., 0] < 0
    rep = np.where(flipped[..., None], -pn, pn)
    rep[dropped] = np.nan
    qrep = qn.copy()
    qrep[dropped] = np.nan
    step("noise", 4)

    qdev = Q.conj(qn)
    qdev = qdev * np.where(qdev[..., :1] < 0, -1.0, 1.0)
    qdev[dropped] = np.nan
    for site, (a_s, b_s) in setup.frozen.items():
        b = list(setup.plug).index(site)
        a = min(F - 1, int(round(a_s * rate_hz)))
        e = F if b_s is None else min(F, int(round(b_s * rate_hz)))
        ok = np.flatnonzero(np.isfinite(rep[:a + 1, b, 0]))
        k = int(ok[-1]) if ok.size else a
        rep[a:e, b], qdev[a:e, b] = rep[k, b], qdev[k, b]
    data = fob.encode_frames(rep / INCH, qdev, full_scale_in=FULL_SCALE_IN)
    data, corrupted = _corrupt(data, par["corrupt_rate"], rng_bits)
    step("encode", 5)

    cal_end = H / rate_hz
    header = {
        "source": "simulate",
        "birds": len(SITES), "sites": list(SITES), "addresses": list(range(1, len(SITES) + 1)),
        "full_scale_in": FULL_SCALE_IN, "hemisphere": "forward",
        "quaternion_convention": "conjugate-scalar-first",
        "model": "Ascension Flock of Birds (simulated)",
        "take": {"simulated": True, "clip": source, "noise": noise, "seed": int(seed),
                 "calibration_s": [0.0, cal_end], "blend_s": B / rate_hz,
                 "frames": F, "cropped_at_range": cropped},
    }
    if setup != Setup():
        header["take"]["setup"] = setup.as_dict()
    markers = ([(0.0, "calibration", f"{setup.pose}-pose hold 0.000-{cal_end:.3f} s (simulated)")]
               if H and setup.marker else [])
    res = SimResult(
        truth=truth, data=data, header=header, markers=markers, rate_hz=float(rate_hz),
        sensor_pos=sp, sensor_quat=sq, noisy_pos=noisy_pos, noisy_quat=noisy_quat,
        pos_tx=rep, quat_tx=qrep, flipped=flipped, valid=~dropped,
        transmitter_pos=T, transmitter_rot=R, transmitter_quat=qR, mounts=mounts,
        glitches=glitches, dropouts=dropouts, corrupted_bytes=corrupted,
        calibration_frames=(0, H), blend_frames=(H, H + B), source_frames=int(source_frames),
        cropped_at_range=cropped, max_range_m=max_range, noise=noise, noise_params=par,
        seed=int(seed), clip_name=source, extra={"setup": setup})
    step("done", 6)
    return res


def poses_npz_arrays(res: SimResult) -> dict:
    """The noisy world sensor poses as the shared captures' NAME.poses.npz holds
    them: position_cm (F, 7, 3), quat_xyzw (F, 7, 4), sites, rate_hz,
    calibration_frames (2,)."""
    return {"position_cm": res.noisy_pos * 100.0, "quat_xyzw": Q.to_xyzw(res.noisy_quat),
            "sites": np.array(res.sites), "rate_hz": np.array(res.rate_hz),
            "calibration_frames": np.array(res.calibration_frames, dtype=np.int64)}


def write_outputs(res: SimResult, take_path: str, truth_path: str | None = None,
                  raw_path: str | None = None, sidecar_path: str | None = None,
                  force: bool = False, poses_path: str | None = None) -> None:
    """Write the log (and the truth BVH, raw byte stream, JSON sidecar, poses
    .npz), atomically."""
    from ..fileio import atomic_output, check_output_path
    from ..formats import bvh
    from ..take import m7log
    for p in (take_path, truth_path, raw_path, sidecar_path, poses_path):
        if p is not None:
            check_output_path(p, force=force)
    m7log.write_synthetic(take_path, res.header, res.data, res.rate_hz, res.markers, force=force)
    if truth_path is not None:
        bvh.write(truth_path, res.truth, force=force)
    if raw_path is not None:
        with atomic_output(raw_path, force=force) as f:
            f.write(res.data)
    if sidecar_path is not None:
        with atomic_output(sidecar_path, force=force) as f:
            f.write((json.dumps(res.sidecar(), indent=1) + "\n").encode())
    if poses_path is not None:
        with atomic_output(poses_path, force=force) as f:
            np.savez_compressed(f, **poses_npz_arrays(res))


def simulate_file(clip_path: str, **kw) -> SimResult:
    """`simulate` on a BVH file."""
    import os

    from ..formats import bvh
    m = bvh.load(clip_path)
    kw.setdefault("source", os.path.basename(clip_path))
    return simulate(m, **kw)
