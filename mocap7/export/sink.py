"""The live outputs ("sinks"): what `mocap7 live` hands each solved frame to.

A sink is any object with these five methods (`Sink` below). Each is cheap
and never waits on a network peer or a client: it returns in well under a
millisecond, so a list of sinks can sit in a 100 Hz solver loop.

    open(frame_time)     once, before the first frame: the frame period in
                         seconds (headers are written, sockets start).
    send(rotations, translations, t)
                         one solved frame of the sink's character:
                         rotations (J, 4) local quaternions (w, x, y, z),
                         translations (J, 3) local, in the character's units
                         (mocap7.skeleton's Motion, one frame of it); t is the
                         frame's time on the take's clock in seconds (best:
                         the sample count x frame_time). Frames the solver
                         skipped show as jumps in t.
    gap(on)              the tracker's data stopped (True: the port vanished,
                         the birds went silent) or came back (False).
    poll()               nothing new to send: accept clients, send
                         keep-alives. Call it a few times a second while idle
                         (waiting for the calibration pose, in a gap); send()
                         and gap() do the same work.
    close()              end the stream (idempotent).

Problems on the way out (a receiver that is not there, a client too slow, a
closed pipe) never raise into the caller: each kind is said once, in one plain
line, through the `on_warning(message)` callable the sink was made with, and
the sink carries on (or ends itself quietly). Bad settings (an address that
cannot be parsed or resolved, a port already taken) raise a
mocap7.errors.Mocap7Error when the sink is made, before any recording starts.

The sinks: mocap7.export.vmc.VmcSender (the VMC protocol over OSC/UDP) and
mocap7.export.bvh_stream.BvhStream (stdout or a file) / BvhTcpServer (TCP);
mocap7.export.vmc.open_vmc and mocap7.export.bvh_stream.open_bvh make them
from the command line's `--vmc HOST:PORT` and `--bvh -|tcp://HOST:PORT`.
"""
from __future__ import annotations

import re
import sys
from typing import Callable, Protocol

import numpy as np

from ..errors import UsageError

Warn = Callable[[str], None]


class Sink(Protocol):
    def open(self, frame_time: float) -> None: ...
    def send(self, rotations: np.ndarray, translations: np.ndarray, t: float) -> None: ...
    def gap(self, on: bool) -> None: ...
    def poll(self) -> None: ...
    def close(self) -> None: ...


def stderr_warning(message: str) -> None:
    """The default on_warning: one line on stderr."""
    print(message, file=sys.stderr, flush=True)


class Warnings:
    """Says each kind of problem once through `on_warning`, counts them all."""

    def __init__(self, on_warning: Warn | None, prefix: str):
        self._say = on_warning or stderr_warning
        self.prefix = prefix
        self.said: set[str] = set()
        self.counts: dict[str, int] = {}

    def once(self, kind: str, message: str) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        if kind not in self.said:
            self.said.add(kind)
            try:
                self._say(f"{self.prefix}: {message}")
            except Exception:           # a broken callback must not break the stream
                pass


_HOST_PORT = re.compile(r"^(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:\[\]]*)):(?P<port>\d{1,5})$")


def parse_host_port(spec: str, label: str, default_host: str | None = None,
                    allow_zero: bool = False, example: str = "127.0.0.1:39539") -> tuple[str, int]:
    """'HOST:PORT' (or '[v6]:PORT'; ':PORT' with default_host) -> (host, port).
    Raises UsageError with a one-line reason that starts with `label` (the
    option and its value as the user gave them) and shows `example`."""
    m = _HOST_PORT.match(spec.strip()) if isinstance(spec, str) else None
    if not m:
        raise UsageError(f"{label}: expected HOST:PORT (e.g. {example})")
    host = m.group("v6") or m.group("host") or default_host
    if not host:
        raise UsageError(f"{label}: no host before the ':' (e.g. {example})")
    port = int(m.group("port"))
    lo = 0 if allow_zero else 1
    if not lo <= port <= 65535:
        raise UsageError(f"{label}: port must be {lo}..65535, got {port}")
    return host, port


def check_frame(rotations, translations, joints: int) -> tuple[np.ndarray, np.ndarray]:
    """The frame as float arrays (J, 4), (J, 3); ValueError (a caller's bug,
    not a user's) for other shapes."""
    r = np.asarray(rotations, dtype=np.float64)
    x = np.asarray(translations, dtype=np.float64)
    if r.shape != (joints, 4) or x.shape != (joints, 3):
        raise ValueError(f"a frame must be rotations ({joints}, 4) and translations ({joints}, 3), "
                         f"got {r.shape} and {x.shape}")
    return r, x
