"""One take to one file: read the take, solve it on a character, write the
motion (BVH or glTF by extension) and the report. The job behind
`mocap7 solve TAKE -o OUT`, a batch's workers and `mocap7 check`."""
from __future__ import annotations

import json
import os
import time

import numpy as np

from ..character.model import default_character
from ..export import output_format, write_motion
from ..fileio import atomic_output, check_output_path
from ..solve.options import SolveOptions
from ..solve.pipeline import solve_streams
from ..take.importer import read_take

__all__ = ["solve_take", "read_take", "output_format", "json_default"]


def solve_take(take: str, out: str, character=None, opts: SolveOptions | None = None, *,
               report_path: str | None = None, name: str | None = None, embed: bool = False,
               replace_animations: bool = False, force: bool = True, fmt: str | None = None,
               progress=None, raw_rate_hz: float | None = None) -> dict:
    """Read a take (log path or '-'), solve it on `character` (a Character or
    None for the default) and write `out` (BVH, GLB or glTF by extension;
    '-' writes BVH to stdout). Outputs are replaced atomically. Returns a
    summary dict (stable keys: take, output, format, frames, fps,
    duration_s, calibration_window_s, calibration_pose, sites (each bird's, as
    solved), notices, warnings, report)."""
    kind = output_format(out, fmt)
    if out != "-":
        check_output_path(out, force=force)
    if report_path and report_path != "-":
        check_output_path(report_path, force=True)
    tick = progress or (lambda stage, f: None)
    t0 = time.perf_counter()
    tick("read", 0.0)
    take_streams = [read_take(take, raw_rate_hz)]
    t_read = time.perf_counter() - t0
    ch = character if character is not None else default_character()
    # the streams handed over (the solve's the only reference): freed once cleaned
    res = solve_streams(take_streams.pop(), ch, opts, progress=tick, keep_world=False)
    tick("write", 0.0)
    res.report.setdefault("timings_s", {})["read_decode"] = round(t_read, 4)
    t1 = time.perf_counter()
    stem = name or (os.path.splitext(os.path.basename(take))[0] if take != "-" else "take")
    write_motion(out, res.motion, ch, kind, name=stem, embed=embed, replace_animations=replace_animations,
                 force=force)
    res.report["timings_s"]["write"] = round(time.perf_counter() - t1, 4)
    tick("done", 1.0)
    total = time.perf_counter() - t0
    res.report["timings_s"]["total"] = round(total, 4)
    res.report["realtime_factor"] = round(res.motion.frames * res.motion.frame_time / max(total, 1e-9), 1)
    summary = {
        "take": take, "output": out, "format": kind, "character": getattr(ch, "name", ""),
        "frames": res.motion.frames, "fps": round(res.motion.fps, 6),
        "duration_s": round(res.motion.frames * res.motion.frame_time, 4),
        "calibration_window_s": res.report["calibration"]["window_s"],
        "warnings": list(res.report.get("warnings", [])),
        "notices": list(res.report.get("notices", [])),
        "sites": list(res.report.get("sites", {}).get("sites", [])),
        "calibration_pose": res.report["calibration"].get("pose"),
        "report": res.report,
    }
    if report_path:
        data = (json.dumps(res.report, indent=1, sort_keys=True, default=json_default) + "\n").encode()
        with atomic_output(report_path, force=True) as f:
            f.write(data)
    return summary


def json_default(o):
    """json.dumps's `default` for numpy values in a report."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
