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
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.signal import butter, sosfiltfilt

from . import quat as Q
from .streams import SensorStreams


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
    fs = s.full_scale_m
    sat = _any3(np.abs(s.pos) >= fs * (1 - 1e-3)) & s.valid
    report["saturated"] = int(sat.sum())
    return s.valid & ~sat & _all_last(np.isfinite(s.pos)) & _all_last(np.isfinite(s.quat))


def _any3(b: np.ndarray) -> np.ndarray:
    """np.any(b, axis=-1) for a last axis of 3 (a reduction over so short an axis is slow)."""
    return b[..., 0] | b[..., 1] | b[..., 2]


def _all_last(b: np.ndarray) -> np.ndarray:
    """np.all(b, axis=-1), written out over the (short) last axis."""
    out = b[..., 0].copy()
    for i in range(1, b.shape[-1]):
        out &= b[..., i]
    return out


def _last_valid_index(valid: np.ndarray) -> np.ndarray:
    """For each (frame, sensor), the index of the last valid frame strictly before it (-1: none)."""
    F = valid.shape[0]
    idx = np.where(valid, np.arange(F)[:, None], -1)
    prev = np.maximum.accumulate(idx, axis=0)
    out = np.full_like(prev, -1)
    out[1:] = prev[:-1]
    return out


def _parity(pos: np.ndarray, valid: np.ndarray):
    """Continuity branch of each sample relative to the first of its stretch.

    A sample whose dot product with the last good sample of the same sensor
    is negative (and that is nearer to minus it) is on the other branch: the
    device reported -p. Returns (sign (F, S) of +-1, flips (F, S) bool,
    segment id (F, S): stretches split by gaps of more than 3 missing
    samples, across which the branch is not carried)."""
    F, S, _ = pos.shape
    prev = _last_valid_index(valid)
    has_prev = prev >= 0
    gap = np.arange(F)[:, None] - prev
    new_seg = valid & (~has_prev | (gap > 4))
    pp = _previous_good(pos, valid, prev)
    # only samples that follow a good one in their stretch can flip; NaN (invalid) compares False
    cont = valid & ~new_seg
    dot = _dot3(pos, pp)
    fi, fk = np.nonzero(cont & (dot < 0))
    p, q = pos[fi, fk], pp[fi, fk]
    flip = np.zeros((F, S), dtype=bool)
    flip[fi, fk] = Q.norm(p + q) < Q.norm(p - q)
    parity = np.cumsum(flip, axis=0) % 2
    seg = np.cumsum(new_seg, axis=0)
    return np.where(parity == 1, -1.0, 1.0), flip, seg


def _dot3(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Dot product over a last axis of 3, summed in order (as np.sum(u * v, axis=-1))."""
    out = u[..., 0] * v[..., 0]
    out += u[..., 1] * v[..., 1]
    out += u[..., 2] * v[..., 2]
    return out


def _previous_good(x: np.ndarray, valid: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """x at the last valid frame before each frame (`prev` from _last_valid_index),
    NaN where there is none. Mostly the frame before: shift, then patch the rest."""
    out = np.empty_like(x)
    out[:1] = np.nan
    out[1:] = x[:-1]
    fi, fk = np.nonzero(~valid[:-1])
    pi = prev[fi + 1, fk]
    out[fi + 1, fk] = np.where((pi >= 0)[:, None], x[np.maximum(pi, 0), fk], np.nan)
    return out


def _seg_choose(seg: np.ndarray, valid: np.ndarray, cost_keep: np.ndarray, cost_flip: np.ndarray) -> np.ndarray:
    """Per stretch, +1 where keeping the branch costs less in sum, else -1 (per frame)."""
    n = int(seg.max()) + 1 if seg.size else 1
    ck = np.bincount(seg[valid], weights=np.nan_to_num(cost_keep[valid]), minlength=n)
    cf = np.bincount(seg[valid], weights=np.nan_to_num(cost_flip[valid]), minlength=n)
    choice = np.where(ck <= cf, 1.0, -1.0)
    return np.where(valid, choice[seg], 1.0)


def repair_hemisphere(pos: np.ndarray, valid: np.ndarray, sites, report: dict) -> np.ndarray:
    """Undo the device's p -> -p hemisphere flips. pos (F, S, 3) transmitter
    frame (Z down), valid (F, S).

    Continuity gives each sensor's branch up to one sign per stretch; that
    sign is chosen so the body is whole and upright, sensor by sensor, from
    the most decisive evidence: feet below the transmitter (it stands about
    1 m high), the head above it, the hip near head and feet, the chest and
    hands near the hip (a sensor right beside the transmitter is near the
    hip on both branches, so the choice is summed over the whole stretch)."""
    sign, flip, seg = _parity(pos, valid)
    out = pos * sign[:, :, None]
    idx = {s: i for i, s in enumerate(sites)}
    resolved: dict[int, np.ndarray] = {}

    def fix(k, keep_cost, flip_cost):
        g = _seg_choose(seg[:, k], valid[:, k], keep_cost, flip_cost)
        if np.any(g < 0):
            out[:, k] *= g[:, None]
        resolved[k] = _ffill(out[:, k], valid[:, k]) if np.any(valid[:, k]) else out[:, k]

    for name in ("left_foot", "right_foot"):
        if name in idx:
            z = out[:, idx[name], 2]
            fix(idx[name], np.maximum(-z, 0), np.maximum(z, 0))     # feet: z > 0 (below)
    if "head" in idx:
        z = out[:, idx["head"], 2]
        fix(idx["head"], np.maximum(z, 0), np.maximum(-z, 0))       # head: z < 0 (above)

    order = (("hip", ("head", "left_foot", "right_foot"), 1.0),
             ("chest", ("hip", "head"), 0.6),
             ("left_hand", ("hip", "chest", "head"), 0.9),
             ("right_hand", ("hip", "chest", "head"), 0.9))
    for name, refs, reach in order:
        if name not in idx:
            continue
        refs = [idx[r] for r in refs if r in idx and idx[r] in resolved and np.any(valid[:, idx[r]])]
        if not refs:
            continue
        k = idx[name]
        p = np.nan_to_num(out[:, k])
        ck = sum(np.maximum(Q.norm(p - resolved[r]) - reach, 0) for r in refs)
        cf = sum(np.maximum(Q.norm(p + resolved[r]) - reach, 0) for r in refs)   # |-p - r| = |p + r|
        fix(k, ck, cf)
    report["hemisphere_flips"] = int(flip.sum())
    # every stretch starts at a valid sample with its own id: the last id counts them
    report["hemisphere_stretches"] = int(seg[-1].sum()) if len(seg) else 0
    return out


def _ffill(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Invalid samples take the last valid one (before the first: the first valid one).
    A copy; only the invalid samples are gathered (most samples are valid)."""
    miss = np.nonzero(~valid)[0]
    out = x.copy()
    if miss.size == 0:
        return out
    last = np.maximum.accumulate(np.where(valid, np.arange(x.shape[0]), -1))[miss]
    out[miss] = x[np.where(last < 0, np.argmax(valid), last)]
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
    beyond half the neighbours' own separation."""
    F = pos.shape[0]
    bad = np.zeros(valid.shape, dtype=bool)
    cands = []
    # in blocks (with a margin) so the arrays stay in cache; candidates keep global indices
    for a in range(0, F, SPIKE_BLOCK):
        lo, hi = max(0, a - 4), min(F, a + SPIKE_BLOCK + 4)
        for c in _spike_candidates(np.nan_to_num(pos[lo:hi]), valid[lo:hi], spike_m):
            start = c[1] + lo
            if a <= start < a + SPIKE_BLOCK:
                cands.append((c[0], start, c[2], c[3]))
    # a spike also bends the bridges of the runs next to it: keep the best
    # explanation, then only runs that do not touch an accepted one
    cands.sort(reverse=True)
    taken = np.zeros(valid.shape, dtype=bool)
    for sc, a, L, k in cands:
        lo, hi = max(0, a - 1), min(F, a + L + 1)
        if taken[lo:hi, k].any():
            continue
        taken[lo:hi, k] = True
        bad[a:a + L, k] = True
    n_pos = int(bad.sum())
    for a in range(1, F - 1, SPIKE_BLOCK):
        b = min(F - 1, a + SPIKE_BLOCK)
        q = np.nan_to_num(quat[a - 1:b + 1])
        d_prev = np.degrees(Q.angle_between(q[1:-1], q[:-2]))
        d_next = np.degrees(Q.angle_between(q[1:-1], q[2:]))
        span = np.degrees(Q.angle_between(q[:-2], q[2:]))
        okq = valid[a:b] & valid[a - 1:b - 1] & valid[a + 1:b + 1]
        bad[a:b] |= okq & (np.minimum(d_prev, d_next) - 0.5 * span > spike_deg)

    report["spikes"] = int(bad.sum())
    report["spikes_position"] = n_pos
    return valid & ~bad


SPIKE_BLOCK = 8192


def _spike_candidates(p: np.ndarray, valid: np.ndarray, spike_m: float) -> list:
    """Candidate glitch runs (score, start, length, sensor) in one window (see detect_spikes)."""
    F = p.shape[0]
    cands = []
    for L in (1, 2, 3):
        n = F - L - 3          # starts a = 2 .. F-L-2
        if n <= 0:
            continue
        a0 = 2
        pm2, pm1 = p[a0 - 2:a0 - 2 + n], p[a0 - 1:a0 - 1 + n]
        pp1, pp2 = p[a0 + L:a0 + L + n], p[a0 + L + 1:a0 + L + 1 + n]
        ok = (valid[a0 - 2:a0 - 2 + n] & valid[a0 - 1:a0 - 1 + n] & valid[a0 + L:a0 + L + n]
              & valid[a0 + L + 1:a0 + L + 1 + n])
        T = L + 1.0
        v0 = (pm1 - pm2) * T
        v1 = (pp2 - pp1) * T
        devs = []
        for i in range(1, L + 1):
            s = i / T
            h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
            bridge = h00 * pm1 + h10 * v0 + h01 * pp1 + h11 * v1
            ok &= valid[a0 + i - 1:a0 + i - 1 + n]
            devs.append(p[a0 + i - 1:a0 + i - 1 + n] - bridge)
        mags = [Q.norm(d) for d in devs]           # each (n, S)
        mag_min = mags[0] if L == 1 else np.minimum.reduce(mags)
        # the bridge is less sure across a sharp change of velocity: widen the bar there
        thr = spike_m + 0.25 * Q.norm(v1 - v0) / T
        cond = ok & (mag_min > thr)
        if L > 1 and cond.any():
            mean = sum(devs) / L
            spread = np.maximum.reduce([Q.norm(d - mean) for d in devs])
            cond &= spread < 0.35 * Q.norm(mean)
        for a, k in np.argwhere(cond):
            cands.append((float(mag_min[a, k]), int(a + a0), L, int(k)))
    return cands


def fill_gaps(pos: np.ndarray, quat: np.ndarray, valid: np.ndarray, rate_hz: float, max_fill_s: float,
              report: dict):
    """Fill invalid samples: PCHIP per position coordinate, slerp for orientation.

    Returns filled pos, quat, and a (F, S) bool mask of samples in gaps longer
    than max_fill_s (bridged but flagged)."""
    F, S, _ = pos.shape
    pos = pos.copy()
    quat = quat.copy()
    long_gap = np.zeros((F, S), dtype=bool)
    filled = 0
    gaps = []
    t = np.arange(F, dtype=float)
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
        if nv >= 2:
            pos[miss, k] = PchipInterpolator(good, pos[good, k], axis=0, extrapolate=False)(t[miss])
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
        # gap lengths
        edges = np.diff(np.concatenate([[0], (~v).astype(int), [0]]))
        starts = np.nonzero(edges == 1)[0]
        ends = np.nonzero(edges == -1)[0]
        for a, b in zip(starts, ends):
            gaps.append((k, int(a), int(b - a)))
            if (b - a) / rate_hz > max_fill_s:
                long_gap[a:b, k] = True
    report["filled_records"] = int(filled)
    report["gaps"] = len(gaps)
    report["long_gaps"] = [dict(sensor=int(k), frame=a, frames=n) for (k, a, n) in gaps if n / rate_hz > max_fill_s]
    report["longest_gap_frames"] = max((n for (_, _, n) in gaps), default=0)
    return pos, quat, long_gap


def lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float | None, axis: int = 0) -> np.ndarray:
    """Zero-phase Butterworth low-pass (order 2, applied forward and back)."""
    if cutoff_hz is None or cutoff_hz <= 0 or cutoff_hz >= 0.5 * rate_hz or x.shape[axis] < 16:
        return x
    sos = butter(2, cutoff_hz / (0.5 * rate_hz), output="sos")
    return sosfiltfilt(sos, x, axis=axis, padtype="odd", padlen=min(x.shape[axis] - 1, 3 * 15))


def clean(s: SensorStreams, *, smooth_hz: float | None = 6.0, max_fill_s: float = 0.5,
          spike_m: float = 0.045, spike_deg: float = 25.0, report: dict | None = None):
    """The whole cleaning chain. Returns (cleaned SensorStreams with every
    sample valid and filled, report dict, long-gap mask (F, S))."""
    report = {} if report is None else report
    s = uniform_clock(s, report)
    valid = drop_saturated(s, report)
    report["missing_records"] = int((~s.valid).sum())
    pos = np.where(valid[..., None], s.pos, np.nan)
    quat = np.where(valid[..., None], s.quat, np.nan)
    pos = repair_hemisphere(pos, valid, list(s.sites), report)
    quat = _sign_continuous(quat, valid)
    valid = detect_spikes(pos, quat, valid, spike_m, spike_deg, report)
    pos, quat, long_gap = fill_gaps(pos, quat, valid, s.rate_hz, max_fill_s, report)
    dead = ~np.any(valid, axis=0)
    report["dead_sensors"] = [s.sites[k] for k in np.nonzero(dead)[0]]
    quat = _unroll(_finite(quat))
    pos = _finite(pos)
    if smooth_hz:
        pos = lowpass(pos, s.rate_hz, smooth_hz)
        quat = Q.normalize(lowpass(quat, s.rate_hz, smooth_hz))
    report["smooth_hz"] = smooth_hz
    out = replace(s, pos=pos, quat=Q.normalize(quat + 0.0), valid=np.ones_like(valid))
    return out, report, long_gap


def _sign_continuous(q: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Quaternion sign continuity over the valid samples (q and -q are one
    rotation): each valid sample's sign follows the last valid one before it.
    The same as unrolling the forward-filled sequence (Q.unroll), whose filled
    samples never flip; invalid samples come back NaN."""
    F = q.shape[0]
    out = np.where(valid[..., None], q, np.nan)
    if F < 2:
        return out
    prev = _last_valid_index(valid)
    d = np.einsum("...i,...i->...", out[1:], _previous_good(out, valid, prev)[1:])
    return _flip_where(out, (d < 0) & valid[1:] & (prev[1:] >= 0))


def _unroll(q: np.ndarray) -> np.ndarray:
    """Q.unroll along the frames (sign-continuous sequence), as one multiply."""
    if q.shape[0] < 2:
        return np.array(q, dtype=float)
    return _flip_where(q, np.einsum("...i,...i->...", q[1:], q[:-1]) < 0)


def _flip_where(q: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """Negate q[i] where an odd number of neg[:i] is set (neg (F-1, S): frame i+1 against i)."""
    odd = (np.cumsum(neg, axis=0, dtype=np.int32) & 1).astype(bool)
    sign = np.ones(q.shape[:-1])
    sign[1:][odd] = -1.0
    return q * sign[..., None]


def _finite(x: np.ndarray) -> np.ndarray:
    """np.nan_to_num(x), without the copy when x is already finite."""
    return x if np.isfinite(x).all() else np.nan_to_num(x)
