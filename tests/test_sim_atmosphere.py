"""The frozen-flow atmosphere: structure function against von Karman theory, frozen
flow, wavelength scaling, layer fractions, bad input."""

import numpy as np
import pytest

from fwfs_rt.sim.atmosphere import FrozenFlowAtmosphere, Layer, von_karman_structure_function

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
    # 12 independent screens; SPEC section 6 measured this generator within -7..+12 % of
    # theory, and 12 screens of 64 x 64 leave a few % of sampling noise: 20 % bounds it
    phases = [FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=layers, seed=s).phase() for s in range(12)]
    for r in (1, 2, 4, 8, 16):
        ratio = structure(phases, r) / von_karman_structure_function(r * SCALE, R0, L0)
        assert 0.8 < ratio < 1.2, (r, ratio)


@pytest.mark.parametrize("direction, axis", [(0.0, 1), (90.0, 0)])
def test_frozen_flow_translates_the_phase(direction, axis):
    # one pixel per step: whole-pixel motion, read without interpolation
    atm = FrozenFlowAtmosphere(M, SCALE, R0, L0, layers=[Layer(1.0, SCALE / 1e-3, direction)], seed=3)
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
