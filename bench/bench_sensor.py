"""Benchmark of the sensor operators: ``intensity(phi) + adjoint(phi, r)``.

What it measures
----------------
One call of ``Sensor.intensity(phi, out=...)`` followed by one call of
``Sensor.adjoint(phi, r, out=...)`` (preallocated float32 ``out`` arrays) for a
4-sided pyramid (one channel), float32, at

* N=160, D=74, offset 40 (ELT-like detector sampling), and
* N=128, D=56, offset 32,

with 1 and 2 FFTW threads, against

(a) NumPy: a plain NumPy implementation of the same two operators written in this
    script (complex64/float32 arrays, ``numpy.fft.fft2``/``ifft2``, temporaries
    allocated per call, single-threaded; NumPy >= 2 computes a complex64 FFT in single
    precision with pocketfft, older NumPy in double precision internally);
(b) FFTW only: the same number of FFTs alone, ``fwfs_rt._core.FftF32(N, threads)``
    running 3 forward + 3 backward in-place N x N single-precision transforms on its
    own aligned buffer (two calls, GIL released), i.e. the floor set by the transforms.

FFT count assumed: ``intensity(phi)`` sets the phase (F(u), then F^-1(M . F(u))): 2
FFTs; ``adjoint(phi, r)`` sets the phase again (2) and applies the adjoint
(F(A . r), F^-1(conj(M) . .)): 2 more, 4 in all; together 6 FFTs of N x N.

Before timing, the NumPy reference and the core are checked to agree (max absolute
difference <= 1e-4 of the reference's max absolute value, for both operators), so that
both columns time the same computation.

Each figure is the distribution of many calls, each timed alone with
``time.perf_counter_ns`` after a warm-up; the three implementations are measured in
interleaved chunks in one run, so that slow drifts of the machine hit all of them. The
table gives medians (and the core's 99th percentile) in microseconds, the speed-up
NumPy/fwfs_rt and the overhead ratio fwfs_rt/FFTW-only (1 = nothing but the FFTs).

How to run
----------
From the repository, with the package installed in ``.venv``::

    .venv/bin/python bench/bench_sensor.py [--calls 2000] [--quick] [--json out.json]

``--quick`` takes few calls (a smoke test); progress goes to stderr, the table to stdout.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time

import numpy as np

import fwfs_rt
from fwfs_rt import _core

#: (N, D, pyramid offset [pixels])
CASES = [(160, 74.0, 40.0), (128, 56.0, 32.0)]
THREADS = [1, 2]
FFTS_INTENSITY = 2
FFTS_ADJOINT = 4
FFTS_TOTAL = FFTS_INTENSITY + FFTS_ADJOINT  # 6: 3 forward + 3 backward
TOLERANCE = 1e-4  # relative to the max |reference|


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---- plain NumPy reference ------------------------------------------------------------
class NumpySensor:
    """The same operators in plain NumPy, float32/complex64, no pixel weights.

    u = chi exp(-i phi); A_c = ifft2(M_c . fft2(u)); I = sum_c w_c |A_c|^2;
    I'(phi)^* r = sum_c w_c 2 Re(i conj(u) . ifft2(conj(M_c) . fft2(A_c . r))).
    """

    def __init__(self, pupil, mask_set):
        self.chi = np.ascontiguousarray(pupil, dtype=np.float32)
        self.masks = [np.fft.ifftshift(m).astype(np.complex64) for m in mask_set.masks]
        self.weights = [np.float32(w) for w in mask_set.weights]

    def _fields(self, phi):
        u = self.chi * np.exp(-1j * phi)  # complex64 (phi float32, weak Python scalar)
        U = np.fft.fft2(u)
        return u, [np.fft.ifft2(m * U) for m in self.masks]

    def intensity(self, phi):
        _, fields = self._fields(phi)
        out = np.zeros(self.chi.shape, np.float32)
        for w, a in zip(self.weights, fields):
            out += w * (a.real * a.real + a.imag * a.imag)
        return out

    def adjoint(self, phi, r):
        u, fields = self._fields(phi)
        acc = np.zeros(self.chi.shape, np.complex64)
        for w, m, a in zip(self.weights, self.masks, fields):
            acc += w * (np.conj(m) * np.fft.fft2(a * r))
        z = np.fft.ifft2(acc)
        return (2 * (1j * np.conj(u) * z).real).astype(np.float32, copy=False)


# ---- statistics ------------------------------------------------------------------------
def stats_us(samples_ns) -> dict:
    a = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return {
        "median_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "mean_us": float(a.mean()),
        "min_us": float(a.min()),
        "max_us": float(a.max()),
        "calls": int(a.size),
    }


def time_chunk(fn, n: int, sink: list) -> None:
    clock = time.perf_counter_ns
    for _ in range(n):
        t0 = clock()
        fn()
        sink.append(clock() - t0)


def check_agreement(sensor, ref, phi, r, label: str) -> dict:
    N = phi.shape[0]
    i_core = sensor.intensity(phi, out=np.empty((N, N), np.float32))
    g_core = sensor.adjoint(phi, r, out=np.empty((N, N), np.float32))
    i_ref = ref.intensity(phi)
    g_ref = ref.adjoint(phi, r)
    assert i_core.dtype == np.float32 and i_ref.dtype == np.float32
    assert g_core.dtype == np.float32 and g_ref.dtype == np.float32
    out = {}
    for name, a, b in (("intensity", i_core, i_ref), ("adjoint", g_core, g_ref)):
        scale = float(np.max(np.abs(b)))
        err = float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))
        rel = err / scale
        assert scale > 0 and rel <= TOLERANCE, (
            f"{label}: {name}: core and NumPy reference differ by {rel:.3g} of the max "
            f"(tolerance {TOLERANCE:g})")
        out[name] = rel
    return out


def run_case(N, D, offset, threads, calls, warmup, chunk, rng) -> dict:
    label = f"N={N} D={D:g} threads={threads}"
    pupil = fwfs_rt.disc_pupil(N, D)
    ms = fwfs_rt.masks.pyramid(N, offset)
    assert ms.channels == 1
    sensor = fwfs_rt.Sensor(pupil, ms, dtype="float32", threads=threads)
    ref = NumpySensor(pupil, ms)
    fft = _core.FftF32(N, threads=threads, planner="measure")

    # A turbulence-like phase of ~1 rad rms (smooth: low-pass filtered noise) and a
    # detector residual of the order of the intensity.
    k = np.fft.fftfreq(N)
    k2 = k[:, None] ** 2 + k[None, :] ** 2
    filt = np.where(k2 > 0, (k2 + 1e-4) ** (-11 / 12), 0.0)
    phi = np.fft.ifft2(filt * np.fft.fft2(rng.standard_normal((N, N)))).real
    phi *= pupil
    phi = (phi / np.std(phi[pupil > 0])).astype(np.float32)
    r = (rng.standard_normal((N, N)) * np.mean(sensor.intensity(phi))).astype(np.float32)

    agree = check_agreement(sensor, ref, phi, r, label)
    log(f"  {label}: core vs NumPy max rel. difference: intensity {agree['intensity']:.2e}, "
        f"adjoint {agree['adjoint']:.2e} (<= {TOLERANCE:g})")

    o_int = np.empty((N, N), np.float32)
    o_adj = np.empty((N, N), np.float32)
    half = FFTS_TOTAL // 2

    def core():
        sensor.intensity(phi, out=o_int)
        sensor.adjoint(phi, r, out=o_adj)

    def numpy_ref():
        ref.intensity(phi)
        ref.adjoint(phi, r)

    def fftw_only():
        fft.forward(half)
        fft.backward(half)

    methods = {"fwfs_rt": core, "numpy": numpy_ref, "fftw_only": fftw_only}
    samples = {k: [] for k in methods}
    for fn in methods.values():
        time_chunk(fn, warmup, [])
    gc.collect()
    gc_was = gc.isenabled()
    gc.disable()
    try:
        done = 0
        while done < calls:
            n = min(chunk, calls - done)
            for name, fn in methods.items():
                time_chunk(fn, n, samples[name])
            done += n
    finally:
        if gc_was:
            gc.enable()
    res = {"N": N, "D": D, "offset": offset, "threads": threads,
           "agreement_rel": agree}
    for name in methods:
        res[name] = stats_us(samples[name])
    res["speedup_numpy_over_fwfs_rt"] = res["numpy"]["median_us"] / res["fwfs_rt"]["median_us"]
    res["overhead_fwfs_rt_over_fftw"] = res["fwfs_rt"]["median_us"] / res["fftw_only"]["median_us"]
    log(f"  {label}: fwfs_rt {res['fwfs_rt']['median_us']:.1f} us, NumPy "
        f"{res['numpy']['median_us']:.1f} us, FFTW-only {res['fftw_only']['median_us']:.1f} us")
    return res


def table(results) -> str:
    lines = [
        "| N | D | threads | fwfs_rt [us] (median) | p99 [us] | NumPy [us] | FFTW-only [us] "
        "| NumPy/fwfs_rt (speed-up) | fwfs_rt/FFTW-only (overhead ratio) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        lines.append(
            f"| {r['N']} | {r['D']:g} | {r['threads']} | {r['fwfs_rt']['median_us']:.1f} "
            f"| {r['fwfs_rt']['p99_us']:.1f} | {r['numpy']['median_us']:.1f} "
            f"| {r['fftw_only']['median_us']:.1f} | {r['speedup_numpy_over_fwfs_rt']:.2f} "
            f"| {r['overhead_fwfs_rt_over_fftw']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=int, default=None,
                   help="timed calls per figure (default 2000; 50 with --quick)")
    p.add_argument("--quick", action="store_true", help="few calls: a smoke test")
    p.add_argument("--json", metavar="PATH", help="also write the figures to PATH (JSON)")
    args = p.parse_args(argv)
    calls = args.calls if args.calls is not None else (50 if args.quick else 2000)
    if calls < 1:
        p.error("--calls: expected >= 1")
    warmup = 5 if args.quick else 100
    chunk = 50

    cores = os.cpu_count()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = cores
    log(f"bench_sensor: {len(CASES) * len(THREADS)} configurations, {calls} timed calls "
        f"each (after {warmup} warm-up), interleaved in chunks of {chunk}")
    rng = np.random.default_rng(20240601)
    t_start = time.perf_counter()
    results = []
    for N, D, offset in CASES:
        for t in THREADS:
            log(f"[{len(results) + 1}/{len(CASES) * len(THREADS)}] N={N} D={D:g} "
                f"offset={offset:g} threads={t} ...")
            results.append(run_case(N, D, offset, t, calls, warmup, chunk, rng))
    elapsed = time.perf_counter() - t_start
    log(f"done in {elapsed:.1f} s")

    print("## fwfs_rt sensor benchmark: intensity(phi) + adjoint(phi, r), 4-sided pyramid, float32")
    print()
    print(f"- FFT count assumed: {FFTS_TOTAL} FFTs of N x N per iteration "
          f"(intensity {FFTS_INTENSITY} + adjoint {FFTS_ADJOINT}, the adjoint re-setting the "
          f"phase); FFTW-only = {FFTS_TOTAL // 2} forward + {FFTS_TOTAL // 2} backward "
          f"in-place FftF32 transforms (planner 'measure')")
    print(f"- machine: {cores} cores (os.cpu_count), {usable} usable by this process; "
          f"{platform.processor() or platform.machine()}; Python {platform.python_version()}, "
          f"NumPy {np.__version__}")
    print("- NumPy column: plain numpy.fft.fft2/ifft2 on complex64 arrays (NumPy >= 2: "
          "single-precision pocketfft; temporaries allocated per call; single-threaded, "
          "so the same code at both thread counts)")
    print(f"- each figure: {calls} calls timed one by one with time.perf_counter_ns after "
          f"{warmup} warm-up calls; medians unless noted; core == NumPy to "
          f"{TOLERANCE:g} of the max checked first")
    print()
    print(table(results))

    if args.json:
        doc = {
            "benchmark": "intensity(phi) + adjoint(phi, r)",
            "mask": "pyramid (4-sided, one channel)",
            "dtype": "float32",
            "ffts_per_iteration": FFTS_TOTAL,
            "calls": calls,
            "warmup": warmup,
            "cores": cores,
            "usable_cores": usable,
            "machine": platform.machine(),
            "processor": platform.processor(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "fwfs_rt": getattr(fwfs_rt, "__version__", None),
            "elapsed_s": elapsed,
            "results": results,
        }
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=2)
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
