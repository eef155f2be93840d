"""The K-band rows of the 2x phase-grid model (``--model fine2``) at 9.7 cm:
``python docs/results/e2e_model2x_K97.py OUTPUT_DIR`` writes e2e.* there (committed as
docs/results/e2e_model2x_K97.*).

The procedure of docs/results/e2e_model2x_K139.py (:func:`e2e_model2x_stages.add_r0`): the
stored table docs/results/e2e_model2x_K139.json (15.7 and 13.9 cm; its tuning at 15.7 cm
reused, checked by rerunning its MVM tuning loop at gain 0.84 bit for bit), every
reconstructor's gain retuned at 9.7 cm on seed 0, table seeds 1 and 2 paired, 300-step
loops, 5 NOPE iterations.

The gain grids: three points of the K grid family (0.3, 0.45, 0.6, 0.84 and its 1.4x
expansions) around each reconstructor's optimum at 15.7 and 13.9 cm (MVM 0.84, fine2 0.6,
mvm-og 0.3), grown while the optimum sits on an edge (up to 4 steps).
"""

import sys

from e2e_model2x import ROW     # this script's directory is on sys.path
from e2e_model2x_stages import add_r0

GRIDS = {"mvm": (0.45, 0.6, 0.84), ROW: (0.45, 0.6, 0.84), "mvm-og": (0.214, 0.3, 0.45)}


def main(out: str, executor=None):
    """The run (`executor`: the loops' executor, default a local Sweep of 2 workers)."""
    return add_r0("e2e_model2x_K139.json", "K", 0.097, ("mvm", ROW, "mvm-og"), GRIDS, 4, out, executor=executor)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python docs/results/e2e_model2x_K97.py OUTPUT_DIR")
    main(sys.argv[1])
