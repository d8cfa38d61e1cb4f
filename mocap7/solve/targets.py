"""Sensor streams (world frame) -> the IK's targets: each sensor's bone
(rotation and joint position through its mount), the feet's contacts
(the foot lock looks along the whole take), feet kept above the floor and
the paper's normal vectors. The IK runs on the actor model (the
character's hierarchy with the actor's proportions, retarget.actor_model),
so the targets are the actor's own; putting the motion on the character is
retarget.py's.

Conventions: world Y up, floor y = 0, metres; quaternions (w, x, y, z)
(quat.py); arrays (F, S, ...) for sensors, (F, 3) / (F, 4) per target.
"""
from __future__ import annotations

import numpy as np

from .. import quat as Q
from .rig import character_floor, limb_axes, sole_points, tpose_m

FOOT_DRIFT_S = 1.0   # a contact longer than this follows the ankle's moving mean over it (a standing foot shifts)
FLOOR_TOLERANCE_M = 0.005  # a foot may touch 5 mm into the floor (the noise of a planted sensor) before it is lifted
                           # (the IK's, on the actor; the character's feet never go below it: retarget.py)


def sensor_bones(cal, wpos, wquat, sites, positions=None):
    """The bones of the given sensor sites: rotation g = sensor * mount^-1 and
    joint position = sensor - g mount offset. Returns {site: (g (F, 4), p (F, 3))};
    positions: the sites whose p is wanted (None: all; the others' p is None).

    All sites at once, stacked (n, F, .) in the order of cal.sites (views of the
    sensors' columns where the sites are all of them, else gathered): one
    batched product for the rotations, one for the positions' offsets (of the
    sites from the first to the last wanted)."""
    all_sites = list(cal.sites)
    ks = sorted(all_sites.index(x) for x in sites)
    mount_inv = Q.conj(np.asarray(cal.mount_rot, dtype=float)[ks])
    mount_off = np.asarray(cal.mount_off, dtype=float)[ks]
    whole = ks == list(range(wquat.shape[1]))

    def by_site(x):
        """The sites' columns of x (F, S, k) as (n, F, k) (a view when they are all)."""
        return (x if whole else np.take(x, ks, axis=1)).transpose(1, 0, 2)

    g = Q.mul(by_site(wquat), mount_inv[:, None])                     # (n, F, 4)
    names = [all_sites[k] for k in ks]
    want = [i for i, x in enumerate(names) if positions is None or x in positions]
    p = None
    if want:
        r = slice(want[0], want[-1] + 1)
        p = Q.rotate(g[r], mount_off[r][:, None])
        np.subtract(by_site(wpos)[r], p, out=p)
    return {x: (g[i], p[i - want[0]] if i in want else None) for i, x in enumerate(names)}


def sensor_targets(character, cal, wpos, wquat, rate_hz, opts, chest_ok, irep, threads=1,
                   contacts_out: dict | None = None) -> dict:
    """The targets that look along time, for the whole take: the feet (foot
    lock). The rest is made per block (block_targets). character: the one
    the IK runs on (the actor model). threads: the two feet in two threads
    if > 1. contacts_out: receives each foot's planted frames (F,) bool as
    {side: planted} (the retarget pins the character's feet there)."""
    grot_T, gpos_T = tpose_m(character)
    irep["ratios"] = dict(cal.ratios)
    tg: dict = {"wpos": wpos, "wquat": wquat}
    sites = list(cal.sites)

    def ankle(side):
        # the ankle: sensor - (sensor * mount^-1) offset = sensor - sensor (mount^-1 offset)
        k = sites.index(f"{side}_foot")
        c = Q.rotate(Q.conj(np.asarray(cal.mount_rot[k], dtype=float)), np.asarray(cal.mount_off[k], dtype=float))
        p_ankle = Q.empty((wpos.shape[0], 3))
        for a in range(0, wpos.shape[0], TAKE_CHUNK):      # in chunks that stay in the cache
            b = a + TAKE_CHUNK
            p_ankle[a:b] = wpos[a:b, k] - Q.rotate(wquat[a:b, k], c)
        contact = weight = None
        if opts.foot_lock:
            p_ankle, contact, weight = foot_lock(p_ankle, rate_hz, inplace=True, weights=True)
        return p_ankle, contact, weight

    sides = ("left", "right")
    if threads > 1:
        # the feet are independent and numpy lets go of the GIL in its loops: one thread each
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(2) as ex:
            res = list(ex.map(ankle, sides))
    else:
        res = [ankle(side) for side in sides]
    for side, (p_ankle, contact, weight) in zip(sides, res):
        if contact is not None:
            irep[f"{side}_foot_contact_fraction"] = round(float(contact.mean()), 4)
            if f"{side}_foot" in getattr(cal, "lower", {}):
                tg[f"w_{side}_contact"] = weight       # a sensor on the shank: the foot lies flat where it stands
            if contacts_out is not None:
                contacts_out[side] = contact
        tg[f"p_{side}_ankle"] = p_ankle
        tg[f"pts_{side}_foot"] = tuple(foot_points(character, side, gpos_T, grot_T, toes_tip=False))   # (not per block)
        for limb in ("arm", "leg"):
            tg[f"hinge_{side}_{limb}"] = tuple(limb_axes(character, side, limb, gpos_T)[2])   # (the same)
    return tg


def block_targets(character, cal, tg, opts, chest_ok, grot_T, gpos_T, irep) -> None:
    """The frame-by-frame targets of one block into tg: hips, chest, head,
    hands, the paper's normal vectors, the ankles kept above the floor (see
    sensor_targets)."""
    roles = character.roles
    sites = ["hip", "head", "left_hand", "right_hand", "left_foot", "right_foot"] + (["chest"] if chest_ok else [])
    bones = sensor_bones(cal, tg["wpos"], tg["wquat"], sites, positions=[x for x in sites if not x.endswith("_foot")])
    lower = getattr(cal, "lower", {}) or {}
    for side in ("left", "right"):
        tg[f"g_{side}_foot"] = bones[f"{side}_foot"][0]
        if f"{side}_foot" in lower:
            # the sensor rides on the shank: the foot hangs from it as in the T-pose, and lies flat
            # (turned to the shank's heading) where it stands
            D_sh = Q.mul(bones[f"{side}_foot"][0], Q.conj(grot_T[lower[f"{side}_foot"]]))
            tg[f"D_{side}_shank"] = D_sh
            tg[f"g_{side}_foot"] = Q.mul(_flat_where_planted(D_sh, tg.get(f"w_{side}_contact")),
                                         grot_T[roles[f"{side}_foot"]])
        if f"{side}_hand" in lower:
            # the sensor rides on the forearm: the hand follows it with the wrist straight
            D_fa = Q.mul(bones[f"{side}_hand"][0], Q.conj(grot_T[lower[f"{side}_hand"]]))
            tg[f"D_{side}_forearm"] = D_fa
            bones[f"{side}_hand"] = (Q.mul(D_fa, grot_T[roles[f"{side}_hand"]]), bones[f"{side}_hand"][1])
    if opts.floor:
        for side in ("left", "right"):
            tg[f"p_{side}_ankle"], lifted = _keep_above_floor(tg[f"g_{side}_foot"], tg[f"p_{side}_ankle"],
                                                              tg[f"pts_{side}_foot"], grot_T[roles[f"{side}_foot"]])
            irep[f"{side}_foot_floor_lift_fraction"] = lifted
    tg["g_h"], tg["p_h"] = bones["hip"]
    tg["g_head"], tg["p_head"] = bones["head"]
    if chest_ok:
        tg["g_c"], tg["p_c"] = bones["chest"]
    D_hips = None
    for side in ("left", "right"):
        tg[f"g_{side}_hand"], tg[f"p_{side}_wrist"] = bones[f"{side}_hand"]
        # the paper's normal vector: the hinge axis carried by the hand (foot) from the T-pose
        for limb in ("arm", "leg"):
            if limb == "arm" and opts.elbow_swivel == "wrist":
                continue        # the elbow's swivel comes from the most probable wrist instead
            end_role = f"{side}_hand" if limb == "arm" else f"{side}_foot"
            hinge_T = np.array(tg[f"hinge_{side}_{limb}"])
            g_end = tg[f"g_{side}_hand"] if limb == "arm" else tg[f"g_{side}_foot"]
            n = Q.rotate(Q.mul(g_end, Q.conj(grot_T[roles[end_role]])), hinge_T)
            if limb == "leg" and opts.knee_foot_share < 1.0:
                # the knee points between the foot and the pelvis: the shank turns with the
                # foot, the thigh with the hips (tibial and hip rotation share the turn)
                if D_hips is None:
                    D_hips = Q.mul(tg["g_h"], Q.conj(grot_T[roles["hips"]]))     # once for both legs
                nh = Q.rotate(D_hips, hinge_T)
                n = Q.unit(n)
                n *= opts.knee_foot_share
                nh *= 1.0 - opts.knee_foot_share
                n += nh
            tg[f"n_{side}_{limb}"] = Q.unit(n)




def _flat_where_planted(D: np.ndarray, w: np.ndarray | None) -> np.ndarray:
    """Turns D (F, 4) from the T-pose of a foot hung from its shank, blended by w (F,) (contact
    weights, 0..1) into the foot lying flat: the turn about the vertical only, to the heading
    D gives the foot's forward (+Z of the T-pose)."""
    if w is None or not np.any(w > 0):
        return D
    f = Q.rotate(D, np.array([0.0, 0.0, 1.0]))
    yaw = np.arctan2(f[:, 0], f[:, 2])
    flat = Q.empty(D.shape)
    flat[:, 0] = np.cos(0.5 * yaw)
    flat[:, 1] = 0.0
    flat[:, 2] = np.sin(0.5 * yaw)
    flat[:, 3] = 0.0
    return Q.slerp(D, flat, np.clip(w, 0.0, 1.0))


def foot_points(character, side, gpos_T, grot_T, soles: bool = False, toes_tip: bool = True) -> np.ndarray:
    """The foot's lowest points relative to the ankle in the T-pose (P, 3):
    the heel below the ankle at floor level, the sole's corners of a glTF
    model, the toes joint and (toes_tip) its end; with soles, the sole under
    those too (the ball of the foot: a rig's toes joint sits above the floor
    by the sole's thickness, so a foot that pitches over it sinks by that
    much). The IK on the actor uses them without soles (measured: with, the
    simulated takes' knees 1.98 -> 2.15 cm, their clips' feet go below the
    hold's floor) and without the toes' tip: a person's toes bend at the
    ball of the foot, so the floor holds the heel and the ball; a toes' end
    held rigid with the foot (the embedded default's reaches 20 cm ahead of
    its ankle) lifts the ankle and bends the knee wherever the heel rises
    (measured: the retarget table onto the default 4.93 -> 4.74 deg, the
    same-rig takes within 0.01). The retarget uses them all."""
    r = character.roles
    sk = character.skeleton
    foot = r[f"{side}_foot"]
    floor = character_floor(character, gpos_T, grot_T)
    below = floor - gpos_T[foot, 1]                                  # the floor, from the ankle
    pts = [np.array([0.0, below, 0.0])]                               # the heel, below the ankle
    pts += sole_points(character, side, grot_T)
    toe = r.get(f"{side}_toes")
    if toe is not None:
        ends = [gpos_T[toe] - gpos_T[foot]]
        if toes_tip and toe in sk.end_sites:
            ends.append(ends[0] + Q.rotate(grot_T[toe], sk.end_sites[toe] * sk.units_m))
        for q in ends:
            pts.append(q)
            if soles and q[1] - below > SOLE_MIN_M:
                pts.append(np.array([q[0], below, q[2]]))
    return np.array(pts, dtype=float)


SOLE_MIN_M = 0.005   # a toes point higher than this above the floor in the T-pose gets a sole point below it


def _keep_above_floor(g_foot, p_ankle, pts, grot_foot, tolerance=FLOOR_TOLERANCE_M):
    """Raise the ankle target where the foot would go through the floor
    (deeper than `tolerance`, metres, per frame or one).

    The foot's lowest points (pts, foot_points) are carried by the foot's
    rotation (g_foot (F, 4), its T-pose global grot_foot (4,)); where the
    lowest is below y = 0 the ankle rises by the difference.
    Returns the ankle targets and the fraction of frames lifted."""
    D = Q.mul(g_foot, Q.conj(grot_foot))
    # the heights of all the points at once: row 1 of D's rotation matrix (as three
    # contiguous rows) times each point, the lowest taken across the points' rows
    w, x, y, z = D[:, 0], D[:, 1], D[:, 2], D[:, 3]
    row_y = np.empty((3, len(D)))
    tmp = np.empty(len(D))
    for r, (a, b, c, d, sg) in enumerate(((x, y, w, z, 1.0), (x, x, z, z, 0.0), (y, z, w, x, -1.0))):
        np.multiply(a, b, out=row_y[r])
        np.multiply(c, d, out=tmp)
        if sg > 0:                       # 2 (x y + w z)
            row_y[r] += tmp
            row_y[r] *= 2.0
        elif sg < 0:                     # 2 (y z - w x)
            row_y[r] -= tmp
            row_y[r] *= 2.0
        else:                            # 1 - 2 (x x + z z)
            row_y[r] += tmp
            row_y[r] *= -2.0
            row_y[r] += 1.0
    low = np.min(np.asarray(pts, dtype=float) @ row_y, axis=0)
    low += p_ankle[:, 1]
    # the world floor is at 0 (the character's floor was moved there by the calibration)
    lift = np.negative(low, out=low)
    lift -= tolerance
    np.maximum(lift, 0.0, out=lift)
    out = p_ankle.copy(order="K")
    out[:, 1] += lift
    return out, float(np.count_nonzero(lift > 0.002) / len(lift))




def contact_anchor(seg: np.ndarray, k: int) -> np.ndarray:
    """Where a planted ankle is, frame by frame, over one contact seg (L, 3):
    the contact's mean, or for a contact longer than k frames the centred
    mean over k frames (cut at the contact's ends: nothing of the swing
    before or after leaks in)."""
    L = len(seg)
    if L <= k:
        return np.broadcast_to(seg.mean(axis=0), seg.shape)
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(seg, axis=0)])
    i = np.arange(L)
    lo, hi = np.maximum(i - k // 2, 0), np.minimum(i + k // 2 + 1, L)
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


BRIEF_CONTACT_SPEED = 0.35   # m/s: a local minimum of the ankle's speed below this near its low level is a
BRIEF_CONTACT_HEIGHT = 0.04  # contact too brief to look still (a run's stance: 0.1-0.2 s, smoothed by the
BRIEF_CONTACT_S = 0.04       # clean step), planted for this long on each side of the minimum, where the foot
BRIEF_SWING_SPEED = 1.0      # swings faster than this within BRIEF_SWING_S before and after it (a stride, not
BRIEF_SWING_S = 0.2          # a shuffle or a shift of weight); pinned across only, its height the sensors'


def planted_frames(p_ankle, rate_hz, brief_out: list | None = None) -> np.ndarray:
    """(F,) bool: the ankle moves slower than 0.15 m/s within 4 cm of the
    foot's low level (its 5th-percentile height), one-frame blips removed;
    and around each brief contact (a local minimum of its speed below
    BRIEF_CONTACT_SPEED within BRIEF_CONTACT_HEIGHT of the low level, the
    foot swinging faster than BRIEF_SWING_SPEED before and after it) for
    BRIEF_CONTACT_S each side. brief_out: receives the frames planted by
    the brief contacts alone ((F,) bool)."""
    v = speed(p_ankle, rate_hz)
    h = p_ankle[:, 1]
    low = np.percentile(h, 5)
    planted = (v < 0.15) & (h < low + 0.04)
    pl = np.convolve(planted.astype(float), np.ones(3) / 3, mode="same") > 0.5
    if len(v) >= 3 and BRIEF_CONTACT_SPEED > 0:
        mid = v[1:-1]
        brief = np.zeros(len(v))
        brief[1:-1] = ((mid <= v[:-2]) & (mid <= v[2:]) & (mid < BRIEF_CONTACT_SPEED)
                       & (h[1:-1] < low + BRIEF_CONTACT_HEIGHT))
        m = max(1, int(round(BRIEF_SWING_S * rate_hz)))
        pad = np.concatenate([np.full(m, np.inf), v, np.full(m, np.inf)])      # (beyond the take: unseen)
        win = np.lib.stride_tricks.sliding_window_view(pad, m).max(axis=1)   # win[i]: max of v[i-m .. i-1]
        before, after = win[:len(v)], win[m + 1:m + 1 + len(v)]
        brief *= (before > BRIEF_SWING_SPEED) & (after > BRIEF_SWING_SPEED)
        n = max(1, int(round(BRIEF_CONTACT_S * rate_hz)))
        extra = (np.convolve(brief, np.ones(2 * n + 1), mode="same") > 0.5) & ~pl
        pl |= extra
        if brief_out is not None:
            brief_out.append(extra)
    return pl


def pin_contacts(p_ankle, planted, rate_hz, inplace=False, drift_s: float | None = FOOT_DRIFT_S):
    """Pin the ankle over each run of planted frames (3 or more), with a
    smooth release. During a contact the target is the contact's mean
    position, or in a contact longer than drift_s its mean over that time
    (a foot that stands for seconds shifts and rolls a little with the
    weight on it: a pin to the whole contact's mean bends a straight knee by
    its error; None: the whole contact's mean; contact_anchor); the
    transition blends over 0.1 s (a raised cosine) to the anchor held at the
    contact's ends; where two contacts' blends meet, the one that weighs
    more (the earlier on a tie). Returns the targets (into p_ankle when
    inplace) and the contact weights (F,) (1 planted, 0 free); p_ankle may
    have any number of columns (none: the weights alone).

    All contacts at once: the anchors from one running sum of the take (a
    frame's window cut at its contact's ends), each free frame weighed by
    the nearest contact before it and the nearest after it (a farther one's
    blend is lower)."""
    F = p_ankle.shape[0]
    edges = np.diff(np.concatenate([[0], planted.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    long_ = ends - starts >= 3
    s0, s1 = starts[long_], ends[long_]
    out = p_ankle if inplace else p_ankle.copy()
    wgt = np.zeros(F)
    if len(s0) == 0:
        return out, wgt
    n = max(int(round(0.1 * rate_hz)), 1)
    k = max(int(round(drift_s * rate_hz)), 1) | 1 if drift_s is not None else F + 1
    csum = np.zeros((F + 1, p_ankle.shape[1]))
    np.cumsum(p_ankle, axis=0, out=csum[1:])
    # inside the contacts: the contact's mean, or the centred mean over k frames cut at its ends
    L = s1 - s0
    cid = np.repeat(np.arange(len(s0)), L)
    f_in = np.arange(len(cid)) - np.repeat(np.cumsum(L) - L, L) + s0[cid]
    short = (L <= k)[cid]
    lo = np.where(short, s0[cid], np.maximum(f_in - k // 2, s0[cid]))
    hi = np.where(short, s1[cid], np.minimum(f_in + k // 2 + 1, s1[cid]))
    anchor = np.zeros((F, p_ankle.shape[1]))
    anchor[f_in] = (csum[hi] - csum[lo]) / (hi - lo)[:, None]
    wgt[f_in] = 1.0
    first, last = anchor[s0], anchor[s1 - 1]
    # between them: the raised-cosine blends of the contact before and the contact after
    free = np.ones(F, dtype=bool)
    free[f_in] = False
    f = np.flatnonzero(free)
    left = np.searchsorted(s1, f, side="right") - 1            # the last contact ended at or before f
    right = np.searchsorted(s0, f, side="right")                # the first contact starting after f
    w_left, w_right = np.zeros(len(f)), np.zeros(len(f))
    has = left >= 0
    c = left[has]
    top = np.minimum(F, s1[c] + n)
    w_left[has] = np.clip((top - f[has]) / (top - s1[c] + 1), 0.0, None)
    has = right < len(s0)
    c = right[has]
    bot = np.maximum(0, s0[c] - n)
    w_right[has] = np.clip((f[has] - bot + 1) / (s0[c] - bot + 1), 0.0, None)
    w_left = 0.5 - 0.5 * np.cos(np.pi * w_left)
    w_right = 0.5 - 0.5 * np.cos(np.pi * w_right)
    take_right = w_right > w_left
    wf = np.where(take_right, w_right, w_left)
    on = wf > 0.0
    f, wf, take_right = f[on], wf[on], take_right[on]
    left, right = left[on], right[on]
    anchor[f] = np.where(take_right[:, None], first[np.minimum(right, len(s0) - 1)], last[np.maximum(left, 0)])
    wgt[f] = wf
    # the target blends to the anchor (all three coordinates; the floor lift comes later, per
    # block), only where a contact weighs: elsewhere it is the sensor's position itself
    on = np.flatnonzero(wgt)
    w_on = wgt[on, None]
    out[on] = out[on] * (1 - w_on) + anchor[on] * w_on
    return out, wgt


def foot_lock(p_ankle, rate_hz, inplace=False, weights=False):
    """Pin the ankle while the foot is planted (planted_frames), with a
    smooth release (pin_contacts); a brief contact (a run's) across only,
    its height left to the sensor. inplace: the targets are written into
    p_ankle (and it is returned). Returns the targets and the planted
    frames (F,) bool, and with weights the contacts' blend weights (F,) in [0, 1] (1 while
    planted, easing in and out)."""
    brief: list = []
    pl = planted_frames(p_ankle, rate_hz, brief)
    height = p_ankle[:, 1].copy() if brief and brief[0].any() else None
    out, wgt = pin_contacts(p_ankle, pl, rate_hz, inplace=inplace)
    if height is not None:
        # a brief contact's heel strike and toe-off are the sensors': pinned across, not up and down
        keep = _near(brief[0], int(round(0.1 * rate_hz))) & ~_near(pl & ~brief[0], int(round(0.1 * rate_hz)))
        out[keep, 1] = height[keep]
    return (out, pl, wgt) if weights else (out, pl)


def _near(mask, n):
    """(F,) bool: within n frames of a True of mask."""
    return np.convolve(mask.astype(float), np.ones(2 * n + 1), mode="same") > 0.5


TAKE_CHUNK = 4096   # frames per step of the whole-take loops (the arrays of a step stay in the cache)


def speed(p, rate_hz):
    """|np.gradient(p, axis=0)| * rate_hz for positions (F, 3) (F >= 2), a
    chunk of frames at a time (the same operations, in the cache)."""
    F = p.shape[0]
    v = np.empty(F)
    for a in range(0, F, TAKE_CHUNK):
        b = min(F, a + TAKE_CHUNK)
        lo, hi = max(a, 1), min(b, F - 1)            # central differences on the inside frames
        d = Q.empty((b - a, 3))
        d[lo - a:hi - a] = (p[lo + 1:hi + 1] - p[lo - 1:hi - 1]) / 2.0
        if a == 0:
            d[0] = p[1] - p[0]
        if b == F:
            d[-1] = p[-1] - p[-2]
        d *= d
        # the squares summed x + y + z, in that order (as d.sum(axis=-1) adds three)
        s = v[a:b]
        np.add(d[:, 0], d[:, 1], out=s)
        s += d[:, 2]
        np.sqrt(s, out=s)
    v *= rate_hz
    return v
