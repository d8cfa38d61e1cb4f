"""The foot lock's brief contacts (issue 14: foot skate on runs): a run's
stance at 30 frames/s is too short and, smoothed, too fast to look still;
the lock finds it by the dip of the ankle's speed between two swings, and
leaves a shuffle or a shift of weight alone."""
from __future__ import annotations

import numpy as np
import pytest

from mocap7.solve import targets as TG


def _run(rate, stance_s=0.12, stride_s=0.7, n=6, noise=0.002, seed=3):
    """An ankle running: stance_s on the ground (still), then a swing of
    stride_s forward 1.6 m and up 0.25 m, n strides, with sensor noise and
    smoothed as the clean step does (a 6 Hz moving mean stand-in)."""
    t = np.arange(int(n * (stance_s + stride_s) * rate)) / rate
    ph = t % (stance_s + stride_s)
    k = np.floor(t / (stance_s + stride_s))
    swing = np.clip((ph - stance_s) / stride_s, 0.0, 1.0)
    x = 1.6 * (k + 0.5 - 0.5 * np.cos(np.pi * swing))
    y = 0.1 + 0.25 * np.sin(np.pi * swing)
    p = np.stack([np.zeros_like(t), y, x], -1)
    p += np.random.default_rng(seed).normal(scale=noise, size=p.shape)
    w = max(1, int(round(rate / 12)))
    ker = np.ones(w) / w
    sm = np.stack([np.convolve(np.pad(p[:, i], w, mode="edge"), ker, mode="same")[w:-w] for i in range(3)], -1)
    return sm, (ph < stance_s)


def test_a_runs_brief_stances_are_planted_and_held_across():
    rate = 30.0
    p, stance = _run(rate)
    brief: list = []
    pl = TG.planted_frames(p, rate, brief)
    base = pl & ~brief[0]
    # the plain rule misses most stances; with the brief ones nearly every stance holds a planted frame
    starts = np.flatnonzero(np.diff(np.concatenate([[0], stance.astype(int)])) == 1)
    caught = [pl[s:s + int(0.12 * rate) + 1].any() for s in starts]
    assert np.mean(caught) >= 0.8 and base[stance].mean() < 0.5
    out, _ = TG.foot_lock(p.copy(), rate)
    v = np.linalg.norm(np.diff(out[:, [0, 2]], axis=0), axis=-1) * rate
    raw = np.linalg.norm(np.diff(p[:, [0, 2]], axis=0), axis=-1) * rate
    on = (pl & stance)[:-1]
    assert v[on].mean() < 0.3 * raw[on].mean()
    # across only: where only a brief contact holds the foot, its height is the sensor's
    only = brief[0] & ~TG._near(base, int(round(0.1 * rate)))
    np.testing.assert_array_equal(out[only, 1], p[only, 1])


def test_a_shuffle_is_not_a_brief_contact():
    """Small slow steps (0.1 m at under 1 m/s) dip in speed too, but no swing
    around them: nothing added."""
    rate = 30.0
    t = np.arange(300) / rate
    x = 0.05 * (t - np.sin(2 * np.pi * t) / (2 * np.pi))          # 0.1 m/s mean, dips to 0 each second
    p = np.stack([np.zeros_like(t), np.full_like(t, 0.1), x], -1)
    p += np.random.default_rng(1).normal(scale=0.001, size=p.shape)
    brief: list = []
    TG.planted_frames(p, rate, brief)
    assert not brief[0].any()


def _pin_contacts_one_by_one(p_ankle, planted, rate_hz, drift_s):
    """pin_contacts as it was written first, a contact at a time (the reference)."""
    F = p_ankle.shape[0]
    edges = np.diff(np.concatenate([[0], planted.astype(int), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    out, wgt, anchor = p_ankle.copy(), np.zeros(F), np.zeros((F, 3))
    n = max(int(round(0.1 * rate_hz)), 1)
    k = max(int(round(drift_s * rate_hz)), 1) | 1 if drift_s is not None else F + 1
    for s0, s1 in zip(starts, ends):
        if s1 - s0 < 3:
            continue
        m = TG.contact_anchor(p_ankle[s0:s1], k)
        lo, hi = max(0, s0 - n), min(F, s1 + n)
        m = np.concatenate([np.repeat(m[:1], s0 - lo, axis=0), m, np.repeat(m[-1:], hi - s1, axis=0)])
        ramp = np.ones(hi - lo)
        if s0 > lo:
            ramp[:s0 - lo] = np.arange(1, s0 - lo + 1) / (s0 - lo + 1)
        if hi > s1:
            ramp[s1 - lo:] = np.arange(hi - s1, 0, -1) / (hi - s1 + 1)
        ramp = 0.5 - 0.5 * np.cos(np.pi * ramp)
        upd = ramp > wgt[lo:hi]
        anchor[lo:hi][upd] = m[upd]
        wgt[lo:hi] = np.maximum(wgt[lo:hi], ramp)
    on = np.flatnonzero(wgt)
    out[on] = out[on] * (1 - wgt[on, None]) + anchor[on] * wgt[on, None]
    return out, wgt


@pytest.mark.parametrize("seed", range(6))
def test_pin_contacts_at_once_is_the_contact_by_contact_pin(seed):
    """All contacts at once, as one at a time: contacts of 1-2 frames (not pinned), contacts
    closer than a blend (the blends meet), at the take's ends, longer than the drift window."""
    rng = np.random.default_rng(seed)
    rate = (30.0, 100.0, 120.0)[seed % 3]
    F = 3000
    runs = rng.choice([1, 2, 3, 4, 8, 15, 40, 400], size=400)
    planted = np.repeat(np.arange(len(runs)) % 2 == seed % 2, runs)[:F]
    p = np.cumsum(rng.normal(scale=0.01, size=(len(planted), 3)), axis=0) + 2.0
    for drift in (None, 0.5, TG.FOOT_DRIFT_S):
        got, w = TG.pin_contacts(p, planted, rate, drift_s=drift)
        ref, w_ref = _pin_contacts_one_by_one(p, planted, rate, drift)
        assert np.allclose(w, w_ref, atol=1e-12, rtol=0)
        assert np.allclose(got, ref, atol=1e-9, rtol=0)
    assert not TG.pin_contacts(p, np.zeros(len(p), bool), rate)[1].any()


def test_a_heel_raised_on_the_ball_of_the_foot_is_not_lifted_by_its_toes_tip():
    """The embedded default's toes end 20 cm ahead of its ankle. A foot
    pitched 25 deg toe-down with the ball of the foot on the floor (a
    push-off, a tiptoe) stands where the actor's does: the IK's floor holds
    the heel and the ball, not the toes' tip, so the ankle stays; a tip held
    rigid with the foot would go 5 cm through the floor and lift the ankle
    (and bend the knee) by as much."""
    from mocap7 import quat as Q
    from mocap7.character.model import default_character
    from mocap7.solve.rig import tpose_m
    ch = default_character()
    grot_T, gpos_T = tpose_m(ch)
    j = ch.roles["left_foot"]
    g = Q.mul(Q.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.radians(25.0)), grot_T[j])[None]
    ik_pts = TG.foot_points(ch, "left", gpos_T, grot_T, toes_tip=False)
    rigid = TG.foot_points(ch, "left", gpos_T, grot_T)
    D = Q.mul(g, Q.conj(grot_T[j]))[0]
    ankle = np.array([[0.0, -min(Q.rotate(D, p)[1] for p in ik_pts), 0.0]])   # the ball on the floor
    out, lifted = TG._keep_above_floor(g, ankle, ik_pts, grot_T[j], tolerance=0.0)
    np.testing.assert_allclose(out, ankle, atol=1e-9)
    assert lifted == 0.0
    out_rigid, lifted_rigid = TG._keep_above_floor(g, ankle, rigid, grot_T[j], tolerance=0.0)
    assert lifted_rigid == 1.0 and out_rigid[0, 1] - ankle[0, 1] > 0.04
