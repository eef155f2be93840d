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
BASE = dict(photons=1e4, read_noise=1.0, background=0.000321, regularisation=0.03, calibration="instrument",
            og_amplitude=0.05, og_window=100, band="R", iterations=20)
ROW = "mvm+nope (subpixel model)"


def _task(r0, gain, prior, seed, steps):
    return dict(BASE, r0=r0, gain=gain, prior=prior, seed=seed, steps=steps, settle=100,
                reconstructor="mvm+nope", model="subpixel")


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
    return (t["reconstructor"], t["r0"], t["gain"], t["prior"], t["seed"], t["steps"])


def best_gains(runs) -> dict:
    best = {}
    for r0 in R0S:
        rows = [r for r in runs if r["seed"] == 0 and r["r0"] == r0 and r["prior"] == PRIOR
                and r["reconstructor"] == "mvm+nope"]
        top = max(rows, key=lambda r: r["strehl"])
        if top["gain"] in (min(GAINS[r0]), max(GAINS[r0])):
            raise RuntimeError(f"r0 {r0}: the best gain {top['gain']} is on the grid's edge: grow it")
        best[r0] = top["gain"]
    return best


def write(runs, out: pathlib.Path) -> None:
    best = best_gains(runs)
    by = {_key(r): r for r in runs}
    for r0 in (0.157, 0.097):
        col = {p: by[_key(_task(r0, best[r0], p, 0, 220))]["strehl"] for p in PRIORS}
        if max(col, key=col.get) != PRIOR:
            raise RuntimeError(f"r0 {r0}: the prior {PRIOR} is not the best of {col}")
    check = by[_key(check_task())]["strehl"]
    base = baselines()
    lines = ["| r0 | subpixel NOPE (gain) | MVM | mvm-og | pcured-rg | fine2 NOPE | subpixel - MVM, per seed "
             "| - mvm-og | - pcured-rg | - fine2 | subpixel / fine2 |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    table = []
    for r0 in R0S:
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
                     f"{mean(s) / mean(cols['mvm+nope (fine2 model)']):.3f} |")
    tuning = ["| r0 | prior | " + " | ".join(f"gain {g}" for g in sorted({g for v in GAINS.values() for g in v}))
              + " |", "|---|---|" + "---|" * len({g for v in GAINS.values() for g in v})]
    all_gains = sorted({g for v in GAINS.values() for g in v})
    for r0 in R0S:
        for p in PRIORS:
            cells = [by.get(_key(_task(r0, g, p, 0, 220))) for g in all_gains]
            if all(c is None for c in cells):
                continue
            tuning.append(f"| {100 * r0:.1f} cm | {p} | " + " | ".join("" if c is None else f"{c['strehl']:.4f}"
                                                                      for c in cells) + " |")
    md = [f"# {ROW}, R band (docs/results/e2e_subpixel_R.py)", "",
          "Strehl (K band), seeds 1 and 2, 300 steps; every reconstructor at its per-r0 gain; the "
          "baselines' loops from docs/results/e2e_model2x_R139.json.", "",
          *lines, "", f"Check: the MVM's tuning loop at 9.7 cm, gain 1.4, rerun here: {check:.6f} "
          f"(stored {stored_check():.6f}).", "", "Tuning (seed 0, 220 steps):", "", *tuning, ""]
    out.mkdir(parents=True, exist_ok=True)
    (out / "e2e_subpixel_R.md").write_text("\n".join(md))
    (out / "e2e_subpixel_R.json").write_text(json.dumps(dict(best_gain=best, prior=PRIOR, table=table,
                                                             check=check, runs=runs), indent=1, default=str))
    print("\n".join(md))


def run(tasks) -> list:
    from multiprocessing import Pool

    with Pool(2) as pool:
        return [dict(r, nope=None) for r in pool.map(_one, tasks)]


def _one(task) -> dict:
    loop.SUBPIXEL_DTYPE = None
    return _run(Telescope(), task)


def main() -> None:
    args = sys.argv[1:]
    if args[:1] == ["--assemble"] and len(args) >= 3:
        runs = [r for f in args[2:] for r in json.loads(pathlib.Path(f).read_text())]
        keys = [_key(r) for r in runs]
        if len(set(keys)) != len(keys):
            raise SystemExit("--assemble: a task is there twice")
        write(runs, pathlib.Path(args[1]))
        return
    if args[:1] == ["--check-float32"]:
        t = _task(0.097, 0.35, PRIOR, 0, 220)
        for dt in (None, "float32"):
            loop.SUBPIXEL_DTYPE = dt
            print(dt, _run(Telescope(), t)["strehl"])
        return
    if len(args) != 1:
        raise SystemExit("usage: python docs/results/e2e_subpixel_R.py OUTPUT_DIR | --assemble OUTPUT_DIR RUNS... "
                         "| --check-float32")
    t0 = time.time()
    runs = run([check_task()] + tuning_tasks())
    best = best_gains(runs)
    runs += run([t for t in tuning_tasks(best) if _key(t) not in {_key(r) for r in runs}]
                + [_task(r0, best[r0], PRIOR, seed, 300) for r0 in R0S for seed in (1, 2)])
    write(runs, pathlib.Path(args[0]))
    print(f"wall {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
