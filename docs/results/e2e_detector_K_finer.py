"""A side check of docs/results/e2e_detector_K.py, outside its procedure: the
detector-model NOPE's gain between the points of the K grid (1.4x apart) at 13.9 and
9.7 cm, on the tuning seed (0.38, 0.53 at 13.9 cm; 0.25, 0.36 at 9.7 cm; 220 steps), and the
table seeds 1, 2 (300 steps) at the gains given:

    python docs/results/e2e_detector_K_finer.py tune
    python docs/results/e2e_detector_K_finer.py table '[[0.097, 0.36]]'

Every other setting is e2e_detector_K.json's (its config, NOPE's tuned prior, iterations and
regularisation); prints one line per loop: stage, r0, seed, gain, Strehl.
"""

import json
import pathlib
import sys

from fwfs_rt.cluster import Sweep
from fwfs_rt.sim.e2e import _Loops

from e2e_model2x_stages import config_from, loop_settings     # this script's directory is on sys.path

HERE = pathlib.Path(__file__).resolve().parent
FINER = ((0.139, 0.38), (0.139, 0.53), (0.097, 0.25), (0.097, 0.36))


def main(stage: str, pairs=FINER):
    d = json.loads((HERE / "e2e_detector_K.json").read_text())
    cfg = config_from(d["config"])
    base, tune = loop_settings(cfg)
    p = {k: v for k, v in d["tuned"]["K"]["mvm+nope"].items() if k not in ("gain", "edge")}
    nope = dict(band="K", reconstructor="mvm+nope", model="detector", **p)
    if stage == "tune":
        tasks = [dict(tune, r0=r0, gain=g, **nope) for r0, g in pairs]
    else:
        tasks = [dict(base, steps=cfg.steps, settle=cfg.settle, r0=r0, seed=s, gain=g, **nope)
                 for r0, g in pairs for s in cfg.seeds]
    ex = _Loops(Sweep(cfg.workers), cfg.telescope, cfg.calibration_cache)
    try:
        runs = ex.map(tasks, False, stage)
    finally:
        ex.close()
    for r in runs:
        print(stage, r["r0"], r["seed"], r["gain"], repr(r["strehl"]), flush=True)
    return runs


if __name__ == "__main__":
    if len(sys.argv) == 2 and sys.argv[1] == "tune":
        main("tune")
    elif len(sys.argv) == 3 and sys.argv[1] == "table":
        main("table", [tuple(x) for x in json.loads(sys.argv[2])])
    else:
        sys.exit("usage: python docs/results/e2e_detector_K_finer.py tune | table '[[r0, gain], ...]'")
