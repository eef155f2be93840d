"""The paper's end-to-end experiment (sec. 4.2, docs/spec.md section 6): long-exposure K-band
Strehl against r0 for K- and R-band sensing, with the MVM, PCuReD, PCuReD+NOPE,
MVM+NOPE and the MVM with modal optical-gain compensation (``mvm-og``), several seeds
shared by all reconstructors, and a tuning procedure run on a seed that the table does
not use.

Calibration (``calibration``, default ``"instrument"``): the MVM's, the OG-compensated
MVM's and PCuReD's interaction matrices and references come from push-pull frames of the
truth sensor through the loop's mirror, as real systems calibrate; the reconstructors of
``model_calibrated`` also get a row calibrated on the detector-sampled model, labelled
``"... (model calibration)"`` and tuned alike. NOPE's forward model (``models``, default
the detector model): every model of the list gives each ``+nope`` reconstructor a row,
``"mvm+nope"`` for the detector model and ``"mvm+nope (calibrated model)"`` /
``"mvm+nope (fine model)"`` for the others (:data:`fwfs_rt.sim.loop.MODELS`), tuned alike.

Tuning (per sensing band, on the tuning seed, `tuning_steps` long), every parameter to
an interior optimum:

1. Linear reconstructors at the tuning r0. The MVMs (both calibrations, and mvm-og): every
   (gain, regularisation) of ``gains x regularisations``; PCuReD: every gain.
2. NOPE reconstructors, seeded by the tuned linear ones (instrument calibration): every
   (gain, prior) of ``gains x priors``. The gain of the reconstructors in
   ``retune_per_r0`` is also retuned at every r0 over ``r0_gains`` (their other
   parameters kept): rows "... (per-r0 gain)", so that a NOPE gain is not a gain over a
   mistuned linear loop (in R band the pyramid's optical gain falls with r0).

Each search is a grid that grows while its optimum sits on an edge: when the best
Strehl is at a grid's lowest or highest value of a parameter, the next value beyond it
(gain x/÷ 1.4, regularisation and prior x/÷ 3, within hard bounds) is added for every
value of the other parameter, up to `expansions` times; a chosen value still on an edge
is flagged (``edge`` in ``tuned``, a mark in the table of tuned values).

The table then runs every (band, r0, reconstructor) on every seed with the tuned
parameters. Paired differences: the same seed's Strehl minus a reference's (the MVM,
the MVM with its per-r0 gain, the OG-compensated MVM), seed by seed (same turbulence,
same noise draws), summarised by mean and range.

Calibration once (``calibration_cache``, a folder): before the loops, the MVMs' push-pull
is split into chunks of actuators (work units), assembled in actuator order and stored,
then each regularisation's inverse is solved (a work unit each) and stored; the loops
load them. Without a cache each worker process calibrates itself; the table is the same
bit for bit (tested). ``screens="fft"``: the atmosphere's FFT screens
(:class:`fwfs_rt.sim.atmosphere.FrozenFlowAtmosphere`), made for the longest loop.

Execution: the loops are the work units of a :class:`fwfs_rt.cluster.Sweep`: in this
process (``workers=1``), on a local Dask cluster of `workers` processes, or on an
existing Dask cluster (``run_e2e(..., scheduler=ADDRESS)``). Each process builds one
:class:`LoopSystem` (one calibration of each kind) per telescope and one atmosphere per seed (scaled
to each r0: the same realisation), and a loop depends on its task alone, so the table is
the same bit for bit wherever and in whichever order its loops run (tested).
"""

from __future__ import annotations

import csv
import functools
import itertools
import json
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..cluster import Sweep
from .loop import BANDS, CALIBRATIONS, MODELS, PAPER_RECONSTRUCTORS, RECONSTRUCTORS, LoopConfig, LoopSystem, \
    Telescope, closed_loop

__all__ = ["R0S", "E2EConfig", "E2EResult", "run_e2e", "MVM_PER_R0", "per_r0", "model_calibrated",
           "EXPANSION", "DEFAULT_RECONSTRUCTORS"]

#: The paper's r0 values [m at 500 nm].
R0S = (0.234, 0.178, 0.157, 0.139, 0.097)


def per_r0(kind: str) -> str:
    """The table's name of a reconstructor whose gain is retuned at each r0."""
    return f"{kind} (per-r0 gain)"


def model_row(kind: str, model: str) -> str:
    """The table's name of a NOPE reconstructor on NOPE's forward model `model`."""
    return kind if model == "detector" else f"{kind} ({model} model)"


def _split_row(name: str) -> tuple:
    """(reconstructor, model) of a table name of :func:`model_row`."""
    for m in MODELS:
        if m != "detector" and name.endswith(f" ({m} model)"):
            return name[:-len(f" ({m} model)")], m
    return name, "detector"


def model_calibrated(kind: str) -> str:
    """The table's name of a linear reconstructor calibrated on the detector-sampled model."""
    return f"{kind} (model calibration)"


#: The table's name of the MVM retuned at each r0.
MVM_PER_R0 = per_r0("mvm")
NOPE_KINDS = tuple(k for k in RECONSTRUCTORS if "+nope" in k)
LINEAR_KINDS = ("mvm", "pcured", "mvm-og", "pcured-rg")
#: The experiment's reconstructors by default: the paper's four and the OG-compensated MVM.
DEFAULT_RECONSTRUCTORS = PAPER_RECONSTRUCTORS + ("mvm-og",)
#: How a tuning grid grows past an edge: (factor, lowest value, highest value).
EXPANSION = {"gain": (1.4, 0.02, 4.0), "regularisation": (3.0, 1e-5, 10.0), "prior": (3.0, 1e-3, 30.0)}


@dataclass(frozen=True)
class E2EConfig:
    """Everything the experiment depends on (the defaults: the scaled 8 m telescope,
    ~0.5 m pitch as in the paper; about 8 minutes on 2 cores)."""

    telescope: Telescope = field(default_factory=Telescope)
    r0s: tuple = R0S
    bands: tuple = ("K", "R")
    reconstructors: tuple = DEFAULT_RECONSTRUCTORS
    calibration: str = "instrument"   # the linear reconstructors' (and the NOPE seeds') calibration
    models: tuple = ("detector",)     # NOPE's forward models: one row per model for each "+nope" reconstructor
    model_calibrated: tuple = ("mvm",)   # linear reconstructors with an extra model-calibrated row
    seeds: tuple = (1, 2, 3)
    tuning_seed: int = 0
    tuning_r0: float = 0.157
    steps: int = 400
    settle: int = 100
    tuning_steps: int = 250
    tuning_settle: int = 80
    gains: tuple = (0.15, 0.2, 0.3, 0.45, 0.6)
    r0_gains: tuple = (0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.2)   # the per-r0 retunes: wider
    nope_gains: tuple | None = None   # the NOPE reconstructors' gain grid (None: `gains`)
    retune_per_r0: tuple = ("mvm", "mvm-og")   # reconstructors that also get a row with a per-r0 gain
    regularisations: tuple = (3e-3, 1e-2, 3e-2)
    priors: tuple = (0.1, 0.3, 1.0)
    fine_priors: tuple = (0.0,)     # "mvm+nope-fine": no model error left to regularise
    expansions: int = 3             # how many times a tuning grid may grow past an edge
    iterations: dict = field(default_factory=lambda: {"K": 5, "R": 20})
    og_amplitude: float = LoopConfig.og_amplitude
    og_window: int = LoopConfig.og_window
    photons: float = 1e4
    read_noise: float = 1.0
    background: float = 0.000321
    workers: int = 2
    calibration_cache: str | None = None   # a folder: the MVMs' calibration, made once and shared (see run_e2e)
    screens: str = "infinite"       # the atmosphere's screens (fwfs_rt.sim.atmosphere.SCREENS)

    def __post_init__(self):
        for b in self.bands:
            if b not in BANDS:
                raise ValueError(f"bands: expected names from {sorted(BANDS)}, got {b!r}")
            if b not in self.iterations:
                raise ValueError(f"iterations: expected a NOPE iteration count for band {b!r}")
        for k in self.reconstructors:
            if k not in RECONSTRUCTORS:
                raise ValueError(f"reconstructors: expected names from {RECONSTRUCTORS}, got {k!r}")
        if any(k.endswith(("+nope", "+nope-fine", "-og")) and k.split("+")[0].split("-")[0] not in self.reconstructors
               for k in self.reconstructors):
            raise ValueError("reconstructors: a NOPE reconstructor needs its linear seed in the list")
        if self.calibration not in CALIBRATIONS:
            raise ValueError(f"calibration: expected one of {CALIBRATIONS}, got {self.calibration!r}")
        if not self.models or any(m not in MODELS for m in self.models) or len(set(self.models)) != len(self.models):
            raise ValueError(f"models: expected distinct names from {MODELS}, got {self.models!r}")
        for k in self.model_calibrated:
            if k not in self.reconstructors or k not in LINEAR_KINDS:
                raise ValueError(f"model_calibrated: {k!r} is not a linear reconstructor among the reconstructors")
        if self.calibration == "model" and self.model_calibrated:
            raise ValueError("model_calibrated: the table is calibrated on the model already; expected ()")
        if self.expansions < 0:
            raise ValueError(f"expansions: expected at least 0, got {self.expansions}")
        if self.tuning_seed in self.seeds:
            raise ValueError(f"tuning_seed: {self.tuning_seed} is also a table seed; expected "
                             f"a seed outside {self.seeds}")
        if not self.seeds or not self.r0s or not self.gains or not self.r0_gains:
            raise ValueError("seeds, r0s, gains, r0_gains: expected at least one value each")
        if self.nope_gains is not None and not self.nope_gains:
            raise ValueError("nope_gains: expected at least one value, or None (the gains)")
        if not 0 <= self.settle < self.steps or not 0 <= self.tuning_settle < self.tuning_steps:
            raise ValueError("settle: expected 0 <= settle < steps (and the same for tuning)")
        rows = [model_row(k, m) if k.endswith("+nope") else k for k in self.reconstructors for m in self.models]
        for k in self.retune_per_r0:
            if k not in rows:
                raise ValueError(f"retune_per_r0: {k!r} is not among the reconstructors (or their model rows)")
        if self.workers < 1:
            raise ValueError(f"workers: expected at least 1, got {self.workers}")
        from .atmosphere import SCREENS

        if self.screens not in SCREENS:
            raise ValueError(f"screens: expected one of {SCREENS}, got {self.screens!r}")
        if self.calibration_cache is not None and not str(self.calibration_cache).strip():
            raise ValueError("calibration_cache: expected a folder path or None")

    def to_json(self) -> dict:
        d = asdict(self)
        d["telescope"] = asdict(self.telescope)
        return d


@dataclass
class E2EResult:
    config: E2EConfig
    tuned: dict            # band -> name -> {"gain": ..., ("regularisation"|"prior"): ..., "edge": [...]}
    gain_per_r0: dict      # reconstructor -> band -> {r0: gain}
    runs: list             # one dict per table loop: band, r0, reconstructor, seed, strehl, marechal
    seconds: dict          # wall time of each stage; time per step of each part, per reconstructor
    tuning_runs: list = field(default_factory=list)
    edges_per_r0: dict = field(default_factory=dict)   # reconstructor -> band -> {r0: True if on an edge}

    def strehl(self, band: str, r0: float, reconstructor: str) -> np.ndarray:
        """The table's Strehls, ordered as ``config.seeds``."""
        by_seed = {r["seed"]: r["strehl"] for r in self.runs
                   if r["band"] == band and r["r0"] == r0 and r["reconstructor"] == reconstructor}
        return np.array([by_seed[s] for s in self.config.seeds])

    @property
    def references(self) -> dict:
        """The paired differences' references: column key -> table name."""
        names = self.names
        refs = {}
        for key, name in (("diff", "mvm"), ("diff_r0", MVM_PER_R0), ("diff_og", "mvm-og"),
                          ("diff_og_r0", per_r0("mvm-og"))):
            if name in names:
                refs[key] = name
        return refs

    def rows(self) -> list[dict]:
        """Summary rows: mean, min, max over seeds, and the paired differences to each of
        :attr:`references` (``diff_*`` to the MVM, ``diff_r0_*`` to the MVM with its gain
        retuned at that r0, ``diff_og_*`` / ``diff_og_r0_*`` to the OG-compensated MVM),
        with the per-seed differences (``diff_seeds`` ...)."""
        out = []
        for band in self.config.bands:
            for r0 in self.config.r0s:
                refs = {key: (name, self.strehl(band, r0, name)) for key, name in self.references.items()}
                for name in self.names:
                    s = self.strehl(band, r0, name)
                    row = dict(band=band, r0=r0, reconstructor=name, mean=s.mean(), min=s.min(),
                               max=s.max())
                    for key, (ref_name, ref) in refs.items():
                        if ref_name == name:
                            continue
                        d = s - ref
                        row.update({f"{key}_mean": d.mean(), f"{key}_min": d.min(), f"{key}_max": d.max(),
                                    f"{key}_seeds": d.tolist()})
                    out.append(row)
        return out

    @property
    def names(self) -> list[str]:
        names = []
        for k in self.config.reconstructors:
            for row in ([model_row(k, m) for m in self.config.models] if k.endswith("+nope") else [k]):
                names.append(row)
                if row in self.config.model_calibrated:
                    names.append(model_calibrated(row))
                if row in self.config.retune_per_r0:
                    names.append(per_r0(row))
        return names

    def table(self) -> str:
        """The summary as a Markdown table, then the tuned values (edge optima flagged)."""
        refs = self.references
        head = {"diff": "MVM", "diff_r0": "MVM (per-r0 gain)", "diff_og": "MVM-OG",
                "diff_og_r0": "MVM-OG (per-r0 gain)"}
        lines = ["| band | r0 [cm] | reconstructor | Strehl mean | min - max | "
                 + " | ".join(f"paired diff. to {head[k]}: mean | per seed" for k in refs) + " |",
                 "|---|---|---|---|---|" + "---|---|" * len(refs)]
        for r in self.rows():
            cells = []
            for key in refs:
                cells.append(f"{r[key + '_mean']:+.3f} | " + ", ".join(f"{v:+.3f}" for v in r[key + "_seeds"])
                             if key + "_mean" in r else " | ")
            lines.append(f"| {r['band']} | {r['r0'] * 100:.1f} | {r['reconstructor']} | "
                         f"{r['mean']:.3f} | {r['min']:.3f} - {r['max']:.3f} | " + " | ".join(cells) + " |")
        lines += ["", "Tuned values (at the tuning r0 on the tuning seed; `*`: on its grid's edge "
                      "after the grid's expansions):", "",
                  "| band | reconstructor | gain | regularisation | prior | iterations |", "|---|---|---|---|---|---|"]
        for band in self.config.bands:
            for name, p in self.tuned[band].items():
                def cell(k):
                    return "" if k not in p else f"{p[k]:g}{'*' if k in p.get('edge', ()) else ''}"
                lines.append(f"| {band} | {name} | {cell('gain')} | {cell('regularisation')} | "
                             f"{cell('prior')} | {p.get('iterations', '')} |")
        if self.gain_per_r0:
            lines += ["", "Per-r0 gains (`*`: on the grid's edge):", "",
                      "| band | reconstructor | " + " | ".join(f"{r0 * 100:.1f} cm" for r0 in self.config.r0s) + " |",
                      "|---|---|" + "---|" * len(self.config.r0s)]
            for kind, bands in self.gain_per_r0.items():
                for band, by_r0 in bands.items():
                    edges = self.edges_per_r0.get(kind, {}).get(band, {})
                    lines.append(f"| {band} | {per_r0(kind)} | " + " | ".join(
                        f"{by_r0[r0]:g}{'*' if edges.get(r0) else ''}" for r0 in self.config.r0s) + " |")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"config": self.config.to_json(), "tuned": self.tuned,
                "gain_per_r0": {kind: {b: {str(k): v for k, v in d.items()} for b, d in bands.items()}
                                for kind, bands in self.gain_per_r0.items()},
                "edges_per_r0": {kind: {b: {str(k): v for k, v in d.items()} for b, d in bands.items()}
                                 for kind, bands in self.edges_per_r0.items()},
                "rows": self.rows(), "runs": self.runs, "tuning_runs": self.tuning_runs,
                "seconds": self.seconds}


# ---- worker side -----------------------------------------------------------------------
_SYSTEM: LoopSystem | None = None     # this process's calibration (of one telescope)
_ATMOSPHERES: dict = {}               # (seed, screens, duration) -> its atmosphere at R0S[0], for that system


def _system(telescope: Telescope, cache=None) -> LoopSystem:
    """This process's LoopSystem for `telescope` (built on first use, kept for the next
    tasks; a new telescope or calibration cache replaces it)."""
    global _SYSTEM
    cache = None if cache is None else str(cache)
    if _SYSTEM is None or _SYSTEM.telescope != telescope or \
            (None if _SYSTEM.cache is None else str(_SYSTEM.cache)) != cache:
        _SYSTEM = None
        _ATMOSPHERES.clear()
        _SYSTEM = LoopSystem(telescope, cache=cache)
    return _SYSTEM


def _push_pull(telescope: Telescope, cache, task: dict) -> np.ndarray:
    """A calibration work unit: the interaction matrix's columns of `task["actuators"]`."""
    return _system(telescope, cache).push_pull(task["actuators"], task["calibration"])


def _solve(telescope: Telescope, cache, task: dict) -> str:
    """A calibration work unit: R for one regularisation from the cached D, stored."""
    return str(_system(telescope, cache).solve_cached(task["calibration"], task["regularisation"]))


def _run(telescope: Telescope, task: dict, cache=None) -> dict:
    """One loop (a work unit): the seed's atmosphere (made once per process) at the
    task's r0, on this process's system for `telescope`."""
    system = _system(telescope, cache)
    seed, r0 = task["seed"], task["r0"]
    screens = task.get("screens", "infinite")
    duration = task.get("duration")
    akey = (seed, screens, duration)
    if akey not in _ATMOSPHERES:
        _ATMOSPHERES[akey] = system.atmosphere(R0S[0], seed=seed, screens=screens, duration=duration)
    kw = {k: task[k] for k in ("gain", "steps", "settle", "photons", "read_noise", "background",
                               "regularisation", "iterations", "prior", "calibration", "og_amplitude",
                               "og_window")}
    kw["model"] = task.get("model", "detector")
    if task.get("nope_step") is not None:       # a fixed NOPE step (command-space models)
        kw["nope_step"] = task["nope_step"]
    res = closed_loop(system, task["reconstructor"], atmosphere=_ATMOSPHERES[akey].copy(r0),
                      sensing=BANDS[task["band"]], seed=seed, **kw)
    tail = res.residual_rms[task["settle"]:]
    return dict(task, strehl=res.strehl, marechal=res.marechal,
                residual_rms=float(np.sqrt(np.mean(tail ** 2))),
                open_loop_rms=float(np.sqrt(np.mean(res.open_loop_rms ** 2))),
                seconds=res.seconds, nope=res.nope, og_updates=res.og_updates)


class _Loops:
    """The experiment's executor: the sweep that runs its loops, on one telescope."""

    def __init__(self, sweep: Sweep, telescope: Telescope, cache=None):
        self.sweep, self.telescope, self.cache = sweep, telescope, cache

    def map(self, tasks, progress, label) -> list:
        return self.sweep.map(functools.partial(_run, self.telescope, cache=self.cache), tasks,
                              progress=progress, label=label, unit="loop")

    def calibrate(self, calibrations, regularisations, progress, chunk: int | None = None) -> dict:
        """The MVMs' calibration, once for the whole sweep: the push-pull frames of every
        calibration in `calibrations` whose interaction matrix is not in the cache yet,
        split into chunks of actuators (work units), assembled in actuator order and
        stored; then R for every regularisation (a work unit each), stored. The workers'
        loops then load them (:meth:`LoopSystem.linear`). Returns the seconds taken."""
        system = LoopSystem(self.telescope, cache=self.cache)
        n_act = system.dm.actuators
        seconds = {}
        if chunk is None:
            chunk = max(1, -(-n_act // (4 * max(1, self.sweep.workers))))
        for cal in calibrations:
            files = system.calibration_files(cal)
            if files["interaction"].exists() and files["reference"].exists():
                continue
            t0 = time.perf_counter()
            tasks = [dict(calibration=cal, actuators=np.arange(a, min(a + chunk, n_act)))
                     for a in range(0, n_act, chunk)]
            cols = self.sweep.map(functools.partial(_push_pull, self.telescope, self.cache), tasks,
                                  progress=progress, label=f"calibration ({cal}): push-pull", unit="chunk")
            system.store_calibration(cal, np.concatenate(cols, axis=1), system.reference_signal(cal))
            seconds[f"push-pull {cal}"] = time.perf_counter() - t0
        tasks = [dict(calibration=cal, regularisation=float(a)) for cal in calibrations for a in regularisations
                 if not system.calibration_files(cal, a)["R"].exists()]
        if tasks:
            t0 = time.perf_counter()
            self.sweep.map(functools.partial(_solve, self.telescope, self.cache), tasks, progress=progress,
                           label="calibration: regularised inverses", unit="inverse")
            seconds["inverses"] = time.perf_counter() - t0
        return seconds

    def close(self) -> None:
        self.sweep.close()


def _map(tasks, progress, label, executor):
    """The loops of `tasks` (results in task order, wherever they ran)."""
    return executor.map(tasks, progress, label)


def _best(runs, key):
    """The run with the best Strehl (ties: the first), or its value of `key`."""
    best = max(runs, key=lambda r: r["strehl"])     # max keeps the first of equals
    return best[key] if key else best


def _grown(param: str, values: list, side: int):
    """The next value of `param` past its grid's lowest (side -1) or highest (+1) value,
    or None past the hard bound (:data:`EXPANSION`)."""
    factor, lo, hi = EXPANSION[param]
    v = values[-1] * factor if side > 0 else values[0] / factor
    v = float(f"{v:.3g}")
    return v if lo <= v <= hi else None


def _tune(specs, expansions, progress, label, executor) -> list:
    """Grid searches that grow while their optimum is on an edge (the module docstring).
    specs: dicts with ``base`` (the task without the searched parameters) and ``grid``
    (parameter -> values; one value: fixed). Sets each spec's ``best`` run and ``edge``
    (the parameters still on an edge); returns every run."""
    for spec in specs:
        spec["grid"] = {p: sorted(float(v) for v in vals) for p, vals in spec["grid"].items()}
        spec["runs"], spec["seen"] = [], set()
    every = []
    for round_ in range(expansions + 1):
        tasks, owners = [], []
        for i, spec in enumerate(specs):
            params = list(spec["grid"])
            for combo in itertools.product(*spec["grid"].values()):
                if combo not in spec["seen"]:
                    spec["seen"].add(combo)
                    tasks.append(dict(spec["base"], **dict(zip(params, combo))))
                    owners.append(i)
        if not tasks:
            break
        runs = _map(tasks, progress, label if round_ == 0 else f"{label}, grown x{round_}", executor)
        every += runs
        for i, r in zip(owners, runs):
            specs[i]["runs"].append(r)
        if round_ == expansions:
            break
        for spec in specs:
            best = _best(spec["runs"], None)
            for p, vals in spec["grid"].items():
                if len(vals) < 2:
                    continue
                side = 1 if best[p] == vals[-1] else -1 if best[p] == vals[0] else 0
                v = _grown(p, vals, side) if side else None
                if v is not None and v not in vals:
                    vals.append(v)
                    vals.sort()
    for spec in specs:
        best = spec["best"] = _best(spec["runs"], None)
        spec["edge"] = [p for p, vals in spec["grid"].items()
                        if len(vals) > 1 and best[p] in (vals[0], vals[-1])]
    return every


def run_e2e(config: E2EConfig | None = None, progress: bool = False, scheduler=None) -> E2EResult:
    """Tune, then run the table (see the module docstring). scheduler: run the loops on
    an existing Dask cluster (its address, a ``distributed.Client`` or a cluster object;
    ``config.workers`` is then ignored); default a local cluster of ``config.workers``
    processes, or this process with one worker."""
    cfg = config or E2EConfig()
    base = dict(photons=cfg.photons, read_noise=cfg.read_noise, background=cfg.background,
                regularisation=1e-2, iterations=5, prior=0.1, calibration=cfg.calibration,
                og_amplitude=cfg.og_amplitude, og_window=cfg.og_window)
    if cfg.screens != "infinite":
        # the fast screens are finite: long enough for the longest loop's travel
        base.update(screens=cfg.screens, duration=max(cfg.steps, cfg.tuning_steps) * 1e-3)
    tune = dict(base, seed=cfg.tuning_seed, steps=cfg.tuning_steps, settle=cfg.tuning_settle)
    seconds, tuning_runs = {}, []
    # single-threaded worker processes (fwfs_rt.cluster): one loop per core
    executor = _Loops(Sweep(cfg.workers, scheduler), cfg.telescope, cfg.calibration_cache)
    try:
        # 0. the MVMs' calibration once, shared through the cache (split over the cluster)
        if cfg.calibration_cache is not None:
            cals = []
            if any(k.startswith("mvm") for k in cfg.reconstructors):
                cals.append(cfg.calibration)
            if "mvm" in cfg.model_calibrated and "model" not in cals:
                cals.append("model")
            seconds.update(executor.calibrate(cals, cfg.regularisations, progress))

        # 1. linear reconstructors at the tuning r0 (both calibrations where asked)
        t0 = time.perf_counter()
        specs = []
        for band in cfg.bands:
            it = cfg.iterations[band]
            for kind in LINEAR_KINDS:
                if kind not in cfg.reconstructors:
                    continue
                grid = {"gain": cfg.gains}
                if kind.startswith("mvm"):
                    grid["regularisation"] = cfg.regularisations
                cals = [(kind, cfg.calibration)]
                if kind in cfg.model_calibrated:
                    cals.append((model_calibrated(kind), "model"))
                for name, cal in cals:
                    specs.append(dict(band=band, name=name, grid=dict(grid),
                                      base=dict(tune, band=band, r0=cfg.tuning_r0, reconstructor=kind,
                                                name=name, calibration=cal, iterations=it)))
        tuning_runs += _tune(specs, cfg.expansions, progress, "tuning linear", executor)
        tuned = {b: {} for b in cfg.bands}
        for spec in specs:
            best = spec["best"]
            tuned[spec["band"]][spec["name"]] = dict({p: best[p] for p in spec["grid"]}, edge=spec["edge"])
        seconds["tuning linear"] = time.perf_counter() - t0

        # 2. NOPE reconstructors on the tuned seeds; the linear ones' gain at every r0
        t0 = time.perf_counter()
        specs, r0_specs = [], []
        for band in cfg.bands:
            it = cfg.iterations[band]
            for kind in NOPE_KINDS:
                if kind not in cfg.reconstructors:
                    continue
                seed_reg = tuned[band][kind.split("+")[0]].get("regularisation", base["regularisation"])
                for model in (cfg.models if kind.endswith("+nope") else ("detector",)):
                    name = model_row(kind, model)
                    fine = kind.endswith("-fine") or model == "fine"
                    priors = cfg.fine_priors if fine else cfg.priors
                    specs.append(dict(band=band, name=name, grid={"gain": cfg.nope_gains or cfg.gains, "prior": priors},
                                      base=dict(tune, band=band, r0=cfg.tuning_r0, reconstructor=kind, name=name,
                                                model=model, regularisation=seed_reg, iterations=it)))
            for kind in LINEAR_KINDS:
                if kind in cfg.retune_per_r0:
                    p = {k: v for k, v in tuned[band][kind].items() if k not in ("gain", "edge")}
                    r0_specs += [dict(band=band, name=kind, r0=r0, grid={"gain": cfg.r0_gains},
                                      base=dict(tune, band=band, r0=r0, reconstructor=kind, name=kind,
                                                iterations=it, per_r0=True, **p))
                                 for r0 in cfg.r0s]
        tuning_runs += _tune(specs + r0_specs, cfg.expansions, progress, "tuning NOPE, linear per r0", executor)
        for spec in specs:
            best = spec["best"]
            tuned[spec["band"]][spec["name"]] = {"gain": best["gain"], "prior": best["prior"],
                                                 "iterations": best["iterations"], "edge": spec["edge"]}
            if spec["name"].startswith("mvm"):
                tuned[spec["band"]][spec["name"]]["regularisation"] = best["regularisation"]
        gain_per_r0 = {k: {b: {} for b in cfg.bands} for k in cfg.retune_per_r0}
        edges_per_r0 = {k: {b: {} for b in cfg.bands} for k in cfg.retune_per_r0}

        def pick(r0_specs):
            for spec in r0_specs:
                gain_per_r0[spec["name"]][spec["band"]][spec["r0"]] = spec["best"]["gain"]
                edges_per_r0[spec["name"]][spec["band"]][spec["r0"]] = bool(spec["edge"])
        pick(r0_specs)
        seconds["tuning NOPE, linear per r0"] = time.perf_counter() - t0

        # 2b. the NOPE reconstructors' gain at every r0 (their prior kept), if asked
        t0 = time.perf_counter()
        r0_specs = [dict(band=band, name=kind, r0=r0, grid={"gain": cfg.r0_gains},
                         base=dict(tune, band=band, r0=r0, reconstructor=_split_row(kind)[0], name=kind,
                                   model=_split_row(kind)[1], per_r0=True,
                                   **{k: v for k, v in tuned[band][kind].items() if k not in ("gain", "edge")}))
                    for kind in cfg.retune_per_r0 if "+nope" in kind
                    for band in cfg.bands for r0 in cfg.r0s]
        if r0_specs:
            tuning_runs += _tune(r0_specs, cfg.expansions, progress, "tuning NOPE per r0", executor)
            pick(r0_specs)
            seconds["tuning NOPE per r0"] = time.perf_counter() - t0

        # 3. the table
        t0 = time.perf_counter()
        table = dict(base, steps=cfg.steps, settle=cfg.settle)
        rows = [model_row(k, m) for k in cfg.reconstructors
                for m in (cfg.models if k.endswith("+nope") else ("detector",))]
        tasks = []
        for band in cfg.bands:
            for r0 in cfg.r0s:
                for seed in cfg.seeds:
                    for row in rows:
                        kind, model = _split_row(row)
                        p = {k: v for k, v in tuned[band][row].items() if k != "edge"}
                        tasks.append(dict(table, band=band, r0=r0, seed=seed, reconstructor=kind,
                                          name=row, model=model, **p))
                        if kind in cfg.model_calibrated and model == "detector":
                            name = model_calibrated(kind)
                            pm = {k: v for k, v in tuned[band][name].items() if k != "edge"}
                            tasks.append(dict(table, band=band, r0=r0, seed=seed, reconstructor=kind,
                                              name=name, **dict(pm, calibration="model")))
                        if row in cfg.retune_per_r0:
                            tasks.append(dict(table, band=band, r0=r0, seed=seed, reconstructor=kind,
                                              name=per_r0(row), model=model,
                                              **dict(p, gain=gain_per_r0[row][band][r0])))
        runs = _map(tasks, progress, "table", executor)
        seconds["table"] = time.perf_counter() - t0
    finally:
        executor.close()
    for r in runs:
        r["reconstructor"] = r.pop("name")
    for r in tuning_runs:
        r["reconstructor"] = r.pop("name", r["reconstructor"])
    per_step = {}
    for name in {r["reconstructor"] for r in runs}:
        mine = [r["seconds"] for r in runs if r["reconstructor"] == name]
        per_step[name] = {k: float(np.mean([m[k] for m in mine])) for k in mine[0]}
    seconds["per step"] = per_step
    return E2EResult(config=cfg, tuned=tuned, gain_per_r0=gain_per_r0, runs=runs,
                     seconds=seconds, tuning_runs=tuning_runs, edges_per_r0=edges_per_r0)


def write_outputs(result: E2EResult, out_dir) -> list:
    """e2e.csv (every loop), e2e_table.md, e2e.json and the figure e2e.png."""
    import pathlib

    from ..plots import e2e_figure

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "e2e.csv"
    keys = ["band", "r0", "reconstructor", "seed", "calibration", "model", "gain", "regularisation", "prior", "iterations",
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
