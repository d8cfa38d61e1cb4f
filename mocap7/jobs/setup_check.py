"""`mocap7 info TAKE --setup`: the check a studio runs after strapping the actor, on a short
take (the hold, a few steps): which bird is where, where each sensor sits, the calibration's
distance from the transmitter and the take's range, dead, frozen or loose sensors -- and what to
fix, in plain words.

It solves the take as `mocap7 solve` would (the same site search, calibration and checks) and
reads the solve's report; a take the solve refuses gives the solve's one line as its problem.
Distances in metres from the transmitter, offsets in centimetres in the body's frame standing
in the T-pose (x: the actor's left, y: up, z: forward).
"""
from __future__ import annotations

import numpy as np

from ..errors import DataError, Mocap7Error
from ..solve.calibrate import DEFAULT_PLACE, site_kind
from ..solve.options import SolveOptions

HOLD_FAR_M = 2.5       # a hold farther than this from the transmitter measures the actor worse
RANGE_FAR_M = 3.0      # beyond this the field bends positions by several cm (docs/calibration.md)

PLACE_WORDS = {
    ("hip", "back"): "the back of the belt", ("hip", "side"): "the side of the belt",
    ("hip", "front"): "the front of the belt", ("chest", "sternum"): "the sternum",
    ("chest", "back"): "between the shoulder blades", ("head", "top"): "the top of the head",
    ("head", "forehead"): "the forehead", ("hand", "back"): "the back of the hand",
    ("hand", "wrist"): "the back of the wrist", ("foot", "instep"): "the instep",
    ("foot", "ankle"): "the outer ankle", ("foot", "heel"): "the heel",
}


def _words(site: str) -> str:
    return site.replace("_", " ")


def _ranges(streams, window) -> dict:
    """Distances of the sensors from the transmitter: in the hold (its farthest sensor) and over
    the take (farthest, 95th percentile, seconds with a sensor beyond RANGE_FAR_M)."""
    r = np.linalg.norm(streams.pos, axis=-1)
    r = np.where(streams.valid, r, np.nan)
    with np.errstate(invalid="ignore"):
        far = np.nanmax(np.where(np.isnan(r), -1.0, r), axis=1)
    ok = far >= 0
    out = {"max_m": round(float(far[ok].max()), 2) if ok.any() else None,
           "p95_m": round(float(np.percentile(far[ok], 95)), 2) if ok.any() else None,
           "beyond_s": round(float((far > RANGE_FAR_M).sum() / streams.rate_hz), 2)}
    if window is not None:
        a, b = window
        h = far[a:b][ok[a:b]]
        out["hold_m"] = round(float(h.max()), 2) if h.size else None
    return out


def setup_check(streams, character=None, opts: SolveOptions | None = None) -> dict:
    """The setup check of a take's streams (see the module docstring). Returns a JSON-able dict:
    take facts, "sites", "calibration", "range", "sensors" (per site: bird, valid share, place,
    offset_cm, on), "problems" (what to fix, one line each), "notes" and "ok"."""
    from ..character.model import default_character
    from ..solve.pipeline import solve_streams
    from ..take.info import take_stats

    opts = opts or SolveOptions()
    st = take_stats(streams)
    out = {"frames": st["frames"], "rate_hz": st["rate_hz"], "duration_s": st["duration_s"],
           "birds": st["birds"], "log_sites": list(streams.sites), "problems": [], "notes": []}
    problems, notes = out["problems"], out["notes"]
    try:
        res = solve_streams(streams, character if character is not None else default_character(), opts)
    except Mocap7Error as e:
        res = None
        problems.append(str(e))
        out["error_exit_code"] = e.exit_code
    window = None
    F = max(1, st["frames"])
    valid = [round(1.0 - m / F, 5) for m in st["missing_records_per_bird"]]
    for b, v in enumerate(valid):
        if v == 0:
            problems.append(f"bird {b + 1} ({_words(streams.sites[b])} in the log) sent no valid record: check its "
                            "sensor cable and that it is switched on")
    found = list(streams.sites)
    if res is not None:
        rep = res.report
        sm = rep.get("sites", {})
        found = list(sm.get("sites", found))
        out["sites"] = {"found": found, "log": list(streams.sites), "changed": bool(sm.get("changed")),
                        "how": sm.get("how")}
        if sm.get("changed"):
            moved = [f"bird {b + 1} is on the {_words(x)}" for b, (x, y) in enumerate(zip(found, streams.sites))
                     if x != y]
            notes.append(f"the birds are not plugged as the log says ({', '.join(moved)}): the solve finds "
                         f"them, but re-plug them or record with --map {','.join(found)} to match")
        cal = rep["calibration"]
        window = tuple(cal["window_frames"])
        out["calibration"] = {"pose": cal["pose"], "source": cal["window_source"], "window_s": cal["window_s"],
                              "actor": {k: v for k, v in cal["actor"].items() if not isinstance(v, dict)},
                              "ratios": cal["ratios"]}
        for w in rep.get("warnings", []):
            problems.append(w)
        held = cal["actor"].get("arms_held_deg")
        if held and cal.get("pose") == "T":
            notes.append("the T-pose's arms were held off level (" + ", ".join(
                f"{side} {v['down']:.0f} deg {'down' if v['down'] >= 0 else 'up'}, {v['forward']:+.0f} forward"
                for side, v in held.items()) + "): solved as held; hold them level for a character that is not "
                "the actor's own body (the hands' height gives its shoulders' height)")
        crep = rep.get("clean", {})
        if crep.get("saturated"):
            problems.append(f"{crep['saturated']} records past the transmitter's full scale (the actor left its "
                            "range): keep the capture area nearer the transmitter or set a larger full scale")
    # one row per bird, by the site it was found on
    sensors = {}
    mounts = res.report["calibration"]["mounts"] if res is not None else {}
    loose = res.report.get("loose", {}) if res is not None else {}
    for b, site in enumerate(found):
        d = {"bird": b + 1, "log_site": streams.sites[b], "valid_fraction": valid[b]}
        m = mounts.get(site)
        if m is not None:
            kind = site_kind(site)
            place = m.get("place") or DEFAULT_PLACE.get(kind)
            d.update(place=place, where=PLACE_WORDS.get((kind, place), place),
                     offset_cm=[round(100 * v, 1) for v in m.get("offset_body_m", m["offset_m"])],
                     on=({"hand": "forearm", "foot": "shank"}.get(kind, "bone above") if m.get("bone") == "above"
                         else kind))
            if site in loose:
                d["loose"] = loose[site]
            if place != DEFAULT_PLACE.get(kind):
                notes.append(f"the {_words(site)} sensor sits at {PLACE_WORDS.get((kind, place), place)} "
                             f"(documented: {PLACE_WORDS.get((kind, DEFAULT_PLACE.get(kind)))}): solved as it sits "
                             "(docs/calibration.md gives what each site costs)")
        sensors[site] = d
    out["sensors"] = sensors
    rg = _ranges(streams, window)
    out["range"] = rg
    if rg.get("hold_m") and rg["hold_m"] > HOLD_FAR_M:
        problems.append(f"the calibration was held {rg['hold_m']:.1f} m from the transmitter: the actor is measured "
                        f"best within 2 m (hold the pose nearer the transmitter)")
    if rg["beyond_s"] > 0:
        problems.append(f"for {rg['beyond_s']:.1f} s a sensor was more than {RANGE_FAR_M:.0f} m from the transmitter "
                        f"(farthest {rg['max_m']:.1f} m), where the field bends positions by several cm: keep the "
                        "capture area within 3 m")
    out["ok"] = not problems
    return out


def check_take(take: str, character=None, opts: SolveOptions | None = None, raw_rate_hz: float | None = None) -> dict:
    """setup_check of a take file ('-': stdin)."""
    from ..take.importer import read_take
    s = read_take(take, raw_rate_hz)
    if s.frames == 0:
        raise DataError(f"{take}: the take has no frames")
    return dict(setup_check(s, character, opts), take=take)


def format_check(d: dict) -> str:
    """The human-readable setup check."""
    lines = [f"{d.get('take', 'take')}: {d['birds']} birds, {d['duration_s']:.1f} s at {d['rate_hz']:g} Hz"]
    s = d.get("sites")
    if s:
        how = "as the log says" if not s["changed"] else "NOT as the log says"
        lines.append(f"sites        plugged {how}: " + ", ".join(f"{b + 1} {_words(x)}" for b, x in enumerate(s["found"])))
    c = d.get("calibration")
    rg = d["range"]
    if c:
        src = {"marker": "at the marker", "auto": "found", "given": "as given"}.get(c["source"], c["source"])
        far = f", {rg['hold_m']:.1f} m from the transmitter" if rg.get("hold_m") else ""
        lines.append(f"calibration  {c['pose']}-pose {c['window_s'][0]:.1f}-{c['window_s'][1]:.1f} s ({src}){far}")
    if rg.get("max_m") is not None:
        lines.append(f"range        up to {rg['max_m']:.1f} m from the transmitter (95 % of the take within "
                     f"{rg['p95_m']:.1f} m)")
    rows = []
    for site, v in d["sensors"].items():
        where, off = "-", ""
        if "where" in v:
            where = v["where"] + (f" (on the {v['on']})" if v["on"] in ("forearm", "shank") else "")
            off = " ".join(f"{c:+5.1f}" for c in v["offset_cm"])
        loose = "  LOOSE" if v.get("loose", {}).get("loose") else ""
        rows.append((site, v, where, off, loose))
    w = max([len("strapped at")] + [len(r[2]) for r in rows])     # the column as wide as its longest place
    lines.append(f"{'sensor':<12}bird  {'strapped at':<{w}} {'offset cm (left up fwd)':<24} valid")
    for site, v, where, off, loose in rows:
        lines.append(f"{_words(site):<12}{v['bird']:>4}  {where:<{w}} {off:<24} {100 * v['valid_fraction']:5.1f} %{loose}")
    for n in d["notes"]:
        lines.append(f"note: {n}")
    for p in d["problems"]:
        lines.append(f"FIX: {p}")
    lines.append("ready: nothing to fix" if d["ok"] else f"{len(d['problems'])} thing{'s' if len(d['problems']) > 1 else ''} to fix")
    return "\n".join(lines)
