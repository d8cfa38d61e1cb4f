"""The causal counterparts of the batch cleaning and contacts, for the live
solve (online.py): every decision is made from the samples that have
arrived, never from later ones (the smoother alone waits a fixed few).

  * `CausalClean`: saturation, hemisphere branch tracking, quaternion sign
    continuity, spikes and gaps, a frame at a time;
  * `FixedLagSmoother`: a smoothing FIR that answers for the frame `lag`
    frames back (the only stage that waits);
  * `FootContacts`: the feet's contacts, anchors and blends as they happen.

Each is a small class whose state is plain numbers and arrays (its
attributes), fed blocks of frames as they arrive and giving the same
result whatever the blocks (a block of 7 frames or 7 blocks of one: the
same numbers, tests/test_live_causal.py). The batch stages they follow
(clean.py, targets.foot_lock) look along the whole take; what each gives up
is said where it is made.

Conventions: positions metres, the transmitter frame (+X forward, +Y right,
+Z down) for CausalClean, the solve world (Y up, floor y = 0) for
FootContacts; quaternions (w, x, y, z) (quat.py); arrays (frames, sensors,
...), one row per sensor (S) or foot.
"""
from __future__ import annotations

import numpy as np

from .. import quat as Q

SPIKE_M = 0.045          # as clean.clean: a position this far off where the sensor was heading is suspect
SPIKE_DEG = 25.0         # an orientation this far off (beyond its own turn rate) is a spike
SPIKE_ACCEL = 1.5        # the bar widens by this times the recent change of velocity a step (fast moves)
ACCEL_MEMORY = 0.8       # ... the largest of the last steps', each older one weighed down by this a frame
GROWTH = 0.25            # a suspect is a real move when the next sample is off the old path by this share
                         # of the way from "as far" (a glitch displaces a run as one) to the growth of a
                         # real acceleration (the square of the steps)
COMMON = 3               # this many sensors suspect at once: the body moved (or a frame was lost), no spike
MAX_SPIKE_FRAMES = 3     # a run of held-out samples longer than this is a real move: taken from then on
NEW_STRETCH_GAP = 3      # more missing samples than this and a sensor's branch is decided afresh (clean._parity)
FILL_TAU_S = 0.5         # a filled sample goes on with the sensor's velocity, decaying over this time

# The hemisphere branch: the batch's evidence (clean.repair_hemisphere), in its order. Feet below
# the transmitter (+Z: it stands about 1 m high), the head above it; the others near the sensors
# resolved before them, within a reach (metres).
_Z_RULES = (("left_foot", 1.0), ("right_foot", 1.0), ("head", -1.0))
_REACH_RULES = (("hip", ("head", "left_foot", "right_foot"), 1.0),
                ("chest", ("hip", "head"), 0.6),
                ("left_hand", ("hip", "chest", "head"), 0.9),
                ("right_hand", ("hip", "chest", "head"), 0.9))


class CausalClean:
    """Sensor samples as they arrive -> every sample filled, continuous and
    on the body's hemisphere branch.

    Per sensor, per frame:
      * saturated (a component within 0.1 % of full scale) or non-finite
        records are missing;
      * hemisphere: a sample nearer to minus the last good one is on the
        other branch (the device reported -p): a running parity carries it.
        After more than NEW_STRETCH_GAP missing samples a new stretch
        starts, whose absolute branch is the one that keeps the body whole
        (feet below the transmitter, the head above, hip, chest and hands
        near the sensors resolved before them), summed over the stretch so
        far: the batch's rule with the sum running instead of taken over
        the whole stretch (a stretch whose first samples mislead may start
        on the wrong branch and turn once the evidence is in);
      * quaternion signs follow the last good sample;
      * spikes: a position further than SPIKE_M from where the sensor was
        heading (straight on from the last two good samples; the bar
        widened by SPIKE_ACCEL times the recent change of velocity) is
        suspect and held out. The next frame decides: off the old path by
        about as much again (or back on it) it was a glitch (a glitch
        displaces a short run as one); off by the growth of a real
        acceleration it was a move, and it is taken after all (the one
        decision that waits a frame: the smoother waits longer). COMMON
        sensors suspect at once moved together: none is a spike. A run of
        more than MAX_SPIKE_FRAMES held-out samples is a real move, taken.
        An orientation further than SPIKE_DEG beyond its own turn rate is
        held out at once. (The batch tests a run against both of its sides.)
      * a held-out or missing sample is filled where the sensor was heading,
        its velocity decaying over FILL_TAU_S, its orientation held (the
        batch bridges a gap to the sample after it).
    `push` gives each frame as it stands (a suspect held out) and, for the
    frame before, its final value. `counters` counts flips, spikes, filled
    samples and stretches; `missing` (S,) is each sensor's run of samples
    not taken up to the last frame.
    """

    def __init__(self, sites, rate_hz: float, full_scale_m: float, spike_m: float = SPIKE_M,
                 spike_deg: float = SPIKE_DEG):
        self.sites = tuple(sites)
        S = len(self.sites)
        self.decay = float(np.exp(-1.0 / (FILL_TAU_S * rate_hz)))
        self.bar = float(full_scale_m) * (1 - 1e-3)
        self.spike_m = float(spike_m)
        self.spike_rad = np.radians(spike_deg)
        self.frame = 0                                   # frames seen
        self.last_valid = np.full(S, -(1 << 30))         # frame of each sensor's last record
        self.prev_raw = np.zeros((S, 3))                 # that record as the device sent it
        self.parity = np.ones(S)
        self.cost = np.zeros((S, 2))                     # (keep, flip) of the stretch so far
        self.sign = np.ones(S)
        self.resolved = np.full((S, 3), np.nan)          # the last resolved position
        self.q_prev = np.tile(Q.IDENTITY, (S, 1))        # the last record's sign-continuous orientation
        self.q_has = np.zeros(S, dtype=bool)
        self.n_good = np.zeros(S, dtype=int)             # good samples in the stretch (capped at 2)
        self.good_frame = np.zeros((S, 2), dtype=int)    # frames of the last two good samples
        self.p_good = np.zeros((S, 2, 3))                # the last two good positions (older first)
        self.q_good = np.tile(Q.IDENTITY, (S, 2, 1))     # and orientations
        self.accel = np.zeros((S, 2))                    # recent change of velocity a step: metres, radians
        self.run = np.zeros(S, dtype=int)                # samples held out in a row
        self.pending = np.zeros(S, dtype=bool)           # the last frame's sample is suspect, undecided
        self.pend_p = np.zeros((S, 3))
        self.pend_q = np.tile(Q.IDENTITY, (S, 1))
        self.pend_off = np.zeros((S, 2))                 # how far off the old path it was: metres, radians
        self.pend_why = np.zeros((S, 2), dtype=bool)     # which was off: position, orientation
        self.out_p = np.full((S, 3), np.nan)
        self.out_q = np.tile(Q.IDENTITY, (S, 1))
        self.fill_v = np.zeros((S, 3))                   # velocity a filled sample goes on with, m/frame
        self.missing = np.zeros(S, dtype=int)
        self.counters = {"frames": 0, "flips": 0, "spikes": 0, "filled": 0, "stretches": 0}
        self._rules = self._plan_rules()

    def _plan_rules(self):
        idx = {s: i for i, s in enumerate(self.sites)}
        z = [(idx[s], sgn) for s, sgn in _Z_RULES if s in idx]
        reach = [(idx[s], [idx[r] for r in refs if r in idx], d) for s, refs, d in _REACH_RULES if s in idx]
        return z, reach

    def new_stretch(self) -> None:
        """The stream broke (a gap in time, a reconnect): every sensor starts afresh."""
        self.last_valid[:] = -(1 << 30)
        self.pending[:] = False

    def push(self, pos: np.ndarray, quat: np.ndarray, valid: np.ndarray):
        """A block of frames: pos (n, S, 3) metres as the device sent them,
        quat (n, S, 4), valid (n, S). Returns (now, before): now = (pos (n, S,
        3), quat (n, S, 4)) each frame as it stood when it came, before =
        the same for the frame before each (frame -1: the first as it stood),
        final."""
        n = pos.shape[0]
        S = len(self.sites)
        P, W = np.empty((n, S, 3)), np.empty((n, S, 4))
        Pb, Wb = np.empty((n, S, 3)), np.empty((n, S, 4))
        for i in range(n):           # frames of one arrival (one or two at the device's rate)
            Pb[i], Wb[i], P[i], W[i] = self._step(pos[i], quat[i], valid[i])
        return (P, W), (Pb, Wb)

    # ------------------------------------------------------------ one frame
    def _step(self, p, q, v):
        f = self.frame
        self.frame += 1
        self.counters["frames"] += 1
        v = v & np.isfinite(p).all(-1) & np.isfinite(q).all(-1) & ~(np.abs(p) >= self.bar).any(-1)
        p = np.where(v[:, None], p, 0.0)
        q = np.where(v[:, None], q, Q.IDENTITY)
        # hemisphere: continuity within a stretch
        new = v & (f - self.last_valid - 1 > NEW_STRETCH_GAP)
        flip = v & ~new & (Q.norm(p + self.prev_raw) < Q.norm(p - self.prev_raw))
        self.counters["flips"] += int(flip.sum())
        self.counters["stretches"] += int(new.sum())
        self.parity = np.where(new, 1.0, np.where(flip, -self.parity, self.parity))
        self.prev_raw = np.where(v[:, None], p, self.prev_raw)
        self.last_valid = np.where(v, f, self.last_valid)
        self.cost[new] = 0.0
        cont = p * self.parity[:, None]
        old_sign = self.sign.copy()
        self._branch(cont, v)
        fresh = new | (v & (self.sign != old_sign))
        # quaternion signs
        d = np.einsum("si,si->s", q, self.q_prev)
        q = np.where(((d < 0) & self.q_has & v)[:, None], -q, q)
        self.q_prev = np.where(v[:, None], q, self.q_prev)
        self.q_has |= v
        x = np.where(v[:, None], self.resolved, np.nan)
        self._decide(x, q, v & ~fresh, f)
        before = (self.out_p.copy(), self.out_q.copy())
        good = self._test(x, q, v, fresh, f)
        self._fill(x, q, good)
        return before + (self.out_p.copy(), self.out_q.copy())

    def _branch(self, cont, v):
        """The absolute branch of each valid sensor's stretch, the resolved positions."""
        z_rules, reach_rules = self._rules
        for k, sgn in z_rules:
            if v[k]:
                z = cont[k, 2] * sgn
                self._choose(k, cont[k], max(-z, 0.0), max(z, 0.0))
        for k, refs, reach in reach_rules:
            if not v[k]:
                continue
            rs = [self.resolved[r] for r in refs if np.isfinite(self.resolved[r, 0])]
            if not rs:
                self._choose(k, cont[k], 0.0, 0.0)
                continue
            R = np.array(rs)
            keep = float(np.maximum(Q.norm(cont[k] - R) - reach, 0.0).sum())
            flip = float(np.maximum(Q.norm(cont[k] + R) - reach, 0.0).sum())
            self._choose(k, cont[k], keep, flip)
        rest = v.copy()
        for k, _ in z_rules:
            rest[k] = False
        for k, _, _ in reach_rules:
            rest[k] = False
        self.resolved[rest] = cont[rest]            # sites without a rule keep their continuity branch

    def _choose(self, k, cont_k, keep, flip):
        self.cost[k] += (keep, flip)
        self.sign[k] = 1.0 if self.cost[k, 0] <= self.cost[k, 1] else -1.0
        self.resolved[k] = cont_k * self.sign[k]

    def _path(self, f):
        """Where each sensor was heading at frame f, straight on from its last
        two good samples: (position (S, 3), orientation (S, 4), steps (S,) from
        the last good sample, velocity (S, 3) and turn (S, 3) rotation vector
        a frame, in the world)."""
        steps = np.maximum(f - self.good_frame[:, 1], 1)
        span = np.maximum(self.good_frame[:, 1] - self.good_frame[:, 0], 1)
        vel = (self.p_good[:, 1] - self.p_good[:, 0]) / span[:, None]
        turn = Q.to_rotvec(Q.mul(self.q_good[:, 1], Q.conj(self.q_good[:, 0]))) / span[:, None]
        q = Q.mul(Q.from_rotvec(turn * steps[:, None]), self.q_good[:, 1])
        return self.p_good[:, 1] + vel * steps[:, None], q, steps, vel, turn

    def _offs(self, x, q, f):
        """How far samples x, q are off each sensor's path: (metres (S,), radians (S,), steps (S,))."""
        pp, pq, steps, _, _ = self._path(f)
        return Q.norm(np.nan_to_num(x) - pp), Q.angle_between(q, pq), steps

    def _decide(self, x, q, v, f):
        """The suspects of the frame before, judged by this frame's samples."""
        pend = self.pending
        if not pend.any():
            return
        self.pending = np.zeros_like(pend)
        off_p, off_q, steps = self._offs(x, q, f)
        s0 = np.maximum(steps - 1, 1)
        growth = 1.0 + GROWTH * ((s0 + 1) ** 2 / s0 ** 2 - 1.0)
        grew_p = ~self.pend_why[:, 0] | (off_p > growth * self.pend_off[:, 0])
        grew_q = ~self.pend_why[:, 1] | (off_q > growth * self.pend_off[:, 1])
        move = pend & v & grew_p & grew_q
        self.counters["spikes"] += int((pend & ~move).sum())
        if move.any():
            k = np.flatnonzero(move)
            self._take(k, self.pend_p[k], self.pend_q[k], f - 1)
            self.run[k] = 0
            self.missing[k] = 0
            self.out_p[k] = self.pend_p[k]
            self.out_q[k] = self.pend_q[k]
            self.fill_v[k] = self._velocity(k)

    def _test(self, x, q, v, fresh, f):
        """Which of this frame's samples are taken now (the suspects wait a frame)."""
        has2 = v & ~fresh & (self.n_good >= 2)
        off_p, off_q, steps = self._offs(x, q, f)
        widen = SPIKE_ACCEL * steps * (steps + 1) / 2          # a steady acceleration's drift off a straight path
        why = np.stack([off_p > self.spike_m + widen * self.accel[:, 0],
                        off_q > self.spike_rad + widen * self.accel[:, 1]], axis=-1) & has2[:, None]
        suspect = why.any(-1)
        if suspect.sum() >= COMMON:
            suspect[:] = False
        self.run = np.where(suspect, self.run + 1, 0)
        long = suspect & (self.run > MAX_SPIKE_FRAMES)
        suspect &= ~long
        self.pending = suspect
        self.pend_p[suspect] = x[suspect]
        self.pend_q[suspect] = q[suspect]
        self.pend_off[suspect] = np.stack([off_p, off_q], axis=-1)[suspect]
        self.pend_why[suspect] = why[suspect]
        good = v & ~suspect
        first = good & (fresh | long | (self.n_good == 0))
        if first.any():
            self.n_good[np.flatnonzero(first)] = 0
        k = np.flatnonzero(good)
        if len(k):
            self._take(k, x[k], q[k], f)
        return good

    def _take(self, k, x, q, f):
        """Sensors k take samples x (len(k), 3), q at frame f into their good history."""
        two = self.n_good[k] >= 1
        _, _, _, vel, turn = self._path(f)
        step = np.maximum(f - self.good_frame[k, 1], 1)
        v_new = (x - self.p_good[k, 1]) / step[:, None]
        t_new = Q.to_rotvec(Q.mul(q, Q.conj(self.q_good[k, 1]))) / step[:, None]
        had2 = (self.n_good[k] >= 2)[:, None]
        acc = np.where(had2, np.stack([Q.norm(v_new - vel[k]), Q.norm(t_new - turn[k])], axis=-1), 0.0)
        self.accel[k] = np.maximum(acc, ACCEL_MEMORY ** step[:, None] * self.accel[k])
        kk = k[two]
        self.p_good[kk, 0] = self.p_good[kk, 1]
        self.q_good[kk, 0] = self.q_good[kk, 1]
        self.good_frame[kk, 0] = self.good_frame[kk, 1]
        one = k[~two]
        self.p_good[one, 0] = x[~two]
        self.q_good[one, 0] = q[~two]
        self.good_frame[one, 0] = f
        self.p_good[k, 1] = x
        self.q_good[k, 1] = q
        self.good_frame[k, 1] = f
        self.n_good[k] = np.minimum(self.n_good[k] + 1, 2)

    def _velocity(self, k):
        span = np.maximum(self.good_frame[k, 1] - self.good_frame[k, 0], 1)[:, None]
        return np.where((self.n_good[k] >= 2)[:, None], (self.p_good[k, 1] - self.p_good[k, 0]) / span, 0.0)

    def _fill(self, x, q, good):
        """The output sample of each sensor: the taken one, or filled."""
        started = np.isfinite(self.out_p[:, 0])
        hold = ~good & started
        self.counters["filled"] += int(hold.sum())
        self.missing = np.where(good, 0, self.missing + 1)
        if hold.any():
            self.fill_v[hold] *= self.decay
            self.out_p[hold] += self.fill_v[hold]
        if good.any():
            k = np.flatnonzero(good)
            self.fill_v[k] = self._velocity(k)
            self.out_p[k] = x[k]
            self.out_q[k] = q[k]


# ---------------------------------------------------------------- the smoother

SMOOTH_LAG_S = 0.02       # how far the smoother looks ahead: this in whole frames, at least one (2 at 100 Hz, 1 at 30)
SMOOTH_WINDOW_S = 0.2     # how far back it reaches
SMOOTH_PASS_HZ = 3.0      # up to this it passes motion as it is (no gain, no delay: the look-ahead is the delay)
SMOOTH_NOISE = 0.1        # the weight of its noise gain against its jerk gain
SMOOTH_PASS = 10.0        # the weight of its passband against its jerk gain


def smoothing_lag(rate_hz: float, lag_s: float = SMOOTH_LAG_S) -> int:
    """Frames the smoother waits for: lag_s at rate_hz to the nearest frame, at
    least 1 (a measured 100.4 Hz is 2 frames, as 100 Hz)."""
    return max(1, int(lag_s * rate_hz + 0.5))


def smoothing_kernel(rate_hz: float, lag: int, window_s: float = SMOOTH_WINDOW_S) -> np.ndarray:
    """FIR weights h (N,), y[t - lag] = sum_k h[k] x[t - k]: the filter over the
    last window_s (and `lag` frames ahead of the frame it answers for) whose
    output's jerk from white noise, |third difference of h|^2, is least, with
    SMOOTH_NOISE |h|^2 (its noise) and SMOOTH_PASS times its error against a
    pure delay of `lag` frames over 0..SMOOTH_PASS_HZ (its passband) added,
    under the constraint that it is exact on any quadratic path (no lag, no
    overshoot on steady motion). The jitter metric measures the jerk: a
    Gaussian-weighted local quadratic of the same look-ahead measured the
    same at 30 Hz but three times the jitter at 100 Hz (the live solve
    replayed on the bench's clips simulated at 100 Hz: jitter 3.26 against
    1.00 times the truth's, MPJPE 1.74 cm both)."""
    N = max(lag + 4, int(round(window_s * rate_hz)) + lag + 1)
    k = np.arange(N)
    D = np.zeros((N + 3, N))
    for i, c in enumerate((1.0, -3.0, 3.0, -1.0)):
        D[k + i, k] = c
    w = 2 * np.pi * np.linspace(0.0, SMOOTH_PASS_HZ, 16) / rate_hz
    E = np.exp(-1j * np.outer(w, k))                     # the response at w: E @ h
    want = np.exp(-1j * w * lag)
    A = np.vstack([E.real, E.imag])
    b = np.concatenate([want.real, want.imag])
    H = D.T @ D + SMOOTH_NOISE * np.eye(N) + SMOOTH_PASS * A.T @ A
    u = (lag - k) / max(1.0, N / 4)                      # each sample's time from the answered frame (scaled)
    V = np.vander(u, 3, increasing=True)                 # exact on quadratics: V.T h = (1, 0, 0)
    K = np.block([[2 * H, V], [V.T, np.zeros((3, 3))]])
    rhs = np.concatenate([2 * SMOOTH_PASS * A.T @ b, [1.0, 0.0, 0.0]])
    return np.linalg.solve(K, rhs)[:N]


class FixedLagSmoother:
    """The FIR of `smoothing_kernel` over channels (..., C) of frames as they
    come: each pushed frame answers for the one `lag` frames before it.

    A frame's newest sample may still change once (CausalClean's suspects):
    `push(now, before)` takes each frame as it stands and the final value of
    the frame before it, and each answer uses what was known when its frame
    came (so the answers do not depend on how the frames are grouped). The
    history before the first frame is that frame held; `flush` answers for
    the last `lag` frames with the last one held (at the end of a stretch);
    `reset` forgets the history."""

    def __init__(self, kernel: np.ndarray, lag: int):
        self.h = np.asarray(kernel, dtype=float)
        self.lag = int(lag)
        self.hist = None             # (N - 1, ...) the last inputs, oldest first (the newest as it stood)
        self.pending = 0             # frames pushed whose answer is still due

    def reset(self) -> None:
        self.hist = None
        self.pending = 0

    def push(self, now: np.ndarray, before: np.ndarray | None = None) -> np.ndarray:
        """now (n, ...) the new frames as they stand; before (n, ...) the final
        value of the frame before each (None: as they stood). Returns the
        answers that are due (m, ...), m <= n (fewer while the first `lag`
        frames of a stretch wait)."""
        n = now.shape[0]
        if n == 0:
            return now[:0]
        if before is None:
            before = np.concatenate([now[:1] if self.hist is None else self.hist[-1:], now[:-1]])
        if self.hist is None:
            self.hist = np.repeat(now[:1], len(self.h) - 1, axis=0)
        else:
            self.hist[-1] = before[0]
        final = np.concatenate([before[1:], now[-1:]])
        y = self._run(final)
        y[:-1] += self.h[0] * (now[:-1] - final[:-1])        # each answer saw its own frame as it stood
        due = max(0, min(n, self.pending + n - self.lag))
        self.pending = min(self.lag, self.pending + n)
        return y[n - due:]

    def flush(self) -> np.ndarray:
        """The answers still due, the last frame held in their future."""
        if self.hist is None or self.pending == 0:
            self.reset()
            return np.empty((0,))
        k = self.pending
        y = self._run(np.repeat(self.hist[-1:], self.lag, axis=0))
        self.reset()
        return y[self.lag - k:]

    def _run(self, x):
        seq = np.concatenate([self.hist, x])
        N = len(self.h)
        win = np.lib.stride_tricks.sliding_window_view(seq, N, axis=0)      # (n, ..., N), oldest first
        y = win @ self.h[::-1]
        self.hist = seq[-(N - 1):].copy()
        return y


# ---------------------------------------------------------------- the hold's floor

HOLD_FLOOR_S = 0.25        # the rise follows the planted feet's sinking with this time constant (retarget.HOLD_FLOOR_S)


class HoldFloor:
    """retarget.hold_floor made causal (the actor's own rig): where a
    planted ankle target stands lower than it stood in the hold (hold (A,)
    heights, metres), the whole body rises by as much, never down: per frame
    the deeper planted foot's sinking times its contact weight, followed by
    a first-order lag of HOLD_FLOOR_S while a foot is planted (weights
    summing over 0.5) and held while none is. push(y (n, A) ankle target
    heights, w (n, A) contact weights) -> the rise (n,) metres."""

    def __init__(self, rate_hz: float, hold: np.ndarray):
        self.hold = np.asarray(hold, dtype=float).copy()
        self.a = 1.0 - float(np.exp(-1.0 / max(HOLD_FLOOR_S * float(rate_hz), 1e-9)))
        self.rise = 0.0

    def push(self, y: np.ndarray, w: np.ndarray) -> np.ndarray:
        sink = np.max(np.maximum(self.hold - y, 0.0) * w, axis=1)
        on = np.sum(w, axis=1) > 0.5
        out = np.empty(len(y))
        for i in range(len(y)):           # frames of one arrival
            if on[i]:
                self.rise += self.a * (sink[i] - self.rise)
            out[i] = self.rise
        return out


# ---------------------------------------------------------------- foot contacts

CONTACT_SPEED = 0.15       # m/s: as targets.foot_lock
CONTACT_HEIGHT = 0.04      # m above the foot's low level
CONTACT_BLEND_S = 0.1      # the blend in and out
CONTACT_DRIFT_S = 1.0      # a longer contact follows the ankle's mean over this long (targets.FOOT_DRIFT_S)
CONTACT_LOW_S = 10.0       # the low level: the 5th percentile of the ankle's height over this long
CONTACT_FRAMES = 2         # frames in a row that start or end a contact
CONTACT_SPAN_S = 0.03      # the speed is taken over this long (a frame's step alone is mostly noise at 100 Hz)


class FootContacts:
    """The feet's contacts as they happen: pin a planted ankle target,
    release it smoothly (targets.foot_lock, made causal).

    Planted: speed (over CONTACT_SPAN_S) below CONTACT_SPEED and height within CONTACT_HEIGHT of
    the foot's low level (the 5th percentile of its heights over the last
    CONTACT_LOW_S, starting from the calibration hold's). A contact starts
    and ends after CONTACT_FRAMES frames in a row (the batch's majority of
    three, made one-sided); its anchor is the mean of the contact so far,
    after CONTACT_DRIFT_S a mean over that long (a standing foot shifts);
    the target blends into the anchor over CONTACT_BLEND_S from the
    contact's start and back out after its end (the batch blends in before
    the start, which it can see coming). p: ankle targets (n, A, 3) world
    metres, A feet."""

    def __init__(self, rate_hz: float, low: np.ndarray):
        self.rate = float(rate_hz)
        low = np.asarray(low, dtype=float)
        A = low.shape[0]
        self.nblend = max(int(round(CONTACT_BLEND_S * self.rate)), 1)
        self.k = max(int(round(CONTACT_DRIFT_S * self.rate)), 1)
        H = max(int(round(CONTACT_LOW_S * self.rate)), 1)
        self.heights = np.tile(low, (H, 1))          # ring of the last heights (H, A)
        self.hi = 0
        self.low = low.copy()
        self.span = max(int(round(CONTACT_SPAN_S * self.rate)), 1)
        self.past: list = []                          # the last `span` positions, oldest first
        self.streak = np.zeros(A, dtype=int)          # frames in a row planted (+) or not (-)
        self.on = np.zeros(A, dtype=bool)
        self.anchor = np.zeros((A, 3))
        self.count = np.zeros(A, dtype=int)
        self.w = np.zeros(A)
        self.frames_on = 0
        self.frames = 0

    def reset(self) -> None:
        """The stream broke: no contact, no speed across the break."""
        self.past = []
        self.streak[:] = 0
        self.on[:] = False
        self.w[:] = 0.0

    def push(self, p: np.ndarray, weights: bool = False):
        """The ankle targets (n, A, 3) of one arrival's frames, pinned; with weights, also each
        frame's contact weights (n, A) (0 free, 1 planted, the blend between)."""
        out = np.empty_like(p)
        w = np.empty(p.shape[:2])
        for i in range(p.shape[0]):       # frames of one arrival
            out[i] = self._step(p[i])
            w[i] = self.w
        return (out, 0.5 - 0.5 * np.cos(np.pi * w)) if weights else out

    def _step(self, p):
        self.frames += 1
        self.heights[self.hi] = p[:, 1]
        self.hi = (self.hi + 1) % len(self.heights)
        if self.hi % 8 == 0:
            self.low = np.percentile(self.heights, 5, axis=0)
        v = Q.norm(p - self.past[0]) * (self.rate / len(self.past)) if self.past else np.zeros(len(p))
        self.past.append(p.copy())
        if len(self.past) > self.span:
            self.past.pop(0)
        planted = (v < CONTACT_SPEED) & (p[:, 1] < self.low + CONTACT_HEIGHT)
        self.streak = np.where(planted, np.maximum(self.streak, 0) + 1, np.minimum(self.streak, 0) - 1)
        start = ~self.on & (self.streak >= CONTACT_FRAMES)
        end = self.on & (self.streak <= -CONTACT_FRAMES)
        self.on = (self.on | start) & ~end
        self.count = np.where(start, 0, self.count)
        self.anchor = np.where(start[:, None], p, self.anchor)
        c = self.on
        if c.any():
            self.count[c] += 1
            a = 1.0 / np.minimum(self.count[c], self.k)
            self.anchor[c] += a[:, None] * (p[c] - self.anchor[c])
        self.w = np.clip(self.w + np.where(self.on, 1.0, -1.0) / self.nblend, 0.0, 1.0)
        self.frames_on += int(self.on.sum())
        s = (0.5 - 0.5 * np.cos(np.pi * self.w))[:, None]
        return p * (1 - s) + self.anchor * s
