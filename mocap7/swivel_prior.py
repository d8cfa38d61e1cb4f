"""Where people hold their elbows and knees: a prior on a limb's swivel
learned from real motion capture.

Seven sensors do not see the elbows or the knees. Given the shoulder and
the wrist, the elbow lies on a circle about the shoulder-wrist axis; the
hand's orientation narrows it down (the most probable wrist,
solve._swivel_by_wrist) but not for a wrist held bent; the knee likewise
follows the foot's turn (the paper's normal vector) only as far as the foot
turns with the shank. People are consistent, though: with the hand at a
given place before the chest and turned a given way, the elbow is mostly in
the same direction, and so is a knee for a foot placed and turned so under
the pelvis. This module predicts that direction from the limb's end alone,
by a small regression fitted on real motion (bench/fit_swivel_prior.py
fits it on the shared Bandai-Namco clips, leaving out every content the
accuracy bench and the fixtures evaluate on, and writes
data/swivel_prior.json: one table for the arms, one for the legs).

Conventions: the character's T-pose frame (Y up, facing +Z, the left side
at +X), metres; quaternions (w, x, y, z). Features and predictions are those
of a left limb; a right one is mirrored through the x = 0 plane (a position
or direction v as M v, an axis as -M v, M = diag(-1, 1, 1)), so one table
serves both sides.

Features, in the body's frame (the chest's for an arm, the pelvis's for a
leg, its rotation from the T-pose undone):
  h = (end - base) / (upper + lower bone length)     where the hand (ankle) is
  f = the end's rotation applied to the lower bone's T-pose direction
  n = the end's rotation applied to the middle joint's T-pose hinge axis
  phi = [the monomials of h up to degree 3 (20), f, n (6), f h_i, n h_i (18)]
The model is t = phi @ W, W (44, 3): the direction from the base-end axis
to the elbow (knee), in the body's frame; its length (at most 1) says how
sure the data are (an average of unit vectors that disagree is short).
"""
from __future__ import annotations

import functools
import json
import os

import numpy as np

from . import quat as Q

N_FEATURES = 44
MIRROR = np.array([-1.0, 1.0, 1.0])
_PATH = os.path.join(os.path.dirname(__file__), "data", "swivel_prior.json")

# the monomials of (x, y, z) of degree 2 and 3, as index triples (i <= j <= k) into (x, y, z)
_DEG2 = np.array([(i, j) for i in range(3) for j in range(i, 3)]).T                        # (2, 6)
_DEG3 = np.array([(i, j, k) for i in range(3) for j in range(i, 3) for k in range(j, 3)]).T   # (3, 10)
_PAIR = np.full((3, 3), -1)
for _r, (_i, _j) in enumerate(_DEG2.T):
    _PAIR[_i, _j] = _r                 # the row (after the first 4) of x_i x_j


def features(h: np.ndarray, f: np.ndarray, n: np.ndarray) -> np.ndarray:
    """phi (N, 44) from h, f, n (N, 3) (a left limb's, in the body frame):
    1, h, the monomials of degree 2 and 3, f, n, then f and n times each h_i.
    (Made feature by feature, each a contiguous row of a (44, N) array,
    returned as its transposed view.)"""
    N = h.shape[0]
    out = np.empty((N_FEATURES, N))
    out[0] = 1.0
    out[1:4] = h.T
    out[20:23] = f.T
    out[23:26] = n.T
    x = out[1:4]
    for r, (i, j) in enumerate(_DEG2.T):
        np.multiply(x[i], x[j], out=out[4 + r])
    for r, (i, j, k) in enumerate(_DEG3.T):
        np.multiply(out[4 + _PAIR[i, j]], x[k], out=out[10 + r])
    for a in range(6):
        for i in range(3):
            np.multiply(out[20 + a], x[i], out=out[26 + 3 * a + i])
    return out.T


def _mirror(side) -> np.ndarray:
    """(..., 3) per arm: 1 for a left arm, M for a right one (side (n,) or a scalar)."""
    side = np.asarray(side, dtype=float)
    return np.where(side[..., None] > 0, 1.0, MIRROR)


def limb_features(D_body, base, end, D_end, reach, dir2_T, hinge_T, side) -> np.ndarray:
    """phi (N, 44) of one limb (N = F frames) or of n limbs stacked on a
    leading axis (N = n F, limb by limb; then reach, side (n,) and dir2_T,
    hinge_T (n, 3)). D_body (F, 4) (the chest for arms, the pelvis for legs),
    D_end ([n,] F, 4): rotations from the T-pose; base, end ([n,] F, 3)
    metres (shoulder and wrist, hip and ankle); reach: upper + lower bone
    length; dir2_T, hinge_T: the lower bone's direction and the middle
    joint's hinge axis in the T-pose; side +1 for a left limb, -1 for a
    right one (mirrored). (phi is the transposed view of a feature-major
    array: phi.T is contiguous.)"""
    side = np.asarray(side, dtype=float)
    reach = np.asarray(reach, dtype=float)
    one = side.ndim == 0
    ex = (None,) if one else (slice(None), None)          # per limb -> per frame
    Dci = Q.conj(D_body)
    h = Q.rotate(Dci, end - base)
    D = Q.mul(Dci, D_end)
    f = Q.rotate(D, np.asarray(dir2_T, dtype=float)[ex])
    n = Q.rotate(D, np.asarray(hinge_T, dtype=float)[ex])
    # mirror the right limbs (x of positions and directions; an axis also flips as a whole)
    # and scale the place by the reach, in place (a limb, a component at a time)
    for i, sd in enumerate(side.reshape(-1)):
        hi, fi, ni = (h, f, n) if one else (h[i], f[i], n[i])
        hi *= 1.0 / float(reach.reshape(-1)[i])
        if sd < 0:
            hi[:, 0] *= -1.0
            fi[:, 0] *= -1.0
            ni[:, 1:] *= -1.0
    return features(h.reshape(-1, 3), f.reshape(-1, 3), n.reshape(-1, 3))


def predict(W: np.ndarray, phi: np.ndarray, D_body: np.ndarray, side) -> np.ndarray:
    """The middle joint's direction ([n,] F, 3) in the world (length at most
    1) from the features of limb_features (the same limbs)."""
    m = _mirror(side)
    ex = (slice(None),) * (m.ndim - 1) + (None,)
    t = (W.T @ phi.T).T.reshape(m.shape[:-1] + D_body.shape[:-1] + (3,))   # one matrix product, feature-major
    t = Q.rotate(D_body, t * m[ex])
    ln = np.sqrt(Q.dot(t, t))
    return Q.unscale(t, np.maximum(ln, 1.0))


def fit(phi: np.ndarray, target: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
    """Least-squares W (44, 3) with phi @ W ~ target (N, 3) (unit directions
    of the middle joint from the base-end axis, a left limb's, body frame),
    each row weighted by `weight` (N,)."""
    if weight is not None:
        sw = np.sqrt(np.asarray(weight, dtype=float))[:, None]
        phi, target = phi * sw, target * sw
    A = phi.T @ phi
    # a whisper of ridge keeps the solve regular if a feature never varies in the data
    A[np.diag_indices_from(A)] += 1e-9 * np.trace(A) / len(A)
    return np.linalg.solve(A, phi.T @ target)


KINDS = ("arm", "leg")


@functools.lru_cache(maxsize=2)
def load(kind: str = "arm") -> np.ndarray:
    """W (44, 3) of "arm" or "leg", shipped with the package (data/swivel_prior.json)."""
    with open(_PATH, encoding="utf-8") as fh:
        d = json.load(fh)
    W = np.asarray(d["coefficients"][kind], dtype=float)
    if W.shape != (N_FEATURES, 3):
        raise ValueError(f"{_PATH}: {kind} coefficients of shape {W.shape}, expected ({N_FEATURES}, 3)")
    return W
