"""The catalogue of Fourier-type focal-plane masks (docs/spec.md section 2).

Every factory returns a :class:`MaskSet`: the complex mask array(s) on the `N x N`
focal grid in **centred order** (zero frequency at index ``N//2``), the channel
weights, and, for sensors with separated pupil images, where each image lies and how
the slope maps combine them. A single-channel set converts to its one array with
``numpy.asarray(mask_set)``; ``masks, weights = mask_set`` unpacks any set.

Units: offsets and radii in detector pixels (a facet tilt of ``a`` pixels moves a pupil
image by ``a`` pixels); frequencies in focal pixels, one focal pixel being ``D/N``
lambda/D; modulation radius and the Zernike dot and Bi-O grey width in lambda/D.

Modulation (any mask): ``modulation=r`` [lambda/D] with ``modulation_points=n_m``
evaluates every channel at the shifted, non-integer frequencies ``k + k_m`` of ``n_m``
points on a circle of radius ``r N/D`` focal pixels, giving ``n_m`` channels per channel
with weight ``w_c / n_m``. Masks given as arrays (deep layer, custom) are read between
grid points by bilinear interpolation. The formulas live in the C++ core
(``cpp/include/fwfs/masks.hpp``); this module converts and documents.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import _core
from ._checks import integer, real_number

__all__ = [
    "MaskSet", "pyramid", "flattened_pyramid", "n_sided_pyramid", "three_sided_pyramid",
    "x_roof", "y_roof", "two_roofs", "cone", "zernike", "iquad", "bio_edge",
    "bio_edge_sharp", "bio_edge_grey", "deep_pyramid", "custom", "catalogue",
    "default_modulation_points",
]


@dataclass(frozen=True, eq=False)
class MaskSet:
    """Channels of a Fourier-type sensor: ``I = sum_c w_c |F^-1(M_c . F(u))|^2``.

    masks: complex (N, N) arrays in centred order, one per channel.
    weights: channel weights w_c [dimensionless].
    images: (n_images, 2) pupil-image offsets (dy, dx) [pixels] from the pupil's own
        position, or None when the images overlap (flattened pyramid, cone, ...).
    slope_x, slope_y: per-image coefficients of the slope maps
        ``sx = sum_i slope_x[i] I_i / mean pupil intensity``, or None.
    """

    masks: tuple
    weights: np.ndarray
    name: str = "custom"
    images: np.ndarray | None = None
    slope_x: np.ndarray | None = None
    slope_y: np.ndarray | None = None
    parameters: dict = field(default_factory=dict)

    def __post_init__(self):
        masks = tuple(np.ascontiguousarray(m, dtype=np.complex128) for m in self.masks)
        if not masks:
            raise ValueError("masks: expected at least one (N, N) complex array")
        shape = masks[0].shape
        if len(shape) != 2 or shape[0] != shape[1] or shape[0] < 2:
            raise ValueError(f"masks: expected square (N, N) arrays with N >= 2, got shape {shape}")
        for i, m in enumerate(masks):
            if m.shape != shape:
                raise ValueError(f"masks: channel {i} has shape {m.shape}, channel 0 has {shape}")
            if not np.isfinite(m).all():
                raise ValueError(f"masks: channel {i} is not finite")
        w = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(masks),) or not np.isfinite(w).all():
            raise ValueError(f"weights: expected {len(masks)} finite numbers, one per mask")
        object.__setattr__(self, "masks", masks)
        object.__setattr__(self, "weights", w)
        if self.images is not None:
            img = np.asarray(self.images, dtype=np.float64).reshape(-1, 2)
            object.__setattr__(self, "images", img)
            for nm in ("slope_x", "slope_y"):
                v = getattr(self, nm)
                if v is not None:
                    v = np.asarray(v, dtype=np.float64).reshape(-1)
                    if v.shape != (len(img),):
                        raise ValueError(f"{nm}: expected one coefficient per image ({len(img)})")
                    object.__setattr__(self, nm, v)
        elif self.slope_x is not None or self.slope_y is not None:
            raise ValueError("slope_x, slope_y: need images")

    @property
    def N(self) -> int:
        """Grid size."""
        return self.masks[0].shape[0]

    @property
    def channels(self) -> int:
        """Number of channels (modulation points included)."""
        return len(self.masks)

    @property
    def has_slopes(self) -> bool:
        return self.slope_x is not None and self.slope_y is not None

    def lossless(self, tol: float = 1e-12) -> bool:
        """True when ``sum_c w_c |M_c|^2 == 1`` everywhere: the sensor conserves flux."""
        t = sum(w * np.abs(m) ** 2 for m, w in zip(self.masks, self.weights))
        return bool(np.all(np.abs(t - 1.0) <= tol))

    def fft_order(self) -> list[np.ndarray]:
        """The masks in FFT order (zero frequency at index 0), as the core uses them."""
        return [np.ascontiguousarray(np.fft.ifftshift(m)) for m in self.masks]

    def __iter__(self):
        yield list(self.masks)
        yield self.weights

    def __array__(self, dtype=None, copy=None):
        if len(self.masks) != 1:
            raise ValueError(f"{self.name}: has {len(self.masks)} channels; use .masks and .weights")
        return np.array(self.masks[0], dtype=dtype, copy=True)


def default_modulation_points(N: int, D: float, modulation: float) -> int:
    """Points for a circular modulation of radius `modulation` [lambda/D]: at most one
    focal pixel between neighbours along the circle, a multiple of 4, at least 4."""
    r_px = modulation * N / D
    return max(4, 4 * math.ceil(2 * math.pi * r_px / 4))


def _finish(spec, N: int, modulation: float, modulation_points, D, parameters: dict) -> MaskSet:
    modulation = real_number("modulation", modulation, minimum=0.0)
    radius_px, points = 0.0, 0
    if modulation > 0:
        if D is None:
            raise ValueError("D: the pupil diameter [pixels] is needed to convert a modulation "
                             "radius in lambda/D to focal pixels")
        D = real_number("D", D, minimum=0.0, strict_minimum=True)
        if modulation_points is None:
            modulation_points = default_modulation_points(N, D, modulation)
        points = integer("modulation_points", modulation_points, minimum=1)
        radius_px = modulation * N / D
        parameters = dict(parameters, modulation=modulation, modulation_points=points, D=D)
    arrays, weights = _core.sample(spec, N, radius_px, points)
    images = spec.images
    return MaskSet(
        masks=tuple(np.fft.fftshift(a) for a in arrays),
        weights=np.asarray(weights),
        name=spec.name if modulation == 0 else f"modulated_{spec.name}",
        images=np.asarray(images) if images else None,
        slope_x=np.asarray(spec.slope_x) if spec.slope_x else None,
        slope_y=np.asarray(spec.slope_y) if spec.slope_y else None,
        parameters=parameters,
    )


def _n(N) -> int:
    return integer("N", N, minimum=2)


def _pos(name, v) -> float:
    return real_number(name, v, minimum=0.0, strict_minimum=True)


def pyramid(N: int, offset: float, *, modulation: float = 0.0, modulation_points: int | None = None,
            D: float | None = None) -> MaskSet:
    """4-sided pyramid, ``psi = 2 pi a/N (|kx| + |ky|)`` [rad]; the four pupil images lie at
    ``(+-offset, +-offset)`` [pixels]. Separated images need ``2 offset >= D`` and
    ``offset + D/2 <= N/2``."""
    N = _n(N)
    a = _pos("offset", offset)
    return _finish(_core.pyramid(N, a), N, modulation, modulation_points, D, {"offset": a})


def flattened_pyramid(N: int, offset: float, *, modulation: float = 0.0,
                      modulation_points: int | None = None, D: float | None = None) -> MaskSet:
    """Flattened pyramid: the pyramid formula with ``offset < D/2``; the images overlap."""
    N = _n(N)
    a = _pos("offset", offset)
    return _finish(_core.flattened_pyramid(N, a), N, modulation, modulation_points, D, {"offset": a})


def n_sided_pyramid(N: int, sides: int, radius: float, theta0: float | None = None, *,
                    modulation: float = 0.0, modulation_points: int | None = None,
                    D: float | None = None) -> MaskSet:
    """n-sided pyramid, ``psi = 2 pi R/N max_j t(theta0 + 2 pi j/n) . k``; images at radius
    `radius` [pixels] in the directions ``theta0 + 2 pi j/n + pi``. ``theta0`` [rad]
    defaults to ``pi/sides`` (45 deg for 4 sides: the classical pyramid with R = a sqrt 2)."""
    N = _n(N)
    sides = integer("sides", sides, minimum=2)
    R = _pos("radius", radius)
    t0 = math.pi / sides if theta0 is None else real_number("theta0", theta0)
    return _finish(_core.n_sided_pyramid(N, sides, R, t0), N, modulation, modulation_points, D,
                   {"sides": sides, "radius": R, "theta0": t0})


def three_sided_pyramid(N: int, radius: float, theta0: float = math.pi / 3, *,
                        modulation: float = 0.0, modulation_points: int | None = None,
                        D: float | None = None) -> MaskSet:
    """3-sided pyramid (paper table 1): the max of three planes; ``theta0 = 60 deg`` puts
    one facet along -x as in the paper's piecewise form."""
    N = _n(N)
    R = _pos("radius", radius)
    t0 = real_number("theta0", theta0)
    return _finish(_core.three_sided_pyramid(N, R, t0), N, modulation, modulation_points, D,
                   {"radius": R, "theta0": t0})


def x_roof(N: int, offset: float, *, modulation: float = 0.0, modulation_points: int | None = None,
           D: float | None = None) -> MaskSet:
    """x-roof, ``psi = 2 pi a/N |kx|``; images at ``(0, +-offset)``. Its unseen mode is a tilt."""
    N = _n(N)
    a = _pos("offset", offset)
    return _finish(_core.x_roof(N, a), N, modulation, modulation_points, D, {"offset": a})


def y_roof(N: int, offset: float, *, modulation: float = 0.0, modulation_points: int | None = None,
           D: float | None = None) -> MaskSet:
    """y-roof, ``psi = 2 pi a/N |ky|``; images at ``(+-offset, 0)``."""
    N = _n(N)
    a = _pos("offset", offset)
    return _finish(_core.y_roof(N, a), N, modulation, modulation_points, D, {"offset": a})


def two_roofs(N: int, offset: float, *, modulation: float = 0.0, modulation_points: int | None = None,
              D: float | None = None) -> MaskSet:
    """Two orthogonal roofs (x and y) behind a beam splitter: two channels, weight 1/2."""
    N = _n(N)
    a = _pos("offset", offset)
    return _finish(_core.two_roofs(N, a), N, modulation, modulation_points, D, {"offset": a})


def cone(N: int, radius: float, *, modulation: float = 0.0, modulation_points: int | None = None,
         D: float | None = None) -> MaskSet:
    """Cone, ``psi = 2 pi R/N |k|``: ring-shaped pupil images of radius `radius` [pixels]."""
    N = _n(N)
    R = _pos("radius", radius)
    return _finish(_core.cone(N, R), N, modulation, modulation_points, D, {"radius": R})


def zernike(N: int, D: float, delta: float = math.pi / 2, diameter: float = 1.06, *,
            modulation: float = 0.0, modulation_points: int | None = None) -> MaskSet:
    """Zernike sensor, ``psi = delta`` [rad] on a dot of `diameter` [lambda/D].

    The dot is a few focal pixels across, so a pixel cut by its rim gets the phase
    ``delta * f`` with ``f`` the fraction of its area inside the dot (16 x 16
    sub-samples): the mask stays a pure phase mask and moves smoothly under modulation.
    Resolving the dot needs ``N >= 4 D`` (at least 4 focal pixels per lambda/D); smaller
    grids are refused.
    """
    N = _n(N)
    D = _pos("D", D)
    if N < 4 * D:
        raise ValueError(f"N: the Zernike dot needs N >= 4*D (>= 4 focal pixels per lambda/D); "
                         f"got N={N}, D={D:g}")
    delta = real_number("delta", delta)
    diameter = _pos("diameter", diameter)
    return _finish(_core.zernike(N, D, delta, diameter), N, modulation, modulation_points, D,
                   {"D": D, "delta": delta, "diameter": diameter})


def iquad(N: int, *, modulation: float = 0.0, modulation_points: int | None = None,
          D: float | None = None) -> MaskSet:
    """iQuad, ``psi = pi/2`` where ``kx ky < 0``, else 0: one overlapping image (full frame)."""
    N = _n(N)
    return _finish(_core.iquad(N), N, modulation, modulation_points, D, {})


def bio_edge(N: int, D: float, offset: float, width: float = 0.0, *, modulation: float = 0.0,
             modulation_points: int | None = None) -> MaskSet:
    """Bi-orthogonal Foucault knife edge (sharp for ``width = 0``, grey otherwise).

    Intensity transmission ``T(xi)`` = 1 for ``xi < -w``, 0 for ``xi > w``, linear between
    (``T(0) = 1/2``), ``xi`` and ``w = width`` in lambda/D. Four amplitude channels
    ``sqrt(T(kx))``, ``sqrt(1-T(kx))``, ``sqrt(T(ky))``, ``sqrt(1-T(ky))``, weight 1/2 each,
    imaged at ``(-a, +a)``, ``(-a, -a)``, ``(+a, +a)``, ``(+a, -a)`` [pixels].
    """
    N = _n(N)
    D = _pos("D", D)
    a = _pos("offset", offset)
    width = real_number("width", width, minimum=0.0)
    return _finish(_core.bio_edge(N, D, a, width), N, modulation, modulation_points, D,
                   {"D": D, "offset": a, "width": width})


def bio_edge_sharp(N: int, D: float, offset: float, **kw) -> MaskSet:
    """Sharp Bi-O edge (``width = 0``)."""
    return bio_edge(N, D, offset, 0.0, **kw)


def bio_edge_grey(N: int, D: float, offset: float, width: float = 1.0, **kw) -> MaskSet:
    """Grey Bi-O edge, linear ramp of half-width `width` [lambda/D]."""
    if real_number("width", width) <= 0:
        raise ValueError(f"width: a grey edge needs width > 0 [lambda/D], got {width}")
    return bio_edge(N, D, offset, width, **kw)


def deep_pyramid(N: int, offset: float, d, *, modulation: float = 0.0,
                 modulation_points: int | None = None, D: float | None = None) -> MaskSet:
    """Deep (learned) pyramid, ``M = exp(i psi_pyr + d)``, `d` an (N, N) array in centred
    order: its real part is a log-amplitude, its imaginary part an added phase [rad]."""
    N = _n(N)
    a = _pos("offset", offset)
    d = np.asarray(d)
    if d.shape != (N, N) or d.dtype.kind not in "fiuc":
        raise ValueError(f"d: expected a numeric array of shape ({N}, {N}), got {d.shape} {d.dtype}")
    d = np.ascontiguousarray(d, dtype=np.complex128)
    if not np.isfinite(d).all():
        raise ValueError("d: must be finite")
    return _finish(_core.deep_pyramid(N, a, d), N, modulation, modulation_points, D,
                   {"offset": a, "d": d})


def custom(masks, weights=None, *, images=None, slope_x=None, slope_y=None,
           modulation: float = 0.0, modulation_points: int | None = None,
           D: float | None = None) -> MaskSet:
    """Custom masks: (N, N) complex arrays in centred order (a measured element, an SLM
    pattern) with `weights` (default ``1/n_c`` each), optional image geometry."""
    arrays = [masks] if isinstance(masks, np.ndarray) and masks.ndim == 2 else list(masks)
    if not arrays:
        raise ValueError("masks: expected at least one (N, N) complex array")
    arrays = [np.asarray(m) for m in arrays]
    for i, m in enumerate(arrays):
        if m.ndim != 2 or m.shape[0] != m.shape[1] or m.dtype.kind not in "fiuc":
            raise ValueError(f"masks: channel {i}: expected a square numeric (N, N) array, "
                             f"got shape {m.shape} dtype {m.dtype}")
    N = arrays[0].shape[0]
    if weights is None:
        weights = np.full(len(arrays), 1.0 / len(arrays))
    weights = np.asarray(weights, dtype=np.float64).reshape(-1)
    if weights.shape != (len(arrays),):
        raise ValueError(f"weights: expected {len(arrays)} numbers, one per mask, got {weights.shape}")
    arrays = [np.ascontiguousarray(m, dtype=np.complex128) for m in arrays]
    for i, m in enumerate(arrays):
        if m.shape != (N, N):
            raise ValueError(f"masks: channel {i} has shape {m.shape}, expected ({N}, {N})")
        if not np.isfinite(m).all():
            raise ValueError(f"masks: channel {i} must be finite")
    ms = _finish(_core.custom(N, arrays, list(weights)), N, modulation, modulation_points, D, {})
    if images is None:
        return ms
    return MaskSet(ms.masks, ms.weights, name=ms.name, images=images, slope_x=slope_x,
                   slope_y=slope_y, parameters=ms.parameters)


def _example_deep_layer(N: int, D: float) -> np.ndarray:
    """An example 'learned' layer for the catalogue: a 0.5 rad phase bump of 2 lambda/D
    (1/e half-width) on the pyramid apex. A trained layer replaces it."""
    k = (np.arange(N) - N // 2) * (D / N)
    rho2 = k[:, None] ** 2 + k[None, :] ** 2
    return 0.5j * np.exp(-rho2 / (2 * 2.0 ** 2))


def catalogue(N: int, D: float, *, modulation: float = 3.0) -> dict[str, MaskSet]:
    """Every catalogue sensor with default parameters for an `N x N` grid and a pupil of
    `D` pixels: offsets and radii ``N//4`` pixels (separated images need ``N >= 2 D``),
    flattened pyramid ``D/4``, grey Bi-O width 1 lambda/D, and a pyramid modulated at
    `modulation` lambda/D. The Zernike sensor is included only when ``N >= 4 D``."""
    N = _n(N)
    D = _pos("D", D)
    a = N // 4
    out = {
        "pyramid": pyramid(N, a),
        "flattened_pyramid": flattened_pyramid(N, max(D / 4, 1.0)),
        "three_sided_pyramid": three_sided_pyramid(N, a),
        "five_sided_pyramid": n_sided_pyramid(N, 5, a),
        "x_roof": x_roof(N, a),
        "y_roof": y_roof(N, a),
        "two_roofs": two_roofs(N, a),
        "cone": cone(N, a),
        "iquad": iquad(N),
        "bio_edge_sharp": bio_edge_sharp(N, D, a),
        "bio_edge_grey": bio_edge_grey(N, D, a, 1.0),
        "deep_pyramid": deep_pyramid(N, a, _example_deep_layer(N, D)),
        "modulated_pyramid": pyramid(N, a, modulation=modulation, D=D),
    }
    if N >= 4 * D:
        out["zernike"] = zernike(N, D)
    return out
