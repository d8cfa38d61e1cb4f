"""The live solve frame by frame (mocap7/solve/online.py, mocap7/jobs/live.py
replay and SolverLoop), against the truth of the shipped fixtures (real motion
capture, simulated onto a flock) and with sinks in this process."""
from __future__ import annotations

import time

import numpy as np
import pytest

from mocap7.character.model import character_from_skeleton
from mocap7.device.emulator import split_frames
from mocap7.formats import bvh
from mocap7.jobs import live as L
from mocap7.solve.online import OnlineSolver, mix_calibrations
from mocap7.solve.pipeline import solve_streams
from mocap7.take import m7log
from mocap7.truth.evaluate import evaluate

from conftest import FIXTURES


def fixture(name):
    h, raw = m7log.read_raw(str(FIXTURES / f"{name}.m7"))
    truth = bvh.load(str(FIXTURES / f"{name}.truth.bvh"))
    return raw, truth, character_from_skeleton(truth.skeleton, motion=truth)


@pytest.fixture(scope="module")
def walk():
    return fixture("walk_normal")


@pytest.mark.parametrize("name, bound", [("walk_normal", 3.0), ("punch_normal", 1.5)])
def test_the_live_solve_follows_the_truth(name, bound):
    raw, truth, ch = fixture(name)
    m, solver = L.replay(raw, ch, 30.0)
    assert m is not None and m.frames == truth.frames
    e = evaluate(m, truth)
    off = evaluate(solve_streams(m7log.read_streams(str(FIXTURES / f"{name}.m7")), ch).motion, truth)
    # the live solve sees no future: its calibration settles as the take goes on (walk: up from the
    # feet's stances, which the batch reads over the whole take); measured 2.39 / 1.09 cm
    assert e["mpjpe_cm"] < bound and e["mpjpe_cm"] < 2.0 * off["mpjpe_cm"]
    assert e["lag_frames"] == 0
    assert e["jitter_ratio"] < 1.5
    st = solver.status()
    assert st["calibrated"] and st["calibrations"] == 1 and st["refinements"] >= 3
    assert st["lag_frames"] == 1


def test_it_waits_for_the_calibration_pose_and_says_so(walk):
    raw, truth, ch = walk
    frames = split_frames(raw)
    hold_end = 60                                  # the fixture holds its T-pose for the first 2 s
    dec = L.FrameDecoder(7, 144.0)
    solver = OnlineSolver(ch, m7log.read_header(str(FIXTURES / "walk_normal.m7"))["device"]["sites"], 30.0,
                          144 * 0.0254)
    # without the hold (the frames after it only): never calibrated, the status says what it waits for
    for i, fr in enumerate(frames[hold_end + 30:]):
        p, q, v = dec.feed(fr)
        assert solver.push(np.full(len(p), i / 30.0), p, q, v) is None
    st = solver.status()
    assert not st["calibrated"] and st["waiting_for"] == "stand still in a T-pose"


def test_enter_recalibrates_on_a_new_hold(walk):
    raw, truth, ch = walk
    frames = split_frames(raw)
    sites = m7log.read_header(str(FIXTURES / "walk_normal.m7"))["device"]["sites"]
    dec = L.FrameDecoder(7, 144.0)
    solver = OnlineSolver(ch, sites, 30.0, 144 * 0.0254)
    n = 0
    for take in range(2):                          # the take twice: the actor stands in the T-pose again
        for k, fr in enumerate(frames):
            if take == 1 and k == 5:
                solver.mark()                      # Enter, in the second hold
                assert solver.waiting_for() == "stand still in a T-pose"
            p, q, v = dec.feed(fr)
            solver.push(np.full(len(p), n / 30.0), p, q, v)
            n += len(p)
    st = solver.status()
    assert st["calibrations"] == 2 and st["waiting_for"] == ""
    msgs = solver.take_messages()
    assert sum(m.startswith("calibrated on the T-pose") for m in msgs) == 2


def test_a_new_calibration_is_blended_in(walk):
    raw, truth, ch = walk
    _, cal = None, solve_streams(m7log.read_streams(str(FIXTURES / "walk_normal.m7")), ch).calibration
    from dataclasses import replace

    from mocap7 import quat as Q
    other = replace(cal, R_wt=Q.mul(Q.from_axis_angle(np.array([1.0, 0, 0]), 0.1), cal.R_wt),
                    t_wt=cal.t_wt + 0.1)
    half = mix_calibrations(cal, other, 0.5)
    assert np.degrees(Q.angle_between(half.R_wt, cal.R_wt)) == pytest.approx(np.degrees(0.05), abs=1e-6)
    assert np.allclose(half.t_wt, cal.t_wt + 0.05)
    assert mix_calibrations(cal, other, 1.0) is other


def test_the_frames_come_out_however_they_are_grouped(walk):
    raw, truth, ch = walk
    a, _ = L.replay(raw, ch, 30.0, frames_per_push=1)
    b, _ = L.replay(raw, ch, 30.0, frames_per_push=4)
    assert a.frames == b.frames
    ea, eb = evaluate(a, truth), evaluate(b, truth)
    # (the calibrations land at other frames: the same solve, not the same numbers; 2.39 and 2.08 cm)
    assert ea["mpjpe_cm"] < 3.0 and eb["mpjpe_cm"] < 3.0


class ListSink:
    """A sink that keeps what it is given (the sink protocol of mocap7.export.sink)."""

    def __init__(self):
        self.events = []

    def open(self, frame_time):
        self.events.append(("open", frame_time))

    def send(self, rotations, translations, t):
        assert rotations.shape[1] == 4 and translations.shape[1] == 3
        self.events.append(("send", round(t, 6)))

    def gap(self, on):
        self.events.append(("gap", on))

    def poll(self):
        pass

    def close(self):
        self.events.append(("close",))

    def sends(self):
        return [e[1] for e in self.events if e[0] == "send"]


class BrokenSink(ListSink):
    def send(self, rotations, translations, t):
        raise RuntimeError("receiver gone")


def loop_for(walk, sinks, said=None):
    """A solver loop in this process on the walk fixture's character, its frames, a sink that keeps all."""
    raw, truth, ch = walk
    sites = m7log.read_header(str(FIXTURES / "walk_normal.m7"))["device"]["sites"]
    out = (lambda k, v: said.append((k, v))) if said is not None else (lambda k, v: None)
    sink = ListSink()
    loop = L.SolverLoop(ch, sites, 7, 144.0, 30.0, None, "T-pose", [*sinks, sink], out, calibrate_apart=False)
    return loop, split_frames(raw), sink


def feed(loop, frames, t=None):
    """Each frame as its own message, stamped t (default: now)."""
    for fr in frames:
        loop.handle([("data", time.monotonic() if t is None else t, fr)])


def test_the_solver_loop_streams_every_frame_and_says_where_the_gaps_are(walk):
    said = []
    loop, frames, sink = loop_for(walk, [BrokenSink()], said)
    feed(loop, frames[:150])
    loop.handle([("marker", time.monotonic(), ("gap", "port vanished"))])
    feed(loop, frames[150:])
    st = loop.finish()
    ev = sink.events
    assert ev[0] == ("open", pytest.approx(1 / 30.0)) and ev[-1] == ("close",)
    assert ("gap", True) in ev and ("gap", False) in ev
    g = ev.index(("gap", True))
    assert ev.index(("gap", False)) > g
    t = sink.sends()
    assert t == sorted(t) and len(t) == st["frames_solved"] > 150
    assert t[0] == pytest.approx(st["first_solved_frame"] / 30.0)
    assert st["frames_dropped"] == 0
    assert any("a stream failed (RuntimeError: receiver gone)" in v for k, v in said if k == "say")


def test_the_solver_loop_drops_what_is_too_old_and_the_time_jumps(walk):
    loop, frames, sink = loop_for(walk, [])
    feed(loop, frames[:100])
    # 30 frames that waited 2 s in the queue (the solver stalled): all but the newest dropped
    loop.handle([("data", time.monotonic() - 2.0, fr) for fr in frames[100:130]])
    feed(loop, frames[130:])
    st = loop.finish()
    assert st["frames_dropped"] == 29
    t = np.array(sink.sends())
    assert np.diff(t).max() == pytest.approx(30 / 30.0, abs=0.05)     # the stream says it skipped
    assert st["frames_solved"] + st["frames_dropped"] + st["first_solved_frame"] <= st["frames_decoded"]


def test_a_silence_is_a_gap_for_the_streams(walk):
    loop, frames, sink = loop_for(walk, [])
    t0 = time.monotonic()
    feed(loop, frames[:120], t0)
    loop.idle(now=t0 + 0.2)
    assert ("gap", True) not in sink.events
    loop.idle(now=t0 + L.SILENT_S + 0.1)
    assert sink.events[-1] == ("gap", True)
    feed(loop, frames[120:122], t0 + 1.0)
    assert ("gap", False) in sink.events


def test_onto_another_character_the_pose_carries_over_and_the_feet_stay_on_the_floor(walk):
    from mocap7.character.model import default_character
    from mocap7.skeleton import fk
    from mocap7.truth.evaluate import evaluate_retarget
    raw, truth, _ = walk
    ch = default_character()
    m, solver = L.replay(raw, ch, 30.0)
    assert solver.actor is not solver.character              # the IK on the actor model, then the retarget
    assert m.skeleton is ch.skeleton and np.isfinite(m.rotations).all()
    _, p = fk(m.skeleton, m.rotations, m.translations)
    feet = [ch.roles[r] for r in ("left_toes", "right_toes", "left_foot", "right_foot") if r in ch.roles]
    assert p[60:, feet, 1].min() * m.skeleton.units_m > -0.01     # never through the floor (1 cm)
    e = evaluate_retarget(m, truth)
    off = evaluate_retarget(solve_streams(m7log.read_streams(str(FIXTURES / "walk_normal.m7")), ch).motion, truth)
    assert e["mpsae_deg"] < off["mpsae_deg"] + 3.0                 # measured 6.4 against 4.3 deg


def test_birds_plugged_otherwise_are_said_on_calibration(walk):
    """The setups' site check in the live solve: a hand bird and a foot bird swapped at the plugs
    (the hold reads a foot where the log says a hand) is said once calibrated, and in the status;
    a take plugged right says nothing of it."""
    from mocap7.truth.simulate import Setup, simulate
    raw, truth, ch = walk
    clip = type(truth)(truth.skeleton, truth.rotations[90:], truth.translations[90:], truth.frame_time)
    plug = ("hip", "chest", "head", "left_foot", "right_hand", "left_hand", "right_foot")
    sim = simulate(clip, noise="realistic", seed=3, setup=Setup(plug=plug))
    _, solver = L.replay(sim.data, ch, sim.rate_hz)
    said = " ".join(solver.take_messages())
    assert solver.status()["sites"] == "not as the log says"
    # bird 4 is on the left foot: the hold tells a foot from a hand, not left from right
    assert "look plugged otherwise than the log says (bird 4 is on the right foot" in said, said
    assert "left and right the other way round" in said and not solver.status()["calibrated"]
    _, right = L.replay(raw, ch, 30.0)
    assert right.status()["sites"] == "as the log says"
    assert "plugged otherwise" not in " ".join(right.take_messages())


def test_the_live_solve_and_its_calibration_worker_need_no_scipy():
    """scipy is a test-only dependency: with it missing (an import of it fails), the calibration
    worker still starts (else the calibrations would run in the solver's own process, holding the
    frames up) and the live solve of a fixture calibrates and solves."""
    import subprocess
    import sys
    code = ("import sys\n"
            "class NoScipy:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name.split('.')[0] == 'scipy':\n"
            "            raise ImportError('no scipy here')\n"
            "sys.meta_path.insert(0, NoScipy())\n"
            "from mocap7.jobs import live as L\n"
            "from mocap7.take import m7log\n"
            "from mocap7.formats import bvh\n"
            "from mocap7.character.model import character_from_skeleton\n"
            "pool = L._calibration_pool()\n"
            "assert pool is not None, 'no calibration worker'\n"
            "pool.shutdown()\n"
            "h, raw = m7log.read_raw(sys.argv[1])\n"
            "t = bvh.load(sys.argv[2])\n"
            "m, solver = L.replay(raw, character_from_skeleton(t.skeleton, motion=t), 30.0)\n"
            "print('calibrated' if m is not None and solver.status()['calibrated'] else 'not calibrated')\n")
    out = subprocess.run([sys.executable, "-c", code, str(FIXTURES / "walk_normal.m7"),
                          str(FIXTURES / "walk_normal.truth.bvh")], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "calibrated", out.stderr[-800:]
