"""The clean stage's whole-array shortcuts give exactly what the plain formulas give.

Each test builds the failure the shortcut could hide (a dropout before the
first sample, a flip right after a gap, a spike next to a spike...) and
compares the fast path with the straightforward reference written here."""
import numpy as np

from mocap7 import clean
from mocap7 import quat as Q
from mocap7.streams import SITES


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


def test_previous_good_across_a_dropout_is_the_last_valid_sample_or_nan():
    r = np.random.default_rng(2)
    valid = _messy_valid()
    x = r.standard_normal((400, 3, 4))
    prev = clean._last_valid_index(valid)
    got = clean._previous_good(x, valid, prev)
    want = np.where((prev >= 0)[..., None], np.take_along_axis(x, np.maximum(prev, 0)[..., None], axis=0), np.nan)
    np.testing.assert_array_equal(got, want)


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
    prev = clean._last_valid_index(valid)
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
    filled = np.stack([_ffill_reference(q[:, k], valid[:, k]) for k in range(S)], 1)
    want = np.where(valid[..., None], Q.unroll(filled, axis=0), np.nan)
    np.testing.assert_array_equal(clean._sign_continuous(q, valid), want)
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
