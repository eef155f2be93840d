"""The R-band rows of the 2x phase-grid model (``--model fine2``) at 12 cm, between the
table's 13.9 and 9.7 cm: ``python docs/results/e2e_model2x_R120.py OUTPUT_DIR`` writes e2e.*
there (committed as docs/results/e2e_model2x_R120.*).

The procedure of docs/results/e2e_model2x_139.py (:func:`e2e_model2x_stages.add_r0`): the
stored table docs/results/e2e_model2x_R139.json (15.7, 13.9, 9.7 cm; its tuning at 15.7 cm
reused, checked by rerunning its MVM tuning loop at gain 0.7 bit for bit), every
reconstructor's gain retuned at 12 cm on seed 0, table seeds 1 and 2 paired, 300-step loops.

The gain grids: three points of the grid family the earlier rows were tuned on (0.35, 0.5,
0.7, 1.0, 1.4 and its 1.4x expansions), centred on each reconstructor's optima at 13.9 and
9.7 cm (MVM 1.0 / 1.4, mvm-og 0.5 / 0.35, fine2 0.25 / 0.35, pcured-rg 1.0 / 1.0), grown
while the optimum sits on an edge (up to 4 steps): the five-point grid of the 13.9 cm run
costs two loops more per reconstructor on this 2-core machine, outside the optimum's
neighbourhood.
"""

import sys

from e2e_model2x import ROW     # this script's directory is on sys.path
from e2e_model2x_stages import add_r0

GRIDS = {"mvm": (0.7, 1.0, 1.4), "mvm-og": (0.35, 0.5, 0.7), ROW: (0.25, 0.35, 0.5), "pcured-rg": (0.7, 1.0, 1.4)}


def main(out: str, executor=None):
    """The run (`executor`: the loops' executor, default a local Sweep of 2 workers)."""
    return add_r0("e2e_model2x_R139.json", "R", 0.12, ("mvm", ROW, "mvm-og", "pcured-rg"), GRIDS, 4, out,
                  executor=executor)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python docs/results/e2e_model2x_R120.py OUTPUT_DIR")
    main(sys.argv[1])
