"""The libFuzzer targets of tests/fuzz under ASan + UBSan, for a fixed short budget each
(the longer runs: bench/fuzz.py, figures in the README's "Fuzzing and sanitizers"):
fuzz_calibration (fwfs_pipeline_load on arbitrary bytes, checksums recomputed for half
the inputs) and fuzz_process (fwfs_pipeline_process on arbitrary frames). A target aborts
on any crash, sanitizer report, refused file without a message naming it, non-finite
command or refused frame that changed the commands; libFuzzer then exits non-zero and
writes the input. Needs clang-14 and libclang-rt-14-dev (FWFS_RT_NO_SANITIZERS=1 skips).
"""

import importlib.util
import sys

import pytest

from conftest import ROOT, require_clang

sys.path.insert(0, str(ROOT / "tests" / "fuzz"))      # make_corpus, which bench/fuzz.py imports too


def _bench_fuzz():
    spec = importlib.util.spec_from_file_location("fwfs_bench_fuzz", ROOT / "bench" / "fuzz.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module

# Each target runs until whichever comes first: 20 s or 20000 inputs, from libFuzzer
# seed 1. At the rates measured here (about 500 loads/s, 2000 frame sequences/s on one
# core) that is 20 s for the loader and ~10 s for process; the minimum executions
# asserted (1000) is well below either, so that a slow CI machine passes while a target
# that stops on its seeds (about 70 and 13 inputs) fails.
BUDGET = ["-max_total_time=20", "-runs=20000", "-seed=1"]
MIN_EXECUTIONS = 1000


@pytest.fixture(scope="module")
def fuzz(tmp_path_factory):
    require_clang("fuzzer")
    import make_corpus

    bench_fuzz = _bench_fuzz()
    work = tmp_path_factory.mktemp("fuzz")
    build = bench_fuzz.build(work / "build")
    seeds = make_corpus.write(work / "seeds")
    return bench_fuzz, build, seeds, work


@pytest.mark.slow   # the fuzzers' clang build and 2 x 20 s of fuzzing (README, "Tests")
@pytest.mark.parametrize("target", ["calibration", "process"])
def test_fuzz_target_finds_nothing(fuzz, target):
    bench_fuzz, build, seeds, work = fuzz
    r = bench_fuzz.run(build, target, seeds, work, *BUDGET, timeout=300)
    tail = r["output"][-6000:]
    assert r["returncode"] == 0 and not r["crashes"], tail
    assert "ERROR: libFuzzer" not in r["output"] and "runtime error" not in r["output"], tail
    assert r["executions"] >= MIN_EXECUTIONS, (r["executions"], tail)
    assert r["corpus"] > 0, tail                     # coverage feedback works
