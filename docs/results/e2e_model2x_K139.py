"""The K-band rows of the 2x phase-grid model (``--model fine2``) at 13.9 cm:
``python docs/results/e2e_model2x_K139.py OUTPUT_DIR`` writes e2e.* there (committed as
docs/results/e2e_model2x_K139.*).

The procedure of ``e2e_model2x.py K`` (instrument calibration, tuning on seed 0 at 15.7 cm,
table seeds 1 and 2 paired, 300-step loops), extended as the R-band run is
(docs/results/e2e_model2x_139.py): the tuned values at 15.7 cm are read from
docs/results/e2e_model2x_K.json (checked: its MVM tuning loop at gain 0.84 is rerun and
must give the stored Strehl bit for bit); at 13.9 cm every reconstructor's gain is retuned
on seed 0 over the K grid grown past an edge (two expansions, as that run); the table at
13.9 cm runs each reconstructor at its 15.7 cm gain and at its 13.9 cm gain (one loop
where they are equal). At 15.7 cm, the tuning r0, the per-r0 rows are the tuned rows (the
same grid on the same seed: the same optimum).
"""

import json
import pathlib
import sys
import time

from fwfs_rt.cluster import Sweep
from fwfs_rt.sim.e2e import E2EConfig, E2EResult, _Loops, per_r0, write_outputs

from e2e_model2x import BANDS, ROW     # this script's directory is on sys.path
from e2e_model2x_stages import loop_settings, named, retune_gains, run_unique, spec_maker, table_tasks

HERE = pathlib.Path(__file__).resolve().parent
R0_NEW = 0.139
NAMES = ("mvm", ROW, "mvm-og")


def main(out: str) -> None:
    prev = json.loads((HERE / "e2e_model2x_K.json").read_text())
    pc = prev["config"]
    assert tuple(BANDS["K"]["r0_gains"]) == tuple(pc["r0_gains"]), "e2e_model2x.py changed since e2e_model2x_K.json"
    cfg = E2EConfig(bands=("K",), r0s=(0.157, R0_NEW), reconstructors=("mvm", "mvm+nope", "mvm-og"),
                    models=("fine2",), model_calibrated=(), seeds=tuple(pc["seeds"]), tuning_seed=pc["tuning_seed"],
                    tuning_r0=pc["tuning_r0"], steps=pc["steps"], settle=pc["settle"],
                    tuning_steps=pc["tuning_steps"], tuning_settle=pc["tuning_settle"],
                    gains=tuple(pc["gains"]), r0_gains=tuple(pc["r0_gains"]), retune_per_r0=NAMES,
                    regularisations=tuple(pc["regularisations"]), priors=tuple(pc["priors"]),
                    expansions=pc["expansions"], workers=2)
    tuned = prev["tuned"]
    it = cfg.iterations["K"]
    gain_per_r0 = {k: {"K": {0.157: tuned["K"][k]["gain"]}} for k in NAMES}
    edges_per_r0 = {k: {"K": {0.157: bool(tuned["K"][k]["edge"] and "gain" in tuned["K"][k]["edge"])}} for k in NAMES}
    base, tune = loop_settings(cfg)
    spec_base = spec_maker(tuned, "K", tune, it)

    seconds, new_tuning = {}, []
    executor = _Loops(Sweep(cfg.workers), cfg.telescope, cfg.calibration_cache)
    try:
        t0 = time.perf_counter()
        want = [r["strehl"] for r in prev["tuning_runs"] if r["reconstructor"] == "mvm" and r["gain"] == 0.84][0]
        r = executor.map([dict(spec_base("mvm", 0.157), gain=0.84)], True, "check: a stored tuning loop")[0]
        print(f"check mvm gain 0.84: {r['strehl']!r} stored {want!r}")
        if abs(r["strehl"] - want) > 1e-12:
            raise SystemExit("the stored tuning does not reproduce with this code: rerun e2e_model2x.py K instead")
        new_tuning.append(r)
        seconds["check"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        new_tuning += retune_gains(executor, cfg, "K", NAMES, R0_NEW, spec_base, gain_per_r0, edges_per_r0)
        seconds["tuning per r0 at 13.9 cm"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        table = dict(base, steps=cfg.steps, settle=cfg.settle)
        runs, n_table = run_unique(executor, table_tasks(table, "K", R0_NEW, cfg.seeds, NAMES, tuned, gain_per_r0))
        seconds["table"] = time.perf_counter() - t0
    finally:
        executor.close()
    named(runs)
    named(new_tuning, table=False)
    old = list(prev["runs"])
    old += [dict(r, reconstructor=per_r0(r["reconstructor"])) for r in prev["runs"]]   # 15.7 cm: the same loops
    seconds["loops run"] = len(new_tuning) + n_table
    res = E2EResult(config=cfg, tuned=tuned, gain_per_r0=gain_per_r0, runs=old + runs, seconds=seconds,
                    tuning_runs=prev["tuning_runs"] + new_tuning, edges_per_r0=edges_per_r0)
    write_outputs(res, out)
    print(res.table())
    print("seconds:", json.dumps(seconds))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python docs/results/e2e_model2x_K139.py OUTPUT_DIR")
    main(sys.argv[1])
