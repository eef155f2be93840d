"""Shared fixtures: a small grid on which every catalogue sensor is valid.

N = 64, D = 16: separated pyramid images need D/2 <= a <= N/2 - D/2 (a = N//4 = 16),
the Zernike dot needs N >= 4 D.
"""

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import fwfs_rt

ROOT = Path(__file__).resolve().parents[1]


def run_checked(cmd, **kw) -> str:
    """Run a command; fail the test with its output unless it exits 0. Its stdout."""
    res = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    assert res.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{res.stdout}\n{res.stderr}"
    return res.stdout


def cmake_build(src, build, *defines, build_type="Release", targets=()):
    """Configure (Ninja when available) and build a CMake project (all of it, or `targets`)."""
    gen = ["-G", "Ninja"] if shutil.which("ninja") else []
    run_checked(["cmake", "-S", src, "-B", build, *gen, f"-DCMAKE_BUILD_TYPE={build_type}", *defines])
    only = ["--target", *targets] if targets else []
    run_checked(["cmake", "--build", build, *only, "--parallel", str(os.cpu_count() or 2)])


#: Set to 1 to skip the clang-14 sanitizer and fuzzing tests on a machine without clang
#: (they are a CI requirement: without it a missing compiler fails them).
NO_SANITIZERS_ENV = "FWFS_RT_NO_SANITIZERS"
CLANG = "clang++-14"


def require_clang(runtime: str) -> str:
    """clang++-14 with its sanitizer runtime `runtime` (e.g. "fuzzer", "tsan": the
    libclang_rt.<runtime>-<arch>.a of libclang-rt-14-dev): the compiler's name. Fails the
    test when either is missing (the README's set-up command installs both), unless
    FWFS_RT_NO_SANITIZERS=1 asks to skip."""
    why = None
    if shutil.which(CLANG) is None:
        why = f"{CLANG} is not on PATH"
    else:
        rt = subprocess.run([CLANG, "--print-runtime-dir"], capture_output=True, text=True).stdout.strip()
        if not rt or not list(Path(rt).glob(f"libclang_rt.{runtime}-*.a")) + list(Path(rt).glob(f"libclang_rt.{runtime}.a")):
            why = f"clang's {runtime} runtime (libclang_rt.{runtime}) is not in {rt or 'its runtime directory'}"
    if why is None:
        return CLANG
    if os.environ.get(NO_SANITIZERS_ENV) == "1":
        pytest.skip(f"{why}; skipped as {NO_SANITIZERS_ENV}=1 asks")
    pytest.fail(f"{why}: the set-up command installs clang-14 and libclang-rt-14-dev "
                f"(or set {NO_SANITIZERS_ENV}=1 to skip the sanitizer and fuzzing tests)")


@pytest.fixture(scope="session")
def installed(tmp_path_factory):
    """The stand-alone C++ package (FWFS_RT_PYTHON=OFF, warnings as errors: headers,
    fwfs_rt::core, fwfs_rt::fits, the C API's fwfs_rt::c), built and installed once per
    test session into a prefix: its path."""
    if shutil.which("cmake") is None:
        pytest.fail("cmake is not on PATH: the set-up command installs it")
    work = tmp_path_factory.mktemp("package")
    prefix = work / "prefix"
    cmake_build(ROOT, work / "core", f"-DCMAKE_INSTALL_PREFIX={prefix}", "-DFWFS_RT_PYTHON=OFF",
                "-DFWFS_RT_WERROR=ON")
    run_checked(["cmake", "--install", work / "core"])
    return prefix

N, D = 64, 16
CATALOGUE = fwfs_rt.masks.catalogue(N, D)
SENSOR_NAMES = sorted(CATALOGUE)


@pytest.fixture(scope="session")
def pupil():
    return fwfs_rt.disc_pupil(N, D)


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(12345)


def smooth_phase(pupil, rms, seed):
    """A smooth random phase [rad] of the given rms over the pupil (low-pass noise)."""
    n = pupil.shape[0]
    g = np.random.default_rng(seed).normal(size=(n, n))
    k = np.fft.fftfreq(n) * n
    filt = np.exp(-(k[:, None] ** 2 + k[None, :] ** 2) / (2 * 3.0 ** 2))
    phi = np.real(np.fft.ifft2(np.fft.fft2(g) * filt)) * pupil
    on = pupil > 0
    phi[on] -= phi[on].mean()
    return phi * (rms / np.sqrt(np.mean(phi[on] ** 2)))
