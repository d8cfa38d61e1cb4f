"""Blender's own importers on mocap7's output (runs in .blender-venv, bpy).

For each file in WORKDIR/manifest.json: import it (BVH: import_anim.bvh;
glTF: import_scene.gltf), step to the sampled frames, read every pose bone's
head in world space, convert Blender's Z-up back to the file's Y-up and
compare with mocap7's FK. Prints one JSON result and exits 1 if any error
is over the tolerance (1 mm; BVH in file units converted to mm).
usage: python bench/blender/check.py WORKDIR
"""
from __future__ import annotations

import json
import os
import sys

import bpy
import numpy as np

TOL_MM = 1.0


def reset():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.render.fps = 30
    bpy.context.scene.render.fps_base = 1.0


def heads(arm, names, frames_blender):
    """(len(frames), len(names), 3) world heads, converted to Y-up (x, z, -y)."""
    out = np.zeros((len(frames_blender), len(names), 3))
    for k, f in enumerate(frames_blender):
        bpy.context.scene.frame_set(int(f))
        bpy.context.view_layer.update()
        mw = arm.matrix_world
        for j, n in enumerate(names):
            pb = arm.pose.bones.get(n)
            if pb is None:
                out[k, j] = np.nan
                continue
            v = mw @ pb.head
            out[k, j] = (v.x, v.z, -v.y)
    return out


def armature():
    arms = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    if not arms:
        raise SystemExit("no armature imported")
    return arms[0]


def check_bvh(work, spec, frames):
    frames = spec.get("frames", frames)
    reset()
    bpy.ops.import_anim.bvh(filepath=os.path.join(work, spec["file"]), global_scale=1.0,
                            frame_start=1, use_fps_scale=False, update_scene_fps=True,
                            update_scene_duration=True, rotate_mode="NATIVE",
                            axis_forward="-Z", axis_up="Y")
    arm = armature()
    names = list(spec["ref"])
    got = heads(arm, names, [f + 1 for f in frames])
    ref = np.array([spec["ref"][n] for n in names]).transpose(1, 0, 2)
    err = np.abs(got - ref) * spec["units_m"] * 1000.0
    moved = np.abs(ref - ref[:1]) * spec["units_m"] * 1000.0
    return {"file": spec["file"], "importer": "import_anim.bvh", "joints": len(names),
            "frames": frames, "max_err_mm": float(np.nanmax(err)), "moved_mm": float(moved.max()),
            "missing": int(np.isnan(got).any(-1).sum())}


def check_gltf(work, spec, frames, fps):
    reset()
    bpy.ops.import_scene.gltf(filepath=os.path.join(work, spec["file"]))
    arm = armature()
    act = None
    for a in bpy.data.actions:
        if a.name.startswith(spec["animation"]):
            act = a
    if act is not None:
        arm.animation_data_create()
        arm.animation_data.action = act
        start = act.frame_range[0]
    else:
        start = 0.0
    names = list(spec["ref"])
    got = heads(arm, names, [start + f for f in frames])
    ref = np.array([spec["ref"][n] for n in names]).transpose(1, 0, 2)
    err = np.abs(got - ref) * 1000.0
    moved = np.abs(ref - ref[:1]) * 1000.0
    return {"file": spec["file"], "importer": "import_scene.gltf", "joints": len(names),
            "action": act.name if act else None, "frame_start": start, "frames": frames,
            "max_err_mm": float(np.nanmax(err)), "moved_mm": float(moved.max()),
            "missing": int(np.isnan(got).any(-1).sum())}


def main(work):
    with open(os.path.join(work, "manifest.json")) as f:
        man = json.load(f)
    res = {"blender": bpy.app.version_string, "tolerance_mm": TOL_MM, "results": []}
    for b in man["bvh"]:
        res["results"].append(check_bvh(work, b, man["frames"]))
    for g in man["gltf"]:
        res["results"].append(check_gltf(work, g, man["frames"], man["fps"]))
    ok = all(r["max_err_mm"] <= TOL_MM and r["missing"] == 0 for r in res["results"])
    res["ok"] = ok
    print(json.dumps(res, indent=1))
    with open(os.path.join(work, "blender_results.json"), "w") as f:
        json.dump(res, f, indent=1)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main(sys.argv[1])
