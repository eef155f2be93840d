"""Sizes at every boundary: every method of every extension class of ``fwfs_rt._core``,
called directly with wrong sizes, wrong dtypes, wrong layouts and non-arrays, raises a
``ValueError`` that names the argument -- never a crash, and no output is written.

The cases run in a child process (this file run as a script): an unchecked argument
that writes out of bounds can abort the interpreter (a 8 x 8 frame given to a 16 x 16
sensor's NOPE once did), and the parent then reports the case that was running.
``SPECS`` lists the arguments of every method; the class list and the method list are
read from the extension itself, so a new class or method without an entry fails
``test_every_method_has_a_spec``.

Why every case must raise: the bindings' one check (``checked<T>`` in
cpp/src/bindings.cpp) demands exactly the object's own shape, its dtype in native byte
order, C order, alignment and (for outputs) writeability; each mutation below breaks
exactly one of these on exactly one argument, the others staying valid (the valid call
itself is run first and must succeed, so the rejection is the mutation's doing).
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np
import pytest

N, D = 16, 6         # a small grid: every case is cheap
ITER = 3             # NOPE iterations (history's first dimension)
SENTINEL = 7.0       # the value outputs hold before a call that must not write them


@dataclass
class A:
    """An array argument placeholder: `shape`, `dtype`; `out`: written by the call;
    `free`: dimensions the object does not fix (the argument sets them); `sets_size`:
    the array defines the object's size (a pupil: only non-square is wrong);
    `convert`: the binding copies it with conversion (only shape is checked)."""
    name: str
    shape: tuple
    dtype: type
    out: bool = False
    free: tuple = ()
    sets_size: bool = False
    convert: bool = False
    optional: bool = False
    valid: object = None          # the valid value when ones will not do (a pupil)


@dataclass
class Count:
    """A count argument: must be >= 1 (and bounded)."""
    name: str
    value: int = 2


@dataclass
class Spec:
    args: list                     # positional arguments (A / Count placeholders anywhere inside)
    kind: str = "method"           # "method", "init"
    extra: dict = field(default_factory=dict)


def _objects():
    """Valid objects of every extension class and the values their specs need."""
    import fwfs_rt
    from fwfs_rt import _core
    from fwfs_rt.reconstructors import PCuReD

    pupil = fwfs_rt.disc_pupil(N, D)
    ms = fwfs_rt.masks.pyramid(N, offset=N // 4)
    o = {"_pupil": pupil}
    for t, suf in ((np.float32, "F32"), (np.float64, "F64")):
        sensor = fwfs_rt.Sensor(pupil, ms, dtype=np.dtype(t).name)
        dm = fwfs_rt.FriedDM(D, pupil, dtype=np.dtype(t).name)
        dm_core = dm._core
        o["Sensor" + suf] = sensor._core
        o["Geometry" + suf] = sensor.geometry_core(t)
        o["FriedDM" + suf] = dm_core
        o["Nope" + suf] = getattr(_core, "Nope" + suf)(sensor._core, ITER, 3.0, "steepest", 1.0, 0.0, 0.0,
                                                       False, [])
        mvm = getattr(_core, "MVM" + suf)(N, "full-frame", None)
        na = dm_core.actuators
        mvm.set_reconstructor(np.zeros((na, N * N), t), np.zeros(N * N, t))
        o["MVM" + suf] = mvm
        o["CommandNope" + suf] = getattr(_core, "CommandNope" + suf)(dm_core, sensor._core, 1, 0.1, ITER)
        o["FineNope" + suf] = getattr(_core, "FineNope" + suf)(dm_core, sensor._core, 1, 0.1, ITER)
        fine = fwfs_rt.disc_pupil(2 * N, 2 * D)               # the sub-pixel model's 2x fine points
        fdm = fwfs_rt.FriedDM(D, fine, dtype=np.dtype(t).name)
        o["_fine_pupil"], o["_fine_dm" + suf] = fine, fdm
        o["SubpixelNope" + suf] = getattr(_core, "SubpixelNope" + suf)(fdm._core, sensor._core, 2, fine.astype(t),
                                                                       0.1, ITER)
        o["Pipeline" + suf] = fwfs_rt.Pipeline(sensor, fwfs_rt.FriedDM(D, pupil), iterations=ITER,
                                               dtype=np.dtype(t).name)._core
        o["Fft" + suf] = getattr(_core, "Fft" + suf)(N)
        o["FftwBest" + suf] = getattr(_core, "FftwBest" + suf)(N, "estimate")
        o["_sensor" + suf], o["_dm" + suf] = sensor, dm
    pc = PCuReD(o["_sensorF32"], fwfs_rt.FriedDM(D, pupil), taps="derived")
    o["_pcured_args"] = (pc.n, [int(v) for v in pc._valid.ravel()], [int(v) for v in pc._grid_index],
                         list(pc.taps_x), list(pc.taps_y), 1)
    for suf in ("F32", "F64"):
        o["PCuReD" + suf] = getattr(_core, "PCuReD" + suf)(*o["_pcured_args"])
    p = fwfs_rt.Pipeline(o["_sensorF32"], fwfs_rt.FriedDM(D, pupil), iterations=ITER)
    o["_pipeline_dict"] = p._core_form(p._cal)
    o["MaskSpec"] = _core.pyramid(N, N / 4)
    return o


def _specs(o):
    """SPECS: class name -> method name -> Spec (needs the objects for the sizes)."""
    from fwfs_rt import _core

    specs = {"MaskSpec": {}}
    for t, suf in ((np.float32, "F32"), (np.float64, "F64")):
        sq = (N, N)
        na = o["FriedDM" + suf].actuators
        g = o["Geometry" + suf]
        box = (g.rows, g.cols)
        masks = [A("masks", sq, np.complex128) for _ in range(o["Sensor" + suf].channels)]
        specs["Sensor" + suf] = {
            "__init__": Spec([A("pupil", sq, t, sets_size=True, valid=o["_pupil"]), masks,
                              [1.0 / len(masks)] * len(masks), A("pixel_weights", sq, t, optional=True),
                              1, "estimate", "", True], kind="init"),
            "intensity": Spec([A("phi", sq, t), A("out", sq, t, out=True)]),
            "derivative": Spec([A("phi", sq, t), A("h", sq, t), A("out", sq, t, out=True)]),
            "adjoint": Spec([A("phi", sq, t), A("r", sq, t), A("out", sq, t, out=True)]),
            "time_fft_calls": Spec([Count("calls"), 1, 1]),
        }
        ms = o["_sensor" + suf]._masks
        specs["Geometry" + suf] = {
            "__init__": Spec([A("pupil", sq, t, sets_size=True, valid=o["_pupil"]), [tuple(v) for v in ms.images],
                              list(ms.slope_x), list(ms.slope_y)], kind="init"),
            "slopes": Spec([A("frame", sq, t), A("sx", box, t, out=True), A("sy", box, t, out=True)]),
        }
        nope = [A("frame", sq, t), A("phi0", sq, t, optional=True), A("out", sq, t, out=True),
                A("history", (ITER, N, N), t, out=True, optional=True)]
        specs["Nope" + suf] = {
            "__init__": Spec([o["Sensor" + suf], ITER, 3.0, "steepest", 1.0, 0.0, 0.0, False,
                              [(A("bands", sq, np.float64), 1.0)]], kind="init"),
            "reconstruct": Spec(nope),
            "time_calls": Spec([A("frame", sq, t), Count("calls")]),
            "reset": Spec([]),
        }
        cn = [A("frame", sq, t), A("phi0", (na,), t, optional=True), A("out", (na,), t, out=True),
              A("history", (ITER, na), t, out=True, optional=True)]
        specs["CommandNope" + suf] = {
            "__init__": Spec([o["FriedDM" + suf], o["Sensor" + suf], 1, 0.1, ITER], kind="init"),
            "reconstruct": Spec(cn),
            "time_calls": Spec([A("frame", sq, t), Count("calls")]),
            "reset": Spec([]),
            "set_prior_centre": Spec([A("c0", (na,), t)]),
            "frame": Spec([A("commands", (na,), t), A("out", sq, t, out=True)]),
        }
        specs["FineNope" + suf] = specs["CommandNope" + suf]   # the same interface (fine_model.hpp)
        fdm = o["_fine_dm" + suf]
        nf = fdm.actuators
        fsq = (2 * N, 2 * N)
        specs["SubpixelNope" + suf] = {
            "__init__": Spec([fdm._core, o["Sensor" + suf], 2, A("fine_pupil", fsq, t, valid=o["_fine_pupil"]),
                              0.1, ITER], kind="init"),
            "reconstruct": Spec([A("frame", sq, t), A("phi0", (nf,), t, optional=True), A("out", (nf,), t, out=True),
                                 A("history", (ITER, nf), t, out=True, optional=True)]),
            "time_calls": Spec([A("frame", sq, t), Count("calls")]),
            "reset": Spec([]),
            "set_prior_centre": Spec([A("c0", (nf,), t)]),
            "frame": Spec([A("commands", (nf,), t), A("out", sq, t, out=True)]),
            "derivative": Spec([A("commands", (nf,), t), A("h", (nf,), t), A("out", sq, t, out=True)]),
            "adjoint": Spec([A("commands", (nf,), t), A("r", sq, t), A("out", (nf,), t, out=True)]),
        }
        specs["FriedDM" + suf] = {
            "__init__": Spec([D, A("pupil", sq, t, sets_size=True, valid=o["_pupil"]), "bilinear", None, 1e-6, []], kind="init"),
            "phase": Spec([A("commands", (na,), t), A("out", sq, t, out=True)]),
            "fit": Spec([A("phase", sq, t), A("out", (na,), t, out=True)]),
            "time_calls": Spec([Count("calls"), True]),
            "laplacian_triplets": Spec([]),
        }
        L = N * N
        specs["MVM" + suf] = {
            "__init__": Spec([N, "full-frame", None], kind="init"),
            "signal": Spec([A("frame", sq, t), A("out", (L,), t, out=True)]),
            "set_reconstructor": Spec([A("R", (na, L), t, free=(0,)), A("reference", (L,), t)]),
            "reconstruct": Spec([A("frame", sq, t), A("out", (na,), t, out=True)]),
            "time_calls": Spec([A("frame", sq, t), Count("calls")]),
        }
        pa = o["_pcured_args"]
        pn = pa[0]
        npc = len(pa[2])
        specs["PCuReD" + suf] = {
            "__init__": Spec(list(pa), kind="init"),
            "reconstruct": Spec([A("sx", (pn, pn), t), A("sy", (pn, pn), t), A("out", (npc,), t, out=True)]),
            "time_calls": Spec([A("sx", (pn, pn), t), A("sy", (pn, pn), t), Count("calls")]),
            # the width (axis 3, 2w + 1 chords) is wx's own: free there; wy must match it
            "set_row_operators": Spec([A("wx", (pn, pn, 2, 3, pn), np.float64, free=(3,)),
                                       A("wy", (pn, pn, 2, 3, pn), np.float64)]),
        }
        pd = dict(o["_pipeline_dict"])
        pd["pupil"] = A("pupil", sq, np.float64, convert=True, valid=o["_pupil"])
        pd["R"] = A("R", np.shape(o["_pipeline_dict"]["R"]), t, convert=True)
        pd["reference"] = A("reference", np.shape(o["_pipeline_dict"]["reference"]), t, convert=True)
        pd["masks"] = [A("masks", sq, np.complex128) for _ in pd["masks"]]
        npl = o["Pipeline" + suf].actuators
        specs["Pipeline" + suf] = {
            "__init__": Spec([pd], kind="init"),
            "process": Spec([A("frame", sq, t), A("out", (npl,), t, out=True)]),
            "time_calls": Spec([A("frame", sq, t), Count("calls")]),
            "offer": Spec([pd]),
            "collect": Spec([]),
            "reset": Spec([]),
            "set_commands": Spec([A("commands", (npl,), t)]),
            "last_record": Spec([]),
            "set_controller": Spec([0.3, 0.0, 0.0]),
            "drain_telemetry": Spec([-1]),
            "time_frames": Spec([A("frames", (2, N, N), t, free=(0,))]),
        }
        specs["FftwBest" + suf] = {
            "__init__": Spec([N, "estimate"], kind="init"),
            "time_calls": Spec([Count("calls"), 1, 1]),
        }
        specs["Fft" + suf] = {
            "__init__": Spec([N], kind="init"),
            "forward": Spec([1]),
            "backward": Spec([1]),
            "time_calls": Spec([Count("calls"), 1, 1]),
        }
    specs["_module"] = {
        "deep_pyramid": Spec([N, 4.0, A("d", (N, N), np.complex128)]),
        "custom": Spec([N, [A("masks", (N, N), np.complex128)], [1.0]]),
    }
    assert set(specs) - {"_module"} == set(extension_classes(_core)), "specs out of date"
    return specs


def extension_classes(core):
    return {n: v for n, v in vars(core).items() if isinstance(v, type) and v.__module__ == core.__name__}


def extension_methods(cls):
    """Public methods (and __init__) a class defines; properties excluded."""
    out = set()
    for name in dir(cls):
        if name.startswith("_") and name != "__init__":
            continue
        attr = inspect.getattr_static(cls, name)
        if isinstance(attr, property) or not callable(getattr(cls, name)):
            continue
        if name == "__init__" and type(attr).__name__ == "wrapper_descriptor":   # no constructor bound
            continue
        out.add(name)
    return out


# ---- building calls ---------------------------------------------------------------------
def _valid(a: A):
    if a.valid is not None:
        return np.array(a.valid, dtype=a.dtype)
    return np.full(a.shape, SENTINEL if a.out else 1.0, dtype=a.dtype)


def _build(tree, replace=None, made=None):
    """The arguments with every placeholder made valid (the one `replace` targets gets
    the value replace[1]); `made` collects id(placeholder) -> value."""
    made = {} if made is None else made
    if isinstance(tree, (A, Count)):
        if replace is not None and tree is replace[0]:
            v = replace[1]
        else:
            v = _valid(tree) if isinstance(tree, A) else tree.value
        made[id(tree)] = v
        return v
    if isinstance(tree, list):
        return [_build(v, replace, made) for v in tree]
    if isinstance(tree, tuple):
        return tuple(_build(v, replace, made) for v in tree)
    if isinstance(tree, dict):
        return {k: _build(v, replace, made) for k, v in tree.items()}
    return tree


def _placeholders(tree):
    if isinstance(tree, (A, Count)):
        yield tree
    elif isinstance(tree, (list, tuple)):
        for v in tree:
            yield from _placeholders(v)
    elif isinstance(tree, dict):
        for v in tree.values():
            yield from _placeholders(v)


def _noncontiguous(shape, dtype):
    big = np.ones(tuple(shape[:-1]) + (2 * shape[-1],), dtype) if shape else np.ones(2, dtype)
    return big[..., ::2]


def _unaligned(shape, dtype):
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = np.zeros(n + 1, np.uint8)[1:]
    return raw.view(dtype).reshape(shape)


def mutations(a):
    """(label, value) pairs, each wrong in one way for placeholder `a`."""
    if isinstance(a, Count):
        return [("zero", 0), ("negative", -1), ("huge", 10 ** 9)]
    out = []
    shapes = set()
    if a.sets_size:
        shapes |= {(a.shape[0], a.shape[1] + 1), (a.shape[0],), a.shape + (1,), (1, 1)}
    else:
        for k in range(len(a.shape)):
            if k in a.free:
                continue
            for d in (-1, +1):
                s = list(a.shape)
                s[k] = max(0, s[k] + d)
                shapes.add(tuple(s))
            s = list(a.shape)
            s[k] = max(1, s[k] // 2)          # the reported crash: a half-size frame
            shapes.add(tuple(s))
        shapes |= {a.shape + (1,), a.shape[1:] if len(a.shape) > 1 else (), (0,) * len(a.shape)}
    shapes.discard(a.shape)
    for s in sorted(shapes):
        out.append((f"shape {s}", np.ones(s, a.dtype)))
    if a.convert:
        return out
    others = [np.float32, np.float64, np.int32, np.complex128, np.complex64, np.bool_]
    for t in others:
        if np.dtype(t) != np.dtype(a.dtype):
            out.append((f"dtype {np.dtype(t).name}", np.ones(a.shape, t)))
    if np.dtype(a.dtype).itemsize > 1:
        out.append(("byte-swapped", np.ones(a.shape, np.dtype(a.dtype).newbyteorder())))
    if len(a.shape) >= 1 and a.shape[-1] > 1:
        out.append(("strided", _noncontiguous(a.shape, a.dtype)))
    if len(a.shape) == 2 and min(a.shape) > 1:
        out.append(("fortran order", np.asfortranarray(np.ones(a.shape, a.dtype))))
    if np.dtype(a.dtype).itemsize > 1 and int(np.prod(a.shape)) > 0:
        out.append(("unaligned", _unaligned(a.shape, a.dtype)))
    out.append(("a list", np.ones(a.shape).tolist()))
    if not a.optional:
        out.append(("None", None))
    if a.out:
        ro = np.full(a.shape, SENTINEL, a.dtype)
        ro.flags.writeable = False
        out.append(("read-only", ro))
    return out


def _call(objs, cls_name, meth, spec, args):
    from fwfs_rt import _core

    if cls_name == "_module":
        return getattr(_core, meth)(*args)
    if spec.kind == "init":
        return getattr(_core, cls_name)(*args)
    return getattr(objs[cls_name], meth)(*args)


def run_cases(only=None):
    """Runs every case; returns the list of failures (strings). Each case is announced
    on stderr first, so that a crash names it."""
    objs = _objects()
    specs = _specs(objs)
    failures, count = [], 0
    for cls_name, methods in specs.items():
        for meth, spec in methods.items():
            if only and cls_name not in only:
                continue
            tag = f"{cls_name}.{meth}"
            print(f"valid {tag}", file=sys.stderr, flush=True)
            try:
                _call(objs, cls_name, meth, spec, _build(spec.args))
            except Exception as e:  # noqa: BLE001 - reported as a failure of the spec
                failures.append(f"{tag}: the valid call raised {type(e).__name__}: {e}")
                continue
            for ph in list(_placeholders(spec.args)):
                for label, value in mutations(ph):
                    count += 1
                    print(f"case {tag} {ph.name} {label}", file=sys.stderr, flush=True)
                    made = {}
                    args = _build(spec.args, (ph, value), made)
                    outs = [made[id(p)] for p in _placeholders(spec.args)
                            if isinstance(p, A) and p.out and p is not ph]
                    try:
                        _call(objs, cls_name, meth, spec, args)
                    except ValueError as e:
                        named = [w.strip() for w in str(e).split(":")[0].split(",")]
                        if ph.name not in named:    # "name: ..." or "R, reference: ..." 
                            failures.append(f"{tag} {ph.name} {label}: message does not start with "
                                            f"the argument: {e}")
                    except Exception as e:  # noqa: BLE001
                        failures.append(f"{tag} {ph.name} {label}: {type(e).__name__} (not ValueError): {e}")
                    else:
                        failures.append(f"{tag} {ph.name} {label}: accepted")
                    for x in outs:
                        if isinstance(x, np.ndarray) and not (x == SENTINEL).all():
                            failures.append(f"{tag} {ph.name} {label}: an output was written")
    return failures, count


# ---- the tests ------------------------------------------------------------------------------
def test_every_method_has_a_spec():
    """A class or method added to the extension without an entry in SPECS fails here."""
    from fwfs_rt import _core

    specs = _specs(_objects())
    for name, cls in extension_classes(_core).items():
        assert extension_methods(cls) == set(specs[name]), (name, extension_methods(cls) ^ set(specs[name]))
    module_array_functions = {"deep_pyramid", "custom"}   # the module functions that take arrays
    assert set(specs["_module"]) == module_array_functions


def test_every_method_refuses_every_wrong_array_without_crashing():
    proc = subprocess.run([sys.executable, __file__], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONFAULTHANDLER": "1"})
    last = [ln for ln in proc.stderr.splitlines() if ln.startswith(("case ", "valid "))][-1:]
    assert proc.returncode == 0, f"child died (rc {proc.returncode}) during {last}: {proc.stderr[-3000:]}"
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["cases"] > 1000       # every method, every argument, ~10 mutations each
    assert report["failures"] == [], "\n".join(report["failures"])


if __name__ == "__main__":
    fails, n = run_cases(sys.argv[1:] or None)
    print(json.dumps({"cases": n, "failures": fails}))
