"""The R-band rows of the 2x phase-grid model (``--model fine2``) at 13.9 cm, so that they
cover every r0 <= 15.7 cm of the table: ``python docs/results/e2e_model2x_139.py OUTPUT_DIR``
writes e2e.* there (committed as docs/results/e2e_model2x_R139.*).

The procedure of docs/results/e2e_model2x.py (instrument calibration, tuning on seed 0 at
15.7 cm, every reconstructor also retuned in gain at each r0 on the tuning seed over the
grid of ``r0_gains`` grown past an edge, table seeds 1 and 2 paired, 300-step loops), run
only where that run has no result:

- the tuned values at 15.7 cm (stages 1 and 2 of :func:`fwfs_rt.sim.e2e.run_e2e`) are read
  from docs/results/e2e_model2x_R.json (MVM, mvm-og, fine2 NOPE) and
  docs/results/pcured_rg_loop.md (row-global PCuReD); a loop depends on its task alone, so
  those stages would give the same runs again. Checked here: two of their tuning loops are
  rerun; the MVM's must give the stored Strehl to 1e-12 (bit for bit; the table's MVM runs
  of the two earlier files are also bit-identical to each other), fine2's to 1e-3 (its C++
  model had rounding-level changes since: 0.89265 against the stored 0.89244);
- per-r0 gains at 13.9 cm for all four, and the fine2 per-r0 grid at 15.7 cm grown one
  step past its lower edge (it stopped at 0.25 after one expansion);
- the table at 13.9 cm (a per-r0 row equal to its tuned row in every parameter is the same
  loop: copied, not rerun), merged with the 15.7 and 9.7 cm rows of the two files;
- then ``--grow OUTPUT_DIR``: a per-r0 optimum still on its grid's lower edge (fine2 at
  13.9 cm: 0.25 after the one expansion) grows one step at a time until interior, and its
  table row is rerun if it moved (:func:`grow`).
"""

import json
import pathlib
import re
import sys
import time

from fwfs_rt.cluster import Sweep
from fwfs_rt.sim.e2e import E2EConfig, _grown, _Loops, per_r0

from e2e_model2x import BANDS, ROW     # this script's directory is on sys.path
from e2e_model2x_stages import (check_stored, config_from, finish, loop_settings, named, per_band, retune_gains,
                                spec_maker, table_stage)

HERE = pathlib.Path(__file__).resolve().parent
R0_NEW = 0.139
RG = "pcured-rg"


def _load():
    prev = json.loads((HERE / "e2e_model2x_R.json").read_text())
    md = (HERE / "pcured_rg_loop.md").read_text()
    rg_tuned = json.loads(re.search(r"tuned: `(.*)`", md).group(1))["R"][RG]
    import csv

    rg_runs = []
    for r in csv.DictReader(open(HERE / "pcured_rg_loop.csv")):
        if r["reconstructor"].startswith(RG):
            rg_runs.append(dict(band=r["band"], r0=float(r["r0"]), reconstructor=r["reconstructor"],
                                seed=int(r["seed"]), calibration=r["calibration"], model=r["model"],
                                gain=float(r["gain"]), regularisation=float(r["regularisation"]),
                                prior=float(r["prior"]), iterations=int(r["iterations"]),
                                strehl=float(r["strehl"]), marechal=float(r["marechal"]),
                                residual_rms=float(r["residual_rms"]), open_loop_rms=float(r["open_loop_rms"])))
    return prev, rg_tuned, rg_runs


def main(out: str) -> None:
    prev, rg_tuned, rg_runs = _load()
    pc = prev["config"]
    cfg = E2EConfig(bands=("R",), r0s=(0.157, R0_NEW, 0.097), reconstructors=("mvm", "mvm+nope", "mvm-og", RG),
                    models=("fine2",), model_calibrated=(), seeds=tuple(pc["seeds"]), tuning_seed=pc["tuning_seed"],
                    tuning_r0=pc["tuning_r0"], steps=pc["steps"], settle=pc["settle"],
                    tuning_steps=pc["tuning_steps"], tuning_settle=pc["tuning_settle"],
                    gains=tuple(pc["gains"]), r0_gains=tuple(pc["r0_gains"]),
                    retune_per_r0=tuple(pc["retune_per_r0"]) + (RG,), regularisations=tuple(pc["regularisations"]),
                    priors=tuple(pc["priors"]), expansions=pc["expansions"], workers=2)
    assert tuple(BANDS["R"]["r0_gains"]) == cfg.r0_gains, "e2e_model2x.py changed since e2e_model2x_R.json"
    tuned = {"R": dict(prev["tuned"]["R"], **{RG: rg_tuned})}
    gain_per_r0, edges_per_r0 = per_band(prev["gain_per_r0"], "R"), per_band(prev["edges_per_r0"], "R")
    gain_per_r0[RG] = {"R": {0.157: rg_tuned["gain"], 0.097: rg_tuned["gain"]}}   # pcured_rg_loop.md: 1 and 1
    edges_per_r0[RG] = {"R": {0.157: False, 0.097: False}}
    base, tune = loop_settings(cfg)
    spec_base = spec_maker(tuned, "R", tune, cfg.iterations["R"])

    seconds, new_tuning = {}, []
    executor = _Loops(Sweep(cfg.workers), cfg.telescope, cfg.calibration_cache)
    try:
        # 0. reproducibility of the stored tuning (two of its loops): the MVM's loop is the
        # same bits; fine2's C++ model has had rounding-level changes since (command_prior.hpp,
        # the FineNope guards), which a 220-step closed loop amplifies to a few 1e-4 of
        # Strehl: accepted below 1e-3, under the 1.1e-3 between the stored optimum (0.25) and
        # its neighbour (0.2), and reported
        t0 = time.perf_counter()
        checks = [(dict(spec_base(ROW, 0.157), gain=0.25), 1e-3), (dict(spec_base("mvm", 0.157), gain=0.7), 1e-12)]
        new_tuning += check_stored(executor, prev["tuning_runs"], checks, "e2e_model2x.py")
        seconds["check"] = time.perf_counter() - t0

        # 1. per-r0 gains at 13.9 cm (all four), grown past an edge as run_e2e does
        t0 = time.perf_counter()
        new_tuning += retune_gains(executor, cfg, "R", ("mvm", "mvm-og", RG, ROW), R0_NEW, spec_base,
                                   gain_per_r0, edges_per_r0)
        seconds["tuning per r0 at 13.9 cm"] = time.perf_counter() - t0

        # 2. the fine2 per-r0 grid at 15.7 cm: its lower edge grown (one step, more while still best)
        t0 = time.perf_counter()
        old = [r for r in prev["tuning_runs"] if r["reconstructor"] == ROW and r.get("per_r0") and r["r0"] == 0.157]
        gains = sorted(r["gain"] for r in old)
        runs15 = list(old)
        for _ in range(3):
            best = max(runs15, key=lambda r: r["strehl"])
            if best["gain"] != gains[0]:
                break
            g = _grown("gain", gains, -1)
            r = executor.map([dict(spec_base(ROW, 0.157), gain=g)], True, f"fine2 per-r0 gain at 15.7 cm: {g}")[0]
            new_tuning.append(r)
            runs15.append(r)
            gains.insert(0, g)
        best = max(runs15, key=lambda r: r["strehl"])
        gain_per_r0[ROW]["R"][0.157] = best["gain"]
        edges_per_r0[ROW]["R"][0.157] = best["gain"] in (gains[0], gains[-1])
        seconds["fine2 per-r0 gain at 15.7 cm"] = time.perf_counter() - t0

        # 3. the table at 13.9 cm (and the fine2 per-r0 row at 15.7 cm if its gain moved)
        moved15 = gain_per_r0[ROW]["R"][0.157] != prev["gain_per_r0"][ROW]["R"]["0.157"]

        def fine2_at_15(name, t):   # the fine2 per-r0 row at 15.7 cm again where its gain moved
            if name == ROW and moved15:
                return [dict(t, r0=0.157, name=per_r0(name), gain=gain_per_r0[ROW]["R"][0.157])]
            return []

        runs, n_table = table_stage(executor, cfg, "R", R0_NEW, ("mvm", ROW, "mvm-og", RG), tuned, gain_per_r0,
                                    seconds, fine2_at_15)
    finally:
        executor.close()
    named(new_tuning, table=False)
    moved = {(r["r0"], r["reconstructor"]) for r in runs}
    merged = [r for r in prev["runs"] + rg_runs if (r["r0"], r["reconstructor"]) not in moved] + runs
    seconds["loops run"] = len(new_tuning) + n_table
    finish(cfg, tuned, gain_per_r0, edges_per_r0, merged, prev["tuning_runs"] + new_tuning, seconds, out)


def grow(out: str, rounds: int = 3) -> None:
    """``--grow OUTPUT_DIR``: a per-r0 gain still on its grid's lower edge in OUTPUT_DIR's
    e2e.json (the 13.9 cm grids grow once, as e2e_model2x.py's) grows further, one step
    at a time on the tuning seed while the edge is still best (up to `rounds` steps); if
    the chosen gain moves, that row's table loops are rerun; the outputs are rewritten."""
    d = pathlib.Path(out)
    res = json.loads((d / "e2e.json").read_text())
    cfg = config_from(res["config"])
    tuned = res["tuned"]
    gain_per_r0, edges_per_r0 = per_band(res["gain_per_r0"], "R"), per_band(res["edges_per_r0"], "R")
    base, tune = loop_settings(cfg)
    spec_base = spec_maker(tuned, "R", tune, cfg.iterations["R"])
    tuning_runs, runs = list(res["tuning_runs"]), list(res["runs"])
    executor = _Loops(Sweep(cfg.workers), cfg.telescope, cfg.calibration_cache)
    t0 = time.perf_counter()
    grown = 0
    try:
        for name, bands in edges_per_r0.items():
            for r0, edge in bands["R"].items():
                if not edge:
                    continue
                kind, model = ("mvm+nope", "fine2") if name == ROW else (name, "detector")
                b = spec_base(name, r0)
                mine = [r for r in tuning_runs if r["reconstructor"] == name and r.get("per_r0") and r["r0"] == r0]
                gains = sorted(r["gain"] for r in mine)
                best = max(mine, key=lambda r: r["strehl"])
                if best["gain"] == gains[-1]:
                    raise SystemExit(f"{name} at {r0}: on the upper edge; this step grows lower edges only")
                for _ in range(rounds):
                    if best["gain"] != gains[0]:
                        break
                    g = _grown("gain", gains, -1)
                    r = executor.map([dict(b, gain=g)], True, f"{name} per-r0 gain at {r0 * 100:.1f} cm: {g}")[0]
                    r["reconstructor"] = r.pop("name")
                    tuning_runs.append(r)
                    mine.append(r)
                    gains.insert(0, g)
                    grown += 1
                    best = max(mine, key=lambda r: r["strehl"])
                edges_per_r0[name]["R"][r0] = best["gain"] in (gains[0], gains[-1])
                if best["gain"] != gain_per_r0[name]["R"][r0]:
                    gain_per_r0[name]["R"][r0] = best["gain"]
                    pt = {k: v for k, v in tuned["R"][name].items() if k != "edge"}
                    tasks = [dict(base, steps=cfg.steps, settle=cfg.settle, band="R", r0=r0, seed=seed,
                                  reconstructor=kind, model=model, name=per_r0(name), **dict(pt, gain=best["gain"]))
                             for seed in cfg.seeds]
                    new = executor.map(tasks, True, "table")
                    for r in new:
                        r["reconstructor"] = r.pop("name")
                    runs = [r for r in runs if not (r["r0"] == r0 and r["reconstructor"] == per_r0(name))] + new
    finally:
        executor.close()
    seconds = dict(res["seconds"], grow=time.perf_counter() - t0)
    seconds["loops run"] = seconds.get("loops run", 0) + grown
    finish(cfg, tuned, gain_per_r0, edges_per_r0, runs, tuning_runs, seconds, out)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--grow":
        grow(sys.argv[2])
    elif len(sys.argv) == 2:
        main(sys.argv[1])
    else:
        sys.exit("usage: python docs/results/e2e_model2x_139.py OUTPUT_DIR; then ... --grow OUTPUT_DIR")
