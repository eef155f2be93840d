"""NOPE on the calibrated real-time model against the fair baselines (README, "NOPE's
calibrated model"; docs/spec.md section 4.10): ``python docs/results/e2e_model.py R|K
OUTPUT_DIR`` writes e2e.* for that sensing band. Instrument calibration, 2 table seeds,
300-step loops, tuning on seed 0 at 15.7 cm as docs/results/e2e_fair.py: the MVM (its gain
also retuned at every r0 in R band) and MVM+NOPE on the calibrated model, tuned alike."""

from e2e_fair import main     # the shared run (this script's directory is on sys.path)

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
    main(BANDS, "e2e_model.py", reconstructors=("mvm", "mvm+nope"), models=("calibrated",),
         model_calibrated=(), expansions=1)
