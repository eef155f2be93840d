"""Mutation harness: do the tests see one-line bugs in the core?

Each mutant below is a one-line source change (file, the exact text, its replacement,
what it models, the focused tests that should see it). For each mutant the harness

1. copies the repository's tracked and untracked-not-ignored files once into
   ``build/mutant/src`` (the working tree itself is never edited, so the source is
   always intact; between mutants the copy's mutated file is restored from the tree),
2. applies the mutant to the copy, rebuilds the extension there (its own CMake/Ninja
   build in ``build/mutant/build``, incremental: one translation unit),
3. runs the focused tests of the copy against the mutant extension (``-x``: the first
   failure kills it; the Taichi prototype's cases are left out: they do not run the
   core) with the editable install of the working tree hidden (a
   ``sitecustomize`` on PYTHONPATH removes its import hook, also in child processes),
4. tabulates killed / survived / build error, and the kill ratio.

The unmutated copy runs first and must pass every focused test (else the table would
mean nothing). Usage::

    .venv/bin/python bench/mutation.py            # all mutants (~2 min each on 2 cores)
    .venv/bin/python bench/mutation.py nope-alpha mvm-reference   # some
    .venv/bin/python bench/mutation.py --list
    FWFS_RT_MUTANT_DIR=mutant2 .venv/bin/python bench/mutation.py ...   # in build/mutant2

Writes the table to stdout and to build/mutant/results.md.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "build" / os.environ.get("FWFS_RT_MUTANT_DIR", "mutant")   # another name: a second run beside
SRC, BUILD, SITE = WORK / "src", WORK / "build", WORK / "site"


@dataclass(frozen=True)
class Mutant:
    name: str
    path: str
    old: str
    new: str
    models: str
    tests: tuple


H = "cpp/include/fwfs/"
B = "cpp/src/bindings.cpp"
T_NOPE = ("tests/test_nope.py",)
T_SIZES = ("tests/test_bindings_sizes.py",)
T_LIN = ("tests/test_statuses.py", "tests/test_linear.py")
T_PIPE = ("tests/test_pipeline.py",)

MUTANTS = [
    Mutant("nope-alpha", H + "nope.hpp", "(k - 1.0) / (k + opt_.alpha - 1.0)", "(k - 1.0) / (k + 3.0 - 1.0)",
           "NOPE ignores its Nesterov parameter alpha (always 3)", T_NOPE),
    Mutant("nope-step-weights", H + "sensor.hpp", "          return pw[i] * v * v;", "          return v * v;",
           "the step denominator ||I' g||_W^2 without the pixel weights (summed in the backward's last pass: "
           "one thread, one channel, no bands)", T_NOPE),
    Mutant("nope-step-weights-pass", H + "sensor.hpp",
           "y[2 * i + 1]);\n      return pw[i] * v * v;", "y[2 * i + 1]);\n      return v * v;",
           "the step denominator without the pixel weights (its own pass: a pool, or the hooks off)",
           ("tests/test_pool.py",)),
    Mutant("nope-step-weights-unfused", H + "sensor.hpp", "c + 1 == nc, weights_px_.data(), nn_, pool_, partials_.data());",
           "c + 1 == nc, static_cast<const T*>(nullptr), nn_, pool_, partials_.data());",
           "the step denominator without the pixel weights (the unfused pass: several channels, or bands)", T_NOPE),
    Mutant("binding-sensor-shape", B, 'const T* hp = checked<T>(h, square(s.n()), "h");',
           "const T* hp = static_cast<const T*>(py::reinterpret_borrow<py::array>(h).data());",
           "a shape check removed from a sensor binding (derivative's h)", T_SIZES),
    Mutant("nope-momentum-sign", H + "nope.hpp", "psi[i] = phi[i] + beta * (phi[i] - prev[i]);",
           "psi[i] = phi[i] - beta * (phi[i] - prev[i]);", "Nesterov extrapolation with the wrong sign", T_NOPE),
    Mutant("nope-discrepancy", H + "nope.hpp", "if (discrepancy && residuals_[k] <= bound) {",
           "if (discrepancy && residuals_[k] <= 0.5 * bound) {", "discrepancy principle against half the bound",
           T_NOPE),
    Mutant("nope-warm-state", H + "nope.hpp", "finish(out, /*store=*/true);", "finish(out, /*store=*/false);",
           "the warm-start state never stored", T_NOPE),
    Mutant("nope-zero-step", H + "nope.hpp", "if (!(den > 0)) {", "if (den < 0) {",
           "a zero step denominator not caught (division by zero)", T_NOPE),
    Mutant("mvm-reference", H + "mvm.hpp", "signal_ -= reference_;", "signal_ += reference_;",
           "MVM adds the reference signal instead of subtracting it", T_LIN),
    Mutant("mvm-result-guard", H + "mvm.hpp", "if (!result_.allFinite()) return MvmStatus::NonFiniteResult;",
           "if (false) return MvmStatus::NonFiniteResult;", "MVM writes a non-finite product", T_LIN),
    Mutant("pcured-sy-guard", H + "pcured.hpp",
           "if (valid_[i] && !(std::isfinite(sx[i]) && std::isfinite(sy[i]))) return PCuReDStatus::NonFiniteSlopes;",
           "if (valid_[i] && !std::isfinite(sx[i])) return PCuReDStatus::NonFiniteSlopes;",
           "PCuReD checks sx only for NaN/inf", T_LIN),
    Mutant("pcured-piston", H + "pcured.hpp",
           "    return detail::lane_sum(0, na, [&](std::size_t a) { return double(c[a]); }) /",
           "    return 0.0 * detail::lane_sum(0, na, [&](std::size_t a) { return double(c[a]); }) /",
           "PCuReD keeps the piston (piston() returns 0: the replay and the reference pass)", T_LIN),
    Mutant("geometry-slope-y", H + "geometry.hpp", "const double cx = slope_x_[i], cy = slope_y_[i];",
           "const double cx = slope_x_[i], cy = slope_x_[i];",
           "y slopes computed with the x coefficients", ("tests/test_geometry.py",)),
    Mutant("sensor-channel-weight", H + "sensor.hpp", "o = channel_weights_[0] * cmap(fields_[0]).abs2();",
           "o = cmap(fields_[0]).abs2();", "the first channel's weight dropped from the intensity",
           ("tests/test_sensor_generic.py",)),
    Mutant("pipeline-leak", H + "pipeline.hpp", "T v = keep * u_[a] + g * next_[a];", "T v = u_[a] + g * next_[a];",
           "the integrator ignores its leak", T_PIPE),
    Mutant("pipeline-clip", H + "pipeline.hpp", "if (clip > 0) v = std::min(clip, std::max(-clip, v));",
           "if (clip > 0) v = std::min(clip, v);", "commands clipped above only", T_PIPE),
    Mutant("binding-contiguity", B, 'if (!(a.flags() & py::array::c_style)) throw',
           "if (false) throw", "the binding's C-contiguity check removed", T_SIZES),
    Mutant("binding-writeable", B, "if (access == Access::Write && !a.writeable())", "if (false && !a.writeable())",
           "the binding writes into read-only outputs", T_SIZES),
]


def _files():
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout.split("\n")
    return [f for f in out if f and (ROOT / f).is_file()]


def prepare():
    if SRC.exists():
        shutil.rmtree(SRC)
    for f in _files():
        (SRC / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, SRC / f)
    SITE.mkdir(parents=True, exist_ok=True)
    (SITE / "sitecustomize.py").write_text(
        "import sys\n"
        "# hide the working tree's editable install: the mutant's package comes from PYTHONPATH\n"
        "sys.meta_path[:] = [f for f in sys.meta_path if 'editable' not in type(f).__module__]\n")
    import pybind11
    BUILD.mkdir(parents=True, exist_ok=True)
    subprocess.run(["cmake", "-S", str(SRC), "-B", str(BUILD), "-G", "Ninja", "-DFWFS_RT_PYTHON=ON",
                    "-DCMAKE_BUILD_TYPE=Release", "-DCMAKE_CXX_FLAGS_RELEASE=-O1 -DNDEBUG",   # quicker builds
                    f"-Dpybind11_DIR={pybind11.get_cmake_dir()}",
                    f"-DPython_EXECUTABLE={sys.executable}"], check=True, capture_output=True)


def build() -> bool:
    r = subprocess.run(["ninja", "-C", str(BUILD), "-j2", "_core"], capture_output=True, text=True)
    if r.returncode != 0:
        return False
    so = next(BUILD.glob("_core*.so"))
    shutil.copy2(so, SRC / "python" / "fwfs_rt" / so.name)
    return True


def run_tests(tests) -> tuple[bool, float]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SITE), str(SRC / "python"), str(SRC)])}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-k", "not taichi",
                        *tests],
                       cwd=SRC, env=env, capture_output=True, text=True)
    return r.returncode == 0, time.perf_counter() - t0


def check_hidden():
    """The tests must import the copy's extension, not the working tree's."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SITE), str(SRC / "python"), str(SRC)])}
    out = subprocess.run([sys.executable, "-c", "import fwfs_rt._core as c; print(c.__file__)"], cwd=SRC, env=env,
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out.startswith(str(SRC)), f"the tests would import {out}, not the mutant"


def stale_mutants() -> list[str]:
    """The mutants whose text is not in their file exactly once, or would not change it:
    one line each (empty: every mutant applies)."""
    out = []
    for m in MUTANTS:
        n = (ROOT / m.path).read_text().count(m.old)
        if n != 1 or m.old == m.new:
            out.append(f"  {m.name}: {m.old!r} found {n} times in {m.path}" + (" (no change)" if m.old == m.new else ""))
    return out


def main(argv):
    if "--list" in argv:
        for m in MUTANTS:
            print(f"{m.name:24s} {m.path}: {m.models}")
        return 0
    unknown = [a for a in argv if a not in {m.name for m in MUTANTS}]
    if unknown:
        raise SystemExit(f"unknown mutants {unknown}; --list prints them")
    chosen = [m for m in MUTANTS if not argv or m.name in argv]
    stale = stale_mutants()
    if stale:   # every mutant, chosen or not: a stale one is an error, never a silent skip
        raise SystemExit("mutants whose source text is not found exactly once (update them to today's source):\n"
                         + "\n".join(stale))
    prepare()
    assert build(), "the unmutated copy does not build"
    check_hidden()
    focused = sorted({t for m in chosen for t in m.tests})
    ok, secs = run_tests(focused)
    assert ok, f"the unmutated copy fails its focused tests {focused}"
    print(f"baseline: focused tests pass ({secs:.0f} s)", flush=True)
    rows = []
    for m in chosen:
        target = SRC / m.path
        text = (ROOT / m.path).read_text()
        try:
            target.write_text(text.replace(m.old, m.new))
            t0 = time.perf_counter()
            if not build():
                result, secs = "build error", 0.0
            else:
                passed, secs = run_tests(m.tests)
                result = "survived" if passed else "killed"
        finally:
            target.write_text(text)          # the copy restored (the tree was never touched)
        rows.append((m, result, time.perf_counter() - t0))
        print(f"{m.name:24s} {result:12s} {rows[-1][2]:5.0f} s  {m.models}", flush=True)
    build()   # leave the copy's extension unmutated
    killed = sum(r == "killed" for _, r, _ in rows)
    valid = sum(r != "build error" for _, r, _ in rows)
    lines = ["| mutant | file | models | focused tests | result |", "|---|---|---|---|---|"]
    lines += [f"| {m.name} | {m.path} | {m.models} | {', '.join(Path(t).name for t in m.tests)} | {r} |"
              for m, r, _ in rows]
    lines.append(f"\nkilled {killed} of {valid} mutants that build ({len(rows)} in all)")
    table = "\n".join(lines)
    print(table)
    (WORK / "results.md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
