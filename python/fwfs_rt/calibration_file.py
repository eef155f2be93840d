"""Calibration files: everything a real-time pipeline is built from, in one FITS file.

The dict this module reads and writes is the Python form of ``fwfs::Calibration<T>``
(``cpp/include/fwfs/pipeline.hpp``); the C++ header ``fwfs/calibration_file.hpp``
reads and writes the same files with cfitsio, so that a real-time controller loads
what Python calibrated, and Python reads what a controller saved. The layout (every
keyword and HDU, units, order conventions, the versioning rule) is in
``docs/calibration_file.md``.

The dict has exactly these keys:

    dtype        "float32" or "float64": the pipeline's precision (R and the
                 references are stored in it)
    n            detector grid [pixels]
    pupil        (n, n) float64 amplitude of the model
    masks        a fwfs_rt.MaskSet (centred order; its `parameters` are not stored)
    subapertures Fried mirror: subapertures across
    active       int array: flat indices i*(subapertures+1)+j of the active actuators,
                 strictly increasing (the command order)
    influence    "bilinear" or "gaussian"
    coupling     Gaussian influence at the neighbouring actuator
    mirror_regularisation  the mirror fit's Tikhonov weight, relative to mean diag(H^T H)
    mirror_shift (dy, dx) the mirror's registration shift [grid pixels]: where the sensor
                 sees its actuators (a misregistration identified on the instrument)
    frozen       int array: flat indices (as `active`, a strictly increasing subset) of
                 the actuators that do not move (stuck): no increment from the seed or fit
    background   (n, n) float64 subtracted from frames [frame units], or None
    flat         (n, n) float64 gains frames are divided by, or None
    bad_pixels   (n, n) bool, True = bad, or None
    seed         "mvm", "mvm-slopes" or "pcured"
    R, reference MVM seeds only: (actuators, signal length) and (signal length,), dtype
    taps_x, taps_y, reference_x, reference_y, domains
                 PCuReD only: odd-length float64 kernels, (rows, cols) reference slope
                 maps of the pupil box in dtype, domains per axis
    row_width, row_x, row_y
                 PCuReD only: -1 (the taps preprocess; row_x, row_y None) or the
                 row-global preprocessing's width w >= 0 with its operators packed
                 (1-D float64, :meth:`fwfs_rt.PCuReD.packed_rows`). Optional when
                 writing (absent: -1); always returned by the reader
    options      iterations, alpha, prior, gain, leak, clip [rad], saturation
                 [frame units], max_saturated, telemetry [frames], telemetry_frames,
                 lock_factor, lock_frames [frames], lock_memory [frames]
    fft          threads, planner ("estimate", "measure", "patient", "exhaustive")

Files are written to a temporary file beside `path` and moved into place, so a failed
write leaves no partial file. Reading verifies every HDU's CHECKSUM and DATASUM, the
format's identity and version, and every array's shape and type against the primary
header's sizes; anything wrong raises a ValueError naming the file and the HDU or
keyword, and nothing is returned.

Needs astropy (the ``fits`` extra: ``pip install 'fwfs_rt[fits]'``).
"""

from __future__ import annotations

import numbers
import os
import secrets
import warnings

import numpy as np

from ._checks import real_array
from ._extras import require
from .masks import MaskSet

__all__ = ["FORMAT", "VERSION", "OLDEST_VERSION", "write_calibration", "read_calibration"]

#: Value of the primary header's FWFSFMT keyword.
FORMAT = "fwfs_rt calibration"
#: Value of the primary header's FWFSVER keyword: the layout version this module
#: writes. It reads this one and every older one (docs/calibration_file.md,
#: "Versioning"): version 2 had no ROWWIDTH, NROWX, NROWY, ROW_X or ROW_Y (a PCuReD
#: seed preprocessed by its taps), version 1 also no MIRSHFTY, MIRSHFTX, NFROZEN or
#: FROZEN (an unshifted mirror, no frozen actuator).
VERSION = 3
#: The oldest FWFSVER the reader reads.
OLDEST_VERSION = 1

# bounds shared with the C++ loader (fwfs/calibration_file.hpp), so that both refuse the
# same damaged counts: NOPE iterations, FFTW threads, the telemetry ring's memory, the
# mirror's registration shift
_MAX_ITERATIONS, _MAX_FFT_THREADS, _MAX_TELEMETRY_BYTES = 10000, 1024, 1 << 30
_MAX_MIRROR_SHIFT = 1e4

_BLOCK = 2880                      # FITS record size [bytes]
_SEEDS = ("mvm", "mvm-slopes", "pcured")
_DTYPES = ("float32", "float64")
_INFLUENCES = ("bilinear", "gaussian")
_PLANNERS = ("estimate", "measure", "patient", "exhaustive")
_INT32 = (-(2 ** 31), 2 ** 31 - 1)

_COMMON_KEYS = ("dtype", "n", "pupil", "masks", "subapertures", "active", "influence", "coupling",
                "mirror_regularisation", "mirror_shift", "frozen", "background", "flat", "bad_pixels",
                "seed", "options", "fft")
_SEED_KEYS = {"mvm": ("R", "reference"), "mvm-slopes": ("R", "reference"),
              "pcured": ("taps_x", "taps_y", "reference_x", "reference_y", "domains")}
# keys a dict may leave out (their defaults: the taps)
_OPTIONAL_KEYS = {"mvm": (), "mvm-slopes": (), "pcured": ("row_width", "row_x", "row_y")}

# (dict key, keyword, kind, comment): the pipeline options, in header order
_OPTIONS = (
    ("iterations", "ITERS", int, "NOPE iterations per frame (0: seed alone)"),
    ("alpha", "ALPHA", float, "NOPE Nesterov parameter"),
    ("prior", "PRIOR", float, "weight of the fit's Laplacian prior"),
    ("gain", "GAIN", float, "integrator gain"),
    ("leak", "LEAK", float, "integrator leak"),
    ("clip", "CLIP", float, "command stroke [rad]; 0 = no clipping"),
    ("saturation", "SATURATE", float, "saturation level [frame units]; 0 = none"),
    ("max_saturated", "MAXSAT", float, "fraction of good pixels allowed saturated"),
    ("telemetry", "TELEMTRY", int, "telemetry records held [frames]"),
    ("telemetry_frames", "TELFRAME", bool, "telemetry also records raw frames"),
    ("lock_factor", "LOCKFAC", float, "loss of lock: rms above this x level; 0 = off"),
    ("lock_frames", "LOCKFRM", int, "loss of lock: for so many frames [frames]"),
    ("lock_memory", "LOCKMEM", int, "loss of lock: level averaging [frames]"),
)

# comments of the primary header's other keywords
_COMMENTS = {
    "FWFSFMT": "file format",
    "FWFSVER": "format version",
    "DTYPE": "precision of R and the references",
    "SEED": "seed: mvm, mvm-slopes or pcured",
    "N": "detector grid [pixels]",
    "NCHAN": "mask channels",
    "NIMAGES": "separated pupil images (0 = none)",
    "NSUB": "mirror subapertures across",
    "NACT": "active actuators (command length)",
    "SIGLEN": "MVM signal length [values]",
    "BOXROWS": "pupil box of the slope maps: rows",
    "BOXCOLS": "pupil box of the slope maps: columns",
    "NTAPSX": "PCuReD row kernel length (odd)",
    "NTAPSY": "PCuReD column kernel length (odd)",
    "DOMAINS": "PCuReD domains per axis",
    "ROWWIDTH": "PCuReD row-global width; -1 = taps",
    "NROWX": "PCuReD row-global x operator [coefficients]",
    "NROWY": "PCuReD row-global y operator [coefficients]",
    "MASKNAME": "mask set name",
    "HASSLX": "HDU SLOPE_X present",
    "HASSLY": "HDU SLOPE_Y present",
    "HASBKG": "HDU BACKGRND present",
    "HASFLAT": "HDU FLAT present",
    "HASBADPX": "HDU BADPIX present",
    "INFLUENC": "mirror influence: bilinear or gaussian",
    "COUPLING": "gaussian influence at the next actuator",
    "MIRREG": "mirror fit Tikhonov weight (rel.)",
    "MIRSHFTY": "mirror registration shift y [pixels]",
    "MIRSHFTX": "mirror registration shift x [pixels]",
    "NFROZEN": "frozen (stuck) actuators (0 = none)",
    "FFTTHRDS": "FFTW threads per transform",
    "FFTPLAN": "FFTW planner effort",
}

# name -> (EXTNAME comment, BUNIT or None, element type: "f8", "dtype", "i4" or "u1")
_HDUS = {
    "PUPIL": ("pupil amplitude (N, N)", None, "f8"),
    "MASK_RE": ("mask real parts (NCHAN, N, N), centred", None, "f8"),
    "MASK_IM": ("mask imaginary parts (NCHAN, N, N), centred", None, "f8"),
    "WEIGHTS": ("channel weights (NCHAN)", None, "f8"),
    "IMAGES": ("pupil-image offsets (dy, dx) [pixels]", "pixel", "f8"),
    "SLOPE_X": ("slope-map x coefficients (NIMAGES)", None, "f8"),
    "SLOPE_Y": ("slope-map y coefficients (NIMAGES)", None, "f8"),
    "ACTIVE": ("active actuators i*(NSUB+1)+j (NACT)", None, "i4"),
    "FROZEN": ("frozen actuators i*(NSUB+1)+j (NFROZEN)", None, "i4"),
    "BACKGRND": ("background subtracted [frame units]", None, "f8"),
    "FLAT": ("flat-field gains frames are divided by", None, "f8"),
    "BADPIX": ("bad-pixel map (N, N), 1 = bad", None, "u1"),
    "R": ("MVM commands [rad] per unit signal", "rad", "dtype"),
    "REF": ("MVM reference signal (SIGLEN)", None, "dtype"),
    "TAPS_X": ("PCuReD row kernel (NTAPSX)", None, "f8"),
    "TAPS_Y": ("PCuReD column kernel (NTAPSY)", None, "f8"),
    "REF_X": ("PCuReD reference x slopes (BOXROWS, BOXCOLS)", None, "dtype"),
    "REF_Y": ("PCuReD reference y slopes (BOXROWS, BOXCOLS)", None, "dtype"),
    "ROW_X": ("PCuReD row-global x-chord operators, packed", None, "f8"),
    "ROW_Y": ("PCuReD row-global y-chord operators, packed", None, "f8"),
}
_BITPIX = {"f8": -64, "i4": 32, "u1": 8, "float32": -32, "float64": -64}
# optional HDUs and the primary keyword that says they are present
_OPTIONAL = {"SLOPE_X": "HASSLX", "SLOPE_Y": "HASSLY", "BACKGRND": "HASBKG", "FLAT": "HASFLAT",
             "BADPIX": "HASBADPX"}


def _fits():
    require("astropy", "fits", "calibration files")
    from astropy.io import fits
    return fits


# ---- the header's real numbers -----------------------------------------------------------

def _real_text(v: float) -> str:
    """The shortest %G text of `v` that reads back as the same double, with a decimal
    point in its mantissa (the same rule as the C++ writer, so both write equal cards)."""
    for p in range(1, 18):
        s = f"{v:.{p}G}"
        if float(s) == v:
            break
    mantissa, e, exponent = s.partition("E")
    if "." not in mantissa:
        mantissa += ".0"
    return mantissa + e + exponent


def _real_card(fits, key: str, v: float, comment: str):
    """An 80-character card of a real value written exactly (astropy's own formatting
    truncates values longer than 20 characters)."""
    return fits.Card.fromstring(f"{key:<8}= {_real_text(v):>20} / {comment}"[:80])


# ---- validation of the dict ------------------------------------------------------------

def _int(name, v, lo=_INT32[0], hi=_INT32[1]) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Integral):
        raise ValueError(f"{name}: expected an integer, got {v!r}")
    v = int(v)
    if not lo <= v <= hi:
        raise ValueError(f"{name}: expected an integer in [{lo}, {hi}], got {v}")
    return v


def _real(name, v) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
        raise ValueError(f"{name}: expected a real number, got {v!r}")
    v = float(v)
    if not np.isfinite(v):
        raise ValueError(f"{name}: expected a finite number (FITS headers hold no NaN or inf), "
                         f"got {v}")
    return v


def _bool(name, v) -> bool:
    if not isinstance(v, (bool, np.bool_)):
        raise ValueError(f"{name}: expected True or False, got {v!r}")
    return bool(v)


def _choice(name, v, allowed) -> str:
    if not isinstance(v, str) or v not in allowed:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, allowed))}, got {v!r}")
    return v


def _text(name, v) -> str:
    if not isinstance(v, str):
        raise ValueError(f"{name}: expected a string, got {v!r}")
    if len(v) > 68 or any(not " " <= ch <= "~" for ch in v) or v != v.rstrip(" "):
        raise ValueError(f"{name}: expected at most 68 printable ASCII characters without trailing "
                         f"spaces (a FITS string keyword), got {v!r}")
    return v


def _array(name, v, shape, dtype, allow_none=False):
    """A C-contiguous finite real array of `shape` converted to `dtype`."""
    if v is None:
        if allow_none:
            return None
        raise ValueError(f"{name}: expected an array of shape {shape}, got None")
    return real_array(name, v, shape, dtype)


def _vector(name, v, dtype, length=None):
    a = np.asarray(v) if v is not None else None
    if a is None or a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name}: expected a non-empty 1-D array, got "
                         f"{'None' if a is None else f'shape {a.shape}'}")
    return _array(name, a, (len(a) if length is None else length,), dtype)


def _validated(cal) -> dict:
    """The dict checked and normalised (numpy arrays in their stored types)."""
    if not isinstance(cal, dict):
        raise ValueError(f"cal: expected a dict, got {type(cal).__name__}")
    seed = _choice("seed", cal.get("seed"), _SEEDS)
    expected = set(_COMMON_KEYS) | set(_SEED_KEYS[seed])
    optional = set(_OPTIONAL_KEYS[seed])
    missing, unknown = expected - set(cal), set(cal) - expected - optional
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing {sorted(missing)}")
        if unknown:
            parts.append(f"unexpected {sorted(unknown)}")
        raise ValueError(f"cal: for seed {seed!r} expected exactly the keys {sorted(expected)}"
                         + (f" (and optionally {sorted(optional)})" if optional else "") + "; "
                         + " and ".join(parts))
    c = {"seed": seed}
    dt = cal["dtype"]
    dt = np.dtype(dt).name if isinstance(dt, (type, np.dtype)) else dt
    c["dtype"] = _choice("dtype", dt, _DTYPES)
    n = c["n"] = _int("n", cal["n"], 2, 65536)
    c["pupil"] = _array("pupil", cal["pupil"], (n, n), np.float64)
    ms = cal["masks"]
    if not isinstance(ms, MaskSet):
        raise ValueError(f"masks: expected a fwfs_rt.MaskSet, got {type(ms).__name__}")
    if ms.N != n:
        raise ValueError(f"masks: expected masks on the {n} x {n} grid (n), got N = {ms.N}")
    _text("masks.name", ms.name)
    if ms.images is not None and len(ms.images) == 0:
        raise ValueError("masks.images: expected (k, 2) offsets with k >= 1, or None")
    c["masks"] = ms
    nsub = c["subapertures"] = _int("subapertures", cal["subapertures"], 1, 46339)
    grid = (nsub + 1) ** 2
    act = np.asarray(cal["active"])
    if act.ndim != 1 or act.size == 0 or act.dtype.kind not in "iu":
        raise ValueError(f"active: expected a non-empty 1-D integer array, got shape {act.shape} "
                         f"dtype {act.dtype}")
    if act.min() < 0 or act.max() >= grid:
        raise ValueError(f"active: indices must lie in [0, {grid}) ((subapertures + 1)^2), "
                         f"got [{act.min()}, {act.max()}]")
    if np.any(np.diff(act) <= 0):
        raise ValueError("active: expected strictly increasing indices (the command order)")
    c["active"] = act.astype(np.int32)
    c["influence"] = _choice("influence", cal["influence"], _INFLUENCES)
    c["coupling"] = _real("coupling", cal["coupling"])
    c["mirror_regularisation"] = _real("mirror_regularisation", cal["mirror_regularisation"])
    sh = cal["mirror_shift"]
    if not isinstance(sh, (tuple, list, np.ndarray)) or len(sh) != 2:
        raise ValueError(f"mirror_shift: expected (dy, dx) [grid pixels], got {sh!r}")
    sh = tuple(_real("mirror_shift", v) for v in sh)
    if max(abs(v) for v in sh) > _MAX_MIRROR_SHIFT:
        raise ValueError(f"mirror_shift: expected values of at most {_MAX_MIRROR_SHIFT:g} pixels, got {sh}")
    c["mirror_shift"] = sh
    fr = np.asarray(cal["frozen"] if cal["frozen"] is not None else [], dtype=np.int64)
    if fr.ndim != 1 or np.any(np.diff(fr) <= 0) or not np.isin(fr, act).all():
        raise ValueError(f"frozen: expected strictly increasing indices of active actuators, got {fr!r}")
    c["frozen"] = fr.astype(np.int32)
    c["background"] = _array("background", cal["background"], (n, n), np.float64, allow_none=True)
    c["flat"] = _array("flat", cal["flat"], (n, n), np.float64, allow_none=True)
    bp = cal["bad_pixels"]
    if bp is not None:
        bp = np.asarray(bp)
        if bp.shape != (n, n) or bp.dtype.kind not in "biu" or not np.isin(bp, (0, 1)).all():
            raise ValueError(f"bad_pixels: expected an ({n}, {n}) boolean map or None, got shape "
                             f"{bp.shape} dtype {bp.dtype}")
        bp = np.ascontiguousarray(bp, dtype=np.uint8)
    c["bad_pixels"] = bp
    na = len(act)
    if seed == "pcured":
        for ax in ("x", "y"):
            t = _vector(f"taps_{ax}", cal[f"taps_{ax}"], np.float64)
            if len(t) % 2 == 0:
                raise ValueError(f"taps_{ax}: expected an odd length, got {len(t)}")
            c[f"taps_{ax}"] = t
        rx = np.asarray(cal["reference_x"])
        if rx.ndim != 2 or rx.size == 0:
            raise ValueError(f"reference_x: expected a (rows, cols) map of the pupil box, got "
                             f"shape {rx.shape}")
        c["reference_x"] = _array("reference_x", rx, rx.shape, c["dtype"])
        c["reference_y"] = _array("reference_y", cal["reference_y"], rx.shape, c["dtype"])
        c["domains"] = _int("domains", cal["domains"], 1)
        w = c["row_width"] = _int("row_width", cal.get("row_width", -1), -1, nsub - 1)
        for ax in ("x", "y"):
            v = cal.get(f"row_{ax}")
            if w < 0:
                if v is not None:
                    raise ValueError(f"row_{ax}: expected None with the taps (row_width = -1)")
                c[f"row_{ax}"] = None
            else:
                c[f"row_{ax}"] = _vector(f"row_{ax}", v, np.float64)
    else:
        ref = _vector("reference", cal["reference"], c["dtype"])
        if seed == "mvm" and len(ref) != n * n:
            raise ValueError(f"reference: the full-frame MVM signal has n*n = {n * n} values, "
                             f"got {len(ref)}")
        c["reference"] = ref
        c["R"] = _array("R", cal["R"], (na, len(ref)), c["dtype"])
    for group, keys in (("options", [k for k, *_ in _OPTIONS]), ("fft", ["threads", "planner"])):
        d = cal[group]
        if not isinstance(d, dict) or set(d) != set(keys):
            got = sorted(d) if isinstance(d, dict) else type(d).__name__
            raise ValueError(f"{group}: expected a dict with exactly the keys {sorted(keys)}, "
                             f"got {got}")
    opt = {}
    for key, _, kind, _ in _OPTIONS:
        v = cal["options"][key]
        opt[key] = (_int if kind is int else _real if kind is float else _bool)(f"options.{key}", v)
    c["options"] = opt
    c["fft"] = {"threads": _int("fft.threads", cal["fft"]["threads"], 1),
                "planner": _choice("fft.planner", cal["fft"]["planner"], _PLANNERS)}
    return c


# ---- writing ---------------------------------------------------------------------------

def _primary(fits, c) -> "fits.PrimaryHDU":
    ms, seed = c["masks"], c["seed"]
    h = fits.Header()

    def put(key, value):
        if isinstance(value, float):
            h.append(_real_card(fits, key, value, _COMMENTS.get(key, "")))
        else:
            h[key] = (value, _COMMENTS[key])

    put("FWFSFMT", FORMAT)
    put("FWFSVER", VERSION)
    put("DTYPE", c["dtype"])
    put("SEED", seed)
    put("N", c["n"])
    put("NCHAN", ms.channels)
    put("NIMAGES", 0 if ms.images is None else len(ms.images))
    put("NSUB", c["subapertures"])
    put("NACT", len(c["active"]))
    if seed == "pcured":
        put("BOXROWS", c["reference_x"].shape[0])
        put("BOXCOLS", c["reference_x"].shape[1])
        put("NTAPSX", len(c["taps_x"]))
        put("NTAPSY", len(c["taps_y"]))
        put("DOMAINS", c["domains"])
        put("ROWWIDTH", c["row_width"])
        if c["row_width"] >= 0:
            put("NROWX", len(c["row_x"]))
            put("NROWY", len(c["row_y"]))
    else:
        put("SIGLEN", len(c["reference"]))
    put("MASKNAME", ms.name)
    put("HASSLX", ms.slope_x is not None)
    put("HASSLY", ms.slope_y is not None)
    put("HASBKG", c["background"] is not None)
    put("HASFLAT", c["flat"] is not None)
    put("HASBADPX", c["bad_pixels"] is not None)
    put("INFLUENC", c["influence"])
    put("COUPLING", c["coupling"])
    put("MIRREG", c["mirror_regularisation"])
    put("MIRSHFTY", c["mirror_shift"][0])
    put("MIRSHFTX", c["mirror_shift"][1])
    put("NFROZEN", len(c["frozen"]))
    put("FFTTHRDS", c["fft"]["threads"])
    put("FFTPLAN", c["fft"]["planner"])
    for key, kw, kind, comment in _OPTIONS:
        v = c["options"][key]
        if kind is float:
            h.append(_real_card(fits, kw, v, comment))
        else:
            h[kw] = (v, comment)
    return fits.PrimaryHDU(header=h)


def _image(fits, name, data, n=None):
    comment, bunit, _ = _HDUS[name]
    h = fits.Header()
    h["EXTNAME"] = (name, comment)
    if bunit:
        h["BUNIT"] = (bunit, "unit of the values")
    if name in ("MASK_RE", "MASK_IM"):
        # pixel (i, j) of a channel holds frequency (i - N//2, j - N//2) [focal pixels]
        h["ORDER"] = ("centred", "zero frequency at 0-based pixel N//2")
        for ax, ctype in ((1, "KX"), (2, "KY")):
            h[f"CTYPE{ax}"] = (ctype, "focal-plane frequency [focal pixels]")
            h.append(_real_card(fits, f"CRPIX{ax}", float(n // 2 + 1),
                                "1-based pixel of frequency 0"))
            h.append(_real_card(fits, f"CRVAL{ax}", 0.0, "frequency there [focal pixels]"))
            h.append(_real_card(fits, f"CDELT{ax}", 1.0, "frequency step [focal pixels]"))
        h["CTYPE3"] = ("CHANNEL", "mask channel")
        h.append(_real_card(fits, "CRPIX3", 1.0, "1-based plane of channel 0"))
        h.append(_real_card(fits, "CRVAL3", 0.0, "channel there"))
        h.append(_real_card(fits, "CDELT3", 1.0, "channel step"))
    return fits.ImageHDU(data=data, header=h)


def write_calibration(path, cal: dict, overwrite: bool = False) -> None:
    """Writes the calibration `cal` (see the module docstring) to the FITS file `path`.

    Every value is checked first (ValueError naming the key and the expected form);
    an existing `path` is replaced only with ``overwrite=True`` (else FileExistsError).
    R and the references are stored in ``cal["dtype"]``, the other arrays in float64
    (ACTIVE int32, BADPIX uint8); CHECKSUM and DATASUM are written on every HDU.
    """
    fits = _fits()
    path = os.fspath(path)
    c = _validated(cal)
    if not overwrite and os.path.exists(path):
        raise FileExistsError(f"path: {path!r} exists; pass overwrite=True to replace it")
    ms, n = c["masks"], c["n"]
    hdus = [_primary(fits, c), _image(fits, "PUPIL", c["pupil"])]
    hdus.append(_image(fits, "MASK_RE", np.stack([m.real for m in ms.masks]), n))
    hdus.append(_image(fits, "MASK_IM", np.stack([m.imag for m in ms.masks]), n))
    hdus.append(_image(fits, "WEIGHTS", np.ascontiguousarray(ms.weights, dtype=np.float64)))
    if ms.images is not None:
        hdus.append(_image(fits, "IMAGES", np.ascontiguousarray(ms.images, dtype=np.float64)))
    for name, v in (("SLOPE_X", ms.slope_x), ("SLOPE_Y", ms.slope_y)):
        if v is not None:
            hdus.append(_image(fits, name, np.ascontiguousarray(v, dtype=np.float64)))
    hdus.append(_image(fits, "ACTIVE", c["active"]))
    if len(c["frozen"]):
        hdus.append(_image(fits, "FROZEN", c["frozen"]))
    for name, key in (("BACKGRND", "background"), ("FLAT", "flat"), ("BADPIX", "bad_pixels")):
        if c[key] is not None:
            hdus.append(_image(fits, name, c[key]))
    if c["seed"] == "pcured":
        for name, key in (("TAPS_X", "taps_x"), ("TAPS_Y", "taps_y"), ("REF_X", "reference_x"),
                          ("REF_Y", "reference_y")):
            hdus.append(_image(fits, name, c[key]))
        if c["row_width"] >= 0:
            hdus.append(_image(fits, "ROW_X", c["row_x"]))
            hdus.append(_image(fits, "ROW_Y", c["row_y"]))
    else:
        hdus.append(_image(fits, "R", c["R"]))
        hdus.append(_image(fits, "REF", c["reference"]))
    tmp = f"{path}.{secrets.token_hex(6)}.tmp"
    try:
        fits.HDUList(hdus).writeto(tmp, checksum=True, output_verify="exception")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


# ---- reading ---------------------------------------------------------------------------

class _Refused(Exception):
    """What is wrong with the file (the caller adds the file's name)."""


def _keyword(h, where, key, kind, lo=_INT32[0], hi=_INT32[1]):
    """Keyword `key` of header `h` with the type `kind` (int in [lo, hi], float, bool,
    str, or a tuple of allowed strings)."""
    if key not in h:
        raise _Refused(f"{where}: keyword {key} is missing ({_COMMENTS.get(key, key)})")
    v = h[key]
    if kind is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _Refused(f"{where}: keyword {key}: expected an integer, got {v!r}")
        if not lo <= v <= hi:
            raise _Refused(f"{where}: keyword {key}: expected an integer in [{lo}, {hi}], got {v}")
    elif kind is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _Refused(f"{where}: keyword {key}: expected a real number, got {v!r}")
        v = float(v)
    elif kind is bool:
        if not isinstance(v, bool):
            raise _Refused(f"{where}: keyword {key}: expected T or F, got {v!r}")
    else:
        if not isinstance(v, str):
            raise _Refused(f"{where}: keyword {key}: expected a string, got {v!r}")
        if kind is not str and v not in kind:
            raise _Refused(f"{where}: keyword {key}: expected one of "
                           f"{', '.join(map(repr, kind))}, got {v!r}")
    return v


def _data(hdu, name, shape, etype, sizes):
    """The HDU's data checked against `shape` (numpy order) and `etype`, native order."""
    h = hdu.header
    want = _BITPIX[etype]
    if h.get("BITPIX") != want:
        raise _Refused(f"HDU {name}: expected BITPIX = {want}, got {h.get('BITPIX')}")
    if h.get("BSCALE", 1) != 1 or h.get("BZERO", 0) != 0:
        raise _Refused(f"HDU {name}: scaled data (BSCALE/BZERO) is not part of the format")
    d = hdu.data
    got = () if d is None else d.shape
    if got != tuple(shape):
        raise _Refused(f"HDU {name}: expected shape {tuple(shape)} {sizes}, got {got}")
    native = {"f8": np.float64, "i4": np.int32, "u1": np.uint8}.get(etype, etype)
    out = np.ascontiguousarray(d, dtype=native)
    if out.dtype.kind == "f":
        bad = np.flatnonzero(~np.isfinite(out.ravel()))
        if bad.size:
            raise _Refused(f"HDU {name}: value {bad[0]} (0-based, C order) is not finite (NaN or inf); "
                           f"expected finite values")
    return out


def _finite(v, where, key):
    if not np.isfinite(v):
        raise _Refused(f"{where}: keyword {key}: expected a finite number, got {v!r}")
    return v


def _ranged(h, where, key, ok, expected):
    """A real keyword that must be finite and satisfy `ok` (`expected` says what)."""
    v = _finite(_keyword(h, where, key, float), where, key)
    if not ok(v):
        raise _Refused(f"{where}: keyword {key}: expected {expected}, got {v!r}")
    return v


def _read(fits, path) -> dict:
    from astropy.utils.exceptions import AstropyWarning
    size = os.path.getsize(path)
    if size == 0 or size % _BLOCK:
        raise _Refused(f"truncated or not FITS: its size ({size} bytes) is not a whole number "
                       f"of {_BLOCK}-byte FITS records")
    # astropy reports damage (a short data unit, a bad card) as warnings: collect them and
    # refuse after the file is closed
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", AstropyWarning)
        try:
            with fits.open(path, mode="readonly", memmap=False, lazy_load_hdus=False,
                           do_not_scale_image_data=True) as hdul:
                cal = None if _damaged(caught) else _decode(fits, hdul)
        except (OSError, ValueError, TypeError, IndexError, KeyError) as e:
            raise _Refused(f"not a readable FITS file (truncated?): {e}") from None
    for w in caught:                                # others go on to the caller's filters
        if not issubclass(w.category, AstropyWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    damage = _damaged(caught)
    if damage:
        raise _Refused(f"not a readable FITS file (truncated?): {damage}")
    return cal


def _damaged(caught) -> str:
    from astropy.utils.exceptions import AstropyWarning
    for w in caught:
        if issubclass(w.category, AstropyWarning):
            return str(w.message)
    return ""


def _decode(fits, hdul) -> dict:
    h, P = hdul[0].header, "primary header"
    # the identity first, so that another FITS file is named as such
    fmt = _keyword(h, P, "FWFSFMT", str)
    if fmt != FORMAT:
        raise _Refused(f"{P}: keyword FWFSFMT: expected {FORMAT!r}, got {fmt!r}: not a "
                       f"calibration file")
    # every HDU's checksums, before anything else is believed
    names = {}
    for i, hdu in enumerate(hdul):
        name = "PRIMARY" if i == 0 else hdu.header.get("EXTNAME")
        label = f"HDU {i} ({name})" if name else f"HDU {i}"
        for key, verify, what in (("DATASUM", hdu.verify_datasum, "data checksum"),
                                  ("CHECKSUM", hdu.verify_checksum, "header and data checksum")):
            if key not in hdu.header:
                raise _Refused(f"{label}: keyword {key} is missing (the {what} is required)")
            if verify() != 1:
                raise _Refused(f"{label}: the {what} ({key}) does not match: the file was altered "
                               f"or damaged")
        if i == 0:
            if not isinstance(hdu, fits.PrimaryHDU) or hdu.header.get("NAXIS") != 0:
                raise _Refused("PRIMARY: expected a primary HDU without data (NAXIS = 0)")
            continue
        if not isinstance(hdu, fits.ImageHDU):
            raise _Refused(f"{label}: expected an image extension, got {type(hdu).__name__}")
        if not isinstance(name, str) or name not in _HDUS:
            raise _Refused(f"{label}: unknown EXTNAME {name!r}; expected one of {sorted(_HDUS)}")
        if name in names:
            raise _Refused(f"{label}: HDU {name} appears twice")
        names[name] = hdu
    ver = _keyword(h, P, "FWFSVER", int)
    if not OLDEST_VERSION <= ver <= VERSION:
        raise _Refused(f"{P}: keyword FWFSVER: this reader knows versions {OLDEST_VERSION} to "
                       f"{VERSION}, the file has version {ver}")
    dtype = _keyword(h, P, "DTYPE", _DTYPES)
    seed = _keyword(h, P, "SEED", _SEEDS)
    n = _keyword(h, P, "N", int, 2, 65536)
    nchan = _keyword(h, P, "NCHAN", int, 1)
    nimg = _keyword(h, P, "NIMAGES", int, 0)
    nsub = _keyword(h, P, "NSUB", int, 1, 46339)
    nact = _keyword(h, P, "NACT", int, 1, (nsub + 1) ** 2)
    nfrozen = _keyword(h, P, "NFROZEN", int, 0, nact) if ver >= 2 else 0     # version 1: none
    # the row-global operators (version 3; older files: the taps). A packed operator holds
    # at most each chord's n outputs times its 2 (2w + 1) n inputs
    row_width, nrow = -1, (0, 0)
    if seed == "pcured" and ver >= 3:
        row_width = _keyword(h, P, "ROWWIDTH", int, -1, nsub - 1)
        if row_width >= 0:
            dense = nsub ** 3 * 2 * (2 * row_width + 1)
            nrow = tuple(_keyword(h, P, k, int, 1, min(dense, 2 ** 63 - 1)) for k in ("NROWX", "NROWY"))
    # the HDUs this header calls for
    flags = {hdu: _keyword(h, P, kw, bool) for hdu, kw in _OPTIONAL.items()}
    if nimg == 0 and (flags["SLOPE_X"] or flags["SLOPE_Y"]):
        raise _Refused(f"{P}: HASSLX/HASSLY = T need NIMAGES >= 1")
    want = ["PUPIL", "MASK_RE", "MASK_IM", "WEIGHTS", "ACTIVE"] + (["IMAGES"] if nimg else [])
    want += ["FROZEN"] if nfrozen else []
    want += [hdu for hdu, on in flags.items() if on]
    want += ["TAPS_X", "TAPS_Y", "REF_X", "REF_Y"] if seed == "pcured" else ["R", "REF"]
    want += ["ROW_X", "ROW_Y"] if row_width >= 0 else []
    for name in want:
        if name not in names:
            why = f" ({_OPTIONAL[name]} = T)" if name in _OPTIONAL else \
                f" (NFROZEN = {nfrozen})" if name == "FROZEN" else \
                f" (ROWWIDTH = {row_width})" if name in ("ROW_X", "ROW_Y") else ""
            raise _Refused(f"missing HDU {name}{why}")
    extra = sorted(set(names) - set(want))
    if extra:
        raise _Refused(f"HDU {', '.join(extra)}: not part of a {seed!r} calibration with this "
                       f"primary header")
    cal = {"dtype": dtype, "n": n, "seed": seed}
    cal["pupil"] = _data(names["PUPIL"], "PUPIL", (n, n), "f8", "(N, N)")
    planes = []
    for part in ("MASK_RE", "MASK_IM"):
        order = names[part].header.get("ORDER")
        if order != "centred":
            raise _Refused(f"HDU {part}: keyword ORDER: expected 'centred', got {order!r}")
        planes.append(_data(names[part], part, (nchan, n, n), "f8", "(NCHAN, N, N)"))
    masks = []
    for re, im in zip(*planes):
        m = np.empty((n, n), np.complex128)
        m.real, m.imag = re, im                    # bit for bit, signed zeros included
        masks.append(m)
    weights = _data(names["WEIGHTS"], "WEIGHTS", (nchan,), "f8", "(NCHAN,)")
    images = _data(names["IMAGES"], "IMAGES", (nimg, 2), "f8", "(NIMAGES, 2)") if nimg else None
    slopes = {ax: (_data(names[f"SLOPE_{ax}"], f"SLOPE_{ax}", (nimg,), "f8", "(NIMAGES,)")
                   if flags[f"SLOPE_{ax}"] else None) for ax in "XY"}
    name = _keyword(h, P, "MASKNAME", str)
    try:
        cal["masks"] = MaskSet(tuple(masks), weights, name=name, images=images,
                               slope_x=slopes["X"], slope_y=slopes["Y"])
    except ValueError as e:
        raise _Refused(f"HDUs MASK_RE, MASK_IM, WEIGHTS: not a valid mask set: {e}") from None
    cal["subapertures"] = nsub
    act = _data(names["ACTIVE"], "ACTIVE", (nact,), "i4", "(NACT,)")
    if act.min() < 0 or act.max() >= (nsub + 1) ** 2 or np.any(np.diff(act) <= 0):
        raise _Refused(f"HDU ACTIVE: expected strictly increasing indices in [0, "
                       f"{(nsub + 1) ** 2}) ((NSUB + 1)^2)")
    cal["active"] = act.astype(np.int64)
    fr = np.zeros(0, np.int64)
    if nfrozen:
        fr = _data(names["FROZEN"], "FROZEN", (nfrozen,), "i4", "(NFROZEN,)").astype(np.int64)
        bad = np.flatnonzero(~np.isin(fr, act) | np.r_[False, np.diff(fr) <= 0])
        if bad.size:
            raise _Refused(f"HDU FROZEN: expected strictly increasing indices of active actuators "
                           f"(HDU ACTIVE), got {fr[bad[0]]} at {bad[0]}")
    cal["frozen"] = fr
    # every keyword is checked against the ranges fwfs::Pipeline and the C++ loader accept,
    # so that both readers refuse the same files, naming the keyword
    cal["influence"] = _keyword(h, P, "INFLUENC", _INFLUENCES)
    cal["coupling"] = _finite(_keyword(h, P, "COUPLING", float), P, "COUPLING")
    if cal["influence"] == "gaussian" and not 0 < cal["coupling"] < 1:
        raise _Refused(f"{P}: keyword COUPLING: expected a value in (0, 1) for the gaussian "
                       f"influence, got {cal['coupling']!r}")
    cal["mirror_regularisation"] = _ranged(h, P, "MIRREG", lambda x: x >= 0, "a value >= 0")
    cal["mirror_shift"] = tuple(_ranged(h, P, k, lambda x: abs(x) <= _MAX_MIRROR_SHIFT,
                                        f"a shift of at most {_MAX_MIRROR_SHIFT:g} pixels")
                                for k in ("MIRSHFTY", "MIRSHFTX")) if ver >= 2 else (0.0, 0.0)
    for hdu, key in (("BACKGRND", "background"), ("FLAT", "flat")):
        cal[key] = _data(names[hdu], hdu, (n, n), "f8", "(N, N)") if flags[hdu] else None
    bp = None
    if flags["BADPIX"]:
        bp = _data(names["BADPIX"], "BADPIX", (n, n), "u1", "(N, N)")
        if np.any(bp > 1):
            raise _Refused("HDU BADPIX: expected values 0 (good) and 1 (bad)")
        bp = bp.astype(bool)
    cal["bad_pixels"] = bp
    if seed == "pcured":
        rows = _keyword(h, P, "BOXROWS", int, 1)
        cols = _keyword(h, P, "BOXCOLS", int, 1)
        for ax in ("X", "Y"):
            nt = _keyword(h, P, f"NTAPS{ax}", int, 1)
            if nt % 2 == 0:
                raise _Refused(f"{P}: keyword NTAPS{ax}: expected an odd length, got {nt}")
            cal[f"taps_{ax.lower()}"] = _data(names[f"TAPS_{ax}"], f"TAPS_{ax}", (nt,), "f8",
                                              f"(NTAPS{ax},)")
        for ax in ("X", "Y"):
            cal[f"reference_{ax.lower()}"] = _data(names[f"REF_{ax}"], f"REF_{ax}", (rows, cols),
                                                   dtype, "(BOXROWS, BOXCOLS)")
        cal["domains"] = _keyword(h, P, "DOMAINS", int, 1)
        cal["row_width"] = row_width
        for ax, count in zip("XY", nrow):
            cal[f"row_{ax.lower()}"] = _data(names[f"ROW_{ax}"], f"ROW_{ax}", (count,), "f8", f"(NROW{ax},)") \
                if row_width >= 0 else None
    else:
        siglen = _keyword(h, P, "SIGLEN", int, 1)
        if seed == "mvm" and siglen != n * n:
            raise _Refused(f"{P}: keyword SIGLEN: the full-frame MVM signal has N*N = {n * n} "
                           f"values, got {siglen}")
        cal["R"] = _data(names["R"], "R", (nact, siglen), dtype, "(NACT, SIGLEN)")
        cal["reference"] = _data(names["REF"], "REF", (siglen,), dtype, "(SIGLEN,)")
    cal["options"] = _options(h, P, nact, n)
    cal["fft"] = {"threads": _keyword(h, P, "FFTTHRDS", int, 1, _MAX_FFT_THREADS),
                  "planner": _keyword(h, P, "FFTPLAN", _PLANNERS)}
    return cal


def _options(h, P, nact, n) -> dict:
    """The pipeline options, each in the range the C++ loader accepts."""
    int_max = _INT32[1]
    non_negative = lambda x: x >= 0                          # noqa: E731
    fraction = lambda x: 0 <= x <= 1                         # noqa: E731
    reals = {"alpha": (lambda x: True, ""), "prior": (non_negative, "a weight >= 0"),
             "gain": (non_negative, "a gain >= 0"), "leak": (fraction, "a leak in [0, 1]"),
             "clip": (non_negative, "a stroke >= 0 (0: no clipping)"),
             "saturation": (non_negative, "a level >= 0 (0: none)"),
             "max_saturated": (fraction, "a fraction in [0, 1]"),
             "lock_factor": (lambda x: x == 0 or x > 1, "0 (off) or a factor > 1")}
    ints = {"iterations": (0, _MAX_ITERATIONS), "telemetry": (1, int_max), "lock_frames": (1, int_max),
            "lock_memory": (1, int_max)}
    opt = {}
    for key, kw, kind, _ in _OPTIONS:
        if kind is float:
            ok, what = reals[key]
            opt[key] = _ranged(h, P, kw, ok, what)
        elif kind is int:
            opt[key] = _keyword(h, P, kw, int, *ints[key])
        else:
            opt[key] = _keyword(h, P, kw, kind)
    # the ring is allocated when the pipeline is built: bound it as the C++ loader does
    per_record = (nact + (n * n if opt["telemetry_frames"] else 0)) * 4 + 128
    if opt["telemetry"] > _MAX_TELEMETRY_BYTES // per_record:
        raise _Refused(f"{P}: keyword TELEMTRY: {opt['telemetry']} records of {per_record} bytes exceed "
                       f"the telemetry ring's limit of {_MAX_TELEMETRY_BYTES >> 20} MiB; expected at most "
                       f"{_MAX_TELEMETRY_BYTES // per_record} records")
    return opt


def read_calibration(path) -> dict:
    """The calibration in the FITS file `path` (the dict of the module docstring).

    Refuses, with a ValueError naming the file and what is wrong, a file that is not
    FITS or is truncated, an HDU whose CHECKSUM or DATASUM is missing or does not
    match, a wrong FWFSFMT or FWFSVER, a missing, unknown or repeated HDU, and an array
    whose shape or type does not match the primary header's sizes. A missing file
    raises FileNotFoundError.
    """
    fits = _fits()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"path: no calibration file {path!r}")
    try:
        return _read(fits, path)
    except _Refused as e:
        raise ValueError(f"calibration file {path!r}: {e}") from None
