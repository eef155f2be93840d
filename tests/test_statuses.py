"""One status for every real-time object: MVM and PCuReD reconstruct (C++ noexcept,
returning fwfs::MvmStatus / fwfs::PCuReDStatus) refuse a bad input with the reason and
leave the commands untouched; the Python reconstructors raise ValueError."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt import _core

N, D = 32, 12
SENTINEL = np.float32(5.0)


@pytest.fixture(scope="module")
def parts():
    pupil = fwfs_rt.disc_pupil(N, D)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, offset=8), planner="estimate")
    dm = fwfs_rt.FriedDM(D, pupil)
    return sensor, dm


def test_mvm_statuses(parts):
    sensor, dm = parts
    na = dm.actuators
    mvm = _core.MVMF32(N, "full-frame", None)
    out = np.full(na, SENTINEL, np.float32)
    assert mvm.reconstruct(np.ones((N, N), np.float32), np.full(0, SENTINEL, np.float32)) == "not_calibrated"
    R = np.full((na, N * N), 1e-3, np.float32)
    mvm.set_reconstructor(R, np.zeros(N * N, np.float32))
    for value, status in ((np.nan, "non_finite_frame"), (np.inf, "non_finite_frame"), (-np.inf, "non_finite_frame")):
        f = np.ones((N, N), np.float32)
        f[3, 4] = value
        assert mvm.reconstruct(f, out) == status and (out == SENTINEL).all()
    assert mvm.reconstruct(np.zeros((N, N), np.float32), out) == "no_flux" and (out == SENTINEL).all()
    assert mvm.reconstruct(-np.ones((N, N), np.float32), out) == "no_flux" and (out == SENTINEL).all()
    # total flux 1 with +-3e38 pixels: a finite signal of ~3e38 whose product with R = 1e3
    # overflows float (3e41 > 3.4e38)
    f = np.zeros((N, N), np.float32)
    f[0, 0], f[0, 1], f[0, 2] = 3e38, -3e38, 1.0
    mvm.set_reconstructor(np.full((na, N * N), 1e3, np.float32), np.zeros(N * N, np.float32))
    assert mvm.reconstruct(f, out) == "non_finite_result" and (out == SENTINEL).all()
    assert mvm.reconstruct(np.ones((N, N), np.float32), out) == "ok" and np.isfinite(out).all()
    # the frame's value 1/N^2 per pixel, R = 1e3: every command is 1e3 * sum(1/N^2) = 1e3
    np.testing.assert_allclose(out, 1e3, rtol=1e-5)


@pytest.mark.parametrize("kwargs", [dict(taps="derived"),
                                    dict(preprocessing="row-global", training=100, photons=None)])
def test_pcured_statuses(parts, kwargs):
    # both preprocessings check the slopes, each in its own code (the row-global one
    # before its row operators; the mutant pcured-sy-guard survived without it)
    sensor, dm = parts
    pc = fwfs_rt.PCuReD(sensor, dm, **kwargs)
    n, na = pc.n, dm.actuators
    valid = pc._valid
    i, j = np.argwhere(valid)[len(np.argwhere(valid)) // 2]
    out = np.full(na, SENTINEL, np.float32)
    for which in ("sx", "sy"):
        for value in (np.nan, np.inf, -np.inf):
            s = {"sx": np.zeros((n, n), np.float32), "sy": np.zeros((n, n), np.float32)}
            s[which][i, j] = value
            assert pc._core.reconstruct(s["sx"], s["sy"], out) == "non_finite_slopes", (which, value)
            assert (out == SENTINEL).all()
    if "preprocessing" in kwargs:
        return
    big = np.full((n, n), 3e38, np.float32)      # finite slopes whose cumulative sums leave float
    assert pc._core.reconstruct(big, big, out) == "non_finite_result" and (out == SENTINEL).all()
    outside = np.argwhere(~valid)
    sx = np.zeros((n, n), np.float32)
    if len(outside):
        sx[tuple(outside[0])] = np.nan          # never read: off the valid subapertures
    assert pc._core.reconstruct(sx, np.zeros((n, n), np.float32), out) == "ok"
    np.testing.assert_array_equal(out, 0.0)     # zero slopes: zero commands, piston removed


def test_python_reconstructors_raise_on_a_refused_frame(parts):
    sensor, dm = parts
    mvm = fwfs_rt.MVM(sensor, dm, regularisation=1e-2)
    with pytest.raises(ValueError, match="frame"):
        mvm.reconstruct(np.zeros((N, N)))
    assert mvm.last_status == "no_flux"
    good = sensor.intensity(np.zeros((N, N)))
    assert np.isfinite(mvm.reconstruct(good)).all() and mvm.last_status == "ok"


def test_huge_iteration_counts_are_refused_before_any_buffer_is_made(parts):
    """NOPE sizes its buffers by the iteration count: a count past fwfs::kMaxNopeIterations
    (10^5) is refused by the core itself (a direct call), not allocated (10^9 iterations
    would be gigabytes of residual norms)."""
    sensor, dm = parts
    for it in (100_001, 10 ** 9):
        with pytest.raises(ValueError, match="^iterations"):
            _core.NopeF32(sensor._core, it, 3.0, "steepest", 1.0, 0.0, 0.0, False, [])
        with pytest.raises(ValueError, match="^iterations"):
            fwfs_rt.Nope(sensor, iterations=it)
    assert _core.NopeF32(sensor._core, 100_000, 3.0, "steepest", 1.0, 0.0, 0.0, False, []) is not None


@pytest.mark.parametrize("domains", [1, 2])
def test_pcured_removes_the_piston(parts, domains):
    """Random slopes: PCuReD's commands have zero mean (its last step). Each command is
    rounded to float32 once after the double-precision mean is subtracted, so the mean
    of the output is within a few float32 epsilons (6e-8) of the largest command; 1e-5
    leaves a wide margin and is far below the mean a kept piston has (~0.1-1 of it;
    with 2 x 2 domains the pistons matched between domains leave one)."""
    sensor, dm = parts
    pc = fwfs_rt.PCuReD(sensor, dm, taps="derived", domains=domains)
    rng = np.random.default_rng(3)
    out = np.empty(dm.actuators, np.float32)
    for _ in range(3):
        sx, sy = (rng.normal(size=(pc.n, pc.n)).astype(np.float32) + 0.3 for _ in range(2))
        assert pc._core.reconstruct(sx, sy, out) == "ok"
        assert abs(out.astype(np.float64).mean()) <= 1e-5 * np.abs(out).max()


@pytest.mark.parametrize("signal", ["full-frame", "slopes"])
def test_mvm_matches_numpy(parts, signal):
    """The core's commands = R (signal(frame) - reference) against NumPy in float64 with
    a random R and reference (the Python calibration never checks the core's product).
    float32 gemv of length L <= N^2 = 1024 with |R| ~ 1, |s - ref| ~ 1/L..1: error
    ~ sqrt(L) eps |R||s| ~ 1e-5 of the commands' scale; 1e-4 relative to the largest."""
    sensor, dm = parts
    rng = np.random.default_rng(5)
    geometry = sensor.geometry_core(np.float32) if signal == "slopes" else None
    mvm = _core.MVMF32(N, signal, geometry)
    L, na = mvm.signal_length, dm.actuators
    R = rng.normal(size=(na, L)).astype(np.float32)
    frame = (sensor.intensity(0.2 * rng.normal(size=(N, N)) * sensor.pupil) + 0.01).astype(np.float32)
    sig = np.empty(L, np.float32)
    assert mvm.signal(frame, sig)
    reference = (sig * (1 + 0.5 * rng.normal(size=L))).astype(np.float32)
    mvm.set_reconstructor(R, reference)
    out = np.empty(na, np.float32)
    assert mvm.reconstruct(frame, out) == "ok"
    if signal == "full-frame":
        np.testing.assert_allclose(sig, (frame / frame.astype(np.float64).sum()).ravel(), rtol=1e-5)
    want = R.astype(np.float64) @ (sig.astype(np.float64) - reference)
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-4 * np.abs(want).max())
