"""The catalogue against the formulas of docs/spec.md section 2, written here independently, and
the modulation expansion (docs/spec.md section 1)."""

import math

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt import masks

N, D = 64, 16
k = np.arange(N) - N // 2          # centred order: zero frequency at N//2
KY, KX = np.meshgrid(k, k, indexing="ij")


def assert_mask(ms, expected, tol=1e-12):
    assert ms.channels == 1
    np.testing.assert_allclose(np.asarray(ms), expected, rtol=0, atol=tol)


def test_pyramid_formula():
    a = 12.5
    assert_mask(masks.pyramid(N, a), np.exp(1j * 2 * np.pi * a / N * (abs(KX) + abs(KY))))


def test_roofs_cone_iquad_formulas():
    a = 10
    assert_mask(masks.x_roof(N, a), np.exp(1j * 2 * np.pi * a / N * abs(KX)))
    assert_mask(masks.y_roof(N, a), np.exp(1j * 2 * np.pi * a / N * abs(KY)))
    assert_mask(masks.cone(N, a), np.exp(1j * 2 * np.pi * a / N * np.hypot(KX, KY)))
    assert_mask(masks.iquad(N), np.exp(1j * np.pi / 2 * (KX * KY < 0)))
    m, w = masks.two_roofs(N, a)
    np.testing.assert_allclose(m[0], np.asarray(masks.x_roof(N, a)), atol=1e-15)
    np.testing.assert_allclose(m[1], np.asarray(masks.y_roof(N, a)), atol=1e-15)
    np.testing.assert_array_equal(w, [0.5, 0.5])


def test_three_sided_is_the_papers_piecewise_form():
    # paper table 1 with c = 2 pi R / (2 N): -2c xi, c(xi - sqrt3 eta), c(xi + sqrt3 eta)
    R = 14.0
    c = 2 * np.pi * R / N / 2
    planes = np.stack([-2 * c * KX, c * (KX - np.sqrt(3) * KY), c * (KX + np.sqrt(3) * KY)])
    assert_mask(masks.three_sided_pyramid(N, R), np.exp(1j * planes.max(axis=0)), tol=1e-11)


def test_four_sided_n_pyramid_is_the_pyramid():
    a = 12
    np.testing.assert_allclose(np.asarray(masks.n_sided_pyramid(N, 4, a * math.sqrt(2))),
                               np.asarray(masks.pyramid(N, a)), atol=1e-11)


def test_zernike_dot():
    ms = masks.zernike(N, D)
    psi = np.angle(np.asarray(ms))
    rho = np.hypot(KX, KY) * D / N  # [lambda/D]
    r = 1.06 / 2
    assert np.allclose(psi[rho <= r - 0.75 * D / N], np.pi / 2)   # inside, away from the rim
    assert np.allclose(psi[rho >= r + 0.75 * D / N], 0.0)         # outside
    # the dot's area in focal pixels is what the pixel fractions add up to
    area = np.sum(psi) / (np.pi / 2)
    assert area == pytest.approx(np.pi * (r * N / D) ** 2, rel=0.02)
    assert ms.lossless()


def test_bio_edge_channels():
    a = 16
    for width in (0.0, 1.0):
        ms = masks.bio_edge(N, D, a, width)
        assert ms.channels == 4 and np.allclose(ms.weights, 0.5)
        xi = KX * D / N
        T = np.where(xi < 0, 1.0, np.where(xi > 0, 0.0, 0.5)) if width == 0 else \
            np.clip((width - xi) / (2 * width), 0, 1)
        np.testing.assert_allclose(np.abs(ms.masks[0]) ** 2, T, atol=1e-12)
        np.testing.assert_allclose(np.abs(ms.masks[1]) ** 2, 1 - T, atol=1e-12)
        assert ms.lossless()


def test_deep_pyramid_adds_the_layer():
    rng = np.random.default_rng(0)
    d = 0.1 * rng.normal(size=(N, N)) + 0.3j * rng.normal(size=(N, N))
    a = 16
    expected = np.exp(1j * 2 * np.pi * a / N * (abs(KX) + abs(KY)) + d)
    assert_mask(masks.deep_pyramid(N, a, d), expected, tol=1e-12)


def test_modulation_expands_channels_at_shifted_frequencies():
    a, r = 16, 2.0
    ms = masks.pyramid(N, a, modulation=r, modulation_points=8, D=D)
    assert ms.channels == 8 and np.allclose(ms.weights, 1 / 8)
    r_px = r * N / D
    for j, m in enumerate(ms.masks):
        th = 2 * np.pi * j / 8
        sx, sy = r_px * np.cos(th), r_px * np.sin(th)
        expected = np.exp(1j * 2 * np.pi * a / N * (abs(KX + sx) + abs(KY + sy)))
        np.testing.assert_allclose(m, expected, atol=1e-11)
    # the default number of points spaces them at most one focal pixel apart
    assert masks.default_modulation_points(N, D, r) >= 2 * np.pi * r_px


def test_custom_arrays_round_trip_and_interpolate_under_modulation():
    rng = np.random.default_rng(1)
    m = np.exp(1j * rng.uniform(0, 2 * np.pi, size=(N, N)))
    ms = masks.custom([m])
    np.testing.assert_array_equal(ms.masks[0], m)
    # a linear ramp is reproduced exactly by bilinear interpolation at shifted points
    ramp = (KX + 2 * KY).astype(complex)
    mod = masks.custom([ramp], modulation=0.25, modulation_points=4, D=D)
    shift = 0.25 * N / D
    inner = (slice(4, -4), slice(4, -4))
    np.testing.assert_allclose(mod.masks[0][inner], (ramp + shift)[inner], atol=1e-12)


def test_maskset_unpacks_and_converts():
    ms = masks.pyramid(N, 16)
    m, w = ms
    assert len(m) == 1 and w.tolist() == [1.0]
    assert np.asarray(ms).shape == (N, N)
    with pytest.raises(ValueError, match="channels"):
        np.asarray(masks.two_roofs(N, 16))


def test_disc_pupil():
    p = fwfs_rt.disc_pupil(N, D)
    assert p.shape == (N, N) and set(np.unique(p)) == {0.0, 1.0}
    rows = np.flatnonzero(p.any(axis=1))
    assert rows[0] == N // 2 - D // 2 and rows[-1] == N // 2 + D // 2 - 1   # centred at (N-1)/2
    np.testing.assert_array_equal(p, p[::-1, :])
    np.testing.assert_array_equal(p, p.T)
    assert p.sum() == pytest.approx(np.pi * D ** 2 / 4, rel=0.05)
    q = fwfs_rt.disc_pupil(N, D, obstruction=0.3)
    assert q.sum() < p.sum() and q[N // 2, N // 2] == 0
