"""The VMC protocol sender: a character's pose, live, over OSC/UDP.

A sink (mocap7.export.sink: open / send / gap / poll / close) for the
Virtual Motion Capture protocol (VMC protocol 2.x: VirtualMotionCapture,
EVMC4U for Unity, VMC4B for Blender, VSeeFace, Warudo, VNyan...). We are the
"Performer"; the receiver ("Marionette") listens, by default on UDP 39539.

What goes out (OSC 1.0 via python-osc: int32 'i', float32 'f', strings 's'):

    /VMC/Ext/Root/Pos  "root" p.x p.y p.z q.x q.y q.z q.w
    /VMC/Ext/Bone/Pos  NAME   p.x p.y p.z q.x q.y q.z q.w    one per bone
    /VMC/Ext/OK        loaded calibration_state calibration_mode tracking
    /VMC/Ext/T         time

  * NAME: Unity's HumanBodyBones names (HUMAN_BODY_BONES: Hips, Spine,
    Chest, Neck, Head, LeftShoulder, LeftUpperArm, LeftLowerArm, LeftHand,
    LeftUpperLeg, LeftLowerLeg, LeftFoot, LeftToes and the right side), one
    per role the character has, in the HumanBodyBones order.
  * Bone/Pos: the bone's local pose in a normalized humanoid rig, the
    convention of VRM 0.x avatars: every bone's rest orientation is the
    world's, and the rest pose is the T-pose. So q is the bone's rotation
    from its T-pose relative to its humanoid parent's (a character standing
    in its `character.tpose` sends identity everywhere), and p is the bone's
    position in its humanoid parent's frame, in metres. Joints of the
    character that are not humanoid bones (a second spine joint, a root above
    the hips) fold into the next bone down.
  * Root/Pos: the avatar's root object, on the floor under the hips (the
    hips' x and z, y = 0), rotation identity; the Hips bone's p is the
    hips' place relative to it (so a receiver that ignores bone positions
    still moves the avatar around the room).
  * OK: loaded 1 (0 after close), calibration state 1 (waiting) before the
    first frame and 3 (calibrated) from it on, mode 0 (normal), tracking 1,
    or 0 during a gap (VMC protocol 2.7's tracking status).
  * T: seconds since open() (the sender's clock, as the protocol says).

Axes, stated once: mocap7's world is right-handed, Y up, the actor facing +Z
with the actor's left at +X; Unity's is left-handed, Y up, facing +Z with the
right at +X. The edge conversion is the mirror x -> -x: positions
(x, y, z) -> (-x, y, z), quaternions (w, x, y, z) -> (w, x, -y, -z), sent
x, y, z, w as Unity stores them (w >= 0).

Each frame is a few OSC bundles (timetag "immediately") of at most
`max_datagram` bytes (1472: one Ethernet frame, no IP fragments): Root/Pos and
the bones first, OK and T last. The packets are laid out once by python-osc
at open(); a frame only rewrites their float32 fields (numpy, big-endian):
send() takes about 0.1 ms with the sendto calls (the default character).

Failures never raise into the caller and never block it: the socket is
non-blocking and connected (so an ICMP "port unreachable" from a host with
no receiver comes back as ConnectionRefusedError on a later send). A
receiver that is not there, a host that cannot be reached, a full send
buffer: each is one warning through on_warning, and the sender keeps
sending (the receiver may start later). A host name that does not resolve
is a UsageError when the sender is made.
"""
from __future__ import annotations

import socket
import time

import numpy as np
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from .. import quat as Q
from ..errors import UsageError
from .sink import Warn, Warnings, check_frame, parse_host_port

DEFAULT_PORT = 39539
#: The largest UDP payload in one 1500-byte Ethernet frame (IPv4).
MAX_DATAGRAM = 1472
#: Seconds between keep-alives (OK + T) while no frames go out.
KEEPALIVE_S = 0.5

#: (mocap7 role, Unity HumanBodyBones name), in the HumanBodyBones order.
HUMAN_BODY_BONES = (
    ("hips", "Hips"),
    ("left_upper_leg", "LeftUpperLeg"), ("right_upper_leg", "RightUpperLeg"),
    ("left_lower_leg", "LeftLowerLeg"), ("right_lower_leg", "RightLowerLeg"),
    ("left_foot", "LeftFoot"), ("right_foot", "RightFoot"),
    ("spine", "Spine"), ("chest", "Chest"), ("neck", "Neck"), ("head", "Head"),
    ("left_shoulder", "LeftShoulder"), ("right_shoulder", "RightShoulder"),
    ("left_upper_arm", "LeftUpperArm"), ("right_upper_arm", "RightUpperArm"),
    ("left_forearm", "LeftLowerArm"), ("right_forearm", "RightLowerArm"),
    ("left_hand", "LeftHand"), ("right_hand", "RightHand"),
    ("left_toes", "LeftToes"), ("right_toes", "RightToes"),
)

# /VMC/Ext/OK values
CALIBRATION_WAITING = 1
CALIBRATED = 3
MODE_NORMAL = 0


# ---------------------------------------------------------------- the pose

class HumanoidPlan:
    """What a frame's conversion needs, read once off a character.

    bones: the Unity names sent; paths: for each bone the joints from its
    humanoid parent (exclusive; for the hips: from the skeleton's root) down
    to it; parent_rest (B, 4): the humanoid parent's T-pose global rotation
    (identity for the hips); rest_inv (B, 4): the bone's T-pose global
    rotation, inverted; units_m: metres per character unit. A bone's local
    rotation in the normalized rig is parent_rest * (the path's local
    rotations, multiplied down the path) * rest_inv, linear in the path's
    product r: r @ rot_matrix (B, 4, 4), and its position is parent_rest
    applied to the path's translation, in metres: v @ pos_matrix (B, 3, 3)."""

    def __init__(self, character):
        s = character.skeleton
        g, _ = character.tpose_fk()
        roles = character.roles
        bones = [(name, roles[r]) for r, name in HUMAN_BODY_BONES if r in roles]
        if not bones or bones[0][0] != "Hips":
            raise UsageError(f"character {character.name or character.source}: no hips, nothing to send over VMC")
        mapped = {j for _, j in bones}
        paths, parent_rest = [], []
        for name, j in bones:
            chain = [j]
            p = int(s.parents[j])
            while p >= 0 and p not in mapped:
                chain.append(p)
                p = int(s.parents[p])
            if name != "Hips" and p < 0:
                raise UsageError(f"character {character.name or character.source}: joint "
                                 f"{s.names[j]} ({name}) is not below the hips")
            paths.append(chain[::-1])
            parent_rest.append(Q.IDENTITY if p < 0 else g[p])
        self.bones = [name for name, _ in bones]
        self.paths = paths
        self.first = np.array([c[0] for c in paths])
        # the bones whose path is longer than one joint, by step: (bone indices, joints)
        self.steps = [(np.array([b for b, c in enumerate(paths) if len(c) > i]),
                       np.array([c[i] for c in paths if len(c) > i]))
                      for i in range(1, max(len(c) for c in paths))]
        self.parent_rest = np.array(parent_rest, dtype=float)
        self.rest_inv = Q.conj(g[[j for _, j in bones]])
        self.units_m = float(s.units_m)
        self.n_joints = s.n
        # a * b == b @ N(a) and a * b == a @ M(b) (mocap7.quat): A r B^-1 == r @ N(A) M(B^-1)
        eye = np.eye(4)
        n_a = np.stack([Q.mul(a, eye) for a in self.parent_rest])          # rows: a * e_i
        m_b = np.stack([Q.mul(eye, b) for b in self.rest_inv])             # rows: e_i * b
        self.rot_matrix = n_a @ m_b
        self.pos_matrix = np.swapaxes(Q.to_matrix(self.parent_rest), -1, -2) * self.units_m


def humanoid_pose(plan: HumanoidPlan, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """One frame -> (1 + B, 7) rows (p.x, p.y, p.z, q.x, q.y, q.z, q.w) in
    Unity's axes, metres: row 0 the root, then the bones of plan.bones.

    rotations (J, 4) local (w, x, y, z), translations (J, 3) local, in the
    character's units."""
    r = rotations[plan.first]
    v = translations[plan.first]
    for bones, joints in plan.steps:           # down the longer paths (rare: a few bones)
        v[bones] += Q.rotate(r[bones], translations[joints])
        r[bones] = Q.mul(r[bones], rotations[joints])
    q = np.einsum("bi,bij->bj", r, plan.rot_matrix)
    p = np.einsum("bi,bij->bj", v, plan.pos_matrix)
    out = np.empty((len(plan.bones) + 1, 7))
    # the root on the floor under the hips; the hips relative to it
    out[0] = (p[0, 0], 0.0, p[0, 2], 0.0, 0.0, 0.0, 1.0)
    p[0, 0] = p[0, 2] = 0.0
    out[1:, :3] = p
    # Unity stores x y z w; w >= 0
    s = np.where(q[:, :1] < 0, -1.0, 1.0)
    out[1:, 3:6] = q[:, 1:] * s
    out[1:, 6:] = q[:, :1] * s
    # mocap7 -> Unity: the mirror x -> -x (positions: -x; quaternions: -y, -z)
    out[:, (0, 4, 5)] *= -1.0
    out += 0.0                                  # no -0.0 on the wire
    return out


# ---------------------------------------------------------------- packets

class _Packet:
    """One OSC bundle laid out by python-osc, with the word indices of the
    fields a frame rewrites (OSC fields are 4-byte words, big-endian)."""

    def __init__(self, messages: list[tuple[str, bytes, int]]):
        b = OscBundleBuilder(IMMEDIATELY)
        for _, m, _ in messages:
            b.add_content(m)
        self.buf = bytearray(b.build().dgram)
        self.f = np.frombuffer(self.buf, dtype=">f4")
        self.i = np.frombuffer(self.buf, dtype=">i4")
        self.rows, self.row_words = [], []
        self.ok_words = self.t_word = None
        at = 16                                        # "#bundle\0" + the timetag
        for kind, m, row in messages:
            end = at + 4 + m.size                      # the element's size word + the message
            if kind == "pose":
                self.rows.append(row)
                self.row_words.append(np.arange(end // 4 - 7, end // 4))
            elif kind == "ok":
                self.ok_words = np.arange(end // 4 - 4, end // 4)
            elif kind == "t":
                self.t_word = end // 4 - 1
            at = end
        self.rows = np.array(self.rows, dtype=int)
        self.row_words = np.array(self.row_words, dtype=int).reshape(-1, 7)

    def fill(self, pose: np.ndarray | None, ok, t: float) -> bytearray:
        if pose is not None and self.rows.size:
            self.f[self.row_words] = pose[self.rows]
        if self.ok_words is not None:
            self.i[self.ok_words] = ok
        if self.t_word is not None:
            self.f[self.t_word] = t
        return self.buf


def _message(address: str, args) -> object:
    m = OscMessageBuilder(address=address)
    for kind, value in args:
        m.add_arg(value, kind)
    return m.build()


def _packets(names: list[str], max_datagram: int) -> tuple[list[_Packet], _Packet]:
    """The frame's bundles (pose rows, then OK and T in the last) and the
    status bundle (OK and T alone, for keep-alives and gaps)."""
    zeros = [("f", 0.0)] * 7
    msgs = [("pose", _message("/VMC/Ext/Root/Pos", [("s", "root")] + zeros), 0)]
    msgs += [("pose", _message("/VMC/Ext/Bone/Pos", [("s", n)] + zeros), k + 1) for k, n in enumerate(names)]
    ok = ("ok", _message("/VMC/Ext/OK", [("i", 0)] * 4), -1)
    tt = ("t", _message("/VMC/Ext/T", [("f", 0.0)]), -1)
    msgs += [ok, tt]
    groups, cur, size = [], [], 16
    for msg in msgs:
        n = 4 + msg[1].size
        if cur and size + n > max_datagram:
            groups.append(cur)
            cur, size = [], 16
        cur.append(msg)
        size += n
    groups.append(cur)
    return [_Packet(g) for g in groups], _Packet([ok, tt])


# ---------------------------------------------------------------- the sender

class VmcSender:
    """A sink (mocap7.export.sink) that sends `character`'s pose to a VMC
    receiver at host:port over UDP. The host is resolved and the socket
    connected here (a name that does not resolve is a UsageError); nothing
    is sent before open()."""

    def __init__(self, character, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 on_warning: Warn | None = None, max_datagram: int = MAX_DATAGRAM):
        self.plan = HumanoidPlan(character)
        self.host, self.port = host, int(port)
        self.target = f"{host}:{port}" if ":" not in host else f"[{host}]:{port}"
        self.warnings = Warnings(on_warning, f"vmc {self.target}")
        self.max_datagram = int(max_datagram)
        try:
            infos = socket.getaddrinfo(host, self.port, type=socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as e:
            raise UsageError(f"--vmc {self.target}: cannot resolve host {host!r} "
                             f"({getattr(e, 'strerror', None) or e})") from None
        af, kind, proto, _, self.address = infos[0]
        try:
            self.sock = socket.socket(af, kind, proto)
        except OSError as e:
            raise UsageError(f"--vmc {self.target}: cannot make a socket for it ({e.strerror or e})") from None
        self.sock.setblocking(False)
        self._connected = False
        self._next_connect = 0.0
        self._connect()
        self.frames = self.dropped = 0
        self._packets = self._status = None
        self._t0 = self._last = 0.0
        self._calibration = CALIBRATION_WAITING
        self._tracking = 0
        self._in_gap = False
        self._opened = self._closed = False

    # -- the socket (never raises)
    def _connect(self) -> bool:
        try:
            self.sock.connect(self.address)
            self._connected = True
        except OSError as e:
            self._next_connect = time.monotonic() + 1.0
            self.warnings.once(f"connect:{e.errno}", f"cannot reach the receiver ({e.strerror or e}); "
                                                     "will keep trying")
        return self._connected

    def _sendto(self, data) -> bool:
        if not self._connected and (time.monotonic() < self._next_connect or not self._connect()):
            self.dropped += 1
            return False
        try:
            self.sock.send(data)
            return True
        except BlockingIOError:
            self.dropped += 1
            self.warnings.once("full", "the send buffer is full: frames dropped")
        except ConnectionRefusedError:
            self.dropped += 1
            self.warnings.once("refused", "no receiver is listening there (connection refused); "
                                          "still sending")
        except OSError as e:
            self.dropped += 1
            self.warnings.once(f"os:{e.errno}", f"cannot send ({e.strerror or e}); still trying")
        return False

    def _ok(self, loaded: int = 1) -> tuple[int, int, int, int]:
        return (loaded, self._calibration, MODE_NORMAL, self._tracking)

    def _send_status(self, loaded: int = 1) -> None:
        now = time.monotonic()
        self._last = now
        self._sendto(self._status.fill(None, self._ok(loaded), now - self._t0))

    # -- the sink
    def open(self, frame_time: float) -> None:
        """Lay out the packets; say "loaded, waiting for calibration"."""
        if self._opened:
            return
        self._packets, self._status = _packets(self.plan.bones, self.max_datagram)
        self._t0 = time.monotonic()
        self._opened = True
        self._send_status()

    def send(self, rotations, translations, t: float) -> None:
        if not self._opened or self._closed:
            return
        r, x = check_frame(rotations, translations, self.plan.n_joints)
        pose = humanoid_pose(self.plan, r, x)
        if not np.isfinite(pose).all():
            self.warnings.once("nan", "a frame with non-finite values was not sent")
            return
        self._calibration = CALIBRATED
        self._tracking = 0 if self._in_gap else 1
        now = time.monotonic()
        ok, tt = self._ok(), now - self._t0
        for pk in self._packets:
            self._sendto(pk.fill(pose, ok, tt))
        self._last = now
        self.frames += 1

    def gap(self, on: bool) -> None:
        """Tracking status 0 during a gap (said at once), 1 again after it."""
        self._in_gap = bool(on)
        self._tracking = 0 if on or self._calibration != CALIBRATED else 1
        if self._opened and not self._closed:
            self._send_status()

    def poll(self) -> None:
        """A keep-alive (OK + T) when nothing went out for KEEPALIVE_S."""
        if self._opened and not self._closed and time.monotonic() - self._last >= KEEPALIVE_S:
            self._send_status()

    def close(self) -> None:
        """Say "not loaded" once and close the socket."""
        if self._closed:
            return
        if self._opened:
            self._tracking = 0
            self._send_status(loaded=0)
        self._closed = True
        self.sock.close()


def open_vmc(spec: str, character, on_warning: Warn | None = None) -> VmcSender:
    """The sender for `--vmc HOST:PORT` (UsageError for a bad spec or host)."""
    host, port = parse_host_port(spec, f"--vmc {spec}")
    return VmcSender(character, host, port, on_warning=on_warning)
