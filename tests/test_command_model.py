"""NOPE on the command-space oversampled model (fwfs/command_model.hpp; docs/spec.md
section 4.8): the model's frame, residual, adjoint and derivative, and the core's one
NOPE iteration on it, against a NumPy transcription of the regularised iteration

    F(c)  = B I_m(H_m c) / m^2
    g_k   = H_m^T I_m'(H_m psi_k)^* B^T (s - F(psi_k)) / m^2 - mu L^T L (psi_k - c0)
    omega = ||g_k||^2 / (||B I_m'(H_m psi_k) H_m g_k / m^2||^2 + mu ||L g_k||^2)

with the Nesterov schedule of eq. n2 (psi_k = c_k + (k-1)/(k+alpha-1) (c_k - c_{k-1})).
"""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt import _core
from fwfs_rt.sim.truth import bin_frame

N, M, D = 16, 2, 8           # detector grid, oversampling, subapertures (= detector pupil pixels)


@pytest.fixture(scope="module")
def optics():
    fine = fwfs_rt.disc_pupil(M * N, M * D)
    sensor = fwfs_rt.Sensor(fine, fwfs_rt.masks.pyramid(M * N, M * N // 4), dtype="float64",
                            planner="estimate")
    dm = fwfs_rt.FriedDM(D, fine)
    return sensor, dm


def model_frame(sensor, dm, c):
    return bin_frame(sensor.intensity(dm.phase(c)), M) / M ** 2


def reference(sensor, dm, s, c0, iterations, prior, alpha):
    """The regularised command-space iteration in NumPy (see the module docstring)."""
    on = sensor.pupil > 0
    H = dm.influence_matrix()                        # pupil pixels x actuators
    L = dm.laplacian()
    mu = prior * float(H.multiply(H).sum()) / np.trace(L.T @ L)
    c = prev = c0.copy()
    out = []
    for k in range(iterations):
        psi = c + (k - 1) / (k + alpha - 1) * (c - prev)
        phi = dm.phase(psi)
        r = s - model_frame(sensor, dm, psi)
        g = H.T @ sensor.adjoint(phi, np.kron(r, np.ones((M, M))) / M ** 2)[on] - mu * (L.T @ L @ (psi - c0))
        Jg = bin_frame(sensor.derivative(phi, dm.phase(g)), M) / M ** 2
        omega = (g @ g) / (np.sum(Jg ** 2) + mu * np.sum((L @ g) ** 2))
        prev, c = c, psi + omega * g
        out.append(c)
    return out


@pytest.mark.parametrize("prior, alpha", [(0.0, 3.0), (0.3, 3.0), (1.0, 5.0)])
def test_iterates_match_the_numpy_transcription(optics, prior, alpha):
    sensor, dm = optics
    rng = np.random.default_rng(7)
    truth = 0.8 * rng.normal(size=dm.actuators)
    c0 = 0.7 * truth
    s = model_frame(sensor, dm, truth)
    core = _core.CommandNopeF64(dm._core, sensor._core, M, prior, 6, alpha)
    assert core.prior_weight == pytest.approx(
        prior * dm._core.pupil_influence_norm2 / np.trace(dm.laplacian().T @ dm.laplacian()), rel=1e-12)
    core.set_prior_centre(c0)
    hist, out = np.zeros((6, dm.actuators)), np.empty(dm.actuators)
    iters, status, norms = core.reconstruct(s, c0, out, hist)
    ref = reference(sensor, dm, s, c0, 6, prior, alpha)
    assert (iters, status) == (6, "completed")
    scale = np.max(np.abs(truth))
    for k in range(6):
        # float64 on both sides, the same operators: rounding only (~1e-15 per iterate)
        np.testing.assert_allclose(hist[k], ref[k], rtol=0, atol=1e-11 * scale)
    np.testing.assert_array_equal(out, hist[-1])
    assert norms[-1] < norms[0]


def test_model_frame_and_float32(optics):
    sensor, dm = optics
    c = 0.5 * np.random.default_rng(8).normal(size=dm.actuators)
    core = _core.CommandNopeF64(dm._core, sensor._core, M, 0.0, 20)
    out = np.empty((N, N))
    core.frame(c, out)
    np.testing.assert_allclose(out, model_frame(sensor, dm, c), rtol=0, atol=1e-13)
    # float32 optics and mirror: the same iteration to single precision
    s32 = fwfs_rt.Sensor(sensor.pupil, sensor.mask_set, dtype="float32", planner="estimate")
    dm32 = fwfs_rt.FriedDM(D, sensor.pupil, dtype="float32")
    core32 = _core.CommandNopeF32(dm32._core, s32._core, M, 0.0, 20)
    c0 = np.zeros(dm.actuators)
    a, b = np.empty(dm.actuators), np.empty(dm.actuators, np.float32)
    _, _, norms = core.reconstruct(out, c0, a, None)
    core32.reconstruct(out.astype(np.float32), c0.astype(np.float32), b, None)
    # ~6e-8 relative rounding per operation, compounded over 20 iterations
    assert np.max(np.abs(a - b)) < 1e-3 * np.max(np.abs(a))
    assert norms[-1] < 0.1 * norms[0]      # 20 iterations from flat fit the frame


@pytest.mark.parametrize("name", ["CommandNopeF64", "FineNopeF64"])   # the definition, its real-time form
def test_guards_and_sizes(optics, name):
    sensor, dm = optics
    cls = getattr(_core, name)
    core = cls(dm._core, sensor._core, M, 0.3, 5)
    c0 = np.full(dm.actuators, 0.1)
    bad = np.ones((N, N))
    bad[3, 4] = np.nan
    out = np.empty(dm.actuators)
    iters, status, _ = core.reconstruct(bad, c0, out, None)
    assert (iters, status) == (0, "non_finite_frame")
    np.testing.assert_array_equal(out, c0)            # the start, untouched
    with pytest.raises(ValueError, match="frame"):
        core.reconstruct(np.ones((N + 1, N)), c0, out, None)
    with pytest.raises(ValueError, match="phi0"):
        core.reconstruct(np.ones((N, N)), np.zeros(3), out, None)
    with pytest.raises(ValueError, match="c0"):
        core.set_prior_centre(np.zeros(dm.actuators + 1))
    with pytest.raises(ValueError, match="bin"):
        cls(dm._core, sensor._core, 3, 0.0, 5)       # 3 does not divide 32
    with pytest.raises(ValueError, match="prior"):
        cls(dm._core, sensor._core, M, -1.0, 5)
    other = fwfs_rt.FriedDM(D, fwfs_rt.disc_pupil(N, D))
    with pytest.raises(ValueError, match="mirror"):
        cls(other._core, sensor._core, M, 0.0, 5)
