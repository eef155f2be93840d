"""The ``fwfs-rt`` command line (``python -m fwfs_rt``).

One sub-parser and one ``_cmd_<name>(args, parser)`` function per subcommand; the
function returns the exit status. Invalid arguments end with ``parser.error`` (usage,
a message naming the argument, exit status 2), never a traceback.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

__all__ = ["main", "build_parser"]

PROG = "fwfs-rt"


def _add_demo(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="draw every catalogue sensor's mask and detector frame for one von Karman phase",
        description="Build the mask catalogue for an N x N grid and a D-pixel pupil, draw one "
                    "von Karman phase screen (8 m telescope, r0 = 0.15 m, L0 = 25 m, scaled "
                    "to the requested rms) and write <output>/demo_sensors.png.",
    )
    p.add_argument("--N", type=int, default=128, metavar="N",
                   help="grid size [pixels] (default: %(default)s)")
    p.add_argument("--D", type=float, default=32.0, metavar="D",
                   help="pupil diameter [pixels], 0 < D <= N; separated pupil images need "
                        "N >= 2 D, the Zernike sensor N >= 4 D (default: %(default)g)")
    p.add_argument("--rms", type=float, default=1.0, metavar="RAD",
                   help="phase rms over the pupil [rad], >= 0 (default: %(default)g)")
    p.add_argument("--seed", type=int, default=1,
                   help="seed of the phase screen, >= 0 (default: %(default)s)")
    _add_output(p)
    p.set_defaults(func=_cmd_demo, parser=p)


def _add_output(p) -> None:
    p.add_argument("--output", type=pathlib.Path, default=pathlib.Path("fwfs_rt_out"),
                   metavar="DIR", help="output folder, created if missing (default: %(default)s)")


def _add_grid(p, N: int, D: float, seed: bool = True) -> None:
    p.add_argument("--N", type=int, default=N, metavar="N", help="grid size [pixels] (default: %(default)s)")
    p.add_argument("--D", type=float, default=D, metavar="D",
                   help="pupil diameter [pixels]; the catalogue needs N >= 2 D, the Zernike "
                        "sensor N >= 4 D (default: %(default)g)")
    if seed:
        p.add_argument("--seed", type=int, default=1, help="seed of the phase screen (default: %(default)s)")
    _add_output(p)


def _add_compare(subparsers) -> None:
    p = subparsers.add_parser(
        "compare-sensors", help="the paper's sensor comparison: NOPE on every catalogue sensor",
        description="Every catalogue sensor, one von Karman phase in the linear regime, NOPE "
                    "from flat, noise-free and with photon noise. Writes sensor_comparison.png "
                    "(relative RMS error against iteration), sensor_residuals.png and "
                    "sensor_comparison.csv, and prints a table. Each sensor is one work unit of the "
                    "Dask sweep (--workers, --scheduler).")
    _add_grid(p, 128, 32.0)
    p.add_argument("--rms", type=float, default=0.2, metavar="RAD",
                   help="phase rms over the pupil [rad] (default: %(default)g, linear regime)")
    p.add_argument("--iterations", type=int, default=100, help="NOPE iterations (default: %(default)s)")
    p.add_argument("--photons", type=float, default=1e4,
                   help="photons per pupil pixel for the noisy case (default: %(default)g)")
    p.add_argument("--backend", choices=("cpp", "taichi"), default="cpp",
                   help="the C++ core or the Taichi prototype (default: %(default)s)")
    _add_cluster(p)
    p.set_defaults(func=_cmd_compare, parser=p)


def _add_unseen(subparsers) -> None:
    p = subparsers.add_parser(
        "unseen-modes", help="the weakest-seen modes of every sensor (Jacobian SVD at flat)",
        description="For every catalogue sensor, the singular values and right singular "
                    "vectors of the Jacobian at a flat wavefront (piston removed): null-space "
                    "dimension, the Zernike modes inside it, the weakest seen modes. Writes "
                    "unseen_modes.png and unseen_modes.csv, and prints a table. Each sensor is one "
                    "work unit of the Dask sweep (--workers, --scheduler).")
    _add_grid(p, 128, 32.0, seed=False)
    p.add_argument("--modes", type=int, default=4, help="weakest modes drawn per sensor (default: %(default)s)")
    _add_cluster(p)
    p.set_defaults(func=_cmd_unseen, parser=p)


def _add_nonlinear(subparsers) -> None:
    p = subparsers.add_parser(
        "nonlinear", help="linear least squares against NOPE as the phase rms grows (pyramid)",
        description="For a 4-sided pyramid and phase rms 0.1 to 3 rad (noise-free), the "
                    "relative error of a linear reconstruction (least squares on the Jacobian "
                    "at flat), NOPE from flat and NOPE seeded by the linear result. Writes "
                    "nonlinear.png and nonlinear.csv, and prints a table. Each phase rms is one work "
                    "unit of the Dask sweep (--workers, --scheduler).")
    _add_grid(p, 128, 32.0)
    p.add_argument("--iterations", type=int, default=100, help="NOPE iterations (default: %(default)s)")
    p.add_argument("--rms", type=float, nargs="+", default=[0.1, 0.5, 1.0, 1.5, 2.0, 3.0],
                   metavar="RAD", help="phase rms values [rad] (default: %(default)s)")
    _add_cluster(p)
    p.set_defaults(func=_cmd_nonlinear, parser=p)


def _add_sd_factor(subparsers) -> None:
    p = subparsers.add_parser(
        "sd-factor", help="sensitivity and linear range of every sensor (and the modulated pyramid)",
        description="For every catalogue sensor and the pyramid at each modulation radius: the "
                    "photon-noise sensitivity and the linear range (10 %% gain error) of Zernike "
                    "and Fourier modes at a flat wavefront, and their product, the SD-factor "
                    "(docs/spec.md section 2.1); the roof's and the iQuad's unseen modes beside. "
                    "Writes sd_factor.csv, sd_factor.md and sd_factor.png; prints the table.")
    _add_grid(p, 128, 32.0, seed=False)
    p.add_argument("--modulations", type=float, nargs="*", default=[1.0, 2.0, 3.0, 5.0],
                   metavar="R", help="modulation radii of the pyramid series [lambda/D] "
                                     "(default: 1 2 3 5)")
    _add_cluster(p)
    p.set_defaults(func=_cmd_sd_factor, parser=p)


def _cmd_sd_factor(args, parser) -> int:
    from ._checks import real_number

    N, D = _grid(args, parser, need_4d=True)
    workers, scheduler = _sweep_options(args, parser)
    try:
        mods = [real_number("--modulations", m, minimum=0.0, maximum=D / 2, strict_minimum=True)
                for m in args.modulations]
    except ValueError as e:
        parser.error(str(e))
    from .studies import sd_factor as sd

    try:
        res = sd.sd_factor(N, D, modulations=mods, workers=workers, scheduler=scheduler, progress=True)
    except ValueError as e:
        if not str(e).startswith("scheduler:"):
            raise
        parser.error(f"--{e}")
    command = (f"{PROG} sd-factor --N {N} --D {D:g} --modulations "
               + " ".join(f"{m:g}" for m in mods) + f" --output {args.output}")
    return _report(sd.table(res), sd.write_outputs(res, args.output, command=command))


def _add_loop(subparsers) -> None:
    from .sim.loop import BANDS, CALIBRATIONS, MODELS, RECONSTRUCTORS, LoopConfig

    d = LoopConfig   # the one table of a loop's defaults

    p = subparsers.add_parser(
        "loop", help="one closed AO loop (pyramid; MVM, OG-compensated MVM, PCuReD, or NOPE seeded by MVM or PCuReD)",
        description="A closed loop on a scaled telescope: frozen-flow von Karman atmosphere, "
                    "the truth sensor on an os-times finer grid, the reconstructor on the "
                    "detector model, integrator with 2-frame delay at 1 kHz. Prints the "
                    "long-exposure K-band Strehl; writes <output>/loop.json and loop.png. "
                    "Options may come from --config FILE.json (keys = option names).")
    p.add_argument("--config", type=pathlib.Path, help="JSON file of options (command-line options win)")
    p.add_argument("--elt", action="store_true",
                   help="the paper's scale: 37 m, 74 x 74, 75 x 75 mirror, 160^2 detector, os 5 "
                        "(overrides --diameter, --subapertures, --os, --grid)")
    p.add_argument("--diameter", type=float, default=8.0, help="telescope diameter [m] (default: %(default)g)")
    p.add_argument("--subapertures", type=int, default=16, help="sensing pixels across (default: %(default)s)")
    p.add_argument("--os", type=int, default=8, help="truth-sensor oversampling (default: %(default)s)")
    p.add_argument("--grid", type=int, default=None,
                   help="detector grid N (default: the FFT-friendly size >= 2 x subapertures)")
    p.add_argument("--sensor", default="pyramid",
                   help="catalogue sensor of the loop (default: %(default)s; PCuReD needs "
                        "separated pupil images)")
    p.add_argument("--signal", choices=("full-frame", "slopes"), default="full-frame",
                   help="the MVM's signal (default: %(default)s)")
    p.add_argument("--band", choices=sorted(BANDS), default="K", help="sensing band (default: %(default)s)")
    p.add_argument("--r0", type=float, default=d.r0, help="Fried parameter at 500 nm [m] (default: %(default)g)")
    p.add_argument("--layers", type=int, default=3,
                   help="frozen-flow layers: 1 (ground only) to 3 (default: %(default)s)")
    p.add_argument("--reconstructor", choices=RECONSTRUCTORS, default="mvm",
                   help="reconstructor (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=d.iterations, help="NOPE iterations per frame (default: %(default)s)")
    p.add_argument("--prior", type=float, default=d.prior,
                   help="weight of the Laplacian prior of NOPE's commands fit (default: %(default)g)")
    p.add_argument("--warm-after", type=int, default=None, metavar="K",
                   help="NOPE reconstructors: warm restart from frame K on (default: the seed "
                        "starts every frame; see the README for when a warm restart diverges)")
    p.add_argument("--regularisation", type=float, default=d.regularisation,
                   help="MVM's Laplacian regularisation (default: %(default)g)")
    p.add_argument("--calibration", choices=CALIBRATIONS, default=d.calibration,
                   help="where the MVM's, mvm-og's and PCuReD's interaction matrix and reference "
                        "come from: push-pull frames of the truth sensor through the loop's mirror "
                        "(instrument, as real systems calibrate) or the detector-sampled model "
                        "(default: %(default)s)")
    p.add_argument("--model", choices=MODELS, default=d.model,
                   help="NOPE's forward model (mvm+nope, pcured+nope): the detector-sampled model, "
                        "the real-time model calibrated on the instrument's flat and push-pull "
                        "frames, the truth's oversampled optics in command space (~300x the "
                        "cost; as mvm+nope-fine), or fine2: the optics in command space on a 2x "
                        "phase grid, float32 (~4-6x the detector model's cost per iteration), or "
                        "subpixel: the mirror's phase at 2x2 points per pixel, the optics on the "
                        "detector grid (~3.5-4x) (default: %(default)s)")
    p.add_argument("--og-amplitude", type=float, default=d.og_amplitude,
                   help="mvm-og: each probe's peak, pupil-rms phase [rad at the sensing "
                        "wavelength] (default: %(default)g)")
    p.add_argument("--og-window", type=int, default=d.og_window,
                   help="mvm-og: frames per optical-gain estimate, the update period (default: %(default)s)")
    p.add_argument("--gain", type=float, default=d.gain, help="integrator gain (default: %(default)g)")
    p.add_argument("--steps", type=int, default=d.steps, help="time steps [ms] (default: %(default)s)")
    p.add_argument("--settle", type=int, default=d.settle, help="steps before the long exposure (default: %(default)s)")
    p.add_argument("--photons", type=float, default=d.photons, help="photons per pupil pixel and frame (default: %(default)g)")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the atmosphere and noise (default: %(default)s)")
    p.add_argument("--json", type=pathlib.Path, help="where to write the JSON (default: <output>/loop.json)")
    _add_output(p)
    p.set_defaults(func=_cmd_loop, parser=p)


def _add_cluster(p, workers: int = 2) -> None:
    p.add_argument("--workers", type=int, default=workers,
                   help="processes of the local Dask cluster that runs the sweep; 1: in this "
                        "process (default: %(default)s)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on an existing Dask cluster (e.g. tcp://host:8786, started with "
                        "'dask scheduler' and 'dask worker ADDRESS --nthreads 1'); --workers "
                        "is then ignored")


def _sweep_options(args, parser):
    """(workers, scheduler) of the cluster options, checked."""
    from ._checks import integer

    try:
        workers = integer("--workers", args.workers, minimum=1, maximum=256)
    except ValueError as e:
        parser.error(str(e))
    scheduler = args.scheduler
    if scheduler is not None and (not scheduler.strip() or any(c.isspace() for c in scheduler)):
        parser.error(f"--scheduler: expected an address such as tcp://host:8786, got {scheduler!r}")
    return workers, scheduler


def _on_sweep(parser, fn, *args, **kw):
    """``fn(*args, **kw)``, a study run on the sweep; a scheduler that cannot be reached
    ends with a usage error naming --scheduler."""
    try:
        return fn(*args, **kw)
    except ValueError as e:
        if not str(e).startswith("scheduler:"):
            raise
        parser.error(f"--{e}")


def _add_e2e(subparsers) -> None:
    from .sim.loop import BANDS, CALIBRATIONS, MODELS

    p = subparsers.add_parser(
        "e2e", help="the paper's experiment: Strehl against r0, K and R sensing, the paper's 4 reconstructors and mvm-og",
        description="Tunes every reconstructor's gain (and regularisation or NOPE prior) on a "
                    "tuning seed, retunes the MVM's gain at each r0, then runs the table: "
                    "r0 = 23.4, 17.8, 15.7, 13.9, 9.7 cm, K and R sensing, MVM, PCuReD, "
                    "PCuReD+NOPE, MVM+NOPE, on seeds shared by all. Writes e2e.csv, "
                    "e2e_table.md, e2e.json and e2e.png; prints the table.")
    p.add_argument("--seeds", type=int, default=3, help="table seeds 1..S (default: %(default)s)")
    p.add_argument("--steps", type=int, default=400, help="steps per table loop (default: %(default)s)")
    _add_cluster(p)
    p.add_argument("--bands", nargs="+", choices=sorted(BANDS), default=["K", "R"],
                   help="sensing bands (default: K R)")
    p.add_argument("--r0s", nargs="+", type=float, default=None, metavar="R0",
                   help="r0 values [m at 500 nm] (default: the paper's 0.234 0.178 0.157 0.139 0.097)")
    p.add_argument("--fine-model", action="store_true",
                   help="add NOPE in command space on the truth's oversampled model, seeded by "
                        "the MVM (beyond the paper; ~0.1 s per step in R band)")
    p.add_argument("--retune-nope", action="store_true",
                   help="also retune the NOPE reconstructors' gain at every r0 (extra rows)")
    p.add_argument("--calibration", choices=CALIBRATIONS, default="instrument",
                   help="the linear reconstructors' (and NOPE's seeds') calibration: push-pull "
                        "frames of the truth sensor (instrument) or the detector model; with "
                        "instrument, the MVM also gets a model-calibrated row (default: %(default)s)")
    p.add_argument("--models", nargs="+", choices=MODELS, default=["detector"],
                   help="NOPE's forward models: each NOPE reconstructor gets a row per model, "
                        "tuned alike (detector: the plain name; calibrated: fitted to the "
                        "instrument's flat and push-pull frames; fine: the truth's oversampled "
                        "optics, ~300x the cost; fine2: the optics on a 2x phase grid; subpixel: "
                        "the mirror's phase at 2x2 points per pixel on the detector grid's optics) "
                        "(default: detector)")
    p.add_argument("--expansions", type=int, default=3,
                   help="how many times a tuning grid may grow past an edge optimum (default: %(default)s)")
    p.add_argument("--quick", action="store_true",
                   help="a small, fast run (4 m, 8 x 8, os 4, its own short loops: --steps "
                        "does not apply): a smoke test")
    p.add_argument("--elt", action="store_true",
                   help="the paper's scale: 37 m, 74 x 74, 75 x 75 mirror, 160^2 detector, truth "
                        "oversampled 5 times (hours of CPU per band: see bench/elt_cost.py; "
                        "meant for a cluster, --scheduler); with --elt the calibration is cached "
                        "(--calibration-cache) and the screens are FFT screens")
    p.add_argument("--calibration-cache", type=pathlib.Path, default=None, metavar="DIR",
                   help="make the MVMs' calibration once (push-pull split over the workers, and "
                        "the regularised inverses) and share it through this folder, keyed by a "
                        "hash of the configuration (default with --elt: "
                        "~/.cache/fwfs_rt/calibration; otherwise each worker calibrates itself)")
    p.add_argument("--screens", choices=("infinite", "fft"), default=None,
                   help="the atmosphere's screens: aotools' infinite screens, or FFT screens with "
                        "subharmonics made once for the loops' length (seconds at 800^2; "
                        "docs/spec.md section 6) (default: fft with --elt, else infinite)")
    _add_output(p)
    p.set_defaults(func=_cmd_e2e, parser=p)


def _add_telemetry(subparsers) -> None:
    p = subparsers.add_parser(
        "telemetry", help="summarise and plot a pipeline telemetry recording (.fwtel)",
        description="Reads a recording written by fwfs_rt.telemetry.TelemetryRecorder: prints the "
                    "frames, dropped records, statuses, per-stage latency percentiles, NOPE's "
                    "iterations and residuals and the commands' rms, and writes "
                    "<output>/telemetry.png and telemetry.json.")
    p.add_argument("file", type=pathlib.Path, help="the recording")
    _add_output(p)
    p.set_defaults(func=_cmd_telemetry, parser=p)


def _cmd_telemetry(args, parser) -> int:
    import json

    from .telemetry import read_telemetry, summary

    try:
        tel = read_telemetry(args.file)
    except (OSError, ValueError) as e:
        parser.error(f"file: {e}")
    s = summary(tel)
    print(f"{s['records']} records ({s['dropped'] if s['dropped'] is not None else 'unknown'} dropped, "
          f"{s['missing frames']} frame numbers missing); statuses: "
          + ", ".join(f"{k} {v}" for k, v in s["statuses"].items()))
    print("| stage | p50 [us] | p90 [us] | p99 [us] | max [us] |\n|---|---:|---:|---:|---:|")
    for stage, q in s["microseconds"].items():
        print(f"| {stage} | {q['p50']:.1f} | {q['p90']:.1f} | {q['p99']:.1f} | {q['max']:.1f} |")
    print(f"NOPE iterations per frame {s['nope_iterations_mean']:.2f}, median last residual "
          f"{s['residual_last_median']:.3g}; median commands rms {s['commands_rms_median']:.3g} rad")
    args.output.mkdir(parents=True, exist_ok=True)
    from .plots import telemetry_figure

    h = tel["header"]
    png = telemetry_figure(tel, args.output / "telemetry.png",
                           f"{args.file.name}: seed {h.get('seed')}, {h.get('iterations')} NOPE iterations, "
                           f"{h['actuators']} actuators, {h['n']} x {h['n']} frames")
    js = args.output / "telemetry.json"
    js.write_text(json.dumps(s, indent=1))
    print(f"wrote {png}")
    print(f"wrote {js}")
    return 0


def _add_faults(subparsers) -> None:
    from .sim.loop import BANDS, CALIBRATIONS

    p = subparsers.add_parser(
        "faults", help="the closed loop through faults: frames refused, Strehl lost, frames to recover",
        description="Runs each fault of the default schedule (dropped and repeated frames, a NaN "
                    "burst, a saturated region, dead pixels, a cloud, a pupil shift, a stuck "
                    "actuator; fwfs_rt.sim.faults.DEFAULT_FAULTS) in its own loop on the scaled "
                    "telescope, for the MVM and MVM+NOPE through the real-time pipeline, against "
                    "the same loop without the fault (same seed). Writes faults.csv, faults.md, "
                    "faults.json and faults.png; prints the table.")
    p.add_argument("--band", choices=sorted(BANDS), default="K", help="sensing band (default: %(default)s)")
    p.add_argument("--r0", type=float, default=0.157, help="Fried parameter at 500 nm [m] (default: %(default)g)")
    p.add_argument("--steps", type=int, default=400, help="steps per loop (default: %(default)s)")
    p.add_argument("--seed", type=int, default=1, help="seed of the loops (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="a small, fast run (4 m, 8 x 8, os 4): a smoke test")
    p.add_argument("--lock-factor", type=float, default=None,
                   help="the pipeline's loss-of-lock detection factor (default: off)")
    p.add_argument("--no-supervisor", action="store_true",
                   help="without the supervisor (stuck-pixel map, recalibration when degraded)")
    p.add_argument("--calibration", choices=CALIBRATIONS, default="instrument",
                   help="the MVM's calibration: push-pull frames of the truth sensor, or the detector "
                        "model (default: %(default)s, as the README's table)")
    _add_cluster(p)
    _add_output(p)
    p.set_defaults(func=_cmd_faults, parser=p)


def _cmd_faults(args, parser) -> int:
    from ._checks import integer, real_number
    from .sim.faults import DEFAULT_FAULTS, fault_markdown, fault_table, write_fault_outputs
    from .sim.loop import BANDS, LoopConfig, LoopSystem, Telescope

    from dataclasses import replace

    import numpy as np

    workers, scheduler = _sweep_options(args, parser)
    telescope = Telescope(diameter=4.0, subapertures=8, os=4) if args.quick else Telescope()
    system = LoopSystem(telescope)
    # the detector saturates at ten times the flat frame's brightest pixel (the open loop's
    # brightest pixel reaches ~4 times it); the saturated region reads twenty times it
    bright = float(system.model.intensity(np.zeros((telescope.N, telescope.N))).max())
    try:
        steps = integer("--steps", args.steps, minimum=200, maximum=100000)
        cfg = LoopConfig(r0=real_number("--r0", args.r0, minimum=0.01, maximum=2.0), sensing=BANDS[args.band],
                         steps=steps, settle=100, seed=integer("--seed", args.seed, minimum=0),
                         saturation=10 * bright, max_saturated=0.02,
                         lock_factor=None if args.lock_factor is None else
                         real_number("--lock-factor", args.lock_factor, minimum=1.0, strict_minimum=True),
                         supervise=not args.no_supervisor, calibration=args.calibration)
    except ValueError as e:
        parser.error(str(e))
    faults = tuple(replace(f, value=20 * bright) if f.kind == "saturate" else f for f in DEFAULT_FAULTS)
    if args.quick:     # the 16 x 16 detector of the small telescope: regions inside it
        faults = tuple(replace(f, region=(0, 16, 0, 16)) if f.kind == "nan" else
                       replace(f, region=(3, 7, 3, 7)) if f.kind == "saturate" else f for f in faults)
    from .cluster import Sweep

    try:
        with Sweep(workers, scheduler) as sweep:
            table = fault_table(system, faults=faults, config=cfg, progress=True,
                                sweep=None if sweep.client is None else sweep)
    except ValueError as e:
        if not str(e).startswith("scheduler:"):
            raise
        parser.error(f"--{e}")
    paths = write_fault_outputs(table, args.output)
    print(fault_markdown(table))
    bad = sum(r["non_finite_commands"] for r in table["rows"])
    print(f"non-finite commands in any loop: {bad}")
    for p in paths:
        print(f"wrote {p}")
    return 0 if bad == 0 else 1


def build_parser() -> argparse.ArgumentParser:
    """The ``fwfs-rt`` parser with its subcommands."""
    from . import __version__

    parser = argparse.ArgumentParser(
        prog=PROG, description="Wavefront reconstruction for Fourier-type wavefront sensors.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_demo(subparsers)
    _add_compare(subparsers)
    _add_unseen(subparsers)
    _add_nonlinear(subparsers)
    _add_sd_factor(subparsers)
    _add_loop(subparsers)
    _add_e2e(subparsers)
    _add_telemetry(subparsers)
    _add_faults(subparsers)
    _add_sweep(subparsers)
    _add_bench(subparsers)
    return parser


def _cmd_demo(args, parser: argparse.ArgumentParser) -> int:
    from ._checks import integer, real_number

    try:
        N = integer("--N", args.N, minimum=2)
        D = real_number("--D", args.D, minimum=0.0, maximum=N, strict_minimum=True)
        rms = real_number("--rms", args.rms, minimum=0.0)
        seed = integer("--seed", args.seed, minimum=0)
    except ValueError as e:
        parser.error(str(e))
    out_dir = args.output
    if out_dir.exists() and not out_dir.is_dir():
        parser.error(f"--output: {str(out_dir)!r} exists and is not a folder")

    from . import masks
    from .sim.atmosphere import von_karman_phase
    from .plots import sensor_gallery
    from .pupil import disc_pupil

    try:
        pupil = disc_pupil(N, D)
        if not pupil.any():
            raise ValueError(f"--D: a pupil of {D:g} pixels covers no pixel of the grid; "
                             f"expected a larger D")
        catalogue = masks.catalogue(N, D)
        phase = von_karman_phase(N, D, rms=rms, seed=seed)
    except ValueError as e:
        msg = str(e)
        parser.error(msg if msg.startswith("--") else f"--N {N} --D {D:g}: {msg}")
    if N < 2 * D:
        print(f"{PROG} demo: note: N < 2 D, so the pupil images of the separated-image "
              f"sensors overlap", file=sys.stderr)

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"{PROG} demo: error: --output: cannot create {str(out_dir)!r}: {e.strerror}",
              file=sys.stderr)
        return 1
    path = sensor_gallery(pupil, phase, catalogue, out_dir / "demo_sensors.png", D=D)
    print(f"wrote {path}")
    return 0


def _grid(args, parser, need_4d: bool = False) -> tuple[int, float]:
    from ._checks import integer, real_number

    try:
        N = integer("--N", args.N, minimum=8)
        D = real_number("--D", args.D, minimum=2.0, maximum=N / 2)
        if need_4d and N < 4 * D:
            raise ValueError(f"--N: the catalogue's Zernike sensor needs N >= 4 D, got N={N}, "
                             f"D={D:g}")
        if hasattr(args, "seed"):
            integer("--seed", args.seed, minimum=0)
    except ValueError as e:
        parser.error(str(e))
    if args.output.exists() and not args.output.is_dir():
        parser.error(f"--output: {str(args.output)!r} exists and is not a folder")
    return N, D


def _report(table: str, paths) -> int:
    print(table)
    for p in paths:
        print(f"wrote {p}")
    return 0


def _cmd_compare(args, parser) -> int:
    from ._checks import integer, real_number

    N, D = _grid(args, parser, need_4d=True)
    try:
        rms = real_number("--rms", args.rms, minimum=0.0, strict_minimum=True)
        iterations = integer("--iterations", args.iterations, minimum=1)
        photons = real_number("--photons", args.photons, minimum=0.0, strict_minimum=True)
    except ValueError as e:
        parser.error(str(e))
    workers, scheduler = _sweep_options(args, parser)
    from .studies import sensor_comparison as sc

    res = _on_sweep(parser, sc.compare_sensors, N, D, rms=rms, seed=args.seed, iterations=iterations,
                    photons=photons, backend=args.backend, workers=workers, scheduler=scheduler)
    return _report(sc.table(res), sc.write_outputs(res, args.output))


def _cmd_unseen(args, parser) -> int:
    from ._checks import integer

    N, D = _grid(args, parser, need_4d=True)
    try:
        count = integer("--modes", args.modes, minimum=1, maximum=16)
    except ValueError as e:
        parser.error(str(e))
    workers, scheduler = _sweep_options(args, parser)
    from .studies import unseen_modes as um

    res = _on_sweep(parser, um.unseen_modes, N, D, count=count, workers=workers, scheduler=scheduler)
    return _report(um.table(res), um.write_outputs(res, args.output))


def _cmd_nonlinear(args, parser) -> int:
    from ._checks import integer, real_number

    N, D = _grid(args, parser)
    try:
        iterations = integer("--iterations", args.iterations, minimum=1)
        rms = [real_number("--rms", r, minimum=0.0, strict_minimum=True) for r in args.rms]
    except ValueError as e:
        parser.error(str(e))
    workers, scheduler = _sweep_options(args, parser)
    from .studies import nonlinear as nl

    res = _on_sweep(parser, nl.nonlinear_regime, N, D, rms_values=rms, iterations=iterations,
                    seed=args.seed, workers=workers, scheduler=scheduler)
    return _report(nl.table(res), nl.write_outputs(res, args.output))


def _cmd_loop(args, parser) -> int:
    import json

    from ._checks import integer, real_number

    if args.config is not None:
        try:
            config = json.loads(args.config.read_text())
        except (OSError, ValueError) as e:
            parser.error(f"--config: cannot read {str(args.config)!r} as JSON: {e}")
        defaults = parser.parse_args([])
        for key, value in config.items():
            if not hasattr(defaults, key) or key in ("config", "func", "parser"):
                parser.error(f"--config: unknown option {key!r}")
            if getattr(args, key) == getattr(defaults, key):   # the command line wins
                setattr(args, key, value)
    from .sim.loop import BANDS, DEFAULT_LAYERS, RECONSTRUCTORS, Telescope

    try:
        if args.elt:
            telescope = Telescope.elt()
        else:
            telescope = Telescope(
                diameter=real_number("--diameter", args.diameter, minimum=0.0, strict_minimum=True),
                subapertures=integer("--subapertures", args.subapertures, minimum=4, maximum=128),
                os=integer("--os", args.os, minimum=1, maximum=16),
                grid=None if args.grid is None else integer("--grid", args.grid, minimum=2 * args.subapertures))
        kw = dict(r0=real_number("--r0", args.r0, minimum=0.0, strict_minimum=True),
                  gain=real_number("--gain", args.gain, minimum=0.0, maximum=2.0),
                  steps=integer("--steps", args.steps, minimum=2),
                  photons=real_number("--photons", args.photons, minimum=0.0, strict_minimum=True),
                  iterations=integer("--iterations", args.iterations, minimum=1),
                  prior=real_number("--prior", args.prior, minimum=0.0),
                  regularisation=real_number("--regularisation", args.regularisation, minimum=0.0),
                  calibration=args.calibration, model=args.model,
                  og_amplitude=real_number("--og-amplitude", args.og_amplitude, minimum=0.0),
                  og_window=integer("--og-window", args.og_window, minimum=4),
                  warm_after=None if args.warm_after is None else integer("--warm-after", args.warm_after, minimum=1),
                  seed=integer("--seed", args.seed, minimum=0))
        kw["settle"] = integer("--settle", args.settle, minimum=0, maximum=kw["steps"] - 1)
        n_layers = integer("--layers", args.layers, minimum=1, maximum=len(DEFAULT_LAYERS))
        if args.band not in BANDS:
            raise ValueError(f"--band: expected one of {sorted(BANDS)}, got {args.band!r}")
        if args.reconstructor not in RECONSTRUCTORS:
            raise ValueError(f"--reconstructor: expected one of {RECONSTRUCTORS}, got {args.reconstructor!r}")
    except ValueError as e:
        parser.error(str(e))
    from .plots import loop_figure
    from .sim.loop import LoopSystem, closed_loop

    print(f"{PROG} loop: calibrating the {args.reconstructor} on a {telescope.subapertures} x "
          f"{telescope.subapertures} {args.sensor} ...", file=sys.stderr)
    try:
        system = LoopSystem(telescope, sensor=args.sensor, mvm_signal=args.signal)
        res = closed_loop(system, args.reconstructor, sensing=BANDS[args.band],
                          layers=DEFAULT_LAYERS[:n_layers], progress=True, **kw)
    except ValueError as e:     # a sensor that the reconstructor cannot take, found late
        parser.error(f"--sensor {args.sensor} --reconstructor {args.reconstructor}: {e}")
    args.output.mkdir(parents=True, exist_ok=True)
    json_path = args.json or args.output / "loop.json"
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(res.to_json(), indent=1))
    png = loop_figure(res, args.output / "loop.png",
                      f"{telescope.diameter:g} m, {telescope.subapertures} x {telescope.subapertures}, "
                      f"{args.sensor}, {args.band}-band sensing, r0 = {kw['r0']:g} m, {args.reconstructor}, "
                      f"gain {kw['gain']:g}")
    print(f"long-exposure Strehl (K band) {res.strehl:.4f} (Marechal {res.marechal:.4f})")
    print("time per step [ms]: " + ", ".join(f"{k} {v * 1e3:.2f}" for k, v in res.seconds.items()))
    if res.nope is not None:
        print("  of which NOPE [ms]: " + ", ".join(f"{k} {v * 1e3:.2f}"
                                                   for k, v in res.nope["seconds_per_step"].items()))
    print(f"wrote {json_path}")
    print(f"wrote {png}")
    return 0


def _cmd_e2e(args, parser) -> int:
    import json

    from ._checks import integer, real_number
    from .sim.e2e import DEFAULT_RECONSTRUCTORS, E2EConfig, quick_config, run_e2e, write_outputs

    workers, scheduler = _sweep_options(args, parser)
    try:
        seeds = tuple(range(1, integer("--seeds", args.seeds, minimum=1, maximum=50) + 1))
        steps = integer("--steps", args.steps, minimum=20)
        extra = dict(bands=tuple(args.bands), workers=workers, seeds=seeds, calibration=args.calibration,
                     models=tuple(dict.fromkeys(args.models)),
                     expansions=integer("--expansions", args.expansions, minimum=0, maximum=10))
        if args.calibration == "model":
            extra["model_calibrated"] = ()
        if args.r0s:
            for r0 in args.r0s:
                real_number("--r0s", r0, minimum=0.01, maximum=2.0)
            extra["r0s"] = tuple(args.r0s)
        if args.fine_model:
            extra["reconstructors"] = DEFAULT_RECONSTRUCTORS + ("mvm+nope-fine",)
        if args.retune_nope:
            extra["retune_per_r0"] = ("mvm", "mvm-og", "mvm+nope", "pcured+nope")
        if args.quick and args.elt:
            raise ValueError("--elt: not with --quick (one telescope per run)")
        extra["screens"] = args.screens or ("fft" if args.elt else "infinite")
        cache = args.calibration_cache
        if cache is None and args.elt:
            cache = pathlib.Path.home() / ".cache" / "fwfs_rt" / "calibration"
        if cache is not None:
            if cache.exists() and not cache.is_dir():
                raise ValueError(f"--calibration-cache: {str(cache)!r} exists and is not a folder")
            extra["calibration_cache"] = str(cache)
        if args.quick:
            config = quick_config(**extra)
        elif args.elt:
            from .sim.loop import Telescope

            config = E2EConfig(telescope=Telescope.elt(), steps=steps, settle=min(100, steps // 4), **extra)
        else:
            config = E2EConfig(steps=steps, settle=min(100, steps // 4), **extra)
    except ValueError as e:
        parser.error(str(e))
    if args.output.exists() and not args.output.is_dir():
        parser.error(f"--output: {str(args.output)!r} exists and is not a folder")
    try:
        result = run_e2e(config, progress=True, scheduler=scheduler)
    except ValueError as e:
        if not str(e).startswith("scheduler:"):
            raise
        parser.error(f"--{e}")
    paths = write_outputs(result, args.output)
    print(result.table())
    print("tuned: " + json.dumps(result.tuned))
    print("time per step [ms]: " + "; ".join(
        f"{name}: " + ", ".join(f"{k} {v * 1e3:.2f}" for k, v in parts.items())
        for name, parts in result.seconds["per step"].items()))
    for p in paths:
        print(f"wrote {p}")
    return 0



# ---- fwfs-rt sweep stopping (the stopping-index table, fwfs_rt.studies.stopping) -------

def _add_sweep(subparsers) -> None:
    from .sim.loop import BANDS

    p = subparsers.add_parser("sweep", help="closed-loop sweeps beyond the paper's table (on the Dask sweep)",
                              description="Closed-loop sweeps; each loop a work unit of the Dask sweep.")
    sub = p.add_subparsers(dest="sweep", metavar="SWEEP", required=True)
    q = sub.add_parser(
        "stopping", help="stopping-index table of NOPE's iteration count (and prior) per r0, band, flux",
        description="MVM+NOPE in closed loop (the real-time pipeline) at every NOPE iteration count "
                    "(0: the MVM seed alone) and prior, per sensing band, r0 and photon flux, on "
                    "paired seeds; the table of mean Strehls, each condition's best count and its "
                    "stopping index (the fewest iterations within --tolerance of the best); then "
                    "iterations='auto' (count from this table and the pipeline's own seeing "
                    "estimate) against the fixed default count at --auto-r0s. Writes stopping.csv, "
                    "stopping.json (the table, for iterations='auto'), stopping.md and stopping.png.")
    q.add_argument("--bands", nargs="+", choices=sorted(BANDS), default=None, help="sensing bands (default: K R)")
    q.add_argument("--r0s", nargs="+", type=float, default=None, metavar="R0",
                   help="r0 values [m at 500 nm] (default: 0.234 0.157 0.097)")
    q.add_argument("--photons", nargs="+", type=float, default=None, metavar="N",
                   help="photon fluxes [photons per pupil pixel and frame] (default: 1e4 1e3 1e2)")
    q.add_argument("--iterations", nargs="+", type=int, default=None, metavar="K",
                   help="NOPE iteration counts for every band (default: K 0 1 2 3 5 10 20, R 0 2 5 10 20 40)")
    q.add_argument("--priors", nargs="+", type=float, default=None, metavar="P",
                   help="priors of NOPE's commands fit (default: 0.1 0.3)")
    q.add_argument("--seeds", type=int, default=None, help="seeds 1..S (default: 2)")
    q.add_argument("--steps", type=int, default=None, help="steps per loop (default: 200, settle 60; given: settle a third)")
    q.add_argument("--auto-r0s", nargs="*", type=float, default=None, metavar="R0",
                   help="r0 values of the auto-against-fixed comparison (default: 0.2 0.157 0.12 0.097)")
    q.add_argument("--tolerance", type=float, default=0.01,
                   help="Strehl tolerance of the stopping index (default: %(default)g)")
    q.add_argument("--quick", action="store_true",
                   help="a small, fast sweep (4 m, 8 x 8, os 4, K band, 60-step loops): a smoke test")
    _add_cluster(q)
    _add_output(q)
    q.set_defaults(func=_cmd_sweep_stopping, parser=q)


def _cmd_sweep_stopping(args, parser) -> int:
    from ._checks import integer, real_number
    from .studies import stopping as st

    workers, scheduler = _sweep_options(args, parser)
    try:
        extra = dict(workers=workers, tolerance=real_number("--tolerance", args.tolerance, minimum=0.0, maximum=1.0))
        if args.bands:
            extra["bands"] = tuple(args.bands)
        if args.r0s:
            extra["r0s"] = tuple(real_number("--r0s", r, minimum=0.01, maximum=2.0) for r in args.r0s)
        if args.auto_r0s is not None:
            extra["auto_r0s"] = tuple(real_number("--auto-r0s", r, minimum=0.01, maximum=2.0) for r in args.auto_r0s)
        if args.photons:
            extra["photons"] = tuple(real_number("--photons", n, minimum=0.0, strict_minimum=True) for n in args.photons)
        if args.iterations:
            its = tuple(sorted({integer("--iterations", k, minimum=0, maximum=1000) for k in args.iterations}))
            extra["iterations"] = {"K": its, "R": its}
        if args.priors:
            extra["priors"] = tuple(real_number("--priors", p, minimum=0.0) for p in args.priors)
        if args.seeds is not None:
            extra["seeds"] = tuple(range(1, integer("--seeds", args.seeds, minimum=1, maximum=50) + 1))
        if args.steps is not None:
            steps = integer("--steps", args.steps, minimum=20)
            extra.update(steps=steps, settle=steps // 3)
        config = st.quick_config(**extra) if args.quick else st.StoppingConfig(**extra)
    except ValueError as e:
        parser.error(str(e))
    if args.output.exists() and not args.output.is_dir():
        parser.error(f"--output: {str(args.output)!r} exists and is not a folder")
    try:
        res = st.run_stopping(config, progress=True, scheduler=scheduler)
    except ValueError as e:
        if not str(e).startswith("scheduler:"):
            raise
        parser.error(f"--{e}")
    import shlex

    command = " ".join([PROG] + [shlex.quote(a) for a in args.argv])
    return _report(st.table(res), st.write_outputs(res, args.output, command=command))


# ---- fwfs-rt bench latency (the latency harness, fwfs_rt.latency) -----------------------

def _add_bench(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmarks of the real-time core",
                              description="Benchmarks of the real-time core.")
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    q = sub.add_parser(
        "latency", help="per-frame latency of the float32 pipeline against FFTW's best-plan floor",
        description="Times the float32 pipeline (PCuReD seed, k NOPE iterations, fit, integrator) frame "
                    "by frame in C++ over simulated frames, in blocks alternating with the floor (6 k "
                    "transforms of FFTW's best plan) measured in the same run; prints p50/p90/p99/p99.9/max "
                    "and per-stage medians, writes <output>/latency.json and latency.png; with --baseline, "
                    "exits 1 when a row's frame/floor ratio grew by more than 10 %.")
    q.add_argument("--elt", action="store_true", help="the ELT case (N = 160, 74 x 74); default N = 64, 28 x 28")
    q.add_argument("--iterations", type=int, nargs="+", default=[1, 3, 5], help="NOPE iterations per frame")
    q.add_argument("--frames", type=int, default=2000, help="timed frames per row")
    q.add_argument("--threads", type=int, nargs="+", default=[1],
                   help="threads one frame is split over (the pipeline's pool; 1: one thread)")
    q.add_argument("--pin", type=int, nargs="+", metavar="CPU",
                   help="pin the loop thread to the first CPU and the pool's workers to the next ones "
                        "(as many CPUs as the most --threads); fewer CPUs: the process is pinned to them")
    q.add_argument("--mlock", action="store_true", help="lock the process's memory (mlockall)")
    q.add_argument("--baseline", type=pathlib.Path, help="a latency.json to compare the ratios with")
    _add_output(q)
    q.set_defaults(func=_cmd_bench_latency, parser=q)


def _cmd_bench_latency(args, parser) -> int:
    import json

    from . import latency

    baseline = None
    if args.baseline is not None:
        try:
            baseline = json.loads(args.baseline.read_text())
        except (OSError, ValueError) as e:
            parser.error(f"--baseline: {e}")
    try:
        env = latency.pin_and_lock(args.pin, args.mlock, threads=max(args.threads))
        result = latency.measure(elt=args.elt, iterations=args.iterations, frames=args.frames,
                                 threads=args.threads, pin=args.pin,
                                 progress=lambda m: print(m, file=sys.stderr, flush=True))
    except ValueError as e:
        parser.error(str(e))
    result["environment"] = env
    print(latency.table(result))
    if env["pinned"] or args.mlock:
        print(f"pinned to CPUs {env['pinned']}; memory locked: {env['mlocked']}"
              + (f" ({env['mlock_error']})" if "mlock_error" in env else ""))
    for path in latency.write_outputs(result, args.output):
        print(f"wrote {path}")
    if baseline is not None:
        try:
            ok, lines = latency.compare_to_baseline(result, baseline)
        except ValueError as e:
            parser.error(str(e))
        print("\n".join(lines))
        if not ok:
            print(f"{PROG} bench latency: a frame / floor ratio regressed by more than 10 % against "
                  f"{args.baseline}", file=sys.stderr)
            return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``fwfs-rt`` with `argv` (default ``sys.argv[1:]``); returns the exit status.
    Invalid arguments raise SystemExit(2) after printing the usage and the error."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)    # the command line, for the outputs
    try:
        return args.func(args, args.parser)
    except ImportError as e:           # an optional extra is missing: say which
        if "fwfs_rt[" not in str(e):
            raise
        print(f"{PROG} {args.command}: error: {e}", file=sys.stderr)
        return 1
