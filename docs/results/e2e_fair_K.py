import json, time, sys
from fwfs_rt.sim.e2e import E2EConfig, run_e2e, write_outputs

if __name__ == "__main__":
    cfg = E2EConfig(bands=("K",), r0s=(0.157,), seeds=(1, 2), tuning_seed=0, tuning_r0=0.157,
                    reconstructors=("mvm", "mvm+nope", "mvm-og"), model_calibrated=("mvm",),
                    retune_per_r0=(), steps=300, settle=100, tuning_steps=220, tuning_settle=100,
                    gains=(0.3, 0.45, 0.6), r0_gains=(0.3, 0.45, 0.6), regularisations=(1e-2,), priors=(0.1,),
                    expansions=2, workers=2)
    t0 = time.time()
    res = run_e2e(cfg, progress=True)
    paths = write_outputs(res, sys.argv[1])
    print(res.table()); print("tuned:", json.dumps(res.tuned)); print("wall", time.time() - t0)
    print({k: v for k, v in res.seconds.items() if k != "per step"})
