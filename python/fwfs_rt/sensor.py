"""The Fourier-type sensor model: intensity, derivative and adjoint (docs/spec.md sections 1, 3).

    u = chi exp(-i phi),  A_c = F^-1(M_c . F(u))
    I(phi)      = sum_c w_c |A_c|^2
    I'(phi) h   = sum_c w_c 2 Re(conj(A_c) . F^-1(M_c . F(-i h u)))
    I'(phi)^* r = sum_c w_c 2 Re(i conj(u) . F^-1(conj(M_c) . F(A_c . W r)))

F is numpy's ``fft2``, F^-1 its ``ifft2``; W the pixel weights (1 when none): the
adjoint is taken for ``<a, b>_W = sum W a b`` on the detector and the plain sum on the
phase grid. Phases [rad] at the sensing wavelength, arrays ``(N, N)`` row-major.

The computation runs in the C++ core (real FFTW plans made once per sensor, buffers
preallocated, the GIL released). Inputs of the sensor's dtype and C order are used
without a copy; other real dtypes are converted. ``out=`` arrays must match exactly
and are only written once every input has been checked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _core
from ._checks import integer, out_array, real_array
from ._extras import available, require
from .masks import MaskSet, custom

__all__ = ["Sensor", "SensorImages"]

_DTYPES = {"float32": np.float32, "float64": np.float64}
_PLANNERS = ("estimate", "measure", "patient", "exhaustive")


@dataclass(frozen=True)
class SensorImages:
    """Where the separated pupil images lie on the detector.

    offsets: (n, 2) image offsets (dy, dx) [pixels]; corners: (n, 2) top-left pixel
    (row, col) of each image's pupil box; shape: the pupil box (rows, cols) [pixels];
    pupil_corner: top-left of the pupil box on the phase grid.
    """

    offsets: np.ndarray
    corners: np.ndarray
    shape: tuple[int, int]
    pupil_corner: tuple[int, int]

    def slices(self) -> list[tuple[slice, slice]]:
        """Detector slices ``frame[s]`` that cut out each pupil image's box."""
        r, c = self.shape
        return [(slice(y, y + r), slice(x, x + c)) for y, x in self.corners]


class Sensor:
    """A Fourier-type wavefront sensor on an ``N x N`` detector-sampled grid.

    pupil: (N, N) real amplitude chi (any shape: disc, obstruction, spiders, measured).
    masks: a :class:`~fwfs_rt.masks.MaskSet` (from the catalogue), one complex (N, N)
        array, an (n_c, N, N) array or a sequence of (N, N) arrays, in centred order.
    weights: channel weights when `masks` are arrays (default ``1/n_c`` each).
    dtype: ``"float32"`` (real time) or ``"float64"`` (validation).
    threads: FFTW threads per transform (>= 1).
    pixel_weights: optional (N, N) weights >= 0 (0 masks a dead or saturated pixel).
    planner: FFTW planning effort, ``"estimate"``, ``"measure"`` (default),
        ``"patient"`` or ``"exhaustive"``. wisdom_file: FFTW wisdom read before and
        written after planning.
    backend: ``"cpp"`` (the real-time C++ core) or ``"taichi"`` (the Taichi prototype in
        ``taichi_kernels``, the ``taichi`` extra; planner, wisdom_file and prune do not
        apply).
    prune: transform pupil-supported fields with pruned FFTs (only the pupil's columns
        in the first pass; only its rows in the adjoint's last pass). Same results to
        rounding; off gives the plain full transforms.
    """

    def __init__(self, pupil, masks, weights=None, dtype="float32", threads: int = 1,
                 pixel_weights=None, planner: str = "measure", wisdom_file: str | None = None,
                 prune: bool = True, backend: str = "cpp"):
        if dtype not in _DTYPES and np.dtype(dtype).name not in _DTYPES:
            raise ValueError(f"dtype: expected 'float32' or 'float64', got {dtype!r}")
        self._dtype = np.dtype(_DTYPES.get(dtype, dtype))
        p = np.asarray(pupil)
        if p.ndim != 2 or p.shape[0] != p.shape[1] or p.shape[0] < 2:
            raise ValueError(f"pupil: expected a square (N, N) real array with N >= 2, got shape {p.shape}")
        N = p.shape[0]
        self._pupil = real_array("pupil", p, (N, N), self._dtype)
        if not np.any(self._pupil != 0):
            raise ValueError("pupil: has no non-zero pixel")
        if isinstance(masks, MaskSet):
            if weights is not None:
                raise ValueError("weights: a MaskSet carries its weights; pass weights only with arrays")
            mask_set = masks
        else:
            arr = np.asarray(masks) if isinstance(masks, np.ndarray) else masks
            if isinstance(arr, np.ndarray) and arr.ndim == 3:
                arr = list(arr)
            mask_set = custom(arr, weights)
        if mask_set.N != N:
            raise ValueError(f"masks: expected ({N}, {N}) arrays to match the pupil, got "
                             f"({mask_set.N}, {mask_set.N})")
        self._masks = mask_set
        threads = integer("threads", threads, minimum=1)
        if planner not in _PLANNERS:
            raise ValueError(f"planner: expected one of {_PLANNERS}, got {planner!r}")
        pw = None
        if pixel_weights is not None:
            pw = real_array("pixel_weights", pixel_weights, (N, N), self._dtype)
            if np.any(pw < 0):
                raise ValueError("pixel_weights: expected weights >= 0")
        self._pixel_weights = pw
        if backend == "cpp":
            cls = _core.SensorF32 if self._dtype == np.float32 else _core.SensorF64
            self._core = cls(self._pupil, mask_set.fft_order(), list(mask_set.weights), pw,
                             threads, planner, wisdom_file or "", bool(prune))
        elif backend == "taichi":
            if not available("taichi"):   # taichi itself is imported quietly by taichi_kernels
                require("taichi", "taichi", "Sensor(backend='taichi') (the Taichi prototype)")
            from taichi_kernels.sensor import TaichiSensorCore

            self._core = TaichiSensorCore(self._pupil, mask_set.fft_order(), mask_set.weights, pw,
                                          self._dtype, threads)
        else:
            raise ValueError(f"backend: expected 'cpp' or 'taichi', got {backend!r}")
        self._backend = backend
        self._N = N
        self._threads = threads
        self._planner = planner
        self._geometry = None

    # ---- properties -------------------------------------------------------------
    @property
    def N(self) -> int:
        """Grid size [pixels]."""
        return self._N

    @property
    def dtype(self) -> np.dtype:
        return self._dtype

    @property
    def channels(self) -> int:
        return self._masks.channels

    @property
    def backend(self) -> str:
        """``"cpp"`` or ``"taichi"``."""
        return self._backend

    @property
    def threads(self) -> int:
        return self._threads

    @property
    def planner(self) -> str:
        """FFTW planning effort of the sensor's plans."""
        return self._planner

    @property
    def fft_plan(self) -> str:
        """FFTW's description of the sensor's forward and backward plans."""
        return self._core.fft_description

    @property
    def fft_may_allocate(self) -> bool:
        """True when an FFTW plan uses a solver that may take heap memory at execution
        (sizes with prime factors > 7, some measured plans): pick another N for real time."""
        return self._core.fft_may_allocate

    @property
    def mask_set(self) -> MaskSet:
        return self._masks

    @property
    def pupil(self) -> np.ndarray:
        return self._pupil.copy()

    @property
    def pixel_weights(self) -> np.ndarray | None:
        return None if self._pixel_weights is None else self._pixel_weights.copy()

    # ---- operators --------------------------------------------------------------
    def _shape(self):
        return (self._N, self._N)

    def _in(self, name, x):
        return real_array(name, x, self._shape(), self._dtype)

    def _out(self, out, **inputs):
        if out is None:
            return np.empty(self._shape(), dtype=self._dtype)
        return out_array("out", out, self._shape(), self._dtype, inputs)

    def intensity(self, phi, out=None) -> np.ndarray:
        """Detector frame ``I(phi)`` for the phase `phi` [rad], (N, N)."""
        out = self._out(out, phi=phi)
        phi = self._in("phi", phi)
        self._core.intensity(phi, out)
        return out

    def derivative(self, phi, h, out=None) -> np.ndarray:
        """Frechet derivative ``I'(phi) h`` (a frame) for a phase perturbation `h` [rad]."""
        out = self._out(out, phi=phi, h=h)
        phi = self._in("phi", phi)
        h = self._in("h", h)
        self._core.derivative(phi, h, out)
        return out

    def adjoint(self, phi, r, out=None) -> np.ndarray:
        """Adjoint ``I'(phi)^* r`` (a phase-grid array, zero off the pupil) of a frame `r`."""
        out = self._out(out, phi=phi, r=r)
        phi = self._in("phi", phi)
        r = self._in("r", r)
        self._core.adjoint(phi, r, out)
        return out

    def jacobian(self, phi=None) -> tuple[np.ndarray, np.ndarray]:
        """The Jacobian ``I'(phi)`` on the pupil pixels, column by column.

        Returns ``(J, index)``: J is (N*N, n_p) float64, column j the frame response to
        a unit phase [rad] at pupil pixel ``index[j]`` (row-major flat index); phi
        defaults to flat. Costs n_p derivative calls (exact, no finite differences).
        """
        shape = self._shape()
        phi = np.zeros(shape, self._dtype) if phi is None else self._in("phi", phi)
        index = np.flatnonzero(self._pupil.ravel() != 0)
        J = np.empty((self._N * self._N, index.size))
        h = np.zeros(shape, self._dtype)
        out = np.empty(shape, self._dtype)
        flat_h = h.reshape(-1)
        for j, i in enumerate(index):
            flat_h[i] = 1.0
            self._core.derivative(phi, h, out)
            flat_h[i] = 0.0
            J[:, j] = out.reshape(-1)
        return J, index

    # ---- image geometry and slopes ----------------------------------------------
    def geometry_core(self, dtype=None):
        """The C++ image geometry (``_core.GeometryF32/F64``) of this sensor's pupil images
        in `dtype` (default: the sensor's); ValueError when the images are not separated."""
        dtype = self._dtype if dtype is None else np.dtype(dtype)
        ms = self._masks
        if ms.images is None:
            raise ValueError(f"{ms.name}: its pupil images are not separated; pupils-only "
                             f"signals need a sensor with separated images")
        cls = _core.GeometryF32 if dtype == np.float32 else _core.GeometryF64
        sx = [] if ms.slope_x is None else list(ms.slope_x)
        sy = [] if ms.slope_y is None else list(ms.slope_y)
        return cls(self._pupil.astype(dtype), [tuple(o) for o in ms.images], sx, sy)

    def _geom(self):
        if self._geometry is None:
            self._geometry = self.geometry_core()
        return self._geometry

    @property
    def images(self) -> SensorImages:
        """Where each pupil image lies; ValueError when they overlap or wrap."""
        g = self._geom()
        return SensorImages(offsets=self._masks.images.copy(), corners=np.array(g.corners),
                            shape=(g.rows, g.cols), pupil_corner=tuple(g.pupil_corner))

    def slopes(self, frame, out=None) -> tuple[np.ndarray, np.ndarray]:
        """Pupils-only slope maps ``(sx, sy)`` of a frame (docs/spec.md section 5).

        ``sx = sum_i slope_x[i] I_i / m`` over the pupil images ``I_i`` (for the pyramid:
        right images minus left images), ``m`` the frame's mean pupil intensity (mean over
        pupil pixels of the sum of the images). Maps have the pupil box shape, 0 outside
        the pupil. `out` is an optional pair of arrays of that shape and dtype.
        """
        g = self._geom()
        if not g.has_slopes:
            raise ValueError(f"{self._masks.name}: has no two-axis slope signal")
        given = frame
        frame = self._in("frame", frame)
        shape = (g.rows, g.cols)
        if out is not None:
            if not isinstance(out, (tuple, list)) or len(out) != 2:
                raise ValueError("out: expected a pair (sx, sy) of arrays")
            out = (out_array("out[0]", out[0], shape, self._dtype, {"frame": given}),
                   out_array("out[1]", out[1], shape, self._dtype, {"frame": given, "out[0]": out[0]}))
        # computed in fresh arrays, so that a caller's `out` is untouched on failure
        sx, sy = np.empty(shape, self._dtype), np.empty(shape, self._dtype)
        if not g.slopes(frame, sx, sy):
            raise ValueError("frame: has no positive flux in the pupil images")
        if out is None:
            return sx, sy
        out[0][...] = sx
        out[1][...] = sy
        return out

    def __repr__(self) -> str:
        return (f"Sensor({self._masks.name}, N={self._N}, channels={self.channels}, "
                f"dtype={self._dtype.name}, threads={self._threads})")
