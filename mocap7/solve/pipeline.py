"""The solve: sensor streams + a character -> motion on the character.

Pipeline (each stage a function over whole arrays, timed in the report):
  clean (clean.py) -> calibrate (calibrate.py) -> targets (targets.py)
  -> IK on the actor model (body_ik.py, ik.py) -> retarget onto the
  character (retarget.py) -> Motion

It ends at a `Motion`: reading takes and writing files is the job layer's
(mocap7.jobs.solve_take).

Conventions: world Y up, metres inside, actor facing +Z at calibration;
quaternions (w, x, y, z) (quat.py); the output Motion is in the character's
units (skeleton.units_m) with frame i = sample i of the take (unless cut by
from/to or resampled by fps).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .. import quat as Q
from ..errors import CalibrationError, DataError, UsageError
from ..skeleton import Motion
from ..take.streams import SensorStreams
from . import calibrate as C
from . import clean as CL
from . import retarget as RT
from .body_ik import solve_ik
from .calibrate import calibrate
from .options import REQUIRED_SITES, SolveOptions


@dataclass
class SolveResult:
    motion: Motion
    report: dict
    calibration: C.Calibration
    world_sensors: tuple = field(default=None)   # (pos (F,S,3) m, quat (F,S,4)) world


def _timed(report, name):
    class _T:
        def __enter__(self):
            self.t = time.perf_counter()

        def __exit__(self, *a):
            report.setdefault("timings_s", {})[name] = round(time.perf_counter() - self.t, 4)
    return _T()


def calibration_window(s: SensorStreams, opts: SolveOptions) -> tuple[tuple[int, int], str]:
    spec = (opts.calibration or "auto").strip().lower()
    F = s.frames
    if spec in ("marker", "auto"):
        marks = [i for (i, k, _) in s.markers if k == "calibration"]
        if spec == "marker" and not marks:
            raise CalibrationError("the take has no calibration marker (press Enter during `record`, "
                                   "or give --calibration auto or START-END in seconds)")
        near = marks[0] if marks else None
        w = C.find_tpose(s.pos, list(s.sites), s.rate_hz, near=near)
        if w is not None:
            return w, ("marker" if marks else "auto")
        if marks:
            # no still T-pose found around the marker: trust the operator
            return (max(0, marks[0]), min(F, marks[0] + int(round(1.0 * s.rate_hz)))), "marker"
        raise CalibrationError("no calibration pose found (no still T-pose with arms spread); "
                               "give the hold with --calibration START-END in seconds, e.g. --calibration 0-2")
    return C.parse_window(spec, s.rate_hz, F), "given"


def solve_streams(streams: SensorStreams, character, opts: SolveOptions | None = None, progress=None) -> SolveResult:
    """Solve cleaned-or-raw streams on a character. progress: optional
    callable(stage, fraction 0..1) for a progress display."""
    opts = opts or SolveOptions()
    tick = progress or (lambda stage, f: None)
    report: dict = {"frames_take": streams.frames, "rate_hz": streams.rate_hz}
    sites = list(streams.sites)
    for s in REQUIRED_SITES:
        if s not in sites:
            raise DataError(f"the take has no {s} sensor (sites: {', '.join(sites)}); the solve needs "
                            f"{', '.join(REQUIRED_SITES)} (chest optional)")
    if streams.frames < 2:
        raise DataError("the take is empty (fewer than 2 frames)")
    if opts.retarget not in RT.MODES:
        raise UsageError(f"retarget {opts.retarget!r}: expected one of {', '.join(RT.MODES)}")
    # ---------------------------------------------------------------- clean
    tick("clean", 0.0)
    with _timed(report, "clean"):
        cs, crep, long_gap = CL.clean(streams, smooth_hz=opts.smooth_hz, max_fill_s=opts.max_fill_s)
    report["clean"] = crep
    warnings = report.setdefault("warnings", [])
    for d in crep.get("dead_sensors", []):
        if d != "chest":
            raise DataError(f"the {d} sensor has no valid sample in the take")
    chest_ok = "chest" in sites and "chest" not in crep.get("dead_sensors", [])
    if not chest_ok:
        warnings.append("no chest sensor: the spine is solved from hip and head (six-sensor layout)")
    # ---------------------------------------------------------------- calibrate
    tick("calibrate", 0.0)
    with _timed(report, "calibrate"):
        window, how = calibration_window(cs, opts)
        # the actor is fitted as a person (limbs split as people's), in the character's hierarchy
        template = RT.actor_template(character)
        cal = calibrate(cs, template, window, chest_ok, own_body=template is character)
        actor = RT.actor_model(template, cal.ratios)
    report["calibration"] = dict(cal.as_dict(), window_source=how,
                                 window_s=[round(window[0] / cs.rate_hz, 3), round(window[1] / cs.rate_hz, 3)])
    if cal.actor.get("fit_rms_sigma", 0.0) > C.FIT_TRUST_SIGMA:
        warnings.append(f"the calibration pose fits poorly (strap-site residual {cal.actor['fit_rms_sigma']:.1f} "
                        "sigma): the actor's proportions were not measured; hold the T-pose still, arms out, "
                        "within 2 m of the transmitter")
    # ---------------------------------------------------------------- IK
    with _timed(report, "targets"):
        wpos, wquat = cal.to_world(cs.pos, cs.quat)
    contacts: dict = {}
    with _timed(report, "ik"):
        rot, trans, irep = solve_ik(actor, cal, wpos, wquat, cs.rate_hz, opts, chest_ok,
                                    progress=lambda f: tick("ik", f), contacts_out=contacts)
    report["ik"] = irep
    # ---------------------------------------------------------------- retarget
    with _timed(report, "retarget"):
        rot, trans, report["retarget"] = RT.retarget(actor, character, rot, trans, contacts, cs.rate_hz, opts)
    F = rot.shape[0]
    motion = Motion(character.skeleton, rot, trans, 1.0 / cs.rate_hz)
    # ---------------------------------------------------------------- cut / resample
    a, b = 0, F
    if opts.from_s is not None:
        a = int(round(opts.from_s * cs.rate_hz))
    if opts.to_s is not None:
        b = int(round(opts.to_s * cs.rate_hz)) + 1      # --to is inclusive
    if a >= F:
        raise UsageError(f"--from {opts.from_s} is past the end of the take ({F / cs.rate_hz:.2f} s)")
    if b <= a:
        raise UsageError("--to must be after --from")
    b = min(b, F)
    if (a, b) != (0, F):
        motion = Motion(motion.skeleton, motion.rotations[a:b], motion.translations[a:b], motion.frame_time)
    if opts.fps:
        motion = resample(motion, opts.fps)
    report["frames_out"] = motion.frames
    report["fps_out"] = round(motion.fps, 6)
    return SolveResult(motion, report, cal, (wpos, wquat))


def resample(m: Motion, fps: float) -> Motion:
    """Resample a motion to fps (slerp rotations, linear translations)."""
    if fps <= 0:
        raise UsageError(f"--fps must be > 0, got {fps}")
    T = (m.frames - 1) * m.frame_time
    n = int(np.floor(T * fps + 1e-9)) + 1
    t = np.arange(n) / fps
    x = t / m.frame_time
    i0 = np.clip(np.floor(x).astype(int), 0, m.frames - 1)
    i1 = np.clip(i0 + 1, 0, m.frames - 1)
    f = (x - i0)
    rot = Q.slerp(m.rotations[i0], m.rotations[i1], np.broadcast_to(f[:, None], (n, m.rotations.shape[1])))
    tr = m.translations[i0] * (1 - f)[:, None, None] + m.translations[i1] * f[:, None, None]
    return Motion(m.skeleton, rot, tr, 1.0 / fps)
