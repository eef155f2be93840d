"""The atmosphere (fwfs_rt.sim.atmosphere): the von Karman phase screens and the
frozen-flow atmosphere: structure function against von Karman theory, frozen flow,
wavelength scaling, layer fractions, seeds, piston, rms and r0 scaling, bad input."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.sim.atmosphere import FrozenFlowAtmosphere, Layer, von_karman_phase, von_karman_structure_function

M, SCALE, R0, L0 = 64, 0.125, 0.15, 25.0


def structure(phases, r):
    """Mean of the squared phase differences at r pixels along x and y [rad^2]."""
    return np.mean([0.5 * (np.mean((p[:, r:] - p[:, :-r]) ** 2) + np.mean((p[r:, :] - p[:-r, :]) ** 2))
                    for p in phases])


def test_theory_tends_to_kolmogorov_with_the_outer_scale_correction():
    r = np.array([0.01, 0.1])
    kolmogorov = 6.88 * (r / R0) ** (5 / 3)
    # von Karman: D = D_Kolmogorov (1 - 1.485 (r/L0)^(1/3) + ...) for r << L0
    # (a very large L0: the correction is (r/L0)^(1/3) ~ 1 %; beyond ~1e7 m the
    # difference of the two terms in the formula loses its digits)
    np.testing.assert_allclose(von_karman_structure_function(r, R0, 1e6) / kolmogorov, 1.0, rtol=1e-2)
    np.testing.assert_allclose(von_karman_structure_function(r, R0, L0) / kolmogorov,
                               1 - 1.485 * (r / L0) ** (1 / 3), rtol=3e-3)


@pytest.mark.parametrize("layers", [[Layer()], [Layer(0.5, 10, 0), Layer(0.5, 5, 90)]])
def test_structure_function_matches_von_karman(layers):
    # 12 independent screens; docs/spec.md section 6 measured this generator within -7..+12 % of
    # theory, and 12 screens of 64 x 64 leave a few % of sampling noise: 20 % bounds it
    phases = [FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=layers, seed=s).phase() for s in range(12)]
    for r in (1, 2, 4, 8, 16):
        ratio = structure(phases, r) / von_karman_structure_function(r * SCALE, R0, L0)
        assert 0.8 < ratio < 1.2, (r, ratio)


@pytest.mark.parametrize("screens", ["infinite", "fft"])
@pytest.mark.parametrize("direction, axis", [(0.0, 1), (90.0, 0)])
def test_frozen_flow_translates_the_phase(direction, axis, screens):
    # one pixel per step: whole-pixel motion, read without interpolation (fft screens at
    # 90 degrees: cos and sin round, the gathers' fractions are 1e-16 off whole pixels)
    atm = FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=[Layer(1.0, SCALE / 1e-3, direction)], seed=3,
                               screens=screens, duration=0.02 if screens == "fft" else None)
    before = atm.phase()
    for _ in range(3):
        atm.step()
    after = atm.phase()
    if axis == 1:
        np.testing.assert_allclose(after[:, 3:], before[:, :-3], atol=1e-12)
    else:
        np.testing.assert_allclose(after[3:, :], before[:-3, :], atol=1e-12)
    assert np.isclose(atm.time, 3e-3)


def test_sub_pixel_motion_moves_smoothly():
    atm = FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=[Layer(1.0, 0.5 * SCALE / 1e-3, 0.0)], seed=4)
    a = atm.phase()
    atm.step()                      # half a pixel: the mean of the two neighbours
    b = atm.phase()
    np.testing.assert_allclose(b[:, 1:], 0.5 * (a[:, 1:] + a[:, :-1]), atol=1e-12)


def test_rotated_layers_interpolate_bilinearly():
    # the precomputed gathers equal scipy's order-1 map_coordinates at the same points
    from scipy.ndimage import map_coordinates

    atm = FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=[Layer(0.7, 3.3, 27.0), Layer(0.3, 7.1, 200.0)],
                               seed=6)
    c = (M - 1) / 2
    yy, xx = np.mgrid[:M, :M] - c
    for _ in range(7):
        atm.step()
        ref = np.zeros((M, M))
        for la, screen, s in zip(atm.layers, atm._screens, atm._shift):
            t = np.radians(la.direction)
            cs = (atm.size - 1) // 2 + (c - np.floor(c))
            u = cs + xx * np.cos(t) + yy * np.sin(t)
            v = cs - xx * np.sin(t) + yy * np.cos(t)
            ref += map_coordinates(screen.scrn, [u - s, v], order=1)
        np.testing.assert_allclose(atm.phase(), ref, atol=1e-12)


def test_copy_at_another_r0_scales_the_same_realisation():
    atm = FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=[Layer(1.0, 5.0, 30.0)], seed=8)
    atm.step()
    weak = atm.copy(2 * R0)
    np.testing.assert_allclose(weak.phase(), atm.phase() * 2 ** (-5 / 6), rtol=1e-12)
    weak.step()                     # independent: stepping the copy leaves the original alone
    twin = atm.copy()
    twin.step()
    atm.step()
    np.testing.assert_allclose(twin.phase(), atm.phase(), rtol=1e-12)
    np.testing.assert_allclose(weak.phase(), atm.phase() * 2 ** (-5 / 6), rtol=1e-12)
    assert weak.r0 == 2 * R0


def test_wavelength_scaling():
    atm = FrozenFlowAtmosphere(M, SCALE, R0, L0, seed=5)
    np.testing.assert_allclose(atm.phase(2.2e-6), atm.phase(500e-9) * 500 / 2200, rtol=1e-12)


def test_bad_input():
    with pytest.raises(ValueError, match="r0"):
        FrozenFlowAtmosphere(M, SCALE, -1.0)
    with pytest.raises(ValueError, match="layers"):
        FrozenFlowAtmosphere(M, SCALE, R0, layers=[])
    with pytest.raises(ValueError, match="fraction"):
        FrozenFlowAtmosphere(M, SCALE, R0, layers=[Layer(0.0)])
    with pytest.raises(ValueError, match="wavelength"):
        FrozenFlowAtmosphere(M, SCALE, R0).phase(0.0)


# ---- the FFT screens (screens="fft": the ELT runs' fast atmosphere) ----------------------

def test_fft_screens_structure_function_matches_von_karman():
    # 24 independent single-layer atmospheres (FFT screens of 100 x 100 pixels, 12.5 m,
    # half the outer scale: the subharmonics carry the large scales). The tolerance is
    # the sampling error of the mean over the screens, measured from their spread (4
    # standard errors: a false failure at ~6e-5 per separation), plus the method's own
    # deficit: measured on 60 screens of 128 (docs/spec.md section 6) -2..-6 % from 2 to
    # 32 pixels (the subharmonics' three levels leave a little of the largest scales
    # out), so 7 % of bias is allowed. At one pixel the FFT screen lacks the power beyond
    # the grid's Nyquist frequency: measured -10 %, allowed -5..-16 % (that deficit is a
    # property of the sampling, so a screen that matched theory there would be wrong).
    ratios = []
    for s in range(24):
        p = FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=[Layer()], seed=s, screens="fft", duration=0.01).phase()
        ratios.append([structure([p], r) / von_karman_structure_function(r * SCALE, R0, L0) for r in (1, 2, 4, 8, 16)])
    ratios = np.array(ratios)
    mean, se = ratios.mean(axis=0), ratios.std(axis=0, ddof=1) / np.sqrt(len(ratios))
    assert 0.84 - 4 * se[0] < mean[0] < 0.95 + 4 * se[0], (mean[0], se[0])
    for r, m, e in zip((2, 4, 8, 16), mean[1:], se[1:]):
        assert abs(m - 1) < 0.07 + 4 * e, (r, m, e)


@pytest.mark.parametrize("direction, axis", [(0.0, 1), (90.0, 0)])
def test_fft_screens_interpolate_half_a_pixel(direction, axis):
    # half a pixel more: the mean of the two neighbours
    half = FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=[Layer(1.0, 0.5 * SCALE / 1e-3, direction)], seed=3,
                                screens="fft", duration=0.02)
    a = half.phase()
    half.step()
    b = half.phase()
    if axis == 1:
        np.testing.assert_allclose(b[:, 1:], 0.5 * (a[:, 1:] + a[:, :-1]), atol=1e-12)
    else:
        np.testing.assert_allclose(b[1:, :], 0.5 * (a[1:, :] + a[:-1, :]), atol=1e-12)


def test_fft_screens_rotated_layers_interpolate_bilinearly():
    # the gathers equal scipy's order-1 map_coordinates on the static screen, read at the
    # rows the layer has moved to
    from scipy.ndimage import map_coordinates

    atm = FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=[Layer(0.7, 3.3, 27.0), Layer(0.3, 7.1, 200.0)],
                               seed=6, screens="fft", duration=0.05)
    c = (M - 1) / 2
    yy, xx = np.mgrid[:M, :M] - c
    for _ in range(30):
        atm.step()
    ref = np.zeros((M, M))
    for la, screen, s, o, travel in zip(atm.layers, atm._screens, atm._shift, atm._offset, atm._travel):
        t = np.radians(la.direction)
        cs = (atm.size - 1) // 2 + (c - np.floor(c))
        u = cs + xx * np.cos(t) + yy * np.sin(t) + travel - o
        v = cs - xx * np.sin(t) + yy * np.cos(t)
        ref += map_coordinates(screen, [u - s, v], order=1)
    np.testing.assert_allclose(atm.phase(), ref, atol=1e-12)


def test_fft_screens_copy_scale_and_duration():
    atm = FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=[Layer(1.0, 2 * SCALE / 1e-3, 30.0)], seed=8,
                               screens="fft", duration=0.005)
    atm.step()
    weak = atm.copy(2 * R0)
    np.testing.assert_allclose(weak.phase(), atm.phase() * 2 ** (-5 / 6), rtol=1e-12)
    weak.step()                     # independent: stepping the copy leaves the original alone
    twin = atm.copy()
    twin.step()
    atm.step()
    np.testing.assert_array_equal(twin.phase(), atm.phase())
    np.testing.assert_allclose(weak.phase(), atm.phase() * 2 ** (-5 / 6), rtol=1e-12)
    # the same seed: the same screens
    np.testing.assert_array_equal(FrozenFlowAtmosphere(M, SCALE, R0, L0, seed=2, screens="fft").phase(),
                                  FrozenFlowAtmosphere(M, SCALE, R0, L0, seed=2, screens="fft").phase())
    # 2 pixels per step for 5 steps fit the screens made for 5 ms; a 6th step does not
    for _ in range(3):
        atm.step()
    with pytest.raises(ValueError, match="duration"):
        atm.step()
    with pytest.raises(ValueError, match="screens"):
        FrozenFlowAtmosphere(M, SCALE, R0, screens="periodic")
    with pytest.raises(ValueError, match="duration"):
        FrozenFlowAtmosphere(M, SCALE, R0, screens="fft", duration=0.0)
    with pytest.raises(ValueError, match="duration"):
        FrozenFlowAtmosphere(M, SCALE, R0, duration=1.0)


# ---- von_karman_phase -------------------------------------------------------------------

N_VK, D_VK = 64, 16


@pytest.fixture(scope="module")
def on():
    return fwfs_rt.disc_pupil(N_VK, D_VK) > 0


def test_von_karman_deterministic_for_a_seed():
    a = von_karman_phase(N_VK, D_VK, seed=3)
    b = von_karman_phase(N_VK, D_VK, seed=3)
    assert a.dtype == np.float64 and a.shape == (N_VK, N_VK) and a.flags.c_contiguous
    assert np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    c = von_karman_phase(N_VK, D_VK, seed=4)
    assert not np.allclose(a, c)


def test_von_karman_piston_free(on):
    for seed in (0, 1, 2):
        phi = von_karman_phase(N_VK, D_VK, seed=seed)
        rms = np.sqrt(np.mean(phi[on] ** 2))
        assert rms > 0
        assert abs(phi[on].mean()) <= 1e-12 * rms


@pytest.mark.parametrize("rms", [1e-3, 0.7, 2.5])
def test_von_karman_rms_scaled(on, rms):
    phi = von_karman_phase(N_VK, D_VK, rms=rms, seed=5)
    assert np.sqrt(np.mean(phi[on] ** 2)) == pytest.approx(rms, rel=1e-12)
    assert abs(phi[on].mean()) <= 1e-12 * rms
    # scaling does not change the shape of the screen
    raw = von_karman_phase(N_VK, D_VK, seed=5)
    np.testing.assert_allclose(phi, raw * (rms / np.sqrt(np.mean(raw[on] ** 2))), rtol=1e-12,
                               atol=1e-15)


def test_von_karman_rms_zero_is_flat():
    assert not np.any(von_karman_phase(N_VK, D_VK, rms=0.0))


def test_von_karman_strength_follows_r0(on):
    # the same seed: the screen scales as r0^(-5/6)
    a = von_karman_phase(N_VK, D_VK, r0=0.1, seed=6)
    b = von_karman_phase(N_VK, D_VK, r0=0.2, seed=6)
    ratio = np.sqrt(np.mean(a[on] ** 2) / np.mean(b[on] ** 2))
    assert ratio == pytest.approx(2 ** (5 / 6), rel=1e-6)


@pytest.mark.parametrize("kwargs, name", [
    ({"r0": 0.0}, "r0"), ({"r0": -0.1}, "r0"), ({"r0": float("nan")}, "r0"),
    ({"r0": "0.15"}, "r0"), ({"L0": 0.0}, "L0"), ({"telescope_diameter": -8.0},
                                                  "telescope_diameter"),
    ({"rms": -1.0}, "rms"), ({"rms": float("inf")}, "rms"), ({"seed": -1}, "seed"),
    ({"seed": 1.5}, "seed"),
])
def test_von_karman_bad_keywords(kwargs, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        von_karman_phase(N_VK, D_VK, **kwargs)


@pytest.mark.parametrize("N, D, name", [
    (1, 1, "N"), (0, 1, "N"), (64.0, 16, "N"), ("64", 16, "N"), (True, 1, "N"),
    (64, 0, "D"), (64, 65, "D"), (64, -4, "D"), (64, float("nan"), "D"),
])
def test_von_karman_bad_grid(N, D, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        von_karman_phase(N, D)


@pytest.mark.parametrize("module, name, new", [
    ("fwfs_rt.atmosphere", "von_karman_phase", "fwfs_rt.sim.atmosphere"),
    ("fwfs_rt.sim.oversampled", "OversampledNope", "fwfs_rt.reconstructors"),
])
def test_former_modules_still_work_and_warn(module, name, new):
    import importlib
    import sys

    sys.modules.pop(module, None)
    with pytest.warns(DeprecationWarning, match=new):
        old = importlib.import_module(module)
    assert getattr(old, name) is getattr(importlib.import_module(new), name)
