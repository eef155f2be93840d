"""The latency harness (``fwfs-rt bench latency``): the float32 real-time pipeline timed
frame by frame in C++ over simulated frames, next to FFTW's best-plan floor measured in
the same run.

A case is a pupil of D subapertures on an N x N grid (``elt``: N = 160, D = 74, the 1 kHz
ELT case; else N = 64, D = 28), a 4-sided pyramid, the PCuReD seed, k NOPE iterations,
the regularised commands fit and the integrator (:class:`fwfs_rt.Pipeline`). Frames are
the sensor's images of von Karman phases fitted by the mirror (precomputed, cycled).
The frames and the floor -- 6 k best-plan N x N transforms (``_core.FftwBestF32``: FFTW's
own MEASURE plan, no flag restriction), the FFTs alone of k NOPE iterations -- are timed
in alternating blocks, so that both see the same load of a shared machine.

The floor is the fastest of ``PLANNINGS`` independent plannings (:func:`best_floor`).

Threads: a row's ``threads`` is the pipeline's (``Pipeline(threads=t)``: one frame
split over t threads, fwfs/pool.hpp), FFTW's own threads stay 1. With ``--pin`` and at
least as many CPUs as the most threads, the loop thread is pinned to the first CPU and a
row's workers to the next ones; with fewer, the process is pinned to the CPUs given.

Per row (k, threads): the frame's p50 / p90 / p99 / p99.9 / max, per-stage medians
(the pipeline's own records), the floor's percentiles, and the ratios that do not depend
on the machine's speed: ``ratio_p50`` (frame p50 / floor p50) and ``jitter_ratio``
((frame p99 / p50) / (floor p99 / p50)). A baseline comparison reads a previous JSON and
flags a row whose ``ratio_p50`` grew by more than ``tolerance`` (10 %): ratios only,
never absolute times.
"""

from __future__ import annotations

import ctypes
import json
import os
import pathlib

import numpy as np

from ._checks import integer

__all__ = ["CASES", "best_floor", "jitter_ratio", "measure", "compare_to_baseline", "write_outputs"]

#: (N, D) of the cases
CASES = {"elt": (160, 74), "small": (64, 28)}
PERCENTILES = {"p50": 50, "p90": 90, "p99": 99, "p99.9": 99.9}


def _percentiles(us: np.ndarray) -> dict:
    out = {k: float(np.percentile(us, q)) for k, q in PERCENTILES.items()}
    out["max"] = float(us.max())
    return out


#: independent plannings of the floor (best_floor): measured on this machine, the ratio
#: core / floor of one N = 160 transform spread over 0.1 between runs with one planning
#: (README, latency section, where the spread with several is given)
PLANNINGS = 3


def jitter_ratio(subject, floor) -> float:
    """(p99 / p50 of `subject`) / (p99 / p50 of `floor`): what a subject's own timings add
    to the spread of the machine's (the floor's), as a ratio independent of the speeds.
    Both: per-call times (any unit), timed in the same run."""
    s, f = np.asarray(subject, float), np.asarray(floor, float)
    if s.size == 0 or f.size == 0:
        raise ValueError("jitter_ratio: expected non-empty subject and floor timings")
    return float((np.percentile(s, 99) / np.percentile(s, 50)) / (np.percentile(f, 99) / np.percentile(f, 50)))


def best_floor(N: int, dtype: str = "float32", plannings: int = PLANNINGS, planner: str = "measure",
               calls: int = 60, block: int = 10):
    """FFTW's best N x N plan pair (``_core.FftwBestF32`` / ``F64``): the fastest of
    `plannings` independent plannings. Each planning forgets FFTW's accumulated wisdom
    first (``fresh=True``), so it times its candidates anew and may keep another plan
    (FFTW_MEASURE's choice moves between runs on a loaded machine); the candidates are
    then timed in alternating blocks of `block` calls of one forward and one backward
    transform, `calls` each, and the one of least median is returned. planner:
    "measure" or "patient"."""
    from fwfs_rt import _core

    plannings = integer("plannings", plannings, minimum=1)
    calls = integer("calls", calls, minimum=1)
    block = integer("block", block, minimum=1)
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype: expected 'float32' or 'float64', got {dtype!r}")
    if planner not in ("measure", "patient"):
        raise ValueError(f"planner: expected 'measure' or 'patient', got {planner!r}")
    cls = _core.FftwBestF32 if dtype == "float32" else _core.FftwBestF64
    plans = [cls(N, planner, fresh=True) for _ in range(plannings)]
    if plannings == 1:
        return plans[0]
    times = [[] for _ in plans]
    for _ in range(max(1, calls // block)):
        for t, p in zip(times, plans):
            t.append(p.time_calls(block, 1, 1))
    medians = [float(np.median(np.concatenate(t))) for t in times]
    return plans[int(np.argmin(medians))]


def _frames(sensor, dm, pupil, D: int, count: int, seed: int) -> np.ndarray:
    from .sim.atmosphere import von_karman_phase

    N = pupil.shape[0]
    out = np.empty((count, N, N), np.float32)
    for k in range(count):
        phi = von_karman_phase(N, D, rms=0.5, seed=seed + k) * (pupil > 0)
        out[k] = sensor.intensity(dm.phase(dm.fit(phi)))
    return out


def pin_and_lock(pin=None, mlock: bool = False, threads: int = 1) -> dict:
    """Pins this process to the CPUs `pin` (sched_setaffinity) and locks its memory
    (mlockall, current and future pages) when asked; returns what was done (a lock the
    system refuses is reported, not raised). With `threads` > 1 and at least `threads`
    CPUs, only this (the loop) thread is pinned, to pin[0]: the pool's workers get the
    next ones (:func:`worker_pins`)."""
    done = {"pinned": None, "mlocked": False}
    if pin:
        cpus = [integer("--pin", c, minimum=0) for c in pin]
        if threads > 1 and len(cpus) >= threads:
            cpus = cpus[:1]
        cpus = set(cpus)
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, AttributeError) as e:
            raise ValueError(f"--pin: cannot pin to CPUs {sorted(cpus)}: {e}") from None
        done["pinned"] = sorted(cpus)
    if mlock:
        libc = ctypes.CDLL(None, use_errno=True)
        MCL_CURRENT, MCL_FUTURE = 1, 2
        done["mlocked"] = libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0
        if not done["mlocked"]:
            done["mlock_error"] = os.strerror(ctypes.get_errno())
    return done


def worker_pins(pin, threads: int):
    """The CPUs of a pipeline's `threads - 1` workers: pin[1:threads] when `pin` names at
    least `threads` CPUs, else None (not pinned; the process is, see pin_and_lock)."""
    if not pin or threads < 2 or len(pin) < threads:
        return None
    return [int(c) for c in pin[1:threads]]


def measure(elt: bool = False, iterations=(1, 3, 5), frames: int = 2000, threads=(1,), block: int = 50,
            distinct: int = 16, seed: int = 0, progress=None, plannings: int = PLANNINGS,
            pin=None) -> dict:
    """Runs the harness; returns the result dict written to JSON (see the module doc).
    `frames` timed frames per row, in blocks of `block` alternating with as many floor
    calls; `distinct` simulated frames cycled; the floor's plan is the fastest of
    `plannings` independent plannings (best_floor)."""
    import fwfs_rt

    frames = integer("--frames", frames, minimum=1)
    block = max(1, min(integer("block", block, minimum=1), frames))
    its = [integer("--iterations", k, minimum=0) for k in iterations]
    ths = [integer("--threads", t, minimum=1) for t in threads]
    N, D = CASES["elt" if elt else "small"]
    pupil = fwfs_rt.disc_pupil(N, D)
    masks = fwfs_rt.masks.pyramid(N, N // 4)
    sensor0 = fwfs_rt.Sensor(pupil, masks, dtype="float32")
    dm = fwfs_rt.FriedDM(D, pupil, dtype="float32")
    if progress:
        progress(f"N = {N}, D = {D}: calibrating PCuReD and simulating {distinct} frames ...")
    pc = fwfs_rt.PCuReD(sensor0, dm, domains=2, training=10)
    sim = _frames(sensor0, dm, pupil, D, distinct, seed)
    best = best_floor(N, "float32", plannings)
    rows = []
    for t in ths:
        for k in its:
            if progress:
                progress(f"k = {k} NOPE iterations, {t} thread(s): {frames} frames ...")
            pipe = fwfs_rt.Pipeline(sensor0, dm, seed=pc, iterations=k, dtype="float32", threads=t,
                                    pin=worker_pins(pin, t))
            pipe._core.time_frames(sim[:2])          # warm-up
            rec, floor = [], []
            done = 0
            while done < frames:
                m = min(block, frames - done)
                idx = (np.arange(done, done + m) % distinct)
                rec.append(pipe._core.time_frames(np.ascontiguousarray(sim[idx])))
                floor.append(best.time_calls(m, 3 * max(k, 1), 3 * max(k, 1)))
                done += m
            pipe.reset()
            rec = np.concatenate(rec).astype(float) / 1e3
            floor_us = np.concatenate(floor).astype(float) / 1e3
            frame = _percentiles(rec[:, 0])
            fl = _percentiles(floor_us)
            stages = {name: float(np.median(rec[:, 1 + s])) for s, name in enumerate(fwfs_rt.pipeline.STAGES)}
            rows.append({
                "iterations": k, "threads": t, "frames": frames,
                "frame_us": frame, "stages_median_us": stages,
                "floor": f"{6 * max(k, 1)} best-plan {N}x{N} transforms", "floor_us": fl,
                "ratio_p50": frame["p50"] / fl["p50"],
                "jitter_ratio": jitter_ratio(rec[:, 0], floor_us),
                "frame_us_all": rec[:, 0].tolist(), "floor_us_all": floor_us.tolist(),
            })
    return {"case": "elt" if elt else "small", "N": N, "D": D, "actuators": dm.actuators,
            "seed": "pcured", "best_plan_allocates": best.allocates, "floor_plannings": plannings, "rows": rows}


def table(result: dict) -> str:
    lines = [f"Latency, {result['case']} case (N = {result['N']}, D = {result['D']}, {result['actuators']} "
             f"actuators, PCuReD seed), per frame [us]; floor = FFTW's best plan in the same run",
             "| k | threads | p50 | p90 | p99 | p99.9 | max | preprocess | seed | nope | fit | control "
             "| floor p50 | frame / floor (p50) | jitter vs floor (p99/p50) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in result["rows"]:
        f, s = r["frame_us"], r["stages_median_us"]
        lines.append(f"| {r['iterations']} | {r['threads']} | {f['p50']:.0f} | {f['p90']:.0f} | {f['p99']:.0f} | "
                     f"{f['p99.9']:.0f} | {f['max']:.0f} | {s['preprocess']:.0f} | {s['seed']:.0f} | "
                     f"{s['nope']:.0f} | {s['fit']:.0f} | {s['control']:.0f} | {r['floor_us']['p50']:.0f} | "
                     f"{r['ratio_p50']:.2f} | {r['jitter_ratio']:.2f} |")
    return "\n".join(lines)


def compare_to_baseline(result: dict, baseline: dict, tolerance: float = 0.10) -> tuple[bool, list[str]]:
    """(ok, lines): each row of `result` against the baseline's row of the same
    iterations and threads; a ratio_p50 more than `tolerance` above the baseline's is a
    regression. Rows missing from the baseline are reported and not judged."""
    if not isinstance(baseline, dict) or not isinstance(baseline.get("rows"), list):
        raise ValueError("--baseline: expected a JSON file written by fwfs-rt bench latency (a 'rows' list)")
    if baseline.get("case") != result["case"]:
        raise ValueError(f"--baseline: it is of the {baseline.get('case')!r} case, this run is {result['case']!r}")
    old = {(r["iterations"], r["threads"]): r for r in baseline["rows"]}
    ok, lines = True, []
    for r in result["rows"]:
        key = (r["iterations"], r["threads"])
        if key not in old:
            lines.append(f"k = {key[0]}, {key[1]} thread(s): not in the baseline")
            continue
        was, now = float(old[key]["ratio_p50"]), r["ratio_p50"]
        bad = now > was * (1 + tolerance)
        ok = ok and not bad
        lines.append(f"k = {key[0]}, {key[1]} thread(s): frame / floor {now:.3f} vs baseline {was:.3f} "
                     f"({now / was - 1:+.1%}){'  REGRESSION' if bad else ''}")
    return ok, lines


def write_outputs(result: dict, output: pathlib.Path) -> list[pathlib.Path]:
    """latency.json (everything) and latency.png (histograms of frame and floor times)."""
    output.mkdir(parents=True, exist_ok=True)
    js = output / "latency.json"
    js.write_text(json.dumps(result, indent=1))
    paths = [js]
    from ._extras import require

    matplotlib = require("matplotlib", "plots", "fwfs-rt bench latency's histogram")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    fig, axes = plt.subplots(len(rows), 1, figsize=(7, 2.4 * len(rows)), squeeze=False)
    for ax, r in zip(axes[:, 0], rows):
        f, fl = np.asarray(r["frame_us_all"]), np.asarray(r["floor_us_all"])
        hi = np.percentile(np.concatenate([f, fl]), 99.5)
        bins = np.linspace(0, hi, 80)
        ax.hist(fl, bins=bins, alpha=0.6, label=f"floor: {r['floor']}")
        ax.hist(f, bins=bins, alpha=0.6, label=f"pipeline frame, k = {r['iterations']}, {r['threads']} thread(s)")
        ax.set_yscale("log")
        ax.set_xlabel("time per call [us]")
        ax.legend(fontsize=7)
    fig.suptitle(f"Latency, {result['case']} case (N = {result['N']}, D = {result['D']})")
    fig.tight_layout()
    png = output / "latency.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    paths.append(png)
    return paths
