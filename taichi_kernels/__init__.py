"""Taichi prototype of the fwfs_rt core: the same operators and the same NOPE iteration
as Taichi kernels, for trying a new mask, step rule, forward model or reconstructor in
Python before it moves to C++ (``fwfs_rt.Sensor(..., backend="taichi")``).

Modules: ``fft`` (mixed-radix Stockham FFTs in Taichi, on SIMD vectors), ``model`` (the
forward-model protocol NOPE is written against), ``sensor`` (the phase-space sensor
model and its operators), ``nope`` (NOPE on any model: one kernel launch for a call's
iterations), ``masks`` (the mask catalogue's formulas), ``pcured`` (PCuReD). Data stay in
Taichi ndarrays between calls; numpy arrays are copied in and out at the calls'
boundaries only.

Taichi starts once per process, on the CPU, with a thread count (``init``); that start-up
and each kernel's first call (its compilation, or its load from Taichi's offline cache
in ~/.cache/taichi) are paid once and reported by ``timings()``.
"""

from __future__ import annotations

import time
import warnings

_state = {"ti": None, "startup_seconds": None, "threads": None, "compile_seconds": {}}


def import_taichi():
    """The taichi module (imported quietly: taichi 1.7 calls the deprecated
    locale.getdefaultlocale at import, which Python 3.11 warns about)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import taichi as ti
    return ti


def init(threads: int | None = None):
    """Start Taichi on the CPU (once per process; later calls return the same module)."""
    if _state["ti"] is not None:
        return _state["ti"]
    t0 = time.perf_counter()
    ti = import_taichi()
    # float literals and locals in double: the masks are evaluated in double, and kernels
    # on float32 arrays keep float32 arithmetic (their operands are float32; constants are
    # cast to the arrays' type). Taichi's own "advanced" IR optimisations are off: for the
    # FFT butterflies their time grows faster than the kernel's size (measured: 1.8, 5.4
    # and 12 s for one, two and three inlined FFTs; 1.2 s for one and 2.8 s for three
    # without them), and LLVM's optimiser gives the same speed without them. Vector
    # (ti.types.vector) elements are kept whole (not scalarised): the FFT and the sensor's
    # planes compute on them as SIMD vectors (see taichi_kernels.fft).
    kw = {"arch": ti.cpu, "log_level": ti.WARN, "default_fp": ti.f64, "advanced_optimization": False,
          "real_matrix_scalarize": False}
    if threads is not None:
        kw["cpu_max_num_threads"] = int(threads)
    ti.init(**kw)
    _state.update(ti=ti, startup_seconds=time.perf_counter() - t0, threads=threads)
    return ti


def timed_first_call(name: str, fn, *args):
    """Run a kernel, recording the first call's time (compilation included) under `name`."""
    if name in _state["compile_seconds"]:
        return fn(*args)
    t0 = time.perf_counter()
    out = fn(*args)
    _state["compile_seconds"][name] = time.perf_counter() - t0
    return out


def timings() -> dict:
    """Taichi start-up [s] and each kernel's first call (compilation) [s]."""
    return {"startup_seconds": _state["startup_seconds"], "threads": _state["threads"],
            "first_call_seconds": dict(_state["compile_seconds"])}
