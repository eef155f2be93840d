"""Figures, drawn headless: a :class:`matplotlib.figure.Figure` on the Agg canvas, so
nothing needs a display or pyplot's global state (the ``plots`` extra: matplotlib)."""

from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Mapping

import numpy as np

from ._extras import require

require("matplotlib", "plots", "fwfs_rt.plots (every figure)")

from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from ._checks import integer, real_number
from .masks import MaskSet
from .sensor import Sensor

__all__ = ["sensor_gallery", "convergence_plot", "residual_maps", "mode_gallery", "regime_plot",
           "loop_figure", "e2e_figure", "telemetry_figure", "fault_figure", "sd_factor_figure", "label"]

_UNIMODULAR_TOL = 1e-9
_INPUT = object()  # the leading "input" column

# layout [inches]
_IMG = 1.8         # image side
_COL = 2.12        # column pitch
_LEFT = 0.42       # left margin (row labels)
_HEADER = 0.95     # suptitle and legend line
_TITLE = 0.44      # two title lines above each image
_CBAR_GAP = 0.05
_CBAR = 0.09
_BELOW = 0.42      # colour-bar ticks and labels, and the gap to the next row


def _mask_view(ms: MaskSet) -> tuple[str, np.ndarray]:
    """``("phase", arg M_0)`` [rad] for a pure phase mask (|M_0| = 1), else
    ``("transmission", |M_0|^2)``: amplitude masks such as the Bi-O edge, whose channels
    carry a tilt (placing their pupil image) on top of a knife-edge transmission, read
    best as the transmission; their ``sum_c w_c |M_c|^2`` is 1 everywhere (lossless), so
    it would show nothing."""
    m = ms.masks[0]
    a = np.abs(m)
    if np.max(np.abs(a - 1.0)) <= _UNIMODULAR_TOL:
        return "phase", np.angle(m)
    return "transmission", a ** 2


# display names of the catalogue's sensors; other names are shown with spaces for "_"
_LABELS = {
    "three_sided_pyramid": "3-sided pyramid", "five_sided_pyramid": "5-sided pyramid",
    "x_roof": "x-roof", "y_roof": "y-roof", "iquad": "iQuad",
    "bio_edge_sharp": "Bi-O edge, sharp", "bio_edge_grey": "Bi-O edge, grey",
    "zernike": "Zernike",
}


def _title(name: str, ms: MaskSet, kind: str) -> str:
    label = _LABELS.get(name, str(name).replace("_", " "))
    shown = "|M|²" if kind == "transmission" else ""
    if ms.channels > 1:
        return f"{label}\n{ms.channels} channels, ch. 1{': ' + shown if shown else ' shown'}"
    return f"{label}\n{shown}"


def _colorbar(fig, ax, im, ticks=None, ticklabels=None, label=None):
    pos = ax.get_position()
    h = _CBAR / fig.get_figheight()
    gap = _CBAR_GAP / fig.get_figheight()
    cax = fig.add_axes((pos.x0, pos.y0 - gap - h, pos.width, h))
    cb = fig.colorbar(im, cax=cax, orientation="horizontal")
    cb.ax.tick_params(labelsize=7, length=2, pad=1)
    if ticks is not None:
        cb.set_ticks(ticks, labels=ticklabels)
    else:
        cb.ax.locator_params(nbins=4)
    if label:
        cb.set_label(label, fontsize=7, labelpad=1)
    return cb


def sensor_gallery(pupil, phase, mask_sets: Mapping[str, MaskSet], path,
                   dtype: str = "float64", *, D: float | None = None,
                   mask_extent: float = 4.0, max_columns: int = 7, show_input: bool = True,
                   dpi: int = 100) -> pathlib.Path:
    """Gallery of Fourier-type sensors (like fig. 2 of the paper), written as a PNG.

    One column per sensor: on top its focal-plane mask, below the detector frame
    ``Sensor(pupil, mask_set, dtype=dtype).intensity(phase)`` for the given phase.

    pupil: (N, N) real pupil amplitude chi. phase: (N, N) phase [rad].
    mask_sets: sensor name -> :class:`~fwfs_rt.masks.MaskSet` (e.g.
        ``fwfs_rt.masks.catalogue(N, D)``), drawn in the mapping's order.
    path: the PNG file to write (its folder must exist).
    dtype: the sensors' dtype, ``"float32"`` or ``"float64"``.
    D: the pupil diameter [pixels] that sets the focal scale (a focal pixel is D/N
        lambda/D); by default the extent of the pupil's non-zero pixels.
    mask_extent: the mask panels show the central ``+-mask_extent`` [lambda/D] of the
        focal plane (all of it on smaller grids).
    max_columns: sensors per band (>= 1); longer galleries wrap into further bands.
    show_input: add a leading column with the input phase over the pupil and the
        pupil on the detector grid (where an image with no mask would fall).
    dpi: resolution [dots per inch].

    Mask panels: the phase arg M [rad] of channel 0 in centred order on a cyclic colour
    map (a multi-channel sensor, e.g. the modulated pyramid or the two roofs, has its
    channel count in the title; a dashed circle marks the modulation radius); masks with
    |M| != 1 (the Bi-O edges) show the intensity transmission |M|^2 of channel 0 in grey.
    Detector panels: intensity in units of the mean pupil-plane intensity (1 = the
    unaberrated pupil's level; flux split over k images reads ~1/k), each on its own
    scale with a colour bar. Returns the path as a :class:`pathlib.Path`.
    """
    if not isinstance(mask_sets, Mapping) or not mask_sets:
        raise ValueError("mask_sets: expected a non-empty dict of name -> MaskSet")
    for name, ms in mask_sets.items():
        if not isinstance(ms, MaskSet):
            raise ValueError(f"mask_sets: {name!r} is a {type(ms).__name__}, expected a MaskSet")
    mask_extent = real_number("mask_extent", mask_extent, minimum=0.0, strict_minimum=True)
    max_columns = integer("max_columns", max_columns, minimum=1)
    dpi = integer("dpi", dpi, minimum=10, maximum=1200)
    try:
        path = pathlib.Path(os.fspath(path))
    except TypeError:
        raise ValueError(f"path: expected a str or os.PathLike, "
                         f"got {type(path).__name__}") from None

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
    pbox = (slice(rows_in[0], rows_in[-1] + 1), slice(cols_in[0], cols_in[-1] + 1))
    if D is None:
        D = float(max(rows_in[-1] - rows_in[0], cols_in[-1] - cols_in[0]) + 1)
    else:
        D = real_number("D", D, minimum=0.0, maximum=N, strict_minimum=True)
    level = float(np.mean(chi[inside] ** 2))  # mean pupil-plane intensity: the flux unit
    phi_in = phi[inside] - np.mean(phi[inside])
    rms = float(np.sqrt(np.mean(phi_in ** 2)))

    # focal plane in lambda/D: centred index i is the frequency (i - N//2) D/N
    step = D / N
    lo, hi = -(N // 2), N - N // 2 - 1
    half = int(math.floor(min(mask_extent / step + 1e-9, N // 2)))
    k0, k1 = max(lo, -half), min(hi, half)
    crop = slice(k0 - lo, k1 - lo + 1)
    mask_box = ((k0 - 0.5) * step, (k1 + 0.5) * step, (k1 + 0.5) * step, (k0 - 0.5) * step)
    shown_extent = min(-k0, k1) * step

    # bands of columns; the input column rides in the first band
    entries = ([_INPUT] if show_input else []) + list(mask_sets)
    first = max_columns + (1 if show_input else 0)
    bands = [entries[:first]]
    rest = entries[first:]
    bands += [rest[i:i + max_columns] for i in range(0, len(rest), max_columns)]
    ncols = max(len(b) for b in bands)

    row_h = _TITLE + _IMG + _CBAR_GAP + _CBAR + _BELOW
    width = _LEFT + ncols * _COL
    height = _HEADER + 2 * len(bands) * row_h
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    fig.text(0.5, 1 - 0.18 / height,
             f"Fourier-type wavefront sensors — N = {N} pixels, pupil D = {D:g} pixels, "
             f"input phase rms {rms:.3g} rad over the pupil",
             ha="center", va="top", fontsize=13, fontweight="bold")
    fig.text(0.5, 1 - 0.52 / height,
             f"top: focal-plane mask, central ±{shown_extent:.3g} λ/D (phase arg M in cyclic "
             f"colours, or intensity transmission |M|² in grey)    bottom: detector image, "
             f"intensity / mean pupil intensity, own scale each",
             ha="center", va="top", fontsize=9.5, color="0.25")

    def axes_at(row: int, col: int):
        x = (_LEFT + col * _COL + (_COL - _IMG) / 2) / width
        y_top = height - _HEADER - row * row_h - _TITLE
        return fig.add_axes((x, (y_top - _IMG) / height, _IMG / width, _IMG / height))

    first_sensor_col = 1 if show_input else 0
    for b, band in enumerate(bands):
        for j, name in enumerate(band):
            ax_m, ax_d = axes_at(2 * b, j), axes_at(2 * b + 1, j)
            for ax in (ax_m, ax_d):
                ax.set_xticks([])
                ax.set_yticks([])
            if name is _INPUT:
                shown = np.full(chi.shape, np.nan)
                shown[inside] = phi_in
                v = float(np.max(np.abs(phi_in))) or 1.0
                im = ax_m.imshow(shown[pbox], cmap="RdBu_r", vmin=-v, vmax=v,
                                 interpolation="nearest")
                ax_m.set_title("input phase φ\nover the pupil", fontsize=9)
                _colorbar(fig, ax_m, im, label="rad")
                im = ax_d.imshow(chi ** 2 / level, cmap="inferno", vmin=0,
                                 interpolation="nearest")
                ax_d.set_title("pupil, no mask\n(same grid)", fontsize=9)
                _colorbar(fig, ax_d, im)
                continue

            ms = mask_sets[name]
            kind, img = _mask_view(ms)
            img = img[crop, crop]
            if kind == "phase":
                im = ax_m.imshow(img, cmap="twilight", vmin=-np.pi, vmax=np.pi, extent=mask_box,
                                 interpolation="nearest")
                _colorbar(fig, ax_m, im, ticks=[-np.pi, 0, np.pi], ticklabels=["−π", "0", "π"],
                          label="arg M [rad]")
            else:
                im = ax_m.imshow(img, cmap="gray", vmin=0, vmax=1, extent=mask_box,
                                 interpolation="nearest")
                _colorbar(fig, ax_m, im, ticks=[0, 0.5, 1], label="|M|²")
            mod = ms.parameters.get("modulation", 0.0) if isinstance(ms.parameters, dict) else 0.0
            if mod:
                for offset, colour in ((0, "k"), (3, "w")):  # black and white dashes
                    ax_m.add_patch(Circle((0, 0), mod, fill=False, lw=1.2, color=colour,
                                          ls=(offset, (3, 3))))
            ax_m.set_xlim(mask_box[0], mask_box[1])
            ax_m.set_ylim(mask_box[2], mask_box[3])
            ax_m.set_title(_title(name, ms, kind), fontsize=9)

            frame = frames[name] / level
            im = ax_d.imshow(frame, cmap="inferno", vmin=0, vmax=float(np.max(frame)) or 1.0,
                             interpolation="nearest")
            _colorbar(fig, ax_d, im)
            if j == (first_sensor_col if b == 0 else 0):
                ax_m.set_ylabel("focal-plane mask", fontsize=9)
                ax_d.set_ylabel("detector", fontsize=9)

    fig.savefig(path, format="png", dpi=dpi)
    return path


def label(name: str) -> str:
    """Display name of a catalogue sensor."""
    return _LABELS.get(name, str(name).replace("_", " "))


def _save(fig: Figure, path) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def convergence_plot(errors: Mapping[str, Mapping[str, np.ndarray]], path, title: str) -> pathlib.Path:
    """Relative RMS error against iteration, one panel per noise case, one line per sensor."""
    panels = list(errors)
    fig = Figure(figsize=(5.6 * len(panels) + 1.8, 4.8))
    axes = fig.subplots(1, len(panels), squeeze=False, sharey=True)[0]
    colors = [f"C{i}" for i in range(10)]
    for ax, noise in zip(axes, panels):
        for i, (name, e) in enumerate(errors[noise].items()):
            k = np.arange(1, len(e) + 1)
            ax.semilogy(k, np.maximum(e, 1e-16), color=colors[i % 10], lw=1.4,
                        label=label(name) if ax is axes[0] else None,
                        ls=("-", "--", ":")[(i // 10) % 3])
        ax.set_xlabel("NOPE iteration")
        ax.set_title(noise, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("relative RMS wavefront error (piston removed)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0, 1 - 1.8 / fig.get_figwidth(), 1))
    fig.legend(fontsize=8, loc="center right", frameon=False)
    return _save(fig, path)


def _crop(pupil):
    on = np.asarray(pupil) > 0
    rows, cols = np.flatnonzero(on.any(axis=1)), np.flatnonzero(on.any(axis=0))
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def residual_maps(maps: Mapping[str, np.ndarray], pupil, path, title: str,
                  columns: int = 7) -> pathlib.Path:
    """One phase map per sensor over the pupil [rad], each on its own symmetric scale."""
    names = list(maps)
    cols = min(columns, len(names))
    rows = math.ceil(len(names) / cols)
    fig = Figure(figsize=(2.1 * cols, 2.3 * rows + 0.5))
    sl = _crop(pupil)
    on = (np.asarray(pupil) > 0)[sl]
    for i, name in enumerate(names):
        ax = fig.add_subplot(rows, cols, i + 1)
        m = np.where(on, maps[name][sl], np.nan)
        v = np.nanmax(np.abs(m)) or 1.0
        im = ax.imshow(m, cmap="RdBu_r", vmin=-v, vmax=v, origin="lower")
        ax.set_title(f"{label(name)}\nrms {np.sqrt(np.nanmean((m - np.nanmean(m)) ** 2)):.1e}",
                     fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
        cb = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, format="%.0e")
        cb.ax.tick_params(labelsize=6)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def mode_gallery(modes: Mapping[str, tuple[np.ndarray, np.ndarray]], pupil, path,
                 title: str) -> pathlib.Path:
    """Rows: sensors; columns: their weakest modes (phase maps over the pupil), titled
    with the singular value relative to the largest."""
    names = list(modes)
    ncol = max(v[0].shape[0] for v in modes.values())
    fig = Figure(figsize=(1.9 * ncol + 1.4, 1.9 * len(names) + 0.6))
    sl = _crop(pupil)
    on = (np.asarray(pupil) > 0)[sl]
    for r, name in enumerate(names):
        maps, sigmas = modes[name]
        for c in range(maps.shape[0]):
            ax = fig.add_subplot(len(names), ncol, r * ncol + c + 1)
            m = np.where(on, maps[c][sl], np.nan)
            v = np.nanmax(np.abs(m)) or 1.0
            ax.imshow(m, cmap="RdBu_r", vmin=-v, vmax=v, origin="lower")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"σ/σmax = {sigmas[c]:.1e}", fontsize=7)
            if c == 0:
                ax.set_ylabel(label(name), fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.5 / fig.get_figheight()))
    return _save(fig, path)


def regime_plot(rms_values, curves: Mapping[str, np.ndarray], path, title: str) -> pathlib.Path:
    """Relative error against the phase rms, one line per reconstruction."""
    fig = Figure(figsize=(6.2, 4.6))
    ax = fig.subplots()
    for name, e in curves.items():
        ax.semilogy(rms_values, np.maximum(e, 1e-16), "o-", label=name)
    ax.set_xlabel("phase rms over the pupil [rad]")
    ax.set_ylabel("relative RMS error (piston removed)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def loop_figure(result, path, title: str) -> pathlib.Path:
    """Closed-loop summary: residual and open-loop rms and short-exposure Strehl against
    time, the long-exposure PSF (log scale, central region), the last residual map."""
    fig = Figure(figsize=(14, 3.8))
    a1, a2, a3, a4 = fig.subplots(1, 4)
    t = np.arange(1, len(result.residual_rms) + 1)
    a1.semilogy(t, result.open_loop_rms, label="open loop")
    a1.semilogy(t, result.residual_rms, label="closed loop")
    a1.set_xlabel("step [ms]")
    a1.set_ylabel("rms phase, science [rad]")
    a1.legend(fontsize=8)
    a1.grid(True, which="both", alpha=0.3)
    a2.plot(t, result.short_strehl)
    a2.set_xlabel("step [ms]")
    a2.set_ylabel("short-exposure Strehl")
    a2.set_title(f"long-exposure Strehl {result.strehl:.3f} (Marechal {result.marechal:.3f})", fontsize=9)
    a2.grid(True, alpha=0.3)
    psf = result.long_psf
    c, w = psf.shape[0] // 2, psf.shape[0] // 8
    im = a3.imshow(np.log10(np.maximum(psf[c - w:c + w, c - w:c + w], 1e-6)), cmap="inferno")
    a3.set_title("long-exposure PSF, log10 (peak = Strehl)", fontsize=9)
    a3.set_xticks([])
    a3.set_yticks([])
    fig.colorbar(im, ax=a3, fraction=0.046)
    m = result.residual_map
    v = np.nanmax(np.abs(m)) or 1.0
    im = a4.imshow(m, cmap="RdBu_r", vmin=-v, vmax=v, origin="lower")
    a4.set_title("last residual phase [rad]", fontsize=9)
    a4.set_xticks([])
    a4.set_yticks([])
    fig.colorbar(im, ax=a4, fraction=0.046)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def e2e_figure(result, path) -> pathlib.Path:
    """The paper's figure: long-exposure K-band Strehl against r0, one panel per sensing
    band, one line per reconstructor (mean over seeds, the bar spanning min to max)."""
    rows = result.rows()
    bands = list(result.config.bands)
    fig = Figure(figsize=(5.2 * len(bands), 4.0))
    axes = np.atleast_1d(fig.subplots(1, len(bands), sharey=True))
    for ax, band in zip(axes, bands):
        for i, name in enumerate(result.names):
            mine = sorted((r for r in rows if r["band"] == band and r["reconstructor"] == name),
                          key=lambda r: r["r0"])
            r0 = np.array([r["r0"] for r in mine]) * 100
            mean = np.array([r["mean"] for r in mine])
            err = np.array([[r["mean"] - r["min"] for r in mine], [r["max"] - r["mean"] for r in mine]])
            ax.errorbar(r0 * (1 + 0.006 * (i - 2)), mean, yerr=err, marker="o", ms=4, capsize=3,
                        label=name, ls="--" if "per-r0" in name else "-")
        ax.set_xlabel("r0 at 500 nm [cm]")
        ax.set_title(f"{band}-band sensing", fontsize=10)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("long-exposure Strehl, K band")
    axes[0].legend(fontsize=8)
    tel = result.config.telescope
    fig.suptitle(f"{tel.diameter:g} m, {tel.subapertures} x {tel.subapertures} pyramid, "
                 f"{len(result.config.seeds)} seeds (mean, min-max)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def telemetry_figure(tel: dict, path, title: str) -> pathlib.Path:
    """A pipeline recording: per-frame latency (total, and each stage), its histogram,
    NOPE's first and last residual norms, and the commands' rms against the frame
    counter; refused frames marked."""
    h = tel["header"]
    frames = tel["frame"]
    us = tel["ns"].astype(np.float64) / 1e3
    fig = Figure(figsize=(14, 3.8))
    a1, a2, a3, a4 = fig.subplots(1, 4)
    for j, stage in enumerate(h["stages"]):
        if stage == "total":
            a1.plot(frames, us[:, j], color="k", lw=0.8, label="total")
        elif np.any(us[:, j] > 0):
            a1.plot(frames, us[:, j], lw=0.6, label=stage)
    from .pipeline import REFUSED_CODES

    refused = np.isin(tel["status"], REFUSED_CODES)
    if np.any(refused):
        a1.plot(frames[refused], us[refused, -1], "rx", ms=4, label="refused")
    a1.set_yscale("log")
    a1.set_xlabel("frame")
    a1.set_ylabel("time [us]")
    a1.legend(fontsize=7, ncol=2)
    a1.grid(True, which="both", alpha=0.3)
    total = us[:, -1]
    a2.hist(total, bins=60, color="C0")
    for q, ls in ((50, "-"), (99, "--")):
        v = np.percentile(total, q) if len(total) else 0.0
        a2.axvline(v, color="k", ls=ls, lw=0.8, label=f"p{q} {v:.0f} us")
    a2.set_yscale("log")
    a2.set_xlabel("frame latency [us]")
    a2.legend(fontsize=8)
    ran = ~refused & (tel["nope_iterations"] > 0)
    if np.any(ran):
        a3.semilogy(frames[ran], tel["residual_first"][ran], lw=0.7, label="first")
        a3.semilogy(frames[ran], tel["residual_last"][ran], lw=0.7, label="last")
        a3.legend(fontsize=8)
    a3.set_xlabel("frame")
    a3.set_ylabel("NOPE residual norm [model units]")
    a3.grid(True, which="both", alpha=0.3)
    a4.plot(frames, np.sqrt(np.mean(tel["commands"].astype(np.float64) ** 2, axis=1)), lw=0.8)
    a4.set_xlabel("frame")
    a4.set_ylabel("commands rms [rad]")
    a4.grid(True, alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def fault_figure(table: dict, path) -> pathlib.Path:
    """One panel per fault: the science residual rms against the step, the faulty loop
    and the same loop without the fault, per reconstructor; the fault's steps shaded."""
    faults = table["faults"]
    kinds = sorted({r["reconstructor"] for r in table["rows"]}, key=[r["reconstructor"] for r in table["rows"]].index)
    cols = 4
    rows_n = math.ceil(len(faults) / cols)
    fig = Figure(figsize=(3.6 * cols, 2.8 * rows_n))
    axes = np.atleast_1d(fig.subplots(rows_n, cols, squeeze=False)).ravel()
    labels = {r["fault"]: r["label"] for r in table["rows"]}
    for ax, f in zip(axes, faults):
        for i, kind in enumerate(kinds):
            ref = np.asarray(table["runs"][f"{kind}|none"])
            run = np.asarray(table["runs"][f"{kind}|{f['kind']}"])
            t = np.arange(len(run))
            ax.semilogy(t, ref, color=f"C{i}", lw=0.6, alpha=0.5, label=f"{kind}, no fault")
            ax.semilogy(t, run, color=f"C{i}", lw=0.9, label=f"{kind}, fault")
        end = len(run) if f["duration"] == 0 else f["start"] + f["duration"]
        ax.axvspan(f["start"], end, color="0.85", zorder=0)
        ax.set_xlim(max(0, f["start"] - 60), min(len(run), end + 120 if f["duration"] else len(run)))
        ax.set_title(labels.get(f["kind"], f["kind"]), fontsize=8)
        ax.set_xlabel("step [ms]", fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[len(faults):]:
        ax.set_visible(False)
    axes[0].set_ylabel("residual rms, science [rad]", fontsize=8)
    axes[0].legend(fontsize=6)
    fig.suptitle("closed loop through faults: the faulty loop against the same loop without the fault "
                 "(same turbulence and noise)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def sd_factor_figure(res, path, frequencies) -> pathlib.Path:
    """Left: the sensitivity of the Fourier modes along x against their spatial frequency,
    one line per sensor (0: unseen); right: sensitivity against linear range for every seen mode
    (the trade-off), one colour per sensor, the pyramid's modulation series joined."""
    fig = Figure(figsize=(12.5, 5.2))
    ax1, ax2 = fig.subplots(1, 2)
    cmap = _cmap("tab20")
    for i, r in enumerate(res.rows):
        colour = cmap(i % 20)
        name = label(r["name"]) if r["modulation"] == 0 else r["label"]
        s = [r["modes"][f"cos {f}/pupil along x"]["sensitivity"] for f in frequencies]
        ax1.plot(frequencies, s, "o-", color=colour, label=name, lw=1.2, ms=3)
        pts = [(v["linear_range"], v["sensitivity"]) for v in r["modes"].values()
               if math.isfinite(v["linear_range"])]
        if pts:
            L, sv = zip(*pts)
            ax2.scatter(L, sv, s=12, color=colour, label=name)
    series = [r for r in res.rows if r["name"] == "pyramid"]
    series.sort(key=lambda r: r["modulation"])
    for mode, style in (("tilt x", "k-"), ("cos 4/pupil along x", "k--")):
        L = [r["modes"][mode]["linear_range"] for r in series]
        sv = [r["modes"][mode]["sensitivity"] for r in series]
        ax2.plot(L, sv, style, lw=0.8, label=f"pyramid modulation series, {mode}")
    ax1.set_ylim(-0.05, 2.1)
    ax1.set_xlabel("spatial frequency of cos(2 pi f x / D) [cycles per pupil]")
    ax1.set_ylabel("sensitivity s (per photon)")
    ax1.axhline(2.0, color="grey", lw=0.8, ls=":")
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend(fontsize=6, ncol=2)
    ax2.set_xscale("log")
    ax2.set_yscale("log")
    ax2.set_xlabel("linear range L [rad rms, 10 % gain error]")
    ax2.set_ylabel("sensitivity s (per photon)")
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    for axis in (ax2.xaxis, ax2.yaxis):
        axis.set_major_formatter(ScalarFormatter())
        axis.set_minor_formatter(NullFormatter())
    ax2.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=5.5, ncol=2)
    fig.suptitle(f"Sensitivity and linear range (N = {res.N}, D = {res.D:g}, flat wavefront; "
                 f"dotted: the photon bound s = 2)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _cmap(name: str):
    from matplotlib import colormaps

    return colormaps[name]
