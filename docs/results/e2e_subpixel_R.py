"""NOPE on the sub-pixel phase model (``--model subpixel``, docs/spec.md section 4.12)
against the R-band baselines (README, "The sub-pixel phase model"):
``python docs/results/e2e_subpixel_R.py OUTPUT_DIR`` runs its loops and writes
e2e_subpixel_R.json and .md there (committed in docs/results/).

The procedure of docs/results/e2e_model2x.py, for the new row only: the baselines' loops
(the instrument-calibrated MVM, mvm-og, row-global PCuReD and fine2, every gain retuned
per r0) are read from docs/results/e2e_model2x_R139.json (all three r0; its 15.7 and
9.7 cm loops are those of e2e_model2x_R.json), and one of their tuning loops is rerun
here (the MVM at 9.7 cm, gain 1.4, in e2e_model2x_R.json: it must reproduce). The subpixel model is tuned on seed 0 (220 steps,
settle 100) over gain and prior grids that must leave the optimum interior (the prior at
15.7 cm and 9.7 cm; the gain at every r0), then run on the table's seeds 1 and 2 (300
steps, settle 100), 20 iterations, the MVM seed's regularisation 0.03. Its loops run on
the model's NumPy float64 reference (``SUBPIXEL_DTYPE = None``; the float32 core is
checked against it on one tuning loop, ``--check-float32``).

``--precision float32`` (before OUTPUT_DIR) runs the subpixel model's loops on the C++
core's float32 form instead (``SUBPIXEL_DTYPE = "float32"``, as the real-time pipeline and
the bench run it) and writes e2e_subpixel_R_f32.json and .md, whose table adds the paired
differences against the float64 rows of docs/results/e2e_subpixel_R.json. ``--r0 0.097,...``
runs only those r0 (the outputs then hold only them; ``--assemble`` joins such runs,
reading either lists of _run results or the ``runs`` of an output .json). A best gain on
its grid's edge grows the grid by one gain beyond it (x1.4 or /1.4) until the optimum is
interior; the prior column is reported, with whether the prior 0.01 is its best.
``--prior P`` (0.003 to 0.1) tunes the gain and runs the seeds at the prior P instead, its
column checked at P's neighbours on PRIOR_LADDER; the outputs' names end in _priorP.

``--step fixed`` (with ``--precision float32``) runs NOPE with a fixed step instead of
steepest descent (``LoopConfig(nope_step=...)``: no derivative of the model per iteration)
and writes e2e_subpixel_R_f32_fixed.json and .md. The step is tuned jointly with the gain
on seed 0 (220 steps, prior 0.01) over a rectangular grid per r0: steps on STEP_LADDER (a
half-octave ladder around 2.38, the fixed step bench/bench_model.py calibrates for fine2),
starting at its three middle values, gains starting at the steepest-descent float32
optimum and its neighbours (FIXED_GAINS); while the best (gain, step) sits on an edge
of either, the grid grows by one value beyond it (gain x1.4 or /1.4, the next ladder
step) until it is interior in both. Its table adds the paired differences against the
steepest-descent float32 rows of docs/results/e2e_subpixel_R_f32.json.

``--assemble OUTPUT_DIR RUNS.json ...`` writes the outputs from the runs of these same
tasks made elsewhere (each file a list of _run results), checking that every task is
there once.
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

import numpy as np

import fwfs_rt.sim.loop as loop
from fwfs_rt.sim.e2e import _run
from fwfs_rt.sim.loop import Telescope

HERE = pathlib.Path(__file__).parent
R0S = (0.157, 0.139, 0.097)
GAINS = {0.157: (0.143, 0.2, 0.25, 0.35, 0.5), 0.139: (0.143, 0.2, 0.25, 0.35), 0.097: (0.25, 0.35, 0.5)}
PRIORS = (0.003, 0.01, 0.03)         # checked at the best gain of the 0.01 column (15.7 and 9.7 cm)
PRIOR = 0.01
#: --prior P tunes and runs at P instead, its column checked at P's two neighbours here.
PRIOR_LADDER = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3)
BASE = dict(photons=1e4, read_noise=1.0, background=0.000321, regularisation=0.03, calibration="instrument",
            og_amplitude=0.05, og_window=100, band="R", iterations=20)
ROW = "mvm+nope (subpixel model)"
#: --step fixed: the fixed NOPE steps tried (half-octaves around 2.38) and the first gains.
STEP_LADDER = tuple(round(2.38 * 2 ** (k / 2), 3) for k in range(-6, 7))
FIRST_STEPS = (1.683, 2.38, 3.366)
FIXED_GAINS = {0.157: (0.143, 0.2, 0.25), 0.139: (0.2, 0.25, 0.35), 0.097: (0.25, 0.35, 0.5)}
#: --step's value: None (steepest descent) or "fixed".
STEP = None


def _task(r0, gain, prior, seed, steps, nope_step=None):
    t = dict(BASE, r0=r0, gain=gain, prior=prior, seed=seed, steps=steps, settle=100,
             reconstructor="mvm+nope", model="subpixel")
    if nope_step is not None:
        t["nope_step"] = nope_step
    return t


def tuning_tasks(best=None) -> list:
    """Seed 0: the gain grids at the prior 0.01, and the prior grid at each best gain."""
    tasks = [_task(r0, g, PRIOR, 0, 220) for r0 in R0S for g in GAINS[r0]]
    for r0, g in (best or {}).items():
        if r0 != 0.139:
            tasks += [_task(r0, g, p, 0, 220) for p in PRIORS if p != PRIOR]
    return tasks


def check_task() -> dict:
    return dict(BASE, r0=0.097, gain=1.4, prior=0.1, seed=0, steps=220, settle=100, reconstructor="mvm")


def baselines() -> dict:
    """(r0, seed) -> {row: Strehl} of the stored baseline runs, each at its per-r0 gain."""
    out: dict = {}
    for name, r0s in (("e2e_model2x_R139.json", R0S),):     # it holds the 15.7 and 9.7 cm rows too
        for r in json.loads((HERE / name).read_text())["runs"]:
            if r["r0"] in r0s and r["reconstructor"].endswith("(per-r0 gain)"):
                out.setdefault((r["r0"], r["seed"]), {})[r["reconstructor"].replace(" (per-r0 gain)", "")] = r["strehl"]
    return out


def stored_check() -> float:
    for r in json.loads((HERE / "e2e_model2x_R.json").read_text())["tuning_runs"]:
        if r["r0"] == 0.097 and r["reconstructor"] == "mvm" and r["gain"] == 1.4:
            return r["strehl"]
    raise RuntimeError("the stored MVM tuning loop (9.7 cm, gain 1.4) is missing")


def _key(t) -> tuple:
    return (t["reconstructor"], t["r0"], t["gain"], t["prior"], t["seed"], t["steps"], t.get("nope_step"))


# ---- --step fixed: the joint (gain, step) tuning ------------------------------------------
def _fixed_rows(runs, r0) -> list:
    return [r for r in runs if r["seed"] == 0 and r["r0"] == r0 and r["prior"] == PRIOR
            and r["reconstructor"] == "mvm+nope" and r["steps"] == 220 and r.get("nope_step") is not None]


def fixed_grid(runs, r0) -> tuple:
    """The (gains, steps) of the rectangular grid run so far at r0 (the first grid if none)."""
    rows = _fixed_rows(runs, r0)
    if not rows:
        return FIXED_GAINS[r0], FIRST_STEPS
    return tuple(sorted({r["gain"] for r in rows})), tuple(sorted({r["nope_step"] for r in rows}))


def fixed_tuning_tasks(runs, r0s) -> list:
    """The grid's loops at each r0 not run yet, after growing it where the best is on an edge."""
    have = {_key(r) for r in runs}
    out = []
    for r0 in r0s:
        gains, steps = fixed_grid(runs, r0)
        rows = _fixed_rows(runs, r0)
        if rows and len(rows) == len(gains) * len(steps):
            top = max(rows, key=lambda r: r["strehl"])
            g, st = top["gain"], top["nope_step"]
            if g == gains[0]:
                gains = (round(g / 1.4, 3),) + gains
            elif g == gains[-1]:
                gains = gains + (round(g * 1.4, 3),)
            i = STEP_LADDER.index(st)
            if st == steps[0]:
                if i == 0:
                    raise RuntimeError(f"the best step at {r0} is the ladder's first ({st}): extend STEP_LADDER")
                steps = (STEP_LADDER[i - 1],) + steps
            elif st == steps[-1]:
                if i == len(STEP_LADDER) - 1:
                    raise RuntimeError(f"the best step at {r0} is the ladder's last ({st}): extend STEP_LADDER")
                steps = steps + (STEP_LADDER[i + 1],)
        out += [t for g in gains for st in steps
                if _key(t := _task(r0, g, PRIOR, 0, 220, st)) not in have]
    return out


def fixed_best(runs) -> dict:
    """r0 -> (gain, step), the best on each r0's grid; RuntimeError if any is not interior."""
    out = {}
    for r0 in r0s_of_fixed(runs):
        gains, steps = fixed_grid(runs, r0)
        rows = _fixed_rows(runs, r0)
        if len(rows) != len(gains) * len(steps):
            raise RuntimeError(f"the (gain, step) grid at {r0} is incomplete")
        top = max(rows, key=lambda r: r["strehl"])
        if top["gain"] in (gains[0], gains[-1]) or top["nope_step"] in (steps[0], steps[-1]):
            raise RuntimeError(f"the best (gain, step) at {r0} is on its grid's edge: grow it")
        out[r0] = (top["gain"], top["nope_step"])
    return out


def r0s_of_fixed(runs) -> tuple:
    return tuple(r0 for r0 in R0S if _fixed_rows(runs, r0))


def stored_float32() -> dict:
    """(r0, seed) -> Strehl of the steepest-descent float32 rows (docs/results/e2e_subpixel_R_f32.json),
    and r0 -> their gain."""
    d = json.loads((HERE / "e2e_subpixel_R_f32.json").read_text())
    return ({(row["r0"], int(seed)): v for row in d["table"] for seed, v in row["subpixel"].items()},
            {row["r0"]: row["gain"] for row in d["table"]})


def write_fixed(runs, out: pathlib.Path) -> None:
    best = fixed_best(runs)
    r0s = r0s_of_fixed(runs)
    by = {_key(r): r for r in runs}
    check = by[_key(check_task())]["strehl"]
    base = baselines()
    sd, sd_gain = stored_float32()
    mean = lambda d: float(np.mean(list(d.values())))        # noqa: E731
    fine2 = "mvm+nope (fine2 model)"
    lines = ["| r0 | fixed step: Strehl (gain, step) | steepest, float32 (gain) | MVM | fine2 NOPE "
             "| fixed - MVM, per seed | - fine2 | - steepest | fixed / fine2 | steepest / fine2 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    table, priors = [], []
    for r0 in r0s:
        g, st = best[r0]
        s = {seed: by[_key(_task(r0, g, PRIOR, seed, 300, st))]["strehl"] for seed in (1, 2)}
        b = {seed: base[(r0, seed)] for seed in (1, 2)}
        d = {seed: sd[(r0, seed)] for seed in (1, 2)}
        table.append(dict(r0=r0, gain=g, nope_step=st, subpixel_fixed=s, steepest_float32=d, baselines=b))
        cols = {k: {seed: b[seed][k] for seed in (1, 2)} for k in ("mvm", fine2)}
        diff = lambda o: ", ".join(f"{s[seed] - o[seed]:+.3f}" for seed in (1, 2))   # noqa: E731
        lines.append(f"| {100 * r0:.1f} cm | {mean(s):.3f} ({g}, {st}) | {mean(d):.3f} ({sd_gain[r0]}) | "
                     f"{mean(cols['mvm']):.3f} | {mean(cols[fine2]):.3f} | {diff(cols['mvm'])} | "
                     f"{diff(cols[fine2])} | {diff(d)} | {mean(s) / mean(cols[fine2]):.3f} | "
                     f"{mean(d) / mean(cols[fine2]):.3f} |")
        if r0 in (0.157, 0.097):
            col = {p: by[_key(_task(r0, g, p, 0, 220, st))]["strehl"] for p in PRIORS}
            top = max(col, key=col.get)
            priors.append(f"{100 * r0:.1f} cm, gain {g}, step {st}: "
                          + ", ".join(f"prior {p} {v:.4f}" for p, v in col.items())
                          + (f": the prior {PRIOR} is the best." if top == PRIOR else
                             f": the prior {PRIOR} is NOT the best ({top} is)."))
    tuning = []
    for r0 in r0s:
        gains, steps = fixed_grid(runs, r0)
        tuning += [f"{100 * r0:.1f} cm, prior {PRIOR}:", "",
                   "| step | " + " | ".join(f"gain {x}" for x in gains) + " |", "|---|" + "---|" * len(gains)]
        tuning += [f"| {st} | " + " | ".join(f"{by[_key(_task(r0, x, PRIOR, 0, 220, st))]['strehl']:.4f}"
                                             for x in gains) + " |" for st in steps]
        tuning.append("")
    md = [f"# {ROW}, fixed NOPE step, R band (docs/results/e2e_subpixel_R.py --precision float32 --step fixed)", "",
          "Strehl (K band), seeds 1 and 2, 300 steps; every reconstructor at its per-r0 gain; the baselines' "
          "loops from docs/results/e2e_model2x_R139.json, the steepest-descent rows from "
          "docs/results/e2e_subpixel_R_f32.json. The subpixel model's loops on the C++ core's float32 form, "
          "20 iterations of a fixed step (`LoopConfig(nope_step=...)`), gain and step tuned jointly.", "",
          *lines, "", f"Check: the MVM's tuning loop at 9.7 cm, gain 1.4, rerun here: {check:.6f} "
          f"(stored {stored_check():.6f}).", "", "Tuning (seed 0, 220 steps), Strehl per (step, gain):", "",
          *tuning, *(["Prior (seed 0, 220 steps, at the best gain and step):", "", *[f"- {p}" for p in priors], ""]
                     if priors else [])]
    out.mkdir(parents=True, exist_ok=True)
    stem = "e2e_subpixel_R_f32_fixed"
    (out / f"{stem}.md").write_text("\n".join(md))
    (out / f"{stem}.json").write_text(json.dumps(dict(precision="float32", step="fixed", prior=PRIOR,
                                                      best={str(k): v for k, v in best.items()}, table=table,
                                                      check=check, runs=runs), indent=1, default=str))
    print("\n".join(md))


def run_fixed(r0s, out: pathlib.Path) -> None:
    runs = run([check_task()], "float32")
    while tasks := fixed_tuning_tasks(runs, r0s):
        runs += run(tasks, "float32")
        (out / "runs.json").write_text(json.dumps(runs, default=str))
    best = fixed_best(runs)
    extra = [_task(r0, best[r0][0], p, 0, 220, best[r0][1]) for r0 in r0s if r0 in (0.157, 0.097)
             for p in PRIORS if p != PRIOR]
    runs += run(extra + [_task(r0, best[r0][0], PRIOR, seed, 300, best[r0][1]) for r0 in r0s for seed in (1, 2)],
                "float32")
    (out / "runs.json").write_text(json.dumps(runs, default=str))
    write_fixed(runs, out)


def _gain_rows(runs, r0) -> list:
    return [r for r in runs if r["seed"] == 0 and r["r0"] == r0 and r["prior"] == PRIOR
            and r["reconstructor"] == "mvm+nope" and r["steps"] == 220]


def r0s_of(runs) -> tuple:
    return tuple(r0 for r0 in R0S if _gain_rows(runs, r0))


def edge_growth(runs) -> list:
    """The gains to add (r0, gain) where a best gain is on its grid's edge."""
    out = []
    for r0 in r0s_of(runs):
        rows = _gain_rows(runs, r0)
        grid = sorted(r["gain"] for r in rows)
        top = max(rows, key=lambda r: r["strehl"])["gain"]
        if top == grid[0]:
            out.append((r0, round(top / 1.4, 3)))
        elif top == grid[-1]:
            out.append((r0, round(top * 1.4, 3)))
    return out


def best_gains(runs) -> dict:
    if edge_growth(runs):
        raise RuntimeError(f"a best gain is on its grid's edge: grow it ({edge_growth(runs)})")
    return {r0: max(_gain_rows(runs, r0), key=lambda r: r["strehl"])["gain"] for r0 in r0s_of(runs)}


def stored_float64() -> dict:
    """(r0, seed) -> Strehl of the float64 table's subpixel rows (docs/results/e2e_subpixel_R.json)."""
    d = json.loads((HERE / "e2e_subpixel_R.json").read_text())
    return {(row["r0"], int(seed)): v for row in d["table"] for seed, v in row["subpixel"].items()}


def write(runs, out: pathlib.Path, precision: str = "float64") -> None:
    best = best_gains(runs)
    r0s = r0s_of(runs)
    by = {_key(r): r for r in runs}
    priors = []
    for r0 in (0.157, 0.097):
        if r0 not in r0s:
            continue
        col = {p: by[_key(_task(r0, best[r0], p, 0, 220))]["strehl"] for p in PRIORS}
        top = max(col, key=col.get)
        priors.append(f"{100 * r0:.1f} cm, gain {best[r0]}: " + ", ".join(f"prior {p} {v:.4f}" for p, v in col.items())
                      + (f": the prior {PRIOR} is the best." if top == PRIOR else
                         f": the prior {PRIOR} is NOT the best ({top} is)."))
    check = by[_key(check_task())]["strehl"]
    base = baselines()
    f32 = precision == "float32"
    f64 = stored_float64() if f32 else {}
    lines = ["| r0 | subpixel NOPE (gain) | MVM | mvm-og | pcured-rg | fine2 NOPE | subpixel - MVM, per seed "
             "| - mvm-og | - pcured-rg | - fine2 | subpixel / fine2 |"
             + (" float32 - float64, per seed |" if f32 else ""),
             "|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if f32 else "")]
    table = []
    for r0 in r0s:
        s = {seed: by[_key(_task(r0, best[r0], PRIOR, seed, 300))]["strehl"] for seed in (1, 2)}
        b = {seed: base[(r0, seed)] for seed in (1, 2)}
        row = dict(r0=r0, gain=best[r0], subpixel=s, baselines=b)
        table.append(row)
        mean = lambda d: float(np.mean(list(d.values())))        # noqa: E731
        cols = {k: {seed: b[seed][k] for seed in (1, 2)} for k in ("mvm", "mvm-og", "pcured-rg",
                                                                  "mvm+nope (fine2 model)")}
        diff = lambda k: ", ".join(f"{s[seed] - cols[k][seed]:+.3f}" for seed in (1, 2))   # noqa: E731
        lines.append(f"| {100 * r0:.1f} cm | {mean(s):.3f} ({best[r0]}) | {mean(cols['mvm']):.3f} | "
                     f"{mean(cols['mvm-og']):.3f} | {mean(cols['pcured-rg']):.3f} | "
                     f"{mean(cols['mvm+nope (fine2 model)']):.3f} | {diff('mvm')} | {diff('mvm-og')} | "
                     f"{diff('pcured-rg')} | {diff('mvm+nope (fine2 model)')} | "
                     f"{mean(s) / mean(cols['mvm+nope (fine2 model)']):.3f} |"
                     + (" " + ", ".join(f"{s[seed] - f64[(r0, seed)]:+.3f}" for seed in (1, 2)) + " |" if f32 else ""))
        if f32:
            row["float64"] = {seed: f64[(r0, seed)] for seed in (1, 2)}
    all_gains = sorted({r["gain"] for r0 in r0s for r in _gain_rows(runs, r0)})
    tuning = ["| r0 | prior | " + " | ".join(f"gain {g}" for g in all_gains) + " |",
              "|---|---|" + "---|" * len(all_gains)]
    for r0 in r0s:
        for p in PRIORS:
            cells = [by.get(_key(_task(r0, g, p, 0, 220))) for g in all_gains]
            if all(c is None for c in cells):
                continue
            tuning.append(f"| {100 * r0:.1f} cm | {p} | " + " | ".join("" if c is None else f"{c['strehl']:.4f}"
                                                                      for c in cells) + " |")
    stem = ("e2e_subpixel_R_f32" if f32 else "e2e_subpixel_R") + ("" if PRIOR == 0.01 else f"_prior{PRIOR:g}")
    form = ("the C++ core's float32 form (`SUBPIXEL_DTYPE = \"float32\"`, `--precision float32`); the float64 "
            "rows from docs/results/e2e_subpixel_R.json" if f32 else "the NumPy float64 reference")
    flags = (" --precision float32" if f32 else "") + ("" if PRIOR == 0.01 else f" --prior {PRIOR:g}")
    md = [f"# {ROW}, R band (docs/results/e2e_subpixel_R.py{flags})", "",
          *([f"Prior {PRIOR:g} (tuned and run at it); the float64 rows compared are the prior 0.01's.", ""]
            if PRIOR != 0.01 else []),
          "Strehl (K band), seeds 1 and 2, 300 steps; every reconstructor at its per-r0 gain; the "
          "baselines' loops from docs/results/e2e_model2x_R139.json. The subpixel model's loops on "
          f"{form}.", "",
          *lines, "", f"Check: the MVM's tuning loop at 9.7 cm, gain 1.4, rerun here: {check:.6f} "
          f"(stored {stored_check():.6f}).", "", "Tuning (seed 0, 220 steps):", "", *tuning, "",
          *(["Prior (seed 0, 220 steps, at the best gain):", "", *[f"- {p}" for p in priors], ""] if priors else [])]
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.md").write_text("\n".join(md))
    (out / f"{stem}.json").write_text(json.dumps(dict(precision=precision, best_gain=best, prior=PRIOR, table=table,
                                                      check=check, runs=runs), indent=1, default=str))
    print("\n".join(md))


#: The subpixel model's form in the loops: --precision's value -> SUBPIXEL_DTYPE.
PRECISIONS = {"float64": None, "float32": "float32"}


def run(tasks, precision: str = "float64") -> list:
    from functools import partial
    from multiprocessing import Pool

    with Pool(2) as pool:
        return [dict(r, nope=None) for r in pool.map(partial(_one, precision=precision), tasks)]


def _one(task, precision: str = "float64") -> dict:
    loop.SUBPIXEL_DTYPE = PRECISIONS[precision]
    return _run(Telescope(), task)


def _runs_of(path) -> list:
    d = json.loads(pathlib.Path(path).read_text())
    return d["runs"] if isinstance(d, dict) else d


def main() -> None:
    global PRIOR, PRIORS, STEP
    args = sys.argv[1:]
    precision, r0s = "float64", R0S
    while args[:1] in (["--precision"], ["--r0"], ["--prior"], ["--step"]) and len(args) >= 2:
        if args[0] == "--step":
            if args[1] != "fixed":
                raise SystemExit(f"--step: expected 'fixed' (steepest descent is the default), got {args[1]!r}")
            STEP = "fixed"
        elif args[0] == "--prior":
            try:
                PRIOR = float(args[1])
            except ValueError:
                PRIOR = None
            if PRIOR not in PRIOR_LADDER[1:-1]:
                raise SystemExit(f"--prior: expected one of {PRIOR_LADDER[1:-1]}, got {args[1]!r}")
            i = PRIOR_LADDER.index(PRIOR)
            PRIORS = PRIOR_LADDER[i - 1:i + 2]
        elif args[0] == "--precision":
            if args[1] not in PRECISIONS:
                raise SystemExit(f"--precision: expected one of {sorted(PRECISIONS)}, got {args[1]!r}")
            precision = args[1]
        else:
            try:
                r0s = tuple(float(v) for v in args[1].split(","))
            except ValueError:
                raise SystemExit(f"--r0: expected comma-separated r0 in metres among {R0S}, got {args[1]!r}")
            if not r0s or any(r0 not in R0S for r0 in r0s):
                raise SystemExit(f"--r0: expected comma-separated r0 in metres among {R0S}, got {args[1]!r}")
        args = args[2:]
    if STEP == "fixed" and (precision != "float32" or PRIOR != 0.01):
        raise SystemExit("--step fixed: runs with --precision float32 at the prior 0.01")
    if args[:1] == ["--assemble"] and len(args) >= 3:
        runs = [r for f in args[2:] for r in _runs_of(f)]
        if STEP == "fixed":       # each run has the check loop: the same loop twice must agree bit for bit
            once = {}
            for r in runs:
                if _key(r) in once and once[_key(r)]["strehl"] != r["strehl"]:
                    raise SystemExit(f"--assemble: the task {_key(r)} is there twice, with different results")
                once[_key(r)] = r
            runs = list(once.values())
        keys = [_key(r) for r in runs]
        if len(set(keys)) != len(keys):
            raise SystemExit("--assemble: a task is there twice")
        if STEP == "fixed":
            write_fixed(runs, pathlib.Path(args[1]))
        else:
            write(runs, pathlib.Path(args[1]), precision)
        return
    if args[:1] == ["--check-float32"]:
        t = _task(0.097, 0.35, PRIOR, 0, 220)
        for dt in (None, "float32"):
            loop.SUBPIXEL_DTYPE = dt
            print(dt, _run(Telescope(), t)["strehl"])
        return
    if len(args) != 1:
        raise SystemExit("usage: python docs/results/e2e_subpixel_R.py [--precision float64|float32] [--r0 R0,...] "
                         "[--prior P] [--step fixed] OUTPUT_DIR | [--precision P] [--prior P] [--step fixed] "
                         "--assemble OUTPUT_DIR RUNS... | --check-float32")
    t0 = time.time()
    if STEP == "fixed":
        out = pathlib.Path(args[0])
        out.mkdir(parents=True, exist_ok=True)
        run_fixed(r0s, out)
        print(f"wall {time.time() - t0:.0f} s")
        return
    runs = run([check_task()] + [t for t in tuning_tasks() if t["r0"] in r0s], precision)
    while edge_growth(runs):
        runs += run([_task(r0, g, PRIOR, 0, 220) for r0, g in edge_growth(runs)], precision)
    best = best_gains(runs)
    runs += run([t for t in tuning_tasks(best) if t["r0"] in r0s and _key(t) not in {_key(r) for r in runs}]
                + [_task(r0, best[r0], PRIOR, seed, 300) for r0 in r0s for seed in (1, 2)], precision)
    out = pathlib.Path(args[0])
    out.mkdir(parents=True, exist_ok=True)
    (out / "runs.json").write_text(json.dumps(runs, default=str))     # for --assemble, should write() refuse
    write(runs, out, precision)
    print(f"wall {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
