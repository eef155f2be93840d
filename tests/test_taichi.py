"""The Taichi prototype (taichi_kernels) against the C++ core, for every catalogue sensor:
masks, intensities, derivatives, adjoints and the first 20 NOPE iterates.

Tolerances: masks are evaluated in double by both, from the same formulas: 1e-12. The
operators in float64 differ by FFT rounding (pocketfft against FFTW): 1e-12 relative to
the largest value; in float32 each side carries ~6e-8 relative rounding per operation,
amplified by the FFTs: 1e-5. Twenty float32 NOPE iterates compound that through the
step and the momentum: 1e-4 of the phase's peak (measured ~1e-6).
"""

import numpy as np
import pytest

import fwfs_rt
import taichi_kernels
from taichi_kernels import masks as taichi_masks

from conftest import CATALOGUE, SENSOR_NAMES, smooth_phase

TOL = {"float64": 1e-12, "float32": 1e-5}


@pytest.mark.parametrize("name", SENSOR_NAMES)
def test_taichi_masks_equal_the_catalogue(name):
    ms = CATALOGUE[name]
    arrays, weights = taichi_masks.sample(ms)
    np.testing.assert_allclose(weights, ms.weights, rtol=1e-15)
    for c, (a, b) in enumerate(zip(arrays, ms.fft_order())):
        err = np.max(np.abs(a - b))
        assert err < 1e-12, f"{name}: mask of channel {c} differs by {err:.1e}"


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("name", SENSOR_NAMES)
def test_operators_agree_between_backends(name, dtype, pupil, rng):
    cpp = fwfs_rt.Sensor(pupil, CATALOGUE[name], dtype=dtype, planner="estimate")
    tai = fwfs_rt.Sensor(pupil, CATALOGUE[name], dtype=dtype, backend="taichi")
    phi = smooth_phase(pupil, 1.0, seed=31)
    h, r = rng.normal(size=pupil.shape) * pupil, rng.normal(size=pupil.shape)
    for quantity, args in (("intensity", (phi,)), ("derivative", (phi, h)), ("adjoint", (phi, r))):
        a, b = getattr(cpp, quantity)(*args), getattr(tai, quantity)(*args)
        err = np.max(np.abs(a - b)) / np.max(np.abs(a))
        assert err <= TOL[dtype], f"{name} {dtype}: {quantity} differs by {err:.1e}"


@pytest.mark.parametrize("name", SENSOR_NAMES)
def test_first_twenty_nope_iterates_agree(name, pupil):
    truth = smooth_phase(pupil, 0.3, seed=32)
    runs = []
    for backend in ("cpp", "taichi"):
        s = fwfs_rt.Sensor(pupil, CATALOGUE[name], dtype="float32", backend=backend)
        runs.append(fwfs_rt.Nope(s, iterations=20).reconstruct(s.intensity(truth), record=True))
    a, b = runs
    assert a.status == b.status and a.iterations == b.iterations, name
    err = np.max(np.abs(a.history - b.history)) / np.max(np.abs(truth))
    assert err < 1e-4, f"{name}: NOPE iterates differ by {err:.1e} of the phase's peak"
    np.testing.assert_allclose(a.residual_norms, b.residual_norms, rtol=1e-3, atol=1e-6)


def test_taichi_guards_and_warm_start(pupil):
    s = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64", backend="taichi")
    frame = s.intensity(smooth_phase(pupil, 0.3, seed=33))
    solver = fwfs_rt.Nope(s, iterations=5, warm_start=True)
    first = solver.reconstruct(frame)
    bad = frame.copy()
    bad[1, 1] = np.inf
    res = solver.reconstruct(bad)
    assert res.status == "non_finite_frame"
    np.testing.assert_array_equal(res.phase, first.phase)
    flat = fwfs_rt.Nope(s, iterations=3).reconstruct(s.intensity(np.zeros_like(frame)))
    assert flat.status == "zero_step" and np.all(flat.phase == 0)


def test_start_up_and_compile_times_are_reported(pupil):
    fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], backend="taichi").intensity(np.zeros_like(pupil))
    t = taichi_kernels.timings()
    assert t["startup_seconds"] > 0
    assert t["first_call_seconds"]["pupil_field"] > 0


def test_unknown_backend_is_refused(pupil):
    with pytest.raises(ValueError, match="backend"):
        fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], backend="cuda")


def test_compare_sensors_runs_on_the_taichi_backend():
    from fwfs_rt.studies import sensor_comparison as sc

    kw = dict(N=64, D=16, iterations=10, names=["pyramid", "cone"], progress=False)
    a = sc.compare_sensors(backend="cpp", **kw)
    b = sc.compare_sensors(backend="taichi", **kw)
    for noise in a.errors:
        for name in a.errors[noise]:
            np.testing.assert_allclose(b.errors[noise][name], a.errors[noise][name], rtol=1e-6)


@pytest.mark.parametrize("domains", [1, 2])
def test_pcured_agrees_between_backends(pupil, domains):
    from taichi_kernels.pcured import TaichiPcured

    from conftest import D

    sensor = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    pc = fwfs_rt.PCuReD(sensor, dm, training=3, domains=domains)
    frame = sensor.intensity(smooth_phase(pupil, 0.2, seed=34))
    sx, sy = (np.ascontiguousarray(s, np.float64) for s in pc._slopes(frame))
    args = (D, [int(v) for v in pc._valid.ravel()], [int(v) for v in pc._grid_index],
            list(pc.taps_x), list(pc.taps_y), domains)
    cpp, tai = np.empty(dm.actuators), np.empty(dm.actuators)
    fwfs_rt._core.PcuredF64(*args).reconstruct(sx, sy, cpp)
    TaichiPcured(*args).reconstruct(sx, sy, tai)
    err = np.max(np.abs(cpp - tai)) / np.max(np.abs(cpp))
    assert err < 1e-12, f"PCuReD commands differ by {err:.1e} (domains={domains})"


def test_pcured_class_follows_the_sensor_backend(pupil):
    from conftest import D

    phase = smooth_phase(pupil, 0.2, seed=35)
    out = []
    for backend in ("cpp", "taichi"):
        s = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float32", backend=backend)
        pc = fwfs_rt.PCuReD(s, fwfs_rt.FriedDM(D, pupil), training=3)
        out.append(pc.reconstruct(s.intensity(phase)))
    # float32 sensors on two backends (1e-5 apart), then the same taps and CuReD
    np.testing.assert_allclose(out[1], out[0], rtol=0, atol=1e-3 * np.max(np.abs(out[0])))
