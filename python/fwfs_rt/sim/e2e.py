"""The paper's end-to-end experiment (sec. 4.2, docs/spec.md section 6): long-exposure K-band
Strehl against r0 for K- and R-band sensing, with the MVM, PCuReD, PCuReD+NOPE and
MVM+NOPE, several seeds shared by all reconstructors, and a tuning procedure run on a
seed that the table does not use.

Tuning (per sensing band, at the tuning r0, on the tuning seed, `tuning_steps` long):

1. Linear reconstructors. MVM: every (gain, regularisation) of ``gains x
   regularisations``; PCuReD: every gain. The best long-exposure Strehl wins.
2. NOPE reconstructors, seeded by the tuned linear ones: every (gain, prior) of ``gains
   x priors``. The MVM's gain is also retuned at every r0 over the wider ``r0_gains``
   (its regularisation kept): the row "mvm (per-r0 gain)" of the table, so that a NOPE
   gain is not a gain over a mistuned linear loop (in R band the pyramid's optical gain
   falls with r0, which a larger loop gain may make up for). With ``retune_per_r0``
   naming NOPE reconstructors too (``fwfs-rt e2e --retune-nope``), their gain is then
   retuned at every r0 the same way (their prior kept): rows "... (per-r0 gain)".

The table then runs every (band, r0, reconstructor) on every seed with the tuned
parameters. Paired differences: the same seed's Strehl minus the MVM's, seed by seed
(same turbulence, same noise draws), summarised by mean and range.

Execution: the loops are the work units of a :class:`fwfs_rt.cluster.Sweep`: in this
process (``workers=1``), on a local Dask cluster of `workers` processes, or on an
existing Dask cluster (``run_e2e(..., scheduler=ADDRESS)``). Each process builds one
:class:`LoopSystem` (one calibration) per telescope and one atmosphere per seed (scaled
to each r0: the same realisation), and a loop depends on its task alone, so the table is
the same bit for bit wherever and in whichever order its loops run (tested).
"""

from __future__ import annotations

import csv
import functools
import json
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..cluster import Sweep
from .loop import BANDS, PAPER_RECONSTRUCTORS, RECONSTRUCTORS, LoopSystem, Telescope, closed_loop

__all__ = ["R0S", "E2EConfig", "E2EResult", "run_e2e", "MVM_PER_R0", "per_r0"]

#: The paper's r0 values [m at 500 nm].
R0S = (0.234, 0.178, 0.157, 0.139, 0.097)


def per_r0(kind: str) -> str:
    """The table's name of a reconstructor whose gain is retuned at each r0."""
    return f"{kind} (per-r0 gain)"


#: The table's name of the MVM retuned at each r0.
MVM_PER_R0 = per_r0("mvm")
NOPE_KINDS = tuple(k for k in RECONSTRUCTORS if "+nope" in k)


@dataclass(frozen=True)
class E2EConfig:
    """Everything the experiment depends on (the defaults: the scaled 8 m telescope,
    ~0.5 m pitch as in the paper; about 8 minutes on 2 cores)."""

    telescope: Telescope = field(default_factory=Telescope)
    r0s: tuple = R0S
    bands: tuple = ("K", "R")
    reconstructors: tuple = PAPER_RECONSTRUCTORS
    seeds: tuple = (1, 2, 3)
    tuning_seed: int = 0
    tuning_r0: float = 0.157
    steps: int = 400
    settle: int = 100
    tuning_steps: int = 250
    tuning_settle: int = 80
    gains: tuple = (0.15, 0.2, 0.3, 0.45, 0.6)
    r0_gains: tuple = (0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.2)   # the per-r0 retunes: wider
    retune_per_r0: tuple = ("mvm",)   # reconstructors that also get a row with a per-r0 gain
    regularisations: tuple = (3e-3, 1e-2, 3e-2)
    priors: tuple = (0.1, 0.3, 1.0)
    fine_priors: tuple = (0.0,)     # "mvm+nope-fine": no model error left to regularise
    iterations: dict = field(default_factory=lambda: {"K": 5, "R": 20})
    photons: float = 1e4
    read_noise: float = 1.0
    background: float = 0.000321
    workers: int = 2

    def __post_init__(self):
        for b in self.bands:
            if b not in BANDS:
                raise ValueError(f"bands: expected names from {sorted(BANDS)}, got {b!r}")
            if b not in self.iterations:
                raise ValueError(f"iterations: expected a NOPE iteration count for band {b!r}")
        for k in self.reconstructors:
            if k not in RECONSTRUCTORS:
                raise ValueError(f"reconstructors: expected names from {RECONSTRUCTORS}, got {k!r}")
        if any(k.endswith(("+nope", "+nope-fine")) and k.split("+")[0] not in self.reconstructors
               for k in self.reconstructors):
            raise ValueError("reconstructors: a NOPE reconstructor needs its linear seed in the list")
        if self.tuning_seed in self.seeds:
            raise ValueError(f"tuning_seed: {self.tuning_seed} is also a table seed; expected "
                             f"a seed outside {self.seeds}")
        if not self.seeds or not self.r0s or not self.gains or not self.r0_gains:
            raise ValueError("seeds, r0s, gains, r0_gains: expected at least one value each")
        if not 0 <= self.settle < self.steps or not 0 <= self.tuning_settle < self.tuning_steps:
            raise ValueError("settle: expected 0 <= settle < steps (and the same for tuning)")
        for k in self.retune_per_r0:
            if k not in self.reconstructors:
                raise ValueError(f"retune_per_r0: {k!r} is not among the reconstructors")
        if self.workers < 1:
            raise ValueError(f"workers: expected at least 1, got {self.workers}")

    def to_json(self) -> dict:
        d = asdict(self)
        d["telescope"] = asdict(self.telescope)
        return d


@dataclass
class E2EResult:
    config: E2EConfig
    tuned: dict            # band -> reconstructor -> {"gain": ..., ("regularisation"|"prior"): ...}
    gain_per_r0: dict      # reconstructor -> band -> {r0: gain}
    runs: list             # one dict per table loop: band, r0, reconstructor, seed, strehl, marechal
    seconds: dict          # wall time of each stage; time per step of each part, per reconstructor
    tuning_runs: list = field(default_factory=list)

    def strehl(self, band: str, r0: float, reconstructor: str) -> np.ndarray:
        """The table's Strehls, ordered as ``config.seeds``."""
        by_seed = {r["seed"]: r["strehl"] for r in self.runs
                   if r["band"] == band and r["r0"] == r0 and r["reconstructor"] == reconstructor}
        return np.array([by_seed[s] for s in self.config.seeds])

    def rows(self) -> list[dict]:
        """Summary rows: mean, min, max over seeds, and the paired differences to the MVM
        (``diff_*``) and to the MVM with its gain retuned at that r0 (``diff_r0_*``)."""
        out = []
        for band in self.config.bands:
            for r0 in self.config.r0s:
                has_mvm = "mvm" in self.config.reconstructors
                refs = {"diff": self.strehl(band, r0, "mvm"),
                        "diff_r0": self.strehl(band, r0, MVM_PER_R0)} if has_mvm else {}
                for name in self.names:
                    s = self.strehl(band, r0, name)
                    row = dict(band=band, r0=r0, reconstructor=name, mean=s.mean(), min=s.min(),
                               max=s.max())
                    if not name.startswith("mvm") or "nope" in name:
                        for key, ref in refs.items():
                            d = s - ref
                            row.update({f"{key}_mean": d.mean(), f"{key}_min": d.min(),
                                        f"{key}_max": d.max()})
                    out.append(row)
        return out

    @property
    def names(self) -> list[str]:
        names = []
        for k in self.config.reconstructors:
            names += [k, per_r0(k)] if k in self.config.retune_per_r0 else [k]
        return names

    def table(self) -> str:
        """The summary as a Markdown table."""
        lines = ["| band | r0 [cm] | reconstructor | Strehl mean | min - max | "
                 "paired diff. to MVM: mean | min - max | to MVM (per-r0 gain): mean | min - max |",
                 "|---|---|---|---|---|---|---|---|---|"]
        for r in self.rows():
            cells = []
            for key in ("diff", "diff_r0"):
                cells.append(f"{r[key + '_mean']:+.3f} | {r[key + '_min']:+.3f} - {r[key + '_max']:+.3f}"
                             if key + "_mean" in r else " | ")
            lines.append(f"| {r['band']} | {r['r0'] * 100:.1f} | {r['reconstructor']} | "
                         f"{r['mean']:.3f} | {r['min']:.3f} - {r['max']:.3f} | {cells[0]} | {cells[1]} |")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"config": self.config.to_json(), "tuned": self.tuned,
                "gain_per_r0": {kind: {b: {str(k): v for k, v in d.items()} for b, d in bands.items()}
                                for kind, bands in self.gain_per_r0.items()},
                "rows": self.rows(), "runs": self.runs, "tuning_runs": self.tuning_runs,
                "seconds": self.seconds}


# ---- worker side -----------------------------------------------------------------------
_SYSTEM: LoopSystem | None = None     # this process's calibration (of one telescope)
_ATMOSPHERES: dict = {}               # seed -> its atmosphere at R0S[0], for that system


def _system(telescope: Telescope) -> LoopSystem:
    """This process's LoopSystem for `telescope` (built on first use, kept for the next
    tasks; a new telescope replaces it)."""
    global _SYSTEM
    if _SYSTEM is None or _SYSTEM.telescope != telescope:
        _SYSTEM = None
        _ATMOSPHERES.clear()
        _SYSTEM = LoopSystem(telescope)
    return _SYSTEM


def _run(telescope: Telescope, task: dict) -> dict:
    """One loop (a work unit): the seed's atmosphere (made once per process) at the
    task's r0, on this process's system for `telescope`."""
    system = _system(telescope)
    seed, r0 = task["seed"], task["r0"]
    if seed not in _ATMOSPHERES:
        _ATMOSPHERES[seed] = system.atmosphere(R0S[0], seed=seed)
    kw = {k: task[k] for k in ("gain", "steps", "settle", "photons", "read_noise", "background",
                               "regularisation", "iterations", "prior")}
    res = closed_loop(system, task["reconstructor"], atmosphere=_ATMOSPHERES[seed].copy(r0),
                      sensing=BANDS[task["band"]], seed=seed, **kw)
    tail = res.residual_rms[task["settle"]:]
    return dict(task, strehl=res.strehl, marechal=res.marechal,
                residual_rms=float(np.sqrt(np.mean(tail ** 2))),
                open_loop_rms=float(np.sqrt(np.mean(res.open_loop_rms ** 2))),
                seconds=res.seconds, nope=res.nope)


class _Loops:
    """The experiment's executor: the sweep that runs its loops, on one telescope."""

    def __init__(self, sweep: Sweep, telescope: Telescope):
        self.sweep, self.telescope = sweep, telescope

    def map(self, tasks, progress, label) -> list:
        return self.sweep.map(functools.partial(_run, self.telescope), tasks, progress=progress,
                              label=label, unit="loop")

    def close(self) -> None:
        self.sweep.close()


def _map(tasks, progress, label, executor):
    """The loops of `tasks` (results in task order, wherever they ran)."""
    return executor.map(tasks, progress, label)


def _best(runs, key):
    """The run with the best Strehl (ties: the first, i.e. the smaller parameters), or its
    value of `key`."""
    best = max(runs, key=lambda r: r["strehl"])     # max keeps the first of equals
    return best[key] if key else best


def _pick_per_r0(runs, gain_per_r0) -> None:
    """The best gain of each (reconstructor, band, r0) among per-r0 tuning runs."""
    for kind, bands in gain_per_r0.items():
        for band, by_r0 in bands.items():
            for r0 in {r["r0"] for r in runs}:
                mine = [r for r in runs if r.get("per_r0") and r["reconstructor"] == kind
                        and r["band"] == band and r["r0"] == r0]
                if mine:
                    by_r0[r0] = _best(mine, "gain")


def run_e2e(config: E2EConfig | None = None, progress: bool = False, scheduler=None) -> E2EResult:
    """Tune, then run the table (see the module docstring). scheduler: run the loops on
    an existing Dask cluster (its address, a ``distributed.Client`` or a cluster object;
    ``config.workers`` is then ignored); default a local cluster of ``config.workers``
    processes, or this process with one worker."""
    cfg = config or E2EConfig()
    base = dict(photons=cfg.photons, read_noise=cfg.read_noise, background=cfg.background,
                regularisation=1e-2, iterations=5, prior=0.1)
    tune = dict(base, seed=cfg.tuning_seed, steps=cfg.tuning_steps, settle=cfg.tuning_settle)
    seconds, tuning_runs = {}, []
    # single-threaded worker processes (fwfs_rt.cluster): one loop per core
    executor = _Loops(Sweep(cfg.workers, scheduler), cfg.telescope)
    try:
        # 1. linear reconstructors at the tuning r0
        t0 = time.perf_counter()
        tasks = []
        for band in cfg.bands:
            it = cfg.iterations[band]
            for g in cfg.gains:
                if "mvm" in cfg.reconstructors:
                    tasks += [dict(tune, band=band, r0=cfg.tuning_r0, reconstructor="mvm", gain=g,
                                   regularisation=a, iterations=it) for a in cfg.regularisations]
                if "pcured" in cfg.reconstructors:
                    tasks.append(dict(tune, band=band, r0=cfg.tuning_r0, reconstructor="pcured",
                                      gain=g, iterations=it))
        runs = _map(tasks, progress, "tuning linear", executor)
        tuning_runs += runs
        tuned = {b: {} for b in cfg.bands}
        for band in cfg.bands:
            for kind in ("mvm", "pcured"):
                mine = [r for r in runs if r["band"] == band and r["reconstructor"] == kind]
                if mine:
                    best = _best(mine, None)
                    tuned[band][kind] = {"gain": best["gain"]}
                    if kind == "mvm":
                        tuned[band][kind]["regularisation"] = best["regularisation"]
        seconds["tuning linear"] = time.perf_counter() - t0

        # 2. NOPE reconstructors on the tuned seeds; the MVM's gain at every r0
        t0 = time.perf_counter()
        tasks = []
        for band in cfg.bands:
            it = cfg.iterations[band]
            for kind in NOPE_KINDS:
                if kind not in cfg.reconstructors:
                    continue
                seed_reg = tuned[band][kind.split("+")[0]].get("regularisation", base["regularisation"])
                priors = cfg.fine_priors if kind.endswith("-fine") else cfg.priors
                tasks += [dict(tune, band=band, r0=cfg.tuning_r0, reconstructor=kind, gain=g,
                               prior=p, regularisation=seed_reg, iterations=it)
                          for g in cfg.gains for p in priors]
            for kind in ("mvm", "pcured"):
                if kind in cfg.retune_per_r0:
                    tasks += [dict(tune, band=band, r0=r0, reconstructor=kind, iterations=it,
                                   per_r0=True, **dict(tuned[band][kind], gain=g))
                              for r0 in cfg.r0s for g in cfg.r0_gains]
        runs = _map(tasks, progress, "tuning NOPE, linear per r0", executor)
        tuning_runs += runs
        gain_per_r0 = {k: {b: {} for b in cfg.bands} for k in cfg.retune_per_r0}
        for band in cfg.bands:
            for kind in NOPE_KINDS:
                mine = [r for r in runs if r["band"] == band and r["reconstructor"] == kind]
                if mine:
                    best = _best(mine, None)
                    tuned[band][kind] = {"gain": best["gain"], "prior": best["prior"],
                                         "iterations": best["iterations"]}
                    if kind.startswith("mvm"):
                        tuned[band][kind]["regularisation"] = best["regularisation"]
        _pick_per_r0(runs, gain_per_r0)
        seconds["tuning NOPE, linear per r0"] = time.perf_counter() - t0

        # 2b. the NOPE reconstructors' gain at every r0 (their prior kept), if asked
        t0 = time.perf_counter()
        tasks = [dict(tune, band=band, r0=r0, reconstructor=kind, per_r0=True,
                      **dict(tuned[band][kind], gain=g))
                 for kind in cfg.retune_per_r0 if "+nope" in kind
                 for band in cfg.bands for r0 in cfg.r0s for g in cfg.r0_gains]
        runs = _map(tasks, progress, "tuning NOPE per r0", executor)
        tuning_runs += runs
        _pick_per_r0(runs, gain_per_r0)
        if tasks:
            seconds["tuning NOPE per r0"] = time.perf_counter() - t0

        # 3. the table
        t0 = time.perf_counter()
        table = dict(base, steps=cfg.steps, settle=cfg.settle)
        tasks = []
        for band in cfg.bands:
            for r0 in cfg.r0s:
                for seed in cfg.seeds:
                    for kind in cfg.reconstructors:
                        p = dict(tuned[band][kind])
                        tasks.append(dict(table, band=band, r0=r0, seed=seed, reconstructor=kind,
                                          name=kind, **p))
                        if kind in cfg.retune_per_r0:
                            tasks.append(dict(table, band=band, r0=r0, seed=seed, reconstructor=kind,
                                              name=per_r0(kind),
                                              **dict(p, gain=gain_per_r0[kind][band][r0])))
        runs = _map(tasks, progress, "table", executor)
        seconds["table"] = time.perf_counter() - t0
    finally:
        executor.close()
    for r in runs:
        r["reconstructor"] = r.pop("name")
    per_step = {}
    for name in {r["reconstructor"] for r in runs}:
        mine = [r["seconds"] for r in runs if r["reconstructor"] == name]
        per_step[name] = {k: float(np.mean([m[k] for m in mine])) for k in mine[0]}
    seconds["per step"] = per_step
    return E2EResult(config=cfg, tuned=tuned, gain_per_r0=gain_per_r0, runs=runs,
                     seconds=seconds, tuning_runs=tuning_runs)


def write_outputs(result: E2EResult, out_dir) -> list:
    """e2e.csv (every loop), e2e_table.md, e2e.json and the figure e2e.png."""
    import pathlib

    from ..plots import e2e_figure

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "e2e.csv"
    keys = ["band", "r0", "reconstructor", "seed", "gain", "regularisation", "prior", "iterations",
            "strehl", "marechal", "residual_rms", "open_loop_rms"]
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(result.runs)
    md = out_dir / "e2e_table.md"
    md.write_text(result.table() + "\n")
    js = out_dir / "e2e.json"
    js.write_text(json.dumps(result.to_json(), indent=1, default=float))
    fig = e2e_figure(result, out_dir / "e2e.png")
    return [csv_path, md, js, fig]


def quick_config(**changes) -> E2EConfig:
    """A small, fast configuration (tests, smoke runs): 4 m, 8 x 8, os = 4, short loops."""
    small = E2EConfig(telescope=Telescope(diameter=4.0, subapertures=8, os=4), seeds=(1, 2),
                      steps=120, settle=40, tuning_steps=80, tuning_settle=30, gains=(0.2, 0.4),
                      r0_gains=(0.2, 0.4, 0.6),
                      regularisations=(1e-2,), priors=(0.3,), iterations={"K": 3, "R": 10})
    return replace(small, **changes)
