"""Runs the libFuzzer targets of tests/fuzz (the C API's calibration loader and
`process`, under ASan + UBSan) for longer than CI does, and prints executions, corpus
growth and crashes per target.

    .venv/bin/python bench/fuzz.py                   # 600 s per target
    .venv/bin/python bench/fuzz.py --seconds 60 --targets process

Needs clang-14 and libclang-rt-14-dev (the README's set-up command installs them).
Builds into build/fuzz, writes the seed corpus (tests/fuzz/make_corpus.py) and the
corpus the fuzzer grows into build/fuzz/corpus/<target>, crash inputs into
build/fuzz/crashes/<target>. Exit status 1 when a target crashed.
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "fuzz"))

import make_corpus  # noqa: E402

TARGETS = ("calibration", "process")
# libFuzzer options shared with tests/test_fuzz.py: 10 s per input is a hang; memory
# limits below the loader's 1 GiB telemetry bound plus ASan's overhead
OPTIONS = ["-timeout=10", "-rss_limit_mb=3072", "-malloc_limit_mb=1280", "-max_len=100000", "-print_final_stats=1"]
ENV = dict(os.environ, ASAN_OPTIONS="allocator_may_return_null=1:detect_leaks=1",
           UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1")


def build(build_dir: Path, compiler: str = "clang++-14") -> Path:
    if shutil.which(compiler) is None:
        raise SystemExit(f"{compiler} is not on PATH: apt-get install clang-14 libclang-rt-14-dev")
    gen = ["-G", "Ninja"] if shutil.which("ninja") else []
    subprocess.run(["cmake", "-S", ROOT / "tests" / "fuzz", "-B", build_dir, *gen, f"-DCMAKE_CXX_COMPILER={compiler}",
                    "-DCMAKE_BUILD_TYPE=RelWithDebInfo"], check=True, stdout=subprocess.DEVNULL)
    subprocess.run(["cmake", "--build", build_dir, "--parallel", str(os.cpu_count() or 2)], check=True,
                   stdout=subprocess.DEVNULL)
    return build_dir


def run(build_dir: Path, target: str, seeds: Path, work: Path, *limits: str, timeout=None) -> dict:
    """Runs fuzz_<target> with the given limits (-max_total_time=..., -runs=...) on a
    corpus in `work` seeded from `seeds`; its executions, seconds, corpus sizes, new
    coverage units and crash inputs."""
    corpus, crashes = work / "corpus" / target, work / "crashes" / target
    corpus.mkdir(parents=True, exist_ok=True)
    crashes.mkdir(parents=True, exist_ok=True)
    env = dict(ENV, FWFS_FUZZ_CALIBRATION=str(seeds / "process.fits"))
    seed_dir = seeds / ("load" if target == "calibration" else "process")
    cmd = [str(build_dir / f"fuzz_{target}"), *OPTIONS, *limits, f"-artifact_prefix={crashes}/", str(corpus),
           str(seed_dir)]
    start = time.monotonic()
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=work, timeout=timeout)
    out = res.stdout + res.stderr
    done = re.search(r"Done (\d+) runs in (\d+) second", out)
    execs = re.search(r"stat::number_of_executed_units:\s*(\d+)", out)
    cov = re.findall(r"cov: (\d+)", out)
    return {
        "target": target, "returncode": res.returncode, "output": out,
        "executions": int(execs.group(1)) if execs else (int(done.group(1)) if done else 0),
        "seconds": time.monotonic() - start,
        "seed_inputs": len(list(seed_dir.iterdir())), "corpus": len(list(corpus.iterdir())),
        "coverage": int(cov[-1]) if cov else 0,
        # libFuzzer's artifacts: crash-, leak-, timeout-, oom- inputs fail; slow-unit- inputs
        # (over 10 s, e.g. on a loaded machine) are reported but are not failures
        "crashes": sorted(p.name for p in crashes.iterdir() if not p.name.startswith("slow-unit-")),
        "slow_units": sorted(p.name for p in crashes.iterdir() if p.name.startswith("slow-unit-")),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=int, default=600, help="fuzzing time per target [s]")
    ap.add_argument("--targets", nargs="+", choices=TARGETS, default=list(TARGETS))
    ap.add_argument("--build-dir", type=Path, default=ROOT / "build" / "fuzz")
    args = ap.parse_args(argv)
    build_dir = build(args.build_dir)
    seeds = make_corpus.write(args.build_dir / "seeds")
    rows = []
    for t in args.targets:
        r = run(build_dir, t, seeds, args.build_dir, f"-max_total_time={args.seconds}")
        rows.append(r)
        if r["crashes"] or r["returncode"]:
            print(r["output"][-4000:], file=sys.stderr)
    print(f"\nlibFuzzer, ASan + UBSan, {args.seconds} s per target ({os.cpu_count()} cores, one fuzzing process)\n")
    print("| target | executions | executions/s | seed inputs | corpus after | coverage (cov) | crashes | slow units |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| fuzz_{r['target']} | {r['executions']} | {r['executions'] / max(r['seconds'], 1e-9):.0f} | "
              f"{r['seed_inputs']} | {r['corpus']} | {r['coverage']} | {len(r['crashes'])} | {len(r['slow_units'])} |")
    return 1 if any(r["crashes"] or r["returncode"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
