"""BVH reading and writing: round trips, the fast number table, broken files."""
import io

import numpy as np
import pytest

from mocap7 import bvh
from mocap7 import quat as Q
from mocap7.character import default_character
from mocap7.errors import DataError
from mocap7.skeleton import Motion, fk_motion

rng = np.random.default_rng(5)


def test_round_trip_keeps_every_joint_position():
    ch = default_character()
    F = 40
    rot = Q.normalize(rng.normal(size=(F, ch.skeleton.n, 4)))
    trans = np.broadcast_to(ch.skeleton.offsets, (F, ch.skeleton.n, 3)).copy()
    trans[:, 0] += rng.normal(0, 50, (F, 3))
    m = Motion(ch.skeleton, rot, trans, 1 / 30.00003)
    f = io.BytesIO()
    bvh.write_to(f, m.skeleton, bvh.local_to_channels(m.skeleton, rot, trans), m.frame_time)
    text = f.getvalue().decode()
    assert "Frame Time: 0.03333330000\n" in text        # >= 9 significant digits
    back = bvh.parse(text)
    assert back.skeleton.names == ch.skeleton.names
    _, p0 = fk_motion(m)
    _, p1 = fk_motion(back)
    assert np.abs(p0 - p1).max() < 0.01                 # cm: 4 decimals of a degree and of a cm


def test_format_table_is_exact_to_its_decimals():
    v = np.array([[0.0, -0.00004, -0.00006, 12.5, -123.45678, 99999.99994, 1e-9, -7.0]])
    out = bvh.format_table(v, 4).decode()
    assert out.endswith("\n")
    vals = [float(x) for x in out.split()]
    assert vals == [0.0, 0.0, -0.0001, 12.5, -123.4568, 99999.9999, 0.0, -7.0]
    assert "-0.0000" not in out                          # no negative zero
    big = rng.normal(0, 300, (500, 20))
    back = np.array(bvh.format_table(big, 5).split(), float).reshape(big.shape)
    assert np.abs(back - big).max() <= 0.5e-5 + 1e-12


def test_swing_twist_splits_about_the_axis():
    q = Q.normalize(rng.normal(size=(100, 4)))
    ax = np.array([1.0, 0, 0])
    sw, tw = Q.swing_twist(q, ax)
    assert np.allclose(np.abs(np.sum(Q.mul(sw, tw) * q, -1)), 1)
    assert np.allclose(tw[:, 2:], 0)                     # twist about x only
    assert np.allclose(Q.rotate(sw, np.broadcast_to(ax, (100, 3)))[:, 0],
                       Q.rotate(q, np.broadcast_to(ax, (100, 3)))[:, 0])


@pytest.mark.parametrize("text, msg", [
    ("hello\n", "not a BVH file"),
    ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n", "MOTION"),
    ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n}\n"
     "MOTION\nFrames: 2\nFrame Time: 0.03\n0 0 0\n", "declares 2 frames but holds 1"),
    ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Wrotation\n}\n"
     "MOTION\nFrames: 1\nFrame Time: 0.03\n0 0 0\n", "unknown channel"),
    ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Xrotation Yrotation Zrotation\n}\n"
     "MOTION\nFrames: 2\nFrame Time: 0.03\n0 0 0 0\n0 0\n", "values"),
])
def test_broken_files_give_one_line(text, msg):
    with pytest.raises(DataError, match=msg) as e:
        bvh.parse(text, "x.bvh")
    assert "\n" not in str(e.value)
def _same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a.view(np.int64), b.view(np.int64))


def _smooth_motion(skel, F, seed=0, wraps=True):
    """Smooth random local rotations (Euler angles that sweep through +-180
    several times and pass near and exactly through gimbal lock) and root
    translations."""
    r = np.random.default_rng(seed)
    J = skel.n
    t = np.arange(F)[:, None]
    ang = np.cumsum(r.normal(0, 0.08, (F, J, 3)), axis=0)
    if wraps:
        ang[:, :, 0] += np.linspace(0, 7 * np.pi, F)[:, None] * np.sign(r.normal(size=J))
    ang[:, :, 1] = np.clip(ang[:, :, 1], -np.pi / 2, np.pi / 2)    # the middle angle lands on +-90
    ang[F // 3, :, 1] = np.pi / 2 - 1e-12
    ang[F // 2, :, 1] = -np.pi / 2
    rot = np.empty((F, J, 4))
    for j in range(J):
        order = skel.rotation_order(j)
        rot[:, j] = Q.from_euler(ang[:, j], order)
    rot[1::5] *= -1.0                          # q and -q: the same rotation
    trans = np.broadcast_to(skel.offsets, (F, J, 3)).copy()
    trans[:, 0] += np.cumsum(r.normal(0, 0.5, (F, 3)), axis=0) + t * 0.01
    return rot, trans


def _mixed_skeleton():
    """Rotation orders mixed (so the joints of one order are not contiguous),
    position channels on a non-root joint, a joint without channels, channel
    names in odd case."""
    names = ["root", "a", "b", "c", "d", "e", "f"]
    parents = [-1, 0, 1, 0, 3, 4, 5]
    offsets = np.arange(21, dtype=float).reshape(7, 3)
    channels = [["Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"],
                ["Zrotation", "Yrotation", "Xrotation"],
                ["Xrotation", "Yrotation", "Zrotation"],
                ["Yrotation", "xposition", "Zrotation", "Zposition", "Xrotation", "Yposition"],
                [],
                ["yrotation", "zrotation", "xrotation"],
                ["Zrotation", "Xrotation", "Yrotation"]]
    from mocap7.skeleton import Skeleton
    return Skeleton(names, np.array(parents), offsets, channels, {})


def test_local_to_channels_bit_identical_across_block_boundaries_with_wraps_and_gimbal_lock(monkeypatch):
    ch = default_character()
    F = 700
    rot, trans = _smooth_motion(ch.skeleton, F, seed=1)
    want = bvh._local_to_channels_plain(ch.skeleton, rot, trans)
    assert (np.abs(np.diff(want, axis=0)) > 180).sum() == 0     # unwrapped
    assert np.abs(want).max() > 360                             # and it had to be
    for block in (1, 2, 7, 64, 699, 700, 4000):
        monkeypatch.setattr(bvh, "_EULER_BLOCK", block)
        assert _same_bits(bvh.local_to_channels(ch.skeleton, rot, trans), want), block


def test_local_to_channels_bit_identical_other_orders_positions_and_odd_channels():
    skel = _mixed_skeleton()
    rot, trans = _smooth_motion(skel, 300, seed=2)
    trans[:, 3] += np.random.default_rng(0).normal(0, 5, (300, 3))
    got = bvh.local_to_channels(skel, rot, trans)
    assert _same_bits(got, bvh._local_to_channels_plain(skel, rot, trans))
    assert got.shape == (300, 6 + 3 + 3 + 6 + 0 + 3 + 3)


def test_local_to_channels_nan_frame_matches_the_plain_path():
    # np.unwrap carries a NaN step into every later frame; so does the blocked path
    ch = default_character()
    rot, trans = _smooth_motion(ch.skeleton, 120, seed=4)
    rot[50, 3] = np.nan
    got = bvh.local_to_channels(ch.skeleton, rot, trans)
    want = bvh._local_to_channels_plain(ch.skeleton, rot, trans)
    assert np.array_equal(got, want, equal_nan=True)


def test_local_to_channels_single_frame_and_float32_input():
    ch = default_character()
    rot, trans = _smooth_motion(ch.skeleton, 5, seed=5)
    assert _same_bits(bvh.local_to_channels(ch.skeleton, rot[:1], trans[:1]),
                      bvh._local_to_channels_plain(ch.skeleton, rot[:1], trans[:1]))
    r32, t32 = rot.astype(np.float32), trans.astype(np.float32)
    assert np.array_equal(bvh.local_to_channels(ch.skeleton, r32, t32),
                          bvh._local_to_channels_plain(ch.skeleton, r32, t32))
