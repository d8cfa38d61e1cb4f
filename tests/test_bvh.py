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
