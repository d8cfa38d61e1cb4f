"""The VMC sender (mocap7.export.vmc) against receivers that are not ours:
python-osc's own ThreadingOSCUDPServer + Dispatcher, python-osc's packet
parser on a plain UDP socket (the wire types), and osc.js (npm `osc`) in
node. What a receiver must see: Unity's HumanBodyBones names, identity
rotations for a character in its T-pose, a known joint rotation as the
Unity-space quaternion it is, positions in metres, the status messages.
Failures (nobody listening, an unknown host) are one warning or one clear
error, never a traceback."""
from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_packet import OscPacket
from pythonosc.osc_server import ThreadingOSCUDPServer
from pythonosc.parsing import osc_types

from mocap7 import quat as Q
from mocap7.character.model import Character, default_character
from mocap7.errors import UsageError
from mocap7.export import vmc
from mocap7.export.vmc import HUMAN_BODY_BONES, HumanoidPlan, VmcSender, humanoid_pose, open_vmc
from mocap7.skeleton import Skeleton, fk

from conftest import ROOT

NODE = shutil.which("node")
HAVE_OSC_JS = NODE is not None and (ROOT / "node_modules" / "osc").exists()
S45 = np.sin(np.pi / 4)


# ---------------------------------------------------------------- helpers

class Receiver:
    """python-osc's threading UDP server on 127.0.0.1 with a Dispatcher that
    keeps every message (address, args) it decodes."""

    def __init__(self):
        self.messages: list[tuple[str, list]] = []
        self.lock = threading.Lock()
        d = Dispatcher()
        d.map("/VMC/Ext/*", self._keep)
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), d)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    def _keep(self, address, *args):
        with self.lock:
            self.messages.append((address, list(args)))

    def wait(self, address: str, n: int = 1, timeout: float = 5.0) -> list:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                got = [a for ad, a in self.messages if ad == address]
            if len(got) >= n:
                return got
            time.sleep(0.01)
        raise AssertionError(f"{address}: {len(got)} of {n} messages arrived")

    def bones(self) -> dict[str, np.ndarray]:
        """The last Bone/Pos of each bone: name -> (7,) p.xyz, q.xyzw."""
        with self.lock:
            return {a[0]: np.array(a[1:], dtype=float) for ad, a in self.messages if ad == "/VMC/Ext/Bone/Pos"}

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def rerested(ch: Character, seed: int = 3) -> tuple[Character, callable]:
    """The same body with every joint's local frame turned at random: the
    T-pose and the motion in the world are the same, the local numbers are
    not. Returns the character and a map of (F, J, 4/3) local motion of
    `ch` to local motion of the new one."""
    rng = np.random.default_rng(seed)
    s = ch.skeleton
    gt, _ = ch.tpose_fk()
    turn = Q.normalize(rng.standard_normal((s.n, 4)))
    frame = Q.mul(gt, turn)                                   # each joint's new rest frame in the world
    par = s.parents
    offs = s.offsets.copy()
    tpose = np.empty((s.n, 4))
    for j in range(s.n):
        if par[j] < 0:
            tpose[j] = frame[j]
        else:
            offs[j] = Q.rotate(Q.conj(frame[par[j]]), Q.rotate(gt[par[j]], s.offsets[j]))
            tpose[j] = Q.mul(Q.conj(frame[par[j]]), frame[j])
    sk = Skeleton(list(s.names), par.copy(), offs, [list(c) for c in s.channels], {}, s.units_m)
    new = Character(sk, dict(ch.roles), tpose, name="rerested", info=dict(ch.info))

    def motion(rot, trans):
        g, _ = fk(s, rot, trans)
        ng = Q.mul(Q.mul(g, Q.conj(gt)), frame)               # the world's turn applied to the new frames
        nl = np.empty_like(rot)
        nt = np.broadcast_to(offs, trans.shape).copy()
        for j in range(s.n):
            nl[:, j] = ng[:, j] if par[j] < 0 else Q.mul(Q.conj(ng[:, par[j]]), ng[:, j])
        nt[:, 0] = trans[:, 0]
        return nl, nt
    return new, motion


def tpose_frame(ch: Character):
    m = ch.tpose_motion(1)
    return m.rotations[0].copy(), m.translations[0].copy()


def bent_frame(ch: Character):
    """The T-pose with the left forearm turned to point forward (a world
    turn of -90 degrees about +Y: +X -> +Z) and the root moved 30 cm to the
    actor's left (+X) and 20 cm forward (+Z)."""
    rot, trans = tpose_frame(ch)
    rot[ch.roles["left_forearm"]] = Q.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.array(-np.pi / 2))
    trans[0] += np.array([30.0, 0.0, 20.0])
    return rot, trans


def type_tags(dgram: bytes) -> tuple[str, str]:
    address, i = osc_types.get_string(dgram, 0)
    tags, _ = osc_types.get_string(dgram, i)
    return address, tags


# ---------------------------------------------------------------- what a receiver sees

def test_tpose_arrives_as_identity_rotations_with_unity_bone_names(receiver):
    ch = default_character()
    s = VmcSender(ch, "127.0.0.1", receiver.port, on_warning=pytest.fail)
    s.open(0.01)
    first = receiver.wait("/VMC/Ext/OK")[0]
    assert first == [1, vmc.CALIBRATION_WAITING, 0, 0]           # loaded, waiting for the calibration pose
    rot, trans = tpose_frame(ch)
    s.send(rot, trans, 0.0)
    ok = receiver.wait("/VMC/Ext/OK", 2)[1]
    receiver.wait("/VMC/Ext/T", 2)
    assert ok == [1, vmc.CALIBRATED, 0, 1]
    bones = receiver.bones()
    assert list(bones) == [name for _, name in HUMAN_BODY_BONES]   # every role of the default character, in order
    for name, b in bones.items():
        assert np.allclose(b[3:], [0, 0, 0, 1], atol=1e-6), name
    # the hips: metres above the floor under them, the root on the floor
    _, p = fk(ch.skeleton, rot[None], trans[None])
    hips = p[0, ch.roles["hips"]] * ch.skeleton.units_m
    assert np.allclose(bones["Hips"][:3], [0.0, hips[1], 0.0], atol=1e-6)
    assert 0.8 < hips[1] < 1.1
    root = receiver.wait("/VMC/Ext/Root/Pos")[0]
    assert root[0] == "root" and np.allclose(root[1:], [-hips[0], 0, hips[2], 0, 0, 0, 1], atol=1e-6)
    # a bone's position is its offset from its humanoid parent, metres, Unity's x = -ours
    lh = ch.skeleton.offsets[ch.roles["left_hand"]] * ch.skeleton.units_m
    assert np.allclose(bones["LeftHand"][:3], [-lh[0], lh[1], lh[2]], atol=1e-6)
    s.close()
    assert receiver.wait("/VMC/Ext/OK", 3)[2][0] == 0                 # closed: not loaded any more


@pytest.mark.parametrize("rig", ["default", "rerested"])
def test_a_known_rotation_arrives_as_the_unity_space_quaternion(receiver, rig):
    ch = default_character()
    rot, trans = bent_frame(ch)
    if rig == "rerested":                       # local frames that are not the world's: the same packets
        ch, to_new = rerested(ch)
        r, t = to_new(rot[None], trans[None])
        rot, trans = r[0], t[0]
    s = VmcSender(ch, "127.0.0.1", receiver.port, on_warning=pytest.fail)
    s.open(0.01)
    s.send(rot, trans, 0.0)
    receiver.wait("/VMC/Ext/T", 2)
    bones = receiver.bones()
    # forward is +Z in both worlds; the left arm lies along -X in Unity's, and a Unity
    # rotation of +90 degrees about +Y turns -X into +Z: (x, y, z, w) = (0, sin 45, 0, cos 45)
    assert np.allclose(bones["LeftLowerArm"][3:], [0, S45, 0, S45], atol=1e-6)
    q = np.array([bones["LeftLowerArm"][6], *bones["LeftLowerArm"][3:6]])
    assert np.allclose(Q.rotate(q, np.array([-1.0, 0, 0])), [0, 0, 1], atol=1e-6)
    for name, b in bones.items():
        if name != "LeftLowerArm":
            assert np.allclose(b[3:], [0, 0, 0, 1], atol=1e-6), name
    # the hand moves with the forearm: its place in the forearm's frame is unchanged
    assert np.allclose(bones["LeftHand"][:3], [-0.25, 0, 0], atol=1e-6)
    root = receiver.wait("/VMC/Ext/Root/Pos")[0]
    assert np.allclose(root[1:4], [-0.30, 0, 0.20], atol=1e-6)        # 30 cm to the actor's left is Unity's -X
    s.close()


def test_a_joint_between_humanoid_bones_folds_into_the_next_bone():
    ch = default_character()                    # Spine1 sits between Spine (spine) and Spine2 (chest)
    plan = HumanoidPlan(ch)
    rot, trans = tpose_frame(ch)
    turn = Q.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.array(0.4))
    rot[ch.skeleton.index("Spine1")] = turn
    pose = humanoid_pose(plan, rot, trans)
    row = {n: pose[k + 1] for k, n in enumerate(plan.bones)}
    assert np.allclose(row["Spine"][3:], [0, 0, 0, 1])
    assert np.allclose(row["Chest"][3:], [np.sin(0.2), 0, 0, np.cos(0.2)])  # about X: x stays, mirror y, z
    # the chest's position relative to the spine: both spine joints' offsets, Spine1's turned
    off = ch.skeleton.offsets
    p = off[ch.skeleton.index("Spine1")] + Q.rotate(turn, off[ch.roles["chest"]])
    assert np.allclose(row["Chest"][:3], [-p[0] * 0.01, p[1] * 0.01, p[2] * 0.01])


def test_the_pose_does_not_depend_on_the_rigs_local_frames():
    ch = default_character()
    new, to_new = rerested(ch, seed=11)
    rng = np.random.default_rng(5)
    F = 20
    m = ch.tpose_motion(F)
    m.rotations[:] = Q.normalize(m.rotations + 0.3 * rng.standard_normal(m.rotations.shape))
    m.translations[:, 0] += rng.normal(0, 20, (F, 3))
    r2, t2 = to_new(m.rotations, m.translations)
    a, b = HumanoidPlan(ch), HumanoidPlan(new)
    for f in range(F):
        assert np.allclose(humanoid_pose(a, m.rotations[f], m.translations[f]),
                           humanoid_pose(b, r2[f], t2[f]), atol=1e-9)


def unity_world(plan: HumanoidPlan, pose: np.ndarray, parents: list[int]) -> np.ndarray:
    """What a receiver builds from one frame: each bone's world position
    (Unity's rule: position = parent position + parent rotation * local
    position, rotation = parent rotation * local rotation), from the root."""
    wq = np.empty((len(plan.bones), 4))
    wp = np.empty((len(plan.bones), 3))
    for b in range(len(plan.bones)):
        q = np.array([pose[b + 1, 6], *pose[b + 1, 3:6]])          # x y z w -> w x y z
        if parents[b] < 0:                                         # the hips, under the root
            pq, pp = np.array([pose[0, 6], *pose[0, 3:6]]), pose[0, :3]
        else:
            pq, pp = wq[parents[b]], wp[parents[b]]
        wq[b] = Q.mul(pq, q)
        wp[b] = pp + Q.rotate(pq, pose[b + 1, :3])
    return wp


@pytest.mark.parametrize("source", ["default character", "real clip"])
def test_a_receiver_rebuilds_the_joints_from_the_packets(source, shared):
    """Bones composed the way Unity composes them land where mocap7's FK puts
    the joints (mirrored, metres), over a whole motion."""
    if source == "real clip":
        from mocap7.character.load import load_character
        from mocap7.formats import bvh
        path = str(shared("data", "captures", "dataset-1_walk_normal_001.truth.bvh"))
        ch, m = load_character(path), bvh.load(path)
        rot, trans = m.rotations[::10], m.translations[::10]
    else:
        ch = default_character()
        rng = np.random.default_rng(8)
        m = ch.tpose_motion(30)
        rot = Q.normalize(m.rotations + 0.4 * rng.standard_normal(m.rotations.shape))
        trans = m.translations + np.pad(rng.normal(0, 30, (30, 1, 3)), ((0, 0), (0, ch.skeleton.n - 1), (0, 0)))
    plan = HumanoidPlan(ch)
    joints = [ch.roles[r] for r, n in HUMAN_BODY_BONES if r in ch.roles]
    by_joint = {j: b for b, j in enumerate(joints)}
    parents = []
    for j in joints:                                               # the nearest humanoid ancestor
        p = int(ch.skeleton.parents[j])
        while p >= 0 and p not in by_joint:
            p = int(ch.skeleton.parents[p])
        parents.append(by_joint.get(p, -1))
    _, pos = fk(ch.skeleton, rot, trans)
    want = pos[:, joints] * ch.skeleton.units_m * np.array([-1.0, 1.0, 1.0])
    for f in range(rot.shape[0]):
        got = unity_world(plan, humanoid_pose(plan, rot[f], trans[f]).astype(np.float32).astype(float), parents)
        assert np.abs(got - want[f]).max() < 1e-5                  # float32 on the wire: 10 um


def test_the_wire_types_sizes_and_bundles():
    ch = default_character()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5)
    s = VmcSender(ch, "127.0.0.1", sock.getsockname()[1], on_warning=pytest.fail)
    s.open(0.01)
    rot, trans = tpose_frame(ch)
    s.send(rot, trans, 0.0)
    grams = [sock.recv(65536) for _ in range(1 + len(s._packets))]
    s.close()
    sock.close()
    tags = {}
    order = []
    for g in grams:
        assert len(g) <= vmc.MAX_DATAGRAM                      # one Ethernet frame, no IP fragments
        assert g.startswith(b"#bundle\0") and g[8:16] == b"\0\0\0\0\0\0\0\1"   # timetag: immediately
        for tm in OscPacket(g).messages:
            address, t = type_tags(tm.message.dgram)
            tags.setdefault(address, set()).add(t)
            order.append(address)
    assert tags == {"/VMC/Ext/Root/Pos": {",sfffffff"}, "/VMC/Ext/Bone/Pos": {",sfffffff"},
                    "/VMC/Ext/OK": {",iiii"}, "/VMC/Ext/T": {",f"}}
    frame = order[2:]                                           # after the status bundle of open()
    assert frame[0] == "/VMC/Ext/Root/Pos" and frame[-2:] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
    assert frame.count("/VMC/Ext/Bone/Pos") == len(HUMAN_BODY_BONES)


@pytest.mark.skipif(not HAVE_OSC_JS, reason="needs node and node_modules (run `make node`)")
def test_osc_js_in_node_decodes_the_frames():
    ch = default_character()
    p = subprocess.Popen([NODE, str(ROOT / "tests" / "js" / "vmc_receive.mjs"), "3", "20000"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        first = p.stdout.readline().split()
        assert first[0] == "PORT", first
        s = VmcSender(ch, "127.0.0.1", int(first[1]), on_warning=pytest.fail)
        s.open(0.01)
        rot, trans = bent_frame(ch)
        for k in range(2):
            time.sleep(0.05)
            s.send(rot, trans, k * 0.01)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    res = json.loads(out)
    assert not res["errors"], res["errors"]
    msgs = [m for pk in res["packets"] for m in pk.get("packets", [pk])]
    bone = {m["args"][0]["value"]: m["args"] for m in msgs if m["address"] == "/VMC/Ext/Bone/Pos"}
    arm = bone["LeftLowerArm"]
    assert [a["type"] for a in arm] == ["s"] + ["f"] * 7
    assert np.allclose([a["value"] for a in arm[4:]], [0, S45, 0, S45], atol=1e-6)
    assert np.allclose([a["value"] for a in bone["LeftHand"][1:4]], [-0.25, 0, 0], atol=1e-6)
    oks = [[a["value"] for a in m["args"]] for m in msgs if m["address"] == "/VMC/Ext/OK"]
    assert oks[0] == [1, 1, 0, 0] and oks[-1] == [1, 3, 0, 1]
    assert all(a["type"] == "i" for m in msgs if m["address"] == "/VMC/Ext/OK" for a in m["args"])
    ts = [m["args"][0] for m in msgs if m["address"] == "/VMC/Ext/T"]
    assert all(t["type"] == "f" for t in ts) and ts[-1]["value"] > ts[0]["value"]


# ---------------------------------------------------------------- status, faults

def test_a_gap_says_tracking_lost_at_once_and_back_with_the_next_frame(receiver):
    ch = default_character()
    s = VmcSender(ch, "127.0.0.1", receiver.port, on_warning=pytest.fail)
    s.open(0.01)
    rot, trans = tpose_frame(ch)
    s.send(rot, trans, 0.0)
    s.gap(True)
    assert receiver.wait("/VMC/Ext/OK", 3)[2] == [1, 3, 0, 0]
    s.gap(False)
    s.send(rot, trans, 0.5)
    assert receiver.wait("/VMC/Ext/OK", 5)[-1] == [1, 3, 0, 1]
    s.close()


def test_poll_keeps_the_receiver_informed_while_nothing_is_sent(receiver, monkeypatch):
    monkeypatch.setattr(vmc, "KEEPALIVE_S", 0.0)
    ch = default_character()
    s = VmcSender(ch, "127.0.0.1", receiver.port, on_warning=pytest.fail)
    s.poll()                                        # before open: nothing
    s.open(0.01)
    s.poll()
    s.poll()
    oks = receiver.wait("/VMC/Ext/OK", 3)
    assert oks == [[1, 1, 0, 0]] * 3                # waiting for the calibration pose
    t = receiver.wait("/VMC/Ext/T", 3)
    assert t[0][0] <= t[1][0] <= t[2][0]
    s.close()


def test_nobody_listening_is_one_warning_and_never_an_exception():
    ch = default_character()
    said = []
    s = VmcSender(ch, "127.0.0.1", free_udp_port(), on_warning=said.append)
    s.open(0.01)
    rot, trans = tpose_frame(ch)
    for k in range(20):
        s.send(rot, trans, k * 0.01)
        s.poll()
        time.sleep(0.002)
    s.gap(True)
    s.close()
    assert len(said) == 1 and "connection refused" in said[0] and said[0].startswith("vmc 127.0.0.1:")
    assert s.dropped > 0 and s.frames == 20


def test_a_frame_that_is_not_finite_is_not_sent(receiver):
    ch = default_character()
    said = []
    s = VmcSender(ch, "127.0.0.1", receiver.port, on_warning=said.append)
    s.open(0.01)
    rot, trans = tpose_frame(ch)
    rot[3] = np.nan
    s.send(rot, trans, 0.0)
    s.send(rot, trans, 0.01)
    assert s.frames == 0 and len(said) == 1 and "non-finite" in said[0]
    with pytest.raises(ValueError, match=r"rotations \(22, 4\)"):
        s.send(rot[:5], trans, 0.02)
    s.close()


@pytest.mark.parametrize("spec, message", [
    ("nohost", r"--vmc nohost: expected HOST:PORT"),
    (":39539", r"no host before the ':'"),
    ("127.0.0.1:0", r"port must be 1\.\.65535, got 0"),
    ("127.0.0.1:70000", r"expected HOST:PORT|port must be"),
])
def test_bad_vmc_targets_are_one_line_usage_errors(spec, message):
    with pytest.raises(UsageError, match=message):
        open_vmc(spec, default_character())


def test_a_host_that_does_not_resolve_is_a_usage_error(monkeypatch):
    def fail(*a, **k):
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")
    monkeypatch.setattr(vmc.socket, "getaddrinfo", fail)
    with pytest.raises(UsageError, match=r"--vmc studio-pc\.lan:39539: cannot resolve host 'studio-pc\.lan'"):
        open_vmc("studio-pc.lan:39539", default_character())


def test_open_vmc_parses_ipv6_and_names():
    s = open_vmc("[::1]:39539", default_character())
    assert s.target == "[::1]:39539"
    s.close()
    s = open_vmc("localhost:39540", default_character())
    assert s.port == 39540
    s.close()
