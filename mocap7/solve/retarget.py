"""Retargeting: the motion solved on the actor -> the user's character.

The sensors are reached on the *actor model* (the IK of body_ik.py runs on
it): the character's hierarchy with the actor's proportions. What the
sensors measure at calibration are the actor's leg length, arm span and
torso (calibrate.place_actor's three chain ratios); what they cannot
measure is how a limb splits between its two bones, so the actor model
splits each limb as a person does (`actor_template`): a character whose
thigh is 1.4x and shank 0.8x the actor's does not put the actor model's
knee where its own would be.

Then `retarget` puts that motion on the character:
  1. rotations: the actor model is the character's skeleton with bones
     lengthened or shortened along themselves, so both share the T-pose's
     local rotations and every joint's rotation relative to its rig's
     T-pose is its local rotation: carried over as it is;
  2. the root's path scaled by the legs (k = the character's hip-joint
     height over the actor's): strides fit the character's legs, about the
     world origin; the hips' height is the character's standing height plus
     k times the actor's departure from its own;
  3. only what contacts need: where the actor's foot was planted (the foot
     lock's contacts), the character's ankle is pinned where its own pose
     puts it over the contact (its mean, as the foot lock does) with its
     lowest sole point on the floor; no foot below the floor at any time;
     the leg reaches that by a two-bone solve in the plane the pose's knee
     bends in, never past full stretch (a soft reach from where the pose
     is: no knee pop);
  4. `reach` (SolveOptions.retarget): the hands where the actor's are
     relative to the body where they touch it or each other (a clap, a
     salute, hands on the hips), at the cost of the arms' angles.

Conventions: world Y up, floor y = 0, metres inside (motions in the
character's units); quaternions (w, x, y, z) (quat.py); arrays (F, J, ...).
"""
from __future__ import annotations

import numpy as np

from .. import quat as Q
from ..character.roles import path_between
from ..character.variants import with_bone_scales, with_offsets
from . import ik
from .calibrate import chain_of_joints
from .rig import character_floor, limb_axes, tpose_m
from .targets import foot_points, pin_contacts

#: How a person is built, for the parts of the body the sensors cannot
#: measure: (mean, tolerance) of proportions of the rig's leg L (thigh +
#: shank) or torso T (hips joint to head joint), joint centre to joint
#: centre, in the T-pose. The means are between anthropometric tables
#: (Winter's segment lengths: thigh / L 0.50, upper arm / arm 0.56) and the
#: rigs of real people, which place their joints differently (the
#: Bandai-Namco actors' rig and the embedded default: thigh / L 0.49 and
#: 0.50, upper arm / arm 0.52 and 0.54, ankle 0.15 and 0.08 L above the
#: floor, hip joints 0.08 and 0.11 L from the midline, shoulder joints 0.22
#: and 0.29 T). A character within the tolerance of a mean keeps its own
#: value (it may be the actor's own rig); one beyond twice the tolerance
#: takes the mean, linearly between.
HUMAN = {
    "leg_split": (0.495, 0.03),        # thigh / L
    "arm_split": (0.535, 0.03),        # upper arm / (upper arm + forearm)
    "ankle": (0.115, 0.05),            # the ankle joint above the floor / L
    "foot": (0.15, 0.1),               # the sole's reach ahead of the ankle / L
    "hip_width": (0.093, 0.02),        # a hip joint from the midline / L
    "pelvis": (0.031, 0.03),           # the hips joint above the hip joints / L
    "torso": (0.645, 0.2),             # T / L (measured by the fit: only a body far from any person's)
    "chest": (0.52, 0.05),             # hips joint to chest joint / T
    "shoulder_height": (0.77, 0.05),   # the shoulder joints above the hips joint / T
    "shoulder_width": (0.255, 0.05),   # a shoulder joint from the chest's midline / T
    "arm": (0.945, 0.25),              # shoulder joint to wrist / T (measured by the fit, as the torso)
}

LIMB_JOINTS = {"leg": ("upper_leg", "lower_leg", "foot"), "arm": ("upper_arm", "forearm", "hand")}
SIDES = ("left", "right")
MODES = ("pose", "reach")


def limb_bones(character, side: str, limb: str) -> tuple[list[int], list[int]]:
    """The joints whose offsets make a limb's upper bone and its lower bone
    (twist helpers included): path(a, b) and path(b, c) without their first."""
    a, b, c = (character.roles[f"{side}_{x}"] for x in LIMB_JOINTS[limb])
    sk = character.skeleton
    return path_between(sk, a, b)[1:], path_between(sk, b, c)[1:]


def as_person(value: float, key: str) -> float:
    """The value of proportion `key` (HUMAN) the actor model uses for a
    character's `value`: its own within the tolerance, the mean beyond twice
    it, linearly between."""
    mu, tol = HUMAN[key]
    w = float(np.clip((abs(value - mu) - tol) / tol, 0.0, 1.0))
    return value + w * (mu - value)


def _unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def proportions(character) -> dict:
    """The character's values of the HUMAN proportions (T-pose), with the
    lengths they are relative to: {"L": leg, "T": torso, key: value}."""
    sk, r = character.skeleton, character.roles
    _, P = character.tpose_fk()
    off = np.linalg.norm(sk.offsets, axis=-1)

    def mean_sides(f):
        return float(np.mean([f(x) for x in SIDES]))

    leg = {x: [float(off[j].sum()) for j in limb_bones(character, x, "leg")] for x in SIDES}
    arm = {x: [float(off[j].sum()) for j in limb_bones(character, x, "arm")] for x in SIDES}
    L = mean_sides(lambda x: sum(leg[x]))
    T = float(np.linalg.norm(P[r["head"]] - P[r["hips"]]))
    hips = P[r["hips"]]
    grot_T, gpos_T = character.tpose_fk()
    ahead = []
    for x in SIDES:
        pts = foot_points(character, x, gpos_T * sk.units_m, grot_T, soles=True) / sk.units_m
        ahead.append(float(np.max(pts[:, 2])))
    return {
        "L": L, "T": T,
        "leg_split": mean_sides(lambda x: leg[x][0] / max(sum(leg[x]), 1e-12)),
        "arm_split": mean_sides(lambda x: arm[x][0] / max(sum(arm[x]), 1e-12)),
        "ankle": mean_sides(lambda x: P[r[f"{x}_foot"], 1] - character.floor_y) / L,
        "foot": float(np.mean(ahead)) / L,
        "hip_width": mean_sides(lambda x: abs(P[r[f"{x}_upper_leg"], 0] - hips[0])) / L,
        "pelvis": (hips[1] - mean_sides(lambda x: P[r[f"{x}_upper_leg"], 1])) / L,
        "torso": T / L,
        "chest": float(P[r["chest"], 1] - hips[1]) / T,
        "shoulder_height": mean_sides(lambda x: P[r[f"{x}_upper_arm"], 1] - hips[1]) / T,
        "shoulder_width": mean_sides(lambda x: abs(P[r[f"{x}_upper_arm"], 0] - P[r["chest"], 0])) / T,
        "arm": mean_sides(lambda x: sum(arm[x])) / T,
    }


def actor_template(character):
    """The body calibrate fits to the actor: the character's hierarchy and
    T-pose built as a person's where the character is not (HUMAN, as_person:
    the limbs' splits, the feet, the pelvis, the trunk's and the shoulders'
    proportions); the character itself when it is a person's in all of them.
    The fit then measures its legs, arms and spine (calibrate.place_actor)."""
    have = proportions(character)
    want = {k: as_person(v, k) for k, v in have.items() if k in HUMAN}
    if all(abs(want[k] - have[k]) < 1e-9 for k in want):
        return character
    sk, r = character.skeleton, character.roles
    grot_T, P0 = character.tpose_fk()
    L = have["L"]
    T = want["torso"] * L
    hips = P0[r["hips"]]
    # the role joints where a person of that leg has them (T-pose, skeleton units)
    goal = {}
    chest = hips + _unit(P0[r["chest"]] - hips) * want["chest"] * T
    goal["chest"] = chest
    goal["head"] = chest + _unit(P0[r["head"]] - P0[r["chest"]]) * (1.0 - want["chest"]) * T
    for x in SIDES:
        ul, ll, ft = (P0[r[f"{x}_{k}"]] for k in LIMB_JOINTS["leg"])
        sgn = 1.0 if ul[0] >= hips[0] else -1.0
        g_ul = np.array([hips[0] + sgn * want["hip_width"] * L, hips[1] - want["pelvis"] * L, ul[2]])
        g_ll = g_ul + _unit(ll - ul) * want["leg_split"] * L
        goal[f"{x}_upper_leg"], goal[f"{x}_lower_leg"] = g_ul, g_ll
        goal[f"{x}_foot"] = g_ll + _unit(ft - ll) * (1.0 - want["leg_split"]) * L
        ua, fa, hd = (P0[r[f"{x}_{k}"]] for k in LIMB_JOINTS["arm"])
        sgn = 1.0 if ua[0] >= P0[r["chest"], 0] else -1.0
        g_ua = np.array([chest[0] + sgn * want["shoulder_width"] * T, hips[1] + want["shoulder_height"] * T, ua[2]])
        A = want["arm"] * T
        g_fa = g_ua + _unit(fa - ua) * want["arm_split"] * A
        goal[f"{x}_upper_arm"], goal[f"{x}_forearm"] = g_ua, g_fa
        goal[f"{x}_hand"] = g_fa + _unit(hd - fa) * (1.0 - want["arm_split"]) * A
    # each segment's bones moved to reach its goal: along a limb or the trunk the change is
    # shared by the bones' lengths; the pelvis and the shoulder girdle move their last joint only
    # (their first bones may be shared by both sides)
    world = np.array([Q.rotate(grot_T[sk.parents[j]], sk.offsets[j]) if sk.parents[j] >= 0 else sk.offsets[j]
                      for j in range(sk.n)])
    segs = [("hips", "chest", True), ("chest", "head", True)]
    for x in SIDES:
        segs += [("hips", f"{x}_upper_leg", False), (f"{x}_upper_leg", f"{x}_lower_leg", True),
                 (f"{x}_lower_leg", f"{x}_foot", True), ("chest", f"{x}_upper_arm", False),
                 (f"{x}_upper_arm", f"{x}_forearm", True), (f"{x}_forearm", f"{x}_hand", True)]
    for a, b, shared in segs:
        path = path_between(sk, r[a], r[b])[1:]
        if not path:
            continue
        pos = _positions(sk, world)
        change = (goal[b] - goal.get(a, P0[r[a]])) - (pos[r[b]] - pos[r[a]])
        if shared:
            lens = np.linalg.norm(world[path], axis=-1)
            share = lens / lens.sum() if lens.sum() > 1e-12 else np.full(len(path), 1.0 / len(path))
            world[path] += share[:, None] * change
        else:
            world[path[-1]] += change
    # the feet: the ankle's height over the sole and the sole's reach ahead, as a person's
    fy = want["ankle"] / have["ankle"] if have["ankle"] > 1e-9 else 1.0
    fz = want["foot"] / have["foot"] if have["foot"] > 1e-9 else 1.0
    k = np.array([fz, fy, fz])
    below = {j for x in SIDES for j in range(sk.n) if r[f"{x}_foot"] in sk.chain(j) and j != r[f"{x}_foot"]}
    for j in below:
        world[j] *= k
    ends = {}
    for j, v in sk.end_sites.items():
        ends[j] = Q.inv_rotate(grot_T[j], Q.rotate(grot_T[j], v) * k) if (j in below or j in
                                                                          (r["left_foot"], r["right_foot"])) else v.copy()
    offsets = np.array([Q.inv_rotate(grot_T[sk.parents[j]], world[j]) if sk.parents[j] >= 0 else sk.offsets[j]
                        for j in range(sk.n)])
    out = with_offsets(character, offsets, ends, (fz, fy, fz))
    out.name = f"{character.name} (as a person)"
    return out


def _positions(sk, world):
    """T-pose positions from the bones' world vectors."""
    P = np.zeros((sk.n, 3))
    for j in range(sk.n):
        p = sk.parents[j]
        P[j] = world[j] + (P[p] if p >= 0 else 0.0)
    return P


def actor_model(template, ratios: dict):
    """The actor model: the template scaled per chain by the calibration's
    leg / arm / spine ratios (calibrate.chain_of_joints; the same body the
    mounts were measured against). The template itself at ratios 1."""
    r = np.array([ratios.get("leg", 1.0), ratios.get("arm", 1.0), ratios.get("spine", 1.0)], dtype=float)
    if np.all(r == 1.0):
        return template
    chain = chain_of_joints(template.skeleton, template.roles)
    out = with_bone_scales(template, r[chain], foot=float(r[0]), root_scale=float(r[0]))
    out.name = f"actor model of {template.name}"
    return out


# ------------------------------------------------------------------ kinematics of a few joints

def _fk_joints(sk, rot, trans, joints, units_m, G: dict | None = None):
    """Global rotations and positions (metres) of `joints` and their
    ancestors: {j: (G (F, 4), P (F, 3))}, from local rotations (F, J, 4) and
    translations (F, J, 3, skeleton units); only the chains asked for. G:
    global rotations already known ({j: (F, 4)}, e.g. of another skeleton
    with the same hierarchy and rotations), reused and completed in place.
    A joint whose translation the motion does not animate (its offset) is
    rotated as a constant vector (quat.rotate's fast path)."""
    need = sorted({a for j in joints for a in sk.chain(j)})
    G = {} if G is None else G
    out: dict = {}
    for j in need:
        p = sk.parents[j]
        t = trans[:, j]
        if np.all(t == sk.offsets[j]):
            t = sk.offsets[j] * units_m
        else:
            t = t * units_m
        if p < 0:
            g = G.get(j)
            if g is None:
                g = G[j] = rot[:, j]
            out[j] = (g, np.broadcast_to(t, (rot.shape[0], 3)) if t.ndim == 1 else t)
        else:
            gp, xp = out[p]
            g = G.get(j)
            if g is None:
                g = G[j] = Q.mul(gp, rot[:, j])
            out[j] = (g, xp + Q.rotate(gp, t))
    return out


def _mover(sk, hips: int) -> int:
    """The joint whose translation places the hips (body_ik's rule: the
    hips' own position channels, else the top-most joint above that has them)."""
    movers = [j for j in sk.chain(hips) if sk.has_position(j)] or [sk.chain(hips)[0]]
    return movers[-1]


def _lowest(character, side, g_foot):
    """(F,) the height of the foot's lowest point (targets.foot_points) above
    its ankle, the foot turned by its global rotation g_foot (F, 4)."""
    grot_T, gpos_T = tpose_m(character)
    j = character.roles[f"{side}_foot"]
    D = Q.mul(g_foot, Q.conj(grot_T[j]))
    pts = foot_points(character, side, gpos_T, grot_T, soles=True)
    return np.min(np.stack([Q.rotate(D, v)[:, 1] for v in pts]), axis=0)


def _heights(character):
    """(hip-joint height, hips-joint height) above the character's floor in
    its T-pose, metres."""
    grot_T, gpos_T = tpose_m(character)
    floor = character_floor(character, gpos_T, grot_T)
    r = character.roles
    hh = float(np.mean([gpos_T[r[f"{s}_upper_leg"], 1] for s in SIDES])) - floor
    return hh, float(gpos_T[r["hips"], 1]) - floor


# ------------------------------------------------------------------ the reach of a limb from its pose

def reach_from_pose(d0, d1, L, soft):
    """The base-to-end distance a limb goes to when its end is asked from d0
    (where the pose has it, d0 <= L) to d1: d1 itself where the limb reaches
    it; past L - soft (or past d0 when the pose is already inside that zone)
    an asymptotic approach to full stretch L (C1, no pop), so an unchanged
    target (d1 = d0) leaves the limb as it is."""
    d0, d1 = np.asarray(d0, dtype=float), np.asarray(d1, dtype=float)
    knee = np.maximum(L - soft, np.minimum(d0, L))
    room = np.maximum(L - knee, 1e-9)
    over = np.maximum(d1 - knee, 0.0)
    return np.where(d1 <= knee, d1, knee + room * (1.0 - np.exp(-over / room)))


def _limb_to(character, side, limb, G, P, target, soft):
    """Two-bone solve of one limb of the character to `target` (F, 3) from
    its pose (G, P: {joint: (F, 4)} / {joint: (F, 3)} globals, metres): in
    the plane the pose bends it in (the upper bone's carried hinge axis),
    the lower bone's twist about itself kept (pronation), the end's global
    rotation kept. Returns {joint: new global rotation} for the upper bone's
    and lower bone's joints, and the fraction of frames held short of the
    target (past full stretch)."""
    grot_T, gpos_T = tpose_m(character)
    a, b, c = (character.roles[f"{side}_{x}"] for x in LIMB_JOINTS[limb])
    dir1_T, dir2_T, hinge_T = limb_axes(character, side, limb, gpos_T)
    L1 = float(np.linalg.norm(gpos_T[b] - gpos_T[a]))
    L2 = float(np.linalg.norm(gpos_T[c] - gpos_T[b]))
    base = P[a]
    D1p = Q.mul(G[a], Q.conj(grot_T[a]))
    D2p = Q.mul(G[b], Q.conj(grot_T[b]))
    normal_p = Q.rotate(D1p, hinge_T)
    axis = target - base
    d1 = Q.norm(axis)
    u = Q.unscale(axis, np.maximum(d1, 1e-12))
    d0 = Q.norm(P[c] - base)
    de = reach_from_pose(d0, d1, L1 + L2, soft)
    short = float(np.mean(d1 - de > 1e-4))
    bend = Q.cross(u, normal_p)
    upper, lower, _, normal = ik.two_bone_directions(base, base + Q.scale(u, de), L1, L2, bend,
                                                     min_angle=np.radians(25))
    D1 = ik.frame_rotation(dir1_T, hinge_T, upper, normal, True)
    # the lower bone's own twist in the pose (relative to its plane's frame), kept
    F2p = ik.frame_rotation(dir2_T, hinge_T, Q.rotate(D2p, dir2_T), normal_p)
    D2 = Q.mul(ik.frame_rotation(dir2_T, hinge_T, lower, normal, True), Q.inv_mul(F2p, D2p))
    up, lo = limb_bones(character, side, limb)
    new = {j: Q.mul(D1, grot_T[j]) for j in [a] + up[:-1]}
    new.update({j: Q.mul(D2, grot_T[j]) for j in [b] + lo[:-1]})
    return new, short


def _set_globals(sk, rot, G, new, keep, frames):
    """Write new global rotations {joint: (n, 4)} of a chain, for the frames
    `frames` (n indices) of the local rotations rot (F, J, 4), and keep the
    joints `keep`'s globals (G, the end: its local is remade under the new
    parent); G holds the chain's other globals on those frames."""
    glob = dict(G)
    glob.update(new)
    for j in sorted(new) + list(keep):
        p = sk.parents[j]
        rot[frames, j] = glob[j] if p < 0 else Q.inv_mul(glob[p], glob[j])


# ------------------------------------------------------------------ the retarget

ROOT_DROP_S = 0.15          # the hips' drop for unreachable planted feet: its moving maximum and mean over this
FOOT_PITCH_MAX_DEG = 40.0   # a foot through the floor turns towards flat by up to this before the leg lifts it
PLANTED_W = 0.9             # contact weight from which a frame counts as planted (the floor's offset)


def _smooth_cover(x, n):
    """(F,) x covered smoothly: its centred moving maximum over n frames,
    then a Gaussian of sigma n / 2 (no kinks: the hips' height has no jerk
    from it)."""
    if n <= 1 or len(x) < 2:
        return x
    from scipy.ndimage import gaussian_filter1d, maximum_filter1d
    return gaussian_filter1d(maximum_filter1d(x, 2 * n + 1, mode="nearest"), n / 2.0, mode="nearest")


def root_drop(base, target, w, L, soft):
    """(F,) how far the hips must go down so that a leg from `base` (its hip
    joint, (F, 3)) reaches `target` (F, 3) within L - soft / 2, where the
    contact weight w (F,) is on (weighted by it); 0 where it reaches."""
    v = target - base
    reach = L - 0.5 * soft
    horiz = v[:, 0] ** 2 + v[:, 2] ** 2
    # lowering the base by d: |v + d y| = reach  ->  d = -v_y - sqrt(reach^2 - horiz) (v_y < 0: below)
    room = np.sqrt(np.maximum(reach * reach - horiz, 0.0))
    d = np.maximum(-v[:, 1] - room, 0.0)
    return np.where(Q.norm(v) > reach, d, 0.0) * np.clip(w, 0.0, 1.0)


def _foot_to_floor(character, side, g_foot, ankle, max_pitch):
    """Where a foot (global rotations g_foot (F, 4), ankles (F, 3)) would go
    through the floor, it turns about its own sideways axis through the ankle
    towards level (never past it, at most max_pitch radians), as little as
    brings its lowest point to y = 0; what is left, the ankle rises by.
    Returns the foot's rotations and the ankles' heights.

    The points' heights as the foot turns by phi about its sideways axis a
    (the first column of its rotation matrix M) are, by Rodrigues' formula,
    cos(phi) A + sin(phi) B + (1 - cos(phi)) C per point, with A, B, C made
    once from M's rows: the turn is found by bisection on those."""
    grot_T, gpos_T = tpose_m(character)
    j = character.roles[f"{side}_foot"]
    pts = foot_points(character, side, gpos_T, grot_T, soles=True)          # (P, 3)
    out_g, out_y = g_foot.copy(order="K"), ankle[:, 1].copy()
    D = Q.mul(g_foot, Q.conj(grot_T[j]))
    w, x, y, z = D[:, 0], D[:, 1], D[:, 2], D[:, 3]
    row1 = np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)])   # (3, F): M's row 1
    low = np.minimum.reduce(pts @ row1, axis=0)                             # the lowest point's height, as it is
    bad = np.flatnonzero(ankle[:, 1] + low < 0.0)
    if len(bad) == 0:
        return out_g, out_y
    Mb, yb = Q.to_matrix(D[bad]), ankle[bad, 1]                              # (n, 3, 3)
    A = Mb[:, 1, :] @ pts.T
    a = Mb[:, :, 0]                                                         # the sideways axis (world)
    row_b = a[:, 2:3] * Mb[:, 0, :] - a[:, 0:1] * Mb[:, 2, :]               # row 1 of [a]x M
    row_c = a[:, 1:2] * np.einsum("ni,nij->nj", a, Mb)                      # row 1 of a a^T M
    # as (P, n) rows, the lowest taken across the P rows: cos A + sin B + (1 - cos) C = C + cos (A - C) + sin B
    C = np.ascontiguousarray((row_c @ pts.T).T)
    AC = np.ascontiguousarray(A.T) - C
    B = np.ascontiguousarray((row_b @ pts.T).T)
    # the turn that levels the foot's forward direction (its third column's height), capped
    fwd_y = Mb[:, 1, 2]
    tilt = np.minimum(np.arcsin(np.clip(np.abs(fwd_y), 0.0, 1.0)), max_pitch)
    # forward's height after a turn by +phi: cos(phi) f_y + sin(phi) (a x f)_y + ...: its sign says which way levels
    cross_y = (a[:, 2] * Mb[:, 0, 2] - a[:, 0] * Mb[:, 2, 2])
    sign = np.where(cross_y * fwd_y > 0.0, -1.0, 1.0)

    def lowest(phi):
        h = AC * np.cos(phi)
        h += B * (np.sin(phi) * sign)
        h += C
        return yb + np.minimum.reduce(h, axis=0)

    lo, hi = np.zeros(len(bad)), tilt.copy()
    enough = lowest(hi) >= 0.0
    for _ in range(12):                                                     # the smallest turn enough
        mid = 0.5 * (lo + hi)
        up = lowest(mid) >= 0.0
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid)
    phi = np.where(enough, hi, tilt)
    axis = a / np.linalg.norm(a, axis=-1, keepdims=True)
    Dn = Q.mul(Q.from_axis_angle(axis, sign * phi), D[bad])
    out_g[bad] = Q.mul(Dn, grot_T[j])
    out_y[bad] = yb + np.maximum(-lowest(phi), 0.0)
    return out_g, out_y


def retarget(actor, character, rot, trans, planted: dict, rate_hz: float, opts):
    """The motion solved on `actor` (local rotations rot (F, J, 4) and
    translations trans (F, J, 3), actor units) put on `character` (see the
    module docstring). planted: {side: (F,) bool} the actor's foot contacts
    (the foot lock's). rot and trans are reused (written in place).
    Returns (rot, trans) in the character's units and a report dict."""
    sk, ska = character.skeleton, actor.skeleton
    roles = character.roles
    F = rot.shape[0]
    um, uma = sk.units_m, ska.units_m
    hips = roles["hips"]
    rep: dict = {"mode": getattr(opts, "retarget", "pose")}
    if actor is character:
        # the actor's own body: the IK's solution is the character's (its feet kept above the floor there)
        rep["root_scale"] = 1.0
        return rot, trans, rep
    # the actor's feet (rotation, ankle), and for `reach` its hands and head, before the
    # character's bones replace the actor's
    reach = rep["mode"] == "reach"
    ends_a = [actor.roles[f"{s}_foot"] for s in SIDES]
    if reach:
        ends_a += [actor.roles[f"{s}_hand"] for s in SIDES] + [actor.roles["head"]]
    glob: dict = {}                  # the joints' global rotations: the same on both skeletons
    fa = _fk_joints(ska, rot, trans, ends_a, uma, glob)
    fa = {j: fa[j] for j in ends_a + [hips, roles["chest"]] if j in fa}   # (what is used of it)
    feet_a = {s: fa[actor.roles[f"{s}_foot"]] for s in SIDES}
    # ---- 2. the root's path, scaled by the legs
    hh_c, hy_c = _heights(character)
    hh_a, hy_a = _heights(actor)
    k = hh_c / max(hh_a, 1e-9)
    rep["root_scale"] = round(k, 4)
    mover = _mover(ska, hips)
    p_h = fa[hips][1]                                                  # the actor's hips, world
    want = Q.empty((F, 3))
    want[:, 0] = p_h[:, 0] * k
    want[:, 2] = p_h[:, 2] * k
    want[:, 1] = hy_c + (p_h[:, 1] - hy_a) * k
    trans[:] = sk.offsets                                              # the character's bones
    chain = _fk_joints(sk, rot, trans, [hips], um, glob)
    par = sk.parents[mover]

    def place_root(want):
        delta = want - chain[hips][1]
        if par >= 0:
            delta = Q.inv_rotate(chain[par][0], delta)
        trans[:, mover] = sk.offsets[mover] + delta / um

    place_root(want)
    # ---- 3. the feet: pinned where the actor's were planted, on the floor, never below it
    grot_T, gpos_T = tpose_m(character)
    legs = {s: tuple(roles[f"{s}_{x}"] for x in LIMB_JOINTS["leg"]) for s in SIDES}
    G, P = {}, {}
    for j, (g, p) in _fk_joints(sk, rot, trans, [legs[s][2] for s in SIDES], um, glob).items():
        G[j], P[j] = g, p
    # where a flat foot's ankle stands (the T-pose's, above each one's floor), and how far the actor's
    # planted ankles stand off the world's floor on the whole (the calibration's floor is the actor
    # model's, not measured): the character's planted ankle is as high above its own standing height
    # as the actor's (times k), that offset taken off
    stand_c = {s: float(gpos_T[legs[s][2], 1] - character_floor(character, gpos_T, grot_T)) for s in SIDES}
    grot_Ta, gpos_Ta = tpose_m(actor)
    floor_a = character_floor(actor, gpos_Ta, grot_Ta)
    stand_a = {s: float(gpos_Ta[actor.roles[f"{s}_foot"], 1] - floor_a) for s in SIDES}
    pins, ws = {}, {}
    for s in SIDES:
        pl = planted.get(s)
        # (the whole contact's mean: a drift of the character's ankle over a contact is the proportions')
        pins[s], ws[s] = (pin_contacts(P[legs[s][2]], pl, rate_hz, drift_s=None) if pl is not None and opts.foot_lock
                          else (P[legs[s][2]].copy(), np.zeros(F)))
    on = np.concatenate([feet_a[s][1][ws[s] > PLANTED_W, 1] - stand_a[s] for s in SIDES])
    off = float(np.median(on)) if len(on) else 0.0
    rep["actor_floor_offset_cm"] = round(off * 100, 3)
    for s in SIDES:
        y_planted = stand_c[s] + k * (feet_a[s][1][:, 1] - stand_a[s] - off)
        pins[s][:, 1] = P[legs[s][2]][:, 1] + ws[s] * (y_planted - P[legs[s][2]][:, 1])
    # the hips go down where a planted foot is out of the leg's reach (smoothly, never up)
    drop = np.zeros(F)
    for s in SIDES:
        a, b, c = legs[s]
        L = float(np.linalg.norm(gpos_T[b] - gpos_T[a]) + np.linalg.norm(gpos_T[c] - gpos_T[b]))
        drop = np.maximum(drop, root_drop(P[a], pins[s], ws[s], L, opts.leg_soft_reach_m))
    if np.any(drop > 0):
        n = max(1, int(round(ROOT_DROP_S * rate_hz)) | 1)
        drop = _smooth_cover(drop, n)
        want[:, 1] -= drop
        place_root(want)
        for j in P:
            if hips in sk.chain(j):
                P[j] = P[j] - np.outer(drop, [0.0, 1.0, 0.0])
    rep["root_drop_cm_mean"] = round(float(np.mean(drop)) * 100, 3)
    for s in SIDES:
        a, b, c = legs[s]
        p0, w = P[c], ws[s]
        target = pins[s]
        target[:, [0, 2]] = p0[:, [0, 2]] + w[:, None] * (target[:, [0, 2]] - p0[:, [0, 2]])
        g_foot = G[c]
        lifted = np.zeros(F, dtype=bool)
        if opts.floor:
            g_foot, y = _foot_to_floor(character, s, G[c], target, np.radians(FOOT_PITCH_MAX_DEG))
            lifted = y > target[:, 1] + 1e-6
            target[:, 1] = y
        move = Q.norm(target - p0) + Q.angle(Q.inv_mul(G[c], g_foot))
        todo = np.flatnonzero(move > 1e-6)
        rep[f"{s}_foot_pinned_fraction"] = round(float(np.mean(w > 0.5)), 4)
        rep[f"{s}_foot_floor_lift_fraction"] = round(float(np.mean(lifted)), 4)
        rep[f"{s}_foot_correction_cm_mean"] = round(float(np.mean(Q.norm(target - p0))) * 100, 3)
        if len(todo) == 0:
            continue
        need = sorted(set(sk.chain(c)))
        Gs = {j: G[j][todo] for j in need}
        Ps = {j: P[j][todo] for j in need}
        Gs[c] = g_foot[todo]
        new, short = _limb_to(character, s, "leg", Gs, Ps, target[todo], opts.leg_soft_reach_m)
        rep[f"{s}_leg_short_fraction"] = round(short * len(todo) / F, 4)
        _set_globals(sk, rot, Gs, new, keep=[c], frames=todo)
    if reach:
        _reach(actor, character, rot, trans, fa, opts, rep)
    return rot, trans, rep


#: `reach`: the body parts a hand keeps its place to where it comes near them
#: (the actor's distance, metres for a 1.75 m actor): full within the first,
#: none beyond the second, a smoothstep between.
REACH_RADII = {"head": (0.20, 0.35), "chest": (0.12, 0.25), "hips": (0.12, 0.25), "hand": (0.15, 0.30)}


def _closeness(d, radii, size):
    """(F,) how much a hand d (F,) metres from a body part is in touch with it."""
    r0, r1 = radii[0] * size, radii[1] * size
    t = np.clip((r1 - d) / (r1 - r0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _sizes(character) -> dict:
    """The lengths the parts a hand may touch scale with (metres): the head's
    height over its joint, the torso, the hips' width; the other hand: the
    body's height (hands come in no other size a rig states reliably)."""
    um = character.skeleton.units_m
    _, P = character.tpose_fk()
    head = (character.head_top_y - P[character.roles["head"], 1]) * um
    return {"head": head, "chest": character.torso_m, "hips": character.hip_width_m, "hand": character.height_m}


def reach_targets(actor_pos: dict, char_pos: dict, k: dict, size: float) -> dict:
    """The hands' targets of `reach` (each (F, 3)), from the actor's
    positions and the character's (pose) positions of hands and body parts
    {"left_hand", "right_hand", "head", "chest", "hips": (F, 3)} (metres,
    world): a hand near a body part of the actor's keeps its offset from it
    (times k[part], the character's size of that part over the actor's), the
    two hands near each other keep theirs about their midpoint; elsewhere the
    pose's. size: the actor's height over 1.75 m (REACH_RADII scale with it)."""
    out = {}
    for side in SIDES:
        h_a, h_c = actor_pos[f"{side}_hand"], char_pos[f"{side}_hand"]
        acc = np.zeros_like(h_c)
        wsum = np.zeros(len(h_c))
        for part in ("head", "chest", "hips"):
            off = h_a - actor_pos[part]
            c = _closeness(Q.norm(off), REACH_RADII[part], size)
            acc += c[:, None] * (char_pos[part] + off * k[part])
            wsum += c
        norm = np.maximum(wsum, 1.0)
        out[side] = (acc + np.maximum(1.0 - wsum, 0.0)[:, None] * h_c) / norm[:, None]
    gap_a = actor_pos["left_hand"] - actor_pos["right_hand"]
    c = _closeness(Q.norm(gap_a), REACH_RADII["hand"], size)[:, None]
    mid = 0.5 * (out["left"] + out["right"])
    half = 0.5 * gap_a * k["hand"]
    out["left"] = (1 - c) * out["left"] + c * (mid + half)
    out["right"] = (1 - c) * out["right"] + c * (mid - half)
    return out


def _reach(actor, character, rot, trans, fa, opts, rep):
    """`reach`: the character's arms solved to reach_targets (in the plane
    the pose bends each elbow in, the forearm's twist and the hand's turn
    kept)."""
    sk, ska = character.skeleton, actor.skeleton
    r, ra = character.roles, actor.roles
    parts = ("left_hand", "right_hand", "head", "chest", "hips")
    fc = _fk_joints(sk, rot, trans, [r[x] for x in parts], sk.units_m)
    pos_a = {x: fa[ra[x]][1] for x in parts}
    pos_c = {x: fc[r[x]][1] for x in parts}
    sa, sc = _sizes(actor), _sizes(character)
    k = {x: sc[x] / max(sa[x], 1e-9) for x in sa}
    targets = reach_targets(pos_a, pos_c, k, actor.height_m / 1.75)
    G = {j: g for j, (g, _) in fc.items()}
    P = {j: p for j, (_, p) in fc.items()}
    for side in SIDES:
        c = r[f"{side}_hand"]
        move = Q.norm(targets[side] - P[c])
        todo = np.flatnonzero(move > 1e-6)
        rep[f"{side}_hand_reach_fraction"] = round(float(np.mean(move > 0.005)), 4)
        rep[f"{side}_hand_reach_cm_mean"] = round(float(np.mean(move)) * 100, 3)
        if len(todo) == 0:
            continue
        need = sorted(set(sk.chain(c)))
        Gs = {j: G[j][todo] for j in need}
        Ps = {j: P[j][todo] for j in need}
        new, short = _limb_to(character, side, "arm", Gs, Ps, targets[side][todo], opts.soft_reach_m)
        rep[f"{side}_arm_short_fraction"] = round(short * len(todo) / len(move), 4)
        _set_globals(sk, rot, Gs, new, keep=[c], frames=todo)
