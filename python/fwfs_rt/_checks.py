"""Input validation shared by the Python API: every error names the argument and the
expected form (shape, dtype, finiteness, range)."""

from __future__ import annotations

import numbers

import numpy as np

__all__ = ["real_array", "out_array", "integer", "real_number"]


MAX_ITERATIONS = 100_000   # NOPE's iteration cap (fwfs::kMaxNopeIterations): bounds its buffers
MAX_PIPELINE_ITERATIONS = 10_000   # NOPE iterations per real-time frame: the calibration file's ITERS bound


def integer(name: str, value, minimum: int | None = None, maximum: int | None = None) -> int:
    """`value` as an int, else ValueError naming `name` and the allowed range."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    v = int(value)
    if (minimum is not None and v < minimum) or (maximum is not None and v > maximum):
        lo = "-inf" if minimum is None else minimum
        hi = "inf" if maximum is None else maximum
        raise ValueError(f"{name}: expected an integer in [{lo}, {hi}], got {v}")
    return v


def real_number(name: str, value, minimum: float | None = None, maximum: float | None = None,
                strict_minimum: bool = False) -> float:
    """`value` as a finite float in range, else ValueError naming `name`."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}: expected a real number, got {value!r}")
    v = float(value)
    if not np.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v}")
    if minimum is not None and (v < minimum or (strict_minimum and v == minimum)):
        op = ">" if strict_minimum else ">="
        raise ValueError(f"{name}: expected a number {op} {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise ValueError(f"{name}: expected a number <= {maximum}, got {v}")
    return v


def real_array(name: str, value, shape: tuple[int, ...], dtype) -> np.ndarray:
    """A C-contiguous, finite real array of `shape` in `dtype`.

    No copy when `value` already is one; float and integer inputs of another precision
    are converted (a copy). Complex, boolean, object or non-finite input is rejected.
    """
    a = np.asarray(value)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name}: expected a real float array of shape {shape}, got dtype {a.dtype}")
    if a.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {a.shape}")
    a = np.ascontiguousarray(a, dtype=dtype)
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: must be finite (found NaN or inf)")
    return a


def out_array(name: str, out, shape: tuple[int, ...], dtype, inputs: dict | None = None) -> np.ndarray:
    """A caller's output array: must be a writable C-contiguous ndarray of exactly
    `shape` and `dtype` (it is written in place, never replaced), sharing no memory with
    any of `inputs` ({argument name: the caller's value}; the bounds test of
    ``np.may_share_memory``, as the bindings' pointer-range test): an output that aliases
    an input would be read while it is written."""
    if not isinstance(out, np.ndarray):
        raise ValueError(f"{name}: expected a numpy.ndarray, got {type(out).__name__}")
    if out.shape != tuple(shape) or out.dtype != np.dtype(dtype):
        raise ValueError(f"{name}: expected shape {tuple(shape)} and dtype {np.dtype(dtype)}, "
                         f"got shape {out.shape} and dtype {out.dtype}")
    if not out.flags.c_contiguous or not out.flags.writeable:
        raise ValueError(f"{name}: expected a writable C-contiguous array")
    for other, value in (inputs or {}).items():
        if isinstance(value, np.ndarray) and np.may_share_memory(out, value):
            raise ValueError(f"{name}: shares memory with {other}; expected an output array separate "
                             f"from the inputs ({name} aliases {other})")
    return out
