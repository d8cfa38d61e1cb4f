"""Retargeting: the motion solved on the actor -> the user's character.

The sensors are reached on the *actor model* (the IK of body_ik.py runs on
it): the character's hierarchy with the actor's proportions. What the
sensors measure at calibration are the actor's leg length, arm span and
torso (calibrate.place_actor's three chain ratios); what the hold cannot
measure is how a limb splits between its two bones, so the actor model
splits each limb as a person does (`actor_template`): a character whose
thigh is 1.4x and shank 0.8x the actor's does not put the actor model's
knee where its own would be. The span is the shoulders' width and both
arms together; the take tells them apart (`measure_shoulders`: an arm
reaches no further than straight).

Then `retarget` puts that motion on the character (on the actor's own rig
only hold_floor: the body raised where planted feet sink below the hold):
  1. rotations: the actor model is the character's skeleton with bones
     lengthened or shortened along themselves, so both share the T-pose's
     local rotations and every joint's rotation relative to its rig's
     T-pose is its local rotation: carried over as it is; hips far wider
     than the actor's (a robot's) roll less, so that the hip joints stand
     as far above each other as the actor's do (the thighs and the spine
     keep their turns);
  2. the root's path scaled by the legs (k = the character's thigh and
     shank over the actor's): strides fit the character's legs, about the
     world origin; the hips' height is the character's standing height plus
     k times the actor's departure from its own;
  3. only what contacts need: where the actor's foot was planted (the foot
     lock's contacts, held on sideways while the actor's ankle stays where
     it stood: hold_on), the character's ankle is pinned where its own pose
     puts it over the contact (its mean, plus k times the actor's own shift
     where it stands for long, as the foot lock does) with its lowest sole
     point on the floor; the root follows the pins sideways and forwards
     (the legs keep their angles where the other proportions would slide
     the foot; with both feet planted, the move that turns the legs' bones
     least: a nearly straight leg keeps its length) and up, never down, and
     rises where a planted foot would go through the floor
     (planted_floor_rise): a nearly straight knee bends by degrees for a
     lift of millimetres; no foot below the floor at any time; the leg reaches
     the rest by a two-bone solve in the plane the pose's knee bends in,
     never past full stretch (a soft reach from where the pose is: no knee
     pop);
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
from .calibrate import DISTORTION_CM_PER_M2, chain_of_joints
from .rig import character_floor, limb_axes, tpose_m
from .targets import foot_points, pin_contacts, sensor_bones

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
    world = _bones_to(character, goal, _segments(), grot_T)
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
    out = with_offsets(character, _offsets(sk, grot_T, world), ends, (fz, fy, fz))
    out.name = f"{character.name} (as a person)"
    return out


def _segments(sides=SIDES, trunk=True, legs=True, arms=True) -> list:
    """(from role, to role, shared) of the segments actor_template may move:
    shared: the change is shared by the bones' lengths along the segment;
    else (the pelvis, the shoulder girdle) the side's own bones share its
    sideways part by their widths and the last joint takes the rest (their
    first bones may be both sides')."""
    segs = [("hips", "chest", True), ("chest", "head", True)] if trunk else []
    for x in sides:
        if legs:
            segs += [("hips", f"{x}_upper_leg", False), (f"{x}_upper_leg", f"{x}_lower_leg", True),
                     (f"{x}_lower_leg", f"{x}_foot", True)]
        if arms:
            segs += [("chest", f"{x}_upper_arm", False), (f"{x}_upper_arm", f"{x}_forearm", True),
                     (f"{x}_forearm", f"{x}_hand", True)]
    return segs


def _bones_to(character, goal: dict, segs, grot_T) -> np.ndarray:
    """The bones' T-pose world vectors (J, 3, skeleton units) moved so that
    each segment of `segs` (in order, _segments) ends at its role's goal
    position (T-pose, skeleton units; a role without a goal stays)."""
    sk, r = character.skeleton, character.roles
    world = np.array([Q.rotate(grot_T[sk.parents[j]], sk.offsets[j]) if sk.parents[j] >= 0 else sk.offsets[j]
                      for j in range(sk.n)])
    for a, b, shared in segs:
        path = path_between(sk, r[a], r[b])[1:]
        if not path or b not in goal:
            continue
        pos = _positions(sk, world)
        change = (goal[b] - goal.get(a, pos[r[a]])) - (pos[r[b]] - pos[r[a]])
        if shared:
            lens = np.linalg.norm(world[path], axis=-1)
            share = lens / lens.sum() if lens.sum() > 1e-12 else np.full(len(path), 1.0 / len(path))
            world[path] += share[:, None] * change
            continue
        # sideways, the side's own bones widen or narrow in proportion (a clavicle keeps its share of
        # the girdle's width); up and forward, the last joint moves
        mirror = b.replace("left_", "@").replace("right_", "left_").replace("@", "right_")
        other = set(sk.chain(r[mirror])) if mirror in r else set()
        own = [j for j in path if j not in other]
        lat = np.abs(world[own, 0])
        if own and lat.sum() > 1e-9:
            world[own, 0] += lat / lat.sum() * change[0]
            change = change * np.array([0.0, 1.0, 1.0])
        world[path[-1]] += change
    return world


def _offsets(sk, grot_T, world) -> np.ndarray:
    """Local offsets (J, 3) from the bones' T-pose world vectors."""
    return np.array([Q.inv_rotate(grot_T[sk.parents[j]], world[j]) if sk.parents[j] >= 0 else sk.offsets[j]
                     for j in range(sk.n)])


def _positions(sk, world):
    """T-pose positions from the bones' world vectors."""
    P = np.zeros((sk.n, 3))
    for j in range(sk.n):
        p = sk.parents[j]
        P[j] = world[j] + (P[p] if p >= 0 else 0.0)
    return P


def actor_model(template, ratios: dict, lift_m: float = 0.0):
    """The actor model: the template scaled per chain by the calibration's
    leg / arm / spine ratios (calibrate.chain_of_joints), its shoulders
    lift_m higher on the trunk (the calibration's shoulder_lift_m): the same
    body the mounts were measured against. The template itself at ratios 1
    and no lift."""
    r = np.array([ratios.get("leg", 1.0), ratios.get("arm", 1.0), ratios.get("spine", 1.0)], dtype=float)
    if np.all(r == 1.0) and not lift_m:
        return template
    out = template
    if not np.all(r == 1.0):
        chain = chain_of_joints(template.skeleton, template.roles)
        out = with_bone_scales(template, r[chain], foot=float(r[0]), root_scale=float(r[0]))
    if lift_m:
        sk, rl = out.skeleton, out.roles
        grot_T, P0 = out.tpose_fk()
        up = np.array([0.0, lift_m / sk.units_m, 0.0])
        goal = {f"{x}_{k}": P0[rl[f"{x}_{k}"]] + up for x in SIDES for k in LIMB_JOINTS["arm"]}
        out = with_offsets(out, _offsets(sk, grot_T, _bones_to(out, goal, _segments(trunk=False, legs=False), grot_T)))
    out.name = f"actor model of {template.name}"
    return out


def actor_of(template, cal):
    """The actor model a calibration measured (its chain ratios and shoulders' lift)."""
    return actor_model(template, cal.ratios, cal.actor.get("shoulder_lift_m", 0.0))


# ------------------------------------------------------------------ the shoulders, measured from the take

SHOULDER_QUANTILE = 0.05      # the quantile of the frames' bounds taken as the shoulders' width
SHOULDER_CONFIRM_M = 0.02    # a bound within this of the model's says the arms straighten there: its width stands
SHOULDER_FRAMES = 30000      # the take's frames looked at, at most (a straight arm lasts)
SHOULDER_MIN_S = 0.5          # seconds of bounding frames (both arms together) needed to measure it


def shoulder_bounds(w, w_T, s_m):
    """(F,) per frame, the widest shoulder that still lets the arm reach its
    wrist w (F, 3), metres, in the chest's T-pose frame with the arm's side
    towards +x: the shoulder s_m (3,) (the actor model's) moved sideways to
    a distance x from the midline, the arm as long as from there to the
    hold's wrist w_T (3,) (the arm straight in the hold). |w - s| <= |w_T - s|
    is linear in s: 2 (w_T - w) . s <= |w_T|^2 - |w|^2, so
    x <= x_m + (|w_T|^2 - |w|^2 - 2 (w_T - w) . s_m) / (2 (w_T - w)_x).
    NaN where it says nothing: the wrist out to the side (within 20 % of the
    arm of the hold's reach: the bound divides by that), or where the
    shoulder girdle moves (the hand above the shoulder, across the body or
    far forward)."""
    L = float(np.linalg.norm(w_T - s_m))
    d = w_T - w
    lat = d[:, 0]
    h = Q.unit(w - s_m)
    ok = (lat > 0.2 * L) & (h[:, 1] < 0.2) & (h[:, 2] < 0.5) & (w[:, 0] > -0.1 * w_T[0])
    out = np.full(len(w), np.nan)
    num = float(w_T @ w_T) - np.sum(w[ok] * w[ok], axis=-1) - 2.0 * (d[ok] @ s_m)
    out[ok] = s_m[0] + num / (2.0 * lat[ok])
    return out


def measure_shoulders(actor, cal, wpos, wquat, rate_hz: float, hold_tx=None):
    """The actor model with its shoulders where the take says the actor's
    are. The hold measures the span, the shoulders' width and the arms'
    length together; the take tells them apart: an arm reaches no further
    than straight, so every frame bounds how wide the shoulders can be
    (shoulder_bounds, the wrists in the chest's frame from the chest and
    hand sensors). The shoulder joints move in to the bounds'
    SHOULDER_QUANTILE plus the field's distortion at the hold's range
    (calibrate.DISTORTION_CM_PER_M2: the hold's reach bends by as much)
    where that is narrower than the model's, the arms lengthen by as much
    (the wrists stay where the calibration put them). A take whose arms
    never straighten away from the side (a wave, a guard: too few bounding
    frames, or a bound more than SHOULDER_CONFIRM_M wider than the model's)
    measures nothing: the shoulders are a person's (HUMAN's mean of the
    torso) where the model's are wider, and so is a bound wider than a person's
    (measured: the captures onto the default, the shoulders 1.01 -> 0.89 cm
    off the actor's on the mean). Left as they are: a body whose three chains
    measured one ratio (the character's proportions are the actor's). hold_tx: the sensors in the hold in the
    transmitter's frame ((S, 3) metres). Returns (actor, report)."""
    sites = list(cal.sites)
    rep: dict = {}
    if "chest" not in sites or cal.bones[sites.index("chest")] < 0 or len(set(cal.ratios.values())) == 1:
        return actor, rep
    sk, r = actor.skeleton, actor.roles
    um = sk.units_m
    grot_T, gpos_T = tpose_m(actor)
    # the hold's frames, then the take's outside it (at most SHOULDER_FRAMES of them, evenly spread)
    F = wpos.shape[0]
    a0, a1 = cal.window
    step = max(1, int(np.ceil((F - (a1 - a0)) / SHOULDER_FRAMES)))
    rest = np.arange(0, F, step)
    rest = rest[(rest < a0) | (rest >= a1)]
    idx = np.concatenate([np.arange(a0, a1), rest])
    bones = sensor_bones(cal, wpos[idx], wquat[idx], ["chest", "left_hand", "right_hand"])
    g_c, p_c = bones["chest"]
    D_c = Q.mul(g_c, Q.conj(grot_T[r["chest"]]))
    n_hold = a1 - a0
    bounds, s_m = [], {}
    for side in SIDES:
        flip = np.array([1.0 if side == "left" else -1.0, 1.0, 1.0])
        w = Q.inv_rotate(D_c, bones[f"{side}_hand"][1] - p_c) * flip
        s_m[side] = (gpos_T[r[f"{side}_upper_arm"]] - gpos_T[r["chest"]]) * flip
        w_T = np.median(w[:n_hold], axis=0)
        # the shoulder on the hold's arm line: the model's arm direction in its calibration pose through
        # the hold's wrist (where the mounts left the model's shoulder off it)
        d_T = Q.unit((gpos_T[r[f"{side}_hand"]] - gpos_T[r[f"{side}_upper_arm"]]) * flip)
        s_m[side] = w_T - float((w_T - s_m[side]) @ d_T) * d_T
        sb = shoulder_bounds(w[n_hold:], w_T, s_m[side])
        bounds.append(sb[np.isfinite(sb)])
    pooled = np.concatenate(bounds)
    x_m = float(np.mean([s_m[x][0] for x in SIDES]))
    rep["shoulder_model_cm"] = round(x_m * 100, 2)
    rep["shoulder_bound_frames"] = int(len(pooled) * step)
    bound = np.inf
    if len(pooled) * step >= SHOULDER_MIN_S * rate_hz:
        r_hold = float(np.mean(np.linalg.norm(hold_tx, axis=-1))) if hold_tx is not None else 0.0
        bound = float(np.quantile(pooled, SHOULDER_QUANTILE)) + DISTORTION_CM_PER_M2 * 0.01 * r_hold ** 2
        rep["shoulder_bound_cm"] = round(bound * 100, 2)
    T = float(np.linalg.norm(gpos_T[r["head"]] - gpos_T[r["hips"]]))
    person = HUMAN["shoulder_width"][0] * T
    if not bound < min(x_m + SHOULDER_CONFIRM_M, person):
        # nothing measured (the arms never straighten away from the side, or too seldom to say), or
        # a bound wider than a person's (it says no more than that the actor is one: the arms
        # straightened in too few frames, a dash's pumping arms): a person's (HUMAN), where the
        # model's are wider (the actor is a person, whatever the character)
        bound = person
        rep["shoulder_person_cm"] = round(bound * 100, 2)
    x = max(min(x_m, bound), 0.5 * x_m)
    rep["shoulder_cm"] = round(x * 100, 2)
    if x >= x_m - 1e-4:
        return actor, rep
    _, P0 = actor.tpose_fk()
    goal = {}
    for side in SIDES:
        ua, fa, hd = (P0[r[f"{side}_{k}"]] for k in LIMB_JOINTS["arm"])
        sg = 1.0 if side == "left" else -1.0
        g_ua = ua + np.array([sg * (x - s_m[side][0]) / um, 0.0, 0.0])
        split = float(np.linalg.norm(fa - ua) / max(np.linalg.norm(hd - ua), 1e-12))
        goal[f"{side}_upper_arm"] = g_ua
        goal[f"{side}_forearm"] = g_ua + split * (hd - g_ua)
        goal[f"{side}_hand"] = hd
    world = _bones_to(actor, goal, _segments(trunk=False, legs=False), grot_T)
    out = with_offsets(actor, _offsets(sk, grot_T, world))
    out.name = actor.name
    return out, rep


# ------------------------------------------------------------------ the limbs, where the hold stood far out

LIMB_NEAR_M = 1.5        # a limb's two sensors this near the transmitter read it to ~1 cm (DISTORTION_CM_PER_M2)
LIMB_MIN_S = 0.5         # seconds of such frames (after the hold and a second) needed to read a limb
LEG_STRAIGHT = 0.97      # a person's legs straighten to at least this share of their length in a take (the
                         # shared run: 0.973, near the transmitter; walks and stands 0.98-1.0)
REACH_QUANTILE = 0.99    # of an arm's wrist-to-shoulder distances: what the arm reaches at least ...
REACH_SLACK_M = 0.01     # ... less this (the straps' give about their distances from the joints: SITE_SIGMA)
LIMB_LIMBS = {"leg": ("hip", "hips", "foot"), "arm": ("chest", "chest", "hand")}   # base sensor, base role, end


def limb_bounds(d, leg: bool) -> tuple[float, float]:
    """(lower, upper) bounds of a limb's length (metres) from its base-to-end
    distances d (F,) over frames read well. An arm reaches no further than
    straight: at least the REACH_QUANTILE of them less REACH_SLACK_M, and
    need not ever straighten (no upper bound). A leg straightens to
    LEG_STRAIGHT of its length somewhere: at most their largest over that;
    its reach says nothing (the hip joints sit on the hip sensor's bone by
    the character's pelvis, a robot's 13 cm off a person's: its legs read
    1.4 cm long)."""
    if leg:
        return -np.inf, float(np.max(d)) / LEG_STRAIGHT
    return float(np.quantile(d, REACH_QUANTILE)) - REACH_SLACK_M, np.inf


def measure_limbs(actor, cal, wpos, wquat, pos_tx, rate_hz: float):
    """The actor model's legs and arms as long as the take says, where the
    hold stood far from the transmitter. There the field's distortion
    (about DISTORTION_CM_PER_M2 r^2) bends the hold's sensors by
    centimetres, and the chain ratios fitted to them read the limbs that
    much off (the shared run held at 3.1 m: the legs 6 cm long on every
    character not the actor's own; a walk held at 2.3 m: the arms 6.5 %
    short). Frames with the limb's sensors within LIMB_NEAR_M read it to a
    centimetre: each limb's length from its base joint (the hip joint on
    the hip sensor's bone, the shoulder joint on the chest's) to its end
    (the ankle, the wrist) is brought within limb_bounds of those frames,
    by at most twice the distortion at the hold's range (its two ends bent
    apart). The end joint moves, the mounts stay (far out they are the
    strap sites' already: calibrate.blend_with_site); the bones of the limb
    share the change by their lengths. Nothing where the hold stood within
    LIMB_NEAR_M, or with straps around the wrists or ankles (their joints
    are read off other bones). pos_tx (F, S, 3): the sensors in the
    transmitter's frame, metres. Returns (actor, report: the hold's range and the limbs
    changed, their lengths before and after; {} where none changed)."""
    sites = list(cal.sites)
    rep: dict = {}
    need = [x for b, _, e in LIMB_LIMBS.values() for x in [b] + [f"{sd}_{e}" for sd in SIDES]]
    if cal.lower or any(x not in sites or cal.bones[sites.index(x)] < 0 for x in need):
        return actor, rep
    a0, a1 = cal.window
    r_hold = float(np.mean(np.linalg.norm(np.median(pos_tx[a0:a1], axis=0), axis=-1)))
    if r_hold <= LIMB_NEAR_M:
        return actor, rep
    rep["limbs_hold_range_m"] = round(r_hold, 2)
    cap = 2.0 * DISTORTION_CM_PER_M2 * 0.01 * r_hold ** 2
    # the take's frames from a second after the hold (at most SHOULDER_FRAMES of them, evenly spread)
    F = pos_tx.shape[0]
    step = max(1, int(np.ceil(F / SHOULDER_FRAMES)))
    idx = np.arange(0, F, step)
    idx = idx[(idx < a0) | (idx >= a1 + int(round(rate_hz)))]
    rng = np.linalg.norm(pos_tx[idx], axis=-1)                       # (n, S)
    r = actor.roles
    grot_T, gpos_T = tpose_m(actor)
    _, P0 = actor.tpose_fk()
    bones = sensor_bones(cal, wpos[idx], wquat[idx], need)
    goal = {}
    for limb, (base, base_role, end) in LIMB_LIMBS.items():
        g_b, p_b = bones[base]
        D_b = Q.mul(g_b, Q.conj(grot_T[r[base_role]]))
        for side in SIDES:
            near = (rng[:, sites.index(base)] < LIMB_NEAR_M) & (rng[:, sites.index(f"{side}_{end}")] < LIMB_NEAR_M)
            if near.sum() * step < LIMB_MIN_S * rate_hz:
                continue
            a, b, c = (r[f"{side}_{k}"] for k in LIMB_JOINTS[limb])
            top = p_b[near] + Q.rotate(D_b[near], gpos_T[a] - gpos_T[r[base_role]])
            d = Q.norm(bones[f"{side}_{end}"][1][near] - top)
            if limb == "arm":
                # where the shoulder girdle moves (the hand above the shoulder, far forward or across
                # the body) the wrist reaches further than the arm: not read (as shoulder_bounds leaves
                # those frames out)
                flip = np.array([1.0 if side == "left" else -1.0, 1.0, 1.0])
                h = Q.inv_rotate(D_b[near], bones[f"{side}_{end}"][1][near] - top) * flip
                u = Q.unscale(h, np.maximum(Q.norm(h), 1e-9))
                ok = (u[:, 1] < 0.2) & (u[:, 2] < 0.5) & (u[:, 0] > -0.5)
                if ok.sum() * step < LIMB_MIN_S * rate_hz:
                    continue
                d = d[ok]
            L = float(np.linalg.norm(gpos_T[b] - gpos_T[a]) + np.linalg.norm(gpos_T[c] - gpos_T[b]))
            lo, hi = limb_bounds(d, limb == "leg")
            new = float(np.clip(np.clip(L, lo, hi), L - cap, L + cap))
            if abs(new - L) < 1e-4:
                continue
            f = new / L
            rep[f"{side}_{limb}_cm"] = round(new * 100, 2)
            rep[f"{side}_{limb}_model_cm"] = round(L * 100, 2)
            goal[f"{side}_{LIMB_JOINTS[limb][1]}"] = P0[a] + f * (P0[b] - P0[a])
            goal[f"{side}_{LIMB_JOINTS[limb][2]}"] = P0[a] + f * (P0[c] - P0[a])
    if not goal:
        return actor, {}
    world = _bones_to(actor, goal, _segments(trunk=False), grot_T)
    out = with_offsets(actor, _offsets(actor.skeleton, grot_T, world))
    out.name = actor.name
    return out, rep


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

    def local(j):
        # a joint's local rotations as a component-major copy: rot[:, j] strides by the whole
        # frame (J x 4 numbers), and every later product reads it a component at a time
        r = Q.empty(rot[:, j].shape)
        r[...] = rot[:, j]
        return r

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
                g = G[j] = local(j)
            out[j] = (g, np.broadcast_to(t, (rot.shape[0], 3)) if t.ndim == 1 else t)
        else:
            gp, xp = out[p]
            g = G.get(j)
            if g is None:
                g = G[j] = Q.mul(gp, local(j))
            out[j] = (g, xp + Q.rotate(gp, t))
    return out


def _mover(sk, hips: int) -> int:
    """The joint whose translation places the hips (body_ik's rule: the
    hips' own position channels, else the top-most joint above that has them)."""
    movers = [j for j in sk.chain(hips) if sk.has_position(j)] or [sk.chain(hips)[0]]
    return movers[-1]


def leg_length(character) -> float:
    """The legs' length (hip joint to knee to ankle, the mean of both), metres."""
    _, gpos_T = tpose_m(character)
    r = character.roles
    return float(np.mean([np.linalg.norm(gpos_T[r[f"{s}_lower_leg"]] - gpos_T[r[f"{s}_upper_leg"]])
                          + np.linalg.norm(gpos_T[r[f"{s}_foot"]] - gpos_T[r[f"{s}_lower_leg"]]) for s in SIDES]))


def _hip_line(character):
    """The T-pose's right-to-left hip joint vector (metres)."""
    _, gpos_T = tpose_m(character)
    r = character.roles
    return gpos_T[r["left_upper_leg"]] - gpos_T[r["right_upper_leg"]]


def _hip_width(character) -> float:
    return float(np.linalg.norm(_hip_line(character)))


def _level_pelvis(sk, rot, glob, hips, grot_T, hip_line, rho):
    """The hips joint's global rotation turned about the horizontal so that
    its hip line's rise (sin of its roll) is rho times the pose's; its
    children keep their global rotations (their locals remade). rot: local
    rotations (F, J, 4), written in place; glob: the joints' global
    rotations (the hips' entry replaced)."""
    G = glob[hips]
    D = Q.mul(G, Q.conj(grot_T[hips]))
    line = Q.rotate(D, Q.unit(hip_line))
    flat = line.copy()
    flat[:, 1] = 0.0
    flat = Q.unit(flat)
    rise = np.clip(line[:, 1], -1.0, 1.0)
    new_rise = rho * rise
    want = flat * np.sqrt(np.maximum(1.0 - new_rise ** 2, 0.0))[:, None]
    want[:, 1] = new_rise
    G_new = Q.mul(Q.between(line, want), G)
    kids = [j for j in range(sk.n) if sk.parents[j] == hips]
    for j in kids:
        G_j = glob[j] if j in glob else Q.mul(G, rot[:, j])
        rot[:, j] = Q.inv_mul(G_new, G_j)
        glob[j] = G_j
    p = sk.parents[hips]
    rot[:, hips] = G_new if p < 0 else Q.inv_mul(glob[p], G_new)
    glob[hips] = G_new


def _hips_height(character) -> float:
    """The hips joint's height above the character's floor in its T-pose, metres."""
    grot_T, gpos_T = tpose_m(character)
    return float(gpos_T[character.roles["hips"], 1]) - character_floor(character, gpos_T, grot_T)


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
    top = np.lib.stride_tricks.sliding_window_view(np.pad(x, n, mode="edge"), 2 * n + 1).max(axis=1)
    return gaussian_smooth(top, n / 2.0)


ROOT_FOLLOW_S = 0.1         # the root's following of the planted feet, smoothed over this (a Gaussian's sigma)


def across_free(v, on):
    """v (F,) where `on` (F,) bool (a foot planted), a straight line from one contact's value to the
    next across the frames between (the first and last held to the take's ends)."""
    t = np.arange(len(on))
    return np.interp(t, t[on], v[on])


KNEE_SIN_MIN = 0.05         # a knee this near straight (sin of its angle) is taken as this bent: how stiff it is


def leg_stiffness(v, upper: float, lower: float):
    """How much a planted leg's bones turn for its ankle moved by e (3,)
    relative to its hip, linearised: the sum over thigh and shank of their
    squared turns (rad^2) is c_across |e_across|^2 + c_along (e . u)^2, for
    the leg from hip to ankle v (F, 3) (metres) of bones upper and lower long,
    u its direction. Across, the whole leg swings: each bone by |e| / d; along,
    the knee bends by d e / (upper lower sin(knee)) and each bone turns by half
    of it. A nearly straight knee bends by degrees for millimetres along the
    leg (sin(knee) held from KNEE_SIN_MIN). Returns (u (F, 3), c_across (F,),
    c_along (F,))."""
    d = np.maximum(Q.norm(v), 1e-6)
    u = Q.unscale(v, d)
    cos_k = np.clip((upper * upper + lower * lower - d * d) / (2.0 * upper * lower), -1.0, 1.0)
    sin_k = np.maximum(np.sqrt(1.0 - cos_k * cos_k), KNEE_SIN_MIN)
    return u, 2.0 / (d * d), 0.5 * (d / (upper * lower * sin_k)) ** 2


def root_follow(offsets: dict, w: dict, rate_hz: float, legs: dict | None = None):
    """(F, 3) how far the root moves sideways and forwards (and up) so that
    the planted feet stand on their pins with the least change of the legs'
    angles: per foot, offsets {side: (F, 3)} from its ankle to its pin times
    its contact weight w {side: (F,)} (0 free, 1 planted), and its leg
    ({side: (hip joint (F, 3), ankle (F, 3), thigh, shank)}, metres; None:
    the feet's mean by weight). Where one foot is planted the root takes its whole
    offset (no angle changes); where both are, the move that turns their
    bones least by their stiffness (leg_stiffness, weighted least squares: a
    nearly straight leg keeps its length, a bent one gives).
    Where a foot is planted (weight sum over 0.5), across the free frames
    between contacts a straight line from one contact's to the next, smoothed
    (ROOT_FOLLOW_S). Up only, never down: a leg does not bend its nearly
    straight knee to lift a planted foot, the body rises (measured on the
    retarget table: the thighs 1.4x 4.34 -> 4.28 deg, the robot 5.91 ->
    5.88; following them down too, the robot 5.97, the default 4.68: the
    legs reach down, and root_drop lowers the hips where they cannot; the
    least squares over both legs, against their mean: thighs 1.4x 4.28 ->
    4.22, a lunge 1.14 -> 0.63 over the own rig). None without contacts."""
    sides = list(offsets)
    W = np.sum([w[s] for s in sides], axis=0)
    on = W > 0.5
    if not np.any(on):
        return None
    d = np.sum([offsets[s] for s in sides], axis=0) / np.maximum(W, 1e-12)[:, None]
    both = np.flatnonzero(on & np.all([w[s] > 0.0 for s in sides], axis=0)) if legs is not None else []
    if len(both):
        # (with one foot's weight alone the least squares is its offset: the mean above)
        stiff = {s: leg_stiffness(legs[s][1][both] - legs[s][0][both], legs[s][2], legs[s][3]) for s in sides}
        d[both] = _least_turn({s: offsets[s][both] for s in sides}, {s: w[s][both] for s in sides}, stiff, sides)
    d[:, 1] = np.maximum(d[:, 1], 0.0)
    out = np.zeros((len(W), 3))
    for i in range(3):
        out[:, i] = gaussian_smooth(across_free(d[:, i], on), ROOT_FOLLOW_S * rate_hz)
    return out


def _least_turn(offsets: dict, w: dict, legs: dict, sides) -> np.ndarray:
    """(F, 3) the move x minimising sum_s w_s (o_s - x)^T M_s (o_s - x), o_s the
    offsets over their weights, M_s = c_across I + (c_along - c_across) u u^T
    (leg_stiffness): x = A^-1 b with A = sum w_s M_s = alpha I + sum_s beta_s u_s
    u_s^T, solved rank one at a time (Sherman-Morrison), no 3 x 3 per frame."""
    alpha = np.zeros(len(next(iter(w.values()))))
    b = np.zeros_like(offsets[sides[0]])
    terms = []
    for s in sides:
        u, c_x, c_a = legs[s]
        o = offsets[s]                                  # (already times the weight)
        b += c_x[:, None] * o + ((c_a - c_x) * np.sum(u * o, axis=-1))[:, None] * u
        alpha += w[s] * c_x
        terms.append((u, w[s] * (c_a - c_x)))
    alpha = np.maximum(alpha, 1e-12)

    def inv(y, upto):
        """(alpha I + the first `upto` rank-one terms)^-1 y."""
        if upto == 0:
            return y / alpha[:, None]
        u, beta = terms[upto - 1]
        x, z = inv(y, upto - 1), inv(u, upto - 1)
        k = beta * np.sum(u * x, axis=-1) / (1.0 + beta * np.sum(u * z, axis=-1))
        return x - k[:, None] * z

    return inv(b, len(terms))


def gaussian_smooth(x, sigma: float):
    """(F,) x smoothed by a Gaussian of sigma frames (the ends held)."""
    if sigma <= 0 or len(x) < 2:
        return x.copy()
    r = int(np.ceil(4 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    return np.convolve(np.pad(x, r, mode="edge"), k / k.sum(), mode="valid")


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


def _foot_low(character, side, g_foot):
    """A foot's sole points (P, 3) (foot_points with soles, T-pose, from the ankle), its turn from
    the T-pose D (F, 4) at the global rotations g_foot (F, 4), and the height of its lowest point
    relative to the ankle (F,) (row 1 of D's matrix times each point)."""
    grot_T, gpos_T = tpose_m(character)
    j = character.roles[f"{side}_foot"]
    pts = foot_points(character, side, gpos_T, grot_T, soles=True)
    D = Q.mul(g_foot, Q.conj(grot_T[j]))
    w, x, y, z = D[:, 0], D[:, 1], D[:, 2], D[:, 3]
    row1 = np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)])   # (3, F)
    return pts, D, np.minimum.reduce(pts @ row1, axis=0)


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
    grot_T, _ = tpose_m(character)
    j = character.roles[f"{side}_foot"]
    out_g, out_y = g_foot.copy(order="K"), ankle[:, 1].copy()
    pts, D, low = _foot_low(character, side, g_foot)                        # the lowest point's height, as it is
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




PLANTED_RISE_S = 0.1       # the body's rise over planted feet through the floor, covered smoothly over this


def planted_floor_rise(character, G: dict, pins: dict, ws: dict, rate_hz: float):
    """(F,) how far the whole body rises so that planted feet stand on the
    floor at their pins rather than through it (their lowest sole point,
    foot_points with soles, at the pose's foot rotation G {joint: (F, 4)}
    and the pin's height {side: (F, 3)}): per frame the deeper planted foot
    (times its contact weight ws {side: (F,)}), across the free frames
    between contacts a straight line, covered smoothly (_smooth_cover over
    PLANTED_RISE_S: a nearly straight leg bends by the square root of
    whatever is left for it to lift); None
    where no planted foot goes through. The actor's IK lets a foot touch
    5 mm into the floor, with no sole under its toes: a nearly straight
    standing leg that the legs' solve lifted by that much bent its knee by
    degrees (a standing bow onto the actor's rig 1.2x tall: MPSAE 4.16 deg
    before the retarget, 4.73 after, 4.39 with the body raised)."""
    F = next(iter(ws.values())).shape[0]
    sink, W = np.zeros(F), np.zeros(F)
    for s in SIDES:
        low = _foot_low(character, s, G[character.roles[f"{s}_foot"]])[2] + pins[s][:, 1]
        sink = np.maximum(sink, np.maximum(-low, 0.0) * ws[s])
        W += ws[s]
    on = W > 0.5
    if not np.any(sink[on] > 0):
        return None
    n = max(1, int(round(PLANTED_RISE_S * rate_hz)) | 1)
    return _smooth_cover(across_free(sink, on), n)


def _legs_to(character, rot, G, P, pins: dict, ws: dict, opts, rep: dict) -> None:
    """The legs to their feet's targets: pins {side: (F, 3)} where the
    contact weights ws {side: (F,)} are on (sideways and forwards blended
    by them once more: the pin's own blend eased), no foot below the floor
    (_foot_to_floor, opts.floor), by a two-bone solve from the pose (G, P:
    the legs' global rotations and positions, metres) where anything moves.
    rot: local rotations (F, J, 4), written in place."""
    sk, roles = character.skeleton, character.roles
    F = rot.shape[0]
    legs = {s: tuple(roles[f"{s}_{x}"] for x in LIMB_JOINTS["leg"]) for s in SIDES}
    for s in SIDES:
        a, b, c = legs[s]
        p0, w = P[c], ws[s]
        target = pins[s]
        target[:, [0, 2]] = p0[:, [0, 2]] + w[:, None] * (target[:, [0, 2]] - p0[:, [0, 2]])
        lifted = np.zeros(F, dtype=bool)
        need = sorted(set(sk.chain(c)))
        short, moved = 0.0, False
        # a block of frames at a time (each frame's own arithmetic): the temporaries of a block, not
        # of the take (an hour at 100 Hz: 0.2 GB less at the solve's peak)
        for f0 in range(0, F, LEG_BLOCK):
            blk = slice(f0, min(F, f0 + LEG_BLOCK))
            g_foot = G[c][blk]
            if opts.floor:
                g_foot, y = _foot_to_floor(character, s, g_foot, target[blk], np.radians(FOOT_PITCH_MAX_DEG))
                lifted[blk] = y > target[blk, 1] + 1e-6
                target[blk, 1] = y
            move = Q.norm(target[blk] - p0[blk]) + Q.angle(Q.inv_mul(G[c][blk], g_foot))
            todo = np.flatnonzero(move > 1e-6)
            if len(todo) == 0:
                continue
            frames = f0 + todo
            moved = True
            Gs = {j: G[j][frames] for j in need}
            Ps = {j: P[j][frames] for j in need}
            Gs[c] = g_foot[todo]
            new, sh = _limb_to(character, s, "leg", Gs, Ps, target[frames], opts.leg_soft_reach_m)
            short += sh * len(todo)
            _set_globals(sk, rot, Gs, new, keep=[c], frames=frames)
        rep[f"{s}_foot_pinned_fraction"] = round(float(np.mean(w > 0.5)), 4)
        rep[f"{s}_foot_floor_lift_fraction"] = round(float(np.mean(lifted)), 4)
        rep[f"{s}_foot_correction_cm_mean"] = round(float(np.mean(Q.norm(target - p0))) * 100, 3)
        if moved:
            rep[f"{s}_leg_short_fraction"] = round(short / F, 4)


LEG_BLOCK = 65536          # frames the legs' solve takes at a time


def retarget(actor, character, rot, trans, planted: dict, rate_hz: float, opts, hold=None):
    """The motion solved on `actor` (local rotations rot (F, J, 4) and
    translations trans (F, J, 3), actor units) put on `character` (see the
    module docstring). planted: {side: (F,) bool} the actor's foot contacts
    (the foot lock's). hold: the calibration hold's frames (a0, a1), where
    the feet show the floor (the actor's own rig: hold_floor). rot and
    trans are reused (written in place).
    Returns (rot, trans) in the character's units and a report dict."""
    sk, ska = character.skeleton, actor.skeleton
    roles = character.roles
    F = rot.shape[0]
    um, uma = sk.units_m, ska.units_m
    hips = roles["hips"]
    rep: dict = {"mode": getattr(opts, "retarget", "pose")}
    if actor is character:
        # the actor's own body: the IK's solution is the character's (its feet kept above the floor
        # there within the noise of a planted sensor: measured, keeping them above it with no
        # tolerance bends the same-rig knees, 1.98 -> 2.08 cm on the simulated takes), the body
        # raised where planted feet sink below the hold's floor (no joint turned)
        rep["root_scale"] = 1.0
        if hold is not None and opts.foot_lock and opts.floor:
            hold_floor(character, rot, trans, planted, rate_hz, hold, rep)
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
    # ---- 1b. hips much wider or narrower than the actor's (scaled): the pelvis's roll leaves the hip
    # joints as far above each other as the actor's are, the spine and the thighs keep their turns
    k = leg_length(character) / max(leg_length(actor), 1e-9)
    rho = k * _hip_width(actor) / max(_hip_width(character), 1e-9)
    if rho < 1.0 - 1e-3:
        _level_pelvis(sk, rot, glob, hips, tpose_m(character)[0], _hip_line(character), rho)
        rep["pelvis_roll_scale"] = round(rho, 4)
    # ---- 2. the root's path, scaled by the legs
    hy_c, hy_a = _hips_height(character), _hips_height(actor)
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

    def move_root(delta):
        """The whole body moved by delta (F, 3) metres: the root's path and the legs' positions P."""
        want[:] += delta
        place_root(want)
        for j in P:
            if hips in sk.chain(j):
                P[j] = P[j] + delta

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
    # pins: sideways and forwards over the contacts held on while the actor's ankle stays where it
    # stood (hold_on: the foot lock's contacts start late and end early, and there a character of
    # other proportions slides), up and down over the foot lock's own (wy)
    pins, ws, wy = {}, {}, {}
    for s in SIDES:
        pl = planted.get(s) if opts.foot_lock else None
        if pl is None:
            pins[s], ws[s], wy[s] = P[legs[s][2]].copy(), np.zeros(F), np.zeros(F)
            continue
        a = feet_a[s][1]
        held = hold_on(pl, a, HOLD_ON_M, max(int(round(HOLD_ON_S * rate_hz)), 1))
        # the whole contact's mean of the pose's ankle (its drift over a contact is the proportions'),
        # plus k times the actor's own shift where it stands for long (the foot lock's FOOT_DRIFT_S:
        # a standing foot shifts and rolls with the weight on it; pinned to its whole mean instead, a
        # standing bow onto the actor's rig 1.2x tall bent its straight knees, MPSAE 4.39 -> 4.22 deg)
        # (pin_contacts is linear in the positions: pin(P) + k (pin_1s(a) - pin(a)) = pin(P - k a) + k pin_1s(a))
        pins[s], ws[s] = pin_contacts(P[legs[s][2]] - k * a, held, rate_hz, drift_s=None)
        pins[s] += k * pin_contacts(a, held, rate_hz)[0]
        wy[s] = pin_contacts(np.empty((F, 0)), pl, rate_hz, drift_s=None)[1] if np.any(held != pl) else ws[s]
    on = np.concatenate([feet_a[s][1][wy[s] > PLANTED_W, 1] - stand_a[s] for s in SIDES])
    off = float(np.median(on)) if len(on) else 0.0
    rep["actor_floor_offset_cm"] = round(off * 100, 3)
    for s in SIDES:
        y_planted = stand_c[s] + k * (feet_a[s][1][:, 1] - stand_a[s] - off)
        pins[s][:, 1] = P[legs[s][2]][:, 1] + wy[s] * (y_planted - P[legs[s][2]][:, 1])
    # the root follows the planted feet: where the carried pose's ankle is off its pin (the character's
    # legs and hips turn the same angles over other lengths), the whole body moves, not the legs' angles
    bones = {s: [float(np.linalg.norm(gpos_T[legs[s][i + 1]] - gpos_T[legs[s][i]])) for i in (0, 1)] for s in SIDES}
    shift = root_follow({s: pins[s] - P[legs[s][2]] for s in SIDES}, ws, rate_hz,
                        {s: (P[legs[s][0]], P[legs[s][2]], *bones[s]) for s in SIDES})
    if shift is not None:
        move_root(shift)
        rep["root_follow_cm_mean"] = round(float(np.mean(Q.norm(shift))) * 100, 3)
    # the hips go down where a planted foot is out of the leg's reach (smoothly, never up)
    drop = np.zeros(F)
    for s in SIDES:
        drop = np.maximum(drop, root_drop(P[legs[s][0]], pins[s], wy[s], sum(bones[s]), opts.leg_soft_reach_m))
    if np.any(drop > 0):
        n = max(1, int(round(ROOT_DROP_S * rate_hz)) | 1)
        drop = _smooth_cover(drop, n)
        move_root(np.outer(-drop, [0.0, 1.0, 0.0]))
    rep["root_drop_cm_mean"] = round(float(np.mean(drop)) * 100, 3)
    # planted feet through the floor at their pins: the body rises, not the leg
    rise = planted_floor_rise(character, G, pins, wy, rate_hz) if opts.floor else None
    if rise is not None:
        move_root(np.outer(rise, [0.0, 1.0, 0.0]))
        for s in SIDES:
            pins[s][:, 1] += rise
        rep["planted_floor_rise_cm_mean"] = round(float(np.mean(rise)) * 100, 3)
    _legs_to(character, rot, G, P, pins, ws, opts, rep)
    if reach:
        _reach(actor, character, rot, trans, fa, opts, rep)
    return rot, trans, rep


HOLD_ON_M = 0.01           # a contact's pin holds on while the actor's ankle stays within this of where it stood
HOLD_ON_S = 0.1            # ... for at most this long at each end


def hold_on(planted, p, tol: float, n: int):
    """(F,) the contacts `planted` (F,) bool (runs of 3 frames or more)
    held on at each end, by up to n frames, while the ankle p (F, 3)
    stays within tol (metres) of where it stood at that end: the foot
    lock's contacts start after a foot has landed and end before it lifts
    (its speed threshold, over smoothed noisy ankles), and in those frames a
    character of other proportions, carrying the actor's angles, slides
    its planted foot (measured: 8-50 cm/s in them, against under 1 inside
    the contacts). All contacts at once (contacts x n)."""
    F = len(planted)
    out = np.asarray(planted, dtype=bool).copy()
    if n < 1 or not out.any():
        return out
    edges = np.diff(np.concatenate([[0], out.astype(np.int8), [0]]))
    s0, s1 = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    keep = s1 - s0 >= 3
    s0, s1 = s0[keep], s1[keep]
    steps = np.arange(1, n + 1)
    for ref, sign in ((s1 - 1, 1), (s0, -1)):
        idx = ref[:, None] + sign * steps[None, :]
        inside = (idx >= 0) & (idx < F)
        idx = np.clip(idx, 0, F - 1)
        near = inside & (np.linalg.norm(p[idx] - p[ref][:, None, :], axis=-1) < tol)
        run = np.cumprod(near, axis=1).astype(bool)        # up to the first frame that moved away
        out[idx[run]] = True
    return out


def raise_root(character, rot, trans, rise) -> None:
    """The whole body raised by rise (F,) metres: the joint that places the
    hips (_mover) moved up in the world (trans written in place)."""
    sk = character.skeleton
    mover = _mover(sk, character.roles["hips"])
    up = np.zeros((len(rise), 3))
    up[:, 1] = rise
    par = sk.parents[mover]
    if par >= 0:
        up = Q.inv_rotate(_fk_joints(sk, rot, trans, [par], sk.units_m)[par][0], up)
    trans[:, mover] += up / sk.units_m


HOLD_FLOOR_S = 0.25        # the body's rise over planted feet sunk below the hold's floor, smoothed over this


def hold_floor(character, rot, trans, planted: dict, rate_hz: float, hold, rep: dict) -> None:
    """The actor's own rig: where a planted foot's ankle or toes sink below
    the height they stood at in the hold (its median over the hold's frames
    `hold` (a0, a1): the floor as the feet showed it), the whole body rises
    by as much, never down. Per frame the deeper of the planted feet (times
    its contact weight, pin_contacts'), across the free frames between
    contacts a straight line from one contact's to the next, smoothed by a
    Gaussian of HOLD_FLOOR_S: no joint turns (the pose is the IK's), the
    feet stand on the floor where the field's distortion at range reads
    them lower. rot / trans: local rotations and translations (F, J, ...),
    the root's translation written in place."""
    sk, roles = character.skeleton, character.roles
    um = sk.units_m
    a0, a1 = (int(x) for x in hold)
    F = rot.shape[0]
    if not (0 <= a0 < a1 <= F) or any(planted.get(s) is None for s in SIDES):
        return
    points = {s: [roles[k] for k in (f"{s}_foot", f"{s}_toes") if k in roles] for s in SIDES}
    fk = _fk_joints(sk, rot, trans, [j for s in SIDES for j in points[s]], um)
    sink, W = np.zeros(F), np.zeros(F)
    for s in SIDES:
        _, w = pin_contacts(np.empty((F, 0)), planted[s], rate_hz, drift_s=None)     # (the weights alone)
        depth = np.max([np.median(fk[j][1][a0:a1, 1]) - fk[j][1][:, 1] for j in points[s]], axis=0)
        sink = np.maximum(sink, np.maximum(depth, 0.0) * w)
        W += w
    on = W > 0.5
    if not np.any(on):
        return
    rise = gaussian_smooth(across_free(sink, on), HOLD_FLOOR_S * rate_hz)
    raise_root(character, rot, trans, rise)
    rep["hold_floor_rise_cm_mean"] = round(float(np.mean(rise)) * 100, 3)
    rep["hold_floor_rise_cm_max"] = round(float(np.max(rise)) * 100, 3)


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
    sk = character.skeleton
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
