"""The C++ core without Python: the installed CMake package (find_package(fwfs_rt),
target fwfs_rt::core) and add_subdirectory both build the example; the C++ tests
(no allocation after construction, one plan from several threads, concurrent
planning) build with -Werror and pass, also under UBSan; the example under ASan +
UBSan."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, **kw):
    res = subprocess.run(cmd, capture_output=True, text=True, **kw)
    assert res.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{res.stdout}\n{res.stderr}"
    return res.stdout


def _build(src, build, *defines):
    gen = ["-G", "Ninja"] if shutil.which("ninja") else []
    _run(["cmake", "-S", str(src), "-B", str(build), *gen, "-DCMAKE_BUILD_TYPE=Release", *defines])
    _run(["cmake", "--build", str(build), "--parallel", str(os.cpu_count() or 2)])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    if shutil.which("cmake") is None:
        pytest.fail("cmake is not on PATH: the set-up command installs it")
    return tmp_path_factory.mktemp("cpp")


def test_example_with_installed_package(workdir):
    prefix = workdir / "prefix"
    _build(ROOT, workdir / "core", f"-DCMAKE_INSTALL_PREFIX={prefix}", "-DFWFS_RT_PYTHON=OFF")
    _run(["cmake", "--install", str(workdir / "core")])
    assert (prefix / "include" / "fwfs" / "fwfs.hpp").is_file()
    _build(ROOT / "examples" / "cpp", workdir / "ex_installed", f"-DCMAKE_PREFIX_PATH={prefix}")
    out = _run([str(workdir / "ex_installed" / "pyramid_example")])
    assert "adjoint identity" in out


def test_example_with_add_subdirectory(workdir):
    _build(ROOT / "examples" / "cpp", workdir / "ex_subdir", f"-DFWFS_RT_SOURCE_DIR={ROOT}")
    out = _run([str(workdir / "ex_subdir" / "pyramid_example")])
    assert "pyramid N=128" in out


def test_cpp_core_tests(workdir):
    _build(ROOT / "tests" / "cpp", workdir / "cpptests")
    out = _run([str(workdir / "cpptests" / "test_core")])
    assert "0 failed" in out and "FAIL" not in out, out


def test_example_under_address_and_undefined_sanitizers(workdir):
    """The example under ASan + UBSan: no out-of-bounds access, leak or undefined
    behaviour in the core's construction and operators."""
    flags = "-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=all"
    _build(ROOT / "examples" / "cpp", workdir / "ex_asan", f"-DFWFS_RT_SOURCE_DIR={ROOT}",
           f"-DCMAKE_CXX_FLAGS={flags}", "-DCMAKE_BUILD_TYPE=RelWithDebInfo")
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=1")
    out = _run([str(workdir / "ex_asan" / "pyramid_example")], env=env)
    assert "adjoint identity" in out


def test_cpp_core_tests_under_undefined_sanitizer(workdir):
    """The C++ tests (which interpose malloc, so no ASan) under UBSan."""
    flags = "-fsanitize=undefined -fno-sanitize-recover=all"
    _build(ROOT / "tests" / "cpp", workdir / "cpptests_ubsan", f"-DCMAKE_CXX_FLAGS={flags}")
    out = _run([str(workdir / "cpptests_ubsan" / "test_core")])
    assert "0 failed" in out, out
