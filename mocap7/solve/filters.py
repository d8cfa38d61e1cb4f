"""Signal helpers of the solve over arrays along one axis (the frames): a
centred moving mean, monotone cubic (PCHIP) interpolation, a zero-phase
Butterworth low-pass.

Conventions: x is any float array; `axis` is the time axis; widths in
samples; the frames are equally spaced (rates in Hz). numpy only: scipy's
equivalents cost a process 0.9-1.1 s to import (scipy.signal pulls in
scipy.stats), several times a short take's whole solve. Each gives scipy's
numbers: moving_mean (scipy.ndimage.uniform_filter1d, mode 'nearest') and
pchip (scipy.interpolate.PchipInterpolator) bit for bit, the low-pass
(scipy.signal.butter + sosfiltfilt) to within rounding (a last bit here and
there: a recursive filter's rounding depends on the order of its sums).
tests/test_filters.py pins all three against scipy.
"""
from __future__ import annotations

import functools

import numpy as np


def moving_mean(x: np.ndarray, n: int, axis: int = 0) -> np.ndarray:
    """Centred mean over n samples along `axis`, the ends repeated (odd n
    adds no lag); for even n the window reaches one sample further back.

    The running sum of scipy's uniform filter: the first window summed in
    order, then each next one as the last sum plus (sample entering - sample
    leaving), each divided by n; a cumulative sum does exactly those
    additions in that order (so even n = 1 is not quite the identity).
    Returns a new C-ordered array."""
    if n < 1:
        raise ValueError(f"moving_mean: width {n} < 1")
    x = np.moveaxis(np.asarray(x, dtype=float), axis, -1)
    F = x.shape[-1]
    out = np.empty(x.shape)
    if F == 0:
        return np.moveaxis(out, -1, axis) if axis in (-1, x.ndim - 1) else np.ascontiguousarray(np.moveaxis(out, -1, axis))
    before, after = n // 2, n - n // 2 - 1
    # run: the first window, then (entering - leaving) for each next one; the
    # line extended by its end samples: sample e of it is x[clip(e - before)]
    run = np.empty(x.shape[:-1] + (F + n - 1,))
    run[..., :n] = x[..., np.clip(np.arange(n) - before, 0, F - 1)]
    run[..., :1] += 0.0                                   # the sum starts at +0.0 (-0.0 + 0.0 = 0.0)
    lo, hi = min(before, F - 1), max(min(before, F - 1), F - 1 - after)     # t in [lo, hi): no end reached
    np.subtract(x[..., lo + after + 1:hi + after + 1], x[..., lo - before:hi - before], out=run[..., n + lo:n + hi])
    for t in (np.arange(0, lo), np.arange(hi, F - 1)):   # the few steps that read a repeated end
        if t.size:
            run[..., n + t] = x[..., np.minimum(t + after + 1, F - 1)] - x[..., np.maximum(t - before, 0)]
    np.cumsum(run, axis=-1, out=run)
    np.divide(run[..., n - 1:], n, out=out)
    out = np.moveaxis(out, -1, axis)
    return out if out.flags.c_contiguous else np.ascontiguousarray(out)


# ------------------------------------------------------------------ PCHIP

def pchip(x: np.ndarray, y: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """The monotone piecewise cubic (PCHIP, Fritsch-Butland slopes; the end
    slopes one-sided, three-point, kept from overshooting) through knots x
    (K,) increasing and values y (K, ...), at points xi (M,) within
    [x[0], x[-1]]; returns (M, ...).

    scipy's PchipInterpolator(x, y, axis=0)(xi), with its arithmetic: the
    knots' slopes, each piece's cubic in powers of (xi - its left knot),
    summed from the constant term up."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    xi = np.asarray(xi, dtype=float)
    d = _pchip_slopes(x.reshape((-1,) + (1,) * (y.ndim - 1)), y)
    # the piece of each point: x[i] <= xi < x[i + 1], the last piece closed on the right
    i = np.clip(np.searchsorted(x, xi, side="right") - 1, 0, x.size - 2)
    h = x[1:] - x[:-1]
    hr = h.reshape((-1,) + (1,) * (y.ndim - 1))
    slope = (y[1:] - y[:-1]) / hr
    t = (d[:-1] + d[1:] - 2 * slope) / hr
    c0, c1 = t / hr, (slope - d[:-1]) / hr - t           # the cubic's and the square's coefficients
    s = (xi - x[i]).reshape((-1,) + (1,) * (y.ndim - 1))
    s2 = s * s
    return ((y[:-1][i] + d[:-1][i] * s) + c1[i] * s2) + c0[i] * (s2 * s)


def _pchip_slopes(xv: np.ndarray, y: np.ndarray) -> np.ndarray:
    """PCHIP's slopes at the knots (K, ...); xv the knots shaped to broadcast against y."""
    h = xv[1:] - xv[:-1]
    m = (y[1:] - y[:-1]) / h
    if y.shape[0] == 2:
        return np.concatenate([m, m])                     # two knots: the line through them
    sm = np.sign(m)
    flat = (sm[1:] != sm[:-1]) | (m[1:] == 0) | (m[:-1] == 0)
    w1 = 2 * h[1:] + h[:-1]
    w2 = h[1:] + 2 * h[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        whmean = (w1 / m[:-1] + w2 / m[1:]) / (w1 + w2)
        inner = np.where(flat, 0.0, 1.0 / whmean)
    first = _pchip_end(h[0], h[1], m[0], m[1])
    last = _pchip_end(h[-1], h[-2], m[-1], m[-2])
    return np.concatenate([first[None], inner, last[None]])


def _pchip_end(h0, h1, m0, m1) -> np.ndarray:
    """The one-sided three-point slope at an end knot, zero where its sign is
    not the end piece's, at most three times that piece's slope where the
    slopes change sign."""
    d = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    wrong = np.sign(d) != np.sign(m0)
    over = (np.sign(m0) != np.sign(m1)) & (np.abs(d) > 3.0 * np.abs(m0))
    return np.where(wrong, 0.0, np.where(over, 3.0 * m0, d))


# ------------------------------------------------------------------ low-pass

def butter2(cutoff_hz: float, rate_hz: float):
    """A 2nd-order Butterworth low-pass at cutoff_hz for samples at rate_hz,
    by the bilinear transform with the cutoff pre-warped (scipy's
    butter(2, cutoff / (rate / 2))): (b (3,), a (3,) with a[0] = 1) of
    y[t] = b0 x[t] + b1 x[t-1] + b2 x[t-2] - a1 y[t-1] - a2 y[t-2]."""
    K = np.tan(np.pi * cutoff_hz / rate_hz)
    r2 = np.sqrt(2.0)
    den = 1.0 + r2 * K + K * K
    b0 = K * K / den
    return (np.array([b0, 2.0 * b0, b0]),
            np.array([1.0, 2.0 * (K * K - 1.0) / den, (1.0 - r2 * K + K * K) / den]))


def steady_state(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The biquad's state (transposed direct form II: z0, z1) after a unit
    step has settled (scipy's sosfilt_zi); times the first sample, it starts
    a filter without a transient."""
    g = b.sum() / a.sum()                                 # the gain at 0 Hz
    z1 = b[2] - a[2] * g
    return np.array([b[1] - a[1] * g + z1, z1])


BLOCK = 64        # samples per block of the biquad: the filter as one matrix product per block
COPY_BLOCKS = 64  # blocks per copy from a transposed view: the rows' pieces stay in the CPU cache


@functools.lru_cache(maxsize=16)
def _block_operator(b: tuple, a: tuple, L: int):
    """The biquad over a block of L samples as matrices: y = [x, z] @ Y and
    z' = x @ Z[:L] + z @ Z[L:] for a row x of L inputs and z the state
    (transposed direct form II: z0, z1) before it. Y (L + 2, L): the impulse
    response as a Toeplitz block over the state's response; Z (L + 2, 2)."""
    b0, b1, b2 = b
    _, a1, a2 = a
    A = np.array([[-a1, 1.0], [-a2, 0.0]])                # z' = A z + B x, y = z0 + b0 x
    B = np.array([b1 - a1 * b0, b2 - a2 * b0])
    pw = [np.eye(2)]
    for _ in range(L):
        pw.append(A @ pw[-1])
    h = np.array([b0] + [pw[m - 1][0] @ B for m in range(1, L)])
    Y = np.zeros((L + 2, L))
    for j in range(L):
        Y[j, j:] = h[:L - j]
    Y[L:] = np.array([pw[k][0] for k in range(L)]).T      # the state's share: first row of A^k
    Z = np.empty((L + 2, 2))
    for j in range(L):
        Z[j] = pw[L - 1 - j] @ B
    Z[L:] = pw[L].T
    return Y, Z


def _operators(b: np.ndarray, a: np.ndarray):
    """(Y, Y with its columns reversed, Z) of _block_operator for BLOCK samples."""
    Y, Z = _block_operator(tuple(map(float, b)), tuple(map(float, a)), BLOCK)
    return Y, np.ascontiguousarray(Y[:, ::-1]), Z


def _put(xz: np.ndarray, t0: int, src: np.ndarray) -> None:
    """Write rows src (R, m) at times t0 .. t0 + m - 1 of the blocks xz
    (R, nb, L + 2) (time k L + j is xz[:, k, j]); src may be a transposed
    view (copied COPY_BLOCKS blocks at a time)."""
    L = xz.shape[2] - 2
    R, m = src.shape
    k, j = divmod(t0, L)
    i = 0
    if j:                                                 # the rest of a started block
        i = min(L - j, m)
        xz[:, k, j:j + i] = src[:, :i]
        k += 1
    while m - i >= L:                                     # whole blocks
        nk = min((m - i) // L, COPY_BLOCKS)
        xz[:, k:k + nk, :L] = src[:, i:i + nk * L].reshape(R, nk, L)
        i += nk * L
        k += nk
    if i < m:
        xz[:, k, :m - i] = src[:, i:]


def _states(xz: np.ndarray, z0: np.ndarray, Z: np.ndarray, reverse: bool = False) -> None:
    """The state before each block into xz[:, :, L:], the blocks' inputs in
    xz[:, :, :L], from z0 (R, 2) before the first block (the last one if
    reverse: the blocks run from last to first): z_{k+1} = z_k P + x_k @ Z[:L].
    The inputs' shares for all blocks at once, then a doubling scan with the
    powers of P (log2 of the blocks steps)."""
    R, nb = xz.shape[:2]
    L = xz.shape[2] - 2
    U = xz[:, :, :L] @ Z[:L]                             # each block's inputs' share, (R, nb, 2)
    S = np.empty((R, nb, 2))
    S[:, 0] = z0
    S[:, 1:] = U[:, :0:-1] if reverse else U[:, :-1]
    P, step = Z[L:], 1
    while step < nb:
        S[:, step:] += S[:, :-step] @ P                   # the right side is made before the sum
        P, step = P @ P, 2 * step
    xz[:, :, L:] = S[:, ::-1] if reverse else S


def biquad(x: np.ndarray, b: np.ndarray, a: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The biquad (b, a) run along the rows of x (R, N) from the states z
    (R, 2) (transposed direct form II, as scipy's sosfilt with zi): each
    block of BLOCK samples is one matrix product of the block and the state
    before it (_states). No loop over samples. Returns y (R, N)."""
    R, N = x.shape
    L = BLOCK
    nb = max(1, -(-N // L))
    Y, _, Z = _operators(b, a)
    xz = np.zeros((R, nb, L + 2))
    _put(xz, 0, x)
    _states(xz, np.asarray(z, dtype=float).reshape(R, 2), Z)
    return (xz.reshape(R * nb, L + 2) @ Y).reshape(R, nb * L)[:, :N]


def odd_ends(x: np.ndarray, n: int):
    """The n samples before and after rows x (R, F) reflected through the end
    samples (2 x[0] - x[n..1], 2 x[-1] - x[-2..-n-1]): scipy's odd extension."""
    return 2 * x[:, :1] - x[:, n:0:-1], 2 * x[:, -1:] - x[:, -2:-(n + 2):-1]


def odd_extension(x: np.ndarray, n: int) -> np.ndarray:
    """Rows x (R, F) with their odd_ends: (R, F + 2n), the rows zero_phase filters."""
    front, end = odd_ends(x, n)
    return np.concatenate([front, x, end], axis=1)


def zero_phase_length(F: int, n: int) -> tuple[int, int]:
    """(samples, offset) of zero_phase's output rows for F samples extended by n:
    the filtered samples are out[:, offset:offset + F]."""
    N = F + 2 * n
    p = (-N) % BLOCK
    return p + N, p + n


def zero_phase(x: np.ndarray, n: int, b: np.ndarray, a: np.ndarray, out: np.ndarray) -> None:
    """The biquad (b, a) forward and backward over rows x (R, F) (any
    layout) extended by n samples of odd reflection at each end, from the
    steady state times the first sample and then the forward pass's last
    output (scipy's sosfiltfilt with padtype 'odd'). Written into out (R, M),
    M and the result's offset from zero_phase_length(F, n); out rows
    contiguous.

    Both passes by blocks (biquad); the backward pass reads the forward
    pass's blocks in reverse order, each written reversed (the block
    operator with its columns reversed), so nothing is reversed in memory,
    and its own output, reversed the same way, lands in time order. The
    extended rows are led by steady samples (the first one repeated, the
    filter at rest on it) up to a whole number of blocks."""
    R, F = x.shape
    L = BLOCK
    M, off = zero_phase_length(F, n)
    if out.shape != (R, M) or not out.flags.c_contiguous:
        raise ValueError(f"zero_phase: out must be a C-ordered ({R}, {M}) array")
    nb, p = M // L, off - n
    _, Yr, Z = _operators(b, a)
    zi = steady_state(b, a)
    xz = np.empty((R, nb, L + 2))
    front, end = odd_ends(x, n)
    first = front[:, :1]
    _put(xz, 0, np.broadcast_to(first, (R, p)))
    _put(xz, p, front)
    _put(xz, off, x)
    _put(xz, off + F, end)
    _states(xz, zi * first, Z)
    back = np.empty((R, nb, L + 2))                       # block k: the forward outputs of block k, reversed
    np.matmul(xz.reshape(R * nb, L + 2), Yr, out=back[:, :, :L].reshape(R * nb, L))
    _states(back, zi * back[:, -1, :1], Z, reverse=True)
    np.matmul(back.reshape(R * nb, L + 2), Yr, out=out.reshape(R * nb, L))
