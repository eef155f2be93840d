"""Per-call latency of NOPE's ``reconstruct``, in one run.

For a 4-sided pyramid, float32, at N=160, D=74 (ELT-like detector sampling) and
N=128, D=56, with 1 and 2 FFTW threads and 1, 3, 5, 10 iterations per call:

* fwfs_rt: ``reconstruct(frame)`` from flat, timed call by call in C++
  (``_core.NopeF32.time_calls``: the latency an RTC sees, without Python) — median,
  p99 and max over `--calls` calls;
* FFT-only: the iteration's FFTs alone (3 + 3 n_c = 6 per iteration: 3 forward,
  3 backward, full N x N transforms with the sensor's own plans), timed the same way,
  interleaved with the NOPE calls;
* NumPy: the same iteration written in NumPy (complex64/float32), per iteration,
  timed in Python over fewer calls (it is slow).

Ratios printed: NumPy / fwfs_rt per iteration (target >= 10 single-threaded),
fwfs_rt / FFT-only per iteration (target <= 1.3), p99 / median (target <= 1.2).
Before timing, the NumPy iteration and the core are checked to agree.

Run::

    .venv/bin/python bench/bench_nope.py [--calls 2000] [--quick]
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time

import numpy as np

import fwfs_rt
from fwfs_rt.sim.atmosphere import von_karman_phase

CASES = [(160, 74, 40), (128, 56, 32)]
ITERATIONS = [1, 3, 5, 10]


class NumpyNope:
    """Paper eq. n2 in NumPy for one channel (the comparison of the benchmark)."""

    def __init__(self, pupil, mask):
        self.chi = pupil.astype(np.float32)
        self.M = np.fft.ifftshift(mask).astype(np.complex64)
        self.Mc = np.conj(self.M)

    def run(self, s, iterations, alpha=3.0):
        phi = np.zeros_like(s)
        prev = phi
        for k in range(iterations):
            psi = phi + np.float32((k - 1) / (k + alpha - 1)) * (phi - prev)
            u = self.chi * np.exp(-1j * psi).astype(np.complex64)
            A = np.fft.ifft2(self.M * np.fft.fft2(u))
            r = s - np.abs(A) ** 2
            z = np.fft.ifft2(self.Mc * np.fft.fft2(A * r))
            g = (2 * np.real(1j * np.conj(u) * z)).astype(np.float32)
            B = np.fft.ifft2(self.M * np.fft.fft2(-1j * g * u))
            dg = 2 * np.real(np.conj(A) * B)
            omega = np.float32(np.sum(g * g) / np.sum(dg * dg))
            prev, phi = phi, psi + omega * g
        return phi


def stats(ns):
    us = np.asarray(ns, dtype=np.float64) / 1e3
    return {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=2000, help="calls per figure (default 2000)")
    ap.add_argument("--numpy-calls", type=int, default=30, help="NumPy calls per case (default 30)")
    ap.add_argument("--quick", action="store_true", help="few calls: a smoke test")
    args = ap.parse_args(argv)
    calls = 50 if args.quick else args.calls
    np_calls = 3 if args.quick else args.numpy_calls
    rows = []
    for N, D, a in CASES:
        pupil = fwfs_rt.disc_pupil(N, D)
        ms = fwfs_rt.masks.pyramid(N, a)
        truth = von_karman_phase(N, D, rms=0.3, seed=1) * (pupil > 0)
        ref = NumpyNope(pupil, ms.masks[0])
        for threads in (1, 2):
            sensor = fwfs_rt.Sensor(pupil, ms, dtype="float32", threads=threads)
            frame = sensor.intensity(truth)
            # same computation: the core against the NumPy iteration
            got = fwfs_rt.Nope(sensor, iterations=3).reconstruct(frame).phase
            want = ref.run(frame, 3)
            err = np.max(np.abs(got - want)) / np.max(np.abs(want))
            assert err < 1e-3, f"core and NumPy iterations differ by {err:.1e}"
            t0 = time.perf_counter()
            ref.run(frame, 1)
            gc.disable()
            np_ns = []
            for _ in range(np_calls):
                t = time.perf_counter_ns()
                ref.run(frame, 1)
                np_ns.append(time.perf_counter_ns() - t)
            gc.enable()
            np_it = np.median(np_ns) / 1e3
            # all figures of a case in interleaved chunks, so that the machine's drifts
            # hit them alike
            solvers = {it: fwfs_rt.Nope(sensor, iterations=it) for it in ITERATIONS}
            samples = {it: [] for it in ITERATIONS}
            fft_samples = []
            chunk = min(100, calls)
            for sv in solvers.values():
                sv._core.time_calls(frame, 20)                 # warm-up
            for _ in range(max(1, calls // chunk)):
                fft_samples.append(sensor._core.time_fft_calls(chunk, 3, 3))
                for it, sv in solvers.items():
                    samples[it].append(sv._core.time_calls(frame, chunk))
            fft_it = stats(np.concatenate(fft_samples))["median"]
            for it in ITERATIONS:
                st = stats(np.concatenate(samples[it]))
                rows.append((N, D, threads, it, st, st["median"] / it, fft_it, np_it))
            log(f"N={N} threads={threads}: done ({time.perf_counter() - t0:.0f} s)")
    print(f"## NOPE reconstruct latency, 4-sided pyramid, float32 ({os.cpu_count()} cores; "
          f"{calls} calls per row, timed in C++; NumPy {np_calls} calls)\n")
    print("| N | D | threads | iterations | median [us] | p99 [us] | max [us] | per iteration [us] "
          "| FFT-only per iteration [us] | fwfs_rt / FFT-only | NumPy per iteration [us] "
          "| NumPy / fwfs_rt | p99 / median |")
    print("|" + "---:|" * 13)
    for N, D, threads, it, st, per_it, fft_it, np_it in rows:
        print(f"| {N} | {D} | {threads} | {it} | {st['median']:.0f} | {st['p99']:.0f} | "
              f"{st['max']:.0f} | {per_it:.0f} | {fft_it:.0f} | {per_it / fft_it:.2f} | "
              f"{np_it:.0f} | {np_it / per_it:.1f} | {st['p99'] / st['median']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
