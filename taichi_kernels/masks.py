"""The mask catalogue (docs/spec.md section 2) evaluated in Taichi kernels from its formulas
(no `from __future__ import annotations` here: Taichi reads the annotations).

``sample(mask_set)`` re-evaluates a catalogue :class:`fwfs_rt.MaskSet` from its name and
parameters (modulation included: every channel at the shifted frequencies k + k_m) and
returns the masks in FFT order with their weights, for comparison with the C++ catalogue
or as the prototype's own masks. Frequencies k are numpy's fftfreq(N) * N [focal pixels].
"""


import math

import numpy as np

from . import import_taichi, init

ti = import_taichi()
nd = ti.types.ndarray()


@ti.func
def freq(i: ti.i32, n: ti.i32) -> ti.f64:
    k = ti.cast(i, ti.f64)
    if i >= (n + 1) // 2:
        k -= n
    return k


@ti.kernel
def facets(n: ti.i32, g: nd, sx: ti.f64, sy: ti.f64, outr: nd, outi: nd):
    """psi = 2 pi/N max_j g_j . k (pyramids, roofs): g (m, 2) facet vectors (gx, gy) [pixels]."""
    for iy, ix in outr:
        kx, ky = freq(ix, n) + sx, freq(iy, n) + sy
        best = -1e300
        for j in range(g.shape[0]):
            best = ti.max(best, g[j, 0] * kx + g[j, 1] * ky)
        psi = 2 * math.pi / n * best
        outr[iy, ix], outi[iy, ix] = ti.cos(psi), ti.sin(psi)


@ti.kernel
def cone(n: ti.i32, radius: ti.f64, sx: ti.f64, sy: ti.f64, outr: nd, outi: nd):
    for iy, ix in outr:
        kx, ky = freq(ix, n) + sx, freq(iy, n) + sy
        psi = 2 * math.pi * radius / n * ti.sqrt(kx * kx + ky * ky)
        outr[iy, ix], outi[iy, ix] = ti.cos(psi), ti.sin(psi)


@ti.kernel
def zernike(n: ti.i32, r: ti.f64, delta: ti.f64, sx: ti.f64, sy: ti.f64, outr: nd, outi: nd):
    """psi = delta times the fraction of the focal pixel inside the dot (16 x 16 samples)."""
    for iy, ix in outr:
        kx, ky = freq(ix, n) + sx, freq(iy, n) + sy
        c = ti.sqrt(kx * kx + ky * ky)
        f = 0.0
        if c <= r - 0.7072:
            f = 1.0
        elif c < r + 0.7072:
            inside = 0
            for a in range(16):
                for b in range(16):
                    y = ky - 0.5 + (a + 0.5) / 16
                    x = kx - 0.5 + (b + 0.5) / 16
                    if x * x + y * y <= r * r:
                        inside += 1
            f = inside / 256.0
        outr[iy, ix], outi[iy, ix] = ti.cos(delta * f), ti.sin(delta * f)


@ti.kernel
def iquad(n: ti.i32, sx: ti.f64, sy: ti.f64, outr: nd, outi: nd):
    for iy, ix in outr:
        kx, ky = freq(ix, n) + sx, freq(iy, n) + sy
        psi = 0.0
        if kx * ky < 0:
            psi = math.pi / 2
        outr[iy, ix], outi[iy, ix] = ti.cos(psi), ti.sin(psi)


@ti.kernel
def knife_edge(n: ti.i32, scale: ti.f64, width: ti.f64, along_x: ti.i32, complement: ti.i32, dy: ti.f64,
               dx: ti.f64, sx: ti.f64, sy: ti.f64, outr: nd, outi: nd):
    """sqrt(T) (or sqrt(1 - T)) of a knife edge along x or y, times the image tilt."""
    for iy, ix in outr:
        kx, ky = freq(ix, n) + sx, freq(iy, n) + sy
        xi = (kx if along_x else ky) * scale
        t = 0.0
        if width == 0:
            t = 1.0 if xi < 0 else (0.0 if xi > 0 else 0.5)
        else:
            t = ti.min(1.0, ti.max(0.0, (width - xi) / (2 * width)))
        a = ti.sqrt(1 - t if complement else t)
        psi = -2 * math.pi * (dx * kx + dy * ky) / n
        outr[iy, ix], outi[iy, ix] = a * ti.cos(psi), a * ti.sin(psi)


def _channels(ms):
    """(kernel caller, weight) per channel of a catalogue MaskSet (before modulation)."""
    p, name = ms.parameters, ms.name.replace("modulated_", "")
    n = ms.N

    def facet(g):
        g = np.ascontiguousarray(g, np.float64)
        return lambda sx, sy, r, i: facets(n, g, sx, sy, r, i)

    if name in ("pyramid", "flattened_pyramid", "deep_pyramid"):
        a = p["offset"]
        return [(facet([[a, a], [a, -a], [-a, a], [-a, -a]]), 1.0)]
    if name in ("n_sided_pyramid", "three_sided_pyramid"):
        sides = p.get("sides", 3)
        R, t0 = p["radius"], p["theta0"]
        g = [[R * math.cos(t0 + 2 * math.pi * j / sides), R * math.sin(t0 + 2 * math.pi * j / sides)]
             for j in range(sides)]
        return [(facet(g), 1.0)]
    if name in ("x_roof", "y_roof", "two_roofs"):
        a = p["offset"]
        x, y = facet([[a, 0], [-a, 0]]), facet([[0, a], [0, -a]])
        return {"x_roof": [(x, 1.0)], "y_roof": [(y, 1.0)], "two_roofs": [(x, 0.5), (y, 0.5)]}[name]
    if name == "cone":
        return [(lambda sx, sy, r, i: cone(n, p["radius"], sx, sy, r, i), 1.0)]
    if name == "zernike":
        rad = 0.5 * p["diameter"] * n / p["D"]
        return [(lambda sx, sy, r, i: zernike(n, rad, p["delta"], sx, sy, r, i), 1.0)]
    if name == "iquad":
        return [(lambda sx, sy, r, i: iquad(n, sx, sy, r, i), 1.0)]
    if name.startswith("bio_edge"):
        a, w, scale = p["offset"], p["width"], p["D"] / n
        imgs = [(-a, a), (-a, -a), (a, a), (a, -a)]
        return [(lambda sx, sy, r, i, c=c: knife_edge(n, scale, w, int(c < 2), c % 2, imgs[c][0], imgs[c][1],
                                                      sx, sy, r, i), 0.5) for c in range(4)]
    raise ValueError(f"mask_set: {ms.name!r} has no formula to evaluate (custom arrays)")


def sample(ms):
    """The MaskSet's masks re-evaluated in Taichi: (list of complex128 FFT-order arrays,
    weights). The deep pyramid's layer d is applied at the grid frequencies (unmodulated)."""
    init()
    n = ms.N
    chans = _channels(ms)
    mod, points = ms.parameters.get("modulation", 0.0), ms.parameters.get("modulation_points", 0)
    shifts = [(0.0, 0.0)]
    if mod:
        r = mod * n / ms.parameters["D"]
        shifts = [(r * math.cos(2 * math.pi * j / points), r * math.sin(2 * math.pi * j / points))
                  for j in range(points)]
    out, weights = [], []
    re, im = np.empty((n, n)), np.empty((n, n))
    for sx, sy in shifts:
        for fn, w in chans:
            fn(sx, sy, re, im)
            m = re + 1j * im
            if ms.name == "deep_pyramid":
                m = m * np.exp(np.fft.ifftshift(ms.parameters["d"]))
            out.append(m)
            weights.append(w / len(shifts))
    return out, np.asarray(weights)
