"""NOPE on the 2x phase-grid real-time model (``--model fine2``, docs/spec.md section
4.11) against the fair baselines, R band (README, "The 2x phase-grid model"):
``python docs/results/e2e_model2x.py R OUTPUT_DIR`` writes e2e.* there (committed as
docs/results/e2e_model2x_R.*). The reduced runs of docs/results/e2e_fair.py (instrument
calibration, table seeds 1 and 2, 300-step loops, tuning on seed 0 at 15.7 cm): the MVM,
mvm-og and MVM+NOPE on the 2x model, every one tuned by the same procedure (grids grown
while an optimum is on an edge) and every one's gain also retuned at each r0."""

from e2e_fair import main     # the shared run (this script's directory is on sys.path)

ROW = "mvm+nope (fine2 model)"
#: R band first: the 2x model is an R-band question (docs/spec.md 4.10: the mismatch that
#: grows with the phase's amplitude). K band: issue 14's "no NOPE reconstructor loses more
#: than 0.01 to the best linear one", at the tuning r0 only (so no per-r0 rows); the K
#: grids of e2e_fair.py with its MVM optimum (0.84, reached there by growing) put in the
#: grid, and two expansions (``python docs/results/e2e_model2x.py K OUTPUT_DIR``,
#: committed as docs/results/e2e_model2x_K.*). The R rows at 13.9 cm:
#: docs/results/e2e_model2x_139.py, at 12 cm: e2e_model2x_R120.py; the K rows at 13.9 cm:
#: e2e_model2x_K139.py, at 9.7 cm: e2e_model2x_K97.py (shared stages: e2e_model2x_stages.py).
BANDS = {
    "R": dict(r0s=(0.157, 0.097), retune_per_r0=("mvm", "mvm-og", ROW), gains=(0.2, 0.35, 0.5, 0.7, 1.0),
              r0_gains=(0.35, 0.5, 0.7, 1.0, 1.4), regularisations=(3e-2,), priors=(0.003, 0.01, 0.03)),
    "K": dict(r0s=(0.157,), retune_per_r0=(), gains=(0.3, 0.45, 0.6, 0.84), r0_gains=(0.3, 0.45, 0.6, 0.84),
              regularisations=(1e-2,), priors=(0.003, 0.01, 0.03), expansions=2),
}

if __name__ == "__main__":
    main(BANDS, "e2e_model2x.py", reconstructors=("mvm", "mvm+nope", "mvm-og"), models=("fine2",),
         model_calibrated=(), expansions=1, workers=2)
