"""The Taichi prototype (taichi_kernels) against the C++ core, for every catalogue sensor:
masks, intensities, derivatives, adjoints and the first 20 NOPE iterates; NOPE's
variants (Nesterov parameter, non-binary pixel weights, fixed step, bands, the
discrepancy principle, the guards); the Taichi FFT against numpy.fft; NOPE on a model
other than the sensor (the protocol of taichi_kernels.model) against NumPy.

Tolerances: masks are evaluated in double by both, from the same formulas: 1e-12. The
operators in float64 differ by FFT rounding (the Taichi FFT against FFTW): 1e-12
relative to the largest value; in float32 each side carries ~6e-8 relative rounding per
operation, amplified by the FFTs: 1e-5. Twenty float32 NOPE iterates compound that
through the step and the momentum: 1e-4 of the phase's peak (measured ~1e-6); in
float64 1e-12 (measured ~2e-15). The FFT: a length-n transform has O(log n) roundings
of 1.1e-16 (float64) or 6e-8 (float32) relative to the largest output, the generic
O(p^2) butterfly up to p of them: 1e-13 and 2e-6 (measured 1e-15 and 3e-7). The
operators and iterates also at an N that is not a multiple of the SIMD vectors' lanes
(the padded last block of each row), at the same tolerances.
"""

import numpy as np
import pytest

import fwfs_rt
import taichi_kernels
from fwfs_rt.nope import radial_bands
from taichi_kernels import fft as taichi_fft
from taichi_kernels import masks as taichi_masks
from taichi_kernels import model as protocol
from taichi_kernels.nope import TaichiNopeCore

from conftest import CATALOGUE, D, N, SENSOR_NAMES, smooth_phase

TOL = {"float64": 1e-12, "float32": 1e-5}
NOPE_TOL = {"float64": 1e-12, "float32": 1e-4}
FFT_TOL = {"float64": 1e-13, "float32": 2e-6}
ti = taichi_kernels.import_taichi()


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


def _graded_weights():
    """Non-binary pixel weights 0.2..1.8 with some pixels 0."""
    w = 0.2 + 1.6 * np.random.default_rng(4).random((N, N))
    w[::7, ::5] = 0.0
    return w


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_operators_with_pixel_weights_agree_between_backends(dtype, pupil, rng):
    w = _graded_weights()
    cpp = fwfs_rt.Sensor(pupil, CATALOGUE["two_roofs"], dtype=dtype, planner="estimate", pixel_weights=w)
    tai = fwfs_rt.Sensor(pupil, CATALOGUE["two_roofs"], dtype=dtype, backend="taichi", pixel_weights=w)
    phi = smooth_phase(pupil, 1.0, seed=36)
    h, r = rng.normal(size=pupil.shape) * pupil, rng.normal(size=pupil.shape)
    for quantity, args in (("intensity", (phi,)), ("derivative", (phi, h)), ("adjoint", (phi, r))):
        a, b = getattr(cpp, quantity)(*args), getattr(tai, quantity)(*args)
        err = np.max(np.abs(a - b)) / np.max(np.abs(a))
        assert err <= TOL[dtype], f"{dtype}: {quantity} with pixel weights differs by {err:.1e}"


def _variant(name, pupil, truth, dtype):
    """(sensor keywords, Nope keywords, frame maker) of a NOPE variant."""
    noise = 1e-3 * np.random.default_rng(5).normal(size=pupil.shape)
    return {
        "alpha_and_pixel_weights": ({"pixel_weights": _graded_weights()}, {"alpha": 4.5}, lambda s: s.intensity(truth)),
        "fixed_step": ({}, {"step": 0.05}, lambda s: s.intensity(truth)),
        "bands": ({}, {"bands": radial_bands(N, D, [3.0], weights=[1.0, 0.5])}, lambda s: s.intensity(truth)),
        "discrepancy": ({}, {"tau": 1.5, "delta": float(np.linalg.norm(noise))},
                        lambda s: (s.intensity(truth) + noise).astype(dtype)),
    }[name]


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("variant", ["alpha_and_pixel_weights", "fixed_step", "bands", "discrepancy"])
def test_nope_variants_agree_between_backends(variant, dtype, pupil):
    truth = smooth_phase(pupil, 0.3, seed=37)
    skw, nkw, make_frame = _variant(variant, pupil, truth, dtype)
    runs = []
    for backend in ("cpp", "taichi"):
        s = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype=dtype, backend=backend, **skw)
        runs.append(fwfs_rt.Nope(s, iterations=20, **nkw).reconstruct(make_frame(s), record=True))
    a, b = runs
    assert (a.status, a.iterations) == (b.status, b.iterations), variant
    assert a.status == ("discrepancy" if variant == "discrepancy" else "completed")
    err = np.max(np.abs(a.history - b.history)) / np.max(np.abs(truth))
    assert err < NOPE_TOL[dtype], f"{variant} {dtype}: iterates differ by {err:.1e} of the phase's peak"
    np.testing.assert_allclose(b.residual_norms, a.residual_norms, rtol=1e-3 if dtype == "float32" else 1e-10)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_non_finite_step_agrees_between_backends(dtype, pupil):
    # a frame so large that ||I'(psi) g||^2 overflows: the step guard ends the call
    # with the last finite iterate
    scale = {"float32": 1e20, "float64": 1e160}[dtype]
    runs = []
    for backend in ("cpp", "taichi"):
        s = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype=dtype, backend=backend)
        runs.append(fwfs_rt.Nope(s, iterations=5).reconstruct(s.intensity(smooth_phase(pupil, 0.3, seed=38)) * scale))
    a, b = runs
    assert a.status == b.status == "non_finite_step"
    assert a.iterations == b.iterations < 5 and len(a.residual_norms) == len(b.residual_norms) == a.iterations + 1
    assert np.all(np.isfinite(b.phase))
    np.testing.assert_allclose(b.phase, a.phase, rtol=0, atol=NOPE_TOL[dtype] * max(1.0, np.max(np.abs(a.phase))))


def test_start_up_and_compile_times_are_reported(pupil):
    s = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float32", backend="taichi")
    fwfs_rt.Nope(s, iterations=2).reconstruct(s.intensity(smooth_phase(pupil, 0.3, seed=39)))
    t = taichi_kernels.timings()
    assert t["startup_seconds"] > 0
    for name in ("sensor operators (float32)", "nope iteration (float32)", "nope start (float32)",
                 "nope finish (float32)"):
        assert t["first_call_seconds"][name] > 0, name


def test_fft_plans_use_few_stages():
    assert taichi_fft.radices(128) == [16, 8]
    assert taichi_fft.radices(160) == [20, 8]
    assert taichi_fft.radices(77) == [7, 11]          # primes without a butterfly: generic
    assert taichi_fft.radices(1) == []
    for n in range(1, 200):
        assert int(np.prod(taichi_fft.radices(n))) == n, n
    # the butterflies a sensor's kernels compile in
    assert taichi_fft.butterflies(128) == (8, 16)
    assert taichi_fft.butterflies(160) == (8, 20)
    assert taichi_fft.butterflies(77) == (taichi_fft.GENERIC,)
    assert taichi_fft.butterflies(50) == (2, 5)
    assert taichi_fft.butterflies(1) == ()


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_backends_agree_for_n_not_a_multiple_of_the_vector_lanes(dtype, rng):
    # N = 50: rows of 4 vectors of 16 lanes (float32) or 7 of 8 (float64), the last one
    # partly padding; radices 5 x 5 x 2
    n, d = 50, 12
    pupil = fwfs_rt.disc_pupil(n, d)
    ms = fwfs_rt.masks.pyramid(n, n // 4)
    cpp = fwfs_rt.Sensor(pupil, ms, dtype=dtype, planner="estimate")
    tai = fwfs_rt.Sensor(pupil, ms, dtype=dtype, backend="taichi")
    phi = smooth_phase(pupil, 1.0, seed=41)
    h, r = rng.normal(size=pupil.shape) * pupil, rng.normal(size=pupil.shape)
    for quantity, args in (("intensity", (phi,)), ("derivative", (phi, h)), ("adjoint", (phi, r))):
        a, b = getattr(cpp, quantity)(*args), getattr(tai, quantity)(*args)
        err = np.max(np.abs(a - b)) / np.max(np.abs(a))
        assert err <= TOL[dtype], f"N={n} {dtype}: {quantity} differs by {err:.1e}"
    truth = smooth_phase(pupil, 0.3, seed=42)
    a, b = (fwfs_rt.Nope(s, iterations=20).reconstruct(s.intensity(truth), record=True) for s in (cpp, tai))
    assert (a.status, a.iterations) == (b.status, b.iterations)
    err = np.max(np.abs(a.history - b.history)) / np.max(np.abs(truth))
    assert err < NOPE_TOL[dtype], f"N={n} {dtype}: NOPE iterates differ by {err:.1e} of the phase's peak"


def test_step_times_cover_the_schedule(pupil):
    # the profiling aid of bench/bench_taichi.py --breakdown: one row per schedule step;
    # the solver is left usable
    s = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float32", backend="taichi")
    frame = s.intensity(smooth_phase(pupil, 0.3, seed=43))
    solver = fwfs_rt.Nope(s, iterations=3)
    before = solver.reconstruct(frame).phase
    rows = solver._core.step_times(frame, reps=1, rounds=1)
    assert [name for name, _, _ in rows][:3] == ["extrapolate", "set_point", "set_point"]
    assert len(rows) == len(solver._core._schedule(solver._core.model)) and all(t > 0 for _, _, t in rows)
    np.testing.assert_array_equal(solver.reconstruct(frame).phase, before)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 7, 11, 12, 16, 20, 21, 33, 49, 55, 64, 128, 160])
def test_fft_agrees_with_numpy(n, dtype):
    f = taichi_fft.Fft2(n, dtype)
    g = np.random.default_rng(n)
    x = g.normal(size=(n, n)) + 1j * g.normal(size=(n, n))
    x = x.astype(np.complex64 if dtype == "float32" else np.complex128)
    r0, r1 = n // 3, n - n // 4
    band = np.zeros_like(x)
    band[r0:r1] = x[r0:r1]
    inverse_on_band = np.zeros_like(x)
    inverse_on_band[r0:r1] = (np.fft.ifft2(x) * n * n)[r0:r1]
    for name, got, want in (("forward", f.forward(x), np.fft.fft2(x)),
                            ("backward", f.backward(x), np.fft.ifft2(x) * n * n),
                            ("forward of rows r0..r1", f.forward_rows(x, r0, r1), np.fft.fft2(band)),
                            ("backward on rows r0..r1", f.backward_rows(x, r0, r1), inverse_on_band)):
        err = np.max(np.abs(got - want)) / max(np.max(np.abs(want)), 1e-300)
        assert err <= FFT_TOL[dtype], f"n={n} {dtype} {name}: {err:.1e} ({f.description})"


# ---- NOPE on another model: the protocol of taichi_kernels.model ----------------------

@ti.data_oriented
class DiagonalKind:
    """F(x)_i = a_i sin(x_i) with pixel weights W_i (float64); F'(x) h = a cos(x) h, its
    own adjoint. mr: a, W, a cos(x), a sin(x) (n each); mi: n, the support's size, the
    support's indices."""

    dt = ti.f64

    @ti.func
    def set_point(self, mr: ti.template(), mi: ti.template(), j, U: ti.template(), xo):
        n = mi[0]
        for q in range(mi[1]):
            i = mi[2 + q]
            mr[2 * n + i] = mr[i] * ti.cos(U[xo + i])
            mr[3 * n + i] = mr[i] * ti.sin(U[xo + i])

    @ti.func
    def forward(self, mr: ti.template(), mi: ti.template(), j, D: ti.template(), do):
        for i in range(mi[0]):
            D[do + i] = mr[3 * mi[0] + i]

    @ti.func
    def residual(self, mr: ti.template(), mi: ti.template(), j, D: ti.template(), fo, ro) -> ti.f64:
        n = mi[0]
        total = 0.0
        for i in range(n):
            r = D[fo + i] - mr[3 * n + i]
            D[ro + i] = mr[n + i] * r
            total += mr[n + i] * r * r
        return total

    @ti.func
    def adjoint_on_support(self, mr: ti.template(), mi: ti.template(), j, D: ti.template(), ro, U: ti.template(),
                           go):
        for q in range(mi[1]):
            i = mi[2 + q]
            U[go + i] = mr[2 * mi[0] + i] * D[ro + i]

    @ti.func
    def derivative(self, mr: ti.template(), mi: ti.template(), j, U: ti.template(), ho, D: ti.template(),
                   do) -> ti.f64:
        n = mi[0]
        total = 0.0
        for i in range(n):
            D[do + i] = 0.0
        for q in range(mi[1]):
            i = mi[2 + q]
            v = mr[2 * n + i] * U[ho + i]
            D[do + i] = v
            total += mr[n + i] * v * v
        return total

    @ti.func
    def filter_grid(self, mr: ti.template(), mi: ti.template(), j, U: ti.template(), go, H: ti.template(), fo):
        pass  # no phase grid: no band variant

    @ti.func
    def transform(self, mr: ti.template(), mi: ti.template()):
        pass  # no transforms


class DiagonalModel:
    """The Python side of the protocol for DiagonalKind."""

    kind = DiagonalKind()
    dtype = np.dtype(np.float64)
    grid_shape = None

    def __init__(self, a, w, support):
        taichi_kernels.init()
        n = a.size
        self.unknowns = self.data_size = n
        self.support = np.asarray(support, np.int32)
        mr = ti.ndarray(ti.f64, (4 * n,))
        mr.from_numpy(np.concatenate([a, w, np.zeros(2 * n)]))
        mi = ti.ndarray(ti.i32, (2 + self.support.size,))
        mi.from_numpy(np.concatenate([[n, self.support.size], self.support]).astype(np.int32))
        self.arrays = (mr, mi)

    def steps(self, method):
        return 0 if method == protocol.FILTER_GRID else 1


def _numpy_nope(a, w, support, s, iterations, alpha):
    """NOPE (steepest descent, Nesterov) for F(x) = a sin(x) in NumPy."""
    x = np.zeros_like(a)
    prev, out, norms = x.copy(), [], []
    on = np.zeros(a.size, bool)
    on[support] = True
    for k in range(iterations):
        psi = x.copy()
        psi[on] = x[on] + (k - 1) / (k + alpha - 1) * (x[on] - prev[on])
        r = s - a * np.sin(psi)
        norms.append(np.sqrt(np.sum(w * r * r)))
        g = np.where(on, a * np.cos(psi) * w * r, 0.0)
        dg = a * np.cos(psi) * g
        omega = np.sum(g * g) / np.sum(w * dg * dg)
        prev, x = x, np.where(on, psi + omega * g, x)
        out.append(x)
    return out, norms


def test_nope_on_another_model_follows_numpy():
    g = np.random.default_rng(40)
    n = 50
    a, w = 1.0 + g.random(n), 0.5 + g.random(n)
    support = np.flatnonzero(g.random(n) < 0.7)
    truth = np.zeros(n)
    truth[support] = 0.6 * g.normal(size=support.size)
    s = a * np.sin(truth)
    model = DiagonalModel(a, w, support)
    core = TaichiNopeCore(model, 12, 3.5, "steepest", 1.0, 0.0, 0.0, False, [])
    out, hist = np.empty(n), np.zeros((12, n))
    iterations, status, norms = core.reconstruct(s, None, out, hist)
    ref, ref_norms = _numpy_nope(a, w, support, s, 12, 3.5)
    assert (iterations, status) == (12, "completed")
    np.testing.assert_allclose(hist, np.array(ref), rtol=0, atol=1e-12)
    np.testing.assert_allclose(norms, ref_norms, rtol=1e-12)
    np.testing.assert_array_equal(out, hist[-1])
    # at the solution the gradient vanishes: the step's denominator is 0
    assert core.reconstruct(np.zeros(n), None, out, None)[1] == "zero_step"
    with pytest.raises(ValueError, match="grid"):
        TaichiNopeCore(model, 5, 3.0, "steepest", 1.0, 0.0, 0.0, False, [(np.ones(n), 1.0)])


def test_the_protocol_is_checked():
    class Incomplete:
        dtype = np.dtype(np.float64)

    with pytest.raises(ValueError, match="unknowns"):
        TaichiNopeCore(Incomplete(), 5, 3.0, "steepest", 1.0, 0.0, 0.0, False, [])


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
    from taichi_kernels.pcured import TaichiPCuReD

    from conftest import D

    sensor = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    pc = fwfs_rt.PCuReD(sensor, dm, training=3, domains=domains)
    frame = sensor.intensity(smooth_phase(pupil, 0.2, seed=34))
    sx, sy = (np.ascontiguousarray(s, np.float64) for s in pc._slopes(frame))
    args = (D, [int(v) for v in pc._valid.ravel()], [int(v) for v in pc._grid_index],
            list(pc.taps_x), list(pc.taps_y), domains)
    cpp, tai = np.empty(dm.actuators), np.empty(dm.actuators)
    fwfs_rt._core.PCuReDF64(*args).reconstruct(sx, sy, cpp)
    TaichiPCuReD(*args).reconstruct(sx, sy, tai)
    err = np.max(np.abs(cpp - tai)) / np.max(np.abs(cpp))
    assert err < 1e-12, f"PCuReD commands differ by {err:.1e} (domains={domains})"


@pytest.mark.parametrize("width", [0, 1])
def test_pcured_row_global_agrees_between_backends(pupil, width):
    """The row-global preprocessing (docs/spec.md 9.2) in Taichi against the C++ core:
    the same sums in the same order in float64, then the same CuReD, so the commands
    agree to rounding (1e-12 relative, as the taps' test above)."""
    from taichi_kernels.pcured import TaichiPCuReD

    from conftest import D

    sensor = fwfs_rt.Sensor(pupil, CATALOGUE["pyramid"], dtype="float64")
    dm = fwfs_rt.FriedDM(D, pupil)
    pc = fwfs_rt.PCuReD(sensor, dm, preprocessing="row-global", row_width=width, training=300,
                        domains=2)
    frame = sensor.intensity(smooth_phase(pupil, 0.2, seed=36))
    sx, sy = (np.ascontiguousarray(s, np.float64) for s in pc._slopes(frame))
    args = (D, [int(v) for v in pc._valid.ravel()], [int(v) for v in pc._grid_index], [1.0], [1.0], 2)
    cpp, tai = np.empty(dm.actuators), np.empty(dm.actuators)
    core = fwfs_rt._core.PCuReDF64(*args)
    core.set_row_operators(pc.wx, pc.wy)
    core.reconstruct(sx, sy, cpp)
    t = TaichiPCuReD(*args)
    t.set_row_operators(pc.wx, pc.wy)
    assert t.row_width == core.row_width == width
    t.reconstruct(sx, sy, tai)
    err = np.max(np.abs(cpp - tai)) / np.max(np.abs(cpp))
    assert err < 1e-12, f"row-global PCuReD commands differ by {err:.1e} (width={width})"
    with pytest.raises(ValueError, match="wx"):
        t.set_row_operators(np.zeros(pc.wx.shape[:3] + (2, D)), pc.wy)     # an even band
    with pytest.raises(ValueError, match="wy"):
        t.set_row_operators(pc.wx, np.full_like(pc.wy, np.nan))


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
