"""One generic suite run for every catalogue sensor (and a modulated pyramid), in float64
and float32: agreement with a direct NumPy implementation, flux conservation, the
adjoint identity, the derivative against finite differences, bitwise repeatability.

Tolerances: float64 results are a few FFTs of rounding (1e-16 relative, times ~log N)
away from numpy's; 1e-12 leaves a wide margin. float32 carries ~6e-8 relative rounding
per operation; the FFTs amplify it to ~1e-6 at N = 64, so 1e-5 relative is the bound.
"""

import numpy as np
import pytest

import fwfs_rt

from conftest import CATALOGUE, SENSOR_NAMES, smooth_phase

RTOL = {"float64": 1e-12, "float32": 1e-5}
DTYPES = ["float64", "float32"]


def numpy_intensity(pupil, phi, mask_set):
    """Direct NumPy model: I = sum_c w_c |ifft2(M_c . fft2(chi e^{-i phi}))|^2."""
    spectrum = np.fft.fft2(pupil * np.exp(-1j * phi))
    return sum(w * np.abs(np.fft.ifft2(np.fft.ifftshift(m) * spectrum)) ** 2
               for m, w in zip(mask_set.masks, mask_set.weights))


_SENSORS = {}


def sensor(name, dtype, pupil, backend="cpp"):
    key = (name, dtype, backend)
    if key not in _SENSORS:
        _SENSORS[key] = fwfs_rt.Sensor(pupil, CATALOGUE[name], dtype=dtype, planner="estimate",
                                       backend=backend)
    return _SENSORS[key]


@pytest.fixture(params=SENSOR_NAMES)
def name(request):
    return request.param


@pytest.fixture(params=DTYPES)
def dtype(request):
    return request.param


@pytest.fixture(params=["cpp", "taichi"])
def backend(request):
    """The suite runs on the C++ core and on the Taichi prototype."""
    return request.param


def test_catalogue_is_complete():
    expected = {"pyramid", "flattened_pyramid", "three_sided_pyramid", "five_sided_pyramid",
                "x_roof", "y_roof", "two_roofs", "cone", "zernike", "iquad", "bio_edge_sharp",
                "bio_edge_grey", "deep_pyramid", "modulated_pyramid"}
    assert expected <= set(CATALOGUE)


def test_intensity_matches_numpy(name, dtype, pupil, backend):
    phi = smooth_phase(pupil, 1.0, seed=1)
    got = sensor(name, dtype, pupil, backend).intensity(phi)
    assert got.dtype == np.dtype(dtype) and got.shape == pupil.shape
    ref = numpy_intensity(pupil, phi.astype(dtype).astype(np.float64), CATALOGUE[name])
    err = np.max(np.abs(got - ref)) / np.max(ref)
    assert err <= RTOL[dtype], f"{name} {dtype}: intensity differs from NumPy by {err:.2e}"


def test_flux_conserved_for_lossless_masks(name, dtype, pupil, backend):
    ms = CATALOGUE[name]
    if not ms.lossless():
        pytest.skip(f"{name} absorbs light (sum_c w_c |M_c|^2 != 1)")
    phi = smooth_phase(pupil, 2.0, seed=2)
    flux = sensor(name, dtype, pupil, backend).intensity(phi).astype(np.float64).sum()
    assert abs(flux - np.sum(pupil ** 2)) <= RTOL[dtype] * np.sum(pupil ** 2), name


def test_adjoint_identity(name, dtype, pupil, backend, rng):
    s = sensor(name, dtype, pupil, backend)
    phi = smooth_phase(pupil, 1.0, seed=3)
    h = rng.normal(size=pupil.shape) * pupil
    r = rng.normal(size=pupil.shape)
    dI = s.derivative(phi, h).astype(np.float64)
    adj = s.adjoint(phi, r).astype(np.float64)
    lhs, rhs = np.sum(dI * r.astype(dtype)), np.sum(h.astype(dtype) * adj)
    # relative to the Cauchy-Schwarz bound, so cancellation in <I'h, r> cannot hide errors
    scale = np.linalg.norm(dI) * np.linalg.norm(r)
    assert abs(lhs - rhs) <= RTOL[dtype] * scale, f"{name} {dtype}: {lhs} vs {rhs}"
    assert np.all(adj[pupil == 0] == 0), "the adjoint is supported on the pupil"


def test_adjoint_identity_with_pixel_weights(pupil, rng):
    w = rng.uniform(0, 1, size=pupil.shape)
    w[5:9, :] = 0.0  # dead rows
    s = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64", pixel_weights=w)
    phi = smooth_phase(pupil, 1.0, seed=4)
    h, r = rng.normal(size=pupil.shape) * pupil, rng.normal(size=pupil.shape)
    dI, adj = s.derivative(phi, h), s.adjoint(phi, r)
    lhs, rhs = np.sum(w * dI * r), np.sum(h * adj)
    assert abs(lhs - rhs) <= 1e-12 * np.linalg.norm(dI) * np.linalg.norm(r)
    plain = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64").adjoint(phi, w * r)
    np.testing.assert_allclose(adj, plain, rtol=0, atol=1e-12 * np.abs(plain).max())


def test_derivative_matches_finite_differences(name, pupil, backend, rng):
    s = sensor(name, "float64", pupil, backend)
    phi = smooth_phase(pupil, 1.0, seed=5)
    h = smooth_phase(pupil, 1.0, seed=6)
    eps = 1e-5  # central difference: truncation ~eps^2 = 1e-10, rounding ~1e-16/eps = 1e-11
    fd = (s.intensity(phi + eps * h) - s.intensity(phi - eps * h)) / (2 * eps)
    dI = s.derivative(phi, h)
    err = np.linalg.norm(dI - fd) / np.linalg.norm(dI)
    assert err < 1e-7, f"{name}: derivative vs finite differences {err:.2e}"


def test_float32_derivative_and_adjoint_match_float64(name, pupil, rng):
    phi = smooth_phase(pupil, 1.0, seed=7)
    h, r = rng.normal(size=pupil.shape) * pupil, rng.normal(size=pupil.shape)
    s32, s64 = sensor(name, "float32", pupil), sensor(name, "float64", pupil)
    for op, x in (("derivative", h), ("adjoint", r)):
        a = getattr(s32, op)(phi, x).astype(np.float64)
        b = getattr(s64, op)(phi.astype(np.float32), x.astype(np.float32))
        err = np.linalg.norm(a - b) / np.linalg.norm(b)
        assert err < 1e-5, f"{name} {op}: float32 vs float64 {err:.2e}"


def test_bitwise_identical_on_repeat(name, dtype, pupil, backend, rng):
    s = sensor(name, dtype, pupil, backend)
    phi = smooth_phase(pupil, 1.0, seed=8)
    other = smooth_phase(pupil, 3.0, seed=9)
    h = rng.normal(size=pupil.shape) * pupil
    first = (s.intensity(phi), s.derivative(phi, h), s.adjoint(phi, h))
    s.intensity(other)  # state from another call must not leak into the next
    s.derivative(other, h)
    second = (s.intensity(phi), s.derivative(phi, h), s.adjoint(phi, h))
    for a, b in zip(first, second):
        assert np.array_equal(a, b)


def test_out_is_written_in_place(pupil):
    s = sensor("pyramid", "float32", pupil)
    out = np.empty(pupil.shape, np.float32)
    res = s.intensity(smooth_phase(pupil, 1.0, seed=10), out=out)
    assert res is out
    assert np.array_equal(out, s.intensity(smooth_phase(pupil, 1.0, seed=10)))


@pytest.mark.parametrize("dtype", DTYPES)
def test_pruned_transforms_equal_the_plain_ones(name, dtype, pupil, rng):
    """The optimised path (pruned FFTs of pupil-supported fields) against the plain one."""
    phi = smooth_phase(pupil, 1.0, seed=14)
    h, r = rng.normal(size=pupil.shape) * pupil, rng.normal(size=pupil.shape)
    fast = sensor(name, dtype, pupil)
    plain = fwfs_rt.Sensor(pupil, CATALOGUE[name], dtype=dtype, planner="estimate", prune=False)
    for op, args in (("intensity", (phi,)), ("derivative", (phi, h)), ("adjoint", (phi, r))):
        a, b = getattr(fast, op)(*args), getattr(plain, op)(*args)
        err = np.max(np.abs(a - b)) / np.max(np.abs(b))
        assert err <= RTOL[dtype], f"{name} {op}: pruned vs plain {err:.2e}"
    it_fast = fwfs_rt.Nope(fast, iterations=20).reconstruct(fast.intensity(phi), record=True)
    it_plain = fwfs_rt.Nope(plain, iterations=20).reconstruct(plain.intensity(phi), record=True)
    scale = np.max(np.abs(phi))
    # 20 iterations compound the rounding: 1e-3 of the phase in float32, 1e-9 in float64
    tol = {"float64": 1e-9, "float32": 1e-3}[dtype]
    assert np.max(np.abs(it_fast.history - it_plain.history)) <= tol * scale, name
