"""The live solve: sensor frames as they arrive -> the character's pose,
frame by frame, with the batch solve's calibration and IK.

    OnlineSolver(character, sites, rate_hz, full_scale_m, opts).push(t, pos, quat, valid)
      -> Solved frames (or None)

Stages, each causal (causal.py): clean (hemisphere branch, spikes, gaps) ->
the fixed-lag smoother (the only stage that waits: `lag` frames, about
20 ms) -> the world frame and mounts of the current calibration -> the
ankles' contacts -> the IK of the block of frames that came out
(body_ik.ik_block: the batch IK itself; its swivel is not averaged along
time, which looks ahead: averaged over the past frames alone it measured
worse, elbows 2.72 against 2.58 cm on the shared captures).

Calibration (the batch's own: pipeline.calibration_window,
calibrate.calibrate, on the raw frames buffered and cleaned by
clean.clean): until a hold is found the solver waits ("stand still in a
T-pose"); every `CHECK_S` it looks for one in the last WAIT_BUFFER_S, or
for the hold at an Enter mark (`mark()`), and calibrates once the hold
has lasted HOLD_MIN_S (or ended). The batch calibration also reads the
floor and up from the feet's stances over the take: as the take goes on
the solver calibrates again on the growing buffer (the same hold, more
stances), each time the buffer has grown by REFINE_GROWTH (at least
REFINE_MIN_S), up to REFINE_MAX_S of it, and blends from the old
calibration to the new over BLEND_S (no jump). `mark()` after
calibrating looks for a new hold and recalibrates on it.

Calibrations may run elsewhere (`calibrate_async`: a callable that runs
fn(*args) and returns an object with done() / result(), e.g. a thread
pool's submit); the solver keeps solving with the calibration it has.

Conventions: input positions metres in the transmitter frame, quaternions
(w, x, y, z) of the sensors in it (take/streams.py); t host monotonic
seconds of each frame's arrival; the output is the character's local
rotations (m, J, 4) and translations (m, J, 3) in its units (a Motion's
frames), frame index i = the i-th frame pushed.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .. import quat as Q
from ..errors import CalibrationError, DataError, Mocap7Error
from ..take.streams import SensorStreams
from . import body_ik
from . import clean as CL
from . import retarget as RT
from .calibrate import FIT_TRUST_SIGMA, Calibration, calibrate
from .causal import (
    CausalClean,
    FixedLagSmoother,
    FootContacts,
    HoldFloor,
    smoothing_kernel,
    smoothing_lag,
)
from .options import REQUIRED_SITES, SolveOptions
from .pipeline import calibration_window, measured_actor, site_map
from .rig import tpose_m
from .setup import SiteMap
from .targets import sensor_bones, sensor_targets

CHECK_S = 0.25           # how often a hold is looked for while waiting
WAIT_BUFFER_S = 20.0     # the frames a hold is looked for in
HOLD_MIN_S = 1.0         # a hold still going on is calibrated on once it has lasted this long
MARK_WAIT_S = 3.0        # after an Enter mark, how long a hold is waited for before the mark's second is taken
PRE_HOLD_S = 0.5         # buffered before the hold
REFINE_GROWTH = 0.1      # calibrate again when the buffer has grown by this share ...
REFINE_MIN_S = 0.5       # ... and at least this long
REFINE_MAX_S = 120.0     # the buffer's length: after it, the calibration stays
BLEND_S = 0.3            # from one calibration to the next
GONE_S = 0.5             # a sensor without a good sample this long is reported


@dataclass
class Solved:
    """Frames solved by one push: index (m,) frame numbers (the i-th frame
    pushed), arrival (m,) the host time each frame's records arrived,
    rotations (m, J, 4) local, translations (m, J, 3) character units."""
    index: np.ndarray
    arrival: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray


@dataclass
class _Buffer:
    """Raw frames as they came: t (F,), pos (F, S, 3), quat (F, S, 4), valid (F, S), in blocks."""
    first: int = 0                                   # frame number of the first buffered frame
    blocks: list = field(default_factory=list)
    frames: int = 0

    def add(self, t, pos, quat, valid):
        self.blocks.append((t, pos, quat, valid))
        self.frames += len(t)

    def arrays(self):
        if len(self.blocks) > 1:
            self.blocks = [tuple(np.concatenate(x) for x in zip(*self.blocks))]
        return self.blocks[0]

    def keep_from(self, frame: int) -> None:
        """Drop the frames before frame number `frame`."""
        if frame <= self.first or not self.blocks:
            return
        t, p, q, v = self.arrays()
        k = min(frame - self.first, len(t))
        self.blocks = [(t[k:], p[k:], q[k:], v[k:])]
        self.first += k
        self.frames -= k


class NoHold(CalibrationError):
    """No calibration hold in the frames so far: the solver waits (not a problem to report)."""


def calibrate_buffer(streams: SensorStreams, template, opts: SolveOptions, near: int | None = None,
                     trust_mark: bool = True, own_body: bool = True, site_check: bool = True):
    """The batch calibration of buffered raw frames: clean, the hold (the one
    at or just after frame `near` of the buffer if given, else the longest),
    calibrate the actor as the batch solve does (template:
    retarget.actor_template of the character; own_body: it is the character
    itself). Without a still hold at the mark the batch takes the second
    after it (the operator's word): only with trust_mark. site_check: read
    the birds' sites off the hold first (SitesWrong when it rules the log's
    order out; a refinement of the same hold skips it). Returns
    (Calibration (the pose held, "T" or "N", in its actor["pose"]), (a, b) the hold in buffer
    frames, the cleaned streams' frame count, chest_ok, the actor model: the template with
    the calibration's ratios and the shoulders measured on the buffer); CalibrationError when
    there is no hold (yet)."""
    if near is not None:
        streams = replace(streams, markers=[(near, "calibration", "")])
    # the setups' site check on a new hold (pipeline.site_map; a refinement is the same hold): the
    # live solve keeps the log's order (the streams go on as they started), and does not calibrate
    # on an order the hold rules out
    if site_check:
        sites = site_map(streams, opts)
        if sites.changed:
            raise SitesWrong(sites_message(sites.sites, sites.claimed), tuple(sites.sites))
    cs, crep, _ = CL.clean(streams, smooth_hz=opts.smooth_hz, max_fill_s=opts.max_fill_s)
    dead = crep.get("dead_sensors", [])
    for d in dead:
        if d != "chest":
            raise CalibrationError(f"the {d} sensor sends nothing: check its cable and strap")
    chest_ok = "chest" in cs.sites and "chest" not in dead
    if near is not None:
        near = cs.markers[0][0]
    try:
        window, _, pose = calibration_window(cs, replace(opts, calibration="marker" if near is not None else "auto"))
    except CalibrationError:
        raise NoHold("no still hold yet") from None
    if near is not None and not trust_mark and window == (near, min(cs.frames, near + int(round(cs.rate_hz)))):
        # (pipeline.calibration_window's word for "no still hold at the mark")
        raise NoHold("no still hold since the Enter mark yet")
    # the straps riding on the forearm or the shank (pipeline.strap_bones) only when given
    # (SolveOptions.lower_bones): read off the take so far they flip as the buffer grows (the
    # realistic bench's live jitter 1.488 -> 1.501 times the truth's, MPJPE 1.579 -> 1.584 cm)
    cal = calibrate(cs, template, window, chest_ok, pose, lower=opts.lower_bones, own_body=own_body)
    wpos, wquat = cal.to_world(cs.pos, cs.quat)
    cal.actor["pose"] = pose
    # then as the batch solve goes on: the shoulders from the take so far (pipeline.measured_actor;
    # the limbs kept as the hold read them: a leg shortened mid-stream would turn the knees at once)
    actor = RT.actor_of(template, cal)
    if chest_ok and (actor is not template or not own_body):
        actor = measured_actor(actor, cal, cs, wpos, wquat, limbs=False)[0]
    return cal, window, cs.frames, chest_ok, actor


class SitesWrong(CalibrationError):
    """The hold reads the birds elsewhere than the log says: (message, the sites found)."""

    def __str__(self) -> str:
        return str(self.args[0])


def sites_message(found, claimed) -> str:
    """The line said when the hold reads the birds elsewhere than the log says."""
    sm = SiteMap(tuple(found), tuple(claimed), "found")
    return (f"the birds look plugged otherwise than the log says ({sm.describe_change()}, or the same with left and "
            "right the other way round): the recording goes on, the live solve waits; re-plug them and press "
            "Enter in the pose, or record with --map in the order they are plugged (`mocap7 info TAKE --setup`)")


class _Now:
    """A finished calculation (what calibrate_async returns when run in place)."""

    def __init__(self, fn, *args):
        try:
            self.value, self.error = fn(*args), None
        except Mocap7Error as e:
            self.value, self.error = None, e

    def done(self):
        return True

    def result(self):
        if self.error is not None:
            raise self.error
        return self.value


def mix_calibrations(a: Calibration, b: Calibration, f: float) -> Calibration:
    """The calibration a share f (0..1) of the way from a to b (rotations by
    slerp, offsets and ratios linearly; b's window, notes and the rest)."""
    if f >= 1.0:
        return b
    f = max(f, 0.0)
    ratios = {k: (1 - f) * a.ratios.get(k, 1.0) + f * v for k, v in b.ratios.items()}
    return replace(b, R_wt=Q.slerp(a.R_wt, b.R_wt, f), t_wt=(1 - f) * a.t_wt + f * b.t_wt,
                   mount_rot=Q.slerp(a.mount_rot, b.mount_rot, np.full(len(b.mount_rot), f)),
                   mount_off=(1 - f) * a.mount_off + f * b.mount_off, ratios=ratios)


def fixed_tpose(character):
    """The character as it is, its T-pose's forward kinematics made once
    (read-only): the live solve puts every block of frames through the
    retarget, which reads it many times a call (the batch once a take).
    A shallow copy: the skeleton, roles and T-pose are the character's."""
    c = replace(character)
    c.tpose_fk = _Made(character.tpose_fk())
    return c


class _Made:
    """A result made once, read-only (picklable: the calibrations' process gets it)."""

    def __init__(self, value):
        for a in value:
            a.flags.writeable = False
        self.value = value

    def __call__(self):
        return self.value


def check_sites(sites) -> None:
    """DataError unless the sites hold every sensor the solve needs."""
    for s in REQUIRED_SITES:
        if s not in sites:
            raise DataError(f"no {s} sensor among the sites ({', '.join(sites)}); the live solve "
                            f"needs {', '.join(REQUIRED_SITES)} (chest optional)")


class OnlineSolver:
    """See the module docstring. pose: what the status asks for ("T-pose")."""

    def __init__(self, character, sites, rate_hz: float, full_scale_m: float, opts: SolveOptions | None = None,
                 calibrate_async=None, pose: str = "T-pose"):
        self.sites = tuple(sites)
        check_sites(self.sites)
        self.character = fixed_tpose(character)
        self.rate = float(rate_hz)
        self.full_scale_m = float(full_scale_m)
        opts = opts or SolveOptions()
        self.foot_lock = opts.foot_lock
        self.opts = replace(opts, foot_lock=False, workers=1)      # the contacts are ours (FootContacts)
        self.pose = pose
        self.run_async = calibrate_async or _Now
        self.lag = smoothing_lag(self.rate)
        self.clean = CausalClean(self.sites, self.rate, full_scale_m)
        self.smooth = FixedLagSmoother(smoothing_kernel(self.rate, self.lag), self.lag)
        # as the batch solve: the IK on the actor model, then onto the character (retarget.py)
        self.template = RT.actor_template(self.character)
        self.actor = None
        self.tpose = None
        self.frames = 0                       # frames pushed
        self.solved = 0
        self.arrivals: list = []              # arrival times of the frames the smoother still holds
        self.next_out = 0                     # frame number of the smoother's next answer
        self.buf = _Buffer()
        self.cal: Calibration | None = None
        self.cal_from: Calibration | None = None
        self.cal_to: Calibration | None = None
        self.blend_at = 0                     # frames solved when the current blend began
        self.hold: tuple[int, int] | None = None   # the hold, frame numbers
        self.hold_open = False                # the hold went on to the end of the buffer when found
        self.chest_ok = True
        self.sites_found: tuple | None = None    # the sites the last hold read, when not the log's
        self.mark_at: int | None = None       # frame number of the last Enter not yet calibrated on
        self.last_check = -(1 << 30)
        self.cal_frames = 0                   # buffer frames at the last calibration
        self.refining = True
        self.job = None                       # the calibration under way: (future, kind, buffer first frame)
        self.calibrations = 0
        self.refinements = 0
        self.messages: list[str] = []
        self.problem = ""                     # why the last calibration attempt failed
        self.contacts: FootContacts | None = None
        self.hold_floor: HoldFloor | None = None
        self.consts: dict | None = None
        self.gone: set = set()

    # ------------------------------------------------------------ inputs
    def mark(self) -> None:
        """Enter: the actor is in the calibration pose now (calibrate, or recalibrate, on this hold)."""
        self.mark_at = self.frames
        if self.cal is not None:
            # a new hold: the stances before it may be of another setup
            self.buf.keep_from(max(self.buf.first, self.frames - int(PRE_HOLD_S * self.rate)))
        self.last_check = -(1 << 30)

    def break_stream(self) -> Solved | None:
        """The stream stopped (a gap): answer for the frames the smoother holds,
        and start afresh when it comes back."""
        out = None
        rest = self.smooth.flush()
        if len(rest):
            out = self._solve(rest)
        self.clean.new_stretch()
        if self.contacts is not None:
            self.contacts.reset()
        self.arrivals = []
        self.next_out = self.frames
        return out

    def push(self, t, pos, quat, valid) -> Solved | None:
        """A block of frames: t (n,) arrival times, pos (n, S, 3), quat (n, S, 4), valid (n, S)."""
        n = len(t)
        if n == 0:
            return None
        self._buffer(np.asarray(t, dtype=float), pos, quat, valid)
        (p, q), (pb, qb) = self.clean.push(pos, quat, valid)
        self._watch_sensors()
        self.frames += n
        self.arrivals.extend(np.asarray(t, dtype=float).tolist())
        x = self.smooth.push(np.concatenate([p, q], axis=-1), np.concatenate([pb, qb], axis=-1))
        self._calibration()
        if len(x) == 0:
            return None
        return self._solve(x)

    # ------------------------------------------------------------ solving
    def _solve(self, x) -> Solved | None:
        m = len(x)
        idx = np.arange(self.next_out, self.next_out + m)
        arr = np.array(self.arrivals[:m])
        del self.arrivals[:m]
        self.next_out += m
        if self.cal is None or not np.isfinite(x).all():
            return None
        cal = self._current_cal(m)
        wpos, wquat = cal.to_world(x[..., :3], Q.normalize(x[..., 3:]))
        tg = dict(self.consts, wpos=wpos, wquat=wquat)
        feet = sensor_bones(cal, wpos, wquat, ["left_foot", "right_foot"])
        ank = np.stack([feet["left_foot"][1], feet["right_foot"][1]], axis=1)
        w = None
        if self.foot_lock:
            ank, w = self.contacts.push(ank, weights=True)
        tg["p_left_ankle"], tg["p_right_ankle"] = ank[:, 0], ank[:, 1]
        rot, trans, _ = body_ik.ik_block(self.actor, cal, tg, self.opts, self.chest_ok, self.tpose)
        if self.actor is not self.character:
            # (its feet are kept on the floor, not pinned over contacts: those the batch sees whole)
            rot, trans, _ = RT.retarget(self.actor, self.character, rot, trans, {}, self.rate, self.opts)
        elif w is not None and self.hold_floor is not None and self.opts.floor:
            # the actor's own rig: the body rises where planted feet sink below the hold's floor
            RT.raise_root(self.character, rot, trans, self.hold_floor.push(ank[..., 1], w))
        self.solved += m
        return Solved(idx, arr, rot, trans)

    def _current_cal(self, m: int) -> Calibration:
        if self.cal_from is not None:
            f = (self.solved + m - self.blend_at) / max(BLEND_S * self.rate, 1.0)
            self.cal = mix_calibrations(self.cal_from, self.cal_to, f)
            if f >= 1.0:
                self.cal_from = None
        return self.cal

    # ------------------------------------------------------------ calibration
    def _buffer(self, t, pos, quat, valid) -> None:
        self.buf.add(t, pos, quat, valid)
        if self.cal is not None and self.refining and self.buf.frames > REFINE_MAX_S * self.rate:
            self.refining = False
            self.messages.append(f"calibration kept from here on ({REFINE_MAX_S:g} s of the take read)")
        if self.cal is None or not self.refining or self.mark_at is not None:
            limit = int(WAIT_BUFFER_S * self.rate)
            if self.buf.frames > 2 * limit:
                self.buf.keep_from(self.buf.first + self.buf.frames - limit)

    def _streams(self) -> SensorStreams:
        t, p, q, v = self.buf.arrays()
        return SensorStreams(t - t[0], p, q, v, self.sites, self.rate, self.full_scale_m)

    def _calibration(self) -> None:
        if self.job is not None:
            fut, kind, first = self.job
            if not fut.done():
                return
            self.job = None
            self._finished(fut, kind, first)
        if self.buf.frames < 2:
            return
        waiting = self.cal is None or self.mark_at is not None
        if waiting:
            if self.frames - self.last_check < CHECK_S * self.rate:
                return
            self.last_check = self.frames
            near = None if self.mark_at is None else max(self.mark_at - self.buf.first, 0)
            self._start(near, "hold")
        elif self.refining and self.hold is not None:
            n = self.buf.frames
            if n >= max(self.cal_frames * (1 + REFINE_GROWTH), self.cal_frames + REFINE_MIN_S * self.rate) \
                    or self.hold_open and n >= self.cal_frames + REFINE_MIN_S * self.rate:
                self._start(self.hold[0] - self.buf.first, "refine")

    def _start(self, near, kind) -> None:
        trust = near is not None and kind == "hold" and self.frames - self.mark_at > MARK_WAIT_S * self.rate
        self.job = (self.run_async(calibrate_buffer, self._streams(), self.template, self.opts, near, trust,
                                   self.template is self.character, kind == "hold"), kind, self.buf.first)

    def _finished(self, fut, kind, first) -> None:
        try:
            cal, (a, b), frames, chest_ok, actor = fut.result()
        except NoHold:
            self.problem = ""
            return
        except SitesWrong as e:
            self.sites_found = e.args[1]
            if str(e) != self.problem:
                self.messages.append(str(e))
            self.problem = str(e)
            return
        except Mocap7Error as e:
            if str(e) != self.problem:
                self.messages.append(f"cannot calibrate yet: {e}")
            self.problem = str(e)
            return
        self.problem = ""
        still = b >= frames - 1
        if kind == "hold" and still and (b - a) < HOLD_MIN_S * self.rate:
            return                                      # the hold goes on: calibrate when it has lasted
        self.cal_frames = frames
        self.hold_open = still
        self.chest_ok = chest_ok
        hold = (first + a, first + b)
        new_hold = kind == "hold"
        self.hold = hold
        if new_hold:
            self.mark_at = None
            self.refining = True
            self.buf.keep_from(hold[0] - int(PRE_HOLD_S * self.rate))
            self.calibrations += 1
            fit = cal.actor.get("fit_rms_sigma", 0.0)
            held = {"T": "T-pose", "N": "N-pose"}.get(cal.actor.get("pose"), self.pose)
            self.messages.append(f"calibrated on the {held} held from frame {hold[0]} to {hold[1]} "
                                 f"({(hold[1] - hold[0]) / self.rate:.1f} s; strap sites fit {fit:.1f} sigma)")
            self.sites_found = None
            if fit > FIT_TRUST_SIGMA:
                self.messages.append("the pose fits poorly (a loose strap, a swapped bird, a moving or far hold?): "
                                     "the character's own proportions are used; hold still, arms out, within "
                                     "2 m of the transmitter and press Enter to calibrate again")
        else:
            self.refinements += 1
        self._actor(actor, cal)
        if self.cal is None:
            self.cal = cal
            self._first_calibration(cal)
        else:
            self.cal_from, self.cal_to, self.blend_at = self.cal, cal, self.solved

    def _actor(self, actor, cal: Calibration) -> None:
        """The actor model a calibration measured (calibrate_buffer), and what the IK reads off it."""
        if actor is not self.template:
            actor = fixed_tpose(actor)
        if self.actor is not None and actor.skeleton.offsets.shape == self.actor.skeleton.offsets.shape \
                and np.array_equal(actor.skeleton.offsets, self.actor.skeleton.offsets):
            return
        self.actor = actor
        self.tpose = tpose_m(actor)
        S = len(self.sites)
        self.consts = {k: val for k, val in sensor_targets(actor, cal, np.zeros((2, S, 3)), np.tile(Q.IDENTITY, (2, S, 1)),
                                                          self.rate, self.opts, self.chest_ok, {}).items()
                       if k.startswith(("pts_", "hinge_"))}

    def _first_calibration(self, cal: Calibration) -> None:
        # the feet's low level: the ankles' height in the hold
        a, b = self.hold[0] - self.buf.first, self.hold[1] - self.buf.first
        cs, _, _ = CL.clean(self._streams().slice(max(a, 0), max(b, a + 2)), smooth_hz=None)
        wpos, wquat = cal.to_world(cs.pos, cs.quat)
        feet = sensor_bones(cal, wpos, wquat, ["left_foot", "right_foot"])
        low = np.array([np.median(feet[f][1][:, 1]) for f in ("left_foot", "right_foot")])
        self.contacts = FootContacts(self.rate, low)
        self.hold_floor = HoldFloor(self.rate, low)

    # ------------------------------------------------------------ state
    def _watch_sensors(self) -> None:
        gone = {s for s, n in zip(self.sites, self.clean.missing) if n > GONE_S * self.rate}
        for s in sorted(gone - self.gone):
            self.messages.append(f"the {s} sensor sends no good data (held)")
        for s in sorted(self.gone - gone):
            self.messages.append(f"the {s} sensor is back")
        self.gone = gone

    def waiting_for(self) -> str:
        """What the solver waits for, in a few words ('' when it solves)."""
        if self.cal is None or self.mark_at is not None:
            return f"stand still in a {self.pose}"
        return ""

    def status(self) -> dict:
        return {"calibrated": self.cal is not None, "waiting_for": self.waiting_for(),
                "frames_in": self.frames, "frames_solved": self.solved, "held": self.frames - self.next_out,
                "calibrations": self.calibrations, "refinements": self.refinements,
                "problem": self.problem, "lag_frames": self.lag, "gone": sorted(self.gone),
                "sites": "not as the log says" if self.sites_found else ("as the log says" if self.cal else ""),
                "clean": dict(self.clean.counters)}

    def take_messages(self) -> list[str]:
        out, self.messages = self.messages, []
        return out
