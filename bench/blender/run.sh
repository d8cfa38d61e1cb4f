#!/usr/bin/env bash
# make test-blender: Blender (bpy, own virtualenv) imports mocap7's BVH and glTF
# and its joint positions must match mocap7's FK within 1 mm.
set -euo pipefail
cd "$(dirname "$0")/../.."
BVENV=.blender-venv
PY=${PY:-python3.11}
WORK=bench/work/blender
SHARED=${SHARED:-../shared}
if ! "$BVENV/bin/python" -c "import bpy" >/dev/null 2>&1; then
    echo "installing bpy into $BVENV (large download, once)"
    test -x "$BVENV/bin/python" || "$PY" -m venv "$BVENV"
    "$BVENV/bin/python" -m pip install -q --upgrade pip
    "$BVENV/bin/python" -m pip install -q "numpy<2" "bpy==5.0.1"
fi
rm -rf "$WORK"
mkdir -p "$WORK"
.venv/bin/python bench/blender/make_inputs.py "$WORK" "$SHARED"
"$BVENV/bin/python" bench/blender/check.py "$WORK"
