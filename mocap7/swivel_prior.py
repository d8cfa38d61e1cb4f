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


def features(h: np.ndarray, f: np.ndarray, n: np.ndarray) -> np.ndarray:
    """phi (N, 44) from h, f, n (N, 3) (a left arm's, in the chest frame):
    1, h, the monomials of degree 2 and 3, f, n, then f and n times each h_i.
    (Made feature by feature, contiguous, and returned as a transposed view.)"""
    hT = np.ascontiguousarray(h.T)
    fnT = np.concatenate([f.T, n.T], axis=0)                            # (6, N)
    out = np.empty((N_FEATURES, h.shape[0]))
    out[0] = 1.0
    out[1:4] = hT
    out[4:10] = hT[_DEG2[0]] * hT[_DEG2[1]]
    np.multiply(out[4:10][[0, 0, 0, 1, 1, 2, 3, 3, 4, 5]], hT[_DEG3[2]], out=out[10:20])
    out[26:44].reshape(6, 3, -1)[:] = fnT[:, None] * hT[None]
    out[20:26] = fnT
    return out.T


def _mirror(side) -> np.ndarray:
    """(..., 3) per arm: 1 for a left arm, M for a right one (side (n,) or a scalar)."""
    side = np.asarray(side, dtype=float)
    return np.where(side[..., None] > 0, 1.0, MIRROR)


def limb_features(D_body, base, end, D_end, reach, dir2_T, hinge_T, side) -> np.ndarray:
    """phi (F, 44) of one limb, or (n, F, 44) of n limbs stacked on a leading
    axis (then reach, side (n,) and dir2_T, hinge_T (n, 3)). D_body (F, 4)
    (the chest for arms, the pelvis for legs), D_end ([n,] F, 4): rotations
    from the T-pose; base, end ([n,] F, 3) metres (shoulder and wrist, hip
    and ankle); reach: upper + lower bone length; dir2_T, hinge_T: the lower
    bone's direction and the middle joint's hinge axis in the T-pose; side +1
    for a left limb, -1 for a right one (mirrored)."""
    m = _mirror(side)
    side = np.asarray(side, dtype=float)
    ex = (slice(None),) * (m.ndim - 1) + (None,)          # per arm -> per frame
    Dci = Q.conj(D_body)
    h = Q.rotate(Dci, end - base) * (m / np.asarray(reach, dtype=float)[..., None])[ex]
    D = Q.mul(Dci, D_end)
    f = Q.rotate(D, np.asarray(dir2_T, dtype=float)[ex]) * m[ex]
    n = Q.rotate(D, np.asarray(hinge_T, dtype=float)[ex]) * (m * side[..., None])[ex]
    shape = h.shape[:-1]
    return features(h.reshape(-1, 3), f.reshape(-1, 3), n.reshape(-1, 3)).reshape(shape + (N_FEATURES,))


def predict(W: np.ndarray, phi: np.ndarray, D_body: np.ndarray, side) -> np.ndarray:
    """The middle joint's direction ([n,] F, 3) in the world (length at most
    1) from the features of limb_features (same stacking)."""
    m = _mirror(side)
    ex = (slice(None),) * (m.ndim - 1) + (None,)
    t = Q.rotate(D_body, (phi @ W) * m[ex])
    ln = np.sqrt(np.einsum("...i,...i->...", t, t))
    return t / np.maximum(ln, 1.0)[..., None]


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
