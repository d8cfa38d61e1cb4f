"""Cleaning sensor streams: the device clock, saturation, hemisphere flips,
quaternion signs, spikes, gaps, smoothing.

Input and output are `SensorStreams` (see streams.py: metres, transmitter
frame, orientation (w, x, y, z) of the sensor in the transmitter frame).
Every step counts what it did in a `CleanReport` (a plain dict).

Documented choices (docs/solve.md):
  * device clock: one decoded frame is one measurement period; a host-time
    jump of more than 1.5 periods beyond the running clock inserts the lost
    frames (as invalid) so the output stays on the uniform clock;
  * saturation: a position component within 0.1 % of full scale is a
    saturated sample, treated as missing;
  * hemisphere: a sample whose dot product with the last good sample of the
    same sensor is negative is on the other branch (the device reports -p);
    the branch is carried by a running parity, and the absolute branch of
    each sensor is chosen so the body is whole (every sensor near the hip);
  * spikes: a sample further than `spike_m` (position) or `spike_deg`
    (orientation) from the cubic prediction of its neighbours is removed;
  * gaps: up to `max_fill_s` filled by a monotone cubic (PCHIP) on each
    position coordinate and slerp on orientation; longer gaps are bridged
    the same way (no snapping) and flagged in the report;
  * smoothing: zero-phase Butterworth (order 2, forward-backward, so no lag)
    at `smooth_hz` (default 6 Hz for positions, same for orientations), or off.

How (a 1-hour take is 2.5 M samples): every step works on whole arrays, in
blocks of frames where temporaries would be as big as the take; the
hemisphere step on a sensor-major copy; the spike tests only where they can
fire; PCHIP only on the knots around the gaps. Each shortcut gives the same
numbers, bit for bit, as the plain formula (tests/test_clean_fast.py).
"""
from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np

from .. import quat as Q
from ..take.streams import SensorStreams
from .filters import butter2, odd_extension, pchip, zero_phase, zero_phase_length

# frames per block where a step would otherwise make temporaries of the whole
# take (a loop over blocks, never over frames): 4096 x 7 sensors x 4 doubles
# stay in the CPU cache
BLOCK = 4096


def uniform_clock(s: SensorStreams, report: dict, min_gap_s: float = 0.25) -> SensorStreams:
    """Put frames on the device's uniform clock, inserting lost frames.

    Consecutive frames normally sit one period apart (host stamps jitter, and
    frames of one read chunk share a stamp); a host-time step longer than
    max(min_gap_s, 3 periods) means the data stopped (a stall, an unplugged
    adapter): round(step / period) - 1 invalid frames are inserted there."""
    F = s.frames
    period = 1.0 / s.rate_hz
    report["frames_in"] = F
    report["frames_inserted"] = 0
    if F < 2:
        return s
    t = np.asarray(s.t, dtype=float)
    dt = np.diff(t)
    jump = dt > max(min_gap_s, 3 * period)
    add = np.where(jump, np.rint(dt / period).astype(int) - 1, 0)
    add = np.maximum(add, 0)
    inserted = int(add.sum())
    if inserted == 0:
        return s
    report["frames_inserted"] = inserted
    idx = np.arange(F) + np.concatenate([[0], np.cumsum(add)])
    N = F + inserted
    pos = np.full((N,) + s.pos.shape[1:], np.nan)
    quat = np.full((N,) + s.quat.shape[1:], np.nan)
    valid = np.zeros((N, s.pos.shape[1]), dtype=bool)
    pos[idx] = s.pos
    quat[idx] = s.quat
    valid[idx] = s.valid
    tt = t[0] + np.arange(N) * period
    mk = [(int(idx[min(i, F - 1)]), k, txt) for (i, k, txt) in s.markers]
    return replace(s, t=tt, pos=pos, quat=quat, valid=valid, markers=mk)


def drop_saturated(s: SensorStreams, report: dict) -> np.ndarray:
    bar = s.full_scale_m * (1 - 1e-3)
    sat = np.empty(s.valid.shape, dtype=bool)
    finite = np.empty(s.valid.shape, dtype=bool)
    for b in range(0, s.pos.shape[0], BLOCK):             # blocks: the temporaries stay in cache
        p, q = s.pos[b:b + BLOCK], s.quat[b:b + BLOCK]
        sat[b:b + BLOCK] = _any3(np.abs(p) >= bar)
        finite[b:b + BLOCK] = _all_last(np.isfinite(p)) & _all_last(np.isfinite(q))
    sat &= s.valid
    report["saturated"] = int(sat.sum())
    return s.valid & ~sat & finite


FROZEN_S = 1.0   # a bird repeating its record bit for bit this long has stopped measuring


def frozen_records(pos: np.ndarray, quat: np.ndarray, valid: np.ndarray, rate_hz: float) -> np.ndarray:
    """(F, S) the records of a frozen bird: a bird whose record repeats exactly for FROZEN_S or
    longer while other birds' records change (a real sensor's noise always moves its last bits; a
    bird that stopped measuring repeats, or is repeated by a driver). The first record of a run
    stays (it was measured); where every reporting bird repeats at once (an exactly still
    synthetic hold) nothing is flagged, and a take where that lasts FROZEN_S is noiseless (a
    simulation without noise, whose still joints repeat too): nothing in it is flagged."""
    F, S = valid.shape
    out = np.zeros((F, S), dtype=bool)
    n = max(2, int(round(FROZEN_S * rate_hz)))
    if F <= n:
        return out
    same = np.zeros((F, S), dtype=bool)
    for b in range(1, F, BLOCK):                          # blocks: the temporaries stay in cache
        e = min(F, b + BLOCK)
        same[b:e] = (_all_last(pos[b:e] == pos[b - 1:e - 1]) & _all_last(quat[b:e] == quat[b - 1:e - 1])
                     & valid[b:e] & valid[b - 1:e - 1])
    if not same.any():
        return out
    moving = (valid & ~same).any(axis=1)                  # some bird measured something new
    m = np.concatenate([[0], (~moving & same.any(axis=1)).astype(np.int8), [0]])
    d = np.diff(m)
    if (np.flatnonzero(d == -1) - np.flatnonzero(d == 1)).max(initial=0) >= n - 1:
        return out                                        # a noiseless take
    for k in np.flatnonzero(same.sum(axis=0) >= n - 1):   # few birds: a loop over birds
        m = np.concatenate([[0], same[:, k].astype(np.int8), [0]])
        d = np.diff(m)
        for a, e in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
            if e - a >= n - 1 and moving[a:e].mean() > 0.5:
                out[a:e, k] = True
    return out


def drop_frozen(s: SensorStreams, valid: np.ndarray, report: dict) -> np.ndarray:
    """valid without the records of frozen birds (frozen_records); report["frozen"]: per site,
    the records dropped and the first of them, and report["frozen_sensors"] the sites frozen half the take or more."""
    fz = frozen_records(s.pos, s.quat, valid, s.rate_hz)
    cnt = fz.sum(axis=0)
    report["frozen"] = {s.sites[k]: {"records": int(cnt[k]), "first_frame": int(np.argmax(fz[:, k]))}
                        for k in np.flatnonzero(cnt)}
    report["frozen_sensors"] = [s.sites[k] for k in np.flatnonzero(cnt >= 0.5 * max(1, s.frames))]
    return valid & ~fz if cnt.any() else valid


def _any3(b: np.ndarray) -> np.ndarray:
    """np.any(b, axis=-1) for a last axis of 3 (a reduction over so short an axis is slow)."""
    return b[..., 0] | b[..., 1] | b[..., 2]


def _all_last(b: np.ndarray) -> np.ndarray:
    """np.all(b, axis=-1), written out over the (short) last axis."""
    out = b[..., 0].copy()
    for i in range(1, b.shape[-1]):
        out &= b[..., i]
    return out


def _resumptions(vt: np.ndarray):
    """The valid samples that follow a dropout (including the first valid
    sample of a sensor that starts invalid), from vt (S, F) sensor-major:
    arrays (sensor, frame, last valid frame before it or -1), sensor by sensor
    in time order."""
    k, a, n = _gap_runs_rows(vt)
    i = a + n
    keep = i < vt.shape[1]
    return k[keep], i[keep], a[keep] - 1


def _parity(pos: np.ndarray, valid: np.ndarray):
    """Continuity branch of each sample relative to the first of its stretch.

    A sample whose dot product with the last good sample of the same sensor
    is negative (and that is nearer to minus it) is on the other branch: the
    device reported -p. Returns (sign (F, S) of +-1, flips (F, S) bool,
    segment id (F, S): stretches split by gaps of more than 3 missing
    samples, across which the branch is not carried). See _parity_rows."""
    sign, flip, seg = _parity_rows(_sensor_major(pos), np.ascontiguousarray(valid.T))
    return sign.T, flip.T, seg.T


def _parity_rows(P: np.ndarray, vt: np.ndarray):
    """_parity on sensor-major P (S, F, 3) and vt (S, F); returns (S, F) arrays.

    The last good sample is the frame before except after a dropout, so the
    frames are compared with their neighbour and the few resumptions patched."""
    S, F = vt.shape
    rk, ri, rp = _resumptions(vt)
    first, long = rp < 0, (rp >= 0) & (ri - rp > 4)
    new_seg = np.zeros((S, F), dtype=bool)
    new_seg[:, :1] = vt[:, :1]
    new_seg[rk[first | long], ri[first | long]] = True
    cont = vt & ~new_seg
    flip = np.zeros((S, F), dtype=bool)
    if F > 1:
        dot = np.empty((S, F - 1))                        # frame i + 1 against i
        for b in range(0, F - 1, BLOCK):
            e = min(b + BLOCK, F - 1)
            dot[:, b:e] = _dot3(P[:, b + 1:e + 1], P[:, b:e])
        short = ~(first | long)
        ks, rs, ps = rk[short], ri[short], rp[short]
        dot[ks, rs - 1] = _dot3(P[ks, rs], P[ks, ps])
        # invalid (NaN) compares False; the good sample before is the frame before ...
        fk, fi = np.nonzero(cont[:, 1:] & vt[:, :-1] & (dot < 0))
        _branch_flips(P, flip, fk, fi + 1, fi)
        # ... or the one before a short dropout
        turn = dot[ks, rs - 1] < 0
        _branch_flips(P, flip, ks[turn], rs[turn], ps[turn])
    seg = np.cumsum(new_seg, axis=1)
    return _odd_signs(flip, axis=1), flip, seg


def _branch_flips(P: np.ndarray, flip: np.ndarray, k: np.ndarray, i: np.ndarray, before: np.ndarray) -> None:
    """flip[k, i] = sample (k, i) is nearer to minus the good sample (k, before) than to it."""
    p, q = P[k, i], P[k, before]
    flip[k, i] = Q.norm(p + q) < Q.norm(p - q)


def _odd_signs(flip: np.ndarray, axis: int = 0) -> np.ndarray:
    """-1.0 where an odd number of flips happened up to and including the frame, else 1.0."""
    odd = np.cumsum(flip, axis=axis, dtype=np.int8) & 1   # wraps at 128, parity kept
    return np.where(odd == 1, -1.0, 1.0)


def _dot3(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Dot product over a last axis of 3, summed in order (as np.sum(u * v, axis=-1))."""
    out = u[..., 0] * v[..., 0]
    out += u[..., 1] * v[..., 1]
    out += u[..., 2] * v[..., 2]
    return out


def _seg_flips(seg: np.ndarray, valid: np.ndarray, cost_keep: np.ndarray, cost_flip: np.ndarray):
    """Per stretch, keep the branch where keeping costs less in sum, else flip it.
    Returns the (F,) bool frames to negate (valid frames of flipped stretches),
    or None when no stretch flips. seg (F,) non-decreasing stretch ids."""
    n = int(seg[-1]) + 1 if seg.size else 1
    every = bool(valid.all())
    sv = seg if every else seg[valid]
    ck = np.bincount(sv, weights=_finite(cost_keep if every else cost_keep[valid]), minlength=n)
    cf = np.bincount(sv, weights=_finite(cost_flip if every else cost_flip[valid]), minlength=n)
    flipped = ~(ck <= cf)
    if not flipped.any():
        return None
    return valid & flipped[seg]


def repair_hemisphere(pos: np.ndarray, valid: np.ndarray, sites, report: dict) -> np.ndarray:
    """Undo the device's p -> -p hemisphere flips. pos (F, S, 3) transmitter
    frame (Z down), valid (F, S).

    Continuity gives each sensor's branch up to one sign per stretch; that
    sign is chosen so the body is whole and upright, sensor by sensor, from
    the most decisive evidence: feet below the transmitter (it stands about
    1 m high), the head above it, the hip near head and feet, the chest and
    hands near the hip (a sensor right beside the transmitter is near the
    hip on both branches, so the choice is summed over the whole stretch)."""
    vt = np.ascontiguousarray(valid.T)
    return _frame_major(_repair_rows(_sensor_major(pos), vt, sites, report))


def _repair_rows(P: np.ndarray, vt: np.ndarray, sites, report: dict) -> np.ndarray:
    """repair_hemisphere on a sensor-major (S, F, 3) copy P (changed in place and
    returned) and vt (S, F): each sensor is contiguous."""
    sign, flip, seg = _parity_rows(P, vt)
    P *= sign[:, :, None]
    idx = {s: i for i, s in enumerate(sites)}
    resolved: dict[int, np.ndarray] = {}

    def fix(k, keep_cost, flip_cost):
        neg = _seg_flips(seg[k], vt[k], keep_cost, flip_cost)
        if neg is not None:
            P[k][neg] *= -1.0
        resolved[k] = _ffill(P[k], vt[k]) if vt[k].any() else P[k]

    for name in ("left_foot", "right_foot"):
        if name in idx:
            z = P[idx[name], :, 2]
            fix(idx[name], np.maximum(-z, 0), np.maximum(z, 0))     # feet: z > 0 (below)
    if "head" in idx:
        z = P[idx["head"], :, 2]
        fix(idx["head"], np.maximum(z, 0), np.maximum(-z, 0))       # head: z < 0 (above)

    order = (("hip", ("head", "left_foot", "right_foot"), 1.0),
             ("chest", ("hip", "head"), 0.6),
             ("left_hand", ("hip", "chest", "head"), 0.9),
             ("right_hand", ("hip", "chest", "head"), 0.9))
    for name, refs, reach in order:
        if name not in idx:
            continue
        refs = [idx[r] for r in refs if r in idx and idx[r] in resolved and vt[idx[r]].any()]
        if not refs:
            continue
        k = idx[name]
        fix(k, *_reach_costs(_finite_where(P[k], vt[k]), [resolved[r] for r in refs], reach))
    report["hemisphere_flips"] = int(flip.sum())
    # every stretch starts at a valid sample with its own id: the last id counts them
    report["hemisphere_stretches"] = int(seg[:, -1].sum()) if seg.shape[1] else 0
    return P


def _reach_costs(p: np.ndarray, refs: list, reach: float):
    """Per frame, the (keep, flip) costs of sensor positions p (F, 3) against the
    resolved reference sensors: sum over refs of max(|p - r| - reach, 0), and the
    same for -p (|-p - r| = |p + r|). In blocks of frames that stay in cache."""
    F = p.shape[0]
    keep, flip = np.empty(F), np.empty(F)
    for b in range(0, F, 4 * BLOCK):
        e = min(b + 4 * BLOCK, F)
        pb = p[b:e]
        keep[b:e] = sum(np.maximum(Q.norm(pb - r[b:e]) - reach, 0) for r in refs)
        flip[b:e] = sum(np.maximum(Q.norm(pb + r[b:e]) - reach, 0) for r in refs)
    return keep, flip


def _sensor_major(x: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(F, S, ...) -> a contiguous (S, F, ...) copy, transposed in blocks of frames
    that stay in cache; with valid (F, S), NaN where invalid."""
    out = np.empty((x.shape[1], x.shape[0]) + x.shape[2:])
    for b in range(0, x.shape[0], BLOCK):
        blk = x[b:b + BLOCK]
        if valid is not None:
            blk = np.where(valid[b:b + BLOCK].reshape(blk.shape[:2] + (1,) * (x.ndim - 2)), blk, np.nan)
        out[:, b:b + BLOCK] = blk.swapaxes(0, 1)
    return out


def _frame_major(x: np.ndarray) -> np.ndarray:
    """The inverse of _sensor_major: (S, F, ...) -> a contiguous (F, S, ...) copy."""
    out = np.empty((x.shape[1], x.shape[0]) + x.shape[2:])
    for b in range(0, x.shape[1], BLOCK):
        out[b:b + BLOCK] = x[:, b:b + BLOCK].swapaxes(0, 1)
    return out


def _finite_where(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """What the costs read: np.nan_to_num(x) on the valid rows (x itself when those are finite)."""
    return x if _all_last(np.isfinite(x))[valid].all() else np.nan_to_num(x)


def _ffill(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Invalid samples take the last valid one (before the first: the first valid one).
    A copy; only the invalid samples are gathered (most samples are valid)."""
    out = x.copy()
    good = np.flatnonzero(valid)
    if good.size == 0:
        out[:] = x[0]
    elif good.size < valid.size:
        miss = np.flatnonzero(~valid)
        out[miss] = x[good[np.maximum(np.searchsorted(good, miss) - 1, 0)]]
    return out


def detect_spikes(pos: np.ndarray, quat: np.ndarray, valid: np.ndarray, spike_m: float, spike_deg: float,
                  report: dict) -> np.ndarray:
    """Mark as invalid the short jumps no body makes (1 to 3 samples).

    Position: a run of L <= 3 samples is a spike when every sample of it lies
    more than `spike_m` from the cubic Hermite bridge between the two good
    samples on each side (their positions and velocities), and for L > 1 the
    run is displaced as one (a tracker glitch shifts a short stretch by about
    the same vector). A genuine fast motion stays close to such a bridge: a
    waving hand deviates by ~2 cm over 4 frames at 30 Hz, a kick by < 5 cm.
    Orientation: a sample further than `spike_deg` from both neighbours,
    beyond half the neighbours' own separation.

    Both tests run only where they can fire (see _bent, _within_bounds and
    _orientation_spikes): the few candidates are gathered and tested by the
    formulas above, so the result is that of testing every sample."""
    F = pos.shape[0]
    bad = np.zeros(valid.shape, dtype=bool)
    bent, size = _bent(pos, spike_m)
    cands = [_spike_runs(pos, valid, bent, size, spike_m, L) for L in (1, 2, 3)]
    score, start, length, sensor = (np.concatenate(c) for c in zip(*cands))
    # a spike also bends the bridges of the runs next to it: keep the best
    # explanation, then only runs that do not touch an accepted one
    keep = _best_runs(score, start, length, sensor)
    for off in range(3):
        m = keep & (length > off)
        bad[start[m] + off, sensor[m]] = True
    n_pos = int(bad.sum())
    bad[1:F - 1] |= _orientation_spikes(quat, valid, spike_deg)
    report["spikes"] = int(bad.sum())
    report["spikes_position"] = n_pos
    return valid & ~bad


def _spike_runs(pos: np.ndarray, valid: np.ndarray, bent: np.ndarray | None, size: np.ndarray | None,
                spike_m: float, L: int):
    """The glitch runs of length L (see detect_spikes): arrays (score, start, L, sensor)."""
    F = pos.shape[0]
    empty = (np.zeros(0), np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp))
    if F - L - 3 <= 0:
        return empty
    a, k = np.nonzero(_bent_windows(valid, bent, L))
    if size is not None:
        a, k = _within_bounds(pos, size, a, k, L, spike_m)
    a += 2
    # all valid, so finite (unless the caller's valid samples are not)
    w = _finite(pos[a[:, None] + np.arange(-2, L + 2), k[:, None]])
    cond, mag_min = _bridge_test(w, L, spike_m)
    return mag_min[cond], a[cond], np.full(int(cond.sum()), L, dtype=np.intp), k[cond]


SPIKE_BOUND = 2.0


def _bent(pos: np.ndarray, spike_m: float):
    """(F - 2, S) bool for centres 1 .. F-2: a second difference of at least
    spike_m / SPIKE_BOUND (or not finite); and the squared sizes of the
    second differences (F - 2, S), for _within_bounds. (None, None): test
    every window.

    The Hermite bridge is exact on a straight line, so a sample's distance
    from it is a fixed combination of the window's second differences, at
    most 1.19 times the largest of them (L = 3; 0.75 for L = 1;
    test_clean_fast checks SPIKE_BOUND against it). A run further than
    spike_m from its bridge therefore needs such a second difference in its
    window; elsewhere the test cannot fire. SPIKE_BOUND = inf turns both
    shortcuts off."""
    if not spike_m > 0 or pos.shape[0] < 3:
        return None, None
    n = pos.shape[0] - 2
    bent = np.empty((n,) + pos.shape[1:-1], dtype=bool)
    sq = np.empty((n,) + pos.shape[1:-1])
    bar = (spike_m / SPIKE_BOUND) ** 2
    for b in range(0, n, BLOCK):                           # blocks: the temporaries stay in cache
        e = min(b + BLOCK, n)
        d2 = pos[b + 2:e + 2] - 2.0 * pos[b + 1:e + 1] + pos[b:e]
        sq[b:e] = np.einsum("...i,...i->...", d2, d2)
        bent[b:e] = ~(sq[b:e] < bar)                       # NaN: test it
    return bent, (sq if np.isfinite(SPIKE_BOUND) else None)


def _bent_windows(valid: np.ndarray, bent: np.ndarray | None, L: int) -> np.ndarray:
    """(F - L - 3, S) bool over run starts a = 2 .. F-L-2: the windows a-2 .. a+L+1
    that are all valid and hold a bent centre (a-1 .. a+L; see _bent)."""
    n = valid.shape[0] - L - 3
    ok = valid[:n].copy()
    for j in range(1, L + 4):
        ok &= valid[j:j + n]
    if bent is None:
        return ok
    near = bent[:n].copy()
    for j in range(1, L + 2):
        near |= bent[j:j + n]
    return ok & near


@functools.lru_cache(maxsize=None)
def _bridge_gains(L: int) -> np.ndarray:
    """(L, L + 2): |g_ij| where the distance of run sample i from the Hermite
    bridge of _bridge_test is sum_j g_ij D_j, D_j the window's second
    differences at centres a-1 .. a+L (the bridge is exact on a straight
    line, so the distance is such a combination: solved for here)."""
    n, T = L + 4, L + 1.0
    D = np.zeros((n - 2, n))
    for m in range(n - 2):
        D[m, m:m + 3] = (1.0, -2.0, 1.0)
    out = np.empty((L, n - 2))
    for i in range(1, L + 1):
        s = i / T
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        c = np.zeros(n)                                    # the distance as weights of the window's samples
        c[1 + i] += 1.0
        c[1] -= h00 + h10 * T
        c[0] += h10 * T
        c[L + 2] -= h01 - h11 * T
        c[L + 3] -= h11 * T
        out[i - 1] = np.abs(np.linalg.lstsq(D.T, c, rcond=None)[0])
    return out


# slack of the bounds below against the rounding of the bridge test (positions are metres)
BOUND_RTOL, BOUND_ATOL = 1e-9, 1e-9


def _within_bounds(pos: np.ndarray, sq: np.ndarray, a: np.ndarray, k: np.ndarray, L: int, spike_m: float):
    """Of the candidate windows (first frame a, sensor k), those where the
    bridge test can fire. Every sample of a glitch run lies further than
    spike_m + 0.25 |change of velocity| (the bar of _bridge_test) from the
    bridge, and sample i's distance is at most sum_j g_ij |D_j| (the
    triangle inequality; _bridge_gains; sq (F - 2, S) the squared |D| at
    centres 1 .. F-2). The cheap bound first, then the bar where it passes;
    a bound that is not finite keeps the window."""
    if a.size == 0:
        return a, k
    S = sq.shape[1]
    flat, at = sq.reshape(-1), a * S + k                  # 1-d gathers: several times faster than 2-d
    size = [np.sqrt(flat.take(at + j * S)) for j in range(L + 2)]
    least = None
    for g in _bridge_gains(L):
        ub = g[0] * size[0]
        for j in range(1, L + 2):
            ub += g[j] * size[j]
        least = ub if least is None else np.minimum(least, ub, out=least)
    least = least * (1 + BOUND_RTOL) + BOUND_ATOL
    keep = np.nonzero(~(least <= spike_m))[0]
    a, k, least = a[keep], k[keep], least[keep]
    turn = Q.norm((pos[a + L + 3, k] - pos[a + L + 2, k]) - (pos[a + 1, k] - pos[a, k]))
    keep = ~(least <= spike_m + 0.25 * turn * (1 - BOUND_RTOL))
    return a[keep], k[keep]


def _bridge_test(w: np.ndarray, L: int, spike_m: float):
    """Windows w (n, L + 4, 3): two good samples, the run of L, two good samples.
    Returns (is a glitch run (n,), its smallest distance from the bridge (n,))."""
    pm2, pm1 = w[:, 0], w[:, 1]
    pp1, pp2 = w[:, L + 2], w[:, L + 3]
    T = L + 1.0
    v0 = (pm1 - pm2) * T
    v1 = (pp2 - pp1) * T
    devs = []
    for i in range(1, L + 1):
        s = i / T
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        bridge = h00 * pm1 + h10 * v0 + h01 * pp1 + h11 * v1
        devs.append(w[:, i + 1] - bridge)
    mags = [Q.norm(d) for d in devs]
    mag_min = mags[0] if L == 1 else np.minimum.reduce(mags)
    # the bridge is less sure across a sharp change of velocity: widen the bar there
    thr = spike_m + 0.25 * Q.norm(v1 - v0) / T
    cond = mag_min > thr
    if L > 1 and cond.any():
        mean = sum(devs) / L
        spread = np.maximum.reduce([Q.norm(d - mean) for d in devs])
        cond &= spread < 0.35 * Q.norm(mean)
    return cond, mag_min


def _best_runs(score: np.ndarray, start: np.ndarray, length: np.ndarray, sensor: np.ndarray) -> np.ndarray:
    """Which candidate runs are kept: best score first (ties: later start, longer,
    higher sensor), a run is dropped when it or a sample beside it belongs to a
    kept run. The greedy pass done in rounds: a run better than every live run
    it touches is kept, and the runs it touches die."""
    n = score.size
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    rank = np.empty(n, dtype=np.intp)
    rank[np.lexsort((sensor, length, start, score))[::-1]] = np.arange(n)
    i, j = _touching_runs(start, length, sensor)
    alive = np.ones(n, dtype=bool)
    while alive.any():
        blocked = np.zeros(n, dtype=bool)
        m = alive[i] & alive[j] & (rank[j] < rank[i])
        blocked[i[m]] = True
        won = alive & ~blocked
        keep |= won
        alive &= ~won
        alive[i[won[j]]] = False
    return keep


def _touching_runs(start: np.ndarray, length: np.ndarray, sensor: np.ndarray):
    """All ordered pairs (i, j), i != j, of runs on one sensor whose spans
    start-1 .. start+length overlap (their starts are at most 4 apart)."""
    order = np.lexsort((start, sensor))
    a, k = start[order], sensor[order]
    pi, pj = [], []
    d = 1
    while d < order.size:
        close = (k[d:] == k[:-d]) & (a[d:] - a[:-d] <= 4)
        if not close.any():
            break
        x, y = order[:-d][close], order[d:][close]
        hit = (start[x] - start[y] < length[y] + 2) & (start[y] - start[x] < length[x] + 2)
        pi += [x[hit], y[hit]]
        pj += [y[hit], x[hit]]
        d += 1
    if not pi:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    return np.concatenate(pi), np.concatenate(pj)


TURN_MARGIN = 0.9


def _orientation_spikes(quat: np.ndarray, valid: np.ndarray, spike_deg: float) -> np.ndarray:
    """(F - 2, S) bool for frames 1 .. F-2: a valid sample between two valid ones,
    further than spike_deg from both beyond half their own separation.

    The test needs both neighbours more than spike_deg away, so it runs only
    where both adjacent angles exceed TURN_MARGIN * spike_deg (a bare dot product)."""
    F = quat.shape[0]
    out = np.zeros((max(F - 2, 0),) + valid.shape[1:], dtype=bool)
    if F < 3:
        return out
    okq = valid[1:-1] & valid[:-2] & valid[2:]
    if spike_deg > 0:
        bar = np.cos(np.radians(TURN_MARGIN * spike_deg) / 2)
        far = np.empty((F - 1,) + valid.shape[1:], dtype=bool)        # frame i+1 against i
        for b in range(0, F - 1, BLOCK):
            e = min(b + BLOCK, F - 1)
            far[b:e] = ~(np.abs(np.einsum("...i,...i->...", quat[b + 1:e + 1], quat[b:e])) >= bar)   # NaN: test it
        okq &= far[:-1] & far[1:]
    i, k = np.nonzero(okq)
    q, qm, qn = (np.nan_to_num(quat[i + o, k]) for o in (1, 0, 2))
    d_prev = np.degrees(Q.angle_between(q, qm))
    d_next = np.degrees(Q.angle_between(q, qn))
    span = np.degrees(Q.angle_between(qm, qn))
    out[i, k] = np.minimum(d_prev, d_next) - 0.5 * span > spike_deg
    return out


def fill_gaps(pos: np.ndarray, quat: np.ndarray, valid: np.ndarray, rate_hz: float, max_fill_s: float,
              report: dict):
    """Fill invalid samples: PCHIP per position coordinate, slerp for orientation.

    Returns filled pos, quat, and a (F, S) bool mask of samples in gaps longer
    than max_fill_s (bridged but flagged)."""
    pos, quat = pos.copy(), quat.copy()
    return pos, quat, _fill_in_place(pos, quat, valid, rate_hz, max_fill_s, report)


def _fill_in_place(pos: np.ndarray, quat: np.ndarray, valid: np.ndarray, rate_hz: float, max_fill_s: float,
                   report: dict) -> np.ndarray:
    """fill_gaps writing into pos and quat; returns the long-gap mask."""
    F, S, _ = pos.shape
    filled = 0
    for k in range(S):
        v = valid[:, k]
        nv = int(v.sum())
        if nv == 0:
            continue
        if nv == F:
            continue
        good = np.nonzero(v)[0]
        miss = np.nonzero(~v)[0]
        filled += miss.size
        inner = miss[(miss > good[0]) & (miss < good[-1])]
        if nv >= 2 and inner.size:
            pos[inner, k] = _pchip_at(good, pos[:, k], inner)
        # before the first / after the last valid sample: hold
        before = miss[miss < good[0]]
        after = miss[miss > good[-1]]
        pos[before, k] = pos[good[0], k]
        pos[after, k] = pos[good[-1], k]
        # orientation slerp between the neighbouring valid samples
        prev = np.searchsorted(good, miss) - 1
        nxt = prev + 1
        pi = good[np.clip(prev, 0, nv - 1)]
        ni = good[np.clip(nxt, 0, nv - 1)]
        span = np.maximum(ni - pi, 1)
        frac = np.clip((miss - pi) / span, 0.0, 1.0)
        frac = np.where(prev < 0, 1.0, np.where(nxt >= nv, 0.0, frac))
        quat[miss, k] = Q.slerp(quat[pi, k], quat[ni, k], frac)
    sensor, start, length = _gap_runs(valid)
    counted = np.any(valid, axis=0)[sensor]              # a dead sensor has no gaps, it is dead
    sensor, start, length = sensor[counted], start[counted], length[counted]
    long = length / rate_hz > max_fill_s
    long_gap = _mark_runs(valid.shape, sensor[long], start[long], length[long])
    report["filled_records"] = int(filled)
    report["gaps"] = int(start.size)
    report["long_gaps"] = [dict(sensor=int(k), frame=int(a), frames=int(n))
                           for k, a, n in zip(sensor[long], start[long], length[long])]
    report["longest_gap_frames"] = int(length.max()) if length.size else 0
    return long_gap


def _pchip_at(good: np.ndarray, y: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """The PCHIP through the good frames' values (filters.pchip; scipy's
    PchipInterpolator(good, y[good], axis=0)(xi)) at frames xi strictly inside
    the range of the (sorted) good frames.

    A PCHIP piece between two knots depends on those two knots and one more on
    each side (the slopes at a knot come from its neighbours; at the ends, from
    the two next knots), so only the knots around the pieces xi falls in are
    given to it: the same numbers, without the derivatives of every knot of a
    long take."""
    piece = np.searchsorted(good, xi) - 1
    around = np.sort(np.clip(piece[:, None] + np.arange(-1, 3), 0, good.size - 1), axis=None)
    knots = good[around[np.concatenate([[True], around[1:] != around[:-1]])]]   # np.unique (without numpy.ma)
    return pchip(knots, y[knots], xi)


def _gap_runs(valid: np.ndarray):
    """The runs of invalid samples of valid (F, S), sensor by sensor, in time
    order: arrays (sensor, first frame, length)."""
    return _gap_runs_rows(valid.T)


def _gap_runs_rows(vt: np.ndarray):
    """_gap_runs of a sensor-major vt (S, F)."""
    first = ~vt
    last = first.copy()
    first[:, 1:] &= vt[:, :-1]
    last[:, :-1] &= vt[:, 1:]
    k, a = np.nonzero(first)
    _, b = np.nonzero(last)
    return k, a, b + 1 - a


def _mark_runs(shape, sensor: np.ndarray, start: np.ndarray, length: np.ndarray) -> np.ndarray:
    """(F, S) bool, True over the given runs."""
    mark = np.zeros(shape, dtype=bool)
    n = int(length.sum())
    if n:
        offset = np.arange(n) - np.repeat(np.cumsum(length) - length, length)
        mark[np.repeat(start, length) + offset, np.repeat(sensor, length)] = True
    return mark


def lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float | None, axis: int = 0) -> np.ndarray:
    """Zero-phase Butterworth low-pass (order 2, applied forward and back;
    filters.butter2, filters.zero_phase), the ends extended by odd
    reflection over up to 45 samples. Off for no cutoff, a cutoff at or above
    half the rate, or fewer than 16 samples."""
    if cutoff_hz is None or cutoff_hz <= 0 or cutoff_hz >= 0.5 * rate_hz or x.shape[axis] < 16:
        return x
    return np.moveaxis(_lowpass_frames([np.moveaxis(x, axis, 0)], rate_hz, cutoff_hz)[0], 0, axis)


def _lowpass_frames(arrays: list, rate_hz: float, cutoff_hz: float | None) -> list:
    """lowpass(a, rate_hz, cutoff_hz) along the frames of each (F, ...) array.

    A few channels at a time (a block of rows small enough to be reused from
    the heap, not fresh pages) are read as (channels, frames) rows straight
    from the frame-major arrays and filtered (filters.zero_phase) into one
    (channels, samples) array. The results are views of its rows."""
    F = arrays[0].shape[0]
    if cutoff_hz is None or cutoff_hz <= 0 or cutoff_hz >= 0.5 * rate_hz or F < 16:
        return list(arrays)
    b, a = butter2(cutoff_hz, rate_hz)
    n = min(F - 1, 3 * 15)
    M, off = zero_phase_length(F, n)
    width = [int(np.prod(arr.shape[1:])) for arr in arrays]
    y = np.empty((sum(width), M))
    r = 0
    for arr, c in zip(arrays, width):
        x = arr.reshape(F, c).T                           # (channels, frames) view
        for j in range(0, c, LOWPASS_ROWS):
            rows = x[j:j + LOWPASS_ROWS]
            zero_phase(rows, n, b, a, y[r + j:r + j + rows.shape[0]])
        r += c
    out, r = [], 0
    for arr, c in zip(arrays, width):
        out.append(np.moveaxis(y[r:r + c, off:off + F].reshape(arr.shape[1:] + (F,)), -1, 0))
        r += c
    return out


LOWPASS_ROWS = 7        # 7 rows of a 1-hour take at 100 Hz: 20 MB, under glibc's 32 MB mmap threshold
_odd_extension_rows = odd_extension     # (rows, frames), any layout: the rows zero_phase filters


def clean(s: SensorStreams, *, smooth_hz: float | None = 6.0, max_fill_s: float = 0.5,
          spike_m: float = 0.045, spike_deg: float = 25.0, report: dict | None = None, hemisphere: bool = True):
    """The whole cleaning chain. Returns (cleaned SensorStreams with every
    sample valid and filled, report dict, long-gap mask (F, S)).
    hemisphere=False: each stretch keeps the branch of its first sample (continuity only, no
    use of the sites' names: for a take whose sites are not known yet)."""
    report = {} if report is None else report
    s = uniform_clock(s, report)
    valid = drop_frozen(s, drop_saturated(s, report), report)
    report["missing_records"] = int((~s.valid).sum())
    vt = np.ascontiguousarray(valid.T)
    pos = _frame_major(_repair_rows(_sensor_major(s.pos, valid), vt, list(s.sites) if hemisphere else [],
                                    report))   # invalid: NaN
    quat = _sign_continuous(s.quat, valid)                 # invalid samples: NaN
    valid = detect_spikes(pos, quat, valid, spike_m, spike_deg, report)
    long_gap = _fill_in_place(pos, quat, valid, s.rate_hz, max_fill_s, report)   # both are our own copies
    dead = ~np.any(valid, axis=0)
    report["dead_sensors"] = [s.sites[k] for k in np.nonzero(dead)[0]]
    quat = _unroll_finite(quat)
    pos = _finite(pos)
    if smooth_hz:
        pos, quat = _lowpass_frames([pos, quat], s.rate_hz, smooth_hz)
        quat = Q.normalize(quat)
    report["smooth_hz"] = smooth_hz
    np.add(quat, 0.0, out=quat)                            # -0.0 -> 0.0 (quat is our own array)
    out = replace(s, pos=pos, quat=_normalize_in_place(quat), valid=np.ones_like(valid))
    return out, report, long_gap


def _sign_continuous(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Quaternion sign continuity over the valid samples (q and -q are one
    rotation): each valid sample's sign follows the last valid one before it.
    The same as unrolling the forward-filled sequence (Q.unroll), whose filled
    samples never flip; invalid samples come back NaN."""
    F = q.shape[0]
    if F < 2:
        return np.where(valid[..., None], q, np.nan)
    d = np.einsum("...i,...i->...", q[1:], q[:-1])        # frame i + 1 against i
    rk, ri, rp = _resumptions(valid.T)
    has = rp >= 0
    d[ri[~has] - 1, rk[~has]] = 0.0                       # nothing before it: no flip
    d[ri[has] - 1, rk[has]] = np.einsum("...i,...i->...", q[ri[has], rk[has]], q[rp[has], rk[has]])
    sign = np.ones(valid.shape)
    sign[1:] = _odd_signs((d < 0) & valid[1:])
    return q * np.where(valid, sign, np.nan)[..., None]


def _unroll(q: np.ndarray) -> np.ndarray:
    """Q.unroll along the frames (sign-continuous sequence), as one multiply."""
    if q.shape[0] < 2:
        return np.array(q, dtype=float)
    sign = np.ones(q.shape[:-1])
    sign[1:] = _odd_signs(np.einsum("...i,...i->...", q[1:], q[:-1]) < 0)
    return q * sign[..., None]


def _unroll_finite(q: np.ndarray) -> np.ndarray:
    """_unroll(np.nan_to_num(q)), in place (q is overwritten). A non-finite
    component makes the dot product of each pair it is in non-finite, so
    finite dot products (the ones the unroll needs) show that q needs no
    nan_to_num."""
    if q.shape[0] < 2:
        return _unroll(_finite(q))
    d = np.einsum("...i,...i->...", q[1:], q[:-1])
    if not np.isfinite(d).all():
        q = np.nan_to_num(q)
        d = np.einsum("...i,...i->...", q[1:], q[:-1])
    sign = np.ones(q.shape[:-1])
    sign[1:] = _odd_signs(d < 0)
    return np.multiply(q, sign[..., None], out=q)


def _normalize_in_place(q: np.ndarray) -> np.ndarray:
    """Q.normalize(q) written into q (the same operations, so the same numbers)."""
    n = np.sqrt(np.einsum("...i,...i->...", q, q))[..., None]
    return np.divide(q, np.where(n > 0, n, 1.0), out=q)


def _finite(x: np.ndarray) -> np.ndarray:
    """np.nan_to_num(x), without the copy when x is already finite."""
    return x if np.isfinite(x).all() else np.nan_to_num(x)
