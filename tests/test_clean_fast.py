"""The clean stage's whole-array shortcuts give exactly what the plain formulas give.

Each test builds the failure the shortcut could hide (a dropout before the
first sample, a flip right after a gap, a spike next to a spike...) and
compares the fast path with the straightforward reference written here."""
import numpy as np

from mocap7 import quat as Q
from mocap7.solve import clean
from mocap7.take.streams import SITES, SensorStreams


def _messy_valid(F=400, S=3, seed=0):
    r = np.random.default_rng(seed)
    valid = r.random((F, S)) > 0.15
    valid[:7, 0] = False                  # leading dropout
    valid[-5:, 1] = False                 # trailing dropout
    valid[100:130, 2] = False             # a long one
    return valid


def _ffill_reference(x, valid):
    F = x.shape[0]
    idx = np.maximum.accumulate(np.where(valid, np.arange(F), -1))
    first = np.argmax(valid) if np.any(valid) else 0
    return x[np.where(idx < 0, first, idx)]


def test_ffill_with_a_leading_dropout_takes_the_first_valid_sample():
    r = np.random.default_rng(1)
    valid = _messy_valid()
    x = r.standard_normal((400, 3, 3))
    for k in range(3):
        np.testing.assert_array_equal(clean._ffill(x[:, k], valid[:, k]), _ffill_reference(x[:, k], valid[:, k]))
    none = np.zeros(400, bool)
    np.testing.assert_array_equal(clean._ffill(x[:, 0], none), _ffill_reference(x[:, 0], none))


def _last_valid_reference(valid):
    """For each (frame, sensor), the last valid frame strictly before it (-1: none)."""
    idx = np.maximum.accumulate(np.where(valid, np.arange(valid.shape[0])[:, None], -1), axis=0)
    return np.concatenate([np.full((1, valid.shape[1]), -1), idx[:-1]])


def test_resumptions_after_a_leading_dropout_and_after_gaps_give_the_last_valid_sample():
    valid = _messy_valid()
    k, i, p = clean._resumptions(np.ascontiguousarray(valid.T))
    prev = _last_valid_reference(valid)
    fi, fk = np.nonzero(valid[1:] & ~valid[:-1])
    want = sorted(zip(fk.tolist(), (fi + 1).tolist(), prev[fi + 1, fk].tolist()))
    assert list(zip(k.tolist(), i.tolist(), p.tolist())) == want
    assert want[0][0] == 0 and want[0][2] == -1              # the first valid sample of sensor 0


def test_parity_flip_right_after_a_short_gap_matches_the_plain_formula():
    r = np.random.default_rng(3)
    F, S = 500, 4
    pos = np.cumsum(r.normal(0, 0.02, (F, S, 3)), axis=0) + [0.3, 0.1, 0.0]
    valid = r.random((F, S)) > 0.1
    flipped = r.random((F, S)) < 0.05
    pos = np.where(flipped[..., None], -pos, pos)
    pos[2:5, 1] = 0.0                   # exactly on the transmitter: dot 0, no flip
    pos = np.where(valid[..., None], pos, np.nan)
    sign, flip, seg = clean._parity(pos, valid)
    # the plain formula: every sample against the gathered last good one
    prev = _last_valid_reference(valid)
    pp = np.nan_to_num(np.take_along_axis(pos, np.maximum(prev, 0)[..., None], axis=0))
    p = np.nan_to_num(pos)
    new_seg = valid & ((prev < 0) | (np.arange(F)[:, None] - prev > 4))
    want = (valid & (prev >= 0) & ~new_seg & (np.sum(p * pp, -1) < 0) & (Q.norm(p + pp) < Q.norm(p - pp)))
    assert want.any()
    np.testing.assert_array_equal(flip, want)
    np.testing.assert_array_equal(sign, np.where(np.cumsum(want, 0) % 2 == 1, -1.0, 1.0))
    np.testing.assert_array_equal(seg, np.cumsum(new_seg, 0))


def test_hemisphere_stretches_count_a_sensor_split_by_long_dropouts():
    r = np.random.default_rng(4)
    F = 300
    pos = np.tile([0.5, 0.2, 0.1], (F, 7, 1)) + r.normal(0, 0.001, (F, 7, 3))
    valid = np.ones((F, 7), bool)
    valid[50:60, 3] = False              # > 4 missing: a new stretch
    valid[100:102, 3] = False            # short: the same stretch
    valid[:, 6] = False                  # dead sensor: none
    valid[200:, 5] = False
    rep = {}
    clean.repair_hemisphere(np.where(valid[..., None], pos, np.nan), valid, list(SITES), rep)
    _, _, seg = clean._parity(pos, valid)
    want = sum(len(np.unique(seg[valid[:, k], k])) for k in range(7))
    assert rep["hemisphere_stretches"] == want == 7


def test_sign_continuity_over_dropouts_equals_unrolling_the_filled_sequence():
    r = np.random.default_rng(5)
    F, S = 400, 3
    valid = _messy_valid(F, S)
    q = Q.normalize(np.cumsum(r.normal(0, 0.2, (F, S, 4)), axis=0))
    q *= np.where(r.random((F, S, 1)) < 0.4, -1.0, 1.0)
    q = np.where(valid[..., None], q, np.nan)
    garbage = np.where(valid[..., None], q, -0.3)            # what an invalid sample holds does not matter
    filled = np.stack([_ffill_reference(q[:, k], valid[:, k]) for k in range(S)], 1)
    want = np.where(valid[..., None], Q.unroll(filled, axis=0), np.nan)
    np.testing.assert_array_equal(clean._sign_continuous(q, valid), want)
    np.testing.assert_array_equal(clean._sign_continuous(garbage, valid), want)
    dead = np.zeros((F, S), bool)
    assert np.isnan(clean._sign_continuous(q, dead)).all()


def test_unroll_of_a_dead_sensor_full_of_zeros_matches_quat_unroll():
    r = np.random.default_rng(6)
    q = Q.normalize(r.normal(size=(200, 2, 4)))
    q[:, 1] = 0.0
    np.testing.assert_array_equal(clean._unroll(q), Q.unroll(q, axis=0))
    np.testing.assert_array_equal(clean._unroll(q[:1]), Q.unroll(q[:1], axis=0))


def test_saturation_and_finiteness_masks_over_the_short_last_axis():
    r = np.random.default_rng(7)
    b = r.random((50, 7, 3)) < 0.2
    np.testing.assert_array_equal(clean._any3(b), np.any(b, axis=-1))
    b4 = r.random((50, 7, 4)) < 0.8
    np.testing.assert_array_equal(clean._all_last(b4), np.all(b4, axis=-1))
    x = r.normal(size=(30, 2, 3))
    x[3, 1, 2] = np.nan
    x[5, 0, 0] = np.inf
    np.testing.assert_array_equal(clean._finite(x), np.nan_to_num(x))
    y = r.normal(size=(30, 2, 3))
    assert clean._finite(y) is y


def _hermite_deviation_in_second_differences(L):
    """For each run sample i, the weights g with distance-vector = sum_m g_m * D_m
    (D_m the window's second differences); None if it is not such a combination."""
    n, T = L + 4, L + 1.0
    D = np.zeros((n - 2, n))
    for m in range(n - 2):
        D[m, m:m + 3] = [1.0, -2.0, 1.0]
    out = []
    for i in range(1, L + 1):
        s = i / T
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        c = np.zeros(n)
        c[1 + i] += 1.0
        c[1] -= h00 + h10 * T
        c[0] += h10 * T
        c[L + 2] -= h01 - h11 * T
        c[L + 3] -= h11 * T
        g = np.linalg.lstsq(D.T, c, rcond=None)[0]
        assert np.abs(D.T @ g - c).max() < 1e-12       # annihilates straight lines
        out.append(g)
    return out


def test_spike_bound_covers_the_hermite_bridge_of_every_run_length():
    for L in (1, 2, 3):
        gains = [np.abs(g).sum() for g in _hermite_deviation_in_second_differences(L)]
        # every sample of a glitch run is > spike_m away: the smallest gain must stay under the bound
        assert min(gains) <= clean.SPIKE_BOUND / 1.5


def _noisy_take(F=3000, S=4, seed=0, step=0.02):
    r = np.random.default_rng(seed)
    pos = np.cumsum(r.normal(0, step, (F, S, 3)), axis=0)
    for _ in range(60):                                   # glitches of 1-3 samples, some side by side
        k, a, L = r.integers(S), r.integers(3, F - 8), r.integers(1, 4)
        pos[a:a + L, k] += r.normal(0, 0.08, 3)
        if r.random() < 0.3:
            pos[a + L + 1:a + L + 2, k] += r.normal(0, 0.08, 3)
    valid = r.random((F, S)) > 0.02
    quat = Q.normalize(np.cumsum(r.normal(0, 0.15, (F, S, 4)), axis=0))
    quat[r.integers(1, F - 1, 40), r.integers(0, S, 40)] = Q.normalize(r.normal(size=(40, 4)))
    return np.where(valid[..., None], pos, np.nan), np.where(valid[..., None], quat, np.nan), valid


def _greedy_reference(score, start, length, sensor):
    cands = sorted(zip(score.tolist(), start.tolist(), length.tolist(), sensor.tolist()), reverse=True)
    taken, kept = set(), set()
    for sc, a, L, k in cands:
        span = {(f, k) for f in range(a - 1, a + L + 1)}
        if span & taken:
            continue
        taken |= span
        kept.add((a, L, k))
    return np.array([(a, L, k) in kept for a, L, k in zip(start, length, sensor)], dtype=bool)


def test_best_runs_among_spikes_side_by_side_matches_the_sequential_greedy():
    r = np.random.default_rng(8)
    for trial in range(20):
        n = 300
        start = r.integers(2, 120, n)
        length = r.integers(1, 4, n)
        sensor = r.integers(0, 3, n)
        key = np.unique(np.stack([start, length, sensor], 1), axis=0)
        start, length, sensor = key[:, 0], key[:, 1], key[:, 2]
        score = r.choice([0.05, 0.07, 0.1], start.size) if trial % 2 else r.random(start.size)
        np.testing.assert_array_equal(clean._best_runs(score, start, length, sensor),
                                      _greedy_reference(score, start, length, sensor))


def test_spikes_near_the_bar_in_fast_noisy_motion_match_testing_every_window(monkeypatch):
    # step 2 cm per sample: many windows near spike_m, so the shortcut's bound is exercised
    for seed, step in ((0, 0.002), (1, 0.02), (2, 0.035)):
        pos, quat, valid = _noisy_take(seed=seed, step=step)
        rep_fast = {}
        fast = clean.detect_spikes(pos, quat, valid, 0.045, 25.0, rep_fast)
        with monkeypatch.context() as m:
            m.setattr(clean, "SPIKE_BOUND", np.inf)       # every window tested
            m.setattr(clean, "TURN_MARGIN", 0.0)          # every sample tested
            rep_all = {}
            every = clean.detect_spikes(pos, quat, valid, 0.045, 25.0, rep_all)
        assert rep_fast == rep_all and rep_fast["spikes_position"] > 0
        np.testing.assert_array_equal(fast, every)


def test_bridge_gains_bound_the_distance_of_every_run_sample_from_its_bridge():
    r = np.random.default_rng(21)
    for L in (1, 2, 3):
        np.testing.assert_allclose(clean._bridge_gains(L), np.abs(_hermite_deviation_in_second_differences(L)),
                                   atol=1e-12)
        w = np.cumsum(r.normal(0, 0.05, (20000, L + 4, 3)), axis=1)
        w[:, 2:L + 2] += r.normal(0, 0.05, (20000, L, 3)) * (r.random((20000, 1, 1)) < 0.5)
        d2 = Q.norm(w[:, 2:] - 2 * w[:, 1:-1] + w[:, :-2])             # (n, L + 2)
        T = L + 1.0
        v0, v1 = (w[:, 1] - w[:, 0]) * T, (w[:, L + 3] - w[:, L + 2]) * T
        for i in range(1, L + 1):
            s = i / T
            bridge = ((2 * s**3 - 3 * s**2 + 1) * w[:, 1] + (s**3 - 2 * s**2 + s) * v0
                      + (-2 * s**3 + 3 * s**2) * w[:, L + 2] + (s**3 - s**2) * v1)
            dist = Q.norm(w[:, i + 1] - bridge)
            bound = d2 @ clean._bridge_gains(L)[i - 1]
            assert np.all(dist <= bound * (1 + 1e-12) + 1e-15)
            assert np.max(dist / bound) > 0.9               # and it is tight for some windows


def test_windows_whose_bound_is_exact_and_just_over_the_widened_bar_are_kept():
    # second differences along one line with the signs of a sample's weights:
    # the triangle inequality is an equality there, and the window scaled so
    # that the run clears the bar (spike_m + 0.25 |change of velocity|) by a hair
    r = np.random.default_rng(23)
    for L in (1, 2, 3):
        G = _hermite_deviation_in_second_differences(L)
        n, wins = 400, []
        while len(wins) < n:
            u = Q.unit(r.normal(size=3))
            D = np.sign(G[r.integers(L)]) * r.uniform(0, 1, L + 2)
            dist = np.min(np.abs(G @ D))
            turn = abs(D.sum())
            if dist <= 0.25 * turn + 1e-3:
                continue
            D *= 0.045 * (1 + 1e-12) / (dist - 0.25 * turn)
            w = np.zeros(L + 4)
            w[1] = r.normal()
            for j in range(L + 2):
                w[j + 2] = 2 * w[j + 1] - w[j] + D[j]
            wins.append(w[:, None] * u + r.normal(0, 1, 3))
        pos = np.concatenate(wins)[:, None, :]               # one sensor, the windows one after another
        a = np.arange(n) * (L + 4)
        k = np.zeros(n, dtype=int)
        fires, _ = clean._bridge_test(pos[a[:, None] + np.arange(L + 4), k[:, None]], L, 0.045)
        sq = np.full((pos.shape[0] - 2, 1), np.nan)
        d2 = pos[2:] - 2 * pos[1:-1] + pos[:-2]
        sq[:, 0] = np.sum(d2 * d2, axis=-1)[:, 0]
        ka, _ = clean._within_bounds(pos, sq, a, k, L, 0.045)
        assert fires.sum() > n // (2 * L) and np.isin(a[fires], ka).all()


def test_spikes_in_fast_motion_where_most_windows_are_bent_match_testing_every_window(monkeypatch):
    # a dance captured at 30 Hz and imported at 100 Hz: second differences of
    # several cm at every frame (most windows pass the coarse test), glitches
    # from under the bar of 4.5 cm (widened by the turns) to well over it, some of them side by side
    r = np.random.default_rng(22)
    F, S = 4000, 4
    t = np.arange(F)[:, None, None]
    pos = 0.15 * np.sin(2 * np.pi * t / r.uniform(8, 20, (1, S, 3)) + r.uniform(0, 6, (1, S, 3)))
    pos += np.cumsum(r.normal(0, 0.01, (F, S, 3)), axis=0)
    for _ in range(300):
        k, a, L = r.integers(S), r.integers(3, F - 8), r.integers(1, 4)
        pos[a:a + L, k] += r.uniform(0.03, 0.15) * Q.unit(r.normal(size=3))
    valid = r.random((F, S)) > 0.01
    pos = np.where(valid[..., None], pos, np.nan)
    quat = Q.normalize(np.cumsum(r.normal(0, 0.15, (F, S, 4)), axis=0))
    bent, sq = clean._bent(pos, 0.045)
    assert bent.mean() > 0.5                               # the coarse test lets most windows through
    for L in (1, 2, 3):
        # every window where the bridge test fires is kept, and most others are not
        a, k = np.nonzero(clean._bent_windows(valid, bent, L))
        fires, _ = clean._bridge_test(pos[a[:, None] + np.arange(L + 4), k[:, None]], L, 0.045)
        ka, kk = clean._within_bounds(pos, sq, a, k, L, 0.045)
        kept = set(zip(ka.tolist(), kk.tolist()))
        assert fires.sum() > 30 and all((x, y) in kept for x, y in zip(a[fires].tolist(), k[fires].tolist()))
        assert ka.size < 0.2 * a.size
    rep_fast = {}
    fast = clean.detect_spikes(pos, quat, valid, 0.045, 25.0, rep_fast)
    with monkeypatch.context() as m:
        m.setattr(clean, "SPIKE_BOUND", np.inf)           # every window tested
        rep_all = {}
        every = clean.detect_spikes(pos, quat, valid, 0.045, 25.0, rep_all)
    assert rep_fast == rep_all and rep_fast["spikes_position"] > 100
    np.testing.assert_array_equal(fast, every)


def test_orientation_spike_between_two_valid_neighbours_matches_the_plain_formula():
    pos, quat, valid = _noisy_take(seed=3)
    got = clean._orientation_spikes(quat, valid, 25.0)
    q = np.nan_to_num(quat)
    d_prev = np.degrees(Q.angle_between(q[1:-1], q[:-2]))
    d_next = np.degrees(Q.angle_between(q[1:-1], q[2:]))
    span = np.degrees(Q.angle_between(q[:-2], q[2:]))
    want = valid[1:-1] & valid[:-2] & valid[2:] & (np.minimum(d_prev, d_next) - 0.5 * span > 25.0)
    assert want.sum() > 10
    np.testing.assert_array_equal(got, want)


def test_spikes_in_takes_too_short_for_a_window_are_none():
    for F in (0, 1, 2, 3, 4, 5, 6):
        pos, quat, valid = (x[:F] for x in _noisy_take(F=100, seed=4))
        rep = {}
        out = clean.detect_spikes(pos, quat, valid, 0.045, 25.0, rep)
        assert out.shape == valid.shape and rep["spikes"] >= 0


def test_pchip_on_local_knots_with_gaps_at_both_ends_and_one_sample_apart_is_the_full_pchip():
    from scipy.interpolate import PchipInterpolator
    r = np.random.default_rng(9)
    F = 600
    y_all = np.cumsum(r.normal(0, 0.01, (F, 3)), axis=0)
    y_all[200:260] = 0.5                                  # flat stretch: zero slopes
    for trial in range(30):
        v = r.random(F) > r.choice([0.05, 0.3, 0.7])
        v[[1, 3, F - 2]] = False                          # gaps in the first and last pieces
        v[[0, 2, F - 1]] = True
        v[301:303] = [True, False]                        # two gaps one sample apart
        v[300] = v[303] = False
        good, miss = np.nonzero(v)[0], np.nonzero(~v)[0]
        inner = miss[(miss > good[0]) & (miss < good[-1])]
        want = PchipInterpolator(good, y_all[good], axis=0, extrapolate=False)(inner.astype(float))
        np.testing.assert_array_equal(clean._pchip_at(good, y_all, inner), want)
    for n in (2, 3, 4):                                   # very few knots
        good = np.sort(r.choice(50, n, replace=False))
        inner = np.setdiff1d(np.arange(good[0] + 1, good[-1]), good)
        want = PchipInterpolator(good, y_all[good], axis=0, extrapolate=False)(inner.astype(float))
        np.testing.assert_array_equal(clean._pchip_at(good, y_all, inner), want)


def test_gap_runs_at_the_ends_and_of_a_dead_sensor_are_listed_in_time_order():
    valid = np.ones((20, 3), bool)
    valid[:3, 0] = False
    valid[10:12, 0] = False
    valid[19, 0] = False
    valid[:, 1] = False
    valid[5, 2] = False
    k, a, n = clean._gap_runs(valid)
    assert list(zip(k.tolist(), a.tolist(), n.tolist())) == [(0, 0, 3), (0, 10, 2), (0, 19, 1), (1, 0, 20), (2, 5, 1)]
    np.testing.assert_array_equal(clean._mark_runs(valid.shape, k, a, n), ~valid)
    assert not clean._mark_runs(valid.shape, k[:0], a[:0], n[:0]).any()


def test_fill_gaps_report_skips_a_dead_sensor_and_flags_only_long_gaps():
    r = np.random.default_rng(10)
    F = 400
    pos = np.cumsum(r.normal(0, 0.01, (F, 3, 3)), axis=0)
    quat = Q.normalize(np.cumsum(r.normal(0, 0.05, (F, 3, 4)), axis=0))
    valid = np.ones((F, 3), bool)
    valid[:, 2] = False                                   # dead
    valid[50:62, 0] = False                               # 12 frames at 30 Hz: short
    valid[100:130, 1] = False                             # 30 frames: 1 s, long
    valid[390:, 1] = False                                # trailing: held
    rep = {}
    p, q, long_gap = clean.fill_gaps(np.where(valid[..., None], pos, np.nan), np.where(valid[..., None], quat, np.nan),
                                     valid, 30.0, 0.5, rep)
    assert rep["gaps"] == 3 and rep["filled_records"] == 12 + 30 + 10
    assert rep["long_gaps"] == [{"sensor": 1, "frame": 100, "frames": 30}] and rep["longest_gap_frames"] == 30
    assert long_gap[100:130, 1].all() and long_gap.sum() == 30
    assert np.isfinite(p[:, :2]).all() and np.all(p[390:, 1] == p[389, 1])


def test_lowpass_of_positions_and_quaternions_together_equals_each_alone_bit_for_bit():
    r = np.random.default_rng(11)
    for F in (16, 17, 46, 47, 500):                       # the odd extension shorter than 45 samples, then 45
        pos = np.cumsum(r.normal(0, 0.01, (F, 7, 3)), axis=0)
        quat = Q.normalize(np.cumsum(r.normal(0, 0.05, (F, 7, 4)), axis=0))
        p, q = clean._lowpass_frames([pos, quat], 100.0, 6.0)
        want_p, want_q = clean.lowpass(pos, 100.0, 6.0), clean.lowpass(quat, 100.0, 6.0)
        np.testing.assert_array_equal(p, want_p)
        np.testing.assert_array_equal(q, want_q)
        # laid out like sosfiltfilt's result, so what follows (normalize) gives the same bits too
        assert p.strides == want_p.strides and q.strides == want_q.strides
        np.testing.assert_array_equal(Q.normalize(q), Q.normalize(want_q))
    short = np.ones((15, 7, 3))
    assert clean._lowpass_frames([short], 100.0, 6.0)[0] is short
    assert clean._lowpass_frames([pos], 100.0, None)[0] is pos
    assert clean._lowpass_frames([pos], 100.0, 60.0)[0] is pos          # above Nyquist: off


def test_reach_costs_over_several_blocks_match_the_whole_array_formula():
    r = np.random.default_rng(12)
    F = 4 * clean.BLOCK * 2 + 123                         # several blocks and a partial one
    p = r.normal(0, 1, (F, 3))
    refs = [r.normal(0, 1, (F, 3)) for _ in range(3)]
    keep, flip = clean._reach_costs(p, refs, 0.9)
    np.testing.assert_array_equal(keep, sum(np.maximum(Q.norm(p - x) - 0.9, 0) for x in refs))
    np.testing.assert_array_equal(flip, sum(np.maximum(Q.norm(-p - x) - 0.9, 0) for x in refs))


def test_unroll_of_quaternions_with_nan_inf_or_huge_values_is_unroll_of_nan_to_num():
    r = np.random.default_rng(13)
    q = Q.normalize(r.normal(size=(300, 3, 4)))
    cases = [q.copy() for _ in range(4)]
    cases[1][:, 2] = np.nan                               # a dead sensor
    cases[2][17, 0, 1] = np.inf
    cases[3][40:42, 1] = 1e200                            # finite, but their dot product overflows
    for c in cases:
        want = Q.unroll(np.nan_to_num(c), axis=0)
        np.testing.assert_array_equal(clean._unroll_finite(c.copy()), want)
    np.testing.assert_array_equal(clean._unroll_finite(cases[1][:1]), np.nan_to_num(cases[1][:1]))


def test_sensor_major_round_trip_with_a_partial_last_block_and_the_invalid_mask():
    r = np.random.default_rng(14)
    F = clean.BLOCK * 2 + 7
    x = r.normal(size=(F, 7, 3))
    valid = r.random((F, 7)) > 0.1
    P = clean._sensor_major(x, valid)
    np.testing.assert_array_equal(P, np.where(valid[..., None], x, np.nan).transpose(1, 0, 2))
    np.testing.assert_array_equal(clean._frame_major(clean._sensor_major(x)), x)
    assert clean._frame_major(P).flags.c_contiguous


def test_saturated_and_non_finite_samples_in_blocks_match_the_whole_array_masks():
    r = np.random.default_rng(15)
    F = clean.BLOCK + 50
    fs = 144 * 0.0254
    pos = r.uniform(-fs, fs, (F, 7, 3))
    quat = Q.normalize(r.normal(size=(F, 7, 4)))
    pos[r.integers(0, F, 30), r.integers(0, 7, 30), r.integers(0, 3, 30)] = fs
    pos[5, 1, 2] = np.nan
    quat[9, 3, 0] = np.inf
    valid = r.random((F, 7)) > 0.05
    s = SensorStreams(t=np.arange(F) / 100.0, pos=pos, quat=quat, valid=valid, rate_hz=100.0, full_scale_m=fs)
    rep = {}
    got = clean.drop_saturated(s, rep)
    sat = np.any(np.abs(pos) >= fs * (1 - 1e-3), axis=-1) & valid
    want = valid & ~sat & np.all(np.isfinite(pos), axis=-1) & np.all(np.isfinite(quat), axis=-1)
    assert rep["saturated"] == int(sat.sum()) > 0
    np.testing.assert_array_equal(got, want)


def test_normalize_in_place_on_the_smoothed_layout_is_quat_normalize():
    r = np.random.default_rng(16)
    q = r.normal(size=(500, 7, 4))
    q[3, 2] = 0.0                                         # a zero quaternion stays zero
    _, view = clean._lowpass_frames([r.normal(size=(500, 7, 3)), q], 100.0, 6.0)
    for x in (q, view, Q.normalize(view)):
        want = Q.normalize(x)
        got = clean._normalize_in_place(x.copy(order="K"))
        np.testing.assert_array_equal(got, want)


def test_odd_extension_of_transposed_rows_is_scipys_odd_ext():
    from scipy.signal._arraytools import odd_ext
    r = np.random.default_rng(17)
    a = r.normal(size=(clean.BLOCK + 300, 3, 4)).reshape(-1, 12)
    for n in (15, 45):
        np.testing.assert_array_equal(clean._odd_extension_rows(a.T[2:9], n), odd_ext(a.T[2:9], n, axis=-1))
