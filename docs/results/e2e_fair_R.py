import json, time, sys
from fwfs_rt.sim.e2e import E2EConfig, run_e2e, write_outputs

if __name__ == "__main__":
    cfg = E2EConfig(bands=("R",), r0s=(0.157, 0.097), seeds=(1, 2), tuning_seed=0, tuning_r0=0.157,
                    reconstructors=("mvm", "mvm+nope", "mvm-og"), model_calibrated=(),
                    retune_per_r0=("mvm", "mvm-og"), steps=300, settle=100, tuning_steps=220, tuning_settle=100,
                    gains=(0.45, 0.7, 1.0), r0_gains=(0.7, 1.0, 1.4), regularisations=(3e-2,), priors=(0.1,),
                    expansions=2, workers=2)
    t0 = time.time()
    res = run_e2e(cfg, progress=True)
    paths = write_outputs(res, sys.argv[1])
    print(res.table()); print("tuned:", json.dumps(res.tuned)); print("wall", time.time() - t0)
    print({k: v for k, v in res.seconds.items() if k != "per step"})
