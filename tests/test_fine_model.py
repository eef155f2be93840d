"""The command-space model's real-time form (fwfs/fine_model.hpp; docs/spec.md section
4.11) against CommandModel (fwfs/command_model.hpp), the reference it must equal: the
same frame, the same NOPE iterates, the same guards, in both precisions; and the
`fine2` model of the loop (OversampledNope at m = 2, float32) on it."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt import _core

N, M, D = 16, 2, 8           # detector grid, oversampling, subapertures (= detector pupil pixels)


@pytest.fixture(scope="module")
def optics():
    fine = fwfs_rt.disc_pupil(M * N, M * D)
    out = {}
    for dt in ("float64", "float32"):
        out[dt] = (fwfs_rt.Sensor(fine, fwfs_rt.masks.pyramid(M * N, M * N // 4), dtype=dt, planner="estimate"),
                   fwfs_rt.FriedDM(D, fine, dtype=dt))
    return out


@pytest.mark.parametrize("prior", [0.0, 0.3])
def test_equals_the_command_model(optics, prior):
    sensor, dm = optics["float64"]
    rng = np.random.default_rng(3)
    truth = 0.8 * rng.normal(size=dm.actuators)
    c0 = 0.7 * truth
    ref = _core.CommandNopeF64(dm._core, sensor._core, M, prior, 8)
    fast = _core.FineNopeF64(dm._core, sensor._core, M, prior, 8)
    assert fast.prior_weight == ref.prior_weight
    s, s2 = np.empty((N, N)), np.empty((N, N))
    ref.frame(truth, s)
    fast.frame(truth, s2)
    # the same sums in another order: float64 rounding, ~1e-16 of the frame's scale
    np.testing.assert_allclose(s2, s, rtol=0, atol=1e-13 * np.abs(s).max())
    hist_a, hist_b = np.zeros((8, dm.actuators)), np.zeros((8, dm.actuators))
    a, b = np.empty(dm.actuators), np.empty(dm.actuators)
    for core in (ref, fast):
        core.set_prior_centre(c0)
    ia = ref.reconstruct(s, c0, a, hist_a)
    ib = fast.reconstruct(s, c0, b, hist_b)
    assert ia[:2] == ib[:2] == (8, "completed")
    # 8 iterations of operators equal to ~1e-16 relative: the iterates agree to ~1e-13
    # (each step amplifies a perturbation by at most ~1 + omega ||F'||^2 ~ a few)
    np.testing.assert_allclose(hist_b, hist_a, rtol=0, atol=1e-10 * np.abs(truth).max())
    np.testing.assert_allclose(ib[2], ia[2], rtol=1e-10)
    assert ib[2][-1] < 0.8 * ib[2][0]          # and the iteration does fit the frame (prior or not)


@pytest.mark.parametrize("masks, separable", [
    (lambda n: fwfs_rt.masks.pyramid(n, n // 4), True),             # exp(2 pi i a (|kx| + |ky|) / n)
    (lambda n: fwfs_rt.masks.n_sided_pyramid(n, 3, n / 4), False),  # a 3-sided pyramid is not separable
    (lambda n: fwfs_rt.masks.cone(n, n / 4), False),                # nor is the cone
])
def test_both_paths_equal_the_command_model(masks, separable):
    """The separable 1-D passes (one channel, M = a b^T) and the sensor's 2-D transforms
    (any other mask) evaluate the same operator: frames, and 5 NOPE iterates, as
    CommandModel's to float64 rounding (argued in test_equals_the_command_model)."""
    fine = fwfs_rt.disc_pupil(M * N, M * D)
    sensor = fwfs_rt.Sensor(fine, masks(M * N), dtype="float64", planner="estimate")
    dm = fwfs_rt.FriedDM(D, fine, dtype="float64")
    ref = _core.CommandNopeF64(dm._core, sensor._core, M, 0.1, 5)
    fast = _core.FineNopeF64(dm._core, sensor._core, M, 0.1, 5)
    assert fast.separable is separable
    c = 0.5 * np.random.default_rng(4).normal(size=dm.actuators)
    s, s2 = np.empty((N, N)), np.empty((N, N))
    ref.frame(c, s)
    fast.frame(c, s2)
    # the separable path factors the stored mask (each factor within ~n eps of the
    # sampled phase's own rounding): still ~1e-15 of the frame's scale
    np.testing.assert_allclose(s2, s, rtol=0, atol=1e-13 * np.abs(s).max())
    c0 = np.zeros(dm.actuators)
    for core in (ref, fast):
        core.set_prior_centre(c0)
    a, b = np.empty(dm.actuators), np.empty(dm.actuators)
    ha, hb = np.zeros((5, dm.actuators)), np.zeros((5, dm.actuators))
    ref.reconstruct(s, c0, a, ha)
    fast.reconstruct(s, c0, b, hb)
    np.testing.assert_allclose(hb, ha, rtol=0, atol=1e-10 * np.abs(c).max())


def test_float32(optics):
    sensor, dm = optics["float64"]
    s32, dm32 = optics["float32"]
    c = 0.5 * np.random.default_rng(8).normal(size=dm.actuators)
    core = _core.FineNopeF64(dm._core, sensor._core, M, 0.0, 20)
    core32 = _core.FineNopeF32(dm32._core, s32._core, M, 0.0, 20)
    frame = np.empty((N, N))
    core.frame(c, frame)
    c0 = np.zeros(dm.actuators)
    a, b = np.empty(dm.actuators), np.empty(dm.actuators, np.float32)
    _, _, norms = core.reconstruct(frame, c0, a, None)
    core32.reconstruct(frame.astype(np.float32), c0.astype(np.float32), b, None)
    # ~6e-8 relative rounding per operation, compounded over 20 iterations
    assert np.max(np.abs(a - b)) < 1e-3 * np.max(np.abs(a))
    assert norms[-1] < 0.1 * norms[0]


def test_fine2_model_in_the_loop():
    from fwfs_rt.reconstructors import OversampledNope
    from fwfs_rt.sim.loop import FINE2_M, LoopConfig, LoopSystem, Telescope

    system = LoopSystem(Telescope(diameter=4.0, subapertures=8, os=4))
    rec = system.reconstructor("mvm+nope", model="fine2", iterations=10, prior=0.01)
    assert isinstance(rec, OversampledNope) and rec.m == FINE2_M and rec.dtype == np.float32
    assert LoopConfig(model="fine2").model == "fine2"
    with pytest.raises(ValueError, match="dtype"):
        OversampledNope(rec.seed, system.masks, m=2, dtype="int8")
    # on the truth's noise-free frame of a mirror shape, 10 iterations from the seed
    # reduce the frame residual of the 2x model (its own mismatch with the truth is
    # ~5 %: docs/spec.md 4.10)
    c = 0.3 * np.random.default_rng(1).normal(size=system.dm.actuators)
    frame = system.instrument_frame(c)
    out = rec.reconstruct(frame)
    seed = rec.seed.reconstruct(frame)
    scaled = frame * rec._flux / frame.sum()
    assert np.linalg.norm(rec.model_frame(out) - scaled) < np.linalg.norm(rec.model_frame(seed) - scaled)
    assert np.all(np.isfinite(out)) and rec.last_status == "completed"
