"""The truth sensor of the simulator (docs/spec.md section 6): the same optics on a finer pupil
grid, binned to the detector, with photon noise, read noise and background.

The truth is the core's own :class:`fwfs_rt.Sensor` on an ``os N`` grid with an ``os D``
pupil and the same focal sampling ``q = N / D`` (the catalogue factory is called with the
fine sizes: image offsets scale with ``os``), so the finer grid widens the focal field
of view instead of refining the apex sampling; its intensity is summed over ``os x os``
blocks and divided by ``os^2``, which puts it in the detector model's units (flux
``sum chi^2`` of the detector pupil, to the discretisation of the two pupils). It is one
implementation of the optics, not a second one, and never the reconstructor's operator.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .._checks import integer, real_array, real_number
from ..masks import MaskSet
from ..pupil import disc_pupil
from ..sensor import Sensor

__all__ = ["TruthSensor", "bin_frame"]


def bin_frame(fine, os: int) -> np.ndarray:
    """Sum ``os x os`` blocks of a fine frame (M, M) -> (M/os, M/os)."""
    f = np.asarray(fine)
    m = f.shape[0] // os
    return f.reshape(m, os, m, os).sum(axis=(1, 3))


class TruthSensor:
    """The sensor on an `os`-times finer grid, binned to the N x N detector.

    masks: a factory ``masks(N, D) -> MaskSet`` (e.g. ``lambda N, D: fwfs_rt.masks.pyramid(N,
    N // 4)``) called with the fine sizes. photons: per detector pupil pixel and frame for
    a model value of 1; read_noise [electrons rms per pixel, after binning]; background
    [photons per pixel and frame]. planner: the fine sensor's FFTW planning
    (:class:`fwfs_rt.Sensor`).
    """

    def __init__(self, masks: Callable[[int, float], MaskSet], N: int, D: float, os: int = 8,
                 photons: float | None = None, read_noise: float = 0.0, background: float = 0.0,
                 threads: int = 1, seed: int = 0, planner: str = "measure"):
        self.N, self.D = integer("N", N, minimum=2), real_number("D", D, minimum=0.0, strict_minimum=True)
        self.os = integer("os", os, minimum=1)
        self.fine_pupil = disc_pupil(self.os * self.N, self.os * self.D)
        ms = masks(self.os * self.N, self.os * self.D)
        if not isinstance(ms, MaskSet):
            raise ValueError("masks: expected a factory returning a fwfs_rt.MaskSet")
        self.sensor = Sensor(self.fine_pupil, ms, dtype="float64", threads=threads, planner=planner)
        self.set_noise(photons, read_noise, background, seed)

    def set_noise(self, photons: float | None = None, read_noise: float = 0.0,
                  background: float = 0.0, seed=0) -> None:
        """New noise parameters and a fresh noise generator (`seed`: an int or a numpy
        SeedSequence), keeping the optics (its FFTW plans) for the next run."""
        self.photons = None if photons is None else real_number("photons", photons, minimum=0.0,
                                                                 strict_minimum=True)
        self.read_noise = real_number("read_noise", read_noise, minimum=0.0)
        self.background = real_number("background", background, minimum=0.0)
        if not isinstance(seed, np.random.SeedSequence):
            seed = integer("seed", seed, minimum=0)
        self.rng = np.random.default_rng(seed)

    @property
    def fine_N(self) -> int:
        return self.os * self.N

    def clean_frame(self, phase_fine) -> np.ndarray:
        """Noise-free detector frame (N, N) in model units for a fine phase (os N, os N) [rad]."""
        ph = real_array("phase_fine", phase_fine, (self.fine_N, self.fine_N), np.float64)
        return bin_frame(self.sensor.intensity(ph), self.os) / self.os ** 2

    def frame(self, phase_fine, flux: float = 1.0) -> np.ndarray:
        """The detector frame in model units with photon noise, read noise and background
        (background subtracted, as a real-time pipeline would); `flux`: the fraction of
        the light that arrives (a cloud: the frame is `flux` times dimmer, its noise that
        of the fewer photons)."""
        clean = self.clean_frame(phase_fine) * real_number("flux", flux, minimum=0.0)
        if self.photons is None:
            return clean
        expected = np.maximum(clean, 0.0) * self.photons + self.background
        counts = self.rng.poisson(expected).astype(np.float64)
        if self.read_noise > 0:
            counts += self.rng.normal(0.0, self.read_noise, size=counts.shape)
        return (counts - self.background) / self.photons
