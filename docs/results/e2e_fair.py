"""The reduced e2e runs against fair baselines (README, "against fair baselines"):
``python docs/results/e2e_fair.py R|K OUTPUT_DIR`` writes e2e.* for that sensing band
(instrument calibration, 2 seeds, 300-step loops, tuning on seed 0 at 15.7 cm)."""

import json
import sys
import time

from fwfs_rt.sim.e2e import E2EConfig, run_e2e, write_outputs

#: What differs between the two bands' runs.
BANDS = {
    "R": dict(r0s=(0.157, 0.097), model_calibrated=(), retune_per_r0=("mvm", "mvm-og"),
              gains=(0.45, 0.7, 1.0), r0_gains=(0.7, 1.0, 1.4), regularisations=(3e-2,)),
    "K": dict(r0s=(0.157,), model_calibrated=("mvm",), retune_per_r0=(),
              gains=(0.3, 0.45, 0.6), r0_gains=(0.3, 0.45, 0.6), regularisations=(1e-2,)),
}


def main(bands: dict, script: str, **common) -> None:
    """Run the reduced table of ``sys.argv``'s band (`bands[band]` and `common` over the
    shared settings below) and write it to the output directory."""
    if len(sys.argv) != 3 or sys.argv[1] not in bands:
        sys.exit(f"usage: python docs/results/{script} {'|'.join(bands)} OUTPUT_DIR")
    band, out = sys.argv[1], sys.argv[2]
    settings = dict(bands=(band,), seeds=(1, 2), tuning_seed=0, tuning_r0=0.157, steps=300,
                    settle=100, tuning_steps=220, tuning_settle=100, priors=(0.1,))
    cfg = E2EConfig(**{**settings, **common, **bands[band]})
    t0 = time.time()
    res = run_e2e(cfg, progress=True)
    write_outputs(res, out)
    print(res.table())
    print("tuned:", json.dumps(res.tuned))
    print(f"wall {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main(BANDS, "e2e_fair.py", reconstructors=("mvm", "mvm+nope", "mvm-og"), expansions=2, workers=2)
