"""`mocap7 live`: record a take exactly as `record` does and solve it as it
comes, streaming the character to live tools.

Two processes (the recorder's threads and the solver never share a GIL):
  * this one runs the Recorder (mocap7.device.recorder): the port, the log,
    Enter marks, reconnects, the status line. Its tap (`LiveTap`) hands
    every chunk it logged and every marker to the solver without ever
    waiting: a bounded queue (QUEUE_ITEMS chunks), the oldest dropped and
    counted when it is full, and a thread that writes it to a pipe;
  * the solver process (`SolverLoop`, forked before the port is opened)
    decodes the bytes (fob.Decoder), runs the causal solve
    (mocap7.solve.online) and hands each solved frame to the sinks (open /
    send / gap / poll / close: the VMC sender and the BVH stream of
    mocap7.export). Calibrations run in a worker process of its own (made
    at the first data, ended with it). It tells this process how it is
    doing (the status line's live part, lines to say) and, at the end, its
    counters and latencies.
(Measured and dropped: the tap fed from the port's reader thread instead of
after the log write: the handover's p99 went from 19-24 to 30-40 ms.)
The log never waits for the solver: a solver that stalls or falls behind
loses frames of the stream (frames older than MAX_BEHIND_S when it gets to
them are dropped, counted), never of the take. A solver that fails says so
once and the take goes on. After a kill -9 of this process the solver sees
its pipe close and ends.

`replay` runs the same solve over a recorded byte stream frame by frame,
without the clock: what the bench measures the accuracy with.

Conventions: times host monotonic seconds (time.monotonic: one clock for
both processes); frames as mocap7.solve.online (frame i = the i-th frame
decoded); a sink's t is the frame's number times the frame time.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .. import quat as Q
from ..errors import OutputError, UsageError
from ..fileio import atomic_output, check_output_path
from ..formats import fob
from ..skeleton import Motion
from ..take.streams import INCH

QUEUE_ITEMS = 2000            # chunks the tap holds for the solver (about 10 s of a 100 Hz flock)
STATUS_EVERY_S = 0.25         # the solver's status to the recorder
MAX_BEHIND_S = 0.5            # frames older than this when the solver gets to them are dropped
SILENT_S = 0.5                # no data this long: the streams are told there is a gap
RATE_PROBE_S = 1.5            # without --rate, the rate is measured over the first frames for this long
END_WAIT_S = 5.0              # at the end, how long the solver may take to finish its streams
STALL_ENV = "MOCAP7_LIVE_STALL"   # tests: the solver sleeps this many seconds once, after its first data

POSES = {"auto": "T-pose", "t": "T-pose", "n": "N-pose"}


class FrameDecoder:
    """Bytes as they come -> frames: pos (n, S, 3) metres in the transmitter
    frame, quat (n, S, 4) the sensors' orientations (the device's conjugate
    undone), valid (n, S) (as take.m7log reads a log)."""

    def __init__(self, birds: int, full_scale_in: float, addresses=None):
        self.dec = fob.Decoder(birds, full_scale_in, addresses)

    def feed(self, data: bytes):
        fb = self.dec.feed(data)
        return fb.pos_in * INCH, Q.normalize(Q.conj(fb.q_device)), fb.valid


# ---------------------------------------------------------------- settings

@dataclass
class LiveSettings:
    """What `mocap7 live` runs with: the recording's settings, the streams
    (`--vmc HOST:PORT`, `--bvh -|tcp://HOST:PORT`), the calibration pose
    (auto, T or N), a report file, the solve's options."""
    record: object                              # mocap7.device.recorder.RecordSettings
    vmc: str | None = None
    bvh: str | None = None
    pose: str = "auto"
    report: str | None = None
    opts: object = None                         # SolveOptions
    sinks: list = field(default_factory=list)   # more sinks (scripts, tests)


def solve_options(opts, pose: str):
    """The solve's options for a calibration pose (auto | T | N), and the
    words the status line uses for it."""
    from ..solve.options import SolveOptions
    opts = opts or SolveOptions()
    key = (pose or "auto").strip().lower()
    if key not in POSES:
        raise UsageError(f"--calibration-pose {pose}: expected auto, T or N")
    return (replace(opts, calibration_pose={"t": "T", "n": "N"}.get(key, "auto")),
            POSES[key] if key != "auto" else "T-pose or an N-pose")


def make_sinks(ls: LiveSettings, character, warn) -> list:
    """The sinks of --vmc and --bvh (mocap7.export; a bad spec is their one-line UsageError)."""
    from ..export.bvh_stream import open_bvh
    from ..export.vmc import open_vmc
    sinks = []
    if ls.vmc:
        sinks.append(open_vmc(ls.vmc, character, on_warning=warn))
    if ls.bvh:
        sinks.append(open_bvh(ls.bvh, character, on_warning=warn))
    return sinks + list(ls.sinks)


# ---------------------------------------------------------------- the tap (recorder side)

class LiveTap:
    """The recorder's tap (see mocap7.device.recorder): hands chunks and
    markers to the solver process through a bounded queue and a writer
    thread; reads the solver's status and lines to say. Never waits, never
    raises."""

    def __init__(self, to_solver, from_solver, items: int = QUEUE_ITEMS):
        self.q: queue.Queue = queue.Queue(items)
        self.conn = to_solver
        self.back = from_solver
        self.dropped_chunks = 0
        self.dropped_bytes = 0
        self.state: dict = {}
        self.lines: list[str] = []
        self.final: dict | None = None
        self.error: str | None = None
        self._dead = False
        self._thread = threading.Thread(target=self._forward, daemon=True, name="mocap7-live-tap")
        self._thread.start()

    # the recorder's calls
    def data(self, t: float, payload: bytes) -> None:
        self._put(("data", t, payload))

    def marker(self, t: float, kind: str, text: str) -> None:
        self._put(("marker", t, (kind, text)))

    def status(self) -> str:
        self._read()
        s = self.state
        if self.error:
            return "  | live: stopped"
        if not s:
            return "  | live: starting"
        if not s.get("calibrated") or s.get("waiting_for"):
            head = f"waiting: {s.get('waiting_for') or 'the calibration pose'}"
        else:
            head = "calibrated"
        dropped = s.get("dropped", 0) + self.dropped_frames(s.get("frame_bytes", 105))
        out = f"  | live: {head}, behind {s.get('behind', 0)} fr, dropped {dropped}"
        if s.get("gone"):
            out += f", no data: {','.join(s['gone'])}"
        if s.get("sites") == "not as the log says":
            out += ", BIRDS NOT AS THE LOG SAYS"
        return out

    def messages(self) -> list[str]:
        self._read()
        out, self.lines = self.lines, []
        return [f"live: {m}" for m in out]

    # ---
    def dropped_frames(self, frame_bytes: int) -> int:
        return self.dropped_bytes // max(frame_bytes, 1)

    def _put(self, item) -> None:
        if self._dead:
            return
        try:
            self.q.put_nowait(item)
            return
        except queue.Full:
            pass
        try:
            old = self.q.get_nowait()              # drop the oldest: the solver wants the newest
            if old[0] == "data":
                self.dropped_chunks += 1
                self.dropped_bytes += len(old[2])
            else:
                self.q.put_nowait(old)             # markers are kept (a few bytes)
                old = self.q.get_nowait()
                self.dropped_chunks += 1
                self.dropped_bytes += len(old[2]) if old[0] == "data" else 0
            self.q.put_nowait(item)
        except (queue.Empty, queue.Full):
            pass

    def _forward(self) -> None:
        while True:
            item = self.q.get()
            if item is None:
                return
            try:
                self.conn.send(item)
            except (OSError, ValueError, EOFError):
                self._dead = True                   # the solver is gone: the take goes on without it
                return

    def _read(self) -> None:
        try:
            while self.back.poll():
                kind, value = self.back.recv()
                if kind == "status":
                    self.state = value
                elif kind == "say":
                    self.lines.append(value)
                elif kind == "error":
                    self.error = value
                    self.lines.append(f"the live solve stopped ({value}); the recording goes on")
                elif kind == "done":
                    self.final = value
        except (OSError, EOFError, ValueError):
            if not self._dead and self.final is None and self.error is None:
                self.error = "the solver process ended"
                self.lines.append("the live solve stopped (its process ended); the recording goes on")
            self._dead = True

    def close(self, wait_s: float = END_WAIT_S) -> dict | None:
        """The take ended: let the solver finish; its final counters (or None)."""
        try:
            self.q.put(("end", time.monotonic(), None), timeout=1.0)
            self.q.put(None, timeout=1.0)
        except queue.Full:
            pass
        self._thread.join(wait_s)
        end = time.monotonic() + wait_s
        while self.final is None and self.error is None and time.monotonic() < end:
            if self.back.poll(0.05):
                self._read()
            elif self._dead:
                break
        self._read()
        return self.final


# ---------------------------------------------------------------- the solver process

class SolverLoop:
    """The solver process's work, message by message (testable in one
    process: `handle(messages)`, `idle()`, `finish()`). messages: ("data", t,
    bytes), ("marker", t, (kind, text)), ("end", t, None). out(kind, value)
    sends to the recorder's side; sinks get the solved frames."""

    def __init__(self, character, sites, birds: int, full_scale_in: float, rate_hz: float | None, opts,
                 pose_words: str, sinks, out, calibrate_apart: bool = True):
        """calibrate_apart: calibrate in a process of its own (made at the first
        message: a calibration holds the interpreter for tens of ms, which in
        a thread would hold the frames up); False: in place."""
        self.character = character
        self.sites = tuple(sites)
        self.birds = birds
        self.fs_in = float(full_scale_in)
        self.rate = rate_hz
        self.opts = opts
        self.pose_words = pose_words
        self.sinks = list(sinks)
        self.out = out
        self.dec = FrameDecoder(birds, full_scale_in)
        self.frame_bytes = fob.RECORD_BYTES * birds
        self.pool = None
        self.apart = calibrate_apart
        self.solver = None
        self.probe: list = []                 # frames before the rate is known: (t, pos, quat, valid)
        self.marks_early = 0
        self.decoded = 0
        self.pushed = 0
        self.dropped = 0
        self.offset = 0                       # frames dropped before the solver's frames: sink time
        self.solved = 0
        self.first_solved: int | None = None
        self.in_gap = False
        self.opened = False
        self.last_data = None
        self.last_status = 0.0
        self.lat_e2e: list = []
        self.lat_solver: list = []
        self.lat_pipe: list = []
        self.ended = False
        self.stall = float(os.environ.get(STALL_ENV, "0") or 0)
        self.sink_faults: set = set()

    # ------------------------------------------------------------ messages
    def handle(self, msgs) -> None:
        if self.apart and self.pool is None and any(m[0] == "data" for m in msgs):
            self.pool = _calibration_pool()
            self.apart = self.pool is not None
        block = []
        now = time.monotonic()
        for kind, t, payload in msgs:
            if kind == "data":
                self.lat_pipe.append(now - t)
                p, q, v = self.dec.feed(payload)
                if len(p):
                    block.append((np.full(len(p), t), p, q, v))
                self.last_data = t
            else:
                self._push(block)
                block = []
                if kind == "marker":
                    self._marker(*payload)
                elif kind == "end":
                    self.ended = True
        self._push(block)
        if self.stall > 0 and self.decoded:
            time.sleep(self.stall)            # tests: a solver stalled on purpose
            self.stall = 0.0
        self._status()

    def idle(self, now: float | None = None) -> None:
        """Nothing came for a while: tell the streams about a silence, keep them alive."""
        now = time.monotonic() if now is None else now
        if self.last_data is not None and not self.in_gap and now - self.last_data > SILENT_S:
            self._gap()
        for s in self.sinks:
            self._call(s, "poll")
        self._status(now)

    def finish(self) -> dict:
        if self.solver is not None:
            self._send(self.solver.break_stream())
        for s in self.sinks:
            self._call(s, "close")
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        return self.stats()

    # ------------------------------------------------------------ inner
    def _marker(self, kind: str, text: str) -> None:
        if kind == "calibration":
            if self.solver is not None:
                self.solver.mark()
            else:
                self.marks_early += 1
        elif kind == "gap":
            self._gap()
            self.dec = FrameDecoder(self.birds, self.fs_in)   # a partial record before the gap is lost

    def _gap(self) -> None:
        if self.solver is not None:
            self._send(self.solver.break_stream())
        if not self.in_gap:
            self.in_gap = True
            for s in self.sinks:
                self._call(s, "gap", True)

    def _push(self, block) -> None:
        if not block:
            return
        t = np.concatenate([b[0] for b in block])
        pos = np.concatenate([b[1] for b in block])
        quat = np.concatenate([b[2] for b in block])
        valid = np.concatenate([b[3] for b in block])
        self.decoded += len(t)
        if self.solver is None:
            self.probe.append((t, pos, quat, valid))
            if not self._start():
                return
            t, pos, quat, valid = (np.concatenate(x) for x in zip(*self.probe))
            self.probe = []
        now = time.monotonic()
        old = now - t > MAX_BEHIND_S
        if old.any() and self.solved:
            k = int(old.sum())
            k = min(k, len(t) - 1)            # the newest frame is always solved
            self._send(self.solver.break_stream())
            self.dropped += k
            self.offset += k
            t, pos, quat, valid = t[k:], pos[k:], quat[k:], valid[k:]
        self.pushed += len(t)
        self._send(self.solver.push(t, pos, quat, valid), newest=float(t[-1]))
        for m in self.solver.take_messages():
            self.out("say", m)

    def _start(self) -> bool:
        """Make the solver once the rate is known (given, or measured over RATE_PROBE_S)."""
        from ..solve.online import OnlineSolver
        if self.rate is None:
            t = np.concatenate([b[0] for b in self.probe])
            n = len(t)
            if t[-1] - t[0] < RATE_PROBE_S or n < 10:
                return False
            # frames of one read share its stamp: the slope of the stamps over the frame numbers
            self.rate = round(1.0 / np.polyfit(np.arange(n), t, 1)[0], 1)
            self.out("say", f"the flock runs at {self.rate:g} Hz (measured)")
        submit = self.pool.submit if self.pool is not None else None
        self.solver = OnlineSolver(self.character, self.sites, self.rate, self.fs_in * INCH, self.opts,
                                   calibrate_async=submit, pose=self.pose_words)
        for _ in range(self.marks_early):
            self.solver.mark()
        for s in self.sinks:
            self._call(s, "open", 1.0 / self.rate)
        self.opened = True
        return True

    def _send(self, solved, newest: float | None = None) -> None:
        """Solved frames to the sinks; newest: the arrival of the frame that let them
        be solved (None: flushed at the end of a stretch, not timed)."""
        if solved is None:
            return
        if self.in_gap:
            self.in_gap = False
            for s in self.sinks:
                self._call(s, "gap", False)
        ft = 1.0 / self.rate
        for i in range(len(solved.index)):
            tt = (int(solved.index[i]) + self.offset) * ft
            for s in self.sinks:
                self._call(s, "send", solved.rotations[i], solved.translations[i], tt)
        now = time.monotonic()
        if newest is not None:
            self.lat_e2e.extend((now - solved.arrival).tolist())
            self.lat_solver.append(now - newest)
        if self.first_solved is None and len(solved.index):
            self.first_solved = int(solved.index[0]) + self.offset
        self.solved += len(solved.index)

    def warn(self, message: str) -> None:
        """A sink's warning (its on_warning): said on the recorder's side."""
        self.out("say", message)

    def _call(self, sink, name, *args) -> None:
        if id(sink) in self.sink_faults:
            return
        try:
            getattr(sink, name)(*args)
        except Exception as e:       # a broken sink must not stop the solve (nor the take)
            self.sink_faults.add(id(sink))
            self.out("say", f"a stream failed ({type(e).__name__}: {e}); it is closed, the others go on")

    def _status(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if now - self.last_status < STATUS_EVERY_S:
            return
        self.last_status = now
        st = self.solver.status() if self.solver is not None else {}
        waiting = st.get("waiting_for", f"stand still in a {self.pose_words}")
        if st.get("problem") and not st.get("calibrated"):
            waiting = f"{waiting} ({st['problem']})"
        behind = self.decoded - self.dropped - self.pushed + st.get("held", 0)
        self.out("status", {"calibrated": bool(st.get("calibrated")), "waiting_for": waiting,
                            "behind": max(behind, 0),
                            "dropped": self.dropped, "gone": st.get("gone", []), "sites": st.get("sites", ""),
                            "frame_bytes": self.frame_bytes})

    def stats(self) -> dict:
        st = self.solver.status() if self.solver is not None else {}

        def ms(x, q):
            return round(float(np.percentile(np.asarray(x) * 1000.0, q)), 2) if len(x) else None
        return {"rate_hz": self.rate, "frames_decoded": self.decoded, "frames_solved": self.solved,
                "frames_dropped": self.dropped, "first_solved_frame": self.first_solved,
                "calibrations": st.get("calibrations", 0), "refinements": st.get("refinements", 0),
                "sites": st.get("sites", ""),
                "smoother_lag_frames": st.get("lag_frames"),
                "latency_ms": {"median": ms(self.lat_e2e, 50), "p99": ms(self.lat_e2e, 99),
                               "max": ms(self.lat_e2e, 100)},
                "solver_latency_ms": {"median": ms(self.lat_solver, 50), "p99": ms(self.lat_solver, 99),
                                      "max": ms(self.lat_solver, 100)},
                "handover_ms": {"median": ms(self.lat_pipe, 50), "p99": ms(self.lat_pipe, 99),
                                "max": ms(self.lat_pipe, 100)},
                "clean": st.get("clean", {})}


def _calibration_pool():
    """One worker process for the calibrations, forked now (while this process
    has no thread); None if it cannot be had (then they run in place)."""
    from concurrent.futures import ProcessPoolExecutor
    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork"), initializer=_orphan_guard,
                               initargs=(os.getpid(),))
    try:
        pool.submit(_warm).result(timeout=10.0)
    except Exception:
        pool.shutdown(wait=False, cancel_futures=True)
        return None
    return pool


def _orphan_guard(parent: int) -> None:
    """A worker ends with the process that made it (Linux: the parent-death signal)."""
    try:
        import ctypes
        ctypes.CDLL(None).prctl(1, signal.SIGKILL)      # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        os._exit(0)


def _warm() -> None:
    """What a calibration imports on its first call, imported before it is needed (numpy only:
    the solve imports no scipy, a test-only dependency)."""
    from ..solve import online, pipeline, setup  # noqa: F401


def solver_main(data_conn, status_conn, loop: SolverLoop, parent: int) -> None:
    """The solver process: read the tap's messages until the end (or the
    recorder's process is gone), then finish the streams."""
    # Ctrl-C and SIGTERM (`timeout`, `kill -- -PGID`: the whole group) are the recorder's to handle: it
    # stops the take and tells this process to finish its streams and report (its pipe closing ends it
    # if the recorder is gone)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        while not loop.ended:
            if data_conn.poll(0.05):
                msgs = []
                try:
                    while len(msgs) < 500 and (not msgs or data_conn.poll()):
                        msgs.append(data_conn.recv())
                except EOFError:
                    loop.ended = True
                loop.handle(msgs)
            else:
                if os.getppid() != parent:
                    break                                  # the recorder was killed
                loop.idle()
    except EOFError:
        pass
    except Exception as e:                                 # a bug: say it, the take goes on
        _tell(status_conn, "error", f"{type(e).__name__}: {e}")
    try:
        _tell(status_conn, "done", loop.finish())
    except Exception as e:
        _tell(status_conn, "error", f"{type(e).__name__}: {e}")


def _tell(conn, kind, value) -> None:
    try:
        conn.send((kind, value))
    except (OSError, ValueError):
        pass


# ---------------------------------------------------------------- the job

def run_live(ls: LiveSettings, character, status=None, stdin=None) -> dict:
    """Record `ls.record` as `mocap7 record` does and solve it live onto
    `character`, streaming to the sinks. Returns the recording's summary with
    the live solve's counters under "live"."""
    from ..device.recorder import Recorder
    from ..solve.online import check_sites

    cfg = ls.record
    if ls.bvh and ls.bvh.strip() == "-" and cfg.out == "-":
        raise UsageError("--bvh - and -o - both want stdout: give the take a file (-o TAKE.m7)")
    if cfg.out != "-":
        check_output_path(cfg.out, force=cfg.force)
    if ls.report:
        check_output_path(ls.report, force=True)
    check_sites(cfg.sites)
    opts, words = solve_options(ls.opts, ls.pose)
    ctx = multiprocessing.get_context("fork")             # before the port and any thread: nothing to copy
    data_r, data_w = ctx.Pipe(duplex=False)
    back_r, back_w = ctx.Pipe(duplex=False)
    loop = SolverLoop(character, cfg.sites, cfg.birds, cfg.full_scale_in, cfg.rate_hz, opts, words, [],
                      out=lambda kind, value: _tell(back_w, kind, value))
    loop.sinks = make_sinks(ls, character, loop.warn)
    for sink in loop.sinks:
        if getattr(sink, "url", None) and status is not None:
            status.write(f"live: BVH stream on {sink.url} (clients connect there)\n")
            status.flush()
    proc = ctx.Process(target=_child, args=(data_r, data_w, back_r, back_w, loop, os.getpid()),
                       name="mocap7-live-solver")
    proc.start()
    data_r.close()
    back_w.close()
    tap = LiveTap(data_w, back_r)
    try:
        summary = Recorder(cfg, status=status, stdin=stdin, tap=tap).record()
    finally:
        final = tap.close()
        proc.join(1.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(1.0)
        data_w.close()
    live = dict(final or {}, stream_error=tap.error, tap_dropped_chunks=tap.dropped_chunks,
                tap_dropped_frames=tap.dropped_frames(fob.RECORD_BYTES * cfg.birds))
    summary = dict(summary, live=live)
    if status is not None:
        for m in tap.messages():
            status.write(m + "\n")
        status.write(format_live(live) + "\n")
        status.flush()
    if ls.report:
        data = (json.dumps(summary, indent=1, sort_keys=True, default=str) + "\n").encode()
        try:
            with atomic_output(ls.report, force=True) as f:
                f.write(data)
        except OSError as e:
            raise OutputError(f"{ls.report}: cannot write ({e.strerror or e})") from None
    return summary


def _child(data_r, data_w, back_r, back_w, loop, parent):
    data_w.close()
    back_r.close()
    solver_main(data_r, back_w, loop, parent)


def format_live(s: dict) -> str:
    """The live solve's summary line."""
    if s.get("stream_error"):
        return f"live: the solve stopped ({s['stream_error']}); the take was recorded"
    if s.get("frames_decoded") is None:
        return "live: the solver did not report"
    lat = s.get("latency_ms") or {}
    dropped = s.get("frames_dropped", 0) + s.get("tap_dropped_frames", 0)
    head = (f"live: solved {s['frames_solved']} of {s['frames_decoded']} frames"
            f" ({s.get('calibrations', 0)} calibrations, {dropped} dropped)")
    if lat.get("median") is not None:
        head += f", latency median {lat['median']:.1f} ms, p99 {lat['p99']:.1f} ms"
    return head


# ---------------------------------------------------------------- replay

def replay(data: bytes, character, rate_hz: float, birds: int = 7, full_scale_in: float = 144.0,
           sites=None, opts=None, frames_per_push: int = 1):
    """The live solve over a recorded byte stream, `frames_per_push` frames at
    a time as if they arrived at rate_hz (no clock, no process): returns
    (Motion with frame i = decoded frame i (the frames before the first
    solved one hold it), the solver). None for the Motion if it never
    calibrated."""
    from ..device.emulator import split_frames
    from ..solve.online import OnlineSolver
    from ..take.streams import SITES
    sites = tuple(sites or SITES[:birds])
    dec = FrameDecoder(birds, full_scale_in)
    solver = OnlineSolver(character, sites, rate_hz, full_scale_in * INCH, opts)
    chunks = split_frames(data, birds)
    out = []
    n = 0
    for i in range(0, len(chunks), frames_per_push):
        pos, quat, valid = dec.feed(b"".join(chunks[i:i + frames_per_push]))
        t = (n + np.arange(len(pos))) / rate_hz
        n += len(pos)
        s = solver.push(t, pos, quat, valid)
        if s is not None:
            out.append(s)
    s = solver.break_stream()
    if s is not None:
        out.append(s)
    if not out:
        return None, solver
    J = character.skeleton.n
    rot = np.empty((n, J, 4))
    tr = np.empty((n, J, 3))
    idx = np.concatenate([s.index for s in out])
    rot[idx] = np.concatenate([s.rotations for s in out])
    tr[idx] = np.concatenate([s.translations for s in out])
    first = int(idx[0])
    rot[:first], tr[:first] = rot[first], tr[first]
    return Motion(character.skeleton, rot[:idx[-1] + 1], tr[:idx[-1] + 1], 1.0 / rate_hz), solver
