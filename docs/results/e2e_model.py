"""NOPE on the calibrated real-time model against the fair baselines (README, "NOPE's
calibrated model"; docs/spec.md section 4.10): ``python docs/results/e2e_model.py R|K
OUTPUT_DIR`` writes e2e.* for that sensing band. Instrument calibration, 2 table seeds,
300-step loops, tuning on seed 0 at 15.7 cm as docs/results/e2e_fair.py: the MVM (its gain
also retuned at every r0 in R band) and MVM+NOPE on the calibrated model, tuned alike."""

import json
import sys
import time

from fwfs_rt.sim.e2e import E2EConfig, run_e2e, write_outputs

CAL = "mvm+nope (calibrated model)"
#: What differs between the two bands' runs (reduced to fit a shared 2-core machine: the
#: detector-model NOPE and mvm-og rows of the same seeds and loops are in
#: docs/results/e2e_fair_{R,K}.*).
BANDS = {
    "R": dict(r0s=(0.157, 0.097), retune_per_r0=("mvm",), gains=(0.2, 0.35, 0.5),
              r0_gains=(0.7, 1.0, 1.4), regularisations=(3e-2,), workers=2),
    "K": dict(r0s=(0.157,), retune_per_r0=(), gains=(0.3, 0.45, 0.6), r0_gains=(0.3, 0.45, 0.6),
              regularisations=(1e-2,), workers=1),
}

if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in BANDS:
        sys.exit("usage: python docs/results/e2e_model.py R|K OUTPUT_DIR")
    band, out = sys.argv[1], sys.argv[2]
    cfg = E2EConfig(bands=(band,), seeds=(1, 2), tuning_seed=0, tuning_r0=0.157,
                    reconstructors=("mvm", "mvm+nope"), models=("calibrated",), model_calibrated=(),
                    steps=300, settle=100, tuning_steps=220, tuning_settle=100, priors=(0.1,),
                    expansions=1, **BANDS[band])
    t0 = time.time()
    res = run_e2e(cfg, progress=True)
    write_outputs(res, out)
    print(res.table())
    print("tuned:", json.dumps(res.tuned))
    print(f"wall {time.time() - t0:.0f} s")
