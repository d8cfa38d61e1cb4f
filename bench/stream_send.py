"""How long the live sinks' send() takes (mocap7.export.vmc / bvh_stream).

    .venv/bin/python bench/stream_send.py [--character CHAR] [--frames 3000] [--runs 3]

A moving motion of the character is sent frame by frame, as fast as it goes,
to the VMC sender (a UDP socket reads on 127.0.0.1), to the BVH stream into
a temp file (its frame count rewritten after every line) and to the BVH TCP
server with two reading clients. The readers run in forked processes, as
real receivers are other programs. Prints the median, 99th percentile and
maximum per run, in microseconds; the sinks are run interleaved, run after
run (the machine is shared: compare medians, the tails are other processes).
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from mocap7 import quat as Q  # noqa: E402
from mocap7.character.load import load_character  # noqa: E402
from mocap7.export.bvh_stream import BvhStream, BvhTcpServer  # noqa: E402
from mocap7.export.vmc import VmcSender  # noqa: E402


def drain(sock: socket.socket) -> None:
    """Read until the peer closes (TCP) or nothing comes for 3 s (UDP)."""
    while True:
        try:
            if not sock.recv(65536):
                return
        except OSError:
            return


def in_child(sock: socket.socket) -> int:
    pid = os.fork()
    if pid == 0:
        drain(sock)
        os._exit(0)
    return pid


def timed(sink, m) -> tuple[float, float, float]:
    sink.open(m.frame_time)
    ts = np.empty(m.frames)
    for i in range(m.frames):
        a = time.perf_counter()
        sink.send(m.rotations[i], m.translations[i], i * m.frame_time)
        ts[i] = time.perf_counter() - a
    sink.close()
    ts *= 1e6
    return float(np.median(ts)), float(np.percentile(ts, 99)), float(ts.max())


def vmc(ch, m):
    u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    u.bind(("127.0.0.1", 0))
    u.settimeout(3)
    pid = in_child(u)
    r = timed(VmcSender(ch, "127.0.0.1", u.getsockname()[1], on_warning=print), m)
    u.close()
    os.waitpid(pid, 0)
    return r


def bvh_file(ch, m):
    with tempfile.NamedTemporaryFile() as f:
        return timed(BvhStream(ch, f, on_warning=print), m)


def bvh_tcp(ch, m):
    s = BvhTcpServer(ch, on_warning=print)
    clients = [socket.create_connection(s.address) for _ in range(2)]
    pids = [in_child(c) for c in clients]
    s.open(m.frame_time)
    end = time.monotonic() + 2
    while s.clients < 2 and time.monotonic() < end:
        s.poll()
    r = timed(s, m)
    for c in clients:
        c.close()
    for p in pids:
        os.waitpid(p, 0)
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--character", default=None)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    ch = load_character(a.character)
    rng = np.random.default_rng(0)
    m = ch.tpose_motion(a.frames, 0.01)
    m.rotations[:] = Q.normalize(m.rotations + 0.2 * rng.standard_normal(m.rotations.shape))
    for run in range(a.runs):
        for name, fn in (("vmc", vmc), ("bvh file", bvh_file), ("bvh tcp x2", bvh_tcp)):
            med, p99, mx = fn(ch, m)
            print(f"run {run}  {name:11s} median {med:6.1f} us  p99 {p99:6.1f} us  max {mx:7.1f} us", flush=True)


if __name__ == "__main__":
    main()
