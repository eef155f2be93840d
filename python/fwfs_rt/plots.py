"""Figures (headless: a :class:`matplotlib.figure.Figure` drawn by the Agg canvas, so
nothing needs a display or pyplot's global state)."""

from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from ._checks import integer, real_number
from .masks import MaskSet
from .sensor import Sensor

__all__ = ["sensor_gallery"]

_TOL = 1e-9


def _mask_view(ms: MaskSet):
    """What to draw for a mask set: ``(kind, image)`` with kind ``"phase"`` (arg M of
    channel 0 [rad], wrapped to (-pi, pi]) or ``"transmission"`` (|M|^2 of channel 0).

    Pure phase masks (|M| = 1) and general complex masks show the phase; masks whose
    channel 0 is real and >= 0 (amplitude masks such as the Bi-O knife edge, whose
    ``sum_c w_c |M_c|^2`` is 1 everywhere and so shows nothing) show the intensity
    transmission of channel 0.
    """
    m = ms.masks[0]
    a = np.abs(m)
    if np.max(np.abs(a - 1.0)) <= _TOL:
        return "phase", np.angle(m)
    lit = a > _TOL
    if not lit.any() or np.max(np.abs(np.angle(m[lit]))) <= _TOL:
        return "transmission", a ** 2
    return "phase", np.angle(m)


def _title(name: str, ms: MaskSet, kind: str) -> str:
    label = name.replace("_", " ")
    if ms.channels > 1:
        what = "|M|²" if kind == "transmission" else "arg M"
        return f"{label}\n{ms.channels} channels ({what} of ch. 1)"
    if kind == "transmission":
        return f"{label}\n(|M|²)"
    return f"{label}\n"


def sensor_gallery(pupil, phase, mask_sets: Mapping[str, MaskSet], path,
                   dtype: str = "float64", *, mask_extent: float = 8.0, max_columns: int = 7,
                   show_input: bool = True, dpi: int = 110) -> pathlib.Path:
    """Gallery of Fourier-type sensors (like fig. 2 of the paper), saved as a PNG.

    One column per sensor: on top its focal-plane mask, below the detector frame
    ``Sensor(pupil, mask_set, dtype=dtype).intensity(phase)`` for the given phase.

    pupil: (N, N) real pupil amplitude chi. phase: (N, N) phase [rad].
    mask_sets: sensor name -> :class:`~fwfs_rt.masks.MaskSet` (e.g.
        ``fwfs_rt.masks.catalogue(N, D)``), drawn in the mapping's order.
    path: where to write the PNG (its folder must exist).
    dtype: the sensors' dtype, ``"float32"`` or ``"float64"``.
    mask_extent: the mask panels show the central ``+-mask_extent`` [lambda/D] of the
        focal plane (all of it when the grid is smaller). The pupil diameter in pixels
        is taken as the largest extent of the pupil's non-zero pixels.
    max_columns: sensors per band; longer galleries wrap into further bands.
    show_input: add a leading column with the input phase over the pupil.
    dpi: resolution of the PNG [dots per inch].

    Mask panels: the phase arg M [rad] of channel 0 on a cyclic colour map (for
    multi-channel sensors, e.g. a modulated pyramid or two roofs, the title gives the
    channel count; a dashed circle marks the modulation path); amplitude masks (the Bi-O
    edges) show the intensity transmission |M|^2 of channel 0 instead. Detector panels:
    intensity in units of the mean pupil-plane intensity (1 = the unaberrated pupil's
    level, so flux split over k images reads ~1/k), each panel on its own scale with a
    colour bar. Returns the path as a :class:`pathlib.Path`.
    """
    if not isinstance(mask_sets, Mapping) or not mask_sets:
        raise ValueError("mask_sets: expected a non-empty dict of name -> MaskSet")
    for name, ms in mask_sets.items():
        if not isinstance(ms, MaskSet):
            raise ValueError(f"mask_sets: {name!r} is a {type(ms).__name__}, expected a MaskSet")
    mask_extent = real_number("mask_extent", mask_extent, minimum=0.0, strict_minimum=True)
    max_columns = integer("max_columns", max_columns, minimum=1)
    dpi = integer("dpi", dpi, minimum=10)
    try:
        path = pathlib.Path(os.fspath(path))
    except TypeError:
        raise ValueError(f"path: expected a str or os.PathLike, got {type(path).__name__}") from None

    # The sensors check pupil, phase and dtype (shape, finiteness) with clear messages.
    frames = {}
    for name, ms in mask_sets.items():
        sensor = Sensor(pupil, ms, dtype=dtype, planner="estimate")
        frames[name] = np.asarray(sensor.intensity(phase), dtype=np.float64)
    chi = np.asarray(pupil, dtype=np.float64)
    phi = np.asarray(phase, dtype=np.float64)
    N = chi.shape[0]

    inside = chi != 0
    rows_in = np.flatnonzero(inside.any(axis=1))
    cols_in = np.flatnonzero(inside.any(axis=0))
    D = float(max(rows_in[-1] - rows_in[0], cols_in[-1] - cols_in[0]) + 1)
    # the pupil-plane intensity |chi|^2 averaged over the pupil: the flux unit
    level = float(np.mean(chi[inside] ** 2))

    # focal coordinates in lambda/D: index i (centred order) is frequency (i - N//2) D/N
    step = D / N
    lo, hi = -(N // 2), N - N // 2 - 1
    half = min(mask_extent / step, N // 2)
    k0, k1 = max(lo, -int(math.floor(half))), min(hi, int(math.floor(half)))
    crop = slice(k0 - lo, k1 - lo + 1)
    mask_box = [(k0 - 0.5) * step, (k1 + 0.5) * step, (k1 + 0.5) * step, (k0 - 0.5) * step]

    names = list(mask_sets)
    entries = (["__input__"] if show_input else []) + names
    ncols = min(max_columns + (1 if show_input else 0), len(entries))
    if show_input and len(entries) > ncols:  # the input column counts in the first band only
        bands = [entries[:ncols]]
        rest = entries[ncols:]
        bands += [rest[i:i + max_columns] for i in range(0, len(rest), max_columns)]
    else:
        bands = [entries[i:i + ncols] for i in range(0, len(entries), ncols)]

    panel = 2.05
    fig = Figure(figsize=(panel * ncols, 2 * len(bands) * panel * 1.17 + 0.55), dpi=dpi)
    FigureCanvasAgg(fig)
    rms = float(np.sqrt(np.mean((phi[inside] - phi[inside].mean()) ** 2)))
    fig.suptitle(f"Fourier-type wavefront sensors: N = {N}, D = {D:g} pixels, input phase "
                 f"rms {rms:.3g} rad over the pupil", fontsize=12, fontweight="bold")
    grid = fig.add_gridspec(2 * len(bands), ncols, left=0.03, right=0.99, bottom=0.015,
                            top=1 - 0.55 / fig.get_figheight(), hspace=0.55, wspace=0.25)
    pbox = (slice(rows_in[0], rows_in[-1] + 1), slice(cols_in[0], cols_in[-1] + 1))

    first_sensor = [next(n for n in band if n != "__input__") if band != ["__input__"] else None
                    for band in bands]
    for b, band in enumerate(bands):
        for j, name in enumerate(band):
            ax_m = fig.add_subplot(grid[2 * b, j])
            ax_d = fig.add_subplot(grid[2 * b + 1, j])
            for ax in (ax_m, ax_d):
                ax.set_xticks([])
                ax.set_yticks([])
            if name == "__input__":
                shown = np.where(inside, phi - phi[inside].mean(), np.nan)[pbox]
                v = float(np.nanmax(np.abs(shown))) or 1.0
                im = ax_m.imshow(shown, cmap="RdBu_r", vmin=-v, vmax=v, interpolation="nearest")
                ax_m.set_title("input phase φ\n(pupil)", fontsize=9)
                _colorbar(fig, ax_m, im, "rad")
                im = ax_d.imshow(chi[pbox] ** 2, cmap="gray", vmin=0,
                                 vmax=max(float(np.max(chi ** 2)), 1e-300), interpolation="nearest")
                ax_d.set_title("no mask: |χ|²", fontsize=9)
                _colorbar(fig, ax_d, im, "")
                continue
            ms = mask_sets[name]
            kind, img = _mask_view(ms)
            img = img[crop, crop]
            if kind == "phase":
                im = ax_m.imshow(img, cmap="twilight", vmin=-np.pi, vmax=np.pi, extent=mask_box,
                                 interpolation="nearest")
                cb = _colorbar(fig, ax_m, im, "rad")
                cb.set_ticks([-np.pi, 0, np.pi], labels=["-π", "0", "π"])
            else:
                im = ax_m.imshow(img, cmap="gray", vmin=0, vmax=1, extent=mask_box,
                                 interpolation="nearest")
                cb = _colorbar(fig, ax_m, im, "")
                cb.set_ticks([0, 0.5, 1])
            mod = ms.parameters.get("modulation", 0.0) if isinstance(ms.parameters, dict) else 0.0
            if mod:
                for offset, colour in ((0, "k"), (3, "w")):  # black-white dashes
                    ax_m.add_patch(Circle((0, 0), mod, fill=False, lw=1.2, color=colour,
                                          ls=(offset, (3, 3))))
            ax_m.set_title(_title(name, ms, kind), fontsize=9)

            frame = frames[name] / level
            vmax = float(np.max(frame)) or 1.0
            im = ax_d.imshow(frame, cmap="inferno", vmin=0, vmax=vmax, interpolation="nearest")
            _colorbar(fig, ax_d, im, "")
            if name == first_sensor[b]:
                ax_m.set_ylabel(f"mask, ±{k1 * step:.3g} λ/D", fontsize=9)
                ax_d.set_ylabel("detector", fontsize=9)

    fig.savefig(path, format="png", dpi=dpi)
    return path


def _colorbar(fig, ax, im, label):
    cb = fig.colorbar(im, ax=ax, location="bottom", fraction=0.06, pad=0.03, aspect=18)
    cb.ax.tick_params(labelsize=7, length=2, pad=1)
    if label:
        cb.set_label(label, fontsize=7, labelpad=0)
    return cb
