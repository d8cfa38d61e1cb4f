"""Skeletons and motion as plain arrays, and forward kinematics.

Conventions:
  * joints J in file (depth-first) order, so parents[j] < j; root has -1;
  * `offsets` (J, 3) in the skeleton's own units (`units_m` metres per unit:
    0.01 for centimetres), in the parent's frame;
  * motion arrays are (F, J, ...): `rotations` (F, J, 4) local quaternions
    (w, x, y, z; see quat.py), `translations` (F, J, 3) local translations
    (the offset, or the position channels where a joint has them);
  * FK gives global rotations (F, J, 4) and positions (F, J, 3) in the same
    units as the offsets. Loops run over joints, never over frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import quat as Q


@dataclass
class Skeleton:
    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]] = field(default_factory=list)
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)
    units_m: float = 0.01

    def __post_init__(self):
        self.parents = np.asarray(self.parents, dtype=int)
        self.offsets = np.asarray(self.offsets, dtype=float)
        if not self.channels:
            self.channels = [(["Xposition", "Yposition", "Zposition"] if p < 0 else [])
                             + ["Zrotation", "Xrotation", "Yrotation"] for p in self.parents]

    @property
    def n(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.nonzero(self.parents == j)[0]]

    def rotation_order(self, j: int) -> str:
        rot = [c[0].upper() for c in self.channels[j] if c.lower().endswith("rotation")]
        return "".join(rot) if len(rot) == 3 else "ZXY"

    def has_position(self, j: int) -> bool:
        return any(c.lower().endswith("position") for c in self.channels[j])

    def chain(self, j: int) -> list[int]:
        """Joint indices from the root down to j (inclusive)."""
        out = []
        while j >= 0:
            out.append(j)
            j = int(self.parents[j])
        return out[::-1]

    def copy(self) -> "Skeleton":
        return Skeleton(list(self.names), self.parents.copy(), self.offsets.copy(),
                        [list(c) for c in self.channels],
                        {k: v.copy() for k, v in self.end_sites.items()}, self.units_m)


@dataclass
class Motion:
    skeleton: Skeleton
    rotations: np.ndarray      # (F, J, 4) local
    translations: np.ndarray   # (F, J, 3) local, skeleton units
    frame_time: float = 1.0 / 30.0

    @property
    def frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time


def fk(skel: Skeleton, rotations: np.ndarray, translations: np.ndarray | None = None):
    """Global rotations (F, J, 4) and positions (F, J, 3).

    rotations: (F, J, 4) local; translations: (F, J, 3) local (None: the
    skeleton's offsets for every frame)."""
    F = rotations.shape[0]
    J = skel.n
    grot = np.empty((F, J, 4))
    gpos = np.empty((F, J, 3))
    if translations is None:
        translations = np.broadcast_to(skel.offsets, (F, J, 3))
    for j in range(J):
        p = skel.parents[j]
        if p < 0:
            grot[:, j] = rotations[:, j]
            gpos[:, j] = translations[:, j]
        else:
            grot[:, j] = Q.mul(grot[:, p], rotations[:, j])
            gpos[:, j] = gpos[:, p] + Q.rotate(grot[:, p], translations[:, j])
    return grot, gpos


def fk_motion(m: Motion):
    return fk(m.skeleton, m.rotations, m.translations)


def rest_fk(skel: Skeleton, local_rot: np.ndarray | None = None):
    """FK of a single pose: (J, 4) local rotations (None: identity) -> (J,4), (J,3)."""
    if local_rot is None:
        local_rot = Q.identity((skel.n,))
    g, p = fk(skel, local_rot[None], skel.offsets[None])
    return g[0], p[0]
