"""Retargeting onto characters of other proportions (issue 14): the rig
variants, the actor model, the retarget stage's parts, the retarget metrics,
and whole solves of the shipped fixtures onto characters of other
proportions compared with their real motion-capture truth."""
from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from mocap7 import quat as Q
from mocap7.character.model import character_from_skeleton, character_to_dict, default_character
from mocap7.character.variants import motion_on, part_joints, scaled_character
from mocap7.errors import DataError, UsageError
from mocap7.formats import bvh
from mocap7.skeleton import Motion, fk_motion
from mocap7.solve import retarget as RT
from mocap7.solve.options import SolveOptions
from mocap7.solve.pipeline import solve_streams
from mocap7.take import m7log
from mocap7.truth.evaluate import evaluate, evaluate_retarget, feet_below_floor_cm, tpose_offsets_deg

ROOT = pathlib.Path(__file__).resolve().parent.parent
FIX = ROOT / "fixtures"


@pytest.fixture(scope="module")
def walk():
    truth = bvh.load(str(FIX / "walk_normal.truth.bvh"))
    return truth, character_from_skeleton(truth.skeleton, name="actor", motion=truth), \
        m7log.read_streams(str(FIX / "walk_normal.m7"))


@pytest.fixture(scope="module")
def punch():
    truth = bvh.load(str(FIX / "punch_normal.truth.bvh"))
    return truth, character_from_skeleton(truth.skeleton, name="actor", motion=truth), \
        m7log.read_streams(str(FIX / "punch_normal.m7"))


# ---------------------------------------------------------------- variants of a rig

def _seg(ch, a, b):
    _, P = ch.tpose_fk()
    return float(np.linalg.norm(P[ch.roles[b]] - P[ch.roles[a]])) * ch.skeleton.units_m


def test_variant_scales_its_segments_and_keeps_the_tpose():
    ch = default_character()
    v = scaled_character(ch, thigh=1.4, shank=0.8, shoulders=1.3)
    assert _seg(v, "left_upper_leg", "left_lower_leg") == pytest.approx(1.4 * _seg(ch, "left_upper_leg", "left_lower_leg"))
    assert _seg(v, "right_lower_leg", "right_foot") == pytest.approx(0.8 * _seg(ch, "right_lower_leg", "right_foot"))
    assert v.shoulder_width_m == pytest.approx(1.3 * ch.shoulder_width_m, rel=0.02)
    _, P0 = ch.tpose_fk()
    _, P1 = v.tpose_fk()
    r = ch.roles
    # the shoulders widen sideways only: the same height, the arms still straight out
    assert P1[r["left_upper_arm"], 1] == pytest.approx(P0[r["left_upper_arm"], 1])
    arm = P1[r["left_hand"]] - P1[r["left_upper_arm"]]
    assert abs(arm[1]) < 1e-9 and abs(arm[2]) < 1e-9 and arm[0] > 0
    # the floor stays under the soles: the ankles as high above it as before
    assert P1[r["left_foot"], 1] - v.floor_y == pytest.approx(P0[r["left_foot"], 1] - ch.floor_y)
    assert v.hip_height_m == pytest.approx(ch.hip_height_m + 0.4 * 0.43 - 0.2 * 0.425, abs=1e-6)
    np.testing.assert_array_equal(v.tpose, ch.tpose)


def test_variant_parts_and_bad_input():
    ch = default_character()
    names = [ch.skeleton.names[j] for j in part_joints(ch, "spine")]
    assert names == ["Spine", "Spine1", "Spine2"]
    assert scaled_character(ch, 1.2).height_m == pytest.approx(1.2 * ch.height_m)
    with pytest.raises(UsageError, match="unknown part 'elbow'"):
        scaled_character(ch, elbow=1.1)
    with pytest.raises(UsageError, match="must be a number > 0"):
        scaled_character(ch, arms=0)


def test_motion_on_a_scaled_actor_is_the_motion_scaled(walk):
    truth, actor, _ = walk
    big = scaled_character(actor, 1.2)
    m = motion_on(big, actor, truth)
    _, p0 = fk_motion(truth)
    _, p1 = fk_motion(m)
    np.testing.assert_allclose(p1, 1.2 * p0, atol=1e-4)     # (cm)


# ---------------------------------------------------------------- the actor model

def test_a_persons_rig_is_its_own_template(walk):
    _, actor, _ = walk
    assert RT.actor_template(actor) is actor
    assert RT.actor_template(default_character()) is not None
    assert RT.actor_template(default_character()).skeleton.n == 22


def test_a_split_no_person_has_is_not_the_actor_models(walk):
    """A character whose thigh is 1.4x and shank 0.8x the actor's: the actor
    model splits the leg as a person does, the leg's length is the character's."""
    _, actor, _ = walk
    ch = scaled_character(actor, thigh=1.4, shank=0.8)
    have = RT.proportions(ch)
    t = RT.actor_template(ch)
    got = RT.proportions(t)
    assert have["leg_split"] > 0.6
    assert got["leg_split"] == pytest.approx(RT.HUMAN["leg_split"][0], abs=1e-6)
    assert got["L"] == pytest.approx(have["L"])
    # the T-pose is kept (legs straight down, arms straight out)
    _, P = t.tpose_fk()
    r = t.roles
    assert abs(P[r["left_foot"], 0] - P[r["left_upper_leg"], 0]) < 1e-9


def test_as_person_keeps_within_the_tolerance_and_takes_the_mean_beyond_twice():
    mu, tol = RT.HUMAN["arm_split"]
    assert RT.as_person(mu + 0.9 * tol, "arm_split") == pytest.approx(mu + 0.9 * tol)
    assert RT.as_person(mu - 2.5 * tol, "arm_split") == pytest.approx(mu)
    assert RT.as_person(mu + 1.5 * tol, "arm_split") == pytest.approx(mu + 0.75 * tol)


def test_the_actor_model_is_the_template_scaled_per_chain(walk):
    _, actor, _ = walk
    a = RT.actor_model(actor, {"leg": 0.9, "arm": 1.1, "spine": 1.0})
    assert _seg(a, "left_upper_leg", "left_lower_leg") == pytest.approx(0.9 * _seg(actor, "left_upper_leg", "left_lower_leg"))
    assert _seg(a, "left_forearm", "left_hand") == pytest.approx(1.1 * _seg(actor, "left_forearm", "left_hand"))
    assert RT.actor_model(actor, {"leg": 1.0, "arm": 1.0, "spine": 1.0}) is actor


# ---------------------------------------------------------------- the stage's parts

def test_reach_from_pose_leaves_an_unchanged_target_and_never_pops():
    L, soft = 1.0, 0.01
    d0 = np.array([0.5, 0.995, 1.0])
    np.testing.assert_allclose(RT.reach_from_pose(d0, d0, L, soft), d0)       # also inside the soft zone
    d1 = np.linspace(0.9, 1.2, 3001)
    de = RT.reach_from_pose(np.full_like(d1, 0.98), d1, L, soft)
    assert np.all(de <= L) and np.all(np.diff(de) >= 0)
    slope = np.diff(de) / np.diff(d1)
    assert np.max(np.abs(np.diff(slope))) < 0.01                               # no kink: C1


def test_root_drop_brings_a_planted_foot_within_reach():
    base = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    target = np.array([[0.3, 0.0, 0.0], [0.0, 0.2, 0.0]])
    d = RT.root_drop(base, target, np.ones(2), 0.9, 0.004)
    assert d[1] == 0.0                                                          # reachable
    assert np.linalg.norm(target[0] - (base[0] - [0, d[0], 0])) == pytest.approx(0.9 - 0.002)
    assert RT.root_drop(base, target, np.zeros(2), 0.9, 0.004)[0] == 0.0       # not planted


def test_reach_targets_keep_touching_hands_together_and_free_ones_posed():
    F = 2
    a = {"left_hand": np.array([[0.02, 1.2, 0.3], [0.6, 1.4, 0.0]]),
         "right_hand": np.array([[-0.02, 1.2, 0.3], [-0.6, 1.4, 0.0]]),
         "head": np.tile([0.0, 1.6, 0.0], (F, 1)), "chest": np.tile([0.0, 1.3, 0.0], (F, 1)),
         "hips": np.tile([0.0, 0.95, 0.0], (F, 1))}
    c = {k: v.copy() for k, v in a.items()}
    c["left_hand"][:, 0] -= 0.1                                                 # long arms: the hands cross
    c["right_hand"][:, 0] += 0.1
    k = {"head": 1.0, "chest": 1.0, "hips": 1.0, "hand": 1.0}
    t = RT.reach_targets(a, c, k, 1.0)
    np.testing.assert_allclose(t["left"][0] - t["right"][0], a["left_hand"][0] - a["right_hand"][0], atol=1e-9)
    np.testing.assert_allclose(t["left"][1], c["left_hand"][1])                 # far from everything: the pose


def test_shoulder_bounds_of_straight_arms_are_the_shoulder():
    """A straight arm reaches its wrist from the shoulder: its frames bound
    the shoulders' width at the true one, bent arms above it; out to the
    side (the hold's direction) and over the shoulder it says nothing."""
    rng = np.random.default_rng(7)
    s_true, L = 0.10, 0.47
    w_T = np.array([s_true + L, 0.0, 0.0])                       # the hold: the arm straight out
    # straight arms hanging down and swinging forward / back, then bent ones
    a = rng.uniform(-0.5, 0.5, 200)
    straight = np.stack([np.full_like(a, s_true), -L * np.cos(a), L * np.sin(a)], -1)
    bent = straight * np.array([1.0, 0.8, 0.8]) + np.array([0.0, 0.0, 0.05])
    side = np.array([[s_true + 0.99 * L, -0.05, 0.0]])             # near the hold's reach
    up = np.array([[s_true, 0.4, 0.1]])                          # the girdle moves there
    # the model's shoulder is 4 cm too wide
    b = RT.shoulder_bounds(np.concatenate([straight, bent, side, up]), w_T, np.array([s_true + 0.04, 0.0, 0.0]))
    np.testing.assert_allclose(b[:200], s_true, atol=1e-9)
    bent_b = b[200:400]
    assert np.all(bent_b[np.isfinite(bent_b)] > s_true + 0.01) and np.isfinite(bent_b).mean() > 0.8
    assert np.all(np.isnan(b[400:]))


def test_the_take_narrows_shoulders_wider_than_the_actors(walk):
    """The fixture walk (its arms hang straight) onto the actor's rig with
    shoulders 1.3x: the actor model's shoulders come back to the actor's
    (10.3 cm from the midline) within 1 cm, the arms lengthen by as much,
    the wrists stay; the pose is nearer the truth's than with the
    character's shoulders. A body of one ratio (1.2x tall) is the
    character's: nothing measured."""
    truth, actor, streams = walk
    ch = scaled_character(actor, shoulders=1.3, legs=0.9)
    res = _solve(streams, ch)
    m = res.report["actor_model"]
    assert m["shoulder_model_cm"] == pytest.approx(13.4, abs=0.1)
    assert m["shoulder_cm"] == pytest.approx(actor.shoulder_width_m / 2 * 100, abs=1.0)
    keep = RT.measure_shoulders
    try:
        RT.measure_shoulders = lambda actor, *a, **k: (actor, {})
        wide = _solve(streams, ch)
    finally:
        RT.measure_shoulders = keep
    e, e_wide = (evaluate_retarget(r.motion, truth, ch.roles) for r in (res, wide))
    arms = ("left_upper_arm", "right_upper_arm", "left_forearm", "right_forearm")
    assert (sum(e["mpsae_per_segment_deg"][k] for k in arms)
            < sum(e_wide["mpsae_per_segment_deg"][k] for k in arms) - 4 * 1.0)
    assert _solve(streams, scaled_character(actor, 1.2)).report.get("actor_model") == {}


def test_shoulders_are_a_persons_where_the_take_cannot_tell(punch):
    """The punch fixture's guard never straightens the arms: nothing is
    measured, and a character's shoulders wider than a person's (the
    default's, 0.29 of its torso) become a person's (0.255), the arms
    longer by as much."""
    _, _, streams = punch
    m = _solve(streams, default_character()).report["actor_model"]
    assert "shoulder_person_cm" in m
    assert m["shoulder_cm"] == pytest.approx(m["shoulder_person_cm"])
    assert m["shoulder_cm"] < m["shoulder_model_cm"] - 1.0


def test_a_bound_wider_than_a_persons_shoulders_says_a_persons(walk, monkeypatch):
    """Bounds from arms that straighten in too few frames (a dash's pumping
    arms) may come out between a person's shoulders (0.255 of the torso)
    and the character's wider ones: they say no more than that the actor
    is a person, so the shoulders are a person's, not the bound."""
    _, _, streams = walk
    ch = default_character()
    free = _solve(streams, ch).report["actor_model"]
    model = free["shoulder_model_cm"] / 100
    # every frame bounds the shoulders 1 cm inside the default's: within SHOULDER_CONFIRM_M, wider than a person's
    monkeypatch.setattr(RT, "shoulder_bounds", lambda w, w_T, s_m: np.full(len(w), model - 0.01))
    monkeypatch.setattr(RT, "DISTORTION_CM_PER_M2", 0.0)
    m = _solve(streams, ch).report["actor_model"]
    assert m["shoulder_bound_cm"] == pytest.approx(free["shoulder_model_cm"] - 1.0, abs=0.01)
    assert m["shoulder_person_cm"] < m["shoulder_bound_cm"] - 0.5
    assert m["shoulder_cm"] == pytest.approx(m["shoulder_person_cm"])


def test_the_hold_raises_shoulders_lower_than_the_actors(walk, monkeypatch):
    """Onto the actor's rig with the shoulders 3 cm lower on the trunk (and
    legs 0.8x, so it is not the actor's body): the hold's hands read the
    actor's shoulders back to within 1 cm, the actor model carries the lift,
    and the arms' angles are nearer the truth's than with the character's
    shoulders (the lift held at 0). On the actor's own rig nothing is lifted."""
    from mocap7.solve import calibrate as C
    truth, actor, streams = walk
    ch = RT.actor_model(scaled_character(actor, legs=0.8), {}, lift_m=-0.03)
    assert _seg(ch, "chest", "left_upper_arm") != pytest.approx(_seg(actor, "chest", "left_upper_arm"))
    res = _solve(streams, ch)
    lift = res.report["calibration"]["actor"]["shoulder_lift_m"]
    assert lift == pytest.approx(0.03, abs=0.01)
    arms = ("left_upper_arm", "right_upper_arm", "left_forearm", "right_forearm")
    monkeypatch.setattr(C, "SHOULDER_LIFT_SIGMA", 1e-6)
    low = _solve(streams, ch)
    assert low.report["calibration"]["actor"]["shoulder_lift_m"] == 0.0
    e, e_low = (evaluate_retarget(r.motion, truth, ch.roles) for r in (res, low))
    assert (sum(e["mpsae_per_segment_deg"][k] for k in arms)
            < sum(e_low["mpsae_per_segment_deg"][k] for k in arms) - 4 * 1.5)
    monkeypatch.undo()
    own = _solve(streams, actor).report["calibration"]["actor"]
    assert own["shoulder_lift_m"] == 0.0


def _stub_take(truth, actor, far_m, near_m, hold=(0, 60)):
    """The sensors on the joints themselves (no mount offsets), from the truth's motion; the
    hold far_m from the transmitter, the rest near_m: (cal, wpos, wquat, pos_tx)."""
    from mocap7.solve.calibrate import Calibration
    G, P = fk_motion(truth)
    P = P * truth.skeleton.units_m
    sites = ("hip", "chest", "head", "left_hand", "right_hand", "left_foot", "right_foot")
    roles = ("hips", "chest", "head", "left_hand", "right_hand", "left_foot", "right_foot")
    js = [actor.roles[x] for x in roles]
    S = len(sites)
    cal = Calibration(window=hold, R_wt=Q.IDENTITY.copy(), t_wt=np.zeros(3), mount_rot=np.tile(Q.IDENTITY, (S, 1)),
                      mount_off=np.zeros((S, 3)), sites=sites, bones=js, ratios={"leg": 1.0, "arm": 1.0, "spine": 1.0})
    pos_tx = np.zeros((truth.frames, S, 3))
    pos_tx[..., 0] = near_m
    pos_tx[hold[0]:hold[1], :, 0] = far_m
    return cal, P[:, js], G[:, js], pos_tx


def _limb(ch, side, limb):
    a, b, c = (f"{side}_{k}" for k in RT.LIMB_JOINTS[limb])
    return _seg(ch, a, b) + _seg(ch, b, c)


def test_a_hold_far_out_that_read_the_legs_long_and_the_arms_short(walk):
    """The hold 3 m from the transmitter bent the chain ratios: the actor
    model's legs 6 % long, its arms 6 % short. The take's frames near the
    transmitter read them: the legs, which straighten in a walk, come back
    to within LEG_STRAIGHT of the actor's (never shorter than they reach);
    the arms, which reach no further than straight, to their reach (less
    the straps' give). With the hold near the transmitter, or with too few
    near frames after it, nothing changes."""
    truth, actor, _ = walk
    model = scaled_character(actor, legs=1.06, arms=0.94)
    cal, wpos, wquat, pos_tx = _stub_take(truth, actor, 3.0, 1.0)
    out, rep = RT.measure_limbs(model, cal, wpos, wquat, pos_tx, truth.fps)
    assert rep["limbs_hold_range_m"] == pytest.approx(3.0)
    for side in RT.SIDES:
        leg, arm = _limb(out, side, "leg"), _limb(out, side, "arm")
        assert _limb(actor, side, "leg") - 0.005 < leg < _limb(actor, side, "leg") / RT.LEG_STRAIGHT + 0.005
        assert leg < _limb(model, side, "leg") - 0.02
        assert _limb(model, side, "arm") + 0.01 < arm < _limb(actor, side, "arm") + 0.005
        assert rep[f"{side}_leg_cm"] == pytest.approx(leg * 100, abs=0.01)
    # the hold near the transmitter: its ratios stand
    cal_n, wpos_n, wquat_n, pos_n = _stub_take(truth, actor, 1.2, 1.0)
    assert RT.measure_limbs(model, cal_n, wpos_n, wquat_n, pos_n, truth.fps) == (model, {})
    # the take never comes near the transmitter after the hold: nothing to read
    far = pos_tx.copy()
    far[..., 0] = 3.0
    out_f, rep_f = RT.measure_limbs(model, cal, wpos, wquat, far, truth.fps)
    assert out_f is model and rep_f == {}


def test_limb_bounds_legs_from_above_arms_from_below():
    """A leg straightens to LEG_STRAIGHT somewhere (its length at most the
    largest distance over that); an arm reaches no further than straight
    (at least the REACH_QUANTILE less the straps' give)."""
    d = np.linspace(0.70, 0.80, 1001)
    lo, hi = RT.limb_bounds(d, leg=True)
    assert lo == -np.inf and hi == pytest.approx(0.80 / RT.LEG_STRAIGHT)
    lo, hi = RT.limb_bounds(d, leg=False)
    assert hi == np.inf and lo == pytest.approx(np.quantile(d, RT.REACH_QUANTILE) - RT.REACH_SLACK_M)


def test_planted_feet_through_the_floor_raise_the_body_not_bend_the_knees(monkeypatch):
    """The actor model standing, then its last third 6 mm into the floor
    (the IK lets a planted sensor's noise touch 5 mm into it), onto the
    same body 1.2x tall: the legs' solve would lift each ankle with a
    straight knee, bending it by degrees (a straight leg bends by the square
    root of what it lifts); the body rises instead, covering the sinking,
    so the joints keep their rotations but for the 0.1 s where it starts,
    and the feet never go through the floor."""
    from mocap7.skeleton import fk as FK
    actor = default_character()
    ch = scaled_character(actor, 1.2)
    F = 120
    m = actor.tpose_motion(F)
    rot, trans = m.rotations.copy(), m.translations.copy()
    trans[80:, 0, 1] -= 0.006 / actor.skeleton.units_m
    planted = {s: np.ones(F, dtype=bool) for s in RT.SIDES}
    # (no soft reach: the T-pose's legs are straight, and the soft reach would bend them)
    opts = SolveOptions(leg_soft_reach_m=0.0)

    def turned_deg(r2):
        return np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(r2 * rot, axis=-1)), 0, 1))).max(axis=1)

    r2, t2, rep = RT.retarget(actor, ch, rot.copy(), trans.copy(), planted, 100.0, opts)
    assert rep["planted_floor_rise_cm_mean"] > 0.72 / 3
    bent = turned_deg(r2)
    assert np.all(bent[:80] < 1e-6) and np.all(bent[90:] < 1e-6) and bent[80:90].max() < 2.0
    g, p = FK(ch.skeleton, r2, t2)
    grot_T, gpos_T = RT.tpose_m(ch)
    for s in RT.SIDES:
        j = ch.roles[f"{s}_foot"]
        pts = RT.foot_points(ch, s, gpos_T, grot_T, soles=True)
        D = Q.mul(g[:, j], Q.conj(grot_T[j]))
        low = p[:, j, 1] * ch.skeleton.units_m + np.min([Q.rotate(D, q)[:, 1] for q in pts], axis=0)
        assert low.min() > -1e-4
    monkeypatch.setattr(RT, "planted_floor_rise", lambda *a, **k: None)
    r3, _, _ = RT.retarget(actor, ch, rot.copy(), trans.copy(), planted, 100.0, opts)
    assert np.all(turned_deg(r3)[80:] > 2.0)


def test_a_long_stand_follows_the_actors_own_shift():
    """A 3 s stand whose body and feet shift 2 cm sideways with the weight
    (the foot lock's 1 s mean follows such a shift on the actor), onto the
    same body 1.2x tall: the character's standing feet shift 2.4 cm with it
    and its legs keep their angles; pinned to the whole stand's mean, each
    straight leg would bend to hold the foot back."""
    actor = default_character()
    ch = scaled_character(actor, 1.2)
    F, rate = 300, 100.0
    m = actor.tpose_motion(F)
    rot, trans = m.rotations.copy(), m.translations.copy()
    trans[:, 0, 0] += np.linspace(0.0, 0.02, F) / actor.skeleton.units_m
    planted = {s: np.ones(F, dtype=bool) for s in RT.SIDES}
    r2, t2, _ = RT.retarget(actor, ch, rot.copy(), trans.copy(), planted, rate, SolveOptions(leg_soft_reach_m=0.0))
    turned = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(r2 * rot, axis=-1)), 0, 1))).max(axis=1)
    assert turned[60:240].max() < 0.05
    _, P = RT._fk_joints(ch.skeleton, r2, t2, [ch.roles["left_foot"]], ch.skeleton.units_m)[ch.roles["left_foot"]]
    np.testing.assert_allclose(P[240, 0] - P[60, 0], 1.2 * 0.02 * 180 / (F - 1), rtol=0.02)


def test_contacts_hold_on_while_the_ankle_stays_where_it_stood():
    """The foot lock's contact (frames 10-19) starts after the foot landed
    and ends before it lifts: its pins hold on at both ends while the
    actor's ankle stays within 1 cm of where it stood (frames 6-23), at
    most n frames, and never across a frame that moved away and came back;
    a run of two frames is no contact."""
    F = 40
    p = np.zeros((F, 3))
    p[:3, 2] = [-0.30, -0.20, -0.10]                          # landing
    p[3:6, 2] = -0.02
    p[6:10, 2] = -0.004                                     # still, before the lock saw it
    p[20:24, 2] = 0.006                                     # still, after it
    p[24:, 2] = 0.05 + 0.05 * np.arange(F - 24)             # lifted away
    p[27, 2] = 0.0                                          # (back at the spot once: not a contact)
    planted = np.zeros(F, dtype=bool)
    planted[10:20] = True
    planted[30:32] = True
    out = RT.hold_on(planted, p, 0.01, 8)
    assert np.flatnonzero(out).tolist() == list(range(6, 24)) + [30, 31]
    assert np.flatnonzero(RT.hold_on(planted, p, 0.01, 2)).tolist() == list(range(8, 22)) + [30, 31]
    np.testing.assert_array_equal(RT.hold_on(planted, p, 0.01, 0), planted)


def test_feet_sunk_below_the_holds_floor_raise_the_body_never_lower_it():
    """The actor's own rig: a standing take whose body reads 1 cm lower
    after the hold (the field's distortion at another place of the room)
    rises back onto the hold's floor, no joint turned; one that reads 1 cm
    higher stays where it is (feet may rise, a heel may lift)."""
    ch = default_character()
    F, rate = 300, 100.0
    m = ch.tpose_motion(F)
    mover = RT._mover(ch.skeleton, ch.roles["hips"])
    planted = {s: np.ones(F, dtype=bool) for s in RT.SIDES}
    opts = SolveOptions()
    for dy, rise in ((-0.01, 0.01), (0.01, 0.0)):
        rot, trans = m.rotations.copy(), m.translations.copy()
        trans[100:, mover, 1] += dy / ch.skeleton.units_m
        before, sunk = rot.copy(), trans[:, mover, 1].copy()
        _, out, rep = RT.retarget(ch, ch, rot, trans, planted, rate, opts, hold=(0, 50))
        np.testing.assert_array_equal(rot, before)
        y = (out[:, mover, 1] - m.translations[:, mover, 1]) * ch.skeleton.units_m
        np.testing.assert_allclose(y[:40], 0.0, atol=1e-4)          # (the rise eases in over 0.25 s)
        np.testing.assert_allclose(y[200:], dy + rise, atol=1e-4)
        lift = out[:, mover, 1] - sunk
        assert np.all(lift >= -1e-12) and np.all(np.diff(lift) >= -1e-12)     # up only, a smooth step
        assert (rep["hold_floor_rise_cm_mean"] > 0.5) if dy < 0 else not np.any(lift)
    # without a hold (live), nothing moves
    rot, trans = m.rotations.copy(), m.translations.copy()
    trans[100:, mover, 1] -= 0.01 / ch.skeleton.units_m
    keep = trans.copy()
    RT.retarget(ch, ch, rot, trans, planted, rate, opts)
    np.testing.assert_array_equal(trans, keep)


def test_the_root_follows_planted_feet_across_and_up_never_down():
    """Where a foot is planted the root moves by its ankle's offset from its
    pin (both feet: their mean by weight), between contacts along a line;
    up where the pins stand higher than the pose's ankles (a straight leg
    does not bend to lift a planted foot), never down."""
    F = 400
    w = {"left": np.zeros(F), "right": np.zeros(F)}
    w["left"][20:120] = 1.0
    w["right"][180:340] = 1.0
    w["left"][260:340] = 1.0
    off = {"left": np.zeros((F, 3)), "right": np.zeros((F, 3))}
    off["left"][:, 0] = 0.02 * w["left"]
    off["left"][:, 1] = 0.05 * w["left"]
    off["right"][:, 0] = -0.02 * w["right"]
    off["right"][:, 1] = -0.03 * w["right"]                                    # a pin lower: the leg reaches down
    out = RT.root_follow(off, w, 100.0)
    assert out[70, 1] == pytest.approx(0.05, abs=1e-4) and out[220, 1] == pytest.approx(0.0, abs=1e-6)
    assert np.all(out[:, 1] >= 0.0) and out[300, 1] == pytest.approx(0.025 - 0.015, abs=1e-3)
    assert out[70, 0] == pytest.approx(0.02, abs=1e-4)
    assert out[220, 0] == pytest.approx(-0.02, abs=1e-4)
    assert out[300, 0] == pytest.approx(0.0, abs=1e-4)                         # both planted: their mean
    assert out[130, 0] > out[150, 0] > out[170, 0]                             # a line between contacts
    assert RT.root_follow(off, {s: np.zeros(F) for s in w}, 100.0) is None


def test_both_feet_planted_the_root_spares_the_straight_leg():
    """A lunge: the back leg nearly straight, the front one bent, their pins
    off the pose's ankles by different amounts. The root's move is the one
    that turns the legs' bones least: along the straight leg it takes that
    leg's offset (its knee would bend by degrees for millimetres), across it
    the two share; with one foot planted it takes that foot's whole offset.
    The rank-one solve is the 3 x 3 least squares'."""
    F = 3
    upper, lower = 0.45, 0.42
    back = np.tile([0.0, -0.86, -0.15], (F, 1))                     # hip -> ankle, 2 deg short of straight
    front = np.tile([0.0, -0.62, 0.35], (F, 1))                     # bent
    legs = {"left": RT.leg_stiffness(back, upper, lower), "right": RT.leg_stiffness(front, upper, lower)}
    u_b = legs["left"][0][0]
    o_b = np.tile(0.02 * u_b, (F, 1))                               # the back pin 2 cm further along its leg
    o_f = np.tile([0.0, 0.0, -0.02], (F, 1))
    w = {"left": np.ones(F), "right": np.ones(F)}
    w["right"][2] = 0.0
    off = {"left": o_b * w["left"][:, None], "right": o_f * w["right"][:, None]}
    x = RT._least_turn(off, w, legs, ["left", "right"])
    # against the direct solve of sum w M (o - x) = 0
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for s in ("left", "right"):
        u, cx, ca = (v[0] for v in legs[s])
        M = cx * np.eye(3) + (ca - cx) * np.outer(u, u)
        A += w[s][0] * M
        b += M @ off[s][0]
    np.testing.assert_allclose(x[0], np.linalg.solve(A, b), atol=1e-9)
    assert abs(float(x[0] @ u_b) - 0.02) < 0.002                     # the straight leg keeps its length
    mean = 0.5 * (o_b[0] + o_f[0])                                   # the feet's mean would bend it
    assert abs(float(mean @ u_b) - 0.02) > 0.005
    np.testing.assert_allclose(x[2], o_b[2], atol=1e-9)               # one foot planted: all of its offset
    assert legs["left"][2][0] > 50 * legs["right"][2][0]             # a straight knee is stiff along the leg


def test_wide_hips_roll_less_and_the_legs_keep_their_turns(walk):
    """A pelvis rolled 10 deg on hips 3x wider than the actor's (scaled): the
    hip joints stand as far above each other as the actor's would, every
    joint below the hips keeps its global rotation."""
    from mocap7.skeleton import fk
    _, actor, _ = walk
    ch = scaled_character(actor, hips_width=3.0)
    sk, r = ch.skeleton, ch.roles
    F = 3
    rot = np.broadcast_to(ch.tpose, (F,) + ch.tpose.shape).copy()
    roll = Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.radians([0.0, 5.0, 10.0]))   # about forward
    h, p = r["hips"], sk.parents[r["hips"]]
    g_p = ch.tpose_fk()[0][p] if p >= 0 else Q.IDENTITY
    rot[:, h] = Q.mul(Q.mul(Q.inv_mul(g_p, roll), g_p), rot[:, h])              # the roll, in the world
    G0, P0 = fk(sk, rot, np.broadcast_to(sk.offsets, (F, sk.n, 3)))
    glob = {j: G0[:, j] for j in range(sk.n)}
    RT._level_pelvis(sk, rot, glob, h, RT.tpose_m(ch)[0], RT._hip_line(ch), 1 / 3)
    G1, P1 = fk(sk, rot, np.broadcast_to(sk.offsets, (F, sk.n, 3)))
    rise = lambda P: P[:, r["left_upper_leg"], 1] - P[:, r["right_upper_leg"], 1]   # noqa: E731
    assert rise(P0)[2] > 3.0                                                    # (cm)
    np.testing.assert_allclose(rise(P1), rise(P0) / 3, atol=1e-9)
    for j in range(sk.n):
        if j != h and h in sk.chain(j):
            assert np.max(Q.angle_between(G0[:, j], G1[:, j])) < 1e-6


# ---------------------------------------------------------------- the metrics

def test_evaluate_retarget_compares_at_the_truths_scale(walk):
    truth, actor, _ = walk
    same = evaluate_retarget(truth, truth, actor.roles, actor.roles)
    assert same["scale"] == 1.0 and same["mpsae_deg"] < 1e-6
    assert same["feet_below_floor_cm"] == pytest.approx(same["feet_below_floor_truth_cm"])
    big = scaled_character(actor, 1.2)
    e = evaluate_retarget(motion_on(big, actor, truth), truth, big.roles, actor.roles)
    assert e["scale"] == pytest.approx(1 / 1.2) and e["mpsae_deg"] < 1e-4
    assert e["foot_skate_cm_s"] == pytest.approx(e["foot_skate_truth_cm_s"], rel=1e-6)
    assert e["jitter_ratio"] == pytest.approx(1.0, rel=1e-6)


def test_feet_below_floor_is_the_mean_depth_under_the_hold():
    p = np.zeros((10, 2, 3))
    p[:, :, 1] = 0.1
    p[6:, 0, 1] = 0.09                      # one ankle 1 cm low in 4 of the 7 frames compared
    assert feet_below_floor_cm(p, 3, 3) == pytest.approx(4 / 7)


def test_evaluate_retarget_refuses_what_it_cannot_compare(walk):
    truth, actor, _ = walk
    with pytest.raises(DataError, match="nothing to compare after 100 s"):
        evaluate_retarget(truth, truth, actor.roles, actor.roles, from_s=100)
    slow = Motion(truth.skeleton, truth.rotations, truth.translations, truth.frame_time * 2)
    with pytest.raises(DataError, match="resample the solve"):
        evaluate_retarget(slow, truth, actor.roles, actor.roles)


# ---------------------------------------------------------------- whole solves

def _solve(streams, ch, mode="pose"):
    return solve_streams(streams, ch, SolveOptions(retarget=mode, workers=1))


def test_the_actors_own_rig_is_not_retargeted(walk, monkeypatch):
    """Same rig: the stage turns no joint (the rotations are the IK's, as
    before the retarget existed); it only raises the body by millimetres
    where planted feet sink below the hold's floor, and the feet stand
    nearer their hold's height, never lower."""
    truth, actor, streams = walk
    res = _solve(streams, actor)
    assert set(res.report["retarget"]) == {"mode", "root_scale", "hold_floor_rise_cm_mean", "hold_floor_rise_cm_max"}
    assert res.report["retarget"]["root_scale"] == 1.0
    assert 0.0 < res.report["retarget"]["hold_floor_rise_cm_mean"] < 1.0
    assert res.report["calibration"]["ratios"] == {"leg": 1.0, "arm": 1.0, "spine": 1.0}
    monkeypatch.setattr(RT, "hold_floor", lambda *a, **k: None)
    ik = _solve(streams, actor)
    np.testing.assert_array_equal(res.motion.rotations, ik.motion.rotations)
    mover = RT._mover(actor.skeleton, actor.roles["hips"])
    d = (res.motion.translations - ik.motion.translations) * actor.skeleton.units_m
    assert np.all(d[:, mover, 1] >= 0.0) and d[:, mover, 1].max() < 0.02
    np.testing.assert_array_equal(np.delete(d, mover, axis=1), 0.0)
    below = [evaluate_retarget(r.motion, truth, actor.roles)["feet_below_floor_cm"] for r in (res, ik)]
    assert below[0] < below[1]


@pytest.mark.parametrize("parts", [{"thigh": 1.4, "shank": 0.8}, {"legs": 1.2, "spine": 0.9}, {"scale": 1.2}],
                         ids=["long-thighs-short-shanks", "long-legs-short-spine", "tall"])
def test_pose_carries_over_onto_other_proportions(walk, parts):
    """The fixture walk onto variants of the actor's rig: its pose within a
    degree and a half of the actor's own rig, feet on the floor and planted."""
    truth, actor, streams = walk
    own = evaluate_retarget(_solve(streams, actor).motion, truth, actor.roles)
    ch = scaled_character(actor, **parts)
    res = _solve(streams, ch)
    e = evaluate_retarget(res.motion, truth, ch.roles)
    assert e["mpsae_deg"] < own["mpsae_deg"] + 1.5, (e["mpsae_deg"], own["mpsae_deg"])
    assert e["feet_below_floor_cm"] < 0.2
    assert e["foot_skate_cm_s"] < 1.5          # (the truth's own on this walk: 1.7 cm/s)
    assert e["jitter_ratio"] < 1.5
    assert res.report["retarget"]["root_scale"] == pytest.approx(ch.hip_height_m / actor.hip_height_m, rel=0.03)


def test_reach_keeps_a_guard_at_the_face_on_long_arms(punch):
    """Hands at the face (the punch fixture's guard) on the actor's rig with
    arms 1.3x long: pose carries the angles (hands off), reach keeps the
    contact (the hand-to-head and hand-to-hand distances near the truth's)."""
    truth, actor, streams = punch
    ch = scaled_character(actor, arms=1.3)
    pose = evaluate_retarget(_solve(streams, ch, "pose").motion, truth, ch.roles)
    reach = evaluate_retarget(_solve(streams, ch, "reach").motion, truth, ch.roles)
    assert sum(reach["hand_contact_frames"].values()) > 100
    assert reach["hand_contact_cm"] < 0.7 * pose["hand_contact_cm"], (reach["hand_contact_cm"], pose["hand_contact_cm"])
    assert reach["mpsae_deg"] < pose["mpsae_deg"] + 1.0


def test_bad_retarget_option():
    with pytest.raises(UsageError, match="retarget 'sideways': expected one of pose, reach"):
        solve_streams(m7log.read_streams(str(FIX / "walk_normal.m7")), default_character(),
                      SolveOptions(retarget="sideways"))


def test_cli_retarget_and_config(tmp_path):
    ch = tmp_path / "long.json"
    ch.write_text(json.dumps(character_to_dict(scaled_character(default_character(), arms=1.2))))
    cfg = tmp_path / "mocap7.toml"
    cfg.write_text('retarget = "reach"\n')
    cli = [sys.executable, "-m", "mocap7.cli.main"]
    p = subprocess.run(cli + ["--config", str(cfg), "solve", str(FIX / "punch_normal.m7"), "--character", str(ch),
                              "-o", str(tmp_path / "o.bvh"), "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["report"]["retarget"]["mode"] == "reach"
    p = subprocess.run(cli + ["--config", str(cfg), "solve", str(FIX / "punch_normal.m7"), "--character", str(ch),
                              "-o", str(tmp_path / "o.bvh"), "--retarget", "pose", "--json"],
                       capture_output=True, text=True, timeout=120)
    assert json.loads(p.stdout)["report"]["retarget"]["mode"] == "pose"
    p = subprocess.run(cli + ["solve", str(FIX / "punch_normal.m7"), "-o", str(tmp_path / "o.bvh"),
                              "--retarget", "sideways"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Invalid value for '--retarget'" in p.stderr and "Traceback" not in p.stderr
    cfg.write_text('retarget = "sideways"\n')
    p = subprocess.run(cli + ["--config", str(cfg), "solve", str(FIX / "punch_normal.m7"), "-o", str(tmp_path / "o.bvh")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "retarget: expected one of pose, reach" in p.stderr and "Traceback" not in p.stderr


# ---------------------------------------------------------------- the shared captures and the robot

@pytest.mark.shared
def test_robot_is_fitted_as_a_person_and_keeps_the_pose(shared, tmp_path):
    """RobotExpressive (forearms 2.2x its upper arms, hips 1.3 m wide, ankles
    at its soles): the actor is fitted as a person of its hierarchy (the fit
    trusted, proportions measured), the walk's pose carries over with its
    feet on the floor, and the motion is written onto the glTF."""
    from mocap7.character.gltf import load_gltf_character
    from mocap7.export import write_motion
    truth, _, streams = (bvh.load(str(FIX / "walk_normal.truth.bvh")), None,
                         m7log.read_streams(str(FIX / "walk_normal.m7")))
    robot = load_gltf_character(str(shared("data", "characters", "RobotExpressive.glb")))
    res = _solve(streams, robot)
    cal = res.report["calibration"]
    assert cal["actor"]["fit_rms_sigma"] < 3.0
    assert 0.4 < cal["ratios"]["leg"] < 0.65
    e = evaluate_retarget(res.motion, truth, robot.roles)
    assert e["mpsae_deg"] < 9.0 and e["feet_below_floor_cm"] < 0.2
    # its pelvis -> chest leans 10 deg in its own T-pose (the hips joint 13 cm ahead of the chest's line),
    # what a pose carried over relative to each rig's T-pose keeps of it (the bench's "T-pose offset")
    off = tpose_offsets_deg(robot, character_from_skeleton(truth.skeleton, motion=truth))
    assert off["pelvis_chest"] == pytest.approx(10.15, abs=0.1) and off["left_thigh"] < 0.1
    out = tmp_path / "robot.glb"
    write_motion(str(out), res.motion, robot)
    assert out.stat().st_size > 100_000


@pytest.mark.shared
def _capture(shared, name):
    """A shared capture imported as `mocap7 import` does: (streams, truth)."""
    import tempfile

    from mocap7.take import importer
    base = str(shared("data", "captures") / f"dataset-1_{name}")
    meta = json.load(open(base + ".json"))
    with tempfile.TemporaryDirectory() as d:
        t = str(pathlib.Path(d) / "t.m7")
        importer.import_fob(base + ".fob", t, rate_hz=meta["rate_hz"], birds=meta["birds"],
                            full_scale_in=meta["full_scale_in"], sites=meta["sites"])
        streams = m7log.read_streams(t)
    return streams, bvh.load(base + ".truth.bvh")


def test_a_capture_held_at_the_edge_of_the_range_keeps_its_legs(shared, monkeypatch):
    """The shared run was held 3.1 m from the transmitter: its hold reads
    the actor's legs 6 cm long onto a character of other proportions (legs
    1.2x, spine 0.9x). The run's frames near the transmitter bring them
    back to within 3 cm of the actor's 80.1, and the pose nearer the
    truth's (MPSAE 9.40 -> 7.59 deg, the actor's own rig 7.49)."""
    streams, truth = _capture(shared, "run_happy_001")
    actor = character_from_skeleton(truth.skeleton, name="truth", motion=truth)
    ch = scaled_character(actor, legs=1.2, spine=0.9)
    res = _solve(streams, ch)
    m = res.report["actor_model"]
    assert m["limbs_hold_range_m"] > 2.9
    for side in RT.SIDES:
        assert m[f"{side}_leg_model_cm"] > _limb(actor, side, "leg") * 100 + 5.0
        assert abs(m[f"{side}_leg_cm"] - _limb(actor, side, "leg") * 100) < 3.0
    monkeypatch.setattr(RT, "measure_limbs", lambda a, *x, **k: (a, {}))
    held = _solve(streams, ch)
    e, e_held = (evaluate_retarget(r.motion, truth, ch.roles)["mpsae_deg"] for r in (res, held))
    assert e < e_held - 1.0


def test_same_rig_accuracy_unchanged_on_a_capture(shared):
    """The actor's own rig on an independent capture: the same numbers as
    before the retarget (the stage does nothing on it)."""
    streams, truth = _capture(shared, "walk-left_giant_001")
    ch = character_from_skeleton(truth.skeleton, name="truth", motion=truth)
    e = evaluate(_solve(streams, ch).motion, truth)
    # bench/results/accuracy.md before the retarget: 1.24 cm, knees 1.45, MPSAE 2.85; since (the
    # strap sites' distances unscaled, the setups' site, facing and mount stages) 1.14 cm, knees
    # 1.47: the take no worse, its knees within 0.05 cm
    assert e["mpjpe_cm"] <= 1.25 and e["knee_cm"] <= 1.50
