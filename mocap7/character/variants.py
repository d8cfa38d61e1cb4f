"""Variants of a character: its segments scaled by role (longer arms, a
short spine, wide shoulders, a big head ...), for tests, benches and for
trying a rig's proportions before building it.

A segment is the set of bones (joint offsets, parent -> joint) between two
roles, so twist helpers and unnamed joints inside it scale with it:

| part | bones |
|---|---|
| upper_arm, forearm | upper arm -> forearm, forearm -> hand |
| thigh, shank | upper leg -> lower leg, lower leg -> foot |
| spine, neck | hips -> chest, chest -> head |
| hand, foot, head | everything below the joint and its end sites (the foot: also the ankle's height over the sole) |
| shoulders, hips_width | the sideways part (T-pose X) of chest -> upper arm, hips -> upper leg |
| arms, legs | upper_arm and forearm, thigh and shank |

Scaling an offset along itself (or its sideways part) keeps every bone's
direction in the T-pose, so the variant keeps the character's T-pose local
rotations as they are. `scale` scales the whole character (offsets, end
sites, the floor, the sole points). The floor stays under the soles: the
ankles' height over the floor scales with the foot.

Conventions: see mocap7.character.model (skeleton units, T-pose world Y up,
facing +Z, left at +X; quaternions (w, x, y, z)).
"""
from __future__ import annotations

import numpy as np

from .. import quat as Q
from ..errors import UsageError
from ..skeleton import Skeleton
from .model import Character
from .roles import path_between

PARTS = ("upper_arm", "forearm", "hand", "thigh", "shank", "foot", "spine", "neck", "head",
         "shoulders", "hips_width", "arms", "legs")
_GROUPS = {"arms": ("upper_arm", "forearm"), "legs": ("thigh", "shank")}
_SIDES = ("left", "right")


def _subtree(skel: Skeleton, j: int) -> list[int]:
    """The joints below j (j excluded)."""
    return [k for k in range(skel.n) if k != j and j in skel.chain(k)]


def part_joints(character: Character, part: str) -> list[int]:
    """The joints whose offsets make up a part (see the module's table; the
    groups arms / legs are the union of theirs)."""
    if part in _GROUPS:
        return sorted({j for p in _GROUPS[part] for j in part_joints(character, p)})
    sk, r = character.skeleton, character.roles

    def between(a, b):
        return path_between(sk, r[a], r[b])[1:] if a in r and b in r else []

    sided = {"upper_arm": ("upper_arm", "forearm"), "forearm": ("forearm", "hand"),
             "thigh": ("upper_leg", "lower_leg"), "shank": ("lower_leg", "foot")}
    if part in sided:
        a, b = sided[part]
        return sorted({j for s in _SIDES for j in between(f"{s}_{a}", f"{s}_{b}")})
    if part == "spine":
        return between("hips", "chest")
    if part == "neck":
        return between("chest", "head")
    if part == "shoulders":
        return sorted({j for s in _SIDES for j in between("chest", f"{s}_upper_arm")})
    if part == "hips_width":
        return sorted({j for s in _SIDES for j in between("hips", f"{s}_upper_leg")})
    if part in ("hand", "foot"):
        return sorted({j for s in _SIDES for j in _subtree(sk, r[f"{s}_{part}"])})
    if part == "head":
        return _subtree(sk, r["head"])
    raise UsageError(f"unknown part {part!r} (one of {', '.join(PARTS)})")


def scaled_character(character: Character, scale: float = 1.0, name: str | None = None,
                     **parts: float) -> Character:
    """A copy of `character` with parts scaled (factors > 0, see PARTS) and
    the whole scaled by `scale`. E.g. scaled_character(ch, arms=1.2),
    scaled_character(ch, legs=1.2, spine=0.9), scaled_character(ch, 0.85 ...)."""
    sk = character.skeleton
    along, lateral = np.ones(sk.n), np.ones(sk.n)
    end = np.ones(sk.n)
    foot = 1.0
    for part, f in parts.items():
        if part not in PARTS:
            raise UsageError(f"unknown part {part!r} (one of {', '.join(PARTS)})")
        if not (float(f) > 0 and np.isfinite(f)):
            raise UsageError(f"part {part}: the factor must be a number > 0, got {f!r}")
        js = part_joints(character, part)
        if part in ("shoulders", "hips_width"):
            lateral[js] *= f
            continue
        along[js] *= f
        if part in ("hand", "foot", "head"):
            # the joint's own end site and every end site below it
            top = character.roles[part] if part == "head" else None
            own = [top] if top is not None else [character.roles[f"{s}_{part}"] for s in _SIDES]
            end[own + js] *= f
            if part == "foot":
                foot *= f
    if not (float(scale) > 0 and np.isfinite(scale)):
        raise UsageError(f"scale must be a number > 0, got {scale!r}")
    out = with_bone_scales(character, along * scale, lateral, end * scale, foot * scale, root_scale=scale)
    out.name = name or (character.name + " variant" if character.name else "variant")
    return out


def with_bone_scales(character: Character, along, lateral=None, end=None, foot: float = 1.0,
                     root_scale: float = 1.0) -> Character:
    """Each joint's offset times along[j] (J,), its sideways part (T-pose X)
    times lateral[j], its end site times end[j] (default: along[j]); the
    ankles' height over the floor and the sole points times `foot`; the
    root's own offset times root_scale (see with_offsets)."""
    sk = character.skeleton
    along = np.asarray(along, dtype=float)
    lateral = np.ones(sk.n) if lateral is None else np.asarray(lateral, dtype=float)
    end = along if end is None else np.asarray(end, dtype=float)
    grot_T, _ = character.tpose_fk()
    off = sk.offsets * along[:, None]
    for j in np.flatnonzero(lateral != 1.0):
        p = sk.parents[j]
        g = grot_T[p] if p >= 0 else Q.IDENTITY
        w = Q.rotate(g, off[j])
        w[0] *= lateral[j]
        off[j] = Q.inv_rotate(g, w)
    roots = sk.parents < 0
    off[roots] = sk.offsets[roots] * root_scale
    ends = {j: v * end[j] for j, v in sk.end_sites.items()}
    return with_offsets(character, off, ends, (foot, foot, foot))


def with_offsets(character: Character, offsets, end_sites: dict | None = None, foot=(1.0, 1.0, 1.0)) -> Character:
    """The character with new joint offsets (J, 3, skeleton units) and end
    sites ({joint: (3,)}; default: its own); the ankles' height over the
    floor and the sole points (a glTF model's) scaled per T-pose axis by
    `foot` (x, y, z). The T-pose rotations, roles, units, channels and
    names are kept; a glTF source is not (the mesh does not fit another
    skeleton). The floor stays under the soles: Character.floor_y is set."""
    sk = character.skeleton
    ends = {j: v.copy() for j, v in sk.end_sites.items()} if end_sites is None else dict(end_sites)
    new = Skeleton(list(sk.names), sk.parents.copy(), np.asarray(offsets, dtype=float), [list(c) for c in sk.channels],
                   ends, sk.units_m)
    fx, fy, fz = (float(x) for x in foot)
    info = dict(character.info)
    ankles = [character.roles[f"{s}_foot"] for s in _SIDES]
    _, gpos_T = character.tpose_fk()
    h = float(np.mean(gpos_T[ankles, 1])) - character.floor_y      # the ankles over the floor (units)
    out = Character(new, dict(character.roles), character.tpose.copy(), character.name, character.source, info)
    _, gpos_new = out.tpose_fk()
    info["floor_y"] = float(np.mean(gpos_new[ankles, 1])) - h * fy
    prof = info.get("profile")
    if isinstance(prof, dict) and isinstance(prof.get("ankle_height"), dict):
        info["profile"] = {**prof, "ankle_height": {k: v * fy for k, v in prof["ankle_height"].items()}}
    if isinstance(info.get("foot_points_m"), dict):
        # the sole points are in the foot's zero-pose frame: scaled along the T-pose's axes
        grot_T, _ = character.tpose_fk()
        k = np.array([fx, fy, fz])
        info["foot_points_m"] = {
            s: [Q.inv_rotate(grot_T[character.roles[f"{s}_foot"]],
                             Q.rotate(grot_T[character.roles[f"{s}_foot"]], np.asarray(v, dtype=float)) * k).tolist()
                for v in pts]
            for s, pts in info["foot_points_m"].items() if f"{s}_foot" in character.roles}
    return out


def motion_on(variant: Character, original: Character, motion):
    """A motion of `original`'s skeleton played by a variant of it (the same
    joints, scaled_character): the same local rotations, the variant's
    offsets, and what the motion translates (the root's path, the hips'
    channels) times the variant's leg over the original's (hip-joint
    heights), so a uniformly scaled variant plays it exactly scaled. For
    simulating actors of other proportions from real clips."""
    from ..skeleton import Motion
    sk, vs = motion.skeleton, variant.skeleton
    if list(vs.names) != list(sk.names):
        raise UsageError("motion_on: the variant must have the motion's joints")
    tr = motion.translations
    moving = np.flatnonzero(np.max(np.abs(tr - tr[:1]), axis=(0, 2)) > 1e-9) if motion.frames > 1 else []
    k = variant.hip_height_m / original.hip_height_m
    out = np.broadcast_to(vs.offsets, tr.shape).copy()
    for j in moving:
        out[:, j] = tr[:, j] * k
    return Motion(vs, motion.rotations.copy(), out, motion.frame_time)
