"""The truth sensor: binned fine-grid optics, not the reconstructor's operator, and its
detector noise."""

import numpy as np
import pytest

import fwfs_rt
from fwfs_rt.sim.truth import TruthSensor, bin_frame

N, D, OS = 32, 8, 8


def pyramid(n, d):
    return fwfs_rt.masks.pyramid(n, n // 4)


def test_binning_sums_blocks():
    f = np.arange(16.0).reshape(4, 4)
    np.testing.assert_array_equal(bin_frame(f, 2), [[10, 18], [42, 50]])


def test_truth_is_close_to_but_not_the_detector_model():
    truth = TruthSensor(pyramid, N, D, os=OS)
    model = fwfs_rt.Sensor(fwfs_rt.disc_pupil(N, D), pyramid(N, D), dtype="float64")
    t = truth.clean_frame(np.zeros((OS * N, OS * N)))
    m = model.intensity(np.zeros((N, N)))
    # flux in model units, to the discretisation of the two disc pupils (~2 %)
    assert t.sum() == pytest.approx(m.sum(), rel=0.05)
    # measured: the two flat frames differ by 23 % at 8 pixels across (18 % at 16): the
    # mismatch NOPE on the detector model lives with; a band of +-30 % around it
    diff = np.linalg.norm(t - m) / np.linalg.norm(m)
    assert 0.16 < diff < 0.30, diff
    # the light still falls in the model's pupil images (measured 62 % of it)
    im = model.images
    assert sum(t[sl].sum() for sl in im.slices()) > 0.55 * t.sum()


def test_detector_noise_statistics():
    truth = TruthSensor(pyramid, N, D, os=2, photons=1e3, read_noise=2.0, background=5.0, seed=1)
    phase = np.zeros((2 * N, 2 * N))
    clean = truth.clean_frame(phase)
    frames = np.stack([truth.frame(phase) for _ in range(400)])
    # the mean is unbiased (background subtracted): within 6 standard errors everywhere
    sigma = np.sqrt(clean * 1e3 + 5.0 + 4.0) / 1e3
    assert np.all(np.abs(frames.mean(axis=0) - clean) <= 6 * sigma / np.sqrt(400))
    # variance in model units: (n_ph I + background + read^2) / n_ph^2
    expected = (clean * 1e3 + 5.0 + 4.0) / 1e6
    ratio = frames.var(axis=0).mean() / expected.mean()
    assert 0.9 < ratio < 1.1, ratio


def test_bad_input():
    with pytest.raises(ValueError, match="os"):
        TruthSensor(pyramid, N, D, os=0)
    with pytest.raises(ValueError, match="masks"):
        TruthSensor(lambda n, d: np.ones((n, n)), N, D)
    with pytest.raises(ValueError, match="phase_fine"):
        TruthSensor(pyramid, N, D, os=2).clean_frame(np.zeros((N, N)))
