"""Calibration pieces: the window, up from the feet, heading, strap sites, the actor's ratios."""
import numpy as np
import pytest

from mocap7 import quat as Q
from mocap7.character.model import default_character
from mocap7.errors import CalibrationError, UsageError
from mocap7.solve import calibrate as C
from mocap7.take.streams import SITES

RATE = 30.0
# sensor positions of a T-pose in a body frame (x left, y up, z forward), metres, hip at origin
TPOSE = np.array([[0, 0, -0.11], [0, 0.35, 0.1], [0, 0.65, -0.04], [0.8, 0.42, 0], [-0.8, 0.42, 0],
                  [0.1, -0.88, 0.05], [-0.1, -0.88, 0.05]])


def tx_from_world(tilt_deg=0.0, yaw_deg=0.0):
    """A transmitter frame (X fwd, Y right, Z down) tilted a little: returns q with p_tx = q * p_world."""
    # world->transmitter for a level one: tx X = world +Z, tx Y = world -X (right of a +Z facing actor), tx Z = -Y
    M = np.array([[0, 0, 1.0], [-1.0, 0, 0], [0, -1.0, 0]])
    q = Q.from_matrix(M)
    tilt = Q.from_axis_angle(np.array([1.0, 0, 0]), np.radians(tilt_deg))
    yaw = Q.from_axis_angle(np.array([0, 0, 1.0]), np.radians(yaw_deg))
    return Q.mul(Q.mul(yaw, tilt), q)


def walking_take(tilt_deg, steps=12, turn_deg=20.0):
    """Sensor streams (transmitter frame) of a 2 s T-pose hold, then steps on
    a curving path: each foot in turn lifts and moves 0.8 s, then stays
    planted flat; the heading turns by turn_deg at each step."""
    q_tw = tx_from_world(tilt_deg)
    hold, swing, plant = 60, 24, 12
    frames = hold + steps * (swing + plant)
    pos_w = np.zeros((frames, 7, 3))
    yaw = np.zeros((frames, 7))
    root = np.array([0.0, 1.0, 0.0])
    feet = {5: (TPOSE[5] + root, 0.0), 6: (TPOSE[6] + root, 0.0)}
    for k in range(7):
        pos_w[:, k] = TPOSE[k] + root
    heading = 0.0
    f = hold
    for n in range(steps):
        k = 5 + (n % 2)
        heading += np.radians(turn_deg)
        start, y0 = feet[k]
        fwd = np.array([np.sin(heading), 0.0, np.cos(heading)])
        end = start + 0.6 * fwd
        for i in range(swing):
            s_ = (i + 1) / swing
            p = start * (1 - s_) + end * s_ + np.array([0, 0.1 * np.sin(np.pi * s_), 0])
            pos_w[f + i, k] = p
            yaw[f + i, k] = y0 * (1 - s_) + heading * s_
        feet[k] = (end, heading)
        for kk in (5, 6):
            if kk != k:
                pos_w[f:f + swing + plant, kk] = feet[kk][0]
                yaw[f:f + swing + plant, kk] = feet[kk][1]
        pos_w[f + swing:f + swing + plant, k] = end
        yaw[f + swing:f + swing + plant, k] = heading
        f += swing + plant
    pos = Q.rotate(q_tw, pos_w - np.array([0.6, 1.0, -1.0]))
    qy = Q.from_axis_angle(np.array([0, 1.0, 0]), yaw)
    mount = Q.from_axis_angle(np.array([1.0, 0.3, 0.2]), 0.7)
    quat = Q.mul(np.broadcast_to(q_tw, qy.shape), Q.mul(qy, np.broadcast_to(mount, qy.shape)))
    return pos, quat, q_tw


def test_parse_window_and_bad_specs():
    assert C.parse_window("0-2", 30.0, 300) == (0, 60)
    assert C.parse_window("1.5-3", 100.0, 1000) == (150, 300)
    with pytest.raises(UsageError, match="START-END"):
        C.parse_window("later", 30.0, 300)
    with pytest.raises(UsageError, match="below END"):
        C.parse_window("3-1", 30.0, 300)
    with pytest.raises(CalibrationError, match="after the take ends"):
        C.parse_window("20-22", 30.0, 300)


def test_find_tpose_finds_the_hold_and_prefers_the_marker():
    pos, _, _ = walking_take(0.0)
    pos = pos + np.random.default_rng(0).normal(0, 0.003, pos.shape)     # tracker noise
    w = C.find_tpose(pos, list(SITES), RATE)
    assert w is not None and w[0] <= 2 and 50 <= w[1] <= 63
    # no hold at all (the hands brought down): None
    low = pos.copy()
    low[:, 3:5] = low[:, 0:1]
    assert C.find_tpose(low, list(SITES), RATE) is None


@pytest.mark.parametrize("tilt", [0.0, 2.0, -3.5])
def test_up_from_the_feet_beats_the_prior(tilt):
    pos, quat, q_tw = walking_take(tilt)
    notes = []
    up, src = C.estimate_up(pos, quat, list(SITES), (0, 60), RATE, notes)
    true_up = Q.rotate(q_tw, np.array([0, 1.0, 0]))
    err = np.degrees(np.arccos(np.clip(up @ true_up, -1, 1)))
    assert err < 0.5, notes
    assert src == "feet"


def test_world_frame_faces_plus_z_with_left_at_plus_x():
    pos, quat, q_tw = walking_take(1.0)
    up = Q.rotate(q_tw, np.array([0, 1.0, 0]))
    R = C.world_frame(np.median(pos[:60], axis=0), list(SITES), up)
    w = Q.rotate(R, pos[30])
    assert w[3, 0] - w[4, 0] > 1.5          # left hand at +X
    assert abs(w[3, 2] - w[4, 2]) < 1e-6    # hands on one line across
    assert w[2, 1] > w[0, 1] > w[5, 1]      # head above hip above feet


def test_hands_not_spread_is_a_clear_error():
    pos = np.zeros((7, 3))
    with pytest.raises(CalibrationError, match="T-pose"):
        C.world_frame(pos, list(SITES), np.array([0, 0, -1.0]))


def test_blend_with_site_trusts_near_measurements_and_the_site_far_away():
    axis = np.array([0, 1.0, 0])
    off = np.array([0.0, 0.07, -0.15])          # along 7 cm, 15 cm away (the hip site: 4 / 11)
    near = C.blend_with_site(off, axis, "hip", 1.0, 0.5)
    far = C.blend_with_site(off, axis, "hip", 1.0, 3.5)
    assert np.allclose(near, off, atol=0.003)
    assert abs(far @ axis - 0.04) < 0.006
    assert abs(np.linalg.norm(far - (far @ axis) * axis) - 0.11) < 0.01
    # the angle around the axis is kept
    assert far[0] == pytest.approx(0.0) and far[2] < 0


def _default_chains():
    """The embedded default, its T-pose (metres), chains and chain matrix."""
    ch = default_character()
    _, p = ch.tpose_fk()
    p = p * ch.skeleton.units_m
    chain = C.chain_of_joints(ch.skeleton, ch.roles)
    return ch, ch.roles, p, chain, C.chain_matrix(p, ch.skeleton.parents, chain)


def test_place_actor_recovers_a_smaller_actor():
    ch, roles, p, chain, A = _default_chains()
    r_true = np.array([0.9, 0.85, 0.95])
    P = np.einsum("k,kjd->jd", r_true, A)
    sites = list(SITES)
    bones = [roles[C.SITE_BONE[s]] for s in sites]
    axes = []
    for s in sites:
        if s in ("hip", "chest", "head"):
            axes.append(np.array([0, 1.0, 0]))
        elif s.endswith("hand"):
            side = s.split("_")[0]
            d = p[roles[f"{side}_hand"]] - p[roles[f"{side}_forearm"]]
            axes.append(d / np.linalg.norm(d))
        else:
            side = s.split("_")[0]
            d = p[roles[f"{side}_toes"]] - p[roles[f"{side}_foot"]]
            axes.append(d / np.linalg.norm(d))
    axes = np.array(axes)
    # sensors exactly on the strap sites of the smaller actor, turned around their axes
    rng = np.random.default_rng(3)
    scale = 0.9
    cal = []
    for k, s in enumerate(sites):
        a0, r0 = np.array(C.SITE_DISTANCE[s]) * scale
        perp = np.cross(axes[k], rng.normal(size=3))
        perp /= np.linalg.norm(perp)
        cal.append(P[bones[k]] + a0 * axes[k] + r0 * perp)
    c_true = np.array([0.3, 0.0, -0.2])
    cal = np.array(cal) + c_true
    c, r, _, rms, _ = C.place_actor(cal, bones, sites, axes, p, ch.skeleton.parents, chain, scale,
                                    c_true + 0.05, r0=0.9)
    assert np.allclose(r, r_true, atol=0.03)
    assert np.linalg.norm(c - c_true) < 0.02


def test_place_actor_measures_the_shoulders_height_from_the_hands():
    """An actor whose shoulders sit 2.5 cm higher on the trunk than the
    character's, arms held out level with the hand sensors on the backs of
    the hands (palms down): fitted with the lift free, the hands' distances
    off the arms' line say it (pulled a little towards the character's by
    SHOULDER_LIFT_SIGMA); the placement and the ratios stay."""
    ch, roles, p, chain, A = _default_chains()
    lift = C.arm_lift_joints(ch.skeleton, roles)
    assert lift[roles["left_hand"]] and lift[roles["right_upper_arm"]]
    assert not lift[roles["chest"]] and not lift[roles["left_shoulder"]] and not lift[roles["head"]]
    P = np.einsum("k,kjd->jd", np.array([0.95, 0.95, 0.95]), A)
    P[lift, 1] += 0.025
    sites = list(SITES)
    bones = [roles[C.SITE_BONE[s]] for s in sites]
    axes, cal = [], []
    for s, j in zip(sites, bones):
        side = s.split("_")[0]
        if s in ("hip", "chest", "head"):
            ax, away = np.array([0, 1.0, 0]), np.array([0, 0, -1.0 if s == "hip" else 1.0])
        elif s.endswith("hand"):
            ax, away = p[roles[f"{side}_hand"]] - p[roles[f"{side}_forearm"]], np.array([0, 1.0, 0])
        else:
            ax, away = p[roles[f"{side}_toes"]] - p[roles[f"{side}_foot"]], np.array([0, 1.0, 0])
        ax = ax / np.linalg.norm(ax)
        away = away - (away @ ax) * ax
        a0, r0 = C.SITE_DISTANCE[s]
        axes.append(ax)
        cal.append(P[j] + a0 * ax + r0 * away / np.linalg.norm(away))
    axes, cal = np.array(axes), np.array(cal)
    c, r, Pf, _, _, dy = C.place_actor(cal, bones, sites, axes, p, ch.skeleton.parents, chain, 1.0,
                                       np.zeros(3) + 0.03, r0=0.95, lift=lift)
    assert 0.8 * 0.025 < dy < 1.02 * 0.025
    assert np.allclose(r, 0.95, atol=0.02) and np.linalg.norm(c) < 0.02
    assert Pf[roles["left_hand"], 1] - Pf[roles["chest"], 1] == pytest.approx(
        P[roles["left_hand"], 1] - P[roles["chest"], 1], abs=0.006)
    # without the lift, the same hold leaves the hands 2.5 cm off their strap sites
    *_, rms_fixed = C.place_actor(cal, bones, sites, axes, p, ch.skeleton.parents, chain, 1.0,
                                  np.zeros(3) + 0.03, r0=0.95)[:4]
    *_, rms_lift = C.place_actor(cal, bones, sites, axes, p, ch.skeleton.parents, chain, 1.0,
                                 np.zeros(3) + 0.03, r0=0.95, lift=lift)[:4]
    assert rms_lift < 0.5 * rms_fixed


def test_a_calibration_pose_no_actor_fits_measures_no_proportions():
    """Sensors that sit where no T-posed actor would put them (a hold far from
    the transmitter in a distorted, noisy field) give an actor fit many sigma
    off: the character's own proportions are used and the solve warns,
    instead of retargeting the whole take by a ratio that is noise (a leg
    ratio of 0.84 made a harsh take 30 cm off)."""
    import dataclasses

    from conftest import FIXTURES

    from mocap7.solve import clean as CL
    from mocap7.solve.calibrate import calibrate
    from mocap7.solve.options import SolveOptions
    from mocap7.solve.pipeline import calibration_window as _calibration_window
    from mocap7.solve.pipeline import solve_streams
    from mocap7.take import m7log

    s = m7log.read_streams(str(FIXTURES / "walk_normal.m7"))
    cs, _, _ = CL.clean(s, smooth_hz=6.0)
    (a, b), _, _ = _calibration_window(cs, SolveOptions())
    good = calibrate(cs, default_character(), (a, b))
    assert good.actor["fit_rms_sigma"] < C.FIT_TRUST_SIGMA
    # every sensor displaced by its own 12 cm during the hold (and only there)
    rng = np.random.default_rng(5)
    off = rng.normal(size=(len(cs.sites), 3))
    off *= 0.12 / np.linalg.norm(off, axis=-1, keepdims=True)
    pos = cs.pos.copy()
    pos[a:b] += off
    bad = calibrate(dataclasses.replace(cs, pos=pos), default_character(), (a, b))
    assert bad.actor["fit_rms_sigma"] > C.FIT_TRUST_SIGMA
    assert bad.ratios == {"leg": 1.0, "arm": 1.0, "spine": 1.0}
    assert any("fits the actor poorly" in n for n in bad.notes)
    raw = dataclasses.replace(s, pos=s.pos.copy())
    raw.pos[a:b] += off
    r = solve_streams(raw, default_character(), SolveOptions(calibration=f"{a / s.rate_hz:g}-{b / s.rate_hz:g}"))
    assert any("calibration pose fits poorly" in w for w in r.report["warnings"])


def test_the_instep_sits_where_it_does_by_the_foot_whatever_the_foot_bones_lean():
    """The documented instep strap (PLACES's 0.027 m along, 0.075 m away from
    the foot bone of the rig it was set on, 39 deg below horizontal) is a
    place on the foot: on a flatter foot bone (the embedded default's, 18
    deg) its distances put the sensor at the same height over the ankle and
    as far ahead, not 2 cm higher and nearer."""
    def axis(deg):
        return np.array([0.0, -np.sin(np.radians(deg)), np.cos(np.radians(deg))])

    def at(deg):
        a = axis(deg)
        along, away = C.place_distance("foot", "instep", a)
        n = np.array([0.0, 1.0, 0.0]) - a[1] * a
        return along * a + away * n / np.linalg.norm(n)

    assert C.place_distance("foot", "instep", axis(39.6)) == pytest.approx(C.PLACES["foot"]["instep"], abs=0.001)
    for deg in (18.0, 39.6, 50.0):
        assert at(deg) == pytest.approx([0.0, 0.0406, 0.0686], abs=1e-4)
