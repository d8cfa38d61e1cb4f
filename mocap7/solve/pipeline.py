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
from . import mounts as MT
from . import retarget as RT
from . import setup as SU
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


def calibration_window(s: SensorStreams, opts: SolveOptions) -> tuple[tuple[int, int], str, str]:
    """The calibration hold of cleaned streams whose sites are known: (frames (a, b), how it was
    found: "marker" | "auto" | "given", the pose held: "T" | "N"). opts.calibration: auto (the
    still hold that reads as a T-pose or an N-pose -- the one a calibration marker points at, else
    the longest), marker (the hold around the first marker; the second after it if none is still
    there), or START-END seconds; opts.calibration_pose: auto, T or N."""
    spec = (opts.calibration or "auto").strip().lower()
    want = _pose_option(opts)
    F = s.frames
    if spec in ("marker", "auto"):
        marks = [i for (i, k, _) in s.markers if k == "calibration"]
        if spec == "marker" and not marks:
            raise CalibrationError("the take has no calibration marker (press Enter during `record`, "
                                   "or give --calibration auto or START-END in seconds)")
        near = marks[0] if marks else None
        hd = SU.first_hold(s.pos, s.rate_hz, want, near, sites=list(s.sites))
        if hd is not None:
            return hd.window, ("marker" if marks else "auto"), hd.pose
        if want != "auto":
            alt = SU.first_hold(s.pos, s.rate_hz, "auto", near, sites=list(s.sites))
            if alt is not None:
                other = {"T": "N", "N": "T"}[want]
                raise CalibrationError(f"the calibration hold ({alt.window[0] / s.rate_hz:.1f}-"
                                       f"{alt.window[1] / s.rate_hz:.1f} s) is {'an' if other == 'N' else 'a'} "
                                       f"{other}-pose, not the {want}-pose asked for; give --calibration-pose "
                                       f"{other} or auto")
        if marks:
            # no still hold found around the marker: trust the operator
            w = (max(0, marks[0]), min(F, marks[0] + int(round(1.0 * s.rate_hz))))
            return w, "marker", _pose_of(s, w, want)
        what = {"auto": "no still T-pose or N-pose", "T": "no still T-pose with arms spread",
                "N": "no still N-pose with arms at the sides"}[want]
        raise CalibrationError(f"no calibration pose found ({what}); give the hold with --calibration START-END "
                               "in seconds, e.g. --calibration 0-2")
    w = C.parse_window(spec, s.rate_hz, F)
    return w, "given", _pose_of(s, w, want)


def _pose_option(opts) -> str:
    p = (getattr(opts, "calibration_pose", "auto") or "auto").strip()
    p = p.upper() if p.lower() in ("t", "n") else p.lower()
    if p not in ("auto", "T", "N"):
        raise UsageError(f"--calibration-pose {p!r}: expected auto, T or N")
    return p


def _pose_of(s: SensorStreams, window, want: str) -> str:
    """The pose held in a window given by hand (or pointed at by a marker): the one asked for,
    else the one the sensors stand nearer to (the user said this is the hold), a T-pose when they
    do not stand at all."""
    if want != "auto":
        return want
    a, b = window
    P = np.median(s.pos[a:b], axis=0)
    hd = SU.read_hold_as(P, np.array([0.0, 0.0, -1.0]), list(s.sites), window, "auto", strict=False)
    return "T" if hd is None else hd.pose


def site_map(streams: SensorStreams, opts: SolveOptions) -> SU.SiteMap:
    """Which bird is on which site: given (opts.sites), or read off the take's hold (the log's
    sites kept where the data agree with them); see setup.py."""
    claimed = tuple(streams.sites)
    if opts.sites:
        given = SU.parse_sites(opts.sites, len(claimed))
        return SU.SiteMap(given, claimed, "given")
    SU.check_labeling(claimed)
    if not opts.find_sites or len(claimed) < 6 or streams.frames < 3:
        return SU.SiteMap(claimed, claimed, "log")
    a, b = SU.probe_range(streams)
    probe = streams.slice(a, b)
    if np.any(~np.any(probe.valid, axis=0)):
        return SU.SiteMap(claimed, claimed, "log", notes=["a sensor has no data where the sites are read: "
                                                          "the log's sites are used"])
    pcs, _, _ = CL.clean(probe, smooth_hz=opts.smooth_hz, max_fill_s=opts.max_fill_s, hemisphere=False)
    marks = [i for (i, k, _) in pcs.markers if k == "calibration"]
    sm = SU.identify(pcs, claimed, _pose_option(opts), near=marks[0] if marks else None)
    if sm.hold is not None:
        sm.hold.window = (sm.hold.window[0] + a, sm.hold.window[1] + a)
    return sm


def _facing_of(cs, character, window, chest_ok, pose, rate_hz, own_body=True):
    """Calibration and facing evidence of cleaned streams labeled one way (the evidence on at
    most 20,000 frames evenly spread: to_world is per frame, so of those frames alone)."""
    cal = calibrate(cs, character, window, chest_ok, pose, own_body=own_body)
    step = max(1, cs.frames // 20000)
    wpos, wquat = cal.to_world(cs.pos[::step], cs.quat[::step])
    joints, D_hips = SU.facing_joints(cal, wpos, wquat, character)
    start = min(max(0, (window[1] + int(round(0.5 * rate_hz))) // step), max(0, joints["hips"].shape[0] - 2))
    return cal, SU.facing_evidence(joints, D_hips, rate_hz / step, start=start)


def _settle_facing(sm: SU.SiteMap, cs, character, window, chest_ok, pose, own_body=True):
    """Left and right by which way the actor faced: the labeling sm.sites against its mirror,
    each calibrated, by the contrast of their facing evidence (setup.facing_evidence). The log's
    sides stand unless the contrast overturns them decisively; sides read off the data need a
    clear contrast, else a CalibrationError names both orders. Returns (site map, cleaned
    streams, calibration, world pos, world quat) of the labeling chosen."""
    r = cs.rate_hz
    cal_a, ev_a = _facing_of(cs, character, window, chest_ok, pose, r, own_body)
    cs_b = SU.relabel(cs, sm.mirror)
    cal_b, ev_b = _facing_of(cs_b, character, window, chest_ok, pose, r, own_body)
    D = SU.facing_contrast(ev_a, ev_b)
    facing = {"contrast": round(D, 3), **{k: round(v, 3) for k, v in ev_a.items()}}
    if sm.how == "log" and D > -SU.FACING_DECISIVE:
        sm.facing = facing
        return (sm, cs, cal_a, *cal_a.to_world(cs.pos, cs.quat))
    if sm.how != "log" and abs(D) < SU.FACING_WEAK:
        E = float(ev_a["evidence"] - ev_b["evidence"])
        why = ("its steps and bends say one way, how its arms are held the other" if E * (D - E) < 0
               and min(abs(E), abs(D - E)) >= 1.0 else "it shows too little walking, bending or reaching")
        raise CalibrationError(f"the birds are not on the sites the log says ({sm.describe_change()}), and the take "
                               f"cannot tell the actor's left from right ({why}); give the order with --sites "
                               f"{','.join(sm.sites)} or --sites {','.join(sm.mirror)}")
    if D >= 0:
        sm.facing = facing
        return (sm, cs, cal_a, *cal_a.to_world(cs.pos, cs.quat))
    # the actor faced the other way: left and right are the other way round
    facing["contrast"] = round(-D, 3)
    sm = SU.SiteMap(sm.mirror, sm.claimed, "found", sm.hold, None, facing,
                    sm.notes + ["left and right from the way the actor faced"])
    return (sm, cs_b, cal_b, *cal_b.to_world(cs_b.pos, cs_b.quat))


def _body_offsets(mounts: dict, cal, template) -> None:
    """Each mount's offset from its joint also in the body's frame (the T-pose's world axes: x the
    actor's left, y up, z forward; metres) as offset_body_m."""
    from .rig import tpose_m
    grot_T, _ = tpose_m(template)
    for k, site in enumerate(cal.sites):
        j = cal.lower.get(site, cal.bones[k])
        mounts[site]["offset_body_m"] = np.round(Q.rotate(grot_T[j], cal.mount_off[k]), 4).tolist()


GAP_WARN_S = 1.0   # a sensor without data this long in all is said (its motion there is bridged, guessed)


def gap_warnings(crep: dict, sites: list, rate_hz: float) -> list:
    """One line per sensor that froze or had long gaps (clean's report): where, how long."""
    out = []
    frozen = crep.get("frozen", {})
    for site, f in frozen.items():
        if site not in crep.get("frozen_sensors", []):
            out.append(f"the {site.replace('_', ' ')} sensor froze (one record repeated) for "
                       f"{f['records'] / rate_hz:.1f} s from {f['first_frame'] / rate_hz:.1f} s: "
                       "its motion there is bridged, not measured (check its cable)")
    per: dict = {}
    for g in crep.get("long_gaps", []):
        per.setdefault(sites[g["sensor"]], []).append(g)
    for site, gs in per.items():
        total = sum(g["frames"] for g in gs) / rate_hz
        if site in frozen or total < GAP_WARN_S:
            continue
        big = max(gs, key=lambda g: g["frames"])
        out.append(f"the {site.replace('_', ' ')} sensor had no data for {total:.1f} s in {len(gs)} gap"
                   f"{'s' if len(gs) > 1 else ''} (longest {big['frames'] / rate_hz:.1f} s at "
                   f"{big['frame'] / rate_hz:.1f} s): its motion there is bridged, not measured")
    return out


def _loose(cal, character, wpos, wquat, contacts: dict, rate_hz: float, window) -> dict:
    """mounts.loose_straps of a solved take: the feet's bones from their mounts, their planted
    frames."""
    from .rig import tpose_m
    from .targets import sensor_bones
    sites = [x for x in ("left_foot", "right_foot") if x in cal.sites and x not in cal.lower]
    F = wpos.shape[0]
    step = max(1, F // 50000)
    bones = sensor_bones(cal, wpos[::step], wquat[::step], sites)
    grot_T, _ = tpose_m(character)
    D = {}
    for x in sites:
        j = cal.lower.get(x, cal.bones[list(cal.sites).index(x)])
        D[x] = Q.mul(bones[x][0], Q.conj(grot_T[j]))
    stance = {f"{side}_foot": np.asarray(contacts[side])[::step] for side in ("left", "right")
              if side in contacts and f"{side}_foot" not in cal.lower}
    return MT.loose_straps(D, stance, (window[1] + int(round(rate_hz))) // step, rate_hz / step)


def strap_bones(cs: SensorStreams, template, cal, wpos, wquat, chest_ok: bool, pose: str, own: bool,
                forced: dict | None = None):
    """Straps around the wrist or the ankle ride on the forearm or the shank (mounts.py): which
    bone each sensor rides on, read off the take after the hold, and the calibration again with
    those that ride lower (forced: site -> bone role, given by the user). Returns (cal, wpos,
    wquat, bones: site -> what mounts.which_bones found)."""
    bones = MT.which_bones(cal, wpos, wquat, template, cal.joints_m, cal.window[1] + int(round(0.5 * cs.rate_hz)),
                           cs.rate_hz)
    lower = {s: v["bone"] for s, v in bones.items() if not v["bone"].endswith(("_hand", "_foot"))}
    if forced is not None:
        lower = dict(forced)
    if lower:
        cal = calibrate(cs, template, cal.window, chest_ok, pose, lower=lower, own_body=own, places=cal.places)
        wpos, wquat = cal.to_world(cs.pos, cs.quat)
    return cal, wpos, wquat, bones


def measured_actor(actor, cal, cs: SensorStreams, wpos, wquat, limbs: bool = True):
    """What the hold cannot tell apart (the shoulders' width from the arms' length), the take
    can (retarget.measure_shoulders); and where the hold stood far from the transmitter, the
    limbs' lengths too (retarget.measure_limbs; limbs=False: not, as live, where a leg shortened
    when the actor first comes near the transmitter would turn the knees mid-stream). Returns
    (actor, its report)."""
    hold = np.median(cs.pos[cal.window[0]:cal.window[1]], axis=0)
    actor, rep = RT.measure_shoulders(actor, cal, wpos, wquat, cs.rate_hz, hold)
    if not limbs:
        return actor, rep
    actor, more = RT.measure_limbs(actor, cal, wpos, wquat, cs.pos, cs.rate_hz)
    return actor, {**rep, **more}


def solve_streams(streams: SensorStreams, character, opts: SolveOptions | None = None, progress=None,
                  keep_world: bool = True) -> SolveResult:
    """Solve cleaned-or-raw streams on a character. progress: optional
    callable(stage, fraction 0..1) for a progress display. keep_world=False: the result holds no
    world sensor streams, and the take's arrays are let go of as soon as each stage is done with
    them (a caller that passes the only reference to `streams` frees them after the clean: the
    retarget's arrays then take the memory the take's had -- an hour at 100 Hz: 0.4 GB less at the
    peak, and on a VM whose fresh memory pages cost the host tens of microseconds each, seconds)."""
    opts = opts or SolveOptions()
    tick = progress or (lambda stage, f: None)
    report: dict = {"frames_take": streams.frames, "rate_hz": streams.rate_hz}
    if streams.frames < 2:
        raise DataError("the take is empty (fewer than 2 frames)")
    # ---------------------------------------------------------------- which bird is where
    with _timed(report, "sites"):
        sm = site_map(streams, opts)
    if sm.changed:
        streams = SU.relabel(streams, sm.sites)
    sites = list(streams.sites)
    for s in REQUIRED_SITES:
        if s not in sites:
            raise DataError(f"the take has no {s} sensor (sites: {', '.join(sites)}); the solve needs "
                            f"{', '.join(REQUIRED_SITES)} (chest optional)")
    if opts.retarget not in RT.MODES:
        raise UsageError(f"retarget {opts.retarget!r}: expected one of {', '.join(RT.MODES)}")
    # ---------------------------------------------------------------- clean
    tick("clean", 0.0)
    with _timed(report, "clean"):
        cs, crep, _ = CL.clean(streams, smooth_hz=opts.smooth_hz, max_fill_s=opts.max_fill_s)
    if not keep_world:
        streams = None                                     # (the raw take: not read again)
    report["clean"] = crep
    warnings = report.setdefault("warnings", [])
    for d in crep.get("dead_sensors", []):
        if d != "chest":
            raise DataError(f"the {d.replace('_', ' ')} sensor has no valid sample in the take")
    for d in crep.get("frozen_sensors", []):
        if d != "chest":
            raise DataError(f"the {d.replace('_', ' ')} sensor is frozen: its bird repeats one record for "
                            f"{crep['frozen'][d]['records'] / cs.rate_hz:.1f} s of the take's {cs.frames / cs.rate_hz:.1f} s "
                            "(a sensor cable loose or a bird that stopped measuring): check it and record again")
    warnings += gap_warnings(crep, list(cs.sites), cs.rate_hz)
    chest_ok = ("chest" in sites and "chest" not in crep.get("dead_sensors", [])
                and "chest" not in crep.get("frozen_sensors", []))
    if not chest_ok:
        warnings.append("no chest sensor: the spine is solved from hip and head (six-sensor layout)")
    # ---------------------------------------------------------------- calibrate
    tick("calibrate", 0.0)
    with _timed(report, "calibrate"):
        window, how, pose = calibration_window(cs, opts)
        # the actor is fitted as a person (limbs split as people's), in the character's hierarchy
        template = RT.actor_template(character)
        own = template is character
        if sm.mirror is not None and sm.how != "given":
            sm, cs, cal, wpos, wquat = _settle_facing(sm, cs, template, window, chest_ok, pose, own)
        else:
            cal = calibrate(cs, template, window, chest_ok, pose, own_body=own)
            wpos, wquat = cal.to_world(cs.pos, cs.quat)
        cal, wpos, wquat, bones = strap_bones(cs, template, cal, wpos, wquat, chest_ok, pose, own, opts.lower_bones)
        actor = RT.actor_of(template, cal)
    report["sites"] = sm.as_dict()
    report["mounts"] = bones
    notices = report.setdefault("notices", [])
    if sm.changed:
        notices.append(f"{sm.describe_change()}, not as the log says (read off the hold and the take; "
                       "--sites forces an order)")
    if actor is not character and chest_ok:
        with _timed(report, "measure"):
            actor, report["actor_model"] = measured_actor(actor, cal, cs, wpos, wquat)
    report["calibration"] = dict(cal.as_dict(), window_source=how, pose=pose,
                                 window_s=[round(window[0] / cs.rate_hz, 3), round(window[1] / cs.rate_hz, 3)])
    _body_offsets(report["calibration"]["mounts"], cal, template)
    if cal.actor.get("fit_rms_sigma", 0.0) > C.FIT_TRUST_SIGMA:
        warnings.append(f"the calibration pose fits poorly (strap-site residual {cal.actor['fit_rms_sigma']:.1f} "
                        "sigma): the actor's proportions were not measured; hold the T-pose still, arms out, "
                        "within 2 m of the transmitter")
    # ---------------------------------------------------------------- IK
    rate = cs.rate_hz
    if not keep_world:
        cs = None                                          # the cleaned streams: the world's are what is left
    contacts: dict = {}
    with _timed(report, "ik"):
        rot, trans, irep = solve_ik(actor, cal, wpos, wquat, rate, opts, chest_ok,
                                    progress=lambda f: tick("ik", f), contacts_out=contacts)
    report["ik"] = irep
    report["loose"] = _loose(cal, template, wpos, wquat, contacts, rate, window)
    if not keep_world:
        wpos = wquat = None                                # the retarget needs none of them
    for site, v in report["loose"].items():
        if v["loose"]:
            warnings.append(f"the {site.replace('_', ' ')} sensor looks loose: the foot, standing flat, tilted "
                            f"{v['drift_deg']:.0f} deg away from flat over the take (tighten its strap)")
    # ---------------------------------------------------------------- retarget
    with _timed(report, "retarget"):
        rot, trans, report["retarget"] = RT.retarget(actor, character, rot, trans, contacts, rate, opts, hold=window)
    F = rot.shape[0]
    motion = Motion(character.skeleton, rot, trans, 1.0 / rate)
    # ---------------------------------------------------------------- cut / resample
    a, b = 0, F
    if opts.from_s is not None:
        a = int(round(opts.from_s * rate))
    if opts.to_s is not None:
        b = int(round(opts.to_s * rate)) + 1      # --to is inclusive
    if a >= F:
        raise UsageError(f"--from {opts.from_s} is past the end of the take ({F / rate:.2f} s)")
    if b <= a:
        raise UsageError("--to must be after --from")
    b = min(b, F)
    if (a, b) != (0, F):
        motion = Motion(motion.skeleton, motion.rotations[a:b], motion.translations[a:b], motion.frame_time)
    if opts.fps:
        motion = resample(motion, opts.fps)
    report["frames_out"] = motion.frames
    report["fps_out"] = round(motion.fps, 6)
    return SolveResult(motion, report, cal, (wpos, wquat) if keep_world else None)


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
