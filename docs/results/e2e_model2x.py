"""NOPE on the 2x phase-grid real-time model (``--model fine2``, docs/spec.md section
4.11) against the fair baselines, R band (README, "The 2x phase-grid model"):
``python docs/results/e2e_model2x.py R OUTPUT_DIR`` writes e2e.* there (committed as
docs/results/e2e_model2x_R.*). The reduced runs of docs/results/e2e_fair.py (instrument
calibration, table seeds 1 and 2, 300-step loops, tuning on seed 0 at 15.7 cm): the MVM,
mvm-og and MVM+NOPE on the 2x model, every one tuned by the same procedure (grids grown
while an optimum is on an edge) and every one's gain also retuned at each r0."""

from e2e_fair import main     # the shared run (this script's directory is on sys.path)

ROW = "mvm+nope (fine2 model)"
#: One band: the 2x model is an R-band question (docs/spec.md 4.10: the mismatch that
#: grows with the phase's amplitude).
BANDS = {
    "R": dict(r0s=(0.157, 0.097), retune_per_r0=("mvm", "mvm-og", ROW), gains=(0.2, 0.35, 0.5, 0.7, 1.0),
              r0_gains=(0.35, 0.5, 0.7, 1.0, 1.4), regularisations=(3e-2,), priors=(0.003, 0.01, 0.03)),
}

if __name__ == "__main__":
    main(BANDS, "e2e_model2x.py", reconstructors=("mvm", "mvm+nope", "mvm-og"), models=("fine2",),
         model_calibrated=(), expansions=1, workers=2)
