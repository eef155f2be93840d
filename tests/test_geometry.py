"""Pupil-image geometry and pupils-only slope maps (docs/spec.md section 5)."""

import numpy as np
import pytest

import fwfs_rt

from conftest import CATALOGUE, D, N

SEPARATED = ["pyramid", "two_roofs", "bio_edge_sharp", "bio_edge_grey", "x_roof", "y_roof",
             "modulated_pyramid", "deep_pyramid"]
WITH_SLOPES = ["pyramid", "two_roofs", "bio_edge_sharp", "bio_edge_grey", "modulated_pyramid",
               "deep_pyramid"]


def _sensor(name, pupil):
    return fwfs_rt.Sensor(pupil, CATALOGUE[name], dtype="float64", planner="estimate")


@pytest.mark.parametrize("name", SEPARATED)
def test_flat_frame_light_falls_in_the_pupil_images(name, pupil):
    # An unmodulated pyramid at 4 focal pixels per lambda/D diffracts ~55 % of the flat
    # frame's light outside its images (measured); still, every image's pupil is > 3x
    # brighter than the rest of the detector on average (4x for the pyramid, more for
    # the others), while a misplaced image would hold only that diffracted light.
    s = _sensor(name, pupil)
    frame = s.intensity(np.zeros_like(pupil))
    im = s.images
    r0, c0 = im.pupil_corner
    inside = pupil[r0:r0 + im.shape[0], c0:c0 + im.shape[1]] > 0
    assert len(im.slices()) == len(CATALOGUE[name].images)
    elsewhere = np.ones_like(frame, dtype=bool)
    for sl in im.slices():
        elsewhere[sl] = False
    for i, sl in enumerate(im.slices()):
        assert frame[sl][inside].mean() > 3 * frame[elsewhere].mean(), f"{name}: image {i}"


def test_pyramid_images_sit_at_plus_minus_offset(pupil):
    s = _sensor("pyramid", pupil)
    a = N // 4
    im = s.images
    r0, c0 = im.pupil_corner
    assert sorted(map(tuple, im.corners)) == sorted(
        (r0 + dy, c0 + dx) for dy in (-a, a) for dx in (-a, a))
    # a phase poke at one pupil pixel answers most strongly at that pixel of each image
    # (within one pixel: the pyramid's response to a poke is a Hilbert-like kernel whose
    # peak may sit on a neighbour)
    y, x = N // 2 - 3, N // 2 + 2
    h = np.zeros_like(pupil)
    h[y, x] = 1.0
    resp = np.abs(s.derivative(np.zeros_like(pupil), h))
    for sl in im.slices():
        box = resp[sl]
        iy, ix = np.unravel_index(np.argmax(box), box.shape)
        assert abs(iy + r0 - y) <= 1 and abs(ix + c0 - x) <= 1


@pytest.mark.parametrize("name", WITH_SLOPES)
def test_slopes_follow_the_tilt_with_one_sign_convention(name, pupil):
    s = _sensor(name, pupil)
    yy, xx = np.mgrid[:N, :N] - (N - 1) / 2
    for t in (0.05, -0.05):   # [rad/pixel], well inside the linear range
        sx, sy = s.slopes(s.intensity(t * xx * pupil))
        on = sx != 0
        assert np.sign(sx[on].mean()) == np.sign(t), name
        assert abs(sy[on].mean()) < 0.01 * abs(sx[on].mean()), name
        sx, sy = s.slopes(s.intensity(t * yy * pupil))
        assert np.sign(sy[on].mean()) == np.sign(t), name
        assert abs(sx[on].mean()) < 0.01 * abs(sy[on].mean()), name


def test_slopes_are_normalised_by_the_mean_pupil_intensity(pupil):
    s = _sensor("pyramid", pupil)
    frame = s.intensity(0.3 * np.sin(np.arange(N) / 3.0)[None, :] * pupil)
    sx, sy = s.slopes(frame)
    sx2, sy2 = s.slopes(7.0 * frame)
    np.testing.assert_allclose(sx, sx2, rtol=1e-12)
    im = s.images
    imgs = [frame[sl] for sl in im.slices()]
    r0, c0 = im.pupil_corner
    inside = pupil[r0:r0 + im.shape[0], c0:c0 + im.shape[1]] > 0
    total = sum(imgs)
    m = total[inside].mean()
    coef = CATALOGUE["pyramid"].slope_x
    expected = sum(c * i for c, i in zip(coef, imgs)) / m * inside
    np.testing.assert_allclose(sx, expected, atol=1e-12)
    assert np.all(sx[~inside] == 0)
    out = (np.empty(im.shape), np.empty(im.shape))
    res = s.slopes(frame, out=out)
    assert res[0] is out[0] and np.array_equal(out[0], sx)


def test_no_images_for_overlapping_sensors(pupil):
    for name in ("flattened_pyramid", "cone", "iquad", "zernike"):
        with pytest.raises(ValueError, match="not separated"):
            _sensor(name, pupil).images
    with pytest.raises(ValueError, match="slope"):
        _sensor("x_roof", pupil).slopes(np.ones_like(pupil))


def test_overlapping_or_wrapping_images_are_refused(pupil):
    small = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, D / 2 - 2), dtype="float64")
    with pytest.raises(ValueError, match="overlap"):
        small.images
    big = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N / 2 - D / 2 + 1), dtype="float64")
    with pytest.raises(ValueError, match="wrap"):
        big.slopes(np.ones_like(pupil))
    odd = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, 12.5), dtype="float64")
    with pytest.raises(ValueError, match="whole number"):
        odd.images


def test_dark_frame_is_refused_and_out_untouched(pupil):
    s = _sensor("pyramid", pupil)
    shape = s.images.shape
    out = (np.full(shape, 7.0), np.full(shape, 7.0))
    with pytest.raises(ValueError, match="frame"):
        s.slopes(np.zeros_like(pupil), out=out)
    assert np.all(out[0] == 7.0) and np.all(out[1] == 7.0)
