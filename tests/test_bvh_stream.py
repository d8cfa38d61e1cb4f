"""The BVH stream (mocap7.export.bvh_stream): to stdout or a file, and from
a TCP server. What is checked: the streamed text loads in our reader and in
three.js's BVHLoader and is the motion that was sent (FK positions); the
frame count of a file is right at every moment, even after a kill -9; a
piped copy ("Frames: 0") reads as a stream; a closed pipe ends the stream
with one line, no traceback; skipped frames and gaps keep the time base;
the TCP server listens on loopback, serves several clients from when they
connect, forgets those that leave, drops a slow one and one that talks,
and never raises into the caller."""
from __future__ import annotations

import inspect
import os
import shlex
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from mocap7 import quat as Q
from mocap7.character.model import Character, default_character
from mocap7.errors import OutputError, UsageError
from mocap7.export.bvh_stream import BvhStream, BvhTcpServer, open_bvh
from mocap7.formats import bvh
from mocap7.skeleton import Motion, fk

from conftest import ROOT
from test_gltf import needs_node, run_node

FT = 0.01


def moving(ch: Character, frames: int = 120, seed: int = 4) -> Motion:
    """A motion of `ch` that turns every joint well past +-180 degrees over
    the take and walks the root around."""
    rng = np.random.default_rng(seed)
    s = ch.skeleton
    t = np.arange(frames) * FT
    amp = rng.uniform(0.3, 1.2, (s.n, 3))
    rate = rng.uniform(1.0, 4.0, (s.n, 3))
    rot = Q.from_rotvec(amp[None] * np.sin(rate[None] * t[:, None, None]))
    spin = Q.from_axis_angle(np.array([0.0, 1.0, 0.0]), 3.0 * t)            # the hips keep turning
    rot[:, 0] = Q.mul(spin, rot[:, 0])
    tr = np.broadcast_to(s.offsets, (frames, s.n, 3)).copy()
    tr[:, 0, 0] += 50 * np.sin(t)
    tr[:, 0, 2] += 80 * t
    return Motion(s, rot, tr, FT)


def zero_root(ch: Character) -> Character:
    """`ch` with the root OFFSET at 0 (three.js adds the root OFFSET to its
    position channels; docs/interop.md)."""
    sk = ch.skeleton.copy()
    sk.offsets[0] = 0.0
    return Character(sk, dict(ch.roles), ch.tpose.copy(), ch.name)


def stream(sink, m: Motion, times=None, start: int = 0, stop: int | None = None):
    for f in range(start, m.frames if stop is None else stop):
        sink.send(m.rotations[f], m.translations[f], (f * FT) if times is None else times[f])


def positions(m: Motion) -> np.ndarray:
    return fk(m.skeleton, m.rotations, m.translations)[1]


def assert_same_motion(got: Motion, sent: Motion, frames=None, tol_cm=1e-3):
    a = positions(got)
    b = positions(sent)
    if frames is not None:
        b = b[frames]
    assert a.shape == b.shape
    err = np.abs(a - b).max()
    assert err < tol_cm, f"{err:.5f} cm"


# ---------------------------------------------------------------- stdout / a file

def test_a_file_stream_is_the_motion_and_matches_the_batch_writer(tmp_path):
    ch = default_character()
    m = moving(ch)
    p = tmp_path / "live.bvh"
    with open(p, "wb") as f:
        s = BvhStream(ch, f, on_warning=pytest.fail)
        s.open(FT)
        stream(s, m)
        s.close()
    got = bvh.load(str(p))
    assert got.frames == m.frames and got.frame_time == pytest.approx(FT)
    assert got.skeleton.names == ch.skeleton.names
    assert_same_motion(got, m)
    ref = tmp_path / "batch.bvh"
    bvh.write(str(ref), m)
    assert_same_motion(got, bvh.load(str(ref)))
    # the rotation channels are continuous from line to line (no +-360 jumps), like the batch writer's
    text = p.read_text()
    vals = np.array([ln.split() for ln in text[text.index("Frame Time"):].splitlines()[1:]], dtype=float)
    assert np.abs(np.diff(vals[:, 3:], axis=0)).max() < 60


def test_a_files_frame_count_is_right_at_every_moment(tmp_path):
    ch = default_character()
    m = moving(ch, 30)
    p = tmp_path / "live.bvh"
    f = open(p, "wb")
    s = BvhStream(ch, f, on_warning=pytest.fail)
    s.open(FT)
    assert bvh.load(str(p)).frames == 0
    for k in (1, 7, 30):
        stream(s, m, start=s.frames, stop=k)
        got = bvh.load(str(p))                  # read while the stream is open
        assert got.frames == k
        assert_same_motion(got, m, frames=slice(0, k))
    f.close()


def test_appending_keeps_frames_zero_and_reads_as_a_stream(tmp_path):
    ch = default_character()
    m = moving(ch, 12)
    p = tmp_path / "live.bvh"
    with open(p, "ab") as f:                    # pwrite would append: no count in place
        s = BvhStream(ch, f, on_warning=pytest.fail)
        s.open(FT)
        stream(s, m)
    assert "\nFrames: 0\n" in p.read_text()
    assert_same_motion(bvh.load(str(p)), m)


def streamed_pose(i, ch):
    """The pose of frame i, in the streamer (a separate process: it gets this
    function's source) and in the test: every joint turning, the hips
    spinning round and round, the root walking."""
    import numpy as np
    from mocap7 import quat as Q
    n = ch.skeleton.n
    k = np.arange(n)[:, None] + np.arange(3)[None]
    t = i * 0.01
    rot = Q.from_rotvec(0.6 * np.sin((1.0 + 0.37 * k) * t + k))
    rot[0] = Q.mul(Q.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.array(4.0 * t)), rot[0])
    tr = np.array(ch.skeleton.offsets, dtype=float)
    tr[0] += (30.0 * np.sin(t), 90.0, 50.0 * t)
    return rot, tr


STREAMER = inspect.getsource(streamed_pose).replace("{", "{{").replace("}", "}}") + """
import sys, time
from mocap7.character.model import Character, default_character
from mocap7.export.bvh_stream import BvhStream
ch = default_character()
sk = ch.skeleton.copy(); sk.offsets[0] = 0.0
ch = Character(sk, dict(ch.roles), ch.tpose.copy())
s = BvhStream(ch, on_warning=lambda msg: print(msg, file=sys.stderr, flush=True))
s.open({ft})
for i in range({n}):
    s.send(*streamed_pose(i, ch), i * {ft})
    if {sleep}: time.sleep({sleep})
s.close()
print("done", file=sys.stderr, flush=True)
"""


def streamer(n: int, sleep: float = 0.0) -> list[str]:
    return [sys.executable, "-c", STREAMER.format(ft=FT, n=n, sleep=sleep)]


def test_stdout_redirected_to_a_file_survives_kill_9(tmp_path):
    p = tmp_path / "live.bvh"
    with open(p, "wb") as out:
        proc = subprocess.Popen(streamer(100000, 0.001), stdout=out, stderr=subprocess.PIPE, cwd=ROOT)
        assert wait_until(lambda: p.read_bytes().partition(b"Frame Time:")[2].count(b"\n") > 50, timeout=60)
        proc.kill()
        proc.wait(timeout=10)
    got = bvh.load(str(p))
    lines = p.read_text().split("Frame Time:")[1].splitlines()[1:]
    assert 10 < got.frames <= len(lines) <= got.frames + 1     # the count is never ahead of the lines
    ch = zero_root(default_character())
    for i in (0, got.frames // 2, got.frames - 1):
        rot, tr = streamed_pose(i, ch)
        want = fk(ch.skeleton, rot[None], tr[None])[1][0]
        have = fk(got.skeleton, got.rotations[i:i + 1], got.translations[i:i + 1])[1][0]
        assert np.abs(want - have).max() < 1e-3


@needs_node
def test_three_js_reads_the_stream_redirected_to_a_file(tmp_path):
    p = tmp_path / "live.bvh"
    with open(p, "wb") as out:
        subprocess.run(streamer(150), stdout=out, stderr=subprocess.PIPE, cwd=ROOT, check=True, timeout=60)
    got = bvh.load(str(p))
    assert got.frames == 150
    frames = [0, 77, 149]
    res = run_node("three_bvh.mjs", p, ",".join(f"{f * FT:.9f}" for f in frames))
    ch = zero_root(default_character())
    for k, i in enumerate(frames):
        rot, tr = streamed_pose(i, ch)
        want = fk(ch.skeleton, rot[None], tr[None])[1][0]
        err = max(np.abs(np.array(res["positions"][n][k]) - want[j]).max() for j, n in enumerate(ch.skeleton.names))
        assert err * ch.skeleton.units_m < 1e-3, f"frame {i}: {err * 10:.4f} mm"


def test_a_piped_copy_says_frames_0_and_reads_as_a_stream(tmp_path):
    ch = default_character()
    m = moving(ch, 40)
    r, w = os.pipe()
    chunks = []
    reader = threading.Thread(target=lambda: chunks.extend(iter(lambda: os.read(r, 65536), b"")))
    reader.start()
    with os.fdopen(w, "wb") as f:
        s = BvhStream(ch, f, on_warning=pytest.fail)
        s.open(FT)
        stream(s, m)
        s.close()
    reader.join(10)
    os.close(r)
    text = b"".join(chunks).decode()
    assert "MOTION\nFrames: 0\nFrame Time: 0.01" in text
    p = tmp_path / "tee.bvh"
    p.write_text(text)
    assert_same_motion(bvh.load(str(p)), m)
    # a copy whose writer stopped mid-line keeps its whole lines
    p.write_text(text[:-25])
    assert_same_motion(bvh.load(str(p)), m, frames=slice(0, 39))


def test_a_closed_pipe_ends_the_stream_with_one_line_and_no_traceback():
    cmd = f"{shlex.join(streamer(3000))} | head -c 5000 > /dev/null; echo rc=${{PIPESTATUS[0]}} >&2"
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, cwd=ROOT, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines == ["bvh stream: the reader closed the pipe: the stream ends (the recording goes on)",
                     "done", "rc=0"], r.stderr


def test_a_write_error_ends_the_stream_once():
    class Full:
        def write(self, b):
            raise OSError(28, "No space left on device")

        def flush(self):
            pass
    said = []
    ch = default_character()
    s = BvhStream(ch, Full(), on_warning=said.append)
    s.open(FT)
    m = moving(ch, 5)
    stream(s, m)
    s.close()
    assert said == ["bvh stream: cannot write (No space left on device): the stream ends (the recording goes on)"]


def test_skipped_frames_and_gaps_are_held_so_line_n_is_time_n(tmp_path):
    ch = default_character()
    m = moving(ch, 20)
    p = tmp_path / "live.bvh"
    times = np.arange(20) * FT + 1.0                     # the clock's origin is the first frame
    times[10:] += 0.05                                   # five frames lost: a gap (or a solver that fell behind)
    keep = [f for f in range(20) if f != 4]              # and one frame the solver skipped
    with open(p, "wb") as f:
        s = BvhStream(ch, f, on_warning=pytest.fail)
        s.open(FT)
        for i in keep:
            if i == 10:
                s.gap(True)
                s.gap(False)
            s.send(m.rotations[i], m.translations[i], times[i])
        s.close()
    got = bvh.load(str(p))
    assert got.frames == 25 and s.held == 6
    src = [0, 1, 2, 3, 3, 5, 6, 7, 8, 9, 9, 9, 9, 9, 9] + list(range(10, 20))   # what each line shows
    assert_same_motion(got, m, frames=src)


def test_a_frame_that_is_not_finite_holds_the_last_pose(tmp_path):
    ch = default_character()
    m = moving(ch, 6)
    m.rotations[3, 5] = np.nan
    said = []
    p = tmp_path / "live.bvh"
    with open(p, "wb") as f:
        s = BvhStream(ch, f, on_warning=said.append)
        s.open(FT)
        stream(s, m)
    assert said == ["bvh stream: a frame with non-finite values: the last pose held instead"]
    assert_same_motion(bvh.load(str(p)), m, frames=[0, 1, 2, 2, 4, 5])


# ---------------------------------------------------------------- TCP

class Client:
    """A TCP client that reads everything on a thread (or nothing: slow=True)."""

    def __init__(self, address, slow: bool = False):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if slow:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.sock.connect(address)
        self.data = bytearray()
        self.thread = None
        if not slow:
            self.thread = threading.Thread(target=self._read, daemon=True)
            self.thread.start()

    def _read(self):
        while True:
            try:
                b = self.sock.recv(65536)
            except OSError:
                return
            if not b:
                return
            self.data += b

    def text(self, timeout: float = 10.0) -> str:
        """Everything until the server closes."""
        if self.thread:
            self.thread.join(timeout)
        return self.data.decode()

    def close(self):
        try:
            self.sock.shutdown(socket.SHUT_RDWR)    # wakes the reading thread; the server sees the close
        except OSError:
            pass
        self.sock.close()


def wait_until(cond, timeout: float = 5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def wait_clients(srv: BvhTcpServer, n: int) -> bool:
    """Until the server has taken in (or forgotten) clients to have n."""
    return wait_until(lambda: (srv.poll(), srv.clients)[1] == n)


def serving(frames: int, **kw):
    """The default character, a motion of it, an open server on any free
    port whose warnings are kept, and that list."""
    ch = default_character()
    said: list[str] = []
    srv = BvhTcpServer(ch, on_warning=said.append, **kw)
    srv.open(FT)
    return moving(ch, frames), srv, said


def test_the_server_listens_on_loopback_and_serves_clients_from_when_they_connect(tmp_path):
    ch = default_character()
    m = moving(ch, 60)
    srv = BvhTcpServer(ch, on_warning=pytest.fail)            # port 0: any free port
    assert srv.address[0] == "127.0.0.1" and srv.url == f"tcp://127.0.0.1:{srv.address[1]}"
    early = Client(srv.address)                               # waits in the backlog until open()
    srv.open(FT)
    stream(srv, m, stop=20)
    late = Client(srv.address)
    assert wait_clients(srv, 2)
    stream(srv, m, start=20)
    srv.close()
    a, b = early.text(), late.text()
    early.close()
    late.close()
    for text, first in ((a, 0), (b, 20)):
        assert text.startswith("HIERARCHY") and "\nFrames: 0\n" in text
        p = tmp_path / f"from{first}.bvh"
        p.write_text(text)
        got = bvh.load(str(p))
        assert_same_motion(got, m, frames=slice(first, 60))
    assert srv.served == 2


def test_a_client_that_leaves_is_forgotten_and_the_others_go_on(tmp_path):
    m, srv, said = serving(40)
    stay, leave = Client(srv.address), Client(srv.address)
    assert wait_clients(srv, 2)
    stream(srv, m, stop=10)
    leave.close()
    assert wait_clients(srv, 1)
    stream(srv, m, start=10)
    srv.close()
    assert said == []
    p = tmp_path / "stay.bvh"
    p.write_text(stay.text())
    assert_same_motion(bvh.load(str(p)), m)


def test_a_slow_client_is_dropped_and_the_others_get_every_line(tmp_path):
    m, srv, said = serving(50, max_pending=64 * 1024, sndbuf=16 * 1024)
    slow, fast = Client(srv.address, slow=True), Client(srv.address)
    assert wait_clients(srv, 2)
    n = 0
    while srv.clients == 2 and n < 20000:                     # never waits: the slow one's buffer fills
        srv.send(m.rotations[n % 50], m.translations[n % 50], n * FT)
        n += 1
    assert srv.clients == 1 and srv.dropped == 1
    assert len(said) == 1 and "is too slow" in said[0] and said[0].startswith("bvh tcp: client 127.0.0.1:")
    for k in range(n, n + 50):
        srv.send(m.rotations[k % 50], m.translations[k % 50], k * FT)
    srv.close()
    slow.close()
    p = tmp_path / "fast.bvh"
    p.write_text(fast.text())
    got = bvh.load(str(p))
    assert got.frames == n + 50
    assert_same_motion(got, m, frames=[k % 50 for k in range(n + 50)])


def test_a_client_that_sends_anything_is_disconnected():
    m, srv, said = serving(5)
    talker = Client(srv.address)
    talker.sock.sendall(b"GET / HTTP/1.0\r\n\r\n")
    assert wait_until(lambda: (srv.poll(), srv.dropped)[1] == 1)
    stream(srv, m)
    srv.close()
    assert srv.clients == 0 and len(said) == 1 and "sent data (this stream takes no input)" in said[0]
    talker.close()


def test_a_port_in_use_and_bad_specs_are_clear_errors():
    ch = default_character()
    a = BvhTcpServer(ch)
    with pytest.raises(OutputError, match=rf"--bvh tcp://127.0.0.1:{a.address[1]}: cannot listen there"):
        BvhTcpServer(ch, port=a.address[1])
    a.close()
    with pytest.raises(UsageError, match=r"--bvh ftp://x: expected - \(stdout\) or tcp://HOST:PORT"):
        open_bvh("ftp://x", ch)
    with pytest.raises(UsageError, match=r"--bvh tcp://studio: expected HOST:PORT \(e.g. tcp://127.0.0.1:7001\)"):
        open_bvh("tcp://studio", ch)
    with pytest.raises(UsageError, match=r"port must be 0\.\.65535"):
        open_bvh("tcp://127.0.0.1:99999", ch)
    s = open_bvh("tcp://:0", ch)
    assert isinstance(s, BvhTcpServer) and s.address[0] == "127.0.0.1"
    s.close()
    assert isinstance(open_bvh("-", ch), BvhStream)


def test_the_server_holds_at_most_a_second_after_a_long_gap(tmp_path):
    m, srv, said = serving(4)
    c = Client(srv.address)
    assert wait_clients(srv, 1)
    srv.send(m.rotations[0], m.translations[0], 0.0)
    srv.gap(True)
    srv.gap(False)
    srv.send(m.rotations[1], m.translations[1], 60.0)      # a minute without data
    srv.close()
    p = tmp_path / "gap.bvh"
    p.write_text(c.text())
    c.close()
    assert bvh.load(str(p)).frames == 1 + 100 + 1
    assert said == ["bvh tcp: a jump of 60.0 s: 1.0 s held, the stream's clock runs behind by the rest"]
