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
from fwfs_rt.sim.e2e import E2EConfig, _Loops, per_r0

from e2e_model2x import BANDS, ROW     # this script's directory is on sys.path
from e2e_model2x_stages import check_stored, finish, loop_settings, named, retune_gains, spec_maker, table_stage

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
    spec_base = spec_maker(tuned, "K", loop_settings(cfg)[1], it)

    seconds, new_tuning = {}, []
    executor = _Loops(Sweep(cfg.workers), cfg.telescope, cfg.calibration_cache)
    try:
        t0 = time.perf_counter()
        check = dict(spec_base("mvm", 0.157), gain=0.84)
        new_tuning += check_stored(executor, prev["tuning_runs"], [(check, 1e-12)], "e2e_model2x.py K")
        seconds["check"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        new_tuning += retune_gains(executor, cfg, "K", NAMES, R0_NEW, spec_base, gain_per_r0, edges_per_r0)
        seconds["tuning per r0 at 13.9 cm"] = time.perf_counter() - t0

        runs, n_table = table_stage(executor, cfg, "K", R0_NEW, NAMES, tuned, gain_per_r0, seconds)
    finally:
        executor.close()
    named(new_tuning, table=False)
    old = list(prev["runs"])
    old += [dict(r, reconstructor=per_r0(r["reconstructor"])) for r in prev["runs"]]   # 15.7 cm: the same loops
    seconds["loops run"] = len(new_tuning) + n_table
    finish(cfg, tuned, gain_per_r0, edges_per_r0, old + runs, prev["tuning_runs"] + new_tuning, seconds, out)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python docs/results/e2e_model2x_K139.py OUTPUT_DIR")
    main(sys.argv[1])
