"""Per-iteration NOPE time of the Taichi prototype against the C++ core and NumPy
(issue 5), at N=128 (D=56) and N=160 (D=74), 4-sided pyramid, float32, in one run.

* C++: ``reconstruct`` with 10 iterations from flat, timed in C++, per iteration;
* Taichi: the same through ``backend="taichi"`` (Python loop over Taichi kernels, FFTs
  handed to numpy), timed in Python, per iteration;
* NumPy: the iteration written in NumPy (``bench_nope.NumpyNope``);
* numpy FFTs alone: the 6 complex64 transforms of one iteration, to show what share of
  the Taichi path the hand-off to numpy's FFT is.

Taichi's start-up and each kernel's first-call compilation are printed too (paid once
per process). Run::

    .venv/bin/python bench/bench_taichi.py [--calls 30]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import fwfs_rt
import taichi_kernels
from bench_nope import NumpyNope
from fwfs_rt.atmosphere import von_karman_phase


def median_us(fn, calls):
    fn()
    t = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        fn()
        t.append(time.perf_counter_ns() - t0)
    return float(np.median(t)) / 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=30)
    args = ap.parse_args(argv)
    it = 10
    print("## NOPE per iteration: Taichi prototype, C++ core, NumPy (float32, 1 thread)\n")
    print("| N | D | C++ [us] | Taichi [us] | NumPy [us] | numpy FFTs of an iteration [us] "
          "| Taichi / C++ | NumPy / Taichi |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for N, D, a in ((128, 56, 32), (160, 74, 40)):
        pupil = fwfs_rt.disc_pupil(N, D)
        ms = fwfs_rt.masks.pyramid(N, a)
        truth = von_karman_phase(N, D, rms=0.3, seed=1) * (pupil > 0)
        cpp = fwfs_rt.Sensor(pupil, ms, dtype="float32")
        tai = fwfs_rt.Sensor(pupil, ms, dtype="float32", backend="taichi")
        frame = cpp.intensity(truth)
        n_cpp = fwfs_rt.Nope(cpp, iterations=it)
        n_tai = fwfs_rt.Nope(tai, iterations=it)
        t_cpp = float(np.median(n_cpp._core.time_calls(frame, 200))) / 1e3 / it
        t_tai = median_us(lambda: n_tai.reconstruct(frame), args.calls) / it
        ref = NumpyNope(pupil, ms.masks[0])
        t_np = median_us(lambda: ref.run(frame, 1), args.calls)
        z = (truth + 0j).astype(np.complex64)
        t_fft = median_us(lambda: [np.fft.fft2(z) for _ in range(3)] + [np.fft.ifft2(z) for _ in range(3)],
                          args.calls)
        print(f"| {N} | {D} | {t_cpp:.0f} | {t_tai:.0f} | {t_np:.0f} | {t_fft:.0f} | "
              f"{t_tai / t_cpp:.1f} | {t_np / t_tai:.2f} |")
    t = taichi_kernels.timings()
    print(f"\nTaichi start-up {t['startup_seconds']:.2f} s; first calls (compilation) "
          + ", ".join(f"{k} {v:.2f} s" for k, v in t["first_call_seconds"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
