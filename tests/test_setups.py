"""Real setups (issue 13): birds plugged in another order, other strap sites, an N-pose, short or
far holds, frozen and loose sensors -- found from the take, said in one line, never solved
silently into a wrong animation. Simulated from the shipped fixture's walk (no ../shared)."""
import json
import os
import subprocess

import numpy as np
import pytest
from conftest import FIXTURES, ROOT

from mocap7 import quat as Q
from mocap7.character.model import character_from_skeleton
from mocap7.errors import CalibrationError, DataError, EXIT_DATA, EXIT_GATE, UsageError
from mocap7.formats import bvh
from mocap7.jobs.setup_check import check_take, setup_check
from mocap7.skeleton import Motion
from mocap7.solve import clean as CL
from mocap7.solve import mounts as MT
from mocap7.solve import setup as SU
from mocap7.solve.options import SolveOptions
from mocap7.solve.pipeline import solve_streams
from mocap7.take import m7log
from mocap7.truth.evaluate import evaluate
from mocap7.truth.simulate import SITES, Setup, simulate

MOCAP7 = os.path.join(ROOT, ".venv", "bin", "mocap7")
SWAP_HANDS = ("hip", "chest", "head", "right_hand", "left_hand", "left_foot", "right_foot")
SHUFFLED = ("left_foot", "head", "right_hand", "hip", "right_foot", "left_hand", "chest")


@pytest.fixture(scope="module")
def clip():
    m = bvh.load(str(FIXTURES / "walk_normal.truth.bvh"))
    # the clip part of the fixture truth (after its own hold and blend) is a real walk
    return Motion(m.skeleton, m.rotations[90:], m.translations[90:], m.frame_time)


@pytest.fixture(scope="module")
def char(clip):
    return character_from_skeleton(clip.skeleton, motion=clip)


def take_of(tmp, clip, name="t", noise="realistic", seed=5, calibration_s=2.0, **setup):
    sim = simulate(clip, noise=noise, seed=seed, setup=Setup(**setup), calibration_s=calibration_s)
    p = str(tmp / f"{name}.m7")
    m7log.write_synthetic(p, sim.header, sim.data, sim.rate_hz, sim.markers)
    return p, sim


def solve(path, char, **opts):
    return solve_streams(m7log.read_streams(path), char, SolveOptions(**opts))


def mpjpe(res, sim, hold=2.0):
    return evaluate(res.motion, sim.truth, from_s=hold + 1.0)["mpjpe_cm"]


# ------------------------------------------------------------------ which bird is where

@pytest.fixture(scope="module")
def plugged_right(clip, char, tmp_path_factory):
    p, sim = take_of(tmp_path_factory.mktemp("right"), clip, "right")
    return mpjpe(solve(p, char), sim)


@pytest.mark.parametrize("plug", [SWAP_HANDS, SHUFFLED], ids=["hands-swapped", "shuffled"])
def test_birds_in_another_order_solve_as_plugged_right(plug, clip, char, plugged_right, tmp_path):
    # the bug: a take whose hand birds were swapped solved without a word into 20-28 cm
    p, sim = take_of(tmp_path, clip, plug=plug)
    res = solve(p, char)
    assert tuple(res.report["sites"]["sites"]) == plug
    assert res.report["sites"]["changed"]
    assert any("not as the log says" in n for n in res.report["notices"])
    assert abs(mpjpe(res, sim) - plugged_right) <= 0.2


def test_the_logs_sites_stand_when_plugged_right(clip, char, tmp_path):
    p, _ = take_of(tmp_path, clip)
    res = solve(p, char)
    assert tuple(res.report["sites"]["sites"]) == tuple(SITES)
    assert not res.report["sites"]["changed"] and not res.report["notices"]


def test_sites_forced(clip, char, tmp_path):
    p, sim = take_of(tmp_path, clip, plug=SWAP_HANDS)
    res = solve(p, char, sites=",".join(SWAP_HANDS))
    assert res.report["sites"]["how"] == "given"
    assert tuple(res.report["sites"]["sites"]) == SWAP_HANDS
    with pytest.raises(CalibrationError, match="two birds on the left hand"):
        solve(p, char, sites="hip,chest,head,left_hand,left_hand,left_foot,right_foot")
    with pytest.raises(CalibrationError, match="7 birds, 6 sites"):
        solve(p, char, sites="hip,chest,head,left_hand,right_hand,left_foot")
    with pytest.raises(CalibrationError, match="unknown site 'elbow'"):
        solve(p, char, sites="hip,chest,head,elbow,right_hand,left_foot,right_foot")


def test_undecidable_left_right_is_an_error_naming_both_orders(clip, char, tmp_path):
    # a second of standing after the hold shows nothing that tells left from right
    still = Motion(clip.skeleton, np.repeat(clip.rotations[:1], 30, axis=0),
                   np.repeat(clip.translations[:1], 30, axis=0), clip.frame_time)
    p, _ = take_of(tmp_path, still, plug=SWAP_HANDS)
    with pytest.raises(CalibrationError) as e:
        solve(p, char)
    msg = str(e.value)
    assert "cannot tell the actor's left from right" in msg
    assert msg.count("--sites ") == 2 and "\n" not in msg


def test_two_birds_on_one_site_in_the_log_is_an_error(clip, char, tmp_path):
    p, sim = take_of(tmp_path, clip)
    s = m7log.read_streams(p)
    from dataclasses import replace
    s2 = replace(s, sites=("hip", "chest", "head", "left_hand", "left_hand", "left_foot", "right_foot"))
    with pytest.raises(CalibrationError, match="two birds on the left hand"):
        solve_streams(s2, char, SolveOptions(find_sites=False))


# ------------------------------------------------------------------ poses and holds

def test_n_pose_found_and_solved(clip, char, plugged_right, tmp_path):
    # the bug: an N-pose was not found (exit 4), and given by hand it was taken for a T-pose (11 cm)
    p, sim = take_of(tmp_path, clip, pose="N")
    res = solve(p, char)
    assert res.report["calibration"]["pose"] == "N"
    assert mpjpe(res, sim) < plugged_right + 0.5
    res2 = solve(p, char, calibration="0-2")           # given by hand: still read as an N-pose
    assert res2.report["calibration"]["pose"] == "N"
    with pytest.raises(CalibrationError, match="is an N-pose, not the T-pose asked for"):
        solve(p, char, calibration_pose="T")


def test_n_pose_without_a_marker(clip, char, tmp_path):
    p, _ = take_of(tmp_path, clip, pose="N", marker=False)
    res = solve(p, char)
    assert res.report["calibration"]["pose"] == "N"
    assert res.report["calibration"]["window_source"] == "auto"


def _standing(arm_down_deg: float, frames: int = 60, seed: int = 0):
    """Seven still sensors of a standing body, the arms `arm_down_deg` below horizontal, in the
    transmitter's frame (metres: x forward, y right, z down; the body 1.3 m in front of it,
    facing it, the transmitter 0.9 m above the floor)."""
    rng = np.random.default_rng(seed)
    a = np.radians(arm_down_deg)
    arm = 0.62
    body = {"hip": (0, 1.0, -0.1), "chest": (0, 1.3, 0.1), "head": (0, 1.72, 0),     # x left, y up, z fwd
            "left_hand": (0.18 + arm * np.cos(a), 1.45 - arm * np.sin(a), 0.0),
            "right_hand": (-0.18 - arm * np.cos(a), 1.45 - arm * np.sin(a), 0.0),
            "left_foot": (0.1, 0.08, 0.05), "right_foot": (-0.1, 0.08, 0.05)}
    P = np.array([(1.3 - z, x, 0.9 - y) for x, y, z in (body[s] for s in SITES)])   # facing the transmitter
    return P[None] + rng.normal(0, 0.0005, (frames, len(SITES), 3))


@pytest.mark.parametrize("deg,pose", [(0, "T"), (78, "N"), (40, None), (-30, None)])
def test_a_standing_pose_that_is_neither_is_not_taken(deg, pose):
    holds = SU.find_holds(_standing(deg), 30.0, "auto", sites=list(SITES))
    got = {h.pose for h in holds}
    assert got == ({pose} if pose else set())


def test_short_hold_found(clip, char, tmp_path):
    p, _ = take_of(tmp_path, clip, calibration_s=1.5, marker=False)
    res = solve(p, char)
    a, b = res.report["calibration"]["window_s"]
    assert res.report["calibration"]["window_source"] == "auto" and b <= 1.6 and b - a >= 1.0


def test_far_hold_in_a_harsh_field_found(clip, char, tmp_path):
    # the bug: 3 of 10 harsh holds 2.8-3.1 m from the transmitter were not found
    for seed in (1, 2, 3):
        p, sim = take_of(tmp_path, clip, name=f"far{seed}", noise="harsh", seed=seed, hold_distance_m=3.3)
        res = solve(p, char)
        a, b = res.report["calibration"]["window_s"]
        assert b <= 2.2 and b - a >= 1.0, seed


# ------------------------------------------------------------------ strap sites

@pytest.mark.parametrize("straps,kind,place", [
    ({"head": "forehead"}, "head", "forehead"),
], ids=["forehead"])
def test_strap_place_found(straps, kind, place, clip, char, tmp_path):
    p, _ = take_of(tmp_path, clip, straps=straps)
    res = solve(p, char)
    assert res.report["calibration"]["mounts"][kind]["place"] == place
    off = res.report["calibration"]["mounts"][kind]["offset_body_m"]
    assert len(off) == 3


def test_hands_do_not_ride_along_with_a_head_strap_found(tmp_path, monkeypatch):
    """A head strapped on the forehead is found; the hands, on the backs as
    documented, must not switch to the wrist with it: the arm's ratio takes
    up a hand strap's distance along the arm, so with the head's switch they
    rode along by a hair of chi-square, and onto the default the arms read
    17 % long (a simulated byebye: MPSAE 4.87 -> 9.41 deg). On the whole
    fixture walk, seed 3, both ways: a wrist read without the tie rule."""
    from mocap7.character.model import default_character
    from mocap7.solve import calibrate as C
    truth = bvh.load(str(FIXTURES / "walk_normal.truth.bvh"))
    p, _ = take_of(tmp_path, truth, seed=3, straps={"head": "forehead"})
    doc, _ = take_of(tmp_path, truth, name="doc", seed=3)
    ch = default_character()

    def places_ratio(path):
        res = solve(path, ch, workers=1)
        m = res.report["calibration"]["mounts"]
        return {s: v["place"] for s, v in m.items()}, res.report["calibration"]["ratios"]["arm"]

    got, arm = places_ratio(p)
    assert got["head"] == "forehead" and got["left_hand"] == got["right_hand"] == "back"
    assert arm == pytest.approx(places_ratio(doc)[1], rel=0.03)
    monkeypatch.setattr(C, "HAND_TIE_CHI2", 0.0)
    rode, arm_rode = places_ratio(p)
    assert rode["left_hand"] == "wrist" and arm_rode > 1.1 * arm


def test_wrist_straps_solve_within_the_setups_bound(clip, char, tmp_path):
    """A known limit (docs/calibration.md): the hold cannot tell a wrist strap from an arm 12 %
    shorter with the strap on the back of the hand (the body's ratios are free), so the place
    may read as the documented one; the take must still solve within the setups' bound."""
    p, sim = take_of(tmp_path, clip, straps={"hand": "wrist"})
    res = solve(p, char)
    assert res.report["calibration"]["mounts"]["left_hand"]["place"] in ("back", "wrist")
    e = evaluate(res.motion, sim.truth, from_s=3.0)
    assert e["mpjpe_cm"] < 3.0 and e["elbow_cm"] < 5.0, e           # measured 1.80 and 2.54 cm


def test_documented_places_are_kept(clip, char, tmp_path):
    p, _ = take_of(tmp_path, clip)
    res = solve(p, char)
    places = {s: m["place"] for s, m in res.report["calibration"]["mounts"].items()}
    assert places == {"hip": "back", "chest": "sternum", "head": "top", "left_hand": "back",
                      "right_hand": "back", "left_foot": "instep", "right_foot": "instep"}


# ------------------------------------------------------------------ loose, frozen

def _stance_feet(F, rate, drift_deg):
    t = np.arange(F) / rate
    ang = np.radians(drift_deg) * t / t[-1]
    q = Q.from_axis_angle(np.broadcast_to([1.0, 0.0, 0.0], (F, 3)), ang)
    stance = (np.arange(F) // int(rate)) % 2 == 0               # planted every other second
    return {"right_foot": q}, {"right_foot": stance}


@pytest.mark.parametrize("drift,loose", [(0.0, False), (8.0, False), (25.0, True)])
def test_loose_foot_strap(drift, loose):
    D, st = _stance_feet(int(90 * 30), 30.0, drift)
    out = MT.loose_straps(D, st, 0, 30.0)
    assert out["right_foot"]["loose"] is loose
    assert abs(out["right_foot"]["drift_deg"] - drift) < 2.0


def test_loose_strap_not_judged_on_a_short_take():
    D, st = _stance_feet(int(30 * 30), 30.0, 25.0)
    assert MT.loose_straps(D, st, 0, 30.0) == {}


def test_frozen_bird_dropped_and_said(clip, char, tmp_path):
    p, _ = take_of(tmp_path, clip, frozen={"left_hand": (3.5, 6.0)})
    res = solve(p, char)
    fz = res.report["clean"]["frozen"]["left_hand"]
    assert abs(fz["records"] - 75) <= 2 and abs(fz["first_frame"] - 105) <= 1
    assert any("left hand sensor froze" in w for w in res.report["warnings"])


def test_frozen_required_bird_is_an_error(clip, char, tmp_path):
    p, _ = take_of(tmp_path, clip, frozen={"right_foot": (0.0, None)})
    with pytest.raises(DataError, match="right foot sensor is frozen"):
        solve(p, char)


def test_noiseless_take_has_no_frozen_birds(clip, tmp_path):
    p, _ = take_of(tmp_path, clip, noise="clean")
    s = m7log.read_streams(p)
    assert not CL.frozen_records(s.pos, s.quat, s.valid, s.rate_hz).any()


# ------------------------------------------------------------------ info --setup

def test_setup_check_reports_the_setup(clip, char, tmp_path):
    p, _ = take_of(tmp_path, clip, plug=SWAP_HANDS, straps={"head": "forehead"})
    d = check_take(p, char)
    assert d["sites"]["changed"] and tuple(d["sites"]["found"]) == SWAP_HANDS
    assert d["sensors"]["head"]["place"] == "forehead" and d["sensors"]["right_hand"]["bird"] == 4
    assert d["calibration"]["pose"] == "T" and d["range"]["hold_m"] < 2.5
    assert any("re-plug" in n for n in d["notes"]) and any("forehead" in n for n in d["notes"])


def test_setup_check_says_what_to_fix(clip, tmp_path):
    p, _ = take_of(tmp_path, clip, frozen={"right_foot": (0.0, None)})
    d = setup_check(m7log.read_streams(p))
    assert not d["ok"] and any("right foot sensor is frozen" in x for x in d["problems"])


TRUTH = str(FIXTURES / "walk_normal.truth.bvh")     # the walk's own skeleton as the character


def test_info_setup_cli(clip, tmp_path):
    p, _ = take_of(tmp_path, clip, plug=SWAP_HANDS)
    r = subprocess.run([MOCAP7, "info", p, "--setup", "--character", TRUTH], capture_output=True, text=True)
    assert r.returncode in (0, EXIT_GATE), r.stderr
    assert "NOT as the log says" in r.stdout and "Traceback" not in r.stderr
    r = subprocess.run([MOCAP7, "info", p, "--setup", "--json", "--character", TRUTH], capture_output=True, text=True)
    d = json.loads(r.stdout)
    assert {"sites", "calibration", "range", "sensors", "problems", "notes", "ok"} <= set(d)
    bad, _ = take_of(tmp_path, clip, name="bad", frozen={"right_foot": (0.0, None)})
    r = subprocess.run([MOCAP7, "info", bad, "--setup"], capture_output=True, text=True)
    assert r.returncode == EXIT_GATE and "FIX: the right foot sensor is frozen" in r.stdout
    r = subprocess.run([MOCAP7, "info", p, "--sites", "hip"], capture_output=True, text=True)
    assert r.returncode == 2 and "go with --setup" in r.stderr


def test_solve_cli_sites_and_pose(clip, tmp_path):
    p, _ = take_of(tmp_path, clip, plug=SWAP_HANDS)
    out = str(tmp_path / "o.bvh")
    r = subprocess.run([MOCAP7, "solve", p, "-o", out, "--json", "--character", TRUTH], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert tuple(s["sites"]) == SWAP_HANDS and s["calibration_pose"] == "T"
    assert "mocap7: note: bird 4 is on the right hand" in r.stderr
    r = subprocess.run([MOCAP7, "solve", p, "-o", out, "--sites", "hip,hip"], capture_output=True, text=True)
    assert r.returncode == 2 and "two birds on the hip" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([MOCAP7, "solve", p, "-o", out, "--calibration-pose", "N"], capture_output=True, text=True)
    assert r.returncode == EXIT_DATA and "is a T-pose, not the N-pose asked for" in r.stderr


# ------------------------------------------------------------------ simulate's setups

def test_simulate_setup_options(clip, tmp_path):
    truth = str(FIXTURES / "walk_normal.truth.bvh")
    out = str(tmp_path / "s.m7")
    r = subprocess.run([MOCAP7, "simulate", truth, "-o", out, "--pose", "N", "--strap", "hand=wrist",
                        "--plug", ",".join(SWAP_HANDS), "--frozen", "chest=2-3", "--no-marker"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    hdr = m7log.read_streams(out).meta["take"]
    assert hdr["setup"]["pose"] == "N" and hdr["setup"]["plug"] == list(SWAP_HANDS)
    for bad, msg in ((["--plug", "hip,chest"], "seven sites"), (["--strap", "hand=elbow"], "unknown"),
                     (["--frozen", "chest=x"], "START-END"), (["--loose", "knee=3"], "sensor site")):
        r = subprocess.run([MOCAP7, "simulate", truth, "-o", str(tmp_path / "b.m7"), *bad],
                           capture_output=True, text=True)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (bad, r.stderr)


@pytest.mark.parametrize("name", ["walk_normal", "punch_normal"])
def test_first_hold_is_the_pick_of_all_holds_reading_fewer(name, monkeypatch):
    """first_hold reads the still windows lazily but picks what pick_hold(find_holds(...)) picks:
    with and without the sites, with no marker, a marker at the hold, one past every hold; a take
    of two copies of the fixture has two holds and the first is read alone."""
    s = m7log.read_streams(str(FIXTURES / f"{name}.m7"))
    for hemisphere, sites in ((True, list(s.sites)), (False, None)):
        cs, _, _ = CL.clean(s, hemisphere=hemisphere)
        pos = np.concatenate([cs.pos, cs.pos])
        holds = SU.find_holds(pos, cs.rate_hz, "auto", sites=sites)
        assert len(holds) >= 2
        for near in (None, holds[0].window[0] + 3, holds[-1].window[1] + 5, len(pos) - 1):
            want = SU.pick_hold(holds, near, cs.rate_hz)
            got = SU.first_hold(pos, cs.rate_hz, "auto", near, sites=sites)
            assert (got.window, got.pose, got.cost) == (want.window, want.pose, want.cost)
        calls = []
        keep = SU._read_window
        monkeypatch.setattr(SU, "_read_window", lambda *a: calls.append(a[2:4]) or keep(*a))
        SU.first_hold(pos, cs.rate_hz, "auto", None, sites=sites)
        monkeypatch.undo()
        assert calls == [holds[0].window]


def test_a_t_pose_with_drooping_arms_is_calibrated_as_held(clip, char, plugged_right, tmp_path, monkeypatch):
    """People hold a T-pose's arms a little low. Read as level, arms 7 deg down put the wrists
    7 cm off their sensors' mounts and the take's elbows wrong (MPJPE 2.58 cm against 1.69 for the level
    hold's); turned to point at the hand sensors, as an N-pose's arms are, the take solves as the
    level hold does, and the report says how the arms were held."""
    from mocap7.solve import calibrate as C
    p, sim = take_of(tmp_path, clip, "droop", arms_down_deg=7.0)
    res = solve(p, char)
    notes = res.report["calibration"]["notes"]
    held = [n for n in notes if "arm held" in n]
    assert len(held) == 2 and all(" 7." in n or " 6." in n for n in held), held
    assert set(res.report["calibration"]["actor"]["arms_held_deg"]) == {"left", "right"}
    assert any("held off level" in n for n in check_take(p, char)["notes"])
    assert mpjpe(res, sim) <= plugged_right + 0.3
    monkeypatch.setattr(C, "T_TURN_MIN_DEG", 90.0)
    level = solve(p, char)
    assert mpjpe(level, sim) > mpjpe(res, sim) + 0.5
    with pytest.raises(UsageError):
        Setup(pose="N", arms_down_deg=5.0).check()


def test_a_shank_strap_the_fit_leaves_in_doubt_is_told_by_its_turn_where_the_foot_stands(clip, char, tmp_path,
                                                                                         monkeypatch):
    """An outer-ankle strap rides on the shank: where the foot stands still, a sensor there turns
    as the leg rolls over the foot (40-100 deg/s against 0-10 on the instep). A remainder of the
    knee's fit a little over the strict bound (1.75 cm) is then read as the shank, and the take
    solves nearer the truth; instep straps, whose fit leaves 3-5 cm, stay on the foot."""
    from mocap7.solve import mounts as MT
    p, sim = take_of(tmp_path, clip, "ankle", seed=6, straps={"foot": "ankle"})
    res = solve(p, char)
    m = res.report["mounts"]["left_foot"]
    assert m["bone"] == "left_lower_leg" and m["rms_cm"] > 100 * MT.LOWER_RMS_M["leg"]
    assert m["stance_spin_deg_s"] > MT.STANCE_SPIN_DEG_S
    monkeypatch.setattr(MT, "STANCE_SPIN_DEG_S", 1e9)
    fit_only = solve(p, char)
    assert fit_only.report["mounts"]["left_foot"]["bone"] == "left_foot"
    assert mpjpe(res, sim) < mpjpe(fit_only, sim) - 0.05
    monkeypatch.undo()
    for seed in (1, 2, 3):
        p, _ = take_of(tmp_path, clip, f"instep{seed}", seed=seed)
        assert all(v["bone"].endswith("_foot") for k, v in solve(p, char).report["mounts"].items() if "foot" in k)
