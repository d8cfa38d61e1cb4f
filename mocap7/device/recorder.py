"""The record loop: configure a flock, stream raw bytes into a log, survive disconnects.

One thread owns the port. Every read goes to the log as one chunk stamped
with `time.monotonic()` (the bytes exactly as read); a live `fob.Decoder`
only feeds the status line. Markers: Enter on stdin (or the countdown) ->
``calibration``; no data for `stall_timeout` s or a vanished port ->
``gap`` (text: the reason), then the port is reopened every 0.5 s,
reconfigured, and ``reconnect`` is marked when the stream resumes -- all in
the same file. SIGINT / SIGTERM / `--duration` stop the stream and close the
log cleanly (end record with the summary).

Nothing is written before the flock is configured and checked, so a bad port
or flock leaves no file; a take that never delivered a byte is deleted.

A tap (`mocap7 live`'s solver) may watch the take: `tap.data(t, bytes)`
after each chunk is logged, `tap.marker(t, kind, text)` after each marker,
`tap.status()` -> text added to the status line, `tap.messages()` -> lines
to say. Each returns at once and never raises: the log never waits for it.
"""
from __future__ import annotations

import os
import queue
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

from .. import __version__
from ..errors import DeviceError
from ..fileio import check_output_path
from ..formats import fob
from ..take import m7log
from .serial import FlockDevice

STALL_TIMEOUT_S = 2.0
RETRY_INTERVAL_S = 0.5


@dataclass
class RecordSettings:
    port: str
    out: str
    baud: int = 115200
    birds: int = 7
    sites: list = field(default_factory=lambda: ["hip", "chest", "head", "left_hand", "right_hand",
                                                  "left_foot", "right_foot"])
    rate_hz: float | None = None
    full_scale_in: float = 144.0
    hemisphere: str = "forward"
    duration: float | None = None
    meta: dict = field(default_factory=dict)
    force: bool = False
    calibrate_countdown: float | None = None
    reset: bool = True
    stall_timeout: float = STALL_TIMEOUT_S
    status_interval: float = 0.5


class _PortReader(threading.Thread):
    """Owns the port while streaming: every read -> ("data", t_mono, bytes) on the queue;
    a vanished port -> ("error", t_mono, message) and the thread ends. Keeps
    reading while the main thread writes and fsyncs, so a slow disk never
    overruns the serial buffer."""

    def __init__(self, dev: FlockDevice, q: "queue.Queue"):
        super().__init__(daemon=True, name="mocap7-port-reader")
        self.dev = dev
        self.q = q
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.is_set():
            try:
                data = self.dev.read_available(0.05)
            except DeviceError as e:
                self.q.put(("error", time.monotonic(), str(e)))
                return
            if data:
                self.q.put(("data", time.monotonic(), data))


class Recorder:
    """Run `record()` once; `stop()` (or a signal) ends it cleanly."""

    def __init__(self, cfg: RecordSettings, status=None, stdin=None, tap=None):
        self.cfg = cfg
        self.tap = tap
        self.status = status if status is not None else sys.stderr
        self.stdin = stdin
        self._stop = False
        self.dec = fob.Decoder(cfg.birds, cfg.full_scale_in)
        self.gaps = 0
        self.reconnects = 0
        self.calibrations = 0
        self.writer = None
        self.dev = None
        self._status_shown = False

    # ------------------------------------------------------------ helpers
    def stop(self, *_):
        self._stop = True

    def _say(self, msg: str) -> None:
        if self.status is None:
            return
        if self._status_shown and self._tty():
            self.status.write("\n")
        self._status_shown = False
        self.status.write(msg + "\n")
        self.status.flush()

    def _tty(self) -> bool:
        try:
            return self.status.isatty()
        except (AttributeError, ValueError):
            return False

    def _status_line(self, t0: float) -> str:
        c = self.dec.counters
        now = time.monotonic()
        el = now - t0
        last_t, last_n = getattr(self, "_last_rate_point", (t0, 0))
        fps = (c["frames"] - last_n) / (now - last_t) if now > last_t else 0.0
        self._last_rate_point = (now, c["frames"])
        miss = ",".join(str(m) for m in c["missing_records"])
        return (f"rec {el:7.1f} s  {c['frames']} frames  {fps:6.1f} fr/s  dropouts [{miss}]  "
                f"resyncs {c['resyncs']}  gaps {self.gaps}  calib {self.calibrations}")

    def _show(self, t0: float) -> None:
        if self.status is None:
            return
        line = self._status_line(t0)[:150] + (self.tap.status() if self.tap is not None else "")
        if self._tty():
            self.status.write("\r" + line + "\x1b[K")
            self._status_shown = True
        else:
            self.status.write(line + "\n")
        self.status.flush()

    def _header(self, found: dict) -> dict:
        c = self.cfg
        return m7log.make_header({
            "source": "record",
            "device": {
                "model": "Ascension Flock of Birds", "model_id": found.get("model_id"),
                "port": c.port, "baud": c.baud, "birds": c.birds, "addresses": list(range(1, c.birds + 1)),
                "sites": list(c.sites), "record_format": "POSITION/QUATERNION group mode",
                "record_bytes": fob.RECORD_BYTES, "full_scale_in": c.full_scale_in,
                "hemisphere": c.hemisphere, "quaternion_convention": "conjugate-scalar-first",
                "rate_hz": c.rate_hz, "flock_status": found.get("flock_status"),
                "extended_range_transmitter": found.get("extended_range_transmitter"),
            },
            "take": dict(c.meta),
            "tool_version": __version__,
            "t_mono_start": time.monotonic(),
            "host": os.uname().nodename if hasattr(os, "uname") else None,
        })

    def _connect(self) -> dict:
        c = self.cfg
        dev = FlockDevice(c.port, c.baud, c.birds, c.full_scale_in, c.hemisphere, reset=c.reset)
        dev.open()
        try:
            found = dev.configure(c.rate_hz)
        except BaseException:
            dev.close()
            raise
        self.dev = dev
        return found

    def _poll_stdin(self, now: float) -> None:
        """Each newline on stdin (Enter) marks the calibration pose; never blocks."""
        f = self.stdin
        if f is None:
            return
        try:
            fd = f.fileno()
            r, _, _ = select.select([fd], [], [], 0)
            data = os.read(fd, 4096) if r else None
        except (OSError, ValueError, AttributeError):
            self.stdin = None
            return
        if data is None:
            return
        if not data:                     # EOF: no more keyboard
            self.stdin = None
            return
        self._line = getattr(self, "_line", b"") + data
        while b"\n" in self._line:
            text, self._line = self._line.split(b"\n", 1)
            self._mark(now, "calibration", text.decode("utf-8", "replace").strip())
            self.calibrations += 1
            self._say(f"calibration pose marked at {now - self._t0:.2f} s")

    # ------------------------------------------------------------ main loop
    def record(self) -> dict:
        c = self.cfg
        if c.out != "-":
            check_output_path(c.out, force=c.force)
        if len(c.sites) != c.birds:
            raise DeviceError(f"--map names {len(c.sites)} sites for {c.birds} birds")
        found = self._connect()
        self._say(f"flock on {c.port}: {c.birds} birds, model {found.get('model_id')!r}, "
                  f"status {found['flock_status'][:2 * c.birds]}")
        old = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                old[sig] = signal.signal(sig, self.stop)
            except (ValueError, OSError):     # not in the main thread
                pass
        try:
            return self._run(found)
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)
            if self.dev is not None:
                self.dev.close()

    def _start_reader(self) -> None:
        self._reader = _PortReader(self.dev, self._q)
        self._reader.start()

    def _stop_reader(self) -> None:
        r = getattr(self, "_reader", None)
        if r is not None:
            r.halt.set()
            r.join(2.0)
            self._reader = None

    def _take(self, item) -> bool:
        """Handle one item from the reader; False when the port was lost."""
        kind, t, payload = item
        if kind == "data":
            self.writer.write_chunk(t, payload)
            if self.tap is not None:
                self.tap.data(t, payload)
            self.dec.feed(payload)
            self._bytes += len(payload)
            self._last_data = t
            return True
        self._stop_reader()
        self._lost(t, "port vanished", payload)
        return False

    def _drain(self) -> bool:
        ok = True
        while True:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                return ok
            if ok:
                ok = self._take(item)

    def _run(self, found: dict) -> dict:
        c = self.cfg
        try:
            self.writer = m7log.LogWriter(c.out, self._header(found), force=c.force)
        except BaseException:
            self.dev.close()
            raise
        w = self.writer
        t0 = self._t0 = time.monotonic()
        end = t0 + c.duration if c.duration else None
        countdown_at = t0 + c.calibrate_countdown if c.calibrate_countdown else None
        last_count = None
        self._q = queue.Queue()
        self._bytes = 0
        self.dev.start_stream()
        self._start_reader()
        self._last_data = time.monotonic()
        last_status = 0.0
        connected = True
        reason = "stopped"
        try:
            while not self._stop:
                now = time.monotonic()
                if end is not None and now >= end:
                    reason = "duration reached"
                    break
                if connected:
                    try:
                        item = self._q.get(timeout=0.05)
                    except queue.Empty:
                        item = None
                    if item is not None:
                        connected = self._take(item) and self._drain()
                        if not connected:
                            continue
                    now = time.monotonic()
                    if now - self._last_data >= c.stall_timeout:
                        self._stop_reader()
                        if not self._drain():
                            connected = False
                            continue
                        if time.monotonic() - self._last_data < c.stall_timeout:
                            self._start_reader()      # data came in just now after all
                            continue
                        if self._bytes == 0 and self.gaps == 0:
                            raise DeviceError(f"{c.port}: the flock was configured but sends no data "
                                              f"({c.stall_timeout:g} s after STREAM)")
                        self._lost(now, "no data", f"no data for {c.stall_timeout:g} s")
                        connected = False
                        continue
                else:
                    connected = self._reconnect(end)
                    if connected:
                        self._last_data = time.monotonic()
                        self._start_reader()
                    continue
                w.sync_if_due()
                self._poll_stdin(now)
                if self.tap is not None:
                    for m in self.tap.messages():
                        self._say(m)
                if countdown_at is not None:
                    left = int(countdown_at - now + 0.999)
                    if left != last_count and left > 0:
                        self._say(f"calibration pose in {left} ...")
                        last_count = left
                    if now >= countdown_at:
                        self._mark(now, "calibration", "countdown")
                        self.calibrations += 1
                        self._say("calibration pose marked (countdown)")
                        countdown_at = None
                if now - last_status >= (c.status_interval if self._tty() else max(2.0, c.status_interval)):
                    self._show(t0)
                    last_status = now
            self._stop_reader()
            self._drain()
        except BaseException:
            self._stop_reader()
            if self._bytes == 0:
                w.abort()
            else:
                w.close({"stopped": "error"})
            raise
        if self.dev is not None:
            self.dev.stop_stream()
        summary = self.summary(reason, time.monotonic() - t0, self._bytes)
        w.close(summary)
        self._say(self.format_summary(summary))
        return summary

    def _mark(self, t: float, kind: str, text: str) -> None:
        self.writer.marker(t, kind, text)
        if self.tap is not None:
            self.tap.marker(t, kind, text)

    def _lost(self, now: float, kind: str, text: str) -> None:
        self.gaps += 1
        self._mark(now, "gap", text)
        self.writer.sync()
        self._say(f"{self.cfg.port}: {text}; marked a gap, reconnecting ...")
        if self.dev is not None:
            self.dev.close()
            self.dev = None

    def _reconnect(self, end) -> bool:
        """Try to reopen and reconfigure until it works, `end` or stop."""
        while not self._stop and (end is None or time.monotonic() < end):
            try:
                self._connect()
                self.dev.start_stream()
            except DeviceError:
                if self.dev is not None:
                    self.dev.close()
                    self.dev = None
                t = time.monotonic() + RETRY_INTERVAL_S
                while time.monotonic() < t and not self._stop:
                    self.writer.sync_if_due()
                    time.sleep(0.05)
                continue
            self.reconnects += 1
            now = time.monotonic()
            self._mark(now, "reconnect", f"reconnected to {self.cfg.port}")
            self._say(f"{self.cfg.port}: reconnected, streaming again")
            return True
        return False

    def summary(self, reason: str, elapsed: float, total_bytes: int) -> dict:
        c = dict(self.dec.counters)
        return {"stopped": reason, "elapsed_s": round(elapsed, 3), "bytes": total_bytes,
                "measured_rate_hz": round(c["frames"] / elapsed, 3) if elapsed > 0 else None,
                "frames": c["frames"], "complete_frames": c["complete_frames"],
                "missing_records": sum(c["missing_records"]), "missing_per_bird": c["missing_records"],
                "resyncs": c["resyncs"], "bytes_discarded": c["bytes_discarded"],
                "gaps": self.gaps, "reconnects": self.reconnects, "calibration_marks": self.calibrations}

    def format_summary(self, s: dict) -> str:
        rate = s["frames"] / s["elapsed_s"] if s["elapsed_s"] > 0 else 0.0
        where = "" if self.cfg.out == "-" else f" -> {self.cfg.out}"
        return (f"recorded {s['frames']} frames in {s['elapsed_s']:.1f} s ({rate:.1f} fr/s), "
                f"{s['missing_records']} missing records, {s['resyncs']} resyncs, {s['gaps']} gaps, "
                f"{s['reconnects']} reconnects, {s['calibration_marks']} calibration marks "
                f"({s['stopped']}){where}")
