"""The setups onto other characters: the setups table's takes (tables/setups.py: birds plugged in
another order, other strap sites, an N-pose, no marker, a short hold, a hold far out, a loose strap)
solved onto characters of other proportions (tables/retarget.py's), each against the same take set
up as documented onto the same character. MPSAE without the feet (deg, evaluate_retarget); a take
the solve refuses shows its error.

    .venv/bin/python bench/tables/setups_onto.py [--shared ../shared] [--jobs 2] [--only NAME,...]
    make bench-setups-onto                      (writes bench/results/setups_onto.md and .json)

Not part of `make bench-accuracy` (about 5 minutes on two cores).
"""
from __future__ import annotations

import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

CHARACTERS = ("default", "stocky", "thigh_shank")


def run_take(args) -> dict:
    """One take as set up (variant "") or as documented (variant "doc") onto each character."""
    name, data_dir, variant = args
    from mocap7.errors import Mocap7Error
    from mocap7.solve.options import SolveOptions
    from mocap7.solve.pipeline import solve_streams
    from mocap7.truth.evaluate import evaluate_retarget
    from tables import retarget as RTT
    from tables import setups as S
    hold = S.TAKES[name][3]
    _, sim, streams, given = S.simulated_take(name, data_dir, variant)
    _, chars = RTT._characters(sim.truth, data_dir)
    out = {"take": name, "variant": variant}
    for c in CHARACTERS:
        try:
            res = solve_streams(streams, chars[c], SolveOptions(calibration=given or "auto", workers=1))
            out[c] = float(evaluate_retarget(res.motion, sim.truth, chars[c].roles, from_s=hold + 1.0)["mpsae_deg"])
        except Mocap7Error as e:
            out[c] = str(e)
    return out


def run(data_dir: str, jobs: int = 2, only=None) -> dict:
    from tables import setups as S
    names = [n for n in S.TAKES if only is None or n in only]
    with ProcessPoolExecutor(jobs) as ex:
        rows = list(ex.map(run_take, [(n, data_dir, v) for n in names for v in ("", "doc")]))
    by = {(r["take"], r["variant"]): r for r in rows}
    out = []
    for n in names:
        a, b = by[(n, "")], by[(n, "doc")]
        out.append({"take": n, **{c: {"as set up": a[c], "documented": b[c]} for c in CHARACTERS}})
    means = {}
    for c in CHARACTERS:
        pairs = [(r[c]["as set up"], r[c]["documented"]) for r in out
                 if all(isinstance(v, float) for v in (r[c]["as set up"], r[c]["documented"]))]
        means[c] = {"as set up": float(np.mean([p[0] for p in pairs])) if pairs else None,
                    "documented": float(np.mean([p[1] for p in pairs])) if pairs else None,
                    "refused": sum(isinstance(r[c]["as set up"], str) for r in out)}
    return {"rows": out, "means": means}


def _cell(v) -> str:
    return f"{v:.2f}" if isinstance(v, float) else "refused"


def markdown(res: dict) -> str:
    out = ["## Setups onto other characters\n",
           "Made by `bench/tables/setups_onto.py`: the setups table's takes solved onto characters of other "
           "proportions (`--retarget pose`), MPSAE without the feet (deg), as set up / the same take set up as "
           "documented (the far-harsh takes: their hold given by hand). \"refused\": the solve stopped with a "
           "one-line error (see the setups table's notes).\n",
           "| take | " + " | ".join(CHARACTERS) + " |", "|---|" + "---|" * len(CHARACTERS)]
    for r in res["rows"]:
        out.append(f"| {r['take']} | " + " | ".join(f"{_cell(r[c]['as set up'])} / {_cell(r[c]['documented'])}"
                                                    for c in CHARACTERS) + " |")
    m = res["means"]
    out.append("| **mean of the takes solved both ways** | "
               + " | ".join(f"{_cell(m[c]['as set up'])} / {_cell(m[c]['documented'])}" for c in CHARACTERS) + " |")
    out.append("| refused as set up | " + " | ".join(str(m[c]["refused"]) for c in CHARACTERS) + " |")
    return "\n".join(out) + "\n"


def main() -> int:
    import argparse
    here = os.path.dirname(os.path.abspath(__file__))
    bench = os.path.dirname(here)
    sys.path.insert(0, os.path.dirname(bench))
    sys.path.insert(0, bench)
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=os.path.join(os.path.dirname(bench), "..", "shared"))
    ap.add_argument("--only", default=None)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(bench, "results"))
    a = ap.parse_args()
    data = os.path.join(a.shared, "data")
    if not os.path.isdir(os.path.join(data, "bandai-namco-1")):
        print(f"needs ../shared ({data} absent)", file=sys.stderr)
        return 2
    res = run(data, a.jobs, a.only.split(",") if a.only else None)
    md = markdown(res)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "setups_onto.json"), "w") as f:
        json.dump(res, f, indent=1)
    with open(os.path.join(a.out, "setups_onto.md"), "w") as f:
        f.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
