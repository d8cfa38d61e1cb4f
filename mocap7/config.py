"""`mocap7.toml`: the defaults a studio sets once.

A flat TOML table; every key is optional:

    port = "/dev/ttyUSB0"          # record, live
    baud = 115200                  # record, live
    map = ["hip", "chest", "head", "left_hand", "right_hand", "left_foot", "right_foot"]
                                   # record, live, import (a list or "hip,chest,...")
    full_scale = 144               # record, live, import: 36, 72 or 144 inches
    hemisphere = "forward"         # record, live, import
    character = "hero.bvh"         # solve, live: a file (relative to the config file) or "default"
    format = "bvh"                 # solve: bvh, glb or gltf
    retarget = "pose"              # solve: pose (the actor's joint angles) or reach (the hands'
                                   # contacts kept; docs/characters.md)
    calibration_pose = "auto"      # solve, live, info --setup: the pose held for calibration (auto, T or N;
                                   # docs/calibration.md)

Where it comes from: `mocap7 --config FILE ...`, else `./mocap7.toml` when it
exists, else nothing (`--config none` ignores ./mocap7.toml). Options given on
the command line always win over the file.

`load(path)` returns a validated dict with normalized values (map as a list
of sites, numbers as numbers, character as a path made absolute against the
config's directory); `command_defaults(cfg)` turns it into click's
`default_map` for the commands that read it.
"""
from __future__ import annotations

import os

from .errors import DataError

FILENAME = "mocap7.toml"

BAUDS = (2400, 4800, 9600, 19200, 38400, 57600, 115200)
FULL_SCALES = (36, 72, 144)
HEMISPHERES = ("forward", "aft", "upper", "lower", "left", "right")
FORMATS = ("bvh", "glb", "gltf")
RETARGETS = ("pose", "reach")
POSES = ("auto", "T", "N")
KEYS = ("port", "baud", "map", "full_scale", "hemisphere", "character", "format", "retarget", "calibration_pose")


def find(explicit: str | None = None, cwd: str | None = None) -> str | None:
    """The config file to use: `explicit` (must exist; 'none' = no file),
    else ./mocap7.toml if present, else None."""
    if explicit is not None:
        if explicit.lower() == "none":
            return None
        return explicit
    p = os.path.join(cwd or os.getcwd(), FILENAME)
    return p if os.path.isfile(p) else None


def _bad(path: str, key: str, expected: str, got) -> DataError:
    return DataError(f"{path}: {key}: expected {expected}, got {got!r}")


def validate(raw: dict, path: str = FILENAME) -> dict:
    """Check the keys and values of a parsed config; returns a normalized copy."""
    unknown = sorted(set(raw) - set(KEYS))
    if unknown:
        raise DataError(f"{path}: unknown key {unknown[0]!r} (known: {', '.join(KEYS)})")
    out: dict = {}
    if "port" in raw:
        v = raw["port"]
        if not isinstance(v, str) or not v.strip():
            raise _bad(path, "port", "a device path string", v)
        out["port"] = v
    if "baud" in raw:
        v = raw["baud"]
        if isinstance(v, str) and v.strip().isdigit():
            v = int(v)
        if isinstance(v, bool) or not isinstance(v, int) or v not in BAUDS:
            raise _bad(path, "baud", "one of " + ", ".join(map(str, BAUDS)), raw["baud"])
        out["baud"] = v
    if "map" in raw:
        v = raw["map"]
        if isinstance(v, str):
            sites = [s.strip() for s in v.split(",")]
        elif isinstance(v, list) and all(isinstance(s, str) for s in v):
            sites = [s.strip() for s in v]
        else:
            raise _bad(path, "map", "a list of site names (or 'hip,chest,...')", v)
        if not sites or any(not s for s in sites):
            raise _bad(path, "map", "a list of site names without empty entries", v)
        out["map"] = sites
    if "full_scale" in raw:
        v = raw["full_scale"]
        if isinstance(v, str) and v.strip().isdigit():
            v = int(v)
        if isinstance(v, float) and v.is_integer():
            v = int(v)
        if isinstance(v, bool) or not isinstance(v, int) or v not in FULL_SCALES:
            raise _bad(path, "full_scale", "36, 72 or 144 (inches)", raw["full_scale"])
        out["full_scale"] = v
    for key, choices in (("hemisphere", HEMISPHERES), ("format", FORMATS), ("retarget", RETARGETS)):
        if key in raw:
            v = raw[key]
            if not isinstance(v, str) or v.lower() not in choices:
                raise _bad(path, key, "one of " + ", ".join(choices), v)
            out[key] = v.lower()
    if "character" in raw:
        v = raw["character"]
        if not isinstance(v, str) or not v.strip():
            raise _bad(path, "character", "a character file or 'default'", v)
        if v != "default" and not os.path.isabs(v):
            v = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(path)), v))
        out["character"] = v
    if "calibration_pose" in raw:
        v = raw["calibration_pose"]
        got = {p.lower(): p for p in POSES}.get(v.lower()) if isinstance(v, str) else None
        if got is None:
            raise _bad(path, "calibration_pose", "auto, T or N", v)
        out["calibration_pose"] = got
    return out


def loads(text: str, path: str = FILENAME) -> dict:
    import tomllib                      # here, not at start-up: most runs have no config file
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise DataError(f"{path}: not valid TOML ({e})") from None
    return validate(raw, path)


def load(path: str | None) -> dict:
    """Read and validate a config file (None -> {})."""
    if path is None:
        return {}
    if not os.path.exists(path):
        raise DataError(f"{path}: no such config file")
    if os.path.isdir(path):
        raise DataError(f"{path}: is a directory, expected a config file")
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise DataError(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise DataError(f"{path}: not UTF-8 text") from None
    return loads(text, path)


def command_defaults(cfg: dict) -> dict:
    """click `default_map` for the commands that read the config (option
    names as click knows them; values as the options expect them)."""
    dev: dict = {}
    if "map" in cfg:
        dev["site_map"] = ",".join(cfg["map"])
    if "full_scale" in cfg:
        dev["full_scale"] = str(cfg["full_scale"])
    if "hemisphere" in cfg:
        dev["hemisphere"] = cfg["hemisphere"]
    rec = dict(dev)
    if "port" in cfg:
        rec["port"] = cfg["port"]
    if "baud" in cfg:
        rec["baud"] = str(cfg["baud"])
    out = {}
    if rec:
        out["record"] = rec
        out["live"] = dict(rec)
    if dev:
        out["import"] = dict(dev)
    return out
