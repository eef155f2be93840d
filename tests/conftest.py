"""Shared fixtures: a small grid on which every catalogue sensor is valid.

N = 64, D = 16: separated pyramid images need D/2 <= a <= N/2 - D/2 (a = N//4 = 16),
the Zernike dot needs N >= 4 D.
"""

import numpy as np
import pytest

import fwfs_rt

N, D = 64, 16
CATALOGUE = fwfs_rt.masks.catalogue(N, D)
SENSOR_NAMES = sorted(CATALOGUE)


@pytest.fixture(scope="session")
def pupil():
    return fwfs_rt.disc_pupil(N, D)


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(12345)


def smooth_phase(pupil, rms, seed):
    """A smooth random phase [rad] of the given rms over the pupil (low-pass noise)."""
    n = pupil.shape[0]
    g = np.random.default_rng(seed).normal(size=(n, n))
    k = np.fft.fftfreq(n) * n
    filt = np.exp(-(k[:, None] ** 2 + k[None, :] ** 2) / (2 * 3.0 ** 2))
    phi = np.real(np.fft.ifft2(np.fft.fft2(g) * filt)) * pupil
    on = pupil > 0
    phi[on] -= phi[on].mean()
    return phi * (rms / np.sqrt(np.mean(phi[on] ** 2)))
