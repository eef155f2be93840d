"""The C++ core and the C API without Python: the stand-alone package is built and
installed once (session fixture `installed` of conftest.py: headers, fwfs_rt::core, fwfs_rt::fits and the
C API's shared library fwfs_rt::c) and shared by the tests that build against it: the
C++ example (find_package, and add_subdirectory), the C API test program
(tests/cpp/test_c_api.c, a project with LANGUAGES C only) on inputs written by
fwfs_rt.Pipeline, the library's exported symbols, and the RTC example on shared memory
(examples/rtc: rtc_loop fed by producer.py's closed loop). The C++ tests (no allocation
after construction, one plan from several threads, concurrent planning, a calibration
swap and the telemetry drain from other threads) build with -Werror and pass, also under
UBSan, under ASan + UBSan (without the allocation counter) and, the concurrency tests,
under TSan (clang-14); the C++ example, and the C API test with the RTC example from one
add_subdirectory build, under ASan + UBSan."""

import os
import platform
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, cmake_build, require_clang, run_checked

SANITIZERS = "-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=all"
ASAN_ENV = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=1")


_run = run_checked
_build = cmake_build


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    if shutil.which("cmake") is None:
        pytest.fail("cmake is not on PATH: the set-up command installs it")
    return tmp_path_factory.mktemp("cpp")


def test_example_with_installed_package(installed, workdir):
    assert (installed / "include" / "fwfs" / "fwfs.hpp").is_file()
    _build(ROOT / "examples" / "cpp", workdir / "ex_installed", f"-DCMAKE_PREFIX_PATH={installed}")
    out = _run([str(workdir / "ex_installed" / "pyramid_example")])
    assert "adjoint identity" in out


def test_example_with_add_subdirectory(workdir):
    _build(ROOT / "examples" / "cpp", workdir / "ex_subdir", f"-DFWFS_RT_SOURCE_DIR={ROOT}")
    out = _run([str(workdir / "ex_subdir" / "pyramid_example")])
    assert "pyramid N=128" in out


def test_cpp_core_tests_under_undefined_sanitizer(workdir):
    """The C++ core tests (which interpose malloc to count allocations, so no ASan here)
    in the Release build under UBSan: every check, the allocation counts included, and no
    undefined behaviour. One build serves both (UBSan does not interpose malloc; the
    uninstrumented Release core is what every Python test exercises)."""
    flags = "-fsanitize=undefined -fno-sanitize-recover=all"
    _build(ROOT / "tests" / "cpp", workdir / "cpptests_ubsan", f"-DCMAKE_CXX_FLAGS={flags}")
    out = _run([str(workdir / "cpptests_ubsan" / "test_core")])
    assert "allocation counting on" in out, out
    assert out.rstrip().endswith(" 0 failed") and "FAIL" not in out, out


def test_example_under_address_and_undefined_sanitizers(workdir):
    """The example under ASan + UBSan: no out-of-bounds access, leak or undefined
    behaviour in the core's construction and operators."""
    _build(ROOT / "examples" / "cpp", workdir / "ex_asan", f"-DFWFS_RT_SOURCE_DIR={ROOT}",
           f"-DCMAKE_CXX_FLAGS={SANITIZERS}", build_type="RelWithDebInfo")
    out = _run([str(workdir / "ex_asan" / "pyramid_example")], env=ASAN_ENV)
    assert "adjoint identity" in out


# ---- ASan + UBSan and TSan builds of the C++ tests -------------------------------------
# The allocation counter of test_core.cpp interposes malloc, which ASan and TSan interpose
# themselves: these builds define FWFS_TEST_NO_ALLOCATION_COUNTER and run the same code
# with the counts not measured (the plain and UBSan builds above check them).

@pytest.mark.slow   # test_core.cpp built again, under ASan + UBSan (README, "Tests")
def test_cpp_core_tests_under_address_and_undefined_sanitizers(workdir):
    """Every C++ core test (sensors, NOPE, mirror, MVM, PCuReD, the pipeline with refused
    frames and swaps, the concurrency tests) under ASan + UBSan: no out-of-bounds
    access, use after free, leak or undefined behaviour. -O1 keeps the build short."""
    build = workdir / "cpptests_asan"
    _build(ROOT / "tests" / "cpp", build, f"-DCMAKE_CXX_FLAGS={SANITIZERS} -DFWFS_TEST_NO_ALLOCATION_COUNTER",
           "-DCMAKE_CXX_FLAGS_DEBUG=-O1 -g1", build_type="Debug", targets=["test_core"])
    res = subprocess.run([str(build / "test_core")], capture_output=True, text=True, timeout=600, env=ASAN_ENV)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "allocation counting off" in res.stdout and "sanitizers: address" in res.stdout, res.stdout
    assert res.stdout.rstrip().endswith(" 0 failed") and "FAIL" not in res.stdout, res.stdout


# TSan and FFTW: libfftw3 is not instrumented, so TSan sees none of its own memory
# accesses (no report can come from inside FFTW, and none is suppressed); what it does see
# are the core's accesses around FFTW calls and the synchronisation the core relies on
# (the planner mutex in fft.hpp, the pipeline's atomic pointer exchange, the telemetry
# ring's acquire/release indices, thread start and join). No suppression file is needed:
# the run below reports nothing, and any report fails it (halt_on_error).
TSAN_ENV = dict(os.environ, TSAN_OPTIONS="halt_on_error=1:second_deadlock_stack=1")


@pytest.mark.slow   # test_core.cpp built again, with clang under TSan (README, "Tests")
def test_cpp_concurrency_tests_under_thread_sanitizer(workdir):
    """The concurrency tests (`test_core concurrency`: a calibration swapped from another
    thread while frames are processed, the telemetry ring drained by another thread, one
    FFTW plan executed from 4 threads, 4 sensors planned concurrently, the worker pool's
    dispatch, and 40 frames on each of two pipelines split over 2 threads, MVM- and
    PCuReD-seeded) under TSan (clang-14):
    no data race, no lock-order inversion."""
    clang = require_clang("tsan")
    build = workdir / "cpptests_tsan"
    _build(ROOT / "tests" / "cpp", build, f"-DCMAKE_CXX_COMPILER={clang}",
           "-DCMAKE_CXX_FLAGS=-fsanitize=thread -DFWFS_TEST_NO_ALLOCATION_COUNTER",
           "-DCMAKE_CXX_FLAGS_DEBUG=-O1 -g", build_type="Debug", targets=["test_core"])
    res = subprocess.run([str(build / "test_core"), "concurrency"], capture_output=True, text=True, timeout=600,
                         env=TSAN_ENV)
    assert res.returncode == 0 and "ThreadSanitizer" not in res.stderr, res.stdout + res.stderr
    assert "sanitizers: thread" in res.stdout, res.stdout
    assert res.stdout.rstrip().endswith("7 passed, 0 failed"), res.stdout


# ---- the C API --------------------------------------------------------------------------

# The C API test's project: C only, against the installed package, or (FWFS_RT_SOURCE_DIR)
# the source tree added as a subdirectory together with the RTC example.
C_API_PROJECT = """cmake_minimum_required(VERSION 3.18)
project(fwfs_rt_c_api_test LANGUAGES C)
set(FWFS_RT_SOURCE_DIR "" CACHE PATH "fwfs_rt source tree (default: the installed package)")
if(FWFS_RT_SOURCE_DIR)
  add_subdirectory(${{FWFS_RT_SOURCE_DIR}} fwfs_rt EXCLUDE_FROM_ALL)
  add_subdirectory(${{FWFS_RT_SOURCE_DIR}}/examples/rtc rtc)
else()
  find_package(fwfs_rt 0.1 REQUIRED)
endif()
find_package(Threads REQUIRED)
add_executable(test_c_api "{source}")
set_target_properties(test_c_api PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_options(test_c_api PRIVATE -Wall -Wextra -Wpedantic -Werror)
target_link_libraries(test_c_api PRIVATE fwfs_rt::c Threads::Threads)
"""

CAP, KA, KB, GAIN_A, GAIN_B, ITER_A, ITER_B = 8, 6, 12, 0.3, 0.5, 3, 1      # see tests/cpp/test_c_api.c


@pytest.fixture(scope="module")
def c_api_project(workdir):
    src = workdir / "c_api_src"
    src.mkdir()
    (src / "CMakeLists.txt").write_text(C_API_PROJECT.format(source=(ROOT / "tests" / "cpp" / "test_c_api.c")
                                                             .as_posix()))
    return src


@pytest.fixture(scope="module")
def c_api_inputs(workdir):
    """The inputs of tests/cpp/test_c_api.c, written with fwfs_rt.Pipeline: a 16 x 16
    pyramid with background, flat field and two bad pixels, MVM seed + 3 NOPE iterations,
    the frames (one NaN on a good pixel: refused; one on a bad pixel: ignored; one without
    flux: refused) and the commands the in-process float32 pipeline computes for them
    along the program's sequence (reload of cal_b with a new gain after KA frames, reset
    before the last)."""
    import fwfs_rt

    d = workdir / "c_api_inputs"
    d.mkdir()
    N, D = 16, 8
    rng = np.random.default_rng(1)
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, 4), dtype="float64", planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil)
    background = np.full((N, N), 2.0)
    flat = 1 + 0.05 * rng.random((N, N))
    bad = np.zeros((N, N), bool)
    bad[0, 1] = bad[N // 2, N // 2] = True
    pipe = fwfs_rt.Pipeline(sensor, dm, seed="mvm", iterations=ITER_A, gain=GAIN_A, background=background,
                            flat=flat, bad_pixels=bad, telemetry=CAP, telemetry_frames=True)
    pipe.save(d / "cal_a.fits")
    active = dm.active.copy()
    active[tuple(np.argwhere(active)[0])] = False                 # one actuator fewer
    fwfs_rt.Pipeline(sensor, fwfs_rt.FriedDM(D, pupil, active=active), seed="mvm",
                     iterations=0).save(d / "cal_other.fits")
    # a row-global PCuReD seed (format version 3), no NOPE: its first 3 frames' commands
    rows = fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", training=100, photons=None)
    rows_pipe = fwfs_rt.Pipeline(sensor, dm, seed=rows, iterations=0, gain=GAIN_A, background=background,
                                 flat=flat, bad_pixels=bad)
    rows_pipe.save(d / "cal_rows.fits")
    F = KA + KB + 1
    frames = []
    for _ in range(F):
        phase = dm.phase(0.3 * rng.normal(size=dm.actuators))
        raw = 1e3 * sensor.intensity(phase) * flat + background + rng.normal(scale=0.5, size=(N, N))
        frames.append(raw.astype(np.float32))
    frames[2][N // 2, N // 4] = np.nan          # a good pixel in a pupil image: refused
    frames[4][0, 1] = np.nan                    # a bad pixel: weight 0, ignored
    frames[KA + 3][:] = background              # nothing above the background: no flux
    rows_pipe = fwfs_rt.Pipeline.load(d / "cal_rows.fits")
    np.asarray([rows_pipe.process(f).commands.copy() for f in frames[:3]], np.float32).tofile(d / "rows.f32")
    ref = fwfs_rt.Pipeline.load(d / "cal_a.fits")
    expected, statuses = [], []
    for t in range(F):
        if t == KA:
            assert ref.reconfigure(iterations=ITER_B, prior=0.5)
            ref.save(d / "cal_b.fits")
            ref.set_controller(gain=GAIN_B)
        if t == F - 1:
            ref.reset()
        r = ref.process(frames[t])
        expected.append(r.commands.copy())
        statuses.append(fwfs_rt.pipeline.STATUSES.index(r.status))
    assert [fwfs_rt.pipeline.STATUSES[s] for s in statuses[:5]] == \
        ["ok", "ok", "non_finite_frame", "ok", "ok"] and statuses[KA + 3] == 3, statuses
    np.asarray(frames, np.float32).tofile(d / "frames.f32")
    np.asarray(expected, np.float32).tofile(d / "expected.f32")
    (d / "meta.txt").write_text(f"{N} {dm.actuators} {KA} {KB} {CAP} {GAIN_A!r} {GAIN_B!r} {ITER_A} {ITER_B}\n"
                                + " ".join(map(str, statuses)) + "\n")
    return d, statuses


def _check_c_api_output(out, statuses):
    import fwfs_rt

    lines = out.splitlines()
    assert lines[-1].startswith("test_c_api: ") and lines[-1].endswith(" 0 failed"), out
    assert int(lines[-1].split()[1]) > 200, out                      # every check ran
    assert "FAIL" not in out, out
    assert f"version {fwfs_rt.__version__}" in lines, out
    names = dict(line.split()[1:] for line in lines if line.startswith("status "))
    assert [names[str(k)] for k in range(len(fwfs_rt.pipeline.STATUSES))] == list(fwfs_rt.pipeline.STATUSES)
    assert names["-1"] == "error_argument" and names[str(len(fwfs_rt.pipeline.STATUSES))] == "unknown"
    assert f"frames {len(statuses)} statuses " + " ".join(map(str, statuses)) in lines, out


def test_c_api_with_installed_package(installed, c_api_project, c_api_inputs, workdir):
    """tests/cpp/test_c_api.c, a C99 program in a C-only project linked with the
    installed fwfs_rt::c: sizes, commands against Python's to 1e-5 of the largest, held
    commands, telemetry, every error path and its message, reload, collect, reset."""
    inputs, statuses = c_api_inputs
    _build(c_api_project, workdir / "c_api_installed", f"-DCMAKE_PREFIX_PATH={installed}")
    res = subprocess.run([str(workdir / "c_api_installed" / "test_c_api"), str(inputs)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    _check_c_api_output(res.stdout, statuses)


def test_c_library_exports_only_the_c_api(installed):
    """libfwfs_rt: the functions fwfs_rt.h declares and nothing else in its dynamic symbol
    table, a versioned SONAME, and libstdc++ among its own dependencies (so that C
    programs link it without C++ flags)."""
    if shutil.which("nm") is None or shutil.which("readelf") is None:
        pytest.skip("binutils (nm, readelf) are not installed")
    import fwfs_rt

    header = (installed / "include" / "fwfs_rt.h").read_text()
    declared = set(re.findall(r"FWFS_RT_API[^;]*?\b(fwfs_\w+)\s*\(", header))
    assert len(declared) >= 15, declared
    lib = (installed / "lib" / "libfwfs_rt.so").resolve()
    if not lib.exists():                                             # lib64 layouts
        lib = next(installed.glob("lib*/libfwfs_rt.so")).resolve()
    major, minor, _ = fwfs_rt.__version__.split(".")
    assert lib.name == f"libfwfs_rt.so.{fwfs_rt.__version__}"
    defined = set()
    for line in _run(["nm", "-D", "--defined-only", str(lib)]).splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[1] not in ("A",):
            defined.add(parts[2])
    assert defined == declared, (sorted(defined - declared), sorted(declared - defined))
    dynamic = _run(["readelf", "-d", str(lib)])
    soname = f"libfwfs_rt.so.0.{minor}" if major == "0" else f"libfwfs_rt.so.{major}"
    assert f"Library soname: [{soname}]" in dynamic, dynamic
    assert re.search(r"NEEDED.*libstdc\+\+", dynamic), dynamic


# producer.py writes the seqlock with plain stores, ordered by x86-64 alone
X86_64 = platform.machine() in ("x86_64", "AMD64")


def _run_producer(rtc_loop, tmp, frames, *extra, env=None):
    return subprocess.run([sys.executable, str(ROOT / "examples" / "rtc" / "producer.py"), str(rtc_loop),
                           "--frames", str(frames), "--workdir", str(tmp), *extra],
                          capture_output=True, text=True, timeout=300, env=env)


def test_c_api_and_rtc_example_under_address_and_undefined_sanitizers(c_api_project, c_api_inputs, workdir):
    """One add_subdirectory build of the source tree under ASan + UBSan, at -O0 to keep it
    short: the C API test program (leaks at exit fail it: a reload left pending is freed
    with the pipeline) and rtc_loop driven by the producer for 100 frames."""
    inputs, statuses = c_api_inputs
    build = workdir / "c_api_asan"
    _build(c_api_project, build, f"-DFWFS_RT_SOURCE_DIR={ROOT}", f"-DCMAKE_C_FLAGS={SANITIZERS}",
           f"-DCMAKE_CXX_FLAGS={SANITIZERS}", "-DCMAKE_C_FLAGS_DEBUG=-O0 -g1",
           "-DCMAKE_CXX_FLAGS_DEBUG=-O0 -g1", build_type="Debug")
    res = subprocess.run([str(build / "test_c_api"), str(inputs)], capture_output=True, text=True, timeout=300,
                         env=ASAN_ENV)
    assert res.returncode == 0, res.stdout + res.stderr
    _check_c_api_output(res.stdout, statuses)
    if not X86_64:
        pytest.skip(f"examples/rtc/producer.py runs on x86-64 only, not {platform.machine()}")
    res = _run_producer(build / "rtc" / "rtc_loop", workdir / "rtc_asan", 100, env=ASAN_ENV)
    assert res.returncode == 0 and " 0 mismatches " in res.stdout, res.stdout + res.stderr


@pytest.mark.skipif(not X86_64, reason="examples/rtc/producer.py runs on x86-64 only")
def test_rtc_example_on_shared_memory(installed, workdir):
    """examples/rtc built against the installed package (C only, warnings as errors);
    producer.py closes a simulated loop through rtc_loop for 300 frames (3 with NaN
    pixels), pinned and memory-locked where allowed, and checks every frame's commands
    and status against the in-process pipeline; the rings are removed afterwards."""
    build = workdir / "rtc_installed"
    _build(ROOT / "examples" / "rtc", build, f"-DCMAKE_PREFIX_PATH={installed}", "-DCMAKE_C_FLAGS=-Werror")
    before = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    res = _run_producer(build / "rtc_loop", workdir / "rtc_run", 300, "--rtc-args", "--cpu 0 --mlock")
    assert res.returncode == 0, res.stdout + res.stderr
    assert " 0 mismatches " in res.stdout and "frames=300 missed=0 " in res.stdout, res.stdout
    assert "non_finite_frame=3 " in res.stdout, res.stdout
    after = set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()
    assert not {n for n in after - before if n.startswith("fwfs_rtc_")}, after - before
