"""BVH reading and writing.

BVH conventions handled here (and nowhere else): Euler angles in degrees,
channels listed per joint in the file's own order, rotations composed
intrinsically in channel order (``Zrotation Xrotation Yrotation`` means
R = Rz * Rx * Ry), positions in the file's units. Inside mocap7 a BVH
becomes a `Skeleton` plus a `Motion` (local quaternions, w-first, and local
translations), see skeleton.py.

Units: BVH carries none. `guess_units_m` looks at the skeleton's height
(a human of 100..250 -> centimetres, 1..2.5 -> metres, 30..100 -> inches).
"""
from __future__ import annotations

import io
import math
import re

import numpy as np

from .. import quat as Q
from ..errors import DataError
from ..skeleton import Motion, Skeleton

_VALID_CHANNELS = {"xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation"}


def _tokens(text: str):
    for m in re.finditer(r"\{|\}|[^\s{}]+", text):
        yield m.group(0)


def parse(text: str, source: str = "BVH") -> Motion:
    """Parse BVH text into a Motion. Raises DataError with a one-line reason."""
    head, sep, tail = text.partition("MOTION")
    if not text.lstrip().startswith("HIERARCHY"):
        raise DataError(f"{source}: not a BVH file (no HIERARCHY at the start)")
    if not sep:
        raise DataError(f"{source}: BVH has no MOTION section")
    toks = list(_tokens(head))[1:]
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []
    i = 0
    pending_end = False

    def need(n):
        if i + n > len(toks):
            raise DataError(f"{source}: broken BVH hierarchy (ends early)")

    try:
        while i < len(toks):
            t = toks[i]
            tu = t.upper()
            if tu in ("ROOT", "JOINT"):
                need(2)
                if tu == "ROOT" and names and not stack:
                    raise DataError(f"{source}: more than one ROOT is not supported")
                names.append(toks[i + 1])
                parents.append(stack[-1] if stack else -1)
                offsets.append([0.0, 0.0, 0.0])
                channels.append([])
                i += 2
                if i >= len(toks) or toks[i] != "{":
                    raise DataError(f"{source}: broken BVH hierarchy (expected '{{' after {names[-1]})")
                stack.append(len(names) - 1)
                i += 1
            elif tu == "END":
                need(3)
                if not stack:
                    raise DataError(f"{source}: broken BVH hierarchy (End Site outside a joint)")
                i += 2  # End Site
                if toks[i] != "{":
                    raise DataError(f"{source}: broken BVH hierarchy (expected '{{' after End Site)")
                i += 1
                need(5)
                if toks[i].upper() != "OFFSET":
                    raise DataError(f"{source}: broken BVH hierarchy (End Site without OFFSET)")
                end_sites[stack[-1]] = np.array([float(x) for x in toks[i + 1:i + 4]])
                i += 4
                if toks[i] != "}":
                    raise DataError(f"{source}: broken BVH hierarchy (unclosed End Site)")
                i += 1
            elif tu == "OFFSET":
                need(4)
                if not stack:
                    raise DataError(f"{source}: broken BVH hierarchy (OFFSET outside a joint)")
                offsets[stack[-1]] = [float(x) for x in toks[i + 1:i + 4]]
                i += 4
            elif tu == "CHANNELS":
                need(2)
                if not stack:
                    raise DataError(f"{source}: broken BVH hierarchy (CHANNELS outside a joint)")
                n = int(toks[i + 1])
                if n < 0 or n > 6:
                    raise DataError(f"{source}: joint {names[stack[-1]]} has {n} channels (expected 0..6)")
                need(2 + n)
                ch = toks[i + 2:i + 2 + n]
                for c in ch:
                    if c.lower() not in _VALID_CHANNELS:
                        raise DataError(f"{source}: joint {names[stack[-1]]}: unknown channel {c!r}")
                channels[stack[-1]] = ch
                i += 2 + n
            elif t == "}":
                if not stack:
                    raise DataError(f"{source}: broken BVH hierarchy (unbalanced '}}')")
                stack.pop()
                i += 1
            else:
                raise DataError(f"{source}: broken BVH hierarchy (unexpected {t!r})")
    except ValueError:
        raise DataError(f"{source}: broken BVH hierarchy (a number is not a number)") from None
    if stack:
        raise DataError(f"{source}: broken BVH hierarchy (unclosed '{{')")
    if not names:
        raise DataError(f"{source}: BVH has no joints")
    del pending_end

    m = re.match(r"\s*Frames:\s*(\d+)\s*Frame\s+Time:\s*([-+0-9.eE]+)\s*", tail)
    if not m:
        raise DataError(f"{source}: BVH MOTION section lacks 'Frames:' / 'Frame Time:'")
    nframes = int(m.group(1))
    frame_time = float(m.group(2))
    if not (frame_time > 0 and math.isfinite(frame_time)):
        raise DataError(f"{source}: BVH Frame Time must be positive, got {m.group(2)}")
    body = tail[m.end():]
    # "Frames: 0" with lines after it: a stream (mocap7.export.bvh_stream through
    # a pipe or a socket) whose count was unknown: its frames are its whole lines
    stream = nframes == 0 and bool(body.strip())
    if stream and not body.endswith("\n"):
        body = body[:body.rfind("\n") + 1]          # the writer stopped mid-line
    nch = sum(len(c) for c in channels)
    try:
        vals = np.array(body.split(), dtype=np.float64)
    except ValueError:
        raise DataError(f"{source}: BVH motion data contains something that is not a number") from None
    if nch == 0:
        raise DataError(f"{source}: BVH has no channels")
    if vals.size % nch != 0:
        # tell a wrong channel count from a truncated file
        lines = [ln for ln in body.splitlines() if ln.strip()]
        bad = [k for k, ln in enumerate(lines) if len(ln.split()) != nch]
        if bad and len(bad) < len(lines) - 1 or (bad and bad[0] != len(lines) - 1):
            raise DataError(f"{source}: BVH frame {bad[0]} has {len(lines[bad[0]].split())} values, "
                            f"the hierarchy declares {nch} channels")
        raise DataError(f"{source}: BVH motion data is truncated ({vals.size} values is not a whole "
                        f"number of {nch}-channel frames)")
    got = vals.size // nch
    if stream:
        nframes = got
    if got < nframes:
        raise DataError(f"{source}: BVH declares {nframes} frames but holds {got} (truncated?)")
    # one frame per line: a row with the wrong number of values is a broken file,
    # even when the total happens to divide by the channel count
    counts = np.fromiter((len(ln.split()) for ln in body.splitlines() if ln.strip()), dtype=np.int64)
    bad = np.nonzero(counts[:nframes] != nch)[0]
    if bad.size:
        raise DataError(f"{source}: BVH frame {int(bad[0])} has {int(counts[bad[0]])} values, "
                        f"the hierarchy declares {nch} channels")
    data = vals.reshape(got, nch)[:nframes]
    skel = Skeleton(names, np.array(parents), np.array(offsets), channels, end_sites)
    skel.units_m = guess_units_m(skel)
    rot, trans = channels_to_local(skel, data)
    return Motion(skel, rot, trans, frame_time)


def read_text(path: str, what: str = "BVH file") -> str:
    """The text of a BVH file ('-' is stdin), with a one-line error for binary data."""
    from ..fileio import read_input_bytes
    raw = read_input_bytes(path, what)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    if "\x00" in text[:4096]:
        raise DataError(f"{path}: not a BVH file (binary data)")
    return text


def load(path: str) -> Motion:
    return parse(read_text(path), path)


def channels_to_local(skel: Skeleton, data: np.ndarray):
    """(F, C) channel values -> local rotations (F, J, 4), translations (F, J, 3)."""
    F = data.shape[0]
    J = skel.n
    rot = np.empty((F, J, 4))
    trans = np.broadcast_to(skel.offsets, (F, J, 3)).copy()
    col = 0
    for j in range(J):
        ch = skel.channels[j]
        rcols, raxes = [], ""
        for k, c in enumerate(ch):
            cl = c.lower()
            if cl.endswith("position"):
                trans[:, j, "xyz".index(cl[0])] = data[:, col + k]
            else:
                rcols.append(col + k)
                raxes += cl[0].upper()
        if rcols:
            ang = np.radians(data[:, rcols])
            q = Q.from_axis_angle(Q.AXES[raxes[0]], ang[:, 0])
            for a in range(1, len(raxes)):
                q = Q.mul(q, Q.from_axis_angle(Q.AXES[raxes[a]], ang[:, a]))
            rot[:, j] = q
        else:
            rot[:, j] = Q.IDENTITY
        col += len(ch)
    return rot, trans


def local_to_channels(skel: Skeleton, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Local rotations/translations -> (F, C) channel values (degrees, units).

    Rotations become Euler angles in each joint's channel order, unwrapped
    along the frames (no +-180 jumps). Computed block by block (see
    `_ChannelStream`); the numbers are bit for bit those of the plain
    per-joint `quat.to_euler` + `np.unwrap` formulation (`_local_to_channels_plain`)."""
    cs = _ChannelStream.make(skel, rot, trans)
    if cs is None:
        return _local_to_channels_plain(skel, rot, trans)
    out = np.empty((cs.frames, cs.nch))
    for a in range(0, cs.frames, _EULER_BLOCK):
        b = min(cs.frames, a + _EULER_BLOCK)
        cs.fill(a, b, out[a:b])
    return out


def _local_to_channels_plain(skel: Skeleton, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """The reference formulation (and the path for anything but float64 input)."""
    F = rot.shape[0]
    cols = []
    for j in range(skel.n):
        ch = skel.channels[j]
        raxes = "".join(c[0].upper() for c in ch if c.lower().endswith("rotation"))
        eul = None
        if len(raxes) == 3:
            eul = np.degrees(Q.to_euler(rot[:, j], raxes))
            # keep angles continuous across frames (no +-180 jumps)
            eul = _unwrap_deg(eul)
        elif raxes:
            raise DataError(f"joint {skel.names[j]}: {len(raxes)} rotation channels are not supported for output")
        ri = 0
        for c in ch:
            cl = c.lower()
            if cl.endswith("position"):
                cols.append(trans[:, j, "xyz".index(cl[0])])
            else:
                cols.append(eul[:, ri])
                ri += 1
    return np.stack(cols, axis=1) if cols else np.zeros((F, 0))


def _unwrap_deg(e: np.ndarray) -> np.ndarray:
    return np.degrees(np.unwrap(np.radians(e), axis=0))


# Frames per block of the Euler conversion (the working set stays in cache).
_EULER_BLOCK = 4000
# Values per sub-block of the table formatter (likewise).
_FORMAT_ROWS = 1 << 15
_PI = np.pi
_TWO_PI = 2 * np.pi


def _mat_elem_into(w, v, a: int, b: int, negate: bool = False) -> np.ndarray:
    """m[a, b] of the rotation matrix, the same float operations as
    quat._mat_elem (so the same bits), optionally negated (exact)."""
    if a == b:
        o1, o2 = [v[i] for i in range(3) if i != a]
        t = o1 * o1
        t += o2 * o2
        t *= 2.0
        np.subtract(1.0, t, out=t)
    else:
        c = 3 - a - b
        t = v[a] * v[b]
        u = w * v[c]
        if (b - a) % 3 == 1:
            t -= u
        else:
            t += u
        t *= 2.0
    if negate:
        np.negative(t, out=t)
    return t


def _euler_block(q: np.ndarray, order: str, out: np.ndarray) -> None:
    """Euler angles (radians) of quaternions q (..., 4) into out (..., 3):
    quat.to_euler's formulas, elementwise the same operations, without the
    full matrix and with the gimbal-lock branch only where it is taken."""
    i, j, k = ("XYZ".index(c) for c in order)
    pos = (j - i) % 3 == 1                   # sign of the permutation
    w, v = q[..., 0], (q[..., 1], q[..., 2], q[..., 3])
    sb = _mat_elem_into(w, v, i, k, negate=not pos)
    np.clip(sb, -1.0, 1.0, out=sb)
    out[..., 1] = np.arcsin(sb)
    out[..., 0] = np.arctan2(_mat_elem_into(w, v, j, k, negate=pos), _mat_elem_into(w, v, k, k))
    out[..., 2] = np.arctan2(_mat_elem_into(w, v, i, j, negate=pos), _mat_elem_into(w, v, i, i))
    np.abs(sb, out=sb)
    lock = sb > 1.0 - 1e-10
    nlock = np.count_nonzero(lock)
    if nlock * 8 > lock.size:
        # mostly locked (a rig held at +-90 degrees): whole arrays, as quat.to_euler
        a_l = np.arctan2(_mat_elem_into(w, v, k, j, negate=not pos), _mat_elem_into(w, v, j, j))
        np.copyto(out[..., 0], a_l, where=lock)
        np.copyto(out[..., 2], 0.0, where=lock)
    elif nlock:
        ql = q[lock]
        wl, vl = ql[:, 0], (ql[:, 1], ql[:, 2], ql[:, 3])
        ol = out[lock]
        ol[:, 0] = np.arctan2(_mat_elem_into(wl, vl, k, j, negate=not pos), _mat_elem_into(wl, vl, j, j))
        ol[:, 2] = 0.0
        out[lock] = ol


class _ChannelStream:
    """Channel values of consecutive frame blocks, with the unwrap state
    (last wrapped angles, the running 2 pi correction) carried between
    blocks, so that any blocking gives the numbers of one np.unwrap over
    the whole take."""

    @classmethod
    def make(cls, skel: Skeleton, rot: np.ndarray, trans: np.ndarray):
        """The stream, or None when only the plain formulation applies
        (input not float64, channels that are neither rotation nor position).
        Raises DataError for a joint that cannot be written, like the plain path."""
        plan = []                        # (order, joints, columns (G, 3))
        pos = []                         # (column, joint, axis)
        col = 0
        plain = False
        for j in range(skel.n):
            ch = skel.channels[j]
            raxes = "".join(c[0].upper() for c in ch if c.lower().endswith("rotation"))
            if raxes and len(raxes) != 3:
                raise DataError(f"joint {skel.names[j]}: {len(raxes)} rotation channels are not supported for output")
            rcols = []
            for c in ch:
                cl = c.lower()
                if cl.endswith("position"):
                    pos.append((col, j, "xyz".index(cl[0])))
                else:
                    rcols.append(col)
                col += 1
            if len(rcols) != len(raxes) or any(a not in "XYZ" for a in raxes):
                plain = True
            if raxes:
                for g in plan:
                    if g[0] == raxes:
                        g[1].append(j)
                        g[2].append(rcols)
                        break
                else:
                    plan.append((raxes, [j], [rcols]))
        rot = np.asarray(rot)
        trans = np.asarray(trans)
        if (plain or rot.dtype != np.float64 or trans.dtype != np.float64
                or rot.shape != (rot.shape[0], skel.n, 4) or trans.shape != (rot.shape[0], skel.n, 3)):
            return None                  # (the plain path also gives the errors of odd shapes)
        return cls(rot, trans, col, plan, pos)

    def __init__(self, rot, trans, nch, plan, pos):
        self.rot, self.trans = rot, trans
        self.frames, self.nch = rot.shape[0], nch
        self.groups = []
        for order, joints, cols in plan:
            joints = np.array(joints)
            cols = np.array(cols).reshape(-1)
            jsel = slice(joints[0], joints[-1] + 1) if np.all(np.diff(joints) == 1) else joints
            csel = slice(cols[0], cols[-1] + 1) if np.all(np.diff(cols) == 1) else cols
            K = cols.size
            # prev: the last wrapped angles of the block before; carry: the
            # correction summed so far (np.unwrap's cumsum, sequential)
            self.groups.append({"order": order, "jsel": jsel, "csel": csel, "K": K,
                                "prev": None, "carry": np.zeros(K)})
        self.pos = pos
        self.next = 0

    def fill(self, a: int, b: int, out: np.ndarray) -> None:
        """Channel values of frames a..b-1 into out (b - a, C); blocks in order."""
        if a != self.next:
            raise ValueError("channel blocks must come in order")
        self.next = b
        n = b - a
        for c, j, ax in self.pos:
            out[:, c] = self.trans[a:b, j, ax]
        for g in self.groups:
            q = self.rot[a:b, g["jsel"]]
            e = np.empty(q.shape[:-1] + (3,))
            _euler_block(q, g["order"], e)
            r = e.reshape(n, g["K"])
            # the plain path: degrees, then radians again for np.unwrap
            np.degrees(r, out=r)
            np.radians(r, out=r)
            self._unwrap(g, r)
            np.degrees(r, out=r)
            out[:, g["csel"]] = r

    @staticmethod
    def _unwrap(g: dict, r: np.ndarray) -> None:
        """np.unwrap(axis=0) in place, continued from the previous block."""
        n = r.shape[0]
        prev = g["prev"]
        if n == 0:
            return
        if prev is None:
            dd = np.empty_like(r)
            dd[0] = 0.0
            np.subtract(r[1:], r[:-1], out=dd[1:])
        else:
            dd = np.empty_like(r)
            np.subtract(r[0], prev, out=dd[0])
            np.subtract(r[1:], r[:-1], out=dd[1:])
        g["prev"] = r[-1].copy()
        # np.unwrap leaves a step alone when |step| < pi; NaN steps are corrected (to NaN)
        big = ~(np.abs(dd) < _PI)
        carry = g["carry"]
        first = 0 if prev is not None else 1        # np.unwrap leaves the take's first frame alone
        jumps = np.flatnonzero(big.any(axis=0))
        if jumps.size:
            # columns with a step >= pi here: np.unwrap's own operations on
            # those steps, its running sum continued from the carry
            d = dd[:, jumps]
            bs = big[:, jumps]
            ph = np.zeros_like(d)
            dv = d[bs]
            ddmod = np.mod(dv - (-_PI), _TWO_PI) + (-_PI)
            np.copyto(ddmod, _PI, where=(ddmod == -_PI) & (dv > 0))
            ph[bs] = ddmod - dv
            ph[0] += carry[jumps]
            np.cumsum(ph, axis=0, out=ph)
            rj = r[first:, jumps] + ph[first:]
        # elsewhere the correction is the carry, constant over the block
        # (0.0 mostly: + 0.0 turns -0.0 into 0.0, as np.unwrap's addition does)
        r[first:] += carry
        if jumps.size:
            r[first:, jumps] = rj
            carry[jumps] = ph[-1]


def hierarchy_text(skel: Skeleton) -> str:
    out = io.StringIO()
    out.write("HIERARCHY\n")

    def rec(j, depth):
        ind = "\t" * depth
        kw = "ROOT" if skel.parents[j] < 0 else "JOINT"
        out.write(f"{ind}{kw} {skel.names[j]}\n{ind}{{\n")
        o = skel.offsets[j]
        out.write(f"{ind}\tOFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}\n")
        ch = skel.channels[j]
        out.write(f"{ind}\tCHANNELS {len(ch)}{''.join(' ' + c for c in ch)}\n")
        kids = skel.children(j)
        for c in kids:
            rec(c, depth + 1)
        if not kids or j in skel.end_sites:
            e = skel.end_sites.get(j, np.zeros(3))
            out.write(f"{ind}\tEnd Site\n{ind}\t{{\n{ind}\t\tOFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}\n{ind}\t}}\n")
        out.write(f"{ind}}}\n")

    rec(0, 0)
    return out.getvalue()


_TABLES: dict = {}


def _digits(n: int, width: int, pad: int) -> np.ndarray:
    """(n, width) uint8: the decimal digits of 0..n-1, right-aligned, leading
    zeros replaced by `pad` (b'0' for fractions, b' ' for integer parts)."""
    k = np.arange(n, dtype=np.int64)
    cols = [(k // 10 ** p) % 10 for p in range(width - 1, -1, -1)]
    d = np.stack(cols, axis=1).astype(np.uint8) + ord("0")
    if pad != ord("0"):
        lead = np.stack([k < 10 ** p for p in range(width - 1, -1, -1)], axis=1)
        lead[:, -1] = False          # the units digit always shows
        d[lead] = pad
    return d


def _digit_tables(decimals: int, int_width: int):
    """Lookup tables: fraction digits for 0..10^d-1 and right-aligned signed
    integer parts ('   -12', '     7') for 0..10^(int_width-1)-1."""
    key = (decimals, int_width)
    if key not in _TABLES:
        frac = _digits(10 ** decimals, decimals, ord("0")) if decimals else None
        m = 10 ** (int_width - 1)
        body = _digits(m, int_width - 1, ord(" "))
        pos = np.concatenate([np.full((m, 1), ord(" "), np.uint8), body], axis=1)
        neg = pos.copy()
        # the minus sign right before the first digit
        first = np.argmax(body != ord(" "), axis=1)          # index in body of the first digit
        neg[np.arange(m), first] = ord("-")
        _TABLES[key] = (frac, np.concatenate([pos, neg]))
    return _TABLES[key]


def format_table(values: np.ndarray, decimals: int = 5) -> bytes:
    """Format an (F, C) float table as whitespace-separated text lines, fast.

    Fixed-point, every number right-aligned in one width (enough for the
    largest integer part of the table), a space between columns and '\n'
    after each row; digits come from lookup tables (vectorised, no per-value
    Python). Values are rounded to `decimals` places, half away from zero;
    non-finite values are written as 0."""
    return bytes(_TableFormatter(decimals).format(values))


class _TableFormatter:
    """`format_table` into reused buffers: `format(v)` returns the text of
    the table as a uint8 array (valid until the next call) or bytes.

    Every number is one fixed-width field, so the table is a (F, C) array
    of records {head: sign and integer part, right-aligned; tail: '.',
    the decimals and the separator}; each part is one lookup (np.take) in a
    table of byte strings. Where the tail fits in 8 bytes and what is left
    of them fits in the next record's head, the tails are written as
    unaligned uint64 (a fast copy, unlike a 6-byte one) before the heads,
    which then overwrite the spill. Same bytes as `_format_table_plain`."""

    def __init__(self, decimals: int):
        self.decimals = decimals
        self.scale = 10 ** decimals
        self.fast = 0 <= decimals <= 6
        self._ws: dict = {}
        self._tabs: dict = {}
        self._out = np.empty(0, np.uint8)

    def _buf(self, name, shape, dtype):
        a = self._ws.get(name)
        size = int(np.prod(shape))
        if a is None or a.dtype != dtype or a.size < size:
            a = self._ws[name] = np.empty(max(size, 1), dtype)
        return a[:size].reshape(shape)

    def _tables(self, digits: int):
        if digits not in self._tabs:
            d = self.decimals
            frac, signed = _digit_tables(d, digits + 1)
            head = np.ascontiguousarray(signed).view(f"V{digits + 1}").reshape(-1)
            if d:
                t = np.empty((10 ** d, d + 2), np.uint8)
                t[:, 0] = ord(".")
                t[:, 1:-1] = frac
            else:
                t = np.empty((1, 1), np.uint8)
            t[:, -1] = ord(" ")
            t8 = np.zeros((t.shape[0], 8), np.uint8)
            t8[:, :min(8, t.shape[1])] = t[:, :8]
            self._tabs[digits] = (head, t.view(f"V{t.shape[1]}").reshape(-1),
                                  t8.view(np.uint64).reshape(-1) if t.shape[1] <= 8 else None)
        return self._tabs[digits]

    def _records(self, v, recs, buf, head, tail, tail8, digits, iw, W):
        """The records of rows v into recs (the same rows of the text; buf is
        the text from their start on, for the uint64 tail view)."""
        F, C = v.shape
        scale = self.scale
        # rounded |v| * 10^d (exact integers in float64), as the plain path
        iv = self._buf("iv", (F, C), np.float64)
        np.abs(v, out=iv)
        iv *= scale
        iv += 0.5
        np.floor(iv, out=iv)
        neg = self._buf("neg", (F, C), np.bool_)
        np.less(v, 0, out=neg)
        pos = self._buf("pos", (F, C), np.bool_)
        np.greater(iv, 0, out=pos)
        neg &= pos                                     # no '-0.0000'
        # integer part: iv < 2^53 and scale <= 10^6 so the float quotient floors exactly
        ip = self._buf("ip", (F, C), np.float64)
        np.divide(iv, scale, out=ip)
        np.floor(ip, out=ip)
        fr = self._buf("fr", (F, C), np.float64)
        np.multiply(ip, scale, out=fr)
        np.subtract(iv, fr, out=fr)                    # the decimals, exact
        np.add(ip, 10 ** digits, out=ip, where=neg)   # the second half of the head table has the '-'
        k = self._buf("k", (F, C), np.intp)
        np.copyto(k, fr, casting="unsafe")
        if tail8 is not None:
            g = self._buf("gt8", (F, C), np.uint64)
            np.take(tail8, k, out=g, mode="clip")
            np.ndarray((F, C), np.uint64, buffer=buf, offset=iw, strides=(C * W, W))[...] = g
        else:
            g = self._buf("gt", (F, C), tail.dtype)
            np.take(tail, k, out=g, mode="clip")
            recs["t"] = g
        g = self._buf("gh", (F, C), head.dtype)
        np.copyto(k, ip, casting="unsafe")
        np.take(head, k, out=g, mode="clip")
        recs["h"] = g                                   # after the tails: over their spill

    def format(self, values: np.ndarray):
        v = np.asarray(values, dtype=np.float64)
        F, C = v.shape
        if F == 0 or C == 0 or not self.fast:
            return _format_table_plain(v, self.decimals)
        hi, lo = float(v.max()), float(v.min())
        if not (math.isfinite(hi) and math.isfinite(lo)):
            v = np.where(np.isfinite(v), v, 0.0)
            hi, lo = float(v.max()), float(v.min())
        scale = self.scale
        # the largest rounded magnitude is the rounding of the largest |v|
        top = max(hi, -lo) * scale + 0.5
        if not top < 10.0 ** (6 + self.decimals):
            return _format_table_plain(v, self.decimals)   # wide numbers (or too large): rare
        digits = max(1, len(str(math.floor(top) // scale)))
        head, tail, tail8 = self._tables(digits)
        iw = digits + 1
        T = tail.dtype.itemsize
        W = iw + T
        wide_tail = tail8 is not None and 8 - T <= iw
        rec = np.dtype({"names": ["h", "t"], "formats": [head.dtype, tail.dtype], "offsets": [0, iw], "itemsize": W})
        n = F * C * W
        if self._out.size < n + 8:
            self._out = np.empty(n + 8, np.uint8)        # + the spill of the last tail
        buf = self._out
        out = buf[:n].reshape(F, C * W)
        recs = out.view(rec)                          # (F, C)
        # rows in sub-blocks: the temporaries stay in cache
        R = max(1, _FORMAT_ROWS // C)
        for r0 in range(0, F, R):
            r1 = min(F, r0 + R)
            self._records(v[r0:r1], recs[r0:r1], buf[r0 * C * W:], head, tail, tail8 if wide_tail else None, digits, iw, W)
        out[:, -1] = ord("\n")
        return out.reshape(-1)


def _format_table_plain(values: np.ndarray, decimals: int = 5) -> bytes:
    """The reference formulation of `format_table` (and the path for the
    rare tables it does not take: integer parts over 6 digits, more than 6
    decimals)."""
    v = np.asarray(values, dtype=np.float64)
    F, C = v.shape
    if F == 0:
        return b""
    if C == 0:
        return b"\n" * F
    v = np.where(np.isfinite(v), v, 0.0)
    scale = 10 ** decimals
    iv = np.floor(np.abs(v) * scale + 0.5).astype(np.int64)
    neg = (v < 0) & (iv > 0)
    ip = iv // scale
    maxint = int(ip.max())
    digits = max(1, len(str(maxint)))
    if digits > 9:
        raise ValueError("value too large for a BVH table")
    iw = digits + 1                      # sign + digits
    frac, signed = _digit_tables(decimals, iw) if digits <= 6 else (None, None)
    if signed is None:
        # very large numbers: fall back to numpy's formatter (rare)
        fmt = " ".join([f"%.{decimals}f"] * C) + "\n"
        return "".join(fmt % tuple(r) for r in v).encode()
    w = iw + (decimals + 1 if decimals else 0)
    out = np.empty((F, C, w + 1), dtype=np.uint8)
    ip += neg * (10 ** digits)           # the second half of the table carries the minus sign
    out[:, :, :iw] = signed[ip]
    if decimals:
        out[:, :, iw] = ord(".")
        out[:, :, iw + 1:w] = frac[iv % scale]
    out[:, :, w] = ord(" ")
    out = out.reshape(F, C * (w + 1))
    out[:, -1] = ord("\n")
    return out.tobytes()


def _frame_time_text(frame_time: float) -> str:
    """The frame time with 10 significant digits, trailing zeros kept."""
    return np.format_float_positional(float(frame_time), precision=10, unique=False, fractional=False, trim="k")


def dumps_header(skel: Skeleton, frames: int, frame_time: float) -> bytes:
    return (hierarchy_text(skel) + f"MOTION\nFrames: {frames}\nFrame Time: {_frame_time_text(frame_time)}\n").encode()


def write(path: str, motion: Motion, decimals: int = 4, force: bool = True) -> None:
    """Write a Motion as BVH (atomically; '-' is stdout)."""
    from ..fileio import atomic_output
    skel = motion.skeleton
    cs = _ChannelStream.make(skel, motion.rotations, motion.translations)
    if cs is None:
        data = _local_to_channels_plain(skel, motion.rotations, motion.translations)
        with atomic_output(path, force=force) as f:
            write_to(f, skel, data, motion.frame_time, decimals)
        return
    # the channel values computed block by block (in a reused buffer), each
    # block written as soon as formatted: the (F, C) table never exists whole
    buf = np.empty((min(_WRITE_CHUNK, cs.frames), cs.nch))

    def block(a, b):
        v = buf[:b - a]
        for s in range(a, b, _EULER_BLOCK):
            e = min(b, s + _EULER_BLOCK)
            cs.fill(s, e, v[s - a:e - a])
        return v

    with atomic_output(path, force=force) as f:
        _write_blocks(f, skel, cs.frames, motion.frame_time, decimals, _WRITE_CHUNK, block)


def write_to(f, skel: Skeleton, data: np.ndarray, frame_time: float, decimals: int = 4, chunk: int = 20000):
    """The BVH text of `data` (F, C channel values) to the binary file f.
    Numbers are right-aligned to the widest of each `chunk` frames. The
    frame blocks are handed to f.write as views of a reused buffer: f must
    consume them in the call (files, pipes and BytesIO do)."""
    data = np.asarray(data)
    _write_blocks(f, skel, data.shape[0], frame_time, decimals, chunk, lambda a, b: data[a:b])


# Frames per formatted (and written) block in `write`; the column width
# follows the widest number of each block, so this is part of the output.
_WRITE_CHUNK = 20000


def _write_blocks(f, skel, frames, frame_time, decimals, chunk, block):
    f.write(dumps_header(skel, frames, frame_time))
    fmt = _TableFormatter(decimals)
    for a in range(0, frames, chunk):
        text = fmt.format(block(a, min(frames, a + chunk)))
        f.write(text if isinstance(text, bytes) else memoryview(text))


def guess_units_m(skel: Skeleton) -> float:
    """Metres per unit from the skeleton's extent (humans are 1..2.5 m)."""
    from ..skeleton import rest_fk
    _, p = rest_fk(skel)
    ext = float(np.max(np.ptp(p, axis=0))) if skel.n > 1 else 0.0
    if ext <= 0:
        return 0.01
    if ext < 4.0:
        return 1.0
    if ext < 25.0:
        return 0.1  # decimetres (rare)
    if ext < 110.0 and ext > 40.0:
        # a human of 40..110 units: inches (1.0..2.8 m)
        return 0.0254
    return 0.01
