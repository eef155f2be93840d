"""NOPE on the sub-pixel phase model (``--model subpixel``, docs/spec.md section 4.12) in
K band at 15.7, 13.9 and 9.7 cm against the instrument-calibrated MVM (issue 14's K-band
target): ``python docs/results/e2e_subpixel_K.py OUTPUT_DIR`` writes e2e.* and e2e_subpixel_K.md (the
table, then every tuning loop) there (committed as docs/results/e2e_subpixel_K.json and
.md); ``--md OUTPUT_DIR`` writes that .md again from the e2e.json there.
``--side GAIN PRIOR`` (a side check outside the procedure) runs the table's seeds at every
r0 at that gain and prior (the other settings the table's) and prints one line per loop:
r0, seed, gain, prior, Strehl, and its difference to the stored MVM row.

The subpixel model's loops run on the C++ core's float32 form, as the real-time pipeline
runs it (``fwfs_rt.sim.loop.SUBPIXEL_DTYPE = "float32"``, set in each worker by
:func:`e2e_subpixel_R._one`). The procedure is that of the 2x-model K rows
(:func:`e2e_model2x_stages.add_row`, as docs/results/e2e_detector_K.py), with the one
stage add_row takes as given run here first:

0. tuning at 15.7 cm (the tuning r0) on seed 0, 220-step loops: gain and prior together
   over the K grid (gain 0.45, 0.6, 0.84; prior 0.003, 0.01, 0.03, the stored config's),
   grown past an edge (x1.4 in gain, x3 in prior) as run_e2e does, up to EXPANSIONS = 6
   times (the stored config's 2 left both on an edge, the prior rising: measured);
   5 iterations (the K band's), the MVM seed's regularisation 0.01;
1. the MVM rows are the stored ones of docs/results/e2e_model2x_K97.json (seeds 1 and 2
   paired, 300-step loops, gain 0.84 at every r0), checked by rerunning its 9.7 cm MVM
   tuning loop at 0.84, which must give the stored Strehl bit for bit;
2. the gain retuned at 13.9 and 9.7 cm on seed 0 over three points of the K gain family
   (0.153, 0.214, 0.3, 0.45, 0.6, 0.84, 1.18) around the 15.7 cm gain, grown while the
   optimum sits on an edge (up to 4 steps);
3. the table: seeds 1 and 2 at every r0, at the 15.7 cm gain and at the per-r0 gain.

The loops run on a fork pool of 2 workers (each distinct loop once, BLAS single-threaded
as in a Sweep's workers).
"""

import functools
import json
import pathlib
import sys
import time
from multiprocessing import get_context

from fwfs_rt.cluster import _single_threaded
from fwfs_rt.sim.e2e import _tune
from fwfs_rt.sim.loop import Telescope

# this script's directory is on sys.path
from e2e_model2x_stages import RESULT_KEYS, _key, add_row, config_from, loop_settings, spec_maker
from e2e_subpixel_R import _one

HERE = pathlib.Path(__file__).resolve().parent
STORED = "e2e_model2x_K97.json"
ROW = "mvm+nope (subpixel model)"
PRECISION = "float32"
#: The K gain grid (0.3, 0.45, 0.6, 0.84) and its x1.4 expansions as _tune rounds them.
FAMILY = (0.153, 0.214, 0.3, 0.45, 0.6, 0.84, 1.18, 1.65)
TUNE_GAINS = (0.45, 0.6, 0.84)
CHECK = dict(name="mvm", r0=0.097, gain=0.84)
EXPANSIONS = 6


class PoolLoops:
    """An executor of add_row's form (``map(tasks, progress, label)``, ``close()``): the loops
    on a fork pool of `workers` processes, each running :func:`e2e_subpixel_R._one` (the
    subpixel model in `precision`, the default Telescope) with BLAS single-threaded;
    each distinct loop (:func:`e2e_model2x_stages._key`) runs once, later asks reuse it
    (and the runs given to :meth:`preload`), except a map whose label starts with "check",
    which always runs its loops. ``close()`` waits for `keep_open` to be False (so one pool
    serves several stages). ``ran``: the loops run here."""

    def __init__(self, workers: int, precision: str):
        self.pool = get_context("fork").Pool(workers)
        self.fn = functools.partial(_single_threaded, functools.partial(_one, precision=precision))
        self.done, self.keep_open, self.ran = {}, True, 0

    def preload(self, runs) -> None:
        """Reuse `runs` (results of earlier runs of this script: a loop depends on its task alone)."""
        for r in runs:
            self.done.setdefault(_key({k: v for k, v in r.items() if k not in RESULT_KEYS}), r)

    def map(self, tasks, progress, label) -> list:
        new = {}
        for t in tasks:
            if _key(t) not in self.done or label.startswith("check"):
                new.setdefault(_key(t), t)
        t0 = time.perf_counter()
        for i, (k, r) in enumerate(zip(new, self.pool.imap(self.fn, list(new.values())))):
            self.done[k] = r
            self.ran += 1
            print(f"{label}: {i + 1}/{len(new)} r0 {r['r0']} seed {r['seed']} {r.get('name', r['reconstructor'])} "
                  f"gain {r['gain']} prior {r.get('prior')} it {r.get('iterations')}: {r['strehl']!r} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
        out = []
        for t in tasks:
            r = {k: v for k, v in self.done[_key(t)].items() if k not in ("name", "per_r0")}
            out.append(dict(r, **{k: t[k] for k in ("name", "per_r0") if k in t}))
        return out

    def close(self) -> None:
        if not self.keep_open:
            self.pool.close()
            self.pool.join()


def around(gain: float) -> tuple:
    """Three points of FAMILY around `gain` (its neighbours)."""
    i = FAMILY.index(gain)
    return FAMILY[max(i - 1, 0):i + 2]


def main(out: str):
    prev = json.loads((HERE / STORED).read_text())
    cfg = config_from(prev["config"])
    assert cfg.telescope == Telescope(), "e2e_subpixel_R._one runs the default Telescope"
    it = cfg.iterations["K"]
    seed_row = dict(prior=None, iterations=it, regularisation=0.01)
    _, tune = loop_settings(cfg)
    base = spec_maker({"K": {ROW: seed_row}}, "K", tune, it)(ROW, cfg.tuning_r0)
    base.pop("per_r0")
    spec = dict(band="K", name=ROW, r0=cfg.tuning_r0, base=base,
                grid={"gain": TUNE_GAINS, "prior": tuple(cfg.priors)})
    ex = PoolLoops(2, PRECISION)
    seconds = {}
    try:
        t0 = time.perf_counter()
        tuning = _tune([spec], EXPANSIONS, False, "tuning at 15.7 cm", ex)
        seconds["tuning at 15.7 cm"] = time.perf_counter() - t0
        best = spec["best"]
        tuned_row = dict(gain=best["gain"], prior=best["prior"], iterations=it, regularisation=0.01,
                         edge=spec["edge"])
        print("tuned at 15.7 cm:", tuned_row, "grid:", spec["grid"], flush=True)
        ex.keep_open = False
        res = add_row(STORED, "K", ROW, tuned_row, ("mvm",), {ROW: around(best["gain"])}, 4, CHECK, out,
                      executor=ex, tuning_runs=tuning)
    finally:
        ex.keep_open = False
        ex.close()
    print("seconds:", json.dumps(seconds))
    write_md(out)
    return res


def side(gain: float, prior: float) -> list:
    """The --side check: seeds 1, 2 at every r0 at `gain`, `prior`, paired with the stored MVM."""
    from e2e_model2x_stages import stored_run

    prev = json.loads((HERE / STORED).read_text())
    cfg = config_from(prev["config"])
    base, _ = loop_settings(cfg)
    tasks = [dict(base, steps=cfg.steps, settle=cfg.settle, band="K", r0=r0, seed=seed, reconstructor="mvm+nope",
                  model="subpixel", gain=gain, prior=prior, iterations=cfg.iterations["K"], regularisation=0.01)
             for r0 in cfg.r0s for seed in cfg.seeds]
    ex = PoolLoops(2, PRECISION)
    ex.keep_open = False
    try:
        runs = ex.map(tasks, False, "side")
    finally:
        ex.close()
    for r in runs:
        m = stored_run(prev["runs"], dict(name="mvm (per-r0 gain)", r0=r["r0"], seed=r["seed"]))["strehl"]
        print("side", r["r0"], r["seed"], gain, prior, repr(r["strehl"]), f"{r['strehl'] - m:+.5f}", flush=True)
    return runs


def write_md(out: str) -> None:
    """OUTPUT_DIR/e2e_subpixel_K.md: e2e_table.md, then the subpixel row's tuning loops."""
    out = pathlib.Path(out)
    d = json.loads((out / "e2e.json").read_text())
    tun = [r for r in d["tuning_runs"] if r["reconstructor"].startswith(ROW)]
    at = [r for r in tun if r["r0"] == 0.157]
    gains, priors = sorted({r["gain"] for r in at}), sorted({r["prior"] for r in at})
    cell = {(r["gain"], r["prior"]): r["strehl"] for r in at}
    md = [f"# {ROW}, K band (docs/results/e2e_subpixel_K.py), float32 core", "",
          "Seeds 1 and 2, 300 steps; the MVM rows stored in docs/results/e2e_model2x_K97.json.", "",
          (out / "e2e_table.md").read_text().strip(), "",
          "Tuning at 15.7 cm (seed 0, 220 steps, 5 iterations), Strehl by prior (rows) and gain (columns):", "",
          "| prior | " + " | ".join(f"gain {g}" for g in gains) + " |", "|---|" + "---|" * len(gains)]
    md += [f"| {p} | " + " | ".join(f"{cell[(g, p)]:.5f}" if (g, p) in cell else "" for g in gains) + " |"
           for p in priors]
    md += ["", "Gain retuned at 13.9 and 9.7 cm (seed 0, 220 steps, the 15.7 cm prior):", "",
           "| r0 | gain | prior | Strehl |", "|---|---|---|---|"]
    md += [f"| {r['r0'] * 100:.1f} cm | {r['gain']} | {r['prior']} | {r['strehl']:.5f} |"
           for r in tun if r["r0"] != 0.157]
    mvm = [r for r in d["tuning_runs"] if r["reconstructor"] == "mvm"]
    md += ["", "Check: " + "; ".join(f"the stored MVM tuning loop at {r['r0'] * 100:.1f} cm, gain {r['gain']}, "
                                     f"rerun: {r['strehl']!r}" for r in mvm) + " (bit for bit).", ""]
    (out / "e2e_subpixel_K.md").write_text("\n".join(md))


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--side":
        side(float(sys.argv[2]), float(sys.argv[3]))
    elif len(sys.argv) == 3 and sys.argv[1] == "--md":
        write_md(sys.argv[2])
    elif len(sys.argv) == 2:
        main(sys.argv[1])
    else:
        sys.exit("usage: python docs/results/e2e_subpixel_K.py OUTPUT_DIR | --md OUTPUT_DIR | --side GAIN PRIOR")
