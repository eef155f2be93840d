"""The detector-model MVM+NOPE (the default ``mvm+nope``, NOPE on the detector-sampled
model) in K band at 15.7, 13.9 and 9.7 cm against the instrument-calibrated MVM:
``python docs/results/e2e_detector_K.py OUTPUT_DIR`` writes e2e.* there (committed as
docs/results/e2e_detector_K.*).

The procedure of the 2x-model K rows (docs/results/e2e_model2x_K139.py, e2e_model2x_K97.py;
:func:`e2e_model2x_stages.add_row`):

- the MVM rows are the stored ones of docs/results/e2e_model2x_K97.json (the same seeds,
  steps and settings: seeds 1 and 2 paired, 300-step loops, instrument calibration, its
  gain 0.84 tuned at 15.7 cm and retuned at 13.9 and 9.7 cm, 0.84 at both), checked by
  rerunning its 9.7 cm tuning loop at gain 0.84, which must give the stored Strehl bit for
  bit;
- NOPE's settings are those the detector-model tuning at 15.7 cm chose
  (docs/results/e2e_fair_K.json: gain 0.45, prior 0.1, 5 iterations, regularisation 0.01
  of its MVM seed); its gain is retuned at 13.9 and 9.7 cm on seed 0 (220-step loops) over
  the K grid around 0.45 (0.3, 0.45, 0.6), grown by 1.4x while the optimum sits on an edge
  (up to 4 steps); its table rows at 0.45 and at the per-r0 gain.
"""

import json
import pathlib
import sys

from e2e_model2x_stages import add_row     # this script's directory is on sys.path

HERE = pathlib.Path(__file__).resolve().parent
GRIDS = {"mvm+nope": (0.3, 0.45, 0.6)}
CHECK = dict(name="mvm", r0=0.097, gain=0.84)


def main(out: str, executor=None):
    """The run (`executor`: the loops' executor, default a local Sweep of 2 workers)."""
    tuned_row = json.loads((HERE / "e2e_fair_K.json").read_text())["tuned"]["K"]["mvm+nope"]
    return add_row("e2e_model2x_K97.json", "K", "mvm+nope", tuned_row, ("mvm",), GRIDS, 4, CHECK, out,
                   executor=executor)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python docs/results/e2e_detector_K.py OUTPUT_DIR")
    main(sys.argv[1])
