"""The detector-model MVM+NOPE (the default ``mvm+nope``) in K band at 13.9 and 9.7 cm,
retuned in iterations, prior and gain at each r0 (docs/results/e2e_detector_K.py kept
the 15.7 cm tuning's 5 iterations and prior 0.1 there and retuned the gain alone):
``python docs/results/e2e_detector_K_retune.py OUTPUT_DIR`` writes
e2e_detector_K_retune.json and .md there (committed in docs/results/).

Every other setting is e2e_detector_K.json's (its config: instrument calibration, the MVM
seed's regularisation 0.01, tuning seed 0 with 220-step loops, table seeds 1 and 2 with
300-step loops). At each r0, on seed 0:

0. checks: the stored MVM tuning loop of e2e_model2x_K97.json at 9.7 cm (gain 0.84) is
   rerun and must give the stored Strehl bit for bit; the stored detector-NOPE tuning loop
   of e2e_detector_K.json at 9.7 cm (gain 0.3, prior 0.1, 5 iterations) is rerun and must
   agree to DETECTOR_TOL = 2e-3 only: the pipeline's commands fit has solved in float32 since
   that file was made (README: paired loops moved by +0.0002 +- 0.0012 in Strehl), so its
   detector rows are rerun here (seeds 1, 2 at 5 iterations, prior 0.1, per-r0 gain) for the
   paired comparison;
A. iterations (1, 2, 3, 5) x prior (0.1, 0.3, 1) at the stored per-r0 gain (0.45 at
   13.9 cm, 0.3 at 9.7 cm);
B. at A's best iterations: gain (its stored value and its two neighbours in the K gain
   family 0.153, 0.214, 0.3, 0.45, 0.6, 0.84) x prior (A's best and its neighbours in
   0.033, 0.1, 0.3, 1, 3), each grown past an edge (x1.4 in gain, x3 in prior, as run_e2e
   does) up to B_EXPANSIONS = 6 times (2 left the prior on its rising edge: measured);
C. at B's best gain and prior: the iterations column again (1, 2, 3, 5), grown on
   ITERATION_LADDER (8, 12, 20) while its best is the column's highest, to see whether
   A's choice of iterations still holds and to leave the chosen iterations interior.

The chosen values are C's best; the table runs them on seeds 1 and 2 and pairs them with
the stored MVM rows of docs/results/e2e_model2x_K97.json (gain 0.84, the same seeds,
steps and settings) and with e2e_detector_K.json's detector rows (5 iterations, prior 0.1,
per-r0 gain), rerun with this code (the stored ones shown beside). 1 iteration is the least the loop allows (0 would
be the MVM seed itself at NOPE's gain), so a best of 1 is on a bound, and is reported so.
The loops run on the fork pool of e2e_subpixel_K.py (2 workers, each distinct loop once).
``--reuse FILE.json`` (before OUTPUT_DIR) reuses the loops of an earlier output of this
script (its tuning and table runs; the checks rerun).
"""

import json
import pathlib
import sys
import time

import numpy as np

from fwfs_rt.sim.e2e import _tune

# this script's directory is on sys.path
from e2e_model2x_stages import _key, check_stored, config_from, loop_settings, stored_run
from e2e_subpixel_K import PoolLoops

HERE = pathlib.Path(__file__).resolve().parent
R0S = (0.139, 0.097)
ITERATIONS = (1, 2, 3, 5)
PRIORS = (0.1, 0.3, 1.0)
GAIN_FAMILY = (0.153, 0.214, 0.3, 0.45, 0.6, 0.84)
PRIOR_FAMILY = (0.0333, 0.1, 0.3, 1.0, 3.0)
DETECTOR_TOL = 2e-3
ITERATION_LADDER = (8, 12, 20)
B_EXPANSIONS = 6


def _around(family, v):
    i = family.index(v)
    return family[max(i - 1, 0):i + 2]


def _best(runs, **fixed):
    rows = [r for r in runs if all(r[k] == v for k, v in fixed.items())]
    return max(rows, key=lambda r: r["strehl"])


def main(out: str, reuse: str | None = None):
    det = json.loads((HERE / "e2e_detector_K.json").read_text())
    mvm = json.loads((HERE / "e2e_model2x_K97.json").read_text())
    cfg = config_from(det["config"])
    base, tune = loop_settings(cfg)
    row = det["tuned"]["K"]["mvm+nope"]
    nope = dict(band="K", reconstructor="mvm+nope", model="detector", regularisation=row["regularisation"])
    ex = PoolLoops(2, "float32")      # the precision concerns the subpixel model only
    if reuse:
        old = json.loads(pathlib.Path(reuse).read_text())
        ex.preload(old["tuning_runs"] + old["runs"])
    seconds, stages, chosen = {}, {}, {}
    try:
        t0 = time.perf_counter()
        check = dict(tune, r0=0.097, gain=0.3, prior=row["prior"], iterations=row["iterations"], name="mvm+nope",
                     **nope)
        check_mvm = dict(tune, band="K", r0=0.097, gain=0.84, reconstructor="mvm", name="mvm",
                         iterations=cfg.iterations["K"], regularisation=mvm["tuned"]["K"]["mvm"]["regularisation"])
        check_stored(ex, mvm["runs"] + mvm["tuning_runs"], [(check_mvm, 1e-12)], "docs/results/e2e_model2x_K97.py")
        runs = check_stored(ex, det["tuning_runs"], [(check, DETECTOR_TOL)], "docs/results/e2e_detector_K.py")
        stored_check = stored_run(det["tuning_runs"], check)["strehl"]
        seconds["check"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        g0 = {r0: float(det["gain_per_r0"]["mvm+nope"]["K"][str(r0)]) for r0 in R0S}
        grid_a = [dict(tune, r0=r0, gain=g0[r0], iterations=i, prior=p, **nope)
                  for r0 in R0S for i in ITERATIONS for p in PRIORS]
        runs += ex.map(grid_a, False, "A: iterations x prior")
        a = {r0: _best(runs, r0=r0, gain=g0[r0], steps=tune["steps"], seed=tune["seed"],
                       reconstructor="mvm+nope") for r0 in R0S}
        stages["A"] = {r0: dict(iterations=a[r0]["iterations"], prior=a[r0]["prior"], gain=g0[r0],
                                edge=[k for k, grid in (("iterations", ITERATIONS), ("prior", PRIORS))
                                      if a[r0][k] in (grid[0], grid[-1])]) for r0 in R0S}
        print("A:", stages["A"], flush=True)
        seconds["A"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        specs = [dict(base=dict(tune, r0=r0, iterations=a[r0]["iterations"], **nope),
                      grid={"gain": _around(GAIN_FAMILY, g0[r0]), "prior": _around(PRIOR_FAMILY, a[r0]["prior"])})
                 for r0 in R0S]
        runs += _tune(specs, B_EXPANSIONS, False, "B: gain x prior", ex)
        b = {r0: s["best"] for r0, s in zip(R0S, specs)}
        stages["B"] = {r0: dict(iterations=a[r0]["iterations"], prior=b[r0]["prior"], gain=b[r0]["gain"],
                                edge=s["edge"], grid=s["grid"]) for r0, s in zip(R0S, specs)}
        print("B:", stages["B"], flush=True)
        seconds["B"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        column = {r0: list(ITERATIONS) for r0 in R0S}
        best_c = lambda r0: _best(runs, r0=r0, gain=b[r0]["gain"], prior=b[r0]["prior"],      # noqa: E731
                                  steps=tune["steps"], seed=tune["seed"], reconstructor="mvm+nope")
        grid_c = [dict(tune, r0=r0, gain=b[r0]["gain"], prior=b[r0]["prior"], iterations=i, **nope)
                  for r0 in R0S for i in ITERATIONS]
        runs += ex.map(grid_c, False, "C: iterations")
        for _ in ITERATION_LADDER:
            grow = [r0 for r0 in R0S if best_c(r0)["iterations"] == column[r0][-1]
                    and column[r0][-1] < ITERATION_LADDER[-1]]
            if not grow:
                break
            for r0 in grow:
                column[r0].append(min(i for i in ITERATION_LADDER if i > column[r0][-1]))
            runs += ex.map([dict(tune, r0=r0, gain=b[r0]["gain"], prior=b[r0]["prior"], iterations=column[r0][-1],
                                 **nope) for r0 in grow], False, "C: iterations, grown")
        for r0 in R0S:
            c = best_c(r0)
            chosen[r0] = dict(gain=c["gain"], prior=c["prior"], iterations=c["iterations"],
                              iterations_edge=c["iterations"] in (column[r0][0], column[r0][-1]),
                              iterations_column=column[r0],
                              gain_prior_edge=stages["B"][r0]["edge"],
                              iterations_as_A=c["iterations"] == a[r0]["iterations"])
        print("chosen:", chosen, flush=True)
        seconds["C"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        table_tasks = [dict(base, steps=cfg.steps, settle=cfg.settle, r0=r0, seed=seed, gain=chosen[r0]["gain"],
                            prior=chosen[r0]["prior"], iterations=chosen[r0]["iterations"], **nope)
                       for r0 in R0S for seed in cfg.seeds]
        old_tasks = [dict(base, steps=cfg.steps, settle=cfg.settle, r0=r0, seed=seed, gain=g0[r0],
                          prior=row["prior"], iterations=row["iterations"], **nope)
                     for r0 in R0S for seed in cfg.seeds]
        table_runs = ex.map(table_tasks, False, "table")
        old_runs = ex.map(old_tasks, False, "table: the 5-iteration rows rerun")
        seconds["table"] = time.perf_counter() - t0
    finally:
        ex.keep_open = False
        ex.close()
    seconds["loops run here"] = ex.ran
    checks = dict(detector=dict(rerun=runs[0]["strehl"], stored=stored_check))
    write(out, cfg, det, mvm, runs, table_runs, old_runs, stages, chosen, seconds, checks)


def write(out, cfg, det, mvm, runs, table_runs, old_runs, stages, chosen, seconds, checks):
    runs = list({_key(r): r for r in runs}.values())       # each distinct loop once (the check is one of A's)
    table = []
    for r0 in R0S:
        s = {r["seed"]: r["strehl"] for r in table_runs if r["r0"] == r0}
        m = {seed: stored_run(mvm["runs"], dict(name="mvm (per-r0 gain)", r0=r0, seed=seed, steps=cfg.steps))["strehl"]
             for seed in cfg.seeds}
        d = {seed: stored_run(det["runs"], dict(name="mvm+nope (per-r0 gain)", r0=r0, seed=seed))["strehl"]
             for seed in cfg.seeds}
        o = {r["seed"]: r["strehl"] for r in old_runs if r["r0"] == r0}
        table.append(dict(r0=r0, chosen=chosen[r0], nope=s, mvm=m, detector_5it=o, stored_detector=d))
    mean = lambda v: float(np.mean(list(v.values())))       # noqa: E731
    per = lambda x, y: ", ".join(f"{x[k] - y[k]:+.4f}" for k in cfg.seeds)       # noqa: E731
    md = ["# Detector-model MVM+NOPE, K band, retuned in iterations, prior and gain per r0 "
          "(docs/results/e2e_detector_K_retune.py)", "",
          f"Seeds {', '.join(map(str, cfg.seeds))}, {cfg.steps} steps, mean of the seeds; the MVM rows stored in "
          "docs/results/e2e_model2x_K97.json (gain 0.84); the 5-iteration rows (prior 0.1, per-r0 gain of "
          "docs/results/e2e_detector_K.json) rerun with this code, their stored Strehl beside.", "",
          "| r0 | retuned NOPE (gain, prior, iterations) | MVM | retuned - MVM, per seed | 5 it., prior 0.1 (stored) "
          "| 5 it. - MVM, per seed | retuned - 5 it., per seed |",
          "|---|---|---|---|---|---|---|"]
    for t in table:
        c = t["chosen"]
        md.append(f"| {t['r0'] * 100:.1f} cm | {mean(t['nope']):.4f} ({c['gain']}, {c['prior']}, {c['iterations']}) | "
                  f"{mean(t['mvm']):.4f} | {per(t['nope'], t['mvm'])} | {mean(t['detector_5it']):.4f} "
                  f"({mean(t['stored_detector']):.4f}) | {per(t['detector_5it'], t['mvm'])} | "
                  f"{per(t['nope'], t['detector_5it'])} |")
    md += ["", f"Check: the stored detector tuning loop (9.7 cm, gain 0.3, prior 0.1, 5 iterations) rerun: "
           f"{checks['detector']['rerun']:.6f}, stored {checks['detector']['stored']:.6f}; the MVM's (9.7 cm, "
           "gain 0.84) bit for bit."]
    md += ["", "Edges of the chosen values: " + "; ".join(
        f"{r0 * 100:.1f} cm: iterations {'on an edge' if c['iterations_edge'] else 'interior'}, gain/prior "
        f"{'on an edge: ' + ', '.join(c['gain_prior_edge']) if c['gain_prior_edge'] else 'interior'}, "
        f"iterations {'as' if c['iterations_as_A'] else 'NOT as'} stage A chose"
        for r0, c in chosen.items()), ""]
    md += ["Tuning (seed 0, 220 steps), every loop:", "", "| r0 | iterations | prior | gain | Strehl |",
           "|---|---|---|---|---|"]
    seen = set()
    for r in sorted(runs, key=lambda r: (-r["r0"], r["iterations"], r["prior"], r["gain"])):
        k = (r["r0"], r["iterations"], r["prior"], r["gain"], r["reconstructor"])
        if r["reconstructor"] == "mvm+nope" and k not in seen:
            seen.add(k)
            md.append(f"| {r['r0'] * 100:.1f} cm | {r['iterations']} | {r['prior']} | {r['gain']} "
                      f"| {r['strehl']:.4f} |")
    md += ["", "seconds: " + json.dumps({k: round(v) for k, v in seconds.items()}), ""]
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "e2e_detector_K_retune.md").write_text("\n".join(md))
    (out / "e2e_detector_K_retune.json").write_text(json.dumps(
        dict(table=table, stages=stages, chosen=chosen, checks=checks, seconds=seconds, tuning_runs=runs,
             runs=table_runs + old_runs),
        indent=1, default=float))
    print("\n".join(md))


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--reuse":
        main(sys.argv[3], sys.argv[2])
    elif len(sys.argv) == 2:
        main(sys.argv[1])
    else:
        sys.exit("usage: python docs/results/e2e_detector_K_retune.py [--reuse FILE.json] OUTPUT_DIR")
