"""Per-iteration NOPE time of the Taichi prototype against NumPy and the C++ core (issue
5), at N=128 (D=56) and N=160 (D=74), 4-sided pyramid, float32, in one run.

* Taichi: ``fwfs_rt.Nope`` on a ``backend="taichi"`` sensor, 10 iterations per
  ``reconstruct`` call from flat, wall clock in Python, per iteration (the frame's copy in
  and the result's copy out included); with 1 and 2 Taichi threads (``threads=`` on the
  sensor), each in its own subprocess: Taichi fixes its thread count at its first start
  in a process;
* NumPy: ``bench_nope.NumpyNope`` (the float32 iteration, one channel, numpy's FFT:
  single-threaded), 10 iterations per call, per iteration, timed in the same subprocess,
  in chunks alternating with the Taichi calls so that the machine's drifts hit both alike;
* C++: ``reconstruct`` with 10 iterations, timed in C++ (``time_calls``), 1 FFTW thread.

Medians over `--calls` calls. Before timing, each subprocess checks that the Taichi result
and the NumPy iteration agree. Taichi's start-up and its first calls (the kernels'
compilation, or their load from Taichi's offline cache on a later run) are printed per
subprocess. The load average is printed before and after: the figures are only
comparable on an otherwise idle machine. Run::

    .venv/bin/python bench/bench_taichi.py [--calls 30]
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


def worker(threads: int, calls: int) -> dict:
    """Taichi and NumPy per-iteration medians [us] for every case, Taichi's timings."""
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
        samples = {"taichi": [], "numpy": []}
        runs = {"taichi": lambda: solver.reconstruct(frame), "numpy": lambda: ref.run(frame, ITERATIONS)}
        chunk = max(1, min(10, calls))
        for _ in range(max(1, calls // chunk)):
            for name, fn in runs.items():
                for _ in range(chunk):
                    t0 = time.perf_counter_ns()
                    fn()
                    samples[name].append(time.perf_counter_ns() - t0)
        out["cases"].append({"N": N, "D": D, "agreement": err,
                             **{k: float(np.median(v)) / 1e3 / ITERATIONS for k, v in samples.items()}})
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
    ap.add_argument("--worker", type=int, default=0, help=argparse.SUPPRESS)  # Taichi threads, internal
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.worker, args.calls)))
        return 0
    load0 = os.getloadavg()
    cpp = cpp_medians(args.calls)
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    here = os.path.dirname(os.path.abspath(__file__))
    workers = []
    for threads in THREADS:
        done = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", str(threads), "--calls",
                               str(args.calls)], cwd=here, env=env, check=True, capture_output=True, text=True)
        workers.append(json.loads(done.stdout.strip().splitlines()[-1]))
    load1 = os.getloadavg()
    print(f"## NOPE per iteration: Taichi prototype, NumPy, C++ core (4-sided pyramid, float32, "
          f"{ITERATIONS} iterations per call, medians of {args.calls} calls; {os.cpu_count()} cores, "
          f"load average {load0[0]:.2f} before, {load1[0]:.2f} after)\n")
    print("| N | D | Taichi threads | Taichi [us] | NumPy [us] | C++ [us] | NumPy / Taichi | Taichi / C++ |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for c, (N, D, _) in enumerate(CASES):
        for w in workers:
            r = w["cases"][c]
            print(f"| {N} | {D} | {w['threads']} | {r['taichi']:.0f} | {r['numpy']:.0f} | {cpp[c]:.0f} | "
                  f"{r['numpy'] / r['taichi']:.2f} | {r['taichi'] / cpp[c]:.1f} |")
    print()
    for w in workers:
        t = w["timings"]
        first = ", ".join(f"{k} {v:.2f} s" for k, v in t["first_call_seconds"].items())
        threads = f"{w['threads']} thread" + ("s" if w["threads"] > 1 else "")
        print(f"Taichi, {threads}: start-up {t['startup_seconds']:.2f} s; first calls: {first}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
