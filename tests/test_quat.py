import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from mocap7 import quat as Q

rng = np.random.default_rng(7)


def test_convention_i_j_is_k():
    i = np.array([0.0, 1, 0, 0])
    j = np.array([0.0, 0, 1, 0])
    assert np.allclose(Q.mul(i, j), [0, 0, 0, 1])


def test_rotate_matches_scipy_active():
    q = Q.normalize(rng.normal(size=(50, 4)))
    v = rng.normal(size=(50, 3))
    assert np.allclose(Q.rotate(q, v), R.from_quat(Q.to_xyzw(q)).apply(v))


def test_mul_applies_right_first():
    a, b = Q.normalize(rng.normal(size=(2, 20, 4)))
    v = rng.normal(size=(20, 3))
    assert np.allclose(Q.rotate(Q.mul(a, b), v), Q.rotate(a, Q.rotate(b, v)))


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_round_trip_and_gimbal_lock(order):
    a = rng.uniform(-3, 3, (200, 3))
    a[:, 1] = rng.uniform(-1.5, 1.5, 200)
    q = Q.from_euler(a, order)
    assert np.allclose(np.abs(np.sum(q * Q.from_euler(Q.to_euler(q, order), order), -1)), 1)
    a[:, 1] = np.pi / 2
    q = Q.from_euler(a, order)
    assert np.allclose(np.abs(np.sum(q * Q.from_euler(Q.to_euler(q, order), order), -1)), 1)


def test_euler_is_intrinsic_like_bvh():
    # ZXY intrinsic = scipy's uppercase (intrinsic) "ZXY"
    a = rng.uniform(-1, 1, (10, 3))
    q = Q.from_euler(a, "ZXY")
    ref = R.from_euler("ZXY", a).as_quat()
    assert np.allclose(np.abs(np.sum(Q.to_xyzw(q) * ref, -1)), 1)


def test_matrix_round_trip_and_between():
    q = Q.normalize(rng.normal(size=(100, 4)))
    assert np.allclose(np.abs(np.sum(Q.from_matrix(Q.to_matrix(q)) * q, -1)), 1)
    u, v = rng.normal(size=(2, 100, 3))
    r = Q.between(u, v)
    assert np.allclose(Q.rotate(r, u / np.linalg.norm(u, axis=-1, keepdims=True)),
                       v / np.linalg.norm(v, axis=-1, keepdims=True))
    # opposite directions
    r = Q.between(np.array([[1.0, 0, 0]]), np.array([[-1.0, 0, 0]]))
    assert np.allclose(Q.rotate(r, np.array([[1.0, 0, 0]])), [[-1, 0, 0]])


def test_slerp_unroll_rotvec():
    a, b = Q.normalize(rng.normal(size=(2, 30, 4)))
    assert np.allclose(Q.slerp(a, b, 0.0), a * np.sign(np.sum(a * a, -1))[:, None])
    m = Q.slerp(a, b, 0.5)
    assert np.allclose(Q.angle_between(a, m), Q.angle_between(m, b))
    seq = Q.normalize(rng.normal(size=(40, 4)))
    seq = Q.slerp(seq[:1], seq[1:2], np.linspace(0, 1, 40))
    seq[::3] *= -1
    un = Q.unroll(seq)
    assert np.all(np.sum(un[1:] * un[:-1], -1) > 0)
    rv = rng.uniform(-1, 1, size=(20, 3))  # angles < pi: exact round trip
    assert np.allclose(Q.to_rotvec(Q.from_rotvec(rv)), rv)
    back = Q.from_rotvec(Q.to_rotvec(a))
    assert np.allclose(np.abs(np.sum(back * a, -1)), 1)


def _component_major(x):
    """x (..., F, k) laid out as (..., k, F) in memory."""
    return np.ascontiguousarray(np.swapaxes(x, -1, -2)).swapaxes(-1, -2)


def test_results_are_component_major_and_layout_free():
    # every path of mul / rotate / cross gives the same numbers whichever way its
    # input is laid out, and its result is component-major (rows contiguous per
    # component: what the component-at-a-time arithmetic reads fastest)
    a, b = Q.normalize(rng.normal(size=(2, 3, 40, 4)))
    v = rng.normal(size=(3, 40, 3))
    c4, c3 = Q.normalize(rng.normal(size=4)), rng.normal(size=3)
    cases = {
        "mul": lambda x, y, w: Q.mul(x, y),
        "mul const": lambda x, y, w: Q.mul(x, c4),
        "const mul": lambda x, y, w: Q.mul(c4, x),
        "mul one per row": lambda x, y, w: Q.mul(x, y[:, :1]),
        "inv_mul": lambda x, y, w: Q.inv_mul(x, y),
        "rotate": lambda x, y, w: Q.rotate(x, w),
        "rotate const": lambda x, y, w: Q.rotate(x, c3),
        "const rotate": lambda x, y, w: Q.rotate(c4, w),
        "inv_rotate": lambda x, y, w: Q.inv_rotate(x, w),
        "cross": lambda x, y, w: Q.cross(w, w[[1, 2, 0]]),
        "scale": lambda x, y, w: Q.scale(w, x[..., 0]),
        "from_frame": lambda x, y, w: Q.from_frame(w, w[[1, 2, 0]]),
    }
    for name, f in cases.items():
        plain = f(a, b, v)
        cm = f(_component_major(a), _component_major(b), _component_major(v))
        assert np.allclose(plain, cm, rtol=0, atol=1e-15), name
        for r in (plain, cm):
            assert r.strides[-2] == 8 and r.strides[-1] >= 8 * r.shape[-2], (name, r.strides)
    assert Q.empty((5, 3)).strides == (8, 40) and Q.empty((2, 5, 4)).strides == (40, 8, 80)
    s = Q.stack([v[0], _component_major(v[1])])
    assert np.array_equal(s, v[:2]) and s.strides == (8 * 40, 8, 8 * 80)


def test_rotate_each_is_rotate_of_each_vector():
    q = Q.normalize(rng.normal(size=(2, 30, 4)))
    vs = rng.normal(size=(3, 3))
    r = Q.rotate_each(q, vs)
    assert r.shape == (3, 2, 30, 3)
    for i in range(3):
        np.testing.assert_allclose(r[i], Q.rotate(q, vs[i]), rtol=0, atol=1e-15)
