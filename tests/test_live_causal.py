"""The live solve's causal stages (mocap7/solve/causal.py): each decides from
what has arrived, and gives the same numbers however the frames are grouped."""
from __future__ import annotations

import numpy as np
import pytest

from mocap7 import quat as Q
from mocap7.solve import causal as CA

SITES = ("hip", "chest", "head", "left_hand", "right_hand", "left_foot", "right_foot")
FS = 144 * 0.0254


def body_path(F=200, rate=30.0, seed=0):
    """A standing body in front of the transmitter (transmitter frame: +X forward, +Z down),
    every sensor swaying smoothly: pos (F, 7, 3) metres, quat (F, 7, 4)."""
    rng = np.random.default_rng(seed)
    base = np.array([[1.2, 0.0, 0.0], [1.2, 0.0, -0.4], [1.2, 0.0, -0.7], [1.2, 0.8, -0.4], [1.2, -0.8, -0.4],
                     [1.2, 0.15, 0.9], [1.2, -0.15, 0.9]])
    t = np.arange(F)[:, None, None] / rate
    pos = base + 0.05 * np.sin(2 * np.pi * 0.7 * t + rng.uniform(0, 6, (1, 7, 3)))
    rv = 0.2 * np.sin(2 * np.pi * 0.5 * t + rng.uniform(0, 6, (1, 7, 3)))
    return pos, Q.from_rotvec(rv)


def run(cc, pos, quat, valid, sizes):
    """Push in blocks of the given sizes (cycled); (now pos, now quat, before pos) stacked."""
    P, W, B = [], [], []
    i, k = 0, 0
    while i < len(pos):
        n = sizes[k % len(sizes)]
        (p, q), (pb, qb) = cc.push(pos[i:i + n], quat[i:i + n], valid[i:i + n])
        P.append(p), W.append(q), B.append(pb)
        i += n
        k += 1
    return np.concatenate(P), np.concatenate(W), np.concatenate(B)


def final(now, before):
    """Each frame's final value: the `before` of the next frame (the last as it stood)."""
    return np.concatenate([before[1:], now[-1:]])


def test_smoothing_lag_is_whole_frames_of_about_20_ms():
    assert CA.smoothing_lag(100.0) == 2 == CA.smoothing_lag(100.4) == CA.smoothing_lag(99.6)
    assert CA.smoothing_lag(30.0) == 1 == CA.smoothing_lag(10.0)
    assert CA.smoothing_lag(200.0) == 4


@pytest.mark.parametrize("rate", [30.0, 100.0])
def test_smoother_is_exact_on_quadratic_paths(rate):
    lag = CA.smoothing_lag(rate)
    h = CA.smoothing_kernel(rate, lag)
    assert h.sum() == pytest.approx(1.0)
    t = np.arange(120) / rate
    x = (0.3 + 1.2 * t - 2.5 * t * t)[:, None]
    y = CA.FixedLagSmoother(h, lag).push(x)
    # answers for frames 0 .. F-1-lag; once the held start is out of reach: exact
    n0 = len(h)
    assert np.allclose(y[n0:], x[n0:len(y)], atol=1e-9)


def test_smoother_answers_do_not_depend_on_the_blocks():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(90, 7, 7))
    prov = x + rng.normal(size=x.shape) * (rng.random((90, 1, 1)) < 0.2)    # some frames change once
    before = np.concatenate([prov[:1], x[:-1]])
    h = CA.smoothing_kernel(30.0, 1)
    outs = []
    for sizes in ([1], [7], [90], [2, 5, 3]):        # (the same to rounding: the sums go in another order)
        sm = CA.FixedLagSmoother(h, 1)
        y, i, k = [], 0, 0
        while i < 90:
            n = sizes[k % len(sizes)]
            y.append(sm.push(prov[i:i + n], before[i:i + n]))
            i += n
            k += 1
        y.append(sm.flush())
        outs.append(np.concatenate(y))
    assert outs[0].shape == (90, 7, 7)
    for o in outs[1:]:
        assert np.allclose(o, outs[0], rtol=0, atol=1e-12)


def test_clean_carries_the_hemisphere_branch_when_a_hand_goes_behind_the_transmitter():
    pos, quat = body_path(F=150)
    pos[:, 3, 0] = np.linspace(0.6, -0.6, 150)          # the left hand passes behind (x < 0)
    dev = np.where(pos[..., :1] < 0, -pos, pos)          # FORWARD hemisphere: the device reports -p there
    cc = CA.CausalClean(SITES, 30.0, FS)
    now, _, before = run(cc, dev, quat, np.ones((150, 7), bool), [1])
    assert np.allclose(final(now, before), pos, atol=1e-12)
    assert cc.counters["flips"] >= 1 and cc.counters["spikes"] == 0


def test_clean_puts_a_foot_that_starts_behind_on_the_floor_side():
    pos, quat = body_path(F=60)
    pos[:, 5, 0] -= 1.5                                  # the left foot starts behind the transmitter
    dev = np.where(pos[..., :1] < 0, -pos, pos)          # reported -p: above the transmitter, in front
    cc = CA.CausalClean(SITES, 30.0, FS)
    now, _, before = run(cc, dev, quat, np.ones((60, 7), bool), [1])
    assert np.allclose(final(now, before)[:, 5], pos[:, 5], atol=1e-12)   # below the transmitter (+Z)


@pytest.mark.parametrize("length", [1, 2, 3])
def test_clean_holds_out_a_glitch_run_and_keeps_the_path(length):
    pos, quat = body_path(F=120)
    dev = pos.copy()
    dev[60:60 + length, 4] += np.array([0.0, 0.12, 0.05])      # a 13 cm glitch of the right hand
    cc = CA.CausalClean(SITES, 30.0, FS)
    now, _, before = run(cc, dev, quat, np.ones((120, 7), bool), [1])
    out = final(now, before)
    err = np.linalg.norm(out[:, 4] - pos[:, 4], axis=-1)
    assert err[60:60 + length].max() < 0.01                    # filled where the hand was heading
    assert np.allclose(out[:60], pos[:60]) and np.allclose(out[60 + length:], pos[60 + length:])
    assert cc.counters["spikes"] == length


def test_clean_takes_a_punch_from_rest():
    pos, quat = body_path(F=120)
    t = np.arange(12) / 30.0
    pos[60:72, 3, 0] -= 0.25 * (1 - np.cos(2 * np.pi * t / 0.4))   # out and back in 0.4 s: 62 m/s^2 at the start
    cc = CA.CausalClean(SITES, 30.0, FS)
    now, _, before = run(cc, pos, quat, np.ones((120, 7), bool), [1])
    assert np.linalg.norm(np.diff(pos[58:63, 3], 2, axis=0), axis=-1).max() > CA.SPIKE_M   # looks like a glitch
    assert np.allclose(final(now, before), pos, atol=1e-12)    # yet every sample is taken in the end
    assert cc.counters["spikes"] == 0


def test_clean_takes_a_lasting_jump_after_the_longest_glitch():
    pos, quat = body_path(F=120)
    pos[70:, 3] += np.array([0.0, 0.0, 0.2])                   # the strap slips: the sensor stays 20 cm off
    cc = CA.CausalClean(SITES, 30.0, FS)
    now, _, before = run(cc, pos, quat, np.ones((120, 7), bool), [1])
    out = final(now, before)
    k = 70 + CA.MAX_SPIKE_FRAMES
    assert np.allclose(out[k:], pos[k:], atol=1e-12)


def test_clean_does_not_call_a_whole_body_move_a_spike():
    pos, quat = body_path(F=100)
    pos[50:] += np.array([0.15, 0.0, 0.0])                     # every sensor at once (a lost frame, a lurch)
    cc = CA.CausalClean(SITES, 30.0, FS)
    now, _, before = run(cc, pos, quat, np.ones((100, 7), bool), [1])
    assert cc.counters["spikes"] == 0
    assert np.allclose(final(now, before), pos)


def test_clean_fills_a_dropout_and_starts_afresh_after_it():
    pos, quat = body_path(F=100)
    valid = np.ones((100, 7), bool)
    valid[40:48, 6] = False                                    # the right foot drops out for 8 frames
    cc = CA.CausalClean(SITES, 30.0, FS)
    now, qn, before = run(cc, np.where(valid[..., None], pos, np.nan), quat, valid, [1])
    out = final(now, before)
    assert np.isfinite(out).all() and np.isfinite(qn).all()
    assert np.linalg.norm(out[40:48, 6] - pos[40:48, 6], axis=-1).max() < 0.05
    assert np.allclose(out[48:], pos[48:])
    assert cc.counters["filled"] == 8


def test_clean_does_not_depend_on_the_blocks():
    pos, quat = body_path(F=150, seed=3)
    dev = np.where(pos[..., :1] < 0, -pos, pos)
    dev[30, 3] += 0.2
    dev[80:82, 5] += np.array([0.1, 0.0, 0.0])
    valid = np.ones((150, 7), bool)
    valid[100:106, 2] = False
    res = [run(CA.CausalClean(SITES, 30.0, FS), dev, quat, valid, sizes) for sizes in ([1], [5], [150], [2, 7])]
    for r in res[1:]:
        for a, b in zip(r, res[0]):
            assert np.array_equal(a, b, equal_nan=True)


def test_saturated_and_broken_records_are_missing():
    pos, quat = body_path(F=40)
    dev = pos.copy()
    dev[20, 1, 0] = FS                                         # at full scale: saturated
    dev[21, 1] = np.nan
    cc = CA.CausalClean(SITES, 30.0, FS)
    run(cc, dev, quat, np.ones((40, 7), bool), [1])
    assert cc.counters["filled"] == 2


def test_foot_contacts_pin_a_planted_foot_and_release_it():
    rate = 100.0
    F = 300
    rng = np.random.default_rng(4)
    p = np.zeros((F, 1, 3))
    p[:, 0, 1] = 0.08
    p[150:, 0, 2] = np.cumsum(np.full(F - 150, 1.0 / rate))    # walks off at 1 m/s from frame 150
    noisy = p + rng.normal(size=p.shape) * 0.0007               # a smoothed ankle target's noise
    fc = CA.FootContacts(rate, np.array([0.08]))
    out = np.concatenate([fc.push(noisy[i:i + 3]) for i in range(0, F, 3)])
    still = out[40:145, 0]
    assert np.ptp(still, axis=0).max() < 0.001                 # pinned: far less than the noise's spread
    assert np.ptp(noisy[40:145, 0], axis=0).max() > 0.003
    assert np.linalg.norm(out[200:, 0] - noisy[200:, 0], axis=-1).max() < 1e-9   # released: the target itself
    step = np.linalg.norm(np.diff(out[:, 0], axis=0), axis=-1)
    assert step.max() < 0.03                                    # no jump at the release


def test_hold_floor_follows_sunk_planted_feet_up_only_and_holds_while_free():
    """The live hold floor (the actor's own rig): planted ankles standing
    1 cm below their hold heights raise the body towards 1 cm (a lag of
    0.25 s: 63 % after 0.25 s, all of it within 1.5 s); with no foot
    planted the rise holds; feet standing higher than in the hold take it
    back to none, never below (the body is never lowered)."""
    from mocap7.solve.causal import HoldFloor
    rate = 100.0
    hf = HoldFloor(rate, np.array([0.10, 0.10]))
    w = np.ones((150, 2))
    rise = hf.push(np.full((150, 2), 0.09), w)
    assert rise[24] == pytest.approx(0.01 * (1 - np.exp(-1.0)), abs=3e-4) and rise[-1] == pytest.approx(0.01, abs=1e-4)
    assert np.all(np.diff(rise) >= 0)
    free = hf.push(np.full((50, 2), 0.30), np.zeros((50, 2)))
    np.testing.assert_allclose(free, rise[-1])
    high = hf.push(np.full((300, 2), 0.12), np.ones((300, 2)))      # standing higher: back to 0, not below
    assert np.all(high >= 0.0) and high[-1] < 1e-4
