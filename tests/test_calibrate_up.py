"""Up from the feet over a long take: estimate_up takes every stance at once
and gives, bit for bit, what the plain stance-by-stance loop gives.

The loop below is the formula (each stance's middle, its mean orientation and
median position; each stance against the first and the one before). The
cases are the ones the whole-array version could get wrong: thousands of
stances, middles of every length (4 to 7 frames), turns under the 10 degree
bar (skipped), one stance or none (no floor, no turns)."""
import numpy as np
import pytest

from mocap7 import quat as Q
from mocap7.solve import calibrate as C
from mocap7.take.streams import SITES

RATE = 100.0


def _turn_terms_loop(qs):
    """Each stance against the first and the one before: -w a a^T, then w I."""
    out = []
    for i in range(1, len(qs)):
        for ref in {0, i - 1}:
            rel = Q.mul(qs[i], Q.conj(qs[ref]))
            rel = rel if rel[0] >= 0 else -rel
            sh = np.linalg.norm(rel[1:])
            if sh < np.sin(np.radians(10) / 2):
                continue
            a_ = rel[1:] / sh
            w = (2 * sh) ** 2 / C.STANCE_PITCH_RAD ** 2 / 4
            out += [-(w * np.outer(a_, a_)), w * np.eye(3)]
    return np.array(out).reshape(-1, 3, 3)


def _up_form_loop(pos, quat, sites, rate_hz):
    """estimate_up's form stance by stance: (M, turns, stance positions, spread)."""
    u0 = np.array([0.0, 0.0, -1.0])
    M = (np.eye(3) - np.outer(u0, u0)) / C.PRIOR_TILT_RAD ** 2
    n_rot, n_pos, spread = 0, 0, 0.0
    for side in ("left_foot", "right_foot"):
        k = sites.index(side)
        s0s, s1s = C._stances(pos[:, k], quat[:, k], rate_hz)
        pts, qs = [], []
        for s0, s1 in zip(s0s.tolist(), s1s.tolist()):
            m = (s0 + s1) // 2
            lo, hi = max(s0, m - 3), min(s1, m + 4)
            qs.append(Q.normalize(np.mean(Q.unroll(quat[lo:hi, k]), axis=0)))
            pts.append(np.median(pos[lo:hi, k], axis=0))
        if len(pts) < 3 or np.ptp(np.array(pts), axis=0).max() < 0.3:
            # the relaxed stances (any turn rate) when the strict ones do not span the floor
            l0s, l1s = C._stances(pos[:, k], quat[:, k], rate_hz, w_max_deg=C.STANCE_TURN_ANY_DEG)
            loose = []
            for s0, s1 in zip(l0s.tolist(), l1s.tolist()):
                m = (s0 + s1) // 2
                loose.append(np.median(pos[max(s0, m - 3):min(s1, m + 4), k], axis=0))
            if len(loose) >= 3 and np.ptp(np.array(loose), axis=0).max() >= 0.3:
                pts = loose
        if len(pts) >= 2:
            P = np.array(pts)
            D = P - P.mean(axis=0)
            M += np.einsum("ni,nj->ij", D, D) / C.FLOOR_SIGMA_M ** 2
            n_pos += len(pts)
            spread = max(spread, float(np.max(np.linalg.norm(D, axis=-1))))
        turns = _turn_terms_loop(qs)
        if len(turns):
            # turns mostly about a level axis (a sensor round the ankle): left out
            cos = [abs(u0 @ np.linalg.eigh(-t)[1][:, -1]) for t in turns[0::2]]
            if np.median(cos) < C.TURN_AXIS_COS:
                turns = turns[:0]
        for t in turns:
            M += t
        n_rot += len(turns) // 2
    return M, n_rot, n_pos, spread


def _check_up(pos, quat, sites):
    """estimate_up against the loop: its form and counts bit for bit, then up the
    form's smallest eigenvector (towards -Z), 'feet' where there was evidence."""
    notes = []
    up, src = C.estimate_up(pos, quat, sites, (0, 10), RATE, notes)
    M, n_rot, n_pos, spread = _up_form_loop(pos, quat, sites, RATE)
    form, *counts = C._up_form(pos, quat, sites, RATE, np.array([0.0, 0.0, -1.0]))
    np.testing.assert_array_equal(form, M)
    assert counts == [n_rot, n_pos, spread]
    v = np.linalg.eigh(M)[1][:, 0]
    np.testing.assert_array_equal(up, (v if v[2] <= 0 else -v) / np.linalg.norm(v))
    assert src == ("feet" if (n_rot or spread > 0.3) else "prior")
    assert notes[0].startswith(f"up from {n_rot} stance rotations and {n_pos} stance positions (spread {spread:.2f} m)")
    return src


def _stepping_take(stances, seed, small_turns=0.3):
    """Feet that stand still for 4 to 20 frames (noisy: the middles differ from
    their stance's mean), then move and turn; a share of the turns under 10 deg."""
    r = np.random.default_rng(seed)
    S = len(SITES)
    chunks_p, chunks_q = [], []
    p = r.normal(0, 0.5, (S, 3))
    yaw = np.zeros(S)
    for _ in range(stances):
        n_still, n_move = int(r.integers(4, 21)), int(r.integers(3, 8))
        step = r.normal(0, 0.3, (S, 3))
        turn = np.where(r.random(S) < small_turns, r.uniform(-0.15, 0.15, S), r.uniform(-1.2, 1.2, S))
        for f in range(n_still + n_move):
            s_ = 0.0 if f < n_still else (f - n_still + 1) / n_move
            tilt = Q.from_axis_angle(np.array([1.0, 0.2, 0.0]), 0.002 * r.normal(size=S))
            q = Q.mul(Q.from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw + s_ * turn), tilt)
            # sometimes stored as -q (the sign flips within a stance)
            q = np.where(r.random((S, 1)) < 0.2, -q, q)
            chunks_q.append(q)
            chunks_p.append(p + s_ * step + r.normal(0, 0.0004, (S, 3)))
        p, yaw = p + step, yaw + turn
    return np.array(chunks_p), np.array(chunks_q)


@pytest.mark.parametrize("stances,seed", [(2500, 0), (40, 1), (3, 2)])
def test_estimate_up_over_every_stance_at_once_is_the_stance_loop_bit_for_bit(stances, seed):
    pos, quat = _stepping_take(stances, seed)
    sites = list(SITES)
    s0, s1 = C._stances(pos[:, sites.index("left_foot")], quat[:, sites.index("left_foot")], RATE)
    middles = np.minimum(s1, (s0 + s1) // 2 + 4) - np.maximum(s0, (s0 + s1) // 2 - 3)
    assert s0.size >= min(stances, 3) and set(middles.tolist()) >= ({4, 5, 6, 7} if stances > 30 else set())
    assert _check_up(pos, quat, sites) == "feet"
    # and each turn's terms (a last bit of one would vanish in the sum)
    qs = C._stance_middles(pos[:, 5], quat[:, 5], *C._stances(pos[:, 5], quat[:, 5], RATE))[0]
    terms, n = C._turn_terms(qs)
    assert terms.shape == (2 * n, 3, 3) and (n > 0) == (stances > 1)
    np.testing.assert_array_equal(terms, _turn_terms_loop(qs))


def test_estimate_up_with_no_stance_or_one_keeps_the_prior():
    r = np.random.default_rng(5)
    F, sites = 200, list(SITES)
    # always moving: no stance; then one stance at the start
    pos = np.cumsum(r.normal(0, 0.05, (F, len(SITES), 3)), axis=0)
    quat = Q.normalize(r.normal(size=(F, len(SITES), 4)))
    still = np.arange(F)[:, None, None] < 10
    for p, q, n in ((pos, quat, 0), (np.where(still, pos[:1], pos), np.where(still, quat[:1], quat), 1)):
        assert C._stances(p[:, 5], q[:, 5], RATE)[0].size == n
        assert _check_up(p, q, sites) == "prior"
    s0, s1 = C._stances(pos[:, 5], quat[:, 5], RATE)
    qs, pts = C._stance_middles(pos[:, 5], quat[:, 5], s0, s1)
    assert qs.shape == (0, 4) and pts.shape == (0, 3) and C._turn_terms(qs)[1] == 0


def test_stance_middles_are_each_stances_own_mean_and_median():
    pos, quat = _stepping_take(300, 7)
    s0, s1 = C._stances(pos[:, 6], quat[:, 6], RATE)
    qs, pts = C._stance_middles(pos[:, 6], quat[:, 6], s0, s1)
    for i, (a, b) in enumerate(zip(s0.tolist(), s1.tolist())):
        m = (a + b) // 2
        lo, hi = max(a, m - 3), min(b, m + 4)
        np.testing.assert_array_equal(qs[i], Q.normalize(np.mean(Q.unroll(quat[lo:hi, 6]), axis=0)))
        np.testing.assert_array_equal(pts[i], np.median(pos[lo:hi, 6], axis=0))
