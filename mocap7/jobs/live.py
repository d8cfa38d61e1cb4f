"""`mocap7 live`: record a take exactly as `record` does and solve it as it
comes, streaming the character to live tools.

Two processes:
  * this one runs the Recorder (mocap7.device.recorder): the port, the log,
    Enter marks, reconnects, the status line. Its tap (`LiveTap`) hands
    every chunk it logged and every marker to the solver without ever
    waiting: a bounded queue, the oldest dropped (and counted) when it is
    full, a thread that writes it to a pipe;
  * the solver process (`solver_main`) decodes the bytes (fob.Decoder), runs
    the causal solve (mocap7.solve.online) and hands each solved frame to
    the sinks (open / send / gap / poll / close: the VMC sender and the BVH
    stream of mocap7.export). It tells this process how it is doing (the
    status line's live part, messages, at the end its counters).
The log never waits for the solver: a solver that stalls or falls behind
loses frames of the stream, never of the take.

`replay` runs the same solve over a recorded take, frame by frame, without
the clock: what the bench measures the accuracy with.

Conventions: times host monotonic seconds (time.monotonic: one clock for
both processes); frames as mocap7.solve.online (frame i = the i-th frame
decoded).
"""
from __future__ import annotations

import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from .. import quat as Q
from ..formats import fob
from ..skeleton import Motion
from ..take.streams import INCH

QUEUE_ITEMS = 2000            # chunks the tap holds for the solver (about 10 s of a 100 Hz flock)
STATUS_EVERY_S = 0.25         # the solver's status to the recorder
MAX_BEHIND_S = 0.5            # frames older than this when the solver gets to them are dropped
RATE_PROBE_S = 1.0            # without --rate, the rate is measured over the first frames for this long
STALL_ENV = "MOCAP7_LIVE_STALL"   # tests: the solver sleeps this many seconds once, after its first frames


class FrameDecoder:
    """Bytes as they come -> frames: pos (n, S, 3) metres in the transmitter
    frame, quat (n, S, 4) the sensors' orientations (the device's conjugate
    undone), valid (n, S) (as take.m7log reads a log)."""

    def __init__(self, birds: int, full_scale_in: float, addresses=None):
        self.dec = fob.Decoder(birds, full_scale_in, addresses)

    def feed(self, data: bytes):
        fb = self.dec.feed(data)
        return fb.pos_in * INCH, Q.normalize(Q.conj(fb.q_device)), fb.valid

    @property
    def counters(self) -> dict:
        return self.dec.counters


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
