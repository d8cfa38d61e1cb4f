"""The session's setup, read off the take itself: which bird is on which body site and which
pose the actor holds for calibration (docs/calibration.md).

People plug birds in another order than the log says, calibrate in a T-pose or an N-pose, and
stand wherever the room allows. Before anything uses the sites' names, the solve looks at the
take without them:

  1. the still holds of all sensors (`still_windows`, no site names needed; the threshold grows
     with each sensor's own noise, which grows with its range);
  2. in each hold, the seven positions as a standing body (`read_hold`): the head is the highest,
     the feet the two lowest, the hands the pair that stands out to the sides (a T-pose: arms out,
     palms down) or hangs at the sides below the belt (an N-pose: arms down, palms in), the chest
     above the hip; a pose that is neither (hands on the hips, an A-pose, arms crossed) is not a
     calibration hold;
  3. left and right: each hand pairs with the foot on its side (`pair_sides`), which leaves one
     question -- which side is the actor's left, i.e. which way the actor faced -- for the motion
     to answer after calibration (`facing_evidence`): raised feet go back (knees bend backwards),
     the trunk bends forwards, hands near the trunk are in front of it.

Conventions: `SensorStreams` (metres, transmitter frame, +Z down: up is -Z to within the stand's
tilt); a labeling is a tuple of site names in bird order; frames are sample indices.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from .. import quat as Q
from ..errors import CalibrationError
from ..take.streams import SITES
from .filters import moving_mean

PROBE_S = 180.0        # seconds of the take the site identification reads (and around a calibration marker)
HOLD_MIN_S = 0.6       # a calibration hold lasts at least this long
STILL_WINDOW_S = 0.5   # stillness is judged over windows this long
STILL_M = 0.02         # a still sensor's smoothed position scatters less than this (plus its noise)
NOISE_K = 3.0          # how many of its noise's standard deviations a still sensor may scatter more
POSES = ("T", "N")
PAIRS = (("left_hand", "right_hand"), ("left_foot", "right_foot"))
# The facing evidence is compared between the two ways round (facing_contrast). Measured on
# simulated takes of all 174 shared clips plugged right, with random strap sites and poses
# (each labeling calibrated, the right one's contrast against its mirror): realistic noise -- the mirror never led (worst -0.28), below 1.5 in 3; harsh noise --
# the mirror led in 2 (worst -0.84), below 1.5 in 10. A take read off the data is solved when the
# contrast passes FACING_WEAK (no take of the 348 was solved mirrored), else stopped with the error
# naming both orders.
FACING_DECISIVE = 4.0  # the contrast against the log's left and right that overturns them
FACING_WEAK = 1.5      # below this the motion cannot tell which way the actor faced

# A standing body in the hold, as fractions of H = head sensor height above the feet sensors
# (measured on the simulated holds of the shared clips' actors with every strap site:
# T: hands' spread 0.77-0.91 H at 0.86-0.90 H high; N: spread 0.26-0.38 H, 0.48-0.58 H high;
# hip sensor 0.60-0.64 H, chest 0.82-0.86 H, both within 0.12 H of the body's axis),
# with room for people who hold it less well.
POSE_RULES = {
    "T": {"spread": (0.62, 1.15), "hand_h": (0.72, 1.02), "hand_dh": 0.10, "hand_off": (0.28, 0.65)},
    "N": {"spread": (0.14, 0.52), "hand_h": (0.34, 0.64), "hand_dh": 0.08, "hand_off": (0.06, 0.30)},
}
TRUNK_OFF_MAX = 0.22   # hip and chest sensors stand within this of the body's axis (fraction of H)
BODY_H_M = (0.9, 2.3)  # head sensor above the feet sensors, metres: a standing person


@dataclass
class Hold:
    """A still window read as a standing body: its frames, the pose, and the birds' roles
    (bird indices; the hands and feet as side A / side B, A being the side the first hand is on)."""
    window: tuple
    pose: str
    head: int
    chest: int | None
    hip: int
    hands: tuple            # (bird on side A, bird on side B)
    feet: tuple             # (bird on side A, bird on side B), paired with the hands by side
    cost: float
    height_m: float
    range_m: float          # the farthest sensor from the transmitter, metres
    paired_by_m: float      # how far apart the feet stand across the body (the pairing's margin)
    positions: np.ndarray | None = None   # (S, 3) the sensors in the hold (on the branches read)

    def labeling(self, a_is_left: bool, n: int) -> tuple:
        lab = [""] * n
        lab[self.head] = "head"
        lab[self.hip] = "hip"
        if self.chest is not None:
            lab[self.chest] = "chest"
        sa, sb = ("left", "right") if a_is_left else ("right", "left")
        lab[self.hands[0]], lab[self.hands[1]] = f"{sa}_hand", f"{sb}_hand"
        lab[self.feet[0]], lab[self.feet[1]] = f"{sa}_foot", f"{sb}_foot"
        return tuple(lab)


@dataclass
class SiteMap:
    """Which bird is on which site. sites: as found (bird order); claimed: as the log (or the
    user) says; mirror: the labeling with left and right the other way round (the one question
    the hold cannot answer), None when the facing was decided; how: "given" (--sites), "log"
    (the data agree with the log), "found" (the data say otherwise), "assumed" (the data could
    not tell left from right and the log's is kept)."""
    sites: tuple
    claimed: tuple
    how: str
    hold: Hold | None = None
    mirror: tuple | None = None
    facing: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return tuple(self.sites) != tuple(self.claimed)

    def describe_change(self) -> str:
        """'bird 4 is on the right hand and bird 5 on the left hand' (the birds whose site differs)."""
        parts = [f"bird {k + 1} is on the {s.replace('_', ' ')}" for k, (s, c) in
                 enumerate(zip(self.sites, self.claimed)) if s != c]
        return ", ".join(parts[:-1]) + (" and " if len(parts) > 1 else "") + parts[-1] if parts else ""

    def as_dict(self) -> dict:
        d = {"sites": list(self.sites), "log_sites": list(self.claimed), "how": self.how,
             "changed": self.changed, "notes": list(self.notes)}
        if self.hold is not None:
            d["hold"] = {"frames": [int(self.hold.window[0]), int(self.hold.window[1])], "pose": self.hold.pose,
                         "height_m": round(self.hold.height_m, 3), "range_m": round(self.hold.range_m, 3)}
        if self.facing:
            d["facing"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in self.facing.items()}
        return d


def parse_sites(spec, birds: int | None) -> tuple:
    """--sites: the site of each bird, comma separated (or a list). Every site at most once;
    birds: the take's count of birds (None: not checked)."""
    items = [x.strip() for x in (spec.split(",") if isinstance(spec, str) else spec)]
    if birds is not None and len(items) != birds:
        raise CalibrationError(f"--sites {','.join(items)}: the take has {birds} birds, {len(items)} sites given")
    bad = [x for x in items if x not in SITES]
    if bad:
        raise CalibrationError(f"--sites: unknown site {bad[0]!r} (expected {', '.join(SITES)})")
    dup = sorted({x for x in items if items.count(x) > 1})
    if dup:
        raise CalibrationError(f"--sites: two birds on the {dup[0].replace('_', ' ')} (each site at most once)")
    return tuple(items)


def check_labeling(sites, where: str = "the log") -> None:
    """Two birds on one site, or a site the solve needs missing: one clear error."""
    dup = sorted({x for x in sites if list(sites).count(x) > 1})
    if dup:
        raise CalibrationError(f"{where} puts two birds on the {dup[0].replace('_', ' ')}; give each bird's site "
                               "with --sites, e.g. --sites " + ",".join(SITES))


# ------------------------------------------------------------------ stillness

def _rows(pos: np.ndarray, k: int) -> np.ndarray:
    """Sensor k's positions of pos (F, S, 3) as a C-ordered (3, F) copy: each coordinate's
    samples contiguous for the moving means along time, one sensor at a time (a 1-hour take at
    100 Hz: 9 MB, under glibc's mmap threshold, where the whole (F, S, 3) strided took 3.6 s)."""
    return np.ascontiguousarray(np.asarray(pos[:, k, :], dtype=float).T)


def noise_level(pos: np.ndarray, rate_hz: float) -> np.ndarray:
    """Each sensor's noise (metres, standard deviation per axis) in positions pos (F, S, 3):
    the median over the take of the scatter about a 0.2 s moving mean (a robust floor: motion
    only adds to it)."""
    return np.array([_noise_level(_rows(pos, k), rate_hz) for k in range(pos.shape[1])])


def _noise_level(X: np.ndarray, rate_hz: float) -> float:
    """noise_level of one sensor's (3, F) rows."""
    F = X.shape[-1]
    n = max(3, int(round(0.2 * rate_hz)) | 1)
    if F < 2 * n:
        return 0.0
    r = X - moving_mean(X, n, axis=-1)
    return float(np.median(np.sqrt(np.mean(r * r, axis=0)))) * np.sqrt(n / max(n - 1, 1))


def still_mask(pos: np.ndarray, rate_hz: float, noise: np.ndarray | None = None) -> np.ndarray:
    """(F,) frames where every sensor is still: over a window of STILL_WINDOW_S the sensor's
    position scatters less than STILL_M plus NOISE_K times what its own noise (noise (S,),
    per axis) leaves after the window's averaging."""
    F, S = pos.shape[:2]
    n = max(3, int(round(STILL_WINDOW_S * rate_hz)))
    if F < n:
        return np.zeros(F, dtype=bool)
    still = np.ones(F, dtype=bool)
    for k in range(S):                                                    # a sensor at a time (see _rows)
        X = _rows(pos, k)
        nz = _noise_level(X, rate_hz) if noise is None else noise[k]
        m1 = moving_mean(X, n, axis=-1)
        m2 = moving_mean(X * X, n, axis=-1)
        sd = np.sqrt(np.maximum(np.sum(m2 - m1 * m1, axis=0), 0.0))      # (F,), 3-D scatter
        still &= sd < STILL_M + NOISE_K * np.sqrt(3.0) * nz
    return still


def runs(mask: np.ndarray, min_len: float) -> list:
    """(start, end) of the runs of True in mask at least min_len long."""
    edges = np.nonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))[0].reshape(-1, 2)
    return [(int(a), int(b)) for a, b in edges if b - a >= min_len]


# ------------------------------------------------------------------ the hold as a body

def _compact_signs(P: np.ndarray) -> np.ndarray:
    """Signs (S,) of +-1 that make the points P (S, 3) (each known up to the hemisphere's sign)
    the most compact body: the least sum of distances to their median. A body stands within a
    metre or so of itself; a point mirrored through the transmitter lands metres away."""
    S = P.shape[0]
    best, best_s = None, np.ones(S)
    for signs in itertools.product((1.0, -1.0), repeat=S - 1):
        s = np.array((1.0,) + signs)
        X = P * s[:, None]
        c = np.median(X, axis=0)
        cost = float(np.sum(np.linalg.norm(X - c, axis=-1)))
        if best is None or cost < best:
            best, best_s = cost, s
    # the whole body mirrored is as compact: the one below the transmitter's feet level is wrong
    # (the feet are below a stand 1 m high; +Z is down)
    X = P * best_s[:, None]
    if np.sort(X[:, 2])[-2:].mean() < np.median(X[:, 2]):
        best_s = -best_s
    return best_s


def _in(v: float, lo_hi) -> float:
    """0 inside [lo, hi], else the distance outside in units of the range's width."""
    lo, hi = lo_hi
    w = hi - lo
    return 0.0 if lo <= v <= hi else (lo - v if v < lo else v - hi) / w


def _pose_cost(P: np.ndarray, up: np.ndarray, head: int, feet, hands, hip: int, chest, pose: str):
    """How far the sensors P (S, 3) with these roles are from standing in `pose` (0: within
    POSE_RULES), and H (head sensor above the feet sensors, metres); None if nobody stands so."""
    h = P @ up
    hf = 0.5 * (h[feet[0]] + h[feet[1]])
    H = float(h[head] - hf)
    if not (BODY_H_M[0] <= H <= BODY_H_M[1]) or h[head] < np.max(np.delete(h, head)):
        return None
    flat = P - np.outer(P @ up, up)

    def horiz(v):
        return float(np.linalg.norm(v - (v @ up) * up))

    axis = 0.5 * (flat[head] + 0.5 * (flat[feet[0]] + flat[feet[1]]))
    a, b = hands
    cost = 0.0
    if chest is not None:
        cost += _in((h[chest] - h[hip]) / H, (0.08, 0.45))
    for k in (hip,) + ((chest,) if chest is not None else ()):
        cost += _in(horiz(flat[k] - axis) / H, (0.0, TRUNK_OFF_MAX))
        cost += _in((h[k] - hf) / H, (0.4, 0.95))
    rule = POSE_RULES[pose]
    spread = horiz(P[a] - P[b]) / H
    hand_h = (0.5 * (h[a] + h[b]) - hf) / H
    hand_dh = abs(h[a] - h[b]) / H
    hand_off = 0.5 * (horiz(flat[a] - axis) + horiz(flat[b] - axis)) / H
    cost += (_in(spread, rule["spread"]) + _in(hand_h, rule["hand_h"]) + max(hand_dh - rule["hand_dh"], 0) * 10
             + _in(hand_off, rule["hand_off"]))
    # the hands hang below the hip sensor in an N-pose, stand about the chest's height in a T-pose
    if pose == "N" and hand_h > (h[hip] - hf) / H + 0.02:
        cost += 1.0
    if pose == "T" and chest is not None and hand_h < (h[chest] - hf) / H - 0.1:
        cost += 1.0
    return cost, H


MOBILE_MARGIN_M = 0.03   # a hand moves at least this much less than the trunk's sensors before it is doubted


def read_hold(P: np.ndarray, up: np.ndarray, window=(0, 0), pose: str = "auto", strict: bool = True,
              mobility: np.ndarray | None = None) -> Hold | None:
    """The standing body in a still hold: P (S, 3) the sensors' positions (S = 7, or 6 without a
    chest), up (3,) unit. The head is the highest sensor, the feet the two lowest, the hands the
    pair of the rest that fits a T-pose or an N-pose best (POSE_RULES), the chest the higher of
    the others. mobility (S,): how much each sensor moves against the head after the hold:
    hands move more than the trunk's sensors (the hip strapped on the side of the belt hangs in
    an N-pose as near the hands as they hang to each other). None when no pose fits (or the
    body does not stand)."""
    S = P.shape[0]
    h = P @ up
    order = np.argsort(h)
    head, feet = int(order[-1]), (int(order[0]), int(order[1]))
    rest = [k for k in range(S) if k != head and k not in feet]
    best = None
    for a, b in itertools.combinations(rest, 2):
        trunk = sorted((k for k in rest if k not in (a, b)), key=lambda k: h[k])
        if len(trunk) not in (1, 2):
            continue
        hip, chest = trunk[0], (trunk[1] if len(trunk) == 2 else None)
        extra = 0.0
        if mobility is not None:
            m = mobility
            if min(m[a], m[b]) < max(m[k] for k in trunk) - MOBILE_MARGIN_M:
                extra = 0.5
        for ps in (POSES if pose == "auto" else (pose,)):
            r = _pose_cost(P, up, head, feet, (a, b), hip, chest, ps)
            if r is not None and (best is None or r[0] + extra < best[0]):
                best = (r[0] + extra, r[1], ps, a, b, hip, chest)
    if best is None or (strict and best[0] > 0.0):
        return None
    cost, H, ps, a, b, hip, chest = best
    return _hold(P, up, window, ps, head, feet, (a, b), hip, chest, cost, H)


def _hold(P, up, window, pose, head, feet, hands, hip, chest, cost, H) -> Hold:
    flat = P - np.outer(P @ up, up)
    a, b = hands
    lat = flat[a] - flat[b]
    lat = lat / max(np.linalg.norm(lat), 1e-9)
    across = float((flat[feet[0]] - flat[feet[1]]) @ lat)
    fa, fb = (feet[0], feet[1]) if across > 0 else (feet[1], feet[0])
    return Hold(window=tuple(int(x) for x in window), pose=pose, head=head, chest=chest, hip=hip, hands=(a, b),
                feet=(fa, fb), cost=cost, height_m=H, range_m=float(np.max(np.linalg.norm(P, axis=-1))),
                paired_by_m=abs(across), positions=np.array(P, dtype=float))


def read_hold_as(P: np.ndarray, up: np.ndarray, sites, window=(0, 0), pose: str = "auto",
                 strict: bool = True) -> Hold | None:
    """read_hold for a take whose sites are known (sites: the site of each sensor): the pose
    they stand in, or None."""
    ix = {s: k for k, s in enumerate(sites)}
    need = ("head", "hip", "left_hand", "right_hand", "left_foot", "right_foot")
    if any(x not in ix for x in need):
        return None
    head, hip, chest = ix["head"], ix["hip"], ix.get("chest")
    hands, feet = (ix["left_hand"], ix["right_hand"]), (ix["left_foot"], ix["right_foot"])
    best = None
    for ps in (POSES if pose == "auto" else (pose,)):
        r = _pose_cost(P, up, head, feet, hands, hip, chest, ps)
        if r is not None and (best is None or r[0] < best[0]):
            best = (r[0], r[1], ps)
    if best is None or (strict and best[0] > 0.0):
        return None
    return _hold(P, up, window, best[2], head, feet, hands, hip, chest, best[0], best[1])


MOTION_S = 20.0   # seconds after a hold its reading's hands are checked against (they move more than the trunk)


def find_holds(pos: np.ndarray, rate_hz: float, pose: str = "auto", min_s: float = HOLD_MIN_S,
               up: np.ndarray | None = None, sites=None) -> list:
    """The calibration holds of a take: still windows (every sensor) that read as a standing
    body in a T-pose or an N-pose (pose: "auto", "T" or "N"). pos (F, S, 3) cleaned positions in
    the transmitter frame. With sites (the sensors' sites, known), the roles are theirs and pos is
    on the true hemisphere branches; without, each stretch's branch sign is chosen here, per hold,
    so the body is whole, and the roles are read off the hold. Returns [Hold] in time order."""
    up = np.array([0.0, 0.0, -1.0]) if up is None else up
    reads = (_read_window(pos, rate_hz, a, b, up, pose, sites) for a, b in runs(still_mask(pos, rate_hz), min_s * rate_hz))
    return [hd for hd in reads if hd is not None]


def _read_window(pos, rate_hz, a, b, up, pose, sites):
    """The Hold still frames [a, b) read as (find_holds), or None."""
    P = np.median(pos[a:b], axis=0)
    if sites is None:
        after = pos[b:b + int(round(MOTION_S * rate_hz)):max(1, int(round(rate_hz / 10)))]
        return _read_signs(P, up, (a, b), pose, after)
    return read_hold_as(P, up, sites, (a, b), pose)


def first_hold(pos: np.ndarray, rate_hz: float, pose: str = "auto", near: int | None = None,
               min_s: float = HOLD_MIN_S, up: np.ndarray | None = None, sites=None):
    """pick_hold(find_holds(pos, rate_hz, pose, min_s, up, sites), near, rate_hz), reading only
    the still windows the pick needs, in the order it prefers them (a take of an hour has
    thousands of still moments; without the sites each reading tries up to 2^7 hemisphere signs)."""
    up = np.array([0.0, 0.0, -1.0]) if up is None else up
    windows = list(runs(still_mask(pos, rate_hz), min_s * rate_hz))
    read: dict = {}

    def hold(i):
        if i not in read:
            read[i] = _read_window(pos, rate_hz, *windows[i], up, pose, sites)
        return read[i]

    return _pick(windows, hold, near, rate_hz)


NEAR_TRANSMITTER_M = 1.6   # a sensor this close to the transmitter may be near the body on both branches


def _read_signs(P: np.ndarray, up: np.ndarray, window, pose: str, motion: np.ndarray | None = None) -> Hold | None:
    """read_hold of positions P (S, 3) whose hemisphere branches are unknown: every sensor near
    the transmitter (its mirror through the transmitter may be near the body too, as when the
    actor stands over the stand) is tried on both branches, the others stay on the most compact
    body's; the reading that stands best wins (ties: the more compact). motion (F, S, 3): the
    positions after the hold, on the same branches per sensor as P's (continuity): each reading's
    signs turn them so how much each sensor moves against the head can check the hands."""
    base = _compact_signs(P)
    near = [k for k in range(P.shape[0]) if np.linalg.norm(P[k]) < NEAR_TRANSMITTER_M]
    found = []
    for flips in itertools.product((False, True), repeat=len(near)):
        sg = base.copy()
        for k, f in zip(near, flips):
            if f:
                sg[k] = -sg[k]
        X = P * sg[:, None]
        h = X @ up
        srt = np.sort(h)
        if not (BODY_H_M[0] <= srt[-1] - 0.5 * (srt[0] + srt[1]) <= BODY_H_M[1]):
            continue
        hd = read_hold(X, up, window, pose, strict=False)
        if hd is not None and hd.cost <= 0.0:
            found.append((sg, hd))
    best, best_key = None, None
    for sg, hd in found:
        if motion is not None and len(motion) > 2:
            M = motion * sg[None, :, None]
            mob = np.std(np.linalg.norm(M - M[:, hd.head:hd.head + 1], axis=-1), axis=0)
            hd = read_hold(P * sg[:, None], up, window, pose, strict=False, mobility=mob)
            if hd is None:
                continue
        X = P * sg[:, None]
        key = (round(hd.cost, 6), float(np.sum(np.linalg.norm(X - np.median(X, axis=0), axis=-1))))
        if best_key is None or key < best_key:
            best, best_key = hd, key
    return best if best is not None and best.cost <= 0.0 else None


def pick_hold(holds: list, near: int | None = None, rate_hz: float = 30.0):
    """The calibration hold among a take's holds: the one a calibration marker (frame `near`)
    points at -- containing it or the first starting within 2 s after it; else the first that
    lasts a second (a take starts with its calibration: a later still moment -- an actor standing
    with the arms down, or arms out -- is in a pose too), else the longest."""
    return _pick([hd.window for hd in holds], holds.__getitem__, near, rate_hz)


def _pick(windows: list, hold, near: int | None, rate_hz: float):
    """pick_hold's rule over still windows [(a, b)], each read as hold(i) (a Hold or None) in the
    order the rule prefers them, the first that reads as a hold taken."""
    n = [b - a for a, b in windows]
    order = [i for i, (a, b) in enumerate(windows)
             if near is not None and (a - 2 <= near < b or 0 <= a - near <= 2 * rate_hz)]
    order += [i for i in range(len(windows)) if n[i] >= rate_hz]
    order += sorted(range(len(windows)), key=lambda i: -n[i])           # (stable: the first of the longest)
    return next((hd for hd in map(hold, order) if hd is not None), None)


# ------------------------------------------------------------------ which bird is where

def probe_range(streams, probe_s: float = PROBE_S) -> tuple:
    """Frames (a, b) the identification reads: the first probe_s seconds, moved to start a little
    before a calibration marker that lies later."""
    F, r = streams.frames, streams.rate_hz
    n = int(round(probe_s * r))
    marks = [i for (i, k, _) in streams.markers if k == "calibration"]
    a = 0
    if marks and marks[0] > n // 2:
        a = max(0, marks[0] - int(round(10 * r)))
    return a, min(F, a + n)


def identify(cs, claimed: tuple, pose: str = "auto", near: int | None = None) -> SiteMap:
    """Which bird is on which site, from the hold: cs are streams cleaned without the sites'
    names (clean(..., hemisphere=False)), claimed the log's sites. Left and right come out as
    two candidates (the hands paired with the feet by side); the log's pair is kept when it is
    one of them (the motion's facing evidence may still overturn it after calibration), else the
    first is taken provisionally and `mirror` holds the other."""
    claimed = tuple(claimed)
    S = len(claimed)
    hd = first_hold(cs.pos, cs.rate_hz, pose, near)
    if hd is None:
        return SiteMap(claimed, claimed, "log", notes=["no hold read as a standing body: the log's sites are used"])
    notes = []
    # the log's sites, when they stand as a body in the hold with the feet on the hands' sides, are kept
    # (only the way the actor faced may still turn left and right round)
    if hd.labeling(True, S) == claimed or hd.labeling(False, S) == claimed or _claim_stands(hd, claimed):
        return SiteMap(claimed, claimed, "log", hd, mirror=mirror_sites(claimed), notes=notes)
    A, B = hd.labeling(True, S), hd.labeling(False, S)
    if hd.paired_by_m < 0.03:
        notes.append(f"the feet stood {hd.paired_by_m * 100:.1f} cm apart across the body in the hold: "
                     "which foot is on which side is uncertain")
    return SiteMap(A, claimed, "found", hd, mirror=B, notes=notes)


PAIR_MARGIN_M = 0.05   # the log's feet may stand this far on the wrong side of the body (noise, a crossed stance)


def _claim_stands(hd: Hold, claimed: tuple) -> bool:
    """Whether the log's sites stand as a body in the hold: the roles the hold reads, or the
    log's roles with its feet on its hands' sides to within PAIR_MARGIN_M."""
    P = hd.positions
    if P is None or any(x not in claimed for x in ("head", "hip", "left_hand", "right_hand",
                                                     "left_foot", "right_foot")):
        return False
    up = np.array([0.0, 0.0, -1.0])
    hc = read_hold_as(P, up, claimed, hd.window, hd.pose)
    if hc is None:
        return False
    ix = {s: k for k, s in enumerate(claimed)}
    flat = P - np.outer(P @ up, up)
    lat = flat[ix["left_hand"]] - flat[ix["right_hand"]]
    lat = lat / max(np.linalg.norm(lat), 1e-9)
    across = float((flat[ix["left_foot"]] - flat[ix["right_foot"]]) @ lat)
    return across > -PAIR_MARGIN_M


def relabel(streams, sites: tuple):
    """The same streams with the birds' sites named `sites` (the columns stay where they are)."""
    from dataclasses import replace
    return replace(streams, sites=tuple(sites))


def mirror_sites(sites: tuple) -> tuple:
    """left <-> right in a labeling."""
    def m(s):
        return s.replace("left_", "\0").replace("right_", "left_").replace("\0", "right_")
    return tuple(m(s) for s in sites)


# ------------------------------------------------------------------ which way the actor faced

def facing_joints(cal, wpos: np.ndarray, wquat: np.ndarray, character):
    """The joints facing_evidence reads, from calibrated world streams (F, S, 3) / (F, S, 4):
    the hips, head, chest, wrists and ankles through their sensors' mounts, the hip joints hung
    off the hips by the character's T-pose (scaled by the actor's legs), and "arm_prior" (F,):
    how sure the learned elbow direction (swivel_prior.py) is of both arms, frame by frame (its
    prediction's length: people's arms, as the library holds them, are sure of themselves).
    Returns (joints dict of (F, 3) metres and "arm_prior" (F,), D_hips (F, 4): the pelvis's turn
    from its T-pose)."""
    from . import swivel_prior as SP
    from .rig import limb_axes, tpose_m
    from .targets import sensor_bones
    sites = [x for x in ("hip", "head", "chest", "left_hand", "right_hand", "left_foot", "right_foot")
             if x in cal.sites and cal.bones[list(cal.sites).index(x)] >= 0]
    bones = sensor_bones(cal, wpos, wquat, sites)
    grot_T, gpos_T = tpose_m(character)
    r = character.roles
    g_h, p_h = bones["hip"]
    D_hips = Q.mul(g_h, Q.conj(grot_T[r["hips"]]))
    j = {"hips": p_h, "head": bones["head"][1]}
    if "chest" in bones:
        j["chest"] = bones["chest"][1]
    r_leg = cal.actor.get("leg_ratio_measured", 1.0)
    for side in ("left", "right"):
        j[f"{side}_wrist"] = bones[f"{side}_hand"][1]
        j[f"{side}_ankle"] = bones[f"{side}_foot"][1]
        off = (gpos_T[r[f"{side}_upper_leg"]] - gpos_T[r["hips"]]) * r_leg
        j[f"{side}_hip"] = p_h + Q.rotate(D_hips, off)
    # the learned elbow direction's confidence (the trunk: the chest sensor's, else the pelvis's)
    body, role = (bones["chest"], "chest") if "chest" in bones else (bones["hip"], "hips")
    D_b = Q.mul(body[0], Q.conj(grot_T[r[role]]))
    conf = []
    for side, sg in (("left", 1.0), ("right", -1.0)):
        ua, fa, hd = r[f"{side}_upper_arm"], r[f"{side}_forearm"], r[f"{side}_hand"]
        shoulder = body[1] + Q.rotate(D_b, (gpos_T[ua] - gpos_T[r[role]]) * cal.ratios.get("spine", 1.0))
        g_e = bones[f"{side}_hand"][0]
        D_end = Q.mul(g_e, Q.conj(grot_T[hd]))
        _, d2, hinge = limb_axes(character, side, "arm", gpos_T)
        reach = float(np.linalg.norm(gpos_T[fa] - gpos_T[ua]) + np.linalg.norm(gpos_T[hd] - gpos_T[fa]))
        reach *= cal.ratios.get("arm", 1.0)
        phi = SP.limb_features(D_b, shoulder, bones[f"{side}_hand"][1], D_end, reach, d2, hinge, sg)
        conf.append(np.linalg.norm(SP.predict(SP.load("arm"), phi, D_b, sg), axis=-1))
    j["arm_prior"] = 0.5 * (conf[0] + conf[1])
    return j, D_hips


def facing_evidence(joints: dict, D_hips: np.ndarray, rate_hz: float, start: int = 0) -> dict:
    """How strongly the motion says the actor faced the calibration's forward (+Z) rather than
    the other way, from the solve world's joint targets (metres, Y up): joints "hips", "head",
    "chest", "left_hip"/"right_hip" (the hip joints), "left_ankle"/"right_ankle", "left_wrist"/
    "right_wrist" (each (F, 3)); D_hips (F, 4) the
    pelvis's turn from the hold (its forward is D_hips (0, 0, 1)); frames from `start` on.
    Anatomy that only goes one way, each cue in [-1, 1] (positive: as calibrated) with a weight
    from how much of the take shows it; `evidence` is their weighted sum (FACING_DECISIVE: beyond
    it the motion decides):
      * trunk: a head lowered by a bow is in front of the hips (the spine bends forwards);
      * hands: a hand near the trunk is in front of it (the elbow bends forwards);
      * feet: a raised foot on a shortened leg is behind its hip (the knee bends backwards; but a
        dancer's or a kicker's foot goes forwards: a weak cue);
      * on average the hands are a little in front of the hips.
    A cue's events vote; its strength is a signal-to-noise ratio (cue()). (A foot rolling on its
    heel or toes was tried too -- the toes are far in front of the ankle, the heel just behind --
    and left out: it leans on where the ankle is, i.e. on knowing the strap site.)"""
    up = np.array([0.0, 1.0, 0.0])
    sl = slice(start, None)
    fwd = Q.rotate(D_hips[sl], np.array([0.0, 0.0, 1.0]))
    fwd[:, 1] = 0.0
    # (a pelvis pitched straight up or down has no heading: those frames weigh nothing)
    nf = np.linalg.norm(fwd, axis=-1)
    ok = nf > 0.3
    fwd = fwd / np.maximum(nf, 1e-9)[:, None]
    out = {}

    def cue(name, x, w, k):
        """A cue's votes: each run of frames where it shows (w > 0) is one event voting its
        weighted mean of x; the cue's strength is z = sum(votes) / sqrt(sum(votes^2)), a
        signal-to-noise ratio (consistent events add up, noise does not), capped at 3; k: how far
        the cue is trusted. Returns k z."""
        x, w = np.asarray(x, float), np.asarray(w, float)
        on = w > 0
        edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
        starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
        votes = np.array([np.sum(w[a:b] * x[a:b]) for a, b in zip(starts, ends)]) / rate_hz
        den = float(np.sum(w * np.abs(x))) / rate_hz
        out[name] = float(np.sum(w * x)) / rate_hz / den if den > 1e-12 else 0.0
        z = float(np.sum(votes) / np.sqrt(np.sum(votes ** 2) + 1e-12)) if len(votes) else 0.0
        z = float(np.clip(z, -3.0, 3.0))
        out[name + "_z"] = z
        out[name + "_events"] = int(len(votes))
        return k * z

    E = 0.0
    head, hips = joints["head"][sl], joints["hips"][sl]
    H = float(np.percentile((head - hips) @ up, 95))
    # trunk: the head lowered towards the hips is in front of them
    d = head - hips
    drop = np.clip((H - d[:, 1]) / max(H, 1e-9), 0, None)
    x = np.sum(d * fwd, -1)
    w = np.clip((drop - 0.10) / 0.08, 0, 1) * (np.abs(x) > 0.08) * ok
    E += cue("trunk", x, w, 1.0)
    # hands near the trunk (chest) are in front of it
    ref = joints.get("chest", hips)[sl] if "chest" in joints else hips
    xs, ws = [], []
    for side in ("left", "right"):
        dh = joints[f"{side}_wrist"][sl] - ref
        dist = np.linalg.norm(dh, axis=-1)
        xs.append(np.sum(dh * fwd, -1))
        ws.append(np.clip((0.55 * H - dist) / (0.18 * H), 0, 1) * ok)
    E += cue("hands", np.concatenate(xs), np.concatenate(ws), 0.5)
    # feet: raised 4-30 % of the trunk height ... on a leg shorter than its longest
    xs, ws = [], []
    for side in ("left", "right"):
        a, hj = joints[f"{side}_ankle"][sl], joints[f"{side}_hip"][sl]
        leg = np.linalg.norm(a - hj, axis=-1)
        L = np.percentile(leg, 98)
        hgt = a[:, 1] - np.percentile(a[:, 1], 5)
        contr = 1 - leg / max(L, 1e-9)
        w = np.clip((hgt - 0.02) / 0.04, 0, 1) * (hgt < 0.6 * H) * np.clip((contr - 0.04) / 0.08, 0, 1) * ok
        xs.append(-np.sum((a - hj) * fwd, -1))
        ws.append(w)
    E += cue("feet", np.concatenate(xs), np.concatenate(ws), 0.5)
    # on average the hands are a little in front of the hips
    hm = float(np.mean([np.mean(np.sum((joints[f"{s}_wrist"][sl] - hips)[ok] * fwd[ok], -1))
                        for s in ("left", "right")])) if ok.any() else 0.0
    out["hands_mean_m"] = hm
    E += 0.3 * float(np.tanh(hm / 0.05))
    out["evidence"] = E
    if "arm_prior" in joints:
        out["arm_prior"] = float(np.mean(joints["arm_prior"][sl]))
    return out


ARM_PRIOR_UNIT = 0.03   # a difference of the arms' prior confidence this large counts as one unit of evidence
ARM_PRIOR_CAP = 3.0     # ... and it counts at most this much


def facing_contrast(ev_a: dict, ev_b: dict) -> float:
    """How much better labeling a's facing evidence is than its mirror b's (each from its own
    calibration): positive for a. Cues that do not turn with the labeling cancel. The learned
    elbow direction's confidence weighs most: people's arms, as a library of real motion holds
    them, fit one way round and not the other (on simulated takes of the 174 shared clips plugged
    right it was higher the right way round in 166, by 0.18 in the median, at worst 0.04 lower;
    but a pose the library lacks -- hands held behind the back -- can turn it round: capped)."""
    D = float(ev_a["evidence"] - ev_b["evidence"])
    if "arm_prior" in ev_a and "arm_prior" in ev_b:
        # capped: a pose the library does not hold (hands behind the back) must not decide alone
        D += float(np.clip((ev_a["arm_prior"] - ev_b["arm_prior"]) / ARM_PRIOR_UNIT, -ARM_PRIOR_CAP, ARM_PRIOR_CAP))
    return D
