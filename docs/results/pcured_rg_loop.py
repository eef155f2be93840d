"""Row-global PCuReD (``pcured-rg``, unmodulated pyramid) in closed loop against the
instrument-calibrated MVM: a reduced fair run (README, "PCuReD, unmodulated, in closed
loop").

``python docs/results/pcured_rg_loop.py OUTPUT_DIR`` runs the e2e experiment
(:func:`fwfs_rt.sim.e2e.run_e2e`) on the scaled default telescope (8 m, 16 x 16, the
4-sided unmodulated pyramid of the loop's default sensor), R-band sensing, r0 = 15.7 and
9.7 cm, both reconstructors calibrated on the instrument (the MVM's interaction matrix
and reference, and PCuReD's row-global operators and reference slopes, from the truth
sensor's push-pull and flat frames through the loop's mirror), each tuned on seed 0 at
15.7 cm over a gain grid that grows past an edge (the MVM also over its regularisation),
and each also retuned in gain at every r0 (rows "(per-r0 gain)", the tuning seed again),
then 2 paired seeds (1, 2) of 300-step loops; and writes pcured_rg_loop.{md,csv,png}
there (the table, every loop, the figure).
"""

import json
import pathlib
import shutil
import sys
import time

from fwfs_rt.sim.e2e import E2EConfig, run_e2e, write_outputs


def main(out: str) -> None:
    cfg = E2EConfig(bands=("R",), r0s=(0.157, 0.097), reconstructors=("mvm", "pcured-rg"),
                    model_calibrated=(), retune_per_r0=("mvm", "pcured-rg"), seeds=(1, 2), tuning_seed=0,
                    tuning_r0=0.157, steps=300, settle=100, tuning_steps=220, tuning_settle=100,
                    gains=(0.45, 0.7, 1.0), r0_gains=(0.7, 1.0, 1.4), regularisations=(3e-2,), priors=(0.1,),
                    expansions=2, workers=2)
    t0 = time.time()
    res = run_e2e(cfg, progress=True)
    wall = time.time() - t0
    d = pathlib.Path(out)
    tmp = d / "e2e_raw"
    write_outputs(res, tmp)
    shutil.copy(tmp / "e2e.png", d / "pcured_rg_loop.png")
    shutil.copy(tmp / "e2e.csv", d / "pcured_rg_loop.csv")
    head = ("# Row-global PCuReD in closed loop (unmodulated pyramid, R-band sensing)\n\n"
            "`python docs/results/pcured_rg_loop.py docs/results` (this file's settings: "
            "8 m, 16 x 16, 4-sided unmodulated pyramid, instrument calibration for both, tuned on "
            "seed 0 at 15.7 cm and retuned in gain at each r0, seeds 1 and 2, 300-step loops, Strehl at 2.2 um). "
            f"Wall time {wall:.0f} s on 2 workers.\n\n")
    (d / "pcured_rg_loop.md").write_text(head + res.table() + "\n\ntuned: `" + json.dumps(res.tuned) + "`\n")
    shutil.rmtree(tmp)
    print(res.table())
    print("tuned:", json.dumps(res.tuned))
    print(f"wall {wall:.0f} s")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python docs/results/pcured_rg_loop.py OUTPUT_DIR")
    main(sys.argv[1])
