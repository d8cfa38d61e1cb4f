"""`mocap7 live` end to end: a real pseudo-terminal, our emulator playing the
shipped takes, the log checked as `record`'s is (tests/test_record.py), the
stream read off stdout, kill -9, a stalled solver, a vanishing port, bad options."""
from __future__ import annotations

import json
import re
import socket
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mocap7.device import emulator
from mocap7.take import m7log

from conftest import FIXTURES
from test_record import assert_is_prefix_run, clean_stream, emu, one_line_error  # noqa: F401 (emu: a fixture)

CLI = [sys.executable, "-m", "mocap7.cli.main"]
WALK = str(FIXTURES / "walk_normal.m7")


def walk_bytes():
    return m7log.read_raw(WALK)[1]


def live(*args, stdin=subprocess.DEVNULL, wait=True, timeout=60, env=None, cmd="live"):
    p = subprocess.Popen(CLI + [cmd, *args], stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=dict(os.environ, **(env or {})))
    if not wait:
        return p
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err.decode()


def grown(path, size: int, timeout: float = 20.0) -> None:
    """Wait until the file at path holds `size` bytes (the recording is under way)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < size):
        time.sleep(0.02)


def motion_lines(bvh: bytes) -> list[bytes]:
    head, sep, rest = bvh.partition(b"Frame Time:")
    assert sep and head.startswith(b"HIERARCHY") and b"MOTION" in head
    return [ln for ln in rest.split(b"\n")[1:] if ln.strip()]


def channels(bvh: bytes) -> int:
    return sum(int(ln.split()[1]) for ln in bvh.split(b"\n") if ln.strip().startswith(b"CHANNELS"))


def test_live_records_the_take_and_streams_the_character(emu, tmp_path):
    src = walk_bytes()
    e = emu(src, rate_hz=30, loop=True)
    out, rep = tmp_path / "t.m7", tmp_path / "r.json"
    rc, bvh, err = live("--port", e.path, "-o", str(out), "--bvh", "-", "--duration", "6", "--report", str(rep),
                        "--vmc", "127.0.0.1:9")                 # (no VMC receiver there)
    assert rc == 0, err
    assert "Traceback" not in err
    assert sum("127.0.0.1:9" in ln for ln in err.splitlines()) == 1    # said once, the take goes on
    # the log: exactly what `record` writes
    s = m7log.read_streams(str(out))
    st = s.meta["log_stats"]
    assert st["clean_close"] and st["torn_bytes"] == 0 and s.frames >= 150
    _, raw = m7log.read_raw(str(out))
    assert_is_prefix_run(raw, src * 3)
    assert s.meta["source"] == "record" and s.meta["device"]["port"] == e.path
    # the stream: the character's hierarchy, a line per solved frame, every channel a number
    lines = motion_lines(bvh)
    r = json.loads(rep.read_text())
    assert r["frames"] == s.frames and r["live"]["frames_solved"] == len(lines) > 100
    nch = channels(bvh)
    assert all(len(ln.split()) == nch for ln in lines)
    assert np.isfinite(np.array([ln.split() for ln in lines[:50]], dtype=float)).all()
    # the status: what it waits for, then calibrated; the summary with the latency
    assert "| live: waiting: stand still in a T-pose" in err
    assert "| live: calibrated" in err and "live: calibrated on the T-pose" in err
    assert "recorded " in err and "live: solved" in err and "latency median" in err
    lat = r["live"]["latency_ms"]
    assert lat["median"] > 0 and lat["p99"] >= lat["median"]
    assert r["live"]["smoother_lag_frames"] == 1 and r["live"]["frames_dropped"] == 0


@pytest.mark.slow
def test_kill_9_loses_no_more_than_record_and_ends_the_solver(emu, tmp_path):
    src = clean_stream()
    e = emu(src, rate_hz=100)
    out = tmp_path / "k.m7"
    p = live("--port", e.path, "-o", str(out), "--bvh", "-", wait=False)
    grown(out, 20000)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)
    s = m7log.read_streams(str(out))
    assert not s.meta["log_stats"]["clean_close"] and s.frames >= 150
    _, raw = m7log.read_raw(str(out))
    assert_is_prefix_run(raw, e.source)
    assert s.valid[:-1].all()               # nothing lost but what was in flight, as with `record`
    # the solver held stdout (the stream): it ends when the recorder is gone
    t0 = time.monotonic()
    p.stdout.read()
    assert time.monotonic() - t0 < 5.0


@pytest.mark.slow
def test_a_stalled_solver_does_not_stall_the_log(emu, tmp_path):
    src = clean_stream(F=200)                   # 2 s at 100 Hz, then the flock goes quiet
    logs = {}
    for name, cmd, env in (("record", "record", None), ("live", "live", {"MOCAP7_LIVE_STALL": "1.5"})):
        e = emu(src, rate_hz=100)
        out = tmp_path / f"{name}.m7"
        args = ["--port", e.path, "-o", str(out), "--duration", "4"] + (["--bvh", "-"] if cmd == "live" else [])
        rc, _, err = live(*args, cmd=cmd, env=env)
        assert rc == 0, err
        logs[name] = out
        if cmd == "live":
            live_err = err
    rec = {k: list(m7log.read_records(str(v))) for k, v in logs.items()}
    data = {k: b"".join(r[2] for r in v if r[0] == "data") for k, v in rec.items()}
    assert data["live"] == data["record"] == src            # every byte, as `record` has it
    assert [r[2] for r in rec["live"] if r[0] == "marker"] == [r[2] for r in rec["record"] if r[0] == "marker"]
    # the chunks were logged as they came while the solver slept: no hole in their times
    t = np.array([r[1] for r in rec["live"] if r[0] == "data"])
    assert np.diff(t).max() < 0.25
    assert "Traceback" not in live_err and "dropped" in live_err


@pytest.mark.slow
def test_the_port_vanishes_and_the_take_and_the_stream_go_on(emu, tmp_path):
    src = walk_bytes()
    link = str(tmp_path / "flock")
    e = emu(src, rate_hz=30, loop=True, link=link, disconnect_after=3.5, reconnect_after=1.0)
    out, rep = tmp_path / "d.m7", tmp_path / "d.json"
    rc, bvh, err = live("--port", link, "-o", str(out), "--bvh", "-", "--duration", "7.5", "--report", str(rep))
    assert rc == 0, err
    assert "reconnected" in err
    s = m7log.read_streams(str(out))
    assert [m[1] for m in s.markers] == ["gap", "reconnect"]
    _, raw = m7log.read_raw(str(out))
    assert_is_prefix_run(raw, src * 3)
    r = json.loads(rep.read_text())["live"]
    gap_frame = s.markers[0][0]
    # frames were solved after the gap too (the solver started afresh on the new stream)
    assert r["frames_solved"] > gap_frame - r["first_solved_frame"] + 20
    assert len(motion_lines(bvh)) == r["frames_solved"]


@pytest.mark.slow
def test_enter_marks_the_log_and_recalibrates(emu, tmp_path):
    src = walk_bytes()                           # looped at twice its speed: a T-pose every 3.8 s
    e = emu(src, rate_hz=60, loop=True)
    out, rep = tmp_path / "e.m7", tmp_path / "e.json"
    p = live("--port", e.path, "-o", str(out), "--bvh", "-", "--duration", "8", "--report", str(rep),
             stdin=subprocess.PIPE, wait=False)
    grown(out, 2000)
    time.sleep(len(emulator.split_frames(src)) / 60.0 + 0.2)     # into the second hold
    p.stdin.write(b"\n")
    p.stdin.flush()
    _, err = p.communicate(timeout=40)
    err = err.decode()
    assert p.returncode == 0, err
    s = m7log.read_streams(str(out))
    assert [m[1] for m in s.markers] == ["calibration"]
    assert "calibration pose marked" in err
    assert json.loads(rep.read_text())["live"]["calibrations"] == 2


# ------------------------------------------------------------------ bad options: one line, before the port
@pytest.mark.parametrize("args, text", [
    (["--vmc", "nohost"], "--vmc nohost: expected HOST:PORT"),
    (["--bvh", "ftp://x"], "--bvh ftp://x: expected - (stdout) or tcp://HOST:PORT"),
    ([], "nothing to stream: give --vmc HOST:PORT and/or --bvh"),
    (["--bvh", "-", "--birds", "5", "--map", "hip,chest,head,left_foot,right_foot"],
     "no left_hand sensor among the sites"),
    (["--bvh", "-", "--map", "hip,head"], "--map names 2 sites"),
])
def test_bad_options_are_one_line_before_the_port_is_touched(tmp_path, args, text):
    out = tmp_path / "o.m7"
    rc, _, err = live("--port", "/dev/ttyUSB97", "-o", str(out), *args)
    one_line_error(rc, err, 2 if "sensor among" not in text else 4, text)
    assert not out.exists()


def test_the_stream_and_the_log_cannot_both_take_stdout(tmp_path):
    p = subprocess.run(CLI + ["live", "--port", "/dev/ttyUSB97", "-o", "-", "--bvh", "-"], capture_output=True,
                       stdin=subprocess.DEVNULL)
    one_line_error(p.returncode, p.stderr.decode(), 2, "--bvh - and -o - both want stdout")


def test_a_bad_character_is_one_line(tmp_path):
    rc, _, err = live("--port", "/dev/ttyUSB97", "-o", str(tmp_path / "o.m7"), "--bvh", "-",
                      "--character", str(tmp_path / "none.bvh"))
    assert rc == 4 and "Traceback" not in err and err.strip().splitlines()[-1].startswith("mocap7: error: ")


def test_no_such_port_is_records_error(tmp_path):
    out = tmp_path / "o.m7"
    rc, _, err = live("--port", "/dev/ttyUSB97", "-o", str(out), "--bvh", "-")
    one_line_error(rc, err, 3, "/dev/ttyUSB97: no such port")
    assert not out.exists()


@pytest.mark.slow
def test_a_tcp_client_leaves_and_the_others_and_the_take_go_on(emu, tmp_path):
    src = walk_bytes()
    e = emu(src, rate_hz=30, loop=True)
    out = tmp_path / "c.m7"
    p = live("--port", e.path, "-o", str(out), "--bvh", "tcp://127.0.0.1:0", "--duration", "5", wait=False)
    line = p.stderr.readline().decode()
    while "BVH stream on" not in line:
        assert line, "no stream address said"
        line = p.stderr.readline().decode()
    host, port = re.search(r"tcp://([\d.]+):(\d+)", line).groups()
    a, b = (socket.create_connection((host, int(port)), timeout=10) for _ in range(2))
    got = {a: b"", b: b""}
    deadline = time.monotonic() + 15
    while got[a].count(b"\n") < 200 and time.monotonic() < deadline:     # the hierarchy, then the frames
        got[a] += a.recv(65536)
    a.close()                                                           # one client leaves
    while True:
        chunk = b.recv(65536)
        if not chunk:
            break
        got[b] += chunk
    _, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    s = m7log.read_streams(str(out))
    assert s.meta["log_stats"]["clean_close"]
    lines = motion_lines(got[b])
    assert len(lines) > 60 and all(len(ln.split()) == channels(got[b]) for ln in lines[:-1])
