"""The ELT pipeline frame (74 x 74, N = 160, PCuReD + 3 NOPE + fit + integrator, float32)
with the commands fit in each precision (``Pipeline(fit_precision=...)``) on 1 and 2
threads, timed interleaved in blocks with eighteen best-plan 160^2 transforms: per
pipeline the frame's median against the floor and the fit stage's median [us].

    python bench/fit_frame.py [--calls 300] [--pin LOOP WORKER] [--go FILE]

--go FILE: plan and calibrate, then wait for FILE to exist before timing (to time inside
a window started after the set-up)."""

import argparse
import os
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import fwfs_rt  # noqa: E402
from bench_latency import N, pcured_setup, race_raw  # noqa: E402
from fwfs_rt.latency import best_floor  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--pin", type=int, nargs=2, metavar=("LOOP", "WORKER"))
    ap.add_argument("--precisions", nargs="+", default=["double", "float", "float-refined"])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--go", type=pathlib.Path)
    a = ap.parse_args(argv)
    if a.pin:
        os.sched_setaffinity(0, {a.pin[0]})
    rng = np.random.default_rng(0)
    best = best_floor(N, "float32", 2, "measure")
    sensor, dm, pc, _, _, _ = pcured_setup(74, rng)
    frame = np.ascontiguousarray(sensor.intensity(0.1 * rng.normal(size=(N, N)) * sensor.pupil), np.float32)
    pipes = {(p, t): fwfs_rt.Pipeline(sensor, dm, seed=pc, iterations=3, dtype="float32", fit_precision=p,
                                      threads=t, pin=a.pin[1:] if (a.pin and t == 2) else None)
             for p in a.precisions for t in a.threads}
    fit = fwfs_rt.pipeline.STAGES.index("fit")
    stages = {k: [] for k in pipes}

    def frames(k, c):
        rec = pipes[k]._core.time_frames(np.repeat(frame[None], c, axis=0))
        stages[k].append(rec[:, 1 + fit])
        return rec[:, 0]

    if a.go:
        print(f"ready; waiting for {a.go}", file=sys.stderr, flush=True)
        while not a.go.exists():
            time.sleep(0.05)
    subjects = {k: (lambda c, k=k: frames(k, c)) for k in pipes}
    subjects["eighteen"] = lambda c: best.time_calls(c, 9, 9)
    raw = race_raw(subjects, a.calls)
    floor = np.median(raw["eighteen"]) / 1e3
    print(f"| fit precision | threads | frame [us] (p10) | frame / 18 best-plan transforms | fit stage [us] |")
    print("|---|---:|---:|---:|---:|")
    for k in pipes:
        fr = raw[k] / 1e3
        print(f"| {k[0]} | {k[1]} | {np.median(fr):.0f} ({np.percentile(fr, 10):.0f}) | "
              f"{np.median(fr) / floor:.2f} | {np.median(np.concatenate(stages[k])) / 1e3:.0f} |")
    print(f"\n18 best-plan transforms: {floor:.0f} us; {a.calls} calls each; load average "
          f"{os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
