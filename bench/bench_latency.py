"""Latency against FFTW's floor at ELT scale, every ratio measured in one run.

The floor is FFTW's own best plan (``_core.FftwBestF32``: FFTW_MEASURE, no flag
restriction; its solvers may allocate, which the core's plans may not), the fastest of
``--plannings`` independent plannings (``fwfs_rt.latency.best_floor``: one planning's
choice moves between runs, and with it every ratio). Every row is
timed call by call in C++, interleaved with the floor of its ratio, in each of
``--rounds`` rounds; each ratio is reported as its
median over the rounds with the spread (min - max) between rounds. Rows (float32, single
thread):

Each row's subject and floor are timed in alternating blocks of 10 calls (the machine
is shared: both see the same load); ratios are of medians, and of 10th percentiles
("p10": the least disturbed calls, the steadier figure on a loaded machine).

* each core transform (``_core.FftF32``: forward, backward) vs the best plan of its
  size, at N = 128 and 160 (target <= 1.1), also in float64;
* one NOPE iteration at N = 160, D = 74: (time of 3 iterations - time of 1) / 2 from
  flat, against six best-plan transforms (target <= 1.15); also the 1-iteration call;
* PCuReD at 74 x 74 against one best-plan 160^2 transform (target <= 1) and its time per
  actuator at 16, 32 and 74 subapertures (target: flat, O(n_a));
* the ELT pipeline frame (``fwfs_rt.Pipeline``, float32: PCuReD seed, 3 NOPE iterations,
  the commands fit and the integrator, N = 160, 74 x 74) against eighteen best-plan
  transforms (target <= 1.25), and its jitter: the frame's p99 / p50 over that of the
  eighteen transforms' calls in the same run (``fwfs_rt.latency.jitter_ratio``; target
  <= 1.05);
* the same frame split over 2 threads (``Pipeline(threads=2)``: fwfs/pool.hpp, a worker
  spinning between frames) against the 1-thread frame, timed interleaved with it
  (target: 1 thread / 2 threads >= 1.6), and the per-stage medians of both (the
  pipeline's records: preprocessing, the seed, NOPE and the commands fit are split over
  the threads, the controller is not), and the seed and fit stages' medians as multiples of one best-plan 160^2
  transform (the eighteen's median / 18, same race).
  ``--pin A B`` pins the loop thread to CPU A and the worker to CPU B. The speedup needs
  two idle cores: on a loaded machine the worker's share waits for a core.

Run::

    .venv/bin/python bench/bench_latency.py [--calls 400] [--rounds 3] [--quick] \
        [--plannings 3] [--planner measure|patient] [--json FILE] [--pin A B]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

import numpy as np

import fwfs_rt
from fwfs_rt import _core
from fwfs_rt.latency import best_floor, jitter_ratio

N, D = 160, 74


def race_raw(subjects, calls, block=10):
    """Times every subject (name -> f(calls) returning per-call ns) in blocks of `block`
    calls, round-robin, until each has `calls` calls: the subjects see the same load
    (the machine is shared). Returns name -> per-call times [ns]."""
    out = {k: [] for k in subjects}
    for _ in range(max(1, calls // block)):
        for k, f in subjects.items():
            out[k].append(np.asarray(f(block)))
    return {k: np.concatenate(v).astype(float) for k, v in out.items()}


def race(subjects, calls, block=10):
    """race_raw's name -> (median, 10th percentile) [us]."""
    return {k: (float(np.median(v)) / 1e3, float(np.percentile(v, 10)) / 1e3)
            for k, v in race_raw(subjects, calls, block).items()}


def pcured_setup(n, rng):
    Ng = int(round(n * N / D / 2)) * 2   # the ELT's sampling ratio N / D at every size
    pupil = fwfs_rt.disc_pupil(Ng, n)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(Ng, Ng // 4), dtype="float32")
    dm = fwfs_rt.FriedDM(n, pupil, dtype="float32")
    pc = fwfs_rt.PCuReD(sensor, dm, domains=2, training=10)
    frame = sensor.intensity(0.1 * rng.normal(size=(Ng, Ng)) * pupil)
    sx, sy = (np.ascontiguousarray(s, np.float32) for s in pc._slopes(frame))
    return sensor, dm, pc, frame, sx, sy


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=400, help="calls per timed row")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (the spread is between them)")
    ap.add_argument("--quick", action="store_true", help="40 calls, 2 rounds, PCuReD at 16 and 74 only")
    ap.add_argument("--plannings", type=int, default=3, help="independent plannings of each floor (the fastest kept)")
    ap.add_argument("--planner", choices=("measure", "patient"), default="measure", help="the floors' FFTW planner")
    ap.add_argument("--json", type=pathlib.Path, help="also write the rows (every round's value) to this JSON file")
    ap.add_argument("--pin", type=int, nargs=2, metavar=("LOOP", "WORKER"),
                    help="pin this (the loop) thread to CPU LOOP and the 2-thread pipeline's worker to WORKER")
    args = ap.parse_args(argv)
    if args.plannings < 1:
        ap.error("--plannings: expected an integer >= 1")
    if args.pin:
        os.sched_setaffinity(0, {args.pin[0]})
    calls, rounds = (40, 2) if args.quick else (args.calls, args.rounds)
    rng = np.random.default_rng(0)

    print("planning and calibrating ...", file=sys.stderr, flush=True)
    ffts = {}
    for dt, core_cls in (("float32", _core.FftF32), ("float64", _core.FftF64)):
        for n in (128, 160):
            core = core_cls(n)
            ffts[(dt, n)] = (core, best_floor(n, dt, args.plannings, args.planner))
    best160 = ffts[("float32", 160)][1]
    pc_sizes = (16, 74) if args.quick else (16, 32, 74)
    pcs = {n: pcured_setup(n, rng) for n in pc_sizes}
    sensor, dm, pc, _, sx, sy = pcs[74]
    pupil = sensor.pupil
    frame = np.ascontiguousarray(sensor.intensity(0.1 * rng.normal(size=(N, N)) * pupil), np.float32)
    nope1, nope3 = fwfs_rt.Nope(sensor, iterations=1), fwfs_rt.Nope(sensor, iterations=3)
    pipe = fwfs_rt.Pipeline(sensor, dm, seed=pc, iterations=3, dtype="float32")
    pipe2 = fwfs_rt.Pipeline(sensor, dm, seed=pc, iterations=3, dtype="float32", threads=2,
                             pin=args.pin[1:] if args.pin else None)
    stage_names = fwfs_rt.pipeline.STAGES

    rows: dict[str, list[float]] = {}

    def add(key, value):
        rows.setdefault(key, []).append(value)

    def add_ratio(key, t, ref):
        add(key, t[0] / ref[0])
        add(key + " (p10)", t[1] / ref[1])

    for r in range(rounds):
        print(f"round {r + 1} / {rounds} ...", file=sys.stderr, flush=True)
        for (dt, n), (core, best) in ffts.items():
            for name, fb in (("forward", (1, 0)), ("backward", (0, 1))):
                t = race({"core": lambda c, core=core, fb=fb: core.time_calls(c, *fb),
                          "best": lambda c, best=best, fb=fb: best.time_calls(c, *fb)}, calls)
                add_ratio(f"{dt} N={n} {name} / best plan", t["core"], t["best"])
        t = race({"nope1": lambda c: nope1._core.time_calls(frame, c),
                  "nope3": lambda c: nope3._core.time_calls(frame, c),
                  "six": lambda c: best160.time_calls(c, 3, 3)}, calls)
        add_ratio("NOPE 1-iteration call / 6 best-plan transforms", t["nope1"], t["six"])
        add_ratio("NOPE 3-iteration call / 18 best-plan transforms", t["nope3"], tuple(3 * v for v in t["six"]))
        add_ratio("NOPE iteration, (3 - 1) / 2 / 6 best-plan transforms",
                  tuple((a - b) / 2 for a, b in zip(t["nope3"], t["nope1"])), t["six"])
        subjects = {n: (lambda c, p=pcs[n][2], x=pcs[n][4], y=pcs[n][5]: p._core.time_calls(x, y, c))
                    for n in pc_sizes}
        subjects["one"] = lambda c: best160.time_calls(c, 1, 0)
        t = race(subjects, calls)
        for n in pc_sizes:
            add(f"PCuReD {n}x{n} per actuator [ns]", t[n][0] * 1e3 / pcs[n][1].actuators)
        add_ratio("PCuReD 74x74 / 1 best-plan 160^2 transform", t[74], t["one"])
        pipe.reset(), pipe2.reset()
        stages = {1: [], 2: []}

        def frames(p, c, key):
            rec = p._core.time_frames(np.repeat(frame[None], c, axis=0))   # wall, then the record's stages
            stages[key].append(rec[:, 1:])
            return rec[:, 0]

        raw = race_raw({"pipe": lambda c: frames(pipe, c, 1),
                        "pipe2": lambda c: frames(pipe2, c, 2),
                        "eighteen": lambda c: best160.time_calls(c, 9, 9)}, calls)
        pipe.reset(), pipe2.reset()
        t = {k: (float(np.median(v)) / 1e3, float(np.percentile(v, 10)) / 1e3) for k, v in raw.items()}
        add_ratio("ELT pipeline frame / 18 best-plan transforms", t["pipe"], t["eighteen"])
        add("ELT pipeline frame jitter, (p99/p50) / that of 18 best-plan transforms",
            jitter_ratio(raw["pipe"], raw["eighteen"]))
        add("ELT pipeline frame [us] (this machine)", t["pipe"][0])
        add("18 best-plan transforms [us] (this machine)", t["eighteen"][0])
        add_ratio("ELT pipeline frame, 1 thread / 2 threads (speedup)", t["pipe"], t["pipe2"])
        add_ratio("ELT pipeline frame, 2 threads / 18 best-plan transforms", t["pipe2"], t["eighteen"])
        med = {k: np.median(np.concatenate(v), axis=0) / 1e3 for k, v in stages.items()}
        for s, name in enumerate(stage_names):
            if name in ("preprocess", "seed", "nope", "fit", "control"):
                add(f"ELT {name} stage [us], 1 thread", med[1][s])
                add(f"ELT {name} stage [us], 2 threads", med[2][s])
            if name in ("seed", "fit"):
                # the stage's median against one best-plan 160^2 transform of the same race
                one = t["eighteen"][0] / 18
                add(f"ELT {name} stage / 1 best-plan 160^2 transform, 1 thread", med[1][s] / one)
                add(f"ELT {name} stage / 1 best-plan 160^2 transform, 2 threads", med[2][s] / one)

    targets = {"/ best plan": 1.1, "NOPE iteration": 1.15, "PCuReD 74x74 /": 1.0, "ELT pipeline frame /": 1.25,
               "jitter": 1.05, "(speedup)": -1.6}
    print(f"## Latency against FFTW's best plan (float32 unless said; {rounds} interleaved rounds of "
          f"{calls} calls; median [min - max] over rounds)\n")
    print("| row | ratio or figure | target |")
    print("|---|---:|---|")
    for key, values in rows.items():
        v = np.asarray(values)
        target = next((f"<= {t}" if t > 0 else f">= {-t}" for k, t in targets.items() if k in key), "")
        if "per actuator" in key:
            target = "flat in n"
        print(f"| {key} | {np.median(v):.2f} [{v.min():.2f} - {v.max():.2f}] | {target} |")
    print(f"\ncore plans may allocate: {pipe.fft_may_allocate} (2 threads: {pipe2.fft_may_allocate}); "
          f"best plan at 160 allocates: {best160.allocates}; floors: the fastest of {args.plannings} "
          f"{args.planner} planning(s); load average {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"calls": calls, "rounds": rounds, "plannings": args.plannings,
                                         "planner": args.planner, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
