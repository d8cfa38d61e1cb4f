"""`mocap7 simulate CLIP.bvh -o TAKE.m7`: a synthetic 7-sensor capture plus its ground truth."""
from __future__ import annotations

import os
import sys

import click

from .common import STATE, domain_errors, say

#: Clips at least this long get a progress bar (when stderr is a terminal).
PROGRESS_MIN_FRAMES = 20000


def sidecar_path(take: str) -> str | None:
    """TAKE.m7 -> TAKE.json (None for stdout)."""
    if take == "-":
        return None
    root, ext = os.path.splitext(take)
    return (root if ext else take) + ".json"


def _span(v: str | None, site: str) -> tuple:
    """--frozen's START[-END] seconds."""
    if not v:
        return (0.0, None)
    a, _, b = v.partition("-")
    try:
        return (float(a), float(b) if b else None)
    except ValueError:
        raise click.BadParameter(f"{site}={v}: expected START or START-END in seconds", param_hint="--frozen") from None


@click.command("simulate")
@click.argument("clip", metavar="CLIP.bvh")
@click.option("-o", "--output", "take", required=True, metavar="TAKE.m7", help="The log to write ('-' = stdout).")
@click.option("--truth", metavar="TRUTH.bvh",
              help="Also write the ground-truth BVH (frame i = sample i, hold and blend included) "
                   "and TAKE.json (transmitter, mounts, injected faults).")
@click.option("--raw", metavar="RAW.fob", help="Also write the raw RS-232 byte stream.")
@click.option("--poses", metavar="POSES.npz",
              help="Also write the noisy world sensor poses (cm, quaternion xyzw), for debugging a decoder.")
@click.option("--noise", type=click.Choice(["clean", "realistic", "harsh"]), default="realistic",
              show_default=True, help="Sensor noise and fault level (docs/simulate.md).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of everything random.")
@click.option("--rate", "rate_hz", type=float, default=None, metavar="HZ",
              help="Sample rate (default: the clip's frame rate); the clip is interpolated.")
@click.option("--calibration-s", type=float, default=2.0, show_default=True, help="T-pose hold, seconds.")
@click.option("--blend-s", type=float, default=1.0, show_default=True, help="Blend from the T-pose into the clip, seconds.")
@click.option("--pose", type=click.Choice(["T", "N"]), default="T", show_default=True,
              help="The calibration pose: T (arms out, palms down) or N (arms at the sides, palms in).")
@click.option("--strap", "straps", multiple=True, metavar="SITE=PLACE",
              help="Where a sensor is strapped (repeatable): hip=back|side|front, chest=sternum|back, "
                   "head=top|forehead, hand=back|wrist, foot=instep|ankle|heel (hand/foot: both sides; "
                   "left_hand=... for one).")
@click.option("--plug", default=None, metavar="SITE,...",
              help="The site each of birds 1..7 is strapped to, when they are plugged in another order "
                   "than the log says (e.g. hip,chest,head,right_hand,left_hand,left_foot,right_foot).")
@click.option("--loose", "loose", multiple=True, metavar="SITE[=DEG]",
              help="A loose strap: its mount turns by DEG per minute after the hold (default 10; repeatable).")
@click.option("--frozen", "frozen", multiple=True, metavar="SITE[=START[-END]]",
              help="A bird that stops measuring and repeats its last record from START s (default 0) "
                   "to END s (default: the end) (repeatable).")
@click.option("--hold-distance", "hold_distance", type=float, default=None, metavar="M",
              help="Put the transmitter so the calibration hold is M metres from it (its farthest sensor).")
@click.option("--arms-down", "arms_down", type=float, default=0.0, show_default=True, metavar="DEG",
              help="A T-pose held with the arms DEG below horizontal (people droop them).")
@click.option("--no-marker", is_flag=True, help="No calibration marker in the log (nobody pressed Enter).")
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
@domain_errors
def simulate_cmd(clip: str, take: str, truth: str | None, raw: str | None, poses: str | None, noise: str,
                 seed: int, rate_hz: float | None, calibration_s: float, blend_s: float, pose: str, straps,
                 plug: str | None, loose, frozen, hold_distance: float | None, arms_down: float, no_marker: bool,
                 force: bool) -> None:
    """Simulate a Flock of Birds take of a BVH clip: a T-pose hold, a blend,
    then the clip, seen by 7 sensors (hip, chest, head, hands, feet) with the
    real unit's frame, 14-bit words, hemisphere flips, range-dependent noise,
    distortion, spikes, a dropout and bit errors.

    \b
    mocap7 simulate clip.bvh -o take.m7 --truth truth.bvh
    mocap7 simulate clip.bvh -o take.m7 --noise harsh --seed 3 --raw take.fob
    mocap7 simulate clip.bvh -o take.m7 --pose N --strap hand=wrist --plug hip,chest,head,right_hand,left_hand,left_foot,right_foot
    """
    from mocap7.fileio import check_output_path
    from mocap7.formats import bvh
    from mocap7.truth.simulate import Setup, simulate, write_outputs

    setup = Setup(pose=pose, straps=_pairs(straps, "--strap"), hold_distance_m=hold_distance, marker=not no_marker,
                  arms_down_deg=arms_down,
                  loose={k: float(v) if v else 10.0 for k, v in _pairs(loose, "--loose", optional=True).items()})
    setup.frozen = {k: _span(v, k) for k, v in _pairs(frozen, "--frozen", optional=True).items()}
    if plug:
        setup.plug = tuple(x.strip() for x in plug.split(","))
    setup.check()

    side = sidecar_path(take) if truth else None
    for p in (take, truth, raw, side, poses):
        if p is not None:
            check_output_path(p, force=force)
    motion = bvh.load(clip)
    kw = dict(noise=noise, seed=seed, rate_hz=rate_hz, calibration_s=calibration_s, blend_s=blend_s,
              source=os.path.basename(clip), setup=setup)
    show = (not STATE.quiet and sys.stderr.isatty()
            and motion.frames * (rate_hz or motion.fps) / motion.fps >= PROGRESS_MIN_FRAMES)
    if show:
        with click.progressbar(length=6, label="simulating", file=sys.stderr) as bar:
            last = [0]

            def progress(stage, done, total):
                bar.update(done - last[0])
                last[0] = done
            res = simulate(motion, progress=progress, **kw)
            write_outputs(res, take, truth, raw, side, force=force, poses_path=poses)
    else:
        res = simulate(motion, **kw)
        write_outputs(res, take, truth, raw, side, force=force, poses_path=poses)
    n = res.frames
    say(f"simulated {n} frames ({n / res.rate_hz:.1f} s at {res.rate_hz:.4g} Hz), noise {noise}, "
        f"seed {seed} -> {take}")
    if res.cropped_at_range:
        say(f"the take ends at frame {n} of {res.source_frames}: the actor left the transmitter's "
            f"range ({res.max_range_m * 100:.0f} cm reached)")
    say(f"faults: {res.hemisphere_flips} hemisphere-flipped records, {len(res.glitches)} spikes, "
        f"{len(res.dropouts)} dropouts, {len(res.corrupted_bytes)} corrupted bytes")
    if side:
        say(f"wrote {truth} and {side}")


def _pairs(items, opt: str, optional: bool = False) -> dict:
    """["a=b", ...] -> {"a": "b"}; with optional, "a" alone -> {"a": ""}."""
    out = {}
    for it in items:
        k, eq, v = it.partition("=")
        if not k.strip() or (not eq and not optional) or (eq and not v.strip()):
            raise click.BadParameter(f"{it!r}: expected NAME=VALUE", param_hint=opt)
        out[k.strip()] = v.strip()
    return out


COMMANDS = [simulate_cmd]
