"""Time per call of the linear reconstructors and the mirror, in one run.

For a 4-sided pyramid with n = 16, 32, 48 and 74 subapertures across (pupil of n
detector pixels, N = 48, 80, 112, 160), float32, each call timed in C++ (median and p99 over
`--calls` calls):

* MVM application, full-frame signal (actuators x N^2) and slopes signal
  (actuators x 2 n_pupil): one float gemv (its time does not depend on the matrix'
  values, so a random matrix of the calibrated shape is used: calibrating a 4300-actuator
  full-frame MVM would take ~1 GB);
* PCuReD (preprocessing + CuReD, calibrated taps, 2 x 2 domains at every size);
* the mirror's projection (least-squares fit of a phase to commands);
* at n = 74 (ELT-like sampling), PCuReD + k NOPE iterations per frame (k = 1, 3, 5),
  1 and 2 FFTW threads: the sum of PCuReD, the seed's mirror phase and NOPE.

Growth of PCuReD's time from n = 16 to 74 is printed against the growth of n_a (the
O(n_a) claim). Run::

    .venv/bin/python bench/bench_linear.py [--calls 1000] [--quick]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

import fwfs_rt
from fwfs_rt import _core

CASES = [(16, 48), (32, 80), (48, 112), (74, 160)]


def stats(ns):
    us = np.asarray(ns, np.float64) / 1e3
    return float(np.median(us)), float(np.percentile(us, 99))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    calls = 30 if args.quick else args.calls
    rng = np.random.default_rng(0)
    rows, pcured_us, actuators = [], [], []
    elt = None
    for n, N in CASES:
        print(f"n = {n}: calibrating PCuReD ...", file=sys.stderr, flush=True)
        pupil = fwfs_rt.disc_pupil(N, n)
        sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N // 4), dtype="float32")
        dm = fwfs_rt.FriedDM(n, pupil, dtype="float32")
        pc = fwfs_rt.PCuReD(sensor, dm, domains=2, training=10)   # the same 2 x 2 split at every size
        frame = sensor.intensity(0.1 * rng.normal(size=(N, N)) * pupil)
        sx, sy = (np.ascontiguousarray(s, np.float32) for s in pc._slopes(frame))
        na = dm.actuators
        full = _core.MVMF32(N, "full-frame")
        full.set_reconstructor(rng.normal(size=(na, full.signal_length)).astype(np.float32),
                               np.zeros(full.signal_length, np.float32))
        geo = sensor.geometry_core()
        slopes = _core.MVMF32(N, "slopes", geo)
        slopes.set_reconstructor(rng.normal(size=(na, slopes.signal_length)).astype(np.float32),
                                 np.zeros(slopes.signal_length, np.float32))
        f32 = np.ascontiguousarray(frame, np.float32)
        row = {"n": n, "N": N, "actuators": na,
               "mvm_full": stats(full.time_calls(f32, calls)),
               "mvm_slopes": stats(slopes.time_calls(f32, calls)),
               "pcured": stats(pc._core.time_calls(sx, sy, calls)),
               "fit": stats(dm._core.time_calls(calls, True))}
        rows.append(row)
        pcured_us.append(row["pcured"][0])
        actuators.append(na)
        if n == 74:
            elt = (sensor, dm, pc, frame, pupil, row)
    print("## Linear reconstructors and mirror, float32, times per call [us] (median / p99), "
          "timed in C++\n")
    print("| subapertures | N | actuators | MVM full-frame | MVM slopes | PCuReD | mirror fit | PCuReD per actuator [ns] |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        cells = " | ".join(f"{r[k][0]:.0f} / {r[k][1]:.0f}" for k in ("mvm_full", "mvm_slopes", "pcured", "fit"))
        print(f"| {r['n']} | {r['N']} | {r['actuators']} | {cells} | {r['pcured'][0] * 1e3 / r['actuators']:.0f} |")
    print(f"\nPCuReD time growth 16 -> 74: {pcured_us[-1] / pcured_us[0]:.1f}x for "
          f"{actuators[-1] / actuators[0]:.1f}x the actuators (O(n_a): equal ratios)\n")
    sensor, dm, pc, frame, pupil, row = elt
    print("| PCuReD + k NOPE at 74 x 74 (N = 160) | threads | PCuReD [us] | mirror phase [us] "
          "| NOPE [us] | total per frame [us] |")
    print("|---|---:|---:|---:|---:|---:|")
    seed_phase = stats(dm._core.time_calls(calls, False))[0]
    for threads in (1, 2):
        s = fwfs_rt.Sensor(pupil, sensor.mask_set, dtype="float32", threads=threads)
        f = s.intensity(0.1 * rng.normal(size=pupil.shape) * pupil)
        for k in (1, 3, 5):
            nope = fwfs_rt.Nope(s, iterations=k)
            t_n = stats(nope._core.time_calls(f, calls))[0]
            total = row["pcured"][0] + seed_phase + t_n
            print(f"| k = {k} | {threads} | {row['pcured'][0]:.0f} | {seed_phase:.0f} | {t_n:.0f} | {total:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
