"""Stopping-index tables for NOPE (the paper's future work; docs/spec.md section 4.9):
``fwfs-rt sweep stopping``.

For every condition (sensing band, r0, photon flux) the closed loop of MVM+NOPE (the
real-time pipeline, instrument-calibrated MVM seed, :func:`fwfs_rt.sim.loop.closed_loop`)
runs at every NOPE iteration count of the band's list (0: the seed alone, at NOPE's gain)
and every prior, on the same seeds (paired: the same turbulence and noise draws for every
count). The loop gain and the seed's regularisation are fixed per band at the values
tuned for MVM+NOPE at the band's default count (``GAINS``, ``REGULARISATIONS``: the fair
runs of docs/results/e2e_fair_*.md); a count is thus compared at one gain, not retuned.

The table (:class:`fwfs_rt.stopping.StoppingTable`): per condition the mean Strehl over
the seeds of every (count, prior), the optimum, and the *stopping index*: the fewest
iterations whose mean Strehl is within `tolerance` of the optimum's (at the optimum's
prior). Then, on the same sweep, the gain of ``iterations="auto"`` (the count picked
from this table by the pipeline's own seeing estimate, :class:`fwfs_rt.stopping.AutoIterations`)
over the fixed default count of the experiment (``fwfs_rt.sim.e2e.E2EConfig.iterations``),
paired seed by seed, at the r0 of `auto_r0s` (table r0 and others between them).

Every loop is a work unit of a :class:`fwfs_rt.cluster.Sweep` (this process, a local Dask
cluster, an existing one): a loop depends on its task alone (estimated FFTW plans, seeded
atmosphere and noise), so the tables are the same bit for bit wherever the loops ran.
"""

from __future__ import annotations

import csv
import functools
import json
import pathlib
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from ..cluster import Sweep
from ..stopping import StoppingTable
from ..sim import e2e
from ..sim.loop import BANDS, Telescope, closed_loop

__all__ = ["StoppingConfig", "StoppingResult", "run_stopping", "quick_config", "write_outputs", "table",
           "GAINS", "REGULARISATIONS", "FIXED_ITERATIONS"]

#: MVM+NOPE's loop gain per band (tuned at the band's default count, 15.7 cm).
GAINS = {"K": 0.45, "R": 0.23}
#: The MVM seed's regularisation per band (tuned likewise).
REGULARISATIONS = {"K": 1e-2, "R": 3e-2}
#: The fixed default counts that "auto" is compared with (the experiment's).
FIXED_ITERATIONS = {"K": 5, "R": 20}


@dataclass(frozen=True)
class StoppingConfig:
    """The sweep. The default: the experiment's scaled 8 m telescope (16 x 16) with the
    truth sensor oversampled 4 times instead of 8 (the fine grid's atmosphere and optics
    cost ~6 ms per step instead of ~130 ms), 432 loops of 200 steps and 32 "auto"
    comparisons: about 15-20 minutes on 2 loaded cores."""

    telescope: Telescope = field(default_factory=lambda: Telescope(os=4))
    bands: tuple = ("K", "R")
    r0s: tuple = (0.234, 0.157, 0.097)
    photons: tuple = (1e4, 1e3, 1e2)
    iterations: dict = field(default_factory=lambda: {"K": (0, 1, 2, 3, 5, 10, 20), "R": (0, 2, 5, 10, 20, 40)})
    priors: tuple = (0.1, 0.3)
    seeds: tuple = (1, 2)
    steps: int = 200
    settle: int = 60
    tolerance: float = 0.01
    gains: dict = field(default_factory=lambda: dict(GAINS))
    regularisations: dict = field(default_factory=lambda: dict(REGULARISATIONS))
    fixed: dict = field(default_factory=lambda: dict(FIXED_ITERATIONS))
    auto_r0s: tuple = (0.2, 0.157, 0.12, 0.097)   # "auto" against the fixed count, at these r0
    auto_photons: float = 1e4
    window: int = 50                # frames per seeing estimate of "auto"
    initial_r0: float = 0.15        # "auto"'s seeing before its first estimate
    read_noise: float = 1.0
    background: float = 0.000321
    workers: int = 2

    def __post_init__(self):
        for b in self.bands:
            if b not in BANDS:
                raise ValueError(f"bands: expected names from {sorted(BANDS)}, got {b!r}")
            for d, name in ((self.iterations, "iterations"), (self.gains, "gains"),
                            (self.regularisations, "regularisations"), (self.fixed, "fixed")):
                if b not in d:
                    raise ValueError(f"{name}: expected a value for band {b!r}")
            its = self.iterations[b]
            if not its or any(isinstance(k, bool) or not isinstance(k, int) or k < 0 for k in its):
                raise ValueError(f"iterations: expected counts >= 0 for band {b!r}, got {its!r}")
        for name in ("r0s", "photons", "priors", "seeds"):
            if not getattr(self, name):
                raise ValueError(f"{name}: expected at least one value")
        if any(not r > 0 for r in self.r0s + self.auto_r0s) or any(not p > 0 for p in self.photons):
            raise ValueError("r0s, auto_r0s, photons: expected values > 0")
        if any(p < 0 for p in self.priors):
            raise ValueError("priors: expected values >= 0")
        if not 0 <= self.settle < self.steps:
            raise ValueError(f"settle: expected 0 <= settle < steps ({self.steps}), got {self.settle}")
        if self.window < 1 or self.workers < 1 or self.tolerance < 0:
            raise ValueError("window, workers: expected >= 1; tolerance: expected >= 0")

    def to_json(self) -> dict:
        d = asdict(self)
        d["telescope"] = asdict(self.telescope)
        return d


def quick_config(**changes) -> StoppingConfig:
    """A small, fast sweep (tests, smoke runs): 4 m, 8 x 8, os 4, short loops, K band."""
    small = StoppingConfig(telescope=Telescope(diameter=4.0, subapertures=8, os=4), bands=("K",),
                           r0s=(0.157, 0.097), photons=(1e4,), iterations={"K": (0, 2, 5), "R": (0, 5)},
                           priors=(0.1,), seeds=(1, 2), steps=60, settle=20, auto_r0s=(0.12,),
                           window=20)
    return replace(small, **changes)


@dataclass
class StoppingResult:
    config: StoppingConfig
    table: StoppingTable
    runs: list                    # every sweep loop
    auto_runs: list               # "auto" and the fixed count, every (band, r0, seed)
    seconds: dict

    def auto_rows(self) -> list:
        """Per (band, r0): the fixed count's and auto's mean Strehl, the paired differences
        seed by seed, auto's estimates and picks."""
        out = []
        cfg = self.config
        for band in cfg.bands:
            for r0 in cfg.auto_r0s:
                fixed = {r["seed"]: r for r in self.auto_runs if r["band"] == band and r["r0"] == r0
                         and r["mode"] == "fixed"}
                auto = {r["seed"]: r for r in self.auto_runs if r["band"] == band and r["r0"] == r0
                        and r["mode"] == "auto"}
                d = [auto[s]["strehl"] - fixed[s]["strehl"] for s in cfg.seeds]
                out.append(dict(band=band, r0=r0, fixed_iterations=cfg.fixed[band],
                                fixed=float(np.mean([fixed[s]["strehl"] for s in cfg.seeds])),
                                auto=float(np.mean([auto[s]["strehl"] for s in cfg.seeds])),
                                diff_mean=float(np.mean(d)), diff_seeds=d,
                                r0_estimates=[auto[s]["r0_estimates"] for s in cfg.seeds],
                                picks=[auto[s]["picks"] for s in cfg.seeds]))
        return out

    def to_json(self) -> dict:
        return {"config": self.config.to_json(), "table": self.table.to_json(), "runs": self.runs,
                "auto": self.auto_rows(), "auto_runs": self.auto_runs, "seconds": self.seconds}


# ---- worker side ------------------------------------------------------------------------
def _atmosphere(system, seed, r0):
    """The seed's atmosphere scaled to r0 (the experiment's: one realisation per seed)."""
    if seed not in e2e._ATMOSPHERES:
        e2e._ATMOSPHERES[seed] = system.atmosphere(e2e.R0S[0], seed=seed)
    return e2e._ATMOSPHERES[seed].copy(r0)


def _auto_run(telescope: Telescope, task: dict) -> dict:
    """One loop with ``iterations="auto"`` (a work unit)."""
    system = e2e._system(telescope)
    recon = system.reconstructor("mvm+nope", regularisation=task["regularisation"], iterations="auto",
                                 prior=0.1, photons=task["photons"], calibration="instrument",
                                 auto=dict(table=task["table"], band=task["band"], photons=task["photons"],
                                           diameter=telescope.diameter, wavelength=BANDS[task["band"]],
                                           window=task["window"], r0=task["initial_r0"]))
    res = closed_loop(system, recon, atmosphere=_atmosphere(system, task["seed"], task["r0"]),
                      sensing=BANDS[task["band"]], seed=task["seed"], gain=task["gain"], steps=task["steps"],
                      settle=task["settle"], photons=task["photons"], read_noise=task["read_noise"],
                      background=task["background"])
    hist = recon.auto.history
    out = {k: v for k, v in task.items() if k != "table"}
    return dict(out, strehl=res.strehl, marechal=res.marechal, r0_estimates=[h["r0"] for h in hist],
                picks=[h["iterations"] for h in hist], seconds=res.seconds)


def _tasks(cfg: StoppingConfig) -> list:
    base = dict(steps=cfg.steps, settle=cfg.settle, read_noise=cfg.read_noise, background=cfg.background,
                calibration="instrument", og_amplitude=0.05, og_window=100)
    tasks = []
    for band in cfg.bands:
        for photons in cfg.photons:
            for r0 in cfg.r0s:
                for k in cfg.iterations[band]:
                    for prior in (cfg.priors if k > 0 else cfg.priors[:1]):
                        for seed in cfg.seeds:
                            tasks.append(dict(base, band=band, r0=r0, photons=photons, seed=seed,
                                              reconstructor="mvm+nope" if k > 0 else "mvm",
                                              iterations=max(k, 1), count=k, prior=prior,
                                              gain=cfg.gains[band], regularisation=cfg.regularisations[band]))
    return tasks


def run_stopping(config: StoppingConfig | None = None, progress: bool = False, scheduler=None) -> StoppingResult:
    """The sweep, its table, then "auto" against the fixed count (see the module docstring)."""
    import time

    cfg = config or StoppingConfig()
    seconds = {}
    sweep = Sweep(cfg.workers, scheduler)
    try:
        t0 = time.perf_counter()
        runs = sweep.map(functools.partial(e2e._run, cfg.telescope), _tasks(cfg), progress=progress,
                         label="stopping sweep", unit="loop")
        for r in runs:
            r["iterations"] = r.pop("count")        # 0: the seed alone
            r.pop("nope", None), r.pop("og_updates", None)
        seconds["sweep"] = time.perf_counter() - t0
        rows = []
        for key in sorted({(r["band"], r["r0"], r["photons"], r["iterations"], r["prior"]) for r in runs}):
            mine = [r["strehl"] for r in runs if (r["band"], r["r0"], r["photons"], r["iterations"], r["prior"]) == key]
            rows.append(dict(zip(("band", "r0", "photons", "iterations", "prior"), key), strehl=float(np.mean(mine)),
                             strehl_min=float(np.min(mine)), strehl_max=float(np.max(mine))))
        tab = StoppingTable(rows, tolerance=cfg.tolerance,
                            meta=dict(telescope=asdict(cfg.telescope), gains=cfg.gains,
                                      regularisations=cfg.regularisations, seeds=list(cfg.seeds),
                                      steps=cfg.steps, settle=cfg.settle))
        t0 = time.perf_counter()
        base = dict(steps=cfg.steps, settle=cfg.settle, read_noise=cfg.read_noise, background=cfg.background,
                    photons=cfg.auto_photons, calibration="instrument", og_amplitude=0.05, og_window=100)
        fixed_tasks, auto_tasks = [], []
        for band in cfg.bands:
            for r0 in cfg.auto_r0s:
                for seed in cfg.seeds:
                    common = dict(base, band=band, r0=r0, seed=seed, gain=cfg.gains[band],
                                  regularisation=cfg.regularisations[band])
                    fixed_tasks.append(dict(common, reconstructor="mvm+nope", iterations=cfg.fixed[band],
                                            prior=0.1, mode="fixed"))
                    auto_tasks.append(dict(common, table=tab, window=cfg.window, initial_r0=cfg.initial_r0,
                                           mode="auto"))
        fixed = sweep.map(functools.partial(e2e._run, cfg.telescope), fixed_tasks, progress=progress,
                          label="fixed count", unit="loop")
        auto = sweep.map(functools.partial(_auto_run, cfg.telescope), auto_tasks, progress=progress,
                         label="auto count", unit="loop")
        for r in fixed:
            r.pop("nope", None), r.pop("og_updates", None)
        seconds["auto"] = time.perf_counter() - t0
    finally:
        sweep.close()
    return StoppingResult(config=cfg, table=tab, runs=runs, auto_runs=fixed + auto, seconds=seconds)


# ---- outputs ----------------------------------------------------------------------------
def table(res: StoppingResult) -> str:
    """The stopping table (mean Strehl per count; best and stopping index), then auto."""
    cfg = res.config
    lines = []
    for band in cfg.bands:
        counts = list(cfg.iterations[band])
        lines += [f"**{band} band** (gain {cfg.gains[band]:g}, seed regularisation {cfg.regularisations[band]:g}; "
                  f"mean long-exposure Strehl over seeds {list(cfg.seeds)}; 0: the MVM seed alone):", "",
                  "| photons | r0 [cm] | prior | " + " | ".join(f"{k} it." for k in counts)
                  + " | best | stopping index |", "|---|---|---|" + "---|" * len(counts) + "---|---|"]
        for c in [c for c in res.table.conditions if c["band"] == band]:
            for prior in cfg.priors:
                cells = []
                for k in counts:
                    pr = cfg.priors[0] if k == 0 else prior
                    r = [x for x in res.table.rows if (x["band"], x["r0"], x["photons"], x["iterations"], x["prior"])
                         == (band, c["r0"], c["photons"], k, pr)]
                    mark = "**" if k == c["best_iterations"] and pr == c["best_prior"] else ""
                    cells.append(f"{mark}{r[0]['strehl']:.3f}{mark}" if r else "")
                lines.append(f"| {c['photons']:g} | {c['r0'] * 100:.1f} | {prior:g} | " + " | ".join(cells)
                             + f" | {c['best_iterations']} (prior {c['best_prior']:g}) | "
                               f"{c['stopping_iterations']} |")
        lines.append("")
    lines += [f"Stopping index: the fewest iterations within {cfg.tolerance:g} of the best mean Strehl "
              f"(at the best prior). Bold: the best.", "",
              f"**iterations=\"auto\" against the fixed count** ({cfg.auto_photons:g} photons; seeing estimated "
              f"every {cfg.window} frames from the pseudo-open-loop commands, starting at "
              f"{cfg.initial_r0 * 100:g} cm; paired seeds):", "",
              "| band | r0 [cm] | fixed count | Strehl fixed | Strehl auto | auto - fixed: mean | per seed "
              "| r0 estimates [cm] (per seed) | counts picked (per seed) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res.auto_rows():
        est = "; ".join(", ".join(f"{e * 100:.1f}" for e in s) for s in r["r0_estimates"])
        picks = "; ".join(", ".join(str(p) for p in s) for s in r["picks"])
        lines.append(f"| {r['band']} | {r['r0'] * 100:.1f} | {r['fixed_iterations']} | {r['fixed']:.3f} | "
                     f"{r['auto']:.3f} | {r['diff_mean']:+.3f} | "
                     + ", ".join(f"{d:+.3f}" for d in r["diff_seeds"]) + f" | {est} | {picks} |")
    return "\n".join(lines)


def figure(res: StoppingResult, path) -> pathlib.Path:
    """Strehl against iterations, one panel per band, one line per (r0, flux, prior): mean
    over seeds with the min-max bar; the best marked by a star, the stopping index by a ring."""
    from matplotlib.figure import Figure

    cfg = res.config
    fig = Figure(figsize=(6.0 * len(cfg.bands), 7.0))
    axes = np.atleast_1d(fig.subplots(1, len(cfg.bands)))
    for ax, band in zip(axes, cfg.bands):
        for i, c in enumerate(c for c in res.table.conditions if c["band"] == band):
            for prior in cfg.priors:
                pts = sorted((r for r in res.table.rows if r["band"] == band and r["r0"] == c["r0"]
                              and r["photons"] == c["photons"] and (r["prior"] == prior or r["iterations"] == 0)),
                             key=lambda r: r["iterations"])
                k = np.array([r["iterations"] for r in pts], float)
                s = np.array([r["strehl"] for r in pts])
                err = np.array([[r["strehl"] - r["strehl_min"] for r in pts], [r["strehl_max"] - r["strehl"] for r in pts]])
                x = np.maximum(k, 0.5)          # 0 iterations drawn at 0.5 on the log axis
                line = ax.errorbar(x, s, yerr=err, marker="o", ms=3, capsize=2,
                                   label=f"r0 {c['r0'] * 100:.1f} cm, {c['photons']:g} ph"
                                         + (f", prior {prior:g}" if len(cfg.priors) > 1 else ""))
                colour = line[0].get_color()
                if prior == c["best_prior"]:
                    ax.plot(max(c["best_iterations"], 0.5), c["best_strehl"], "*", ms=13, color=colour, mec="k")
                    ax.plot(max(c["stopping_iterations"], 0.5), c["stopping_strehl"], "o", ms=11, mfc="none",
                            mec=colour, mew=1.5)
        ax.set_xscale("log")
        ax.set_xlabel("NOPE iterations per frame (0 drawn at 0.5)")
        ax.set_ylabel("long-exposure Strehl")
        ax.set_title(f"{band}-band sensing: star = best, ring = stopping index")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.14))   # below: off the data
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path, dpi=110)
    return path


def write_outputs(res: StoppingResult, out_dir, command: str | None = None) -> list:
    """stopping.csv (every loop), stopping.json (the table, loadable by
    :meth:`fwfs_rt.stopping.StoppingTable.load`, with the runs), stopping.md, stopping.png."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "stopping.csv"
    keys = ["band", "r0", "photons", "iterations", "prior", "seed", "gain", "regularisation", "strehl",
            "marechal", "residual_rms"]
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(res.runs)
    js = out / "stopping.json"
    d = res.table.to_json()
    d.update(config=res.config.to_json(), runs=res.runs, auto=res.auto_rows(), auto_runs=res.auto_runs,
             seconds=res.seconds, command=command)
    js.write_text(json.dumps(d, indent=1, default=float))
    md = out / "stopping.md"
    head = "Stopping-index table of MVM+NOPE in closed loop (docs/spec.md section 4.9).\n\n"
    if command:
        head += f"Made by `{command}` ({res.seconds.get('sweep', 0) + res.seconds.get('auto', 0):.0f} s).\n\n"
    md.write_text(head + table(res) + "\n")
    return [csv_path, js, md, figure(res, out / "stopping.png")]
