"""Per-iteration NOPE time of the Taichi prototype against NumPy and the C++ core (issue
5), at N=128 (D=56) and N=160 (D=74), 4-sided pyramid, float32, in one run.

* Taichi: ``fwfs_rt.Nope`` on a ``backend="taichi"`` sensor, 10 iterations per
  ``reconstruct`` call from flat, wall clock in Python, per iteration (the frame's copy in
  and the result's copy out included); with 1 and 2 Taichi threads (``threads=`` on the
  sensor), each in its own subprocess: Taichi fixes its thread count at its first start
  in a process;
* NumPy: ``bench_nope.NumpyNope`` (the float32 iteration, one channel, numpy's FFT:
  single-threaded), 10 iterations per call, per iteration, timed in the same subprocess;
* C++: ``reconstruct`` with 10 iterations, timed in C++ (``time_calls``), 1 FFTW thread.

Taichi and NumPy are timed in `--rounds` interleaved rounds (each: a chunk of Taichi
calls and a chunk of NumPy calls, the order alternating between rounds), so that the
machine's drifts hit both alike: the ratio NumPy / Taichi is the median of the rounds'
ratios (each round's medians), with its spread (lowest and highest round); the times are
the medians over all calls. Before timing, each subprocess checks that the Taichi result
and the NumPy iteration agree. Taichi's start-up and its first calls (the kernels'
compilation, or their load from Taichi's offline cache on a later run) are printed per
subprocess. The load average is printed before and after: the figures are only
comparable on an otherwise idle machine. `--breakdown` adds, per size, the time of each
step of an iteration (its transform included: ``TaichiNopeCore.step_times``) and of the
2-D transforms alone (``fft.Fft2.time``), 1 Taichi thread. Run::

    cd bench && ../.venv/bin/python bench_taichi.py [--calls 50] [--rounds 5] [--breakdown]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

CASES = [(128, 56, 32), (160, 74, 40)]
ITERATIONS = 10
THREADS = (1, 2)


def _case(N, D, a):
    import fwfs_rt
    from fwfs_rt.sim.atmosphere import von_karman_phase

    pupil = fwfs_rt.disc_pupil(N, D)
    ms = fwfs_rt.masks.pyramid(N, a)
    truth = von_karman_phase(N, D, rms=0.3, seed=1) * (pupil > 0)
    return fwfs_rt, pupil, ms, truth


def _breakdown(fwfs_rt, sensor, solver, frame, N) -> dict:
    """Per-step times [us] of an iteration and the 2-D transforms' times [us]."""
    from taichi_kernels.fft import Fft2

    steps = solver._core.step_times(frame)
    fft = Fft2(N, "float32")
    fft.forward(np.random.default_rng(0).normal(size=(N, N)))
    pupil_blocks = sensor._core.column_blocks
    transforms = {"full": fft.time(), "pupil in (forward of a pupil field)": fft.time(in_blocks=pupil_blocks),
                  "pupil out (adjoint's last backward)": fft.time(-1.0, out_blocks=pupil_blocks)}
    return {"steps": steps, "transforms": transforms}


def worker(threads: int, calls: int, rounds: int, breakdown: bool) -> dict:
    """Taichi and NumPy per-iteration medians [us] and the rounds' ratios for every case,
    Taichi's timings (and the breakdown)."""
    import taichi_kernels
    from bench_nope import NumpyNope

    out = {"threads": threads, "cases": []}
    for N, D, a in CASES:
        fwfs_rt, pupil, ms, truth = _case(N, D, a)
        sensor = fwfs_rt.Sensor(pupil, ms, dtype="float32", backend="taichi", threads=threads)
        frame = sensor.intensity(truth)
        solver = fwfs_rt.Nope(sensor, iterations=ITERATIONS)
        ref = NumpyNope(pupil, ms.masks[0])
        got, want = solver.reconstruct(frame).phase, ref.run(frame, ITERATIONS)
        err = float(np.max(np.abs(got - want)) / np.max(np.abs(want)))
        assert err < 1e-3, f"N={N}: Taichi and NumPy iterations differ by {err:.1e}"
        runs = {"taichi": lambda: solver.reconstruct(frame), "numpy": lambda: ref.run(frame, ITERATIONS)}
        for fn in runs.values():  # warm-up
            fn()
        samples = {"taichi": [], "numpy": []}
        ratios = []
        chunk = max(1, calls // rounds)
        for r in range(rounds):
            medians = {}
            for name in (("taichi", "numpy") if r % 2 == 0 else ("numpy", "taichi")):
                ns = []
                for _ in range(chunk):
                    t0 = time.perf_counter_ns()
                    runs[name]()
                    ns.append(time.perf_counter_ns() - t0)
                samples[name] += ns
                medians[name] = float(np.median(ns))
            ratios.append(medians["numpy"] / medians["taichi"])
        case = {"N": N, "D": D, "agreement": err, "ratio": float(np.median(ratios)), "ratio_min": min(ratios),
                "ratio_max": max(ratios),
                **{k: float(np.median(v)) / 1e3 / ITERATIONS for k, v in samples.items()}}
        if breakdown:
            case["breakdown"] = _breakdown(fwfs_rt, sensor, solver, frame, N)
        out["cases"].append(case)
    out["timings"] = taichi_kernels.timings()
    return out


def cpp_medians(calls: int) -> list:
    """C++ per-iteration medians [us], timed in C++."""
    res = []
    for N, D, a in CASES:
        fwfs_rt, pupil, ms, truth = _case(N, D, a)
        sensor = fwfs_rt.Sensor(pupil, ms, dtype="float32")
        solver = fwfs_rt.Nope(sensor, iterations=ITERATIONS)
        frame = sensor.intensity(truth)
        solver._core.time_calls(frame, 20)  # warm-up
        res.append(float(np.median(solver._core.time_calls(frame, max(200, calls)))) / 1e3 / ITERATIONS)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=30, help="timed calls per figure (default 30)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds the calls are split into (default 5)")
    ap.add_argument("--breakdown", action="store_true", help="time each step of an iteration (1 Taichi thread)")
    ap.add_argument("--worker", type=int, default=0, help=argparse.SUPPRESS)  # Taichi threads, internal
    args = ap.parse_args(argv)
    rounds = max(1, min(args.rounds, args.calls))
    if args.worker:
        print(json.dumps(worker(args.worker, args.calls, rounds, args.breakdown)))
        return 0
    load0 = os.getloadavg()
    cpp = cpp_medians(args.calls)
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    here = os.path.dirname(os.path.abspath(__file__))
    workers = []
    for threads in THREADS:
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", str(threads), "--calls", str(args.calls),
               "--rounds", str(rounds)] + (["--breakdown"] if args.breakdown and threads == 1 else [])
        done = subprocess.run(cmd, cwd=here, env=env, check=True, capture_output=True, text=True)
        workers.append(json.loads(done.stdout.strip().splitlines()[-1]))
    load1 = os.getloadavg()
    chunk = max(1, args.calls // rounds)
    print(f"## NOPE per iteration: Taichi prototype, NumPy, C++ core (4-sided pyramid, float32, "
          f"{ITERATIONS} iterations per call; Taichi and NumPy in {rounds} interleaved rounds of {chunk} calls; "
          f"{os.cpu_count()} cores, load average {load0[0]:.2f} before, {load1[0]:.2f} after)\n")
    print("| N | D | Taichi threads | Taichi [us] | NumPy [us] | C++ [us] | NumPy / Taichi | (rounds: min-max) "
          "| Taichi / C++ |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for c, (N, D, _) in enumerate(CASES):
        for w in workers:
            r = w["cases"][c]
            print(f"| {N} | {D} | {w['threads']} | {r['taichi']:.0f} | {r['numpy']:.0f} | {cpp[c]:.0f} | "
                  f"{r['ratio']:.2f} | {r['ratio_min']:.2f}-{r['ratio_max']:.2f} | {r['taichi'] / cpp[c]:.1f} |")
    print()
    for w in workers:
        t = w["timings"]
        first = ", ".join(f"{k} {v:.2f} s" for k, v in t["first_call_seconds"].items())
        threads = f"{w['threads']} thread" + ("s" if w["threads"] > 1 else "")
        print(f"Taichi, {threads}: start-up {t['startup_seconds']:.2f} s; first calls: {first}")
    for r in workers[0]["cases"]:
        if "breakdown" not in r:
            continue
        b = r["breakdown"]
        total = sum(t for _, _, t in b["steps"])
        print(f"\n### One iteration's steps, N={r['N']} (each with the transform it leaves pending; "
              f"sum {total:.0f} us)\n")
        print("| step | j | [us] |")
        print("|---|---:|---:|")
        for name, j, t in b["steps"]:
            print(f"| {name} | {j} | {t:.1f} |")
        print("\n2-D transforms alone [us]: " + ", ".join(f"{k} {v:.1f}" for k, v in b["transforms"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
