"""glTF 2.0 output: a Motion on a Character as a skinned, animated asset.

`write_gltf(path, motion, character)` writes `.glb` (binary) or `.gltf`
(JSON with a `.bin` beside it, or everything embedded with `embed=True`).

glTF conventions (and where mocap7's differ):
  * Y up, right-handed, metres, the asset faces +Z with its left at +X --
    the same axes as the solve world; translations are scaled by the
    skeleton's `units_m` so the file is in metres whatever the character's
    units;
  * quaternions are stored (x, y, z, w) -- mocap7 is (w, x, y, z), converted
    here with `quat.to_xyzw` only;
  * matrices are column-major 4x4 (inverse bind matrices).

What is written for a BVH / default character (`character.gltf` is None):
  * nodes 0..J-1 = the skeleton joints (node j = joint j), each with its
    offset (metres) and its T-pose local rotation as the rest transform;
  * node J = the generated body mesh (mocap7.body), skinned, at the scene
    root, bound in the character's T-pose (inverse bind matrices = inverse
    T-pose world transforms);
  * one animation (named after the take or `name`): a translation channel
    on every root joint and on any joint whose translation moves, a rotation
    channel on every joint, LINEAR, float32 key times from 0 at the motion's
    rate. A track that does not change over the take gets two keys (0 and the
    end) instead of F, so "every joint has a channel" costs nothing.

For a character loaded from the user's glTF (`mocap7.gltf_character`), the
animation goes onto that model's own joint nodes and everything else in the
file is kept (see gltf_character.py).

Everything is computed in float64 and cast at the edge with explicit
little-endian dtypes ("<f4", "<u2", ...).
"""
from __future__ import annotations

import base64
import contextlib
import json
import os
import struct

import numpy as np

from . import quat as Q
from .errors import DataError, OutputError
from .fileio import atomic_output, check_output_path
from .skeleton import Motion, fk, rest_fk

# glTF enums
FLOAT = 5126
UNSIGNED_BYTE = 5121
UNSIGNED_SHORT = 5123
UNSIGNED_INT = 5125
ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963

GLB_MAGIC = 0x46546C67   # b"glTF"
CHUNK_JSON = 0x4E4F534A  # b"JSON"
CHUNK_BIN = 0x004E4942   # b"BIN\0"

_COMPONENT = {np.dtype("<f4"): FLOAT, np.dtype("u1"): UNSIGNED_BYTE,
              np.dtype("<u2"): UNSIGNED_SHORT, np.dtype("<u4"): UNSIGNED_INT}
_TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}

# Tolerances deciding whether a track is constant (then it gets 2 keys).
_ROT_EPS = 1e-6     # quaternion component
_POS_EPS_M = 1e-6   # metres

GENERATOR = "mocap7"


class Packer:
    """Accumulates binary data for one glTF buffer: bufferViews + accessors.

    Each bufferView starts 4-byte aligned; vertex-attribute and index views
    get their `target`, animation and skin data none (as the spec asks)."""

    def __init__(self, tree: dict, base: bytes = b""):
        self.tree = tree
        self.tree.setdefault("bufferViews", [])
        self.tree.setdefault("accessors", [])
        self.parts: list[bytes] = [base] if base else []
        self.size = len(base)

    def _align(self, n: int = 4) -> None:
        pad = (-self.size) % n
        if pad:
            self.parts.append(b"\x00" * pad)
            self.size += pad

    def view(self, data: bytes, target: int | None = None) -> int:
        self._align(4)
        bv = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            bv["target"] = target
        self.parts.append(data)
        self.size += len(data)
        self.tree["bufferViews"].append(bv)
        return len(self.tree["bufferViews"]) - 1

    def accessor(self, arr: np.ndarray, dtype: str, target: int | None = None,
                 minmax: bool = False, mat4: bool = False) -> int:
        """Add `arr` (N, k) or (N,) cast to `dtype`; returns the accessor index.
        min/max are computed from the cast values (what the validator checks)."""
        a = np.ascontiguousarray(np.asarray(arr).astype(np.dtype(dtype)))
        n = a.shape[0]
        k = 16 if mat4 else (1 if a.ndim == 1 else int(np.prod(a.shape[1:])))
        flat = a.reshape(n, k)
        acc = {"bufferView": self.view(flat.tobytes(), target),
               "componentType": _COMPONENT[a.dtype], "count": int(n),
               "type": _TYPE[k]}
        if minmax and n:
            cast = float if a.dtype.kind == "f" else int
            acc["min"] = [cast(x) for x in flat.min(axis=0)]
            acc["max"] = [cast(x) for x in flat.max(axis=0)]
        self.tree["accessors"].append(acc)
        return len(self.tree["accessors"]) - 1

    def blob(self) -> bytes:
        self._align(4)
        return b"".join(self.parts)


# ---------------------------------------------------------------- tracks

def _const_rot(q: np.ndarray) -> bool:
    """q: (F, 4) sign-continuous unit quaternions."""
    return bool(np.all(np.abs(q - q[:1]) < _ROT_EPS))


def _const_pos(p: np.ndarray) -> bool:
    return bool(np.all(np.abs(p - p[:1]) < _POS_EPS_M))


class _Anim:
    """Builds one glTF animation: shared key-time accessors, samplers, channels."""

    def __init__(self, pk: Packer, frames: int, frame_time: float, name: str):
        self.pk = pk
        t = np.arange(frames, dtype=np.float64) * frame_time
        self.full_times = pk.accessor(t, "<f4", minmax=True)
        self._end = float(t[-1])
        self.const_times = None   # [0, end], made on first use
        self.frames = frames
        self.anim = {"name": name, "samplers": [], "channels": []}

    def add(self, node: int, path: str, values: np.ndarray, constant: bool) -> None:
        """values: (F, 4) xyzw quaternions or (F, 3) metres."""
        if constant and self.frames > 2:
            values = np.stack([values[0], values[0]])
            if self.const_times is None:
                self.const_times = self.pk.accessor(np.array([0.0, self._end]), "<f4", minmax=True)
            inp = self.const_times
        else:
            inp = self.full_times
        out = self.pk.accessor(values, "<f4", minmax=(path == "translation"))
        self.anim["samplers"].append({"input": inp, "output": out, "interpolation": "LINEAR"})
        self.anim["channels"].append({"sampler": len(self.anim["samplers"]) - 1,
                                      "target": {"node": int(node), "path": path}})


def unit_quats_f32(q: np.ndarray) -> np.ndarray:
    """(F, 4) (w,x,y,z) -> (F, 4) float64 xyzw, sign-continuous over frames,
    unit length after the cast to float32."""
    q = Q.unroll(Q.normalize(np.asarray(q, dtype=np.float64)), axis=0)
    x = Q.to_xyzw(q)
    x32 = x.astype("<f4").astype(np.float64)
    return x32 / np.linalg.norm(x32, axis=-1, keepdims=True)


def _quat_xyzw_list(q: np.ndarray) -> list[float]:
    q = Q.normalize(np.asarray(q, dtype=np.float64))
    return [float(v) for v in Q.to_xyzw(q)]


# ---------------------------------------------------------------- building

def _check_motion(motion: Motion, character) -> None:
    skel = character.skeleton
    if motion.frames < 1:
        raise DataError("motion has no frames: nothing to write")
    if motion.rotations.shape[1:] != (skel.n, 4) or motion.translations.shape[1:] != (skel.n, 3):
        raise DataError(f"motion has {motion.rotations.shape[1]} joints, the character "
                        f"{character.name!r} has {skel.n}")
    if not (np.all(np.isfinite(motion.rotations)) and np.all(np.isfinite(motion.translations))):
        raise DataError("motion contains NaN or infinite values")
    if not (motion.frame_time > 0 and np.isfinite(motion.frame_time)):
        raise DataError(f"motion frame time must be positive, got {motion.frame_time}")


def inverse_bind_matrices(grot: np.ndarray, gpos_m: np.ndarray) -> np.ndarray:
    """Rigid world bind transforms (J,4),(J,3) metres -> (J,16) column-major
    inverse bind matrices, last row exactly (0,0,0,1)."""
    R = Q.to_matrix(grot)
    Rt = np.swapaxes(R, -1, -2)
    m = np.zeros((grot.shape[0], 4, 4))
    m[:, :3, :3] = Rt
    m[:, :3, 3] = -np.einsum("jab,jb->ja", Rt, gpos_m)
    m[:, 3, 3] = 1.0
    return np.swapaxes(m, -1, -2).reshape(-1, 16)   # column-major


def build_skeleton_gltf(motion: Motion, character, name: str, body=None) -> tuple[dict, bytes]:
    """The glTF tree and its binary buffer for a BVH/default character.

    body: a mocap7.body.Body (None: generate one with mocap7.body.make_body)."""
    from .body import make_body
    _check_motion(motion, character)
    skel = character.skeleton
    J = skel.n
    u = float(skel.units_m)
    tpose = np.asarray(character.tpose, dtype=np.float64)
    if body is None:
        body = make_body(character)

    tree: dict = {"asset": {"version": "2.0", "generator": GENERATOR},
                  "scene": 0, "scenes": [], "nodes": [], "meshes": [], "materials": [],
                  "skins": [], "animations": [], "buffers": [], "bufferViews": [], "accessors": []}
    pk = Packer(tree)

    nodes = tree["nodes"]
    for j in range(J):
        n = {"name": skel.names[j]}
        off = skel.offsets[j] * u
        if np.any(off != 0):
            n["translation"] = [float(v) for v in off]
        if Q.angle(tpose[j]) > 1e-12:
            n["rotation"] = _quat_xyzw_list(tpose[j])
        kids = skel.children(j)
        if kids:
            n["children"] = kids
        nodes.append(n)
    roots = [int(j) for j in np.nonzero(skel.parents < 0)[0]]

    # skinned body, bound in the T-pose
    gr, gp = rest_fk(skel, tpose)
    ibm = inverse_bind_matrices(gr, gp * u)
    prim = {"attributes": {
        "POSITION": pk.accessor(body.positions, "<f4", ARRAY_BUFFER, minmax=True),
        "NORMAL": pk.accessor(body.normals, "<f4", ARRAY_BUFFER),
        "JOINTS_0": pk.accessor(body.joints, "u1" if J <= 256 else "<u2", ARRAY_BUFFER),
        "WEIGHTS_0": pk.accessor(body.weights_f32(), "<f4", ARRAY_BUFFER),
    }, "material": 0, "mode": 4}
    nv = body.positions.shape[0]
    prim["indices"] = pk.accessor(body.indices.reshape(-1), "<u2" if nv < 65535 else "<u4",
                                  ELEMENT_ARRAY_BUFFER)
    tree["materials"].append({"name": "body", "pbrMetallicRoughness": {
        "baseColorFactor": [0.62, 0.64, 0.68, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.75}})
    tree["meshes"].append({"name": f"{character.name}_body", "primitives": [prim]})
    body_node = len(nodes)
    nodes.append({"name": f"{character.name}_body", "mesh": 0, "skin": 0})
    tree["skins"].append({"name": character.name, "joints": list(range(J)),
                          "inverseBindMatrices": pk.accessor(ibm, "<f4", mat4=True),
                          "skeleton": roots[0]})
    tree["scenes"].append({"name": character.name, "nodes": roots + [body_node]})

    # animation
    an = _Anim(pk, motion.frames, motion.frame_time, name)
    rot = motion.rotations
    trans_m = motion.translations * u
    for j in range(J):
        rest_t = skel.offsets[j] * u
        tj = trans_m[:, j]
        if skel.parents[j] < 0 or not np.all(np.abs(tj - rest_t) < _POS_EPS_M):
            an.add(j, "translation", tj, _const_pos(tj))
        q = unit_quats_f32(rot[:, j])
        an.add(j, "rotation", q, _const_rot(q))
    tree["animations"].append(an.anim)
    blob = pk.blob()
    tree["buffers"].append({"byteLength": len(blob)})
    return _prune(tree), blob


def _prune(tree: dict) -> dict:
    return {k: v for k, v in tree.items() if not (isinstance(v, list) and not v)}


def build_gltf(motion: Motion, character, name: str, replace_animations: bool = False,
               body=None) -> tuple[dict, bytes]:
    """(tree, bin) for `motion` on `character`: its own glTF when it came from
    one (`character.gltf`), else the skeleton + generated body."""
    src = getattr(character, "gltf", None)
    if src is not None:
        from .gltf_character import build_on_source
        _check_motion(motion, character)
        return build_on_source(src, motion, character, name, replace_animations)
    return build_skeleton_gltf(motion, character, name, body=body)


# ---------------------------------------------------------------- files

def glb_bytes(tree: dict, blob: bytes) -> bytes:
    """Pack a tree (buffers[0] = the BIN chunk) and its buffer as GLB."""
    tree = dict(tree)
    if blob:
        tree["buffers"] = [{"byteLength": len(blob)}] + list(tree.get("buffers", []))[1:]
    js = json.dumps(tree, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    binpad = blob + b"\x00" * ((-len(blob)) % 4)
    total = 12 + 8 + len(js) + (8 + len(binpad) if blob else 0)
    out = [struct.pack("<III", GLB_MAGIC, 2, total), struct.pack("<II", len(js), CHUNK_JSON), js]
    if blob:
        out += [struct.pack("<II", len(binpad), CHUNK_BIN), binpad]
    return b"".join(out)


def _default_name(path: str) -> str:
    base = os.path.basename(path)
    stem = os.path.splitext(base)[0] if base not in ("-", "") else "take"
    return stem or "take"


def write_gltf(path: str, motion: Motion, character, name: str | None = None,
               embed: bool = False, replace_animations: bool = False, force: bool = True,
               body=None) -> None:
    """Write `motion` (on `character`'s skeleton) as glTF 2.0.

    path: `*.glb` (binary, one file) or `*.gltf` (JSON; the buffer goes to
    `<stem>.bin` beside it, or into the JSON as a data URI with embed=True).
    name: the animation's name (default: the file's stem).
    replace_animations: for a glTF character, drop the animations it came
    with (default: keep them and add this one).
    Atomic: on any failure neither the .gltf nor its .bin is left behind."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".glb", ".gltf"):
        raise OutputError(f"{path}: a glTF output must end in .glb or .gltf")
    check_output_path(path, force=force)
    tree, blob = build_gltf(motion, character, name or _default_name(path),
                            replace_animations=replace_animations, body=body)
    if ext == ".glb":
        data = glb_bytes(tree, blob)
        with atomic_output(path, force=force) as f:
            f.write(data)
        return
    tree = dict(tree)
    if embed:
        tree["buffers"] = [{"byteLength": len(blob), "uri": "data:application/octet-stream;base64,"
                            + base64.b64encode(blob).decode("ascii")}]
        with atomic_output(path, force=force) as f:
            f.write(_json_bytes(tree))
        return
    bin_path = os.path.splitext(path)[0] + ".bin"
    tree["buffers"] = [{"byteLength": len(blob), "uri": os.path.basename(bin_path)}]
    check_output_path(bin_path, force=force)
    bin_done = False
    try:
        with atomic_output(path, force=force) as fj:
            fj.write(_json_bytes(tree))
            with atomic_output(bin_path, force=force) as fb:
                fb.write(blob)
            bin_done = True
    except BaseException:
        if bin_done:   # the JSON failed after the .bin landed: take it back
            with contextlib.suppress(OSError):
                os.unlink(bin_path)
        raise


def _json_bytes(tree: dict) -> bytes:
    return (json.dumps(tree, indent=1, ensure_ascii=False) + "\n").encode("utf-8")


# ---------------------------------------------------------------- reading

def read_gltf(path: str) -> tuple[dict, list[bytes], str]:
    """Parse a .glb or .gltf: (tree, buffers as bytes in order, base dir).

    External buffers are read from beside the file, data URIs decoded.
    Raises DataError for anything malformed (truncated GLB, bad JSON, a
    missing .bin, a buffer shorter than declared)."""
    from .fileio import read_input_bytes
    raw = read_input_bytes(path, "glTF file")
    base = os.path.dirname(os.path.abspath(path))
    glb_bin = None
    if raw[:4] == b"glTF":
        tree, glb_bin = _parse_glb(raw, path)
    else:
        try:
            tree = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise DataError(f"{path}: not a glTF file (neither GLB nor JSON: {e.__class__.__name__})") from None
    if not isinstance(tree, dict) or not isinstance(tree.get("asset"), dict):
        raise DataError(f"{path}: not a glTF file (no 'asset')")
    for key in ("buffers", "bufferViews", "accessors", "nodes", "meshes", "skins", "animations", "scenes"):
        if key in tree and not (isinstance(tree[key], list) and all(isinstance(x, dict) for x in tree[key])):
            raise DataError(f"{path}: malformed glTF ('{key}' is not a list of objects)")
    ver = str(tree["asset"].get("version", ""))
    if not ver.startswith("2."):
        raise DataError(f"{path}: glTF version {ver or '?'} is not supported (expected 2.x)")
    buffers = []
    for i, b in enumerate(tree.get("buffers", [])):
        try:
            n = int(b.get("byteLength", 0))
        except (TypeError, ValueError):
            raise DataError(f"{path}: buffer {i} has a bad byteLength") from None
        uri = b.get("uri")
        if uri is not None and not isinstance(uri, str):
            raise DataError(f"{path}: buffer {i} has a bad uri")
        if uri is None:
            if i != 0 or glb_bin is None:
                raise DataError(f"{path}: buffer {i} has no data (no uri, no GLB BIN chunk)")
            data = glb_bin
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1], validate=False)
            except (IndexError, ValueError):
                raise DataError(f"{path}: buffer {i} has a broken data URI") from None
        else:
            from urllib.parse import unquote
            bp = os.path.join(base, unquote(uri))
            if not os.path.exists(bp):
                raise DataError(f"{path}: external buffer {uri} is missing (looked for {bp})")
            data = read_input_bytes(bp, "glTF buffer")
        if len(data) < n:
            raise DataError(f"{path}: buffer {i} holds {len(data)} bytes, declares {n} (truncated?)")
        buffers.append(bytes(data[:n]))
    return tree, buffers, base


def _parse_glb(raw: bytes, path: str) -> tuple[dict, bytes | None]:
    if len(raw) < 20:
        raise DataError(f"{path}: truncated GLB ({len(raw)} bytes)")
    magic, version, length = struct.unpack_from("<III", raw, 0)
    if version != 2:
        raise DataError(f"{path}: GLB version {version} is not supported (expected 2)")
    if length > len(raw):
        raise DataError(f"{path}: truncated GLB (header says {length} bytes, file has {len(raw)})")
    off = 12
    tree = None
    binc = None
    while off + 8 <= length:
        clen, ctype = struct.unpack_from("<II", raw, off)
        off += 8
        if off + clen > length:
            raise DataError(f"{path}: truncated GLB (chunk of {clen} bytes runs past the end)")
        chunk = raw[off:off + clen]
        off += clen
        if ctype == CHUNK_JSON and tree is None:
            try:
                tree = json.loads(chunk.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError):
                raise DataError(f"{path}: corrupt GLB (its JSON chunk does not parse)") from None
        elif ctype == CHUNK_BIN and binc is None:
            binc = bytes(chunk)
    if tree is None:
        raise DataError(f"{path}: corrupt GLB (no JSON chunk)")
    return tree, binc


def accessor_array(tree: dict, buffers: list[bytes], index: int) -> np.ndarray:
    """Read accessor `index` as float64 (count, k) (or (count,) for SCALAR),
    dequantising normalized integers. Sparse accessors are applied."""
    comp = {FLOAT: "<f4", UNSIGNED_BYTE: "u1", UNSIGNED_SHORT: "<u2", UNSIGNED_INT: "<u4",
            5120: "i1", 5122: "<i2"}
    ncomp = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
    try:
        acc = tree["accessors"][index]
        dt = np.dtype(comp[acc["componentType"]])
        k = ncomp[acc["type"]]
        count = int(acc["count"])
        if "bufferView" in acc:
            bv = tree["bufferViews"][acc["bufferView"]]
            buf = buffers[bv["buffer"]]
            start = int(bv.get("byteOffset", 0)) + int(acc.get("byteOffset", 0))
            stride = int(bv.get("byteStride", 0)) or dt.itemsize * k
            end = start + stride * (count - 1) + dt.itemsize * k if count else start
            if end > int(bv.get("byteOffset", 0)) + int(bv["byteLength"]) or end > len(buf):
                raise DataError(f"accessor {index} runs past its buffer (truncated file?)")
            a = np.ndarray((count, k), dtype=dt, buffer=buf, offset=start,
                           strides=(stride, dt.itemsize)).astype(np.float64)
        else:
            a = np.zeros((count, k))
        sp = acc.get("sparse")
        if sp:
            n = int(sp["count"])
            ib = tree["bufferViews"][sp["indices"]["bufferView"]]
            idt = np.dtype(comp[sp["indices"]["componentType"]])
            io = int(ib.get("byteOffset", 0)) + int(sp["indices"].get("byteOffset", 0))
            idx = np.frombuffer(buffers[ib["buffer"]], idt, n, io).astype(int)
            vb = tree["bufferViews"][sp["values"]["bufferView"]]
            vo = int(vb.get("byteOffset", 0)) + int(sp["values"].get("byteOffset", 0))
            a[idx] = np.frombuffer(buffers[vb["buffer"]], dt, n * k, vo).reshape(n, k)
        if acc.get("normalized") and dt.kind in "ui":
            a = (a / np.iinfo(dt).max) if dt.kind == "u" else np.maximum(a / np.iinfo(dt).max, -1.0)
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise DataError(f"accessor {index} is malformed ({e.__class__.__name__}: {e})") from None
    return a[:, 0] if k == 1 else a


def node_local_matrix(node: dict) -> np.ndarray:
    """A glTF node's local transform as a (4, 4) row-major numpy matrix."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    t = np.asarray(node.get("translation", [0, 0, 0]), dtype=np.float64)
    r = Q.normalize(Q.from_xyzw(np.asarray(node.get("rotation", [0, 0, 0, 1]), dtype=np.float64)))
    s = np.asarray(node.get("scale", [1, 1, 1]), dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = Q.to_matrix(r) * s[None, :]
    m[:3, 3] = t
    return m


def world_positions_fk(motion: Motion) -> np.ndarray:
    """Joint world positions (F, J, 3) in metres, as written to glTF."""
    _, p = fk(motion.skeleton, motion.rotations, motion.translations)
    return p * motion.skeleton.units_m
