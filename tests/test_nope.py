"""NOPE (docs/spec.md section 4): the iteration against a NumPy transcription of paper eq. n2,
every sensor, the stopping rules, warm and given starts, the guards (non-finite frame,
zero step) and the band variant."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.nope import radial_bands

from conftest import CATALOGUE, D, N, SENSOR_NAMES, smooth_phase

ON = fwfs_rt.disc_pupil(N, D) > 0


def rel_error(phase, truth):
    """Relative RMS error over the pupil, piston removed."""
    d = (phase - truth)[ON]
    t = truth[ON]
    return np.sqrt(np.mean((d - d.mean()) ** 2) / np.mean((t - t.mean()) ** 2))


def reference_nope(sensor, frame, iterations, alpha=3.0, phi0=None, fixed=None):
    """Paper eq. n2 written with the sensor's Python operators; the sensor's pixel
    weights W (if any) weight the residual in the adjoint (Sensor.adjoint applies them)
    and the step's denominator ||I'(psi) g||_W^2."""
    W = sensor.pixel_weights
    W = np.ones(frame.shape) if W is None else W.astype(np.float64)
    phi = np.zeros(frame.shape) if phi0 is None else phi0.astype(np.float64)
    prev = phi.copy()
    out = []
    for k in range(iterations):
        psi = phi + (k - 1) / (k + alpha - 1) * (phi - prev)
        r = frame - sensor.intensity(psi)
        g = sensor.adjoint(psi, r)
        omega = fixed if fixed is not None else \
            np.sum(g ** 2) / np.sum(W * sensor.derivative(psi, g) ** 2)
        prev, phi = phi, psi + omega * g
        out.append(phi)
    return out


@pytest.fixture(scope="module")
def truth(pupil):
    return smooth_phase(pupil, 0.3, seed=21)


def _sensor(name, pupil, dtype="float64", **kw):
    return fwfs_rt.Sensor(pupil, CATALOGUE[name], dtype=dtype, planner="estimate", **kw)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("weights", [None, "graded"])
@pytest.mark.parametrize("alpha", [3.0, 4.5, 12.0])
@pytest.mark.parametrize("step", ["steepest", 0.05])
def test_iterates_match_the_papers_formula(pupil, truth, step, alpha, weights, threads):
    # across the Nesterov parameter (the momentum (k-1)/(k+alpha-1) differs from the
    # second iterate on) and with non-binary pixel weights (0.2..1.8, some pixels 0),
    # which weight both the adjoint's residual and the step's denominator; float64:
    # the core and the reference differ by FFT rounding only, ~1e-15 per iterate. On one
    # thread the step's denominator is summed in the backward transform's last pass, on
    # a pool of two in a pass of its own: both paths against the formula
    pw = None
    if weights:
        pw = 0.2 + 1.6 * np.random.default_rng(4).random((N, N))
        pw[::7, ::5] = 0.0
    s = _sensor("pyramid", pupil, pixel_weights=pw, threads=threads)
    frame = s.intensity(truth)
    got = fwfs_rt.Nope(s, iterations=8, step=step, alpha=alpha).reconstruct(frame, record=True)
    ref = reference_nope(s, frame, 8, alpha=alpha, fixed=None if step == "steepest" else step)
    assert got.iterations == 8 and got.status == "completed"
    for k in range(8):
        np.testing.assert_allclose(got.history[k], ref[k], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.phase, got.history[-1])


def test_weighted_steps_on_a_sensor_of_two_channels(pupil, truth):
    # two_roofs (2 channels): the step's denominator ||I'(psi) g||_W^2 is summed in the
    # unfused pass over the channels (the one-channel pyramid above takes the fused
    # one), with the pixel weights of the test above; float64, same bound (FFT rounding)
    pw = 0.2 + 1.6 * np.random.default_rng(4).random((N, N))
    pw[::7, ::5] = 0.0
    s = _sensor("two_roofs", pupil, pixel_weights=pw)
    frame = s.intensity(truth)
    got = fwfs_rt.Nope(s, iterations=8).reconstruct(frame, record=True)
    ref = reference_nope(s, frame, 8)
    assert got.iterations == 8 and got.status == "completed"
    for k in range(8):
        np.testing.assert_allclose(got.history[k], ref[k], rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", SENSOR_NAMES)
def test_converges_for_every_sensor_without_unseen_modes(name, pupil, truth):
    s = _sensor(name, pupil)
    frame = s.intensity(truth)
    res = fwfs_rt.Nope(s, iterations=60).reconstruct(frame)
    assert res.status in ("completed", "zero_step") and np.all(np.isfinite(res.phase))
    # the residual on the detector always falls a lot: the model is exact here
    assert res.residual_norms[-1] < 0.05 * res.residual_norms[0], name
    if name in ("x_roof", "y_roof"):
        return  # a single roof does not see one tilt (checked below)
    assert rel_error(res.phase, truth) < 0.1, name


def test_single_roof_leaves_its_tilt(pupil):
    # the x-roof splits the focal plane along kx: a y tilt only slides the PSF along
    # its edge, which the detector does not see
    y, x = (np.mgrid[:N, :N] - (N - 1) / 2) * ON
    tilt = 0.05 * y
    bump = smooth_phase(pupil, 0.05, seed=22) * ON
    s = _sensor("x_roof", pupil)
    res = fwfs_rt.Nope(s, iterations=200).reconstruct(s.intensity(tilt + bump))
    err = (res.phase - tilt - bump)[ON]
    err -= err.mean()
    # the error is mostly that y tilt (fraction of the error's energy), and most of it
    # stays unreconstructed
    ys = y[ON] - y[ON].mean()
    along = (err @ ys) / (ys @ ys)
    assert np.sum((along * ys) ** 2) > 0.7 * np.sum(err ** 2)
    assert abs(along) > 0.5 * 0.05


def test_float32_iteration_follows_float64(pupil, truth):
    r32 = fwfs_rt.Nope(_sensor("pyramid", pupil, "float32"), iterations=20).reconstruct(
        _sensor("pyramid", pupil, "float32").intensity(truth))
    r64 = fwfs_rt.Nope(_sensor("pyramid", pupil), iterations=20).reconstruct(
        _sensor("pyramid", pupil).intensity(truth))
    assert r32.phase.dtype == np.float32
    assert rel_error(r32.phase, r64.phase) < 1e-3


def test_discrepancy_principle(pupil, truth):
    s = _sensor("pyramid", pupil)
    rng = np.random.default_rng(5)
    noise = 1e-3 * rng.normal(size=pupil.shape)
    frame = s.intensity(truth) + noise
    delta, tau = np.linalg.norm(noise), 1.5
    res = fwfs_rt.Nope(s, iterations=200, tau=tau, delta=delta).reconstruct(frame)
    assert res.status == "discrepancy"
    assert res.residual_norms[-1] <= tau * delta < res.residual_norms[-2]
    assert res.iterations == len(res.residual_norms) - 1 < 200
    np.testing.assert_allclose(np.linalg.norm(frame - s.intensity(res.phase)),
                               res.residual_norms[-1], rtol=1e-10)


def test_given_and_warm_starts(pupil, truth):
    s = _sensor("pyramid", pupil)
    frame = s.intensity(truth)
    cold = fwfs_rt.Nope(s, iterations=5).reconstruct(frame)
    warm = fwfs_rt.Nope(s, iterations=5, warm_start=True)
    a = warm.reconstruct(frame)
    np.testing.assert_array_equal(a.phase, cold.phase)
    b = warm.reconstruct(frame)                      # continues from a
    assert b.residual_norms[0] < 0.5 * a.residual_norms[0]
    np.testing.assert_allclose(b.residual_norms[0], np.linalg.norm(frame - s.intensity(a.phase)),
                               rtol=1e-10)
    given = fwfs_rt.Nope(s, iterations=5).reconstruct(frame, phi0=a.phase)
    np.testing.assert_array_equal(given.phase, b.phase)
    warm.reset()
    assert not warm.has_warm_state
    np.testing.assert_array_equal(warm.reconstruct(frame).phase, cold.phase)


def test_non_finite_frame_keeps_the_last_good_state(pupil, truth):
    s = _sensor("pyramid", pupil)
    frame = s.intensity(truth)
    solver = fwfs_rt.Nope(s, iterations=5, warm_start=True)
    first = solver.reconstruct(frame)
    for value in (np.inf, -np.inf):  # the check is a sum of v - v: inf - inf is NaN too
        bad = frame.copy()
        bad[-1, -1] = value
        assert solver.reconstruct(bad).status == "non_finite_frame"
    bad = frame.copy()
    bad[3, 4] = np.nan
    res = solver.reconstruct(bad)
    assert res.status == "non_finite_frame" and res.iterations == 0 and not res.ok
    np.testing.assert_array_equal(res.phase, first.phase)       # the warm start, untouched
    again = solver.reconstruct(frame)
    expected = fwfs_rt.Nope(s, iterations=5).reconstruct(frame, phi0=first.phase)
    np.testing.assert_array_equal(again.phase, expected.phase)


def test_zero_step_at_a_stationary_point(pupil):
    s = _sensor("pyramid", pupil)
    flat = np.zeros(pupil.shape)
    res = fwfs_rt.Nope(s, iterations=5).reconstruct(s.intensity(flat))
    assert res.status == "zero_step" and res.iterations == 0
    assert np.all(res.phase == 0)


def test_pixel_weights_ignore_masked_pixels(pupil, truth):
    w = np.ones(pupil.shape)
    w[:, :3] = 0.0
    s = _sensor("pyramid", pupil, pixel_weights=w)
    frame = s.intensity(truth)
    spoilt = frame.copy()
    spoilt[:, :3] = 1e3
    a = fwfs_rt.Nope(s, iterations=10).reconstruct(frame)
    b = fwfs_rt.Nope(s, iterations=10).reconstruct(spoilt)
    np.testing.assert_array_equal(a.phase, b.phase)


def test_bands(pupil, truth):
    s = _sensor("pyramid", pupil)
    frame = s.intensity(truth)
    whole = [(np.ones(pupil.shape), 1.0)]
    a = fwfs_rt.Nope(s, iterations=10).reconstruct(frame)
    b = fwfs_rt.Nope(s, iterations=10, bands=whole).reconstruct(frame)
    np.testing.assert_allclose(b.phase, a.phase, rtol=0, atol=1e-9)
    bands = radial_bands(N, D, [3.0], weights=[1.0, 1.0])
    assert np.array_equal(bands[0][0] + bands[1][0], np.ones(pupil.shape))
    c = fwfs_rt.Nope(s, iterations=80, bands=bands).reconstruct(frame)
    assert rel_error(c.phase, truth) < 0.05


def test_bad_arguments(pupil):
    s = _sensor("pyramid", pupil)
    for kw, match in [({"iterations": 0}, "iterations"), ({"alpha": 2.0}, "alpha"),
                      ({"step": "newton"}, "step"), ({"step": -1.0}, "step"),
                      ({"tau": 1.5}, "tau, delta"), ({"tau": 0.5, "delta": 1.0}, "tau"),
                      ({"bands": [(np.ones((3, 3)), 1.0)]}, "bands")]:
        with pytest.raises(ValueError, match=match):
            fwfs_rt.Nope(s, **kw)
    solver = fwfs_rt.Nope(s, iterations=2)
    with pytest.raises(ValueError, match="frame"):
        solver.reconstruct(np.zeros((N, N + 1)))
    with pytest.raises(ValueError, match="phi0"):
        solver.reconstruct(np.zeros((N, N)), phi0=np.full((N, N), np.inf))
    with pytest.raises(ValueError, match="sensor"):
        fwfs_rt.Nope("pyramid")


def test_normalise_scales_a_frame_to_model_units(pupil, truth):
    s = _sensor("pyramid", pupil)
    frame = s.intensity(truth)
    nope = fwfs_rt.Nope(s, iterations=10)
    scaled = nope.normalise(37.0 * frame)
    np.testing.assert_allclose(scaled.sum(), s.intensity(np.zeros_like(truth)).sum(), rtol=1e-12)
    np.testing.assert_allclose(nope.reconstruct(scaled).phase, nope.reconstruct(frame).phase,
                               rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="frame"):
        nope.normalise(np.zeros_like(frame))
