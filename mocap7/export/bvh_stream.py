"""The BVH stream: a character's hierarchy, then one motion line per frame.

Two sinks (mocap7.export.sink: open / send / gap / poll / close) for
pipelines and viewers that read BVH text as it is made:

  * BvhStream(character, out): to a binary file object, stdout by default
    (`mocap7 live ... --bvh - | tee live.bvh`), flushed after every frame;
  * BvhTcpServer(character, host, port): to every client of a TCP server.

The header is mocap7.formats.bvh's `dumps_header` (the hierarchy, MOTION,
Frames, Frame Time); a line holds the channel values of
`local_to_channels` for one frame (degrees in each joint's channel order and
the character's units, 4 decimals), each rotation channel kept within 180
degrees of the line before (the batch writer's unwrap, carried from line to
line).

The frame count. A stream does not know it; what readers do with it: Blender
reads every line after "Frame Time" and ignores the count, three.js's
BVHLoader reads exactly the count (and fails past the last line),
mocap7.formats.bvh reads the count (and takes "Frames: 0" followed by lines
as a stream: all its lines). So:
  * when the output is a regular file we can write at a place (`--bvh - >
    live.bvh`), the count is a fixed-width field that is rewritten in place
    (os.pwrite) after every line: at any moment, even after a kill -9, the
    file says how many whole lines it holds, and every reader loads it;
  * otherwise (a pipe, a terminal, a TCP client) it is "Frames: 0": unknown.
    Blender and mocap7 read such a copy; three.js needs the count written in.

The time base. Line n is the pose at n x Frame Time from the first frame
sent, as every BVH reader assumes: `send(..., t)` places the frame at
round((t - t_first) / frame_time); the frames the solver skipped, and the
time of a gap (the port vanished: `gap(True)` ... `gap(False)`, no frames),
are filled with the last pose held, so a gap shows as the character frozen
for its length. The TCP server holds at most `max_hold_s` (1 s) at once (a
viewer has no use for a burst of held lines); a longer gap shortens its
clock by the excess, said once through on_warning. A frame with non-finite
values is replaced by the last pose (warned once): never a wrong pose.

Faults never raise into the caller. stdout: a closed pipe (`| head`) ends the
stream quietly, once (one warning, no traceback, nothing more written, not
even at exit); other write errors (disk full) end it the same way. The
stream to stdout is written in the caller's thread: a reader that stops
reading holds the caller once the pipe's buffer is full (use the TCP server
for viewers that may stall). TCP: see BvhTcpServer.
"""
from __future__ import annotations

import errno
import os
import selectors
import socket
import stat
import sys

import numpy as np

from .. import quat as Q
from ..errors import DataError, OutputError, UsageError
from ..formats import bvh
from .sink import Warn, Warnings, check_frame, parse_host_port

#: Decimals of the motion lines (as mocap7.formats.bvh.write).
DECIMALS = 4
#: Width of the rewritable frame count of a seekable file.
COUNT_WIDTH = 10


class _Lines:
    """Motion lines of one skeleton: the rotation channels unwrapped from
    line to line; the time base; the last line, for holding.

    The channel values are those of mocap7.formats.bvh.local_to_channels
    (quat.to_euler in each joint's channel order, positions from the local
    translations), taken here for one frame at a time without its per-call
    set-up (one frame through local_to_channels and format_table costs
    about 0.3 ms; this, about 0.05 ms)."""

    def __init__(self, skeleton, decimals: int = DECIMALS):
        self.skel = skeleton
        self.decimals = decimals
        groups: dict[str, list[int]] = {}
        rot_cols, rot_src, pos_cols, pos_src = [], [], [], []
        c = 0
        for j, ch in enumerate(skeleton.channels):
            axes = "".join(n[0].upper() for n in ch if n.lower().endswith("rotation"))
            if axes and len(axes) != 3:
                raise DataError(f"joint {skeleton.names[j]}: {len(axes)} rotation channels are not supported "
                                "for output")
            if axes:
                groups.setdefault(axes, []).append(j)
            k = 0
            for n in ch:
                if n.lower().endswith("rotation"):
                    rot_cols.append(c)
                    rot_src.append((j, k))
                    k += 1
                else:
                    pos_cols.append(c)
                    pos_src.append(3 * j + "xyz".index(n[0].lower()))
                c += 1
        self.groups = [(axes, np.array(js)) for axes, js in groups.items()]
        self.rot_cols = np.array(rot_cols, dtype=int)
        self.rot_src = np.array([3 * j + k for j, k in rot_src], dtype=int)
        self.pos_cols = np.array(pos_cols, dtype=int)
        self.pos_src = np.array(pos_src, dtype=int)
        self.fmt = " ".join([f"%.{decimals}f"] * c) + "\n"
        self.n_channels = c
        self.prev: np.ndarray | None = None
        self.last: bytes | None = None
        self.t0: float | None = None
        self.next = 0                        # index of the next line

    def values(self, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """(C,) channel values of one frame (degrees, the skeleton's units),
        each rotation channel within 180 degrees of the previous line's."""
        eul = np.zeros((self.skel.n, 3))
        for axes, js in self.groups:
            eul[js] = np.degrees(Q.to_euler(rot[js], axes))
        v = np.empty(self.n_channels)
        v[self.pos_cols] = trans.reshape(-1)[self.pos_src]
        v[self.rot_cols] = eul.reshape(-1)[self.rot_src]
        if self.prev is not None and self.rot_cols.size:
            c = self.rot_cols
            d = v[c] - self.prev[c]
            v[c] = self.prev[c] + (d - 360.0 * np.round(d / 360.0))
        self.prev = v
        return v

    def line(self, v: np.ndarray) -> bytes:
        """The text of one line (no '-0.0000')."""
        self.last = (self.fmt % tuple((np.round(v, self.decimals) + 0.0).tolist())).encode()
        return self.last

    def holds(self, t: float, frame_time: float) -> int:
        """How many held lines go before the frame at time t (0 for the
        first frame, a frame on time or a late one)."""
        if self.t0 is None:
            self.t0 = float(t)
            return 0
        k = int(round((float(t) - self.t0) / frame_time))
        return max(0, k - self.next)


class _BvhSink:
    """What both BVH sinks share: the header, the lines, the time base."""

    prefix = "bvh stream"
    max_hold_s: float | None = None

    def __init__(self, character, on_warning: Warn | None = None, decimals: int = DECIMALS):
        self.skeleton = getattr(character, "skeleton", character)
        self.warnings = Warnings(on_warning, self.prefix)
        self.decimals = decimals
        self.frame_time = 0.0
        self.lines = _Lines(self.skeleton, decimals)
        self.frames = 0                      # lines made (sent frames and held ones)
        self.held = 0
        self._opened = self._ended = False
        self._in_gap = False

    def _header(self, frame_time: float, count: bytes) -> tuple[bytes, int]:
        """The header with `count` as the frame count, and the offset of the count in it."""
        h = bvh.dumps_header(self.skeleton, 0, frame_time)
        key = b"\nFrames: 0\n"
        i = h.rindex(key)
        at = i + len(b"\nFrames: ")
        return h[:at] + count + h[i + len(key) - 1:], at

    def _frame_bytes(self, rotations, translations, t: float) -> bytes | None:
        """The text for one sent frame: held lines for the time skipped, then its line."""
        r, x = check_frame(rotations, translations, self.skeleton.n)
        v = self.lines.values(r, x) if np.isfinite(r).all() and np.isfinite(x).all() else None
        n_hold = self.lines.holds(t, self.frame_time)
        if v is None:
            self.warnings.once("nan", "a frame with non-finite values: the last pose held instead")
            if self.lines.last is None:
                return None
            line = self.lines.last
        else:
            line = None
        cap = None if self.max_hold_s is None else max(1, int(round(self.max_hold_s / self.frame_time)))
        if cap is not None and n_hold > cap:
            self.warnings.once("long gap", f"a jump of {n_hold * self.frame_time:.1f} s: "
                                           f"{cap * self.frame_time:.1f} s held, the stream's clock "
                                           f"runs behind by the rest")
            n_hold = cap
        held = self.lines.last * n_hold if (n_hold and self.lines.last is not None) else b""
        if line is None:
            line = self.lines.line(v)
        n = (n_hold if held else 0) + 1
        self.lines.next += n
        self.frames += n
        self.held += n - 1
        return held + line

    def gap(self, on: bool) -> None:
        """Nothing is written for a gap: the next frame's held lines fill it."""
        self._in_gap = bool(on)
        self.poll()


class BvhStream(_BvhSink):
    """A sink that writes the BVH stream of `character` (or a Skeleton) to
    `out`, a binary file object (default: stdout), flushing after every
    frame. The frame count is kept up to date when `out` is a regular file
    that can be written at a place (not opened for appending)."""

    def __init__(self, character, out=None, on_warning: Warn | None = None, decimals: int = DECIMALS):
        super().__init__(character, on_warning, decimals)
        self.out = out if out is not None else sys.stdout.buffer
        self._fd: int | None = None
        self._count_at: int | None = None

    def _seekable_fd(self) -> int | None:
        try:
            fd = self.out.fileno()
            st = os.fstat(fd)
        except (AttributeError, OSError, ValueError):
            return None
        if not stat.S_ISREG(st.st_mode) or not hasattr(os, "pwrite"):
            return None
        try:
            import fcntl
            if fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_APPEND:
                return None              # pwrite would append (Linux)
        except (ImportError, OSError):
            return None
        return fd

    def _end(self, e: OSError) -> None:
        self._ended = True
        if isinstance(e, BrokenPipeError) or e.errno == errno.EPIPE:
            self.warnings.once("closed", "the reader closed the pipe: the stream ends "
                                         "(the recording goes on)")
            self._silence_stdout()
        else:
            self.warnings.once("write", f"cannot write ({e.strerror or e}): the stream ends "
                                        "(the recording goes on)")

    def _silence_stdout(self) -> None:
        """After a broken pipe on stdout, point fd 1 at /dev/null, so that
        what is left in Python's buffer does not fail again at exit."""
        try:
            if self.out is sys.stdout.buffer or self.out.fileno() == 1:
                null = os.open(os.devnull, os.O_WRONLY)
                os.dup2(null, 1)
                os.close(null)
        except (AttributeError, OSError, ValueError):
            pass

    def _write(self, data: bytes) -> None:
        if self._ended:
            return
        try:
            self.out.write(data)
            self.out.flush()
            if self._count_at is not None:
                os.pwrite(self._fd, f"{self.frames:<{COUNT_WIDTH}d}".encode(), self._count_at)
        except OSError as e:
            self._end(e)

    def open(self, frame_time: float) -> None:
        """Write the header (the count in place when `out` is a seekable file)."""
        if self._opened:
            return
        self.frame_time = float(frame_time)
        self._opened = True
        fd = self._seekable_fd()
        count = f"{0:<{COUNT_WIDTH}d}".encode() if fd is not None else b"0"
        header, at = self._header(self.frame_time, count)
        if fd is not None:
            try:
                self.out.flush()
                self._fd, self._count_at = fd, os.lseek(fd, 0, os.SEEK_CUR) + at
            except OSError:
                self._fd = self._count_at = None
        self._write(header)

    def send(self, rotations, translations, t: float) -> None:
        if not self._opened or self._ended:
            return
        data = self._frame_bytes(rotations, translations, t)
        if data is not None:
            self._write(data)

    def poll(self) -> None:
        return None

    def close(self) -> None:
        """Flush (the count is already right); the file object stays open (it is the caller's)."""
        if self._opened and not self._ended:
            try:
                self.out.flush()
            except OSError as e:
                self._end(e)
        self._ended = True


class _Client:
    __slots__ = ("sock", "name", "pending")

    def __init__(self, sock: socket.socket, name: str, header: bytes):
        self.sock = sock
        self.name = name
        self.pending = bytearray(header)


class BvhTcpServer(_BvhSink):
    """A sink that serves the BVH stream of `character` to TCP clients.

    Listens on host:port (127.0.0.1 by default: only this machine; port 0:
    any free port, see `address` / `url`), from construction on (a port in
    use or an address not ours is an OutputError). Every client gets the
    header ("Frames: 0") when it connects and then the lines from then on.
    It only sends: a client that sends anything is disconnected, and one
    that closes is noticed and forgotten (others go on). All work happens
    in the caller's calls (send, gap, poll) on non-blocking sockets: a
    client never makes the caller wait. A client whose unsent data passes
    `max_pending` bytes (a slow reader: its socket buffer is full) is
    dropped, with one warning. Nagle is off (TCP_NODELAY): a line goes out
    as it is made."""

    prefix = "bvh tcp"
    max_hold_s = 1.0

    def __init__(self, character, host: str = "127.0.0.1", port: int = 0, on_warning: Warn | None = None,
                 decimals: int = DECIMALS, max_pending: int = 256 * 1024, max_clients: int = 16,
                 sndbuf: int = 64 * 1024):
        super().__init__(character, on_warning, decimals)
        self.max_pending, self.max_clients, self.sndbuf = int(max_pending), int(max_clients), int(sndbuf)
        shown = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        try:
            info = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        except (socket.gaierror, UnicodeError) as e:
            raise UsageError(f"--bvh tcp://{shown}: cannot resolve host {host!r} "
                             f"({getattr(e, 'strerror', None) or e})") from None
        af, kind, proto, _, addr = info[0]
        self.sock = socket.socket(af, kind, proto)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind(addr)
            self.sock.listen(8)
        except OSError as e:
            self.sock.close()
            raise OutputError(f"--bvh tcp://{shown}: cannot listen there ({e.strerror or e})") from None
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()[:2]
        h = self.address[0]
        self.url = f"tcp://[{h}]:{self.address[1]}" if ":" in h else f"tcp://{h}:{self.address[1]}"
        self._sel = selectors.DefaultSelector()
        self._sel.register(self.sock, selectors.EVENT_READ, None)
        self._clients: dict[int, _Client] = {}
        self._header_bytes = b""
        self.served = self.dropped = 0

    @property
    def clients(self) -> int:
        return len(self._clients)

    # -- clients (never raise)
    def _accept(self) -> None:
        while True:
            try:
                c, peer = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                self.warnings.once(f"accept:{e.errno}", f"cannot accept a client ({e.strerror or e})")
                return
            name = f"{peer[0]}:{peer[1]}"
            if len(self._clients) >= self.max_clients:
                self.warnings.once("full", f"more than {self.max_clients} clients: {name} turned away")
                c.close()
                continue
            c.setblocking(False)
            try:
                c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                c.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.sndbuf)
            except OSError:
                pass
            cl = _Client(c, name, self._header_bytes)
            self._clients[c.fileno()] = cl
            self._sel.register(c, selectors.EVENT_READ, cl)
            self.served += 1

    def _drop(self, cl: _Client, why: str | None = None) -> None:
        if why:
            self.dropped += 1
            self.warnings.once(f"drop:{cl.name}", f"client {cl.name} {why}: dropped (others go on)")
        fd = cl.sock.fileno()
        try:
            self._sel.unregister(cl.sock)
        except (KeyError, ValueError):
            pass
        self._clients.pop(fd, None)
        cl.sock.close()

    def _read(self, cl: _Client) -> None:
        """A readable client has closed (or, against the rules, sent data)."""
        try:
            data = cl.sock.recv(1)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if data:
            self._drop(cl, "sent data (this stream takes no input)")
        else:
            self._drop(cl)

    def _flush(self, cl: _Client) -> None:
        while cl.pending:
            try:
                n = cl.sock.send(cl.pending)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._drop(cl)
                return
            del cl.pending[:n]
        if len(cl.pending) > self.max_pending:
            self._drop(cl, f"is too slow ({len(cl.pending) // 1024} KiB behind)")

    def _service(self) -> None:
        for key, _ in self._sel.select(timeout=0):
            if key.data is None:
                if self._opened and not self._ended:
                    self._accept()
            elif key.data.sock.fileno() in self._clients:
                self._read(key.data)

    # -- the sink
    def open(self, frame_time: float) -> None:
        """Make the header; from now on clients are taken in."""
        if self._opened:
            return
        self.frame_time = float(frame_time)
        self._header_bytes = self._header(self.frame_time, b"0")[0]
        self._opened = True
        self._service()

    def send(self, rotations, translations, t: float) -> None:
        if not self._opened or self._ended:
            return
        self._service()
        data = self._frame_bytes(rotations, translations, t)
        if data is None:
            return
        for cl in list(self._clients.values()):
            cl.pending += data
            self._flush(cl)

    def poll(self) -> None:
        if not self._opened or self._ended:
            return
        self._service()
        for cl in list(self._clients.values()):
            if cl.pending:
                self._flush(cl)

    def close(self) -> None:
        """A last try to send what is pending, then close every socket."""
        if self._ended:
            return
        self._ended = True
        for cl in list(self._clients.values()):
            self._flush(cl)
            if cl.sock.fileno() in self._clients:
                self._drop(cl)
        self._sel.close()
        self.sock.close()


def open_bvh(spec: str, character, on_warning: Warn | None = None, out=None) -> BvhStream | BvhTcpServer:
    """The sink for `--bvh -` (stdout, or `out`) or `--bvh tcp://HOST:PORT`
    (UsageError for anything else; OutputError when it cannot listen)."""
    s = spec.strip() if isinstance(spec, str) else spec
    if s == "-":
        return BvhStream(character, out=out, on_warning=on_warning)
    if isinstance(s, str) and s.lower().startswith("tcp://"):
        host, port = parse_host_port(s[6:], f"--bvh {spec}", default_host="127.0.0.1", allow_zero=True,
                                     example="tcp://127.0.0.1:7001")
        return BvhTcpServer(character, host, port, on_warning=on_warning)
    raise UsageError(f"--bvh {spec}: expected - (stdout) or tcp://HOST:PORT (e.g. tcp://127.0.0.1:7001)")
