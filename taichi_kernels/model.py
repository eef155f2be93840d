"""The forward-model protocol of the Taichi NOPE (``taichi_kernels.nope``): the Taichi
mirror of the model interface of ``Nope<Model>`` in the C++ core.

NOPE minimises ||s - F(x)||_W^2 over the unknowns x (flat, `unknowns` entries) given a
frame s (flat, `data_size` entries). A model provides:

Python side (attributes of the model object, e.g. ``TaichiSensorCore``):

* ``dtype``: numpy float32 or float64; ``unknowns``, ``data_size``: the lengths of x, s;
* ``support``: int32 flat indices of the entries of x the iteration updates (the model
  reads only these entries of x and h);
* ``kind``: a ``@ti.data_oriented`` object shared by every model of its class and dtype
  (the ti.funcs below; ``kind.dt`` its Taichi dtype), passed to kernels as a
  ``ti.template()``: kernels are compiled once per kind, not per model (the sensor has
  one kind per dtype and set of FFT butterflies, i.e. per N's radices);
* ``arrays``: ``(mr, mi)``, the model's data in two flat Taichi ndarrays, a real one
  (elements of its dtype, or SIMD vectors of it, as the sensor's) and one of int32
  (sizes and offsets in it): kernels take them as two arguments (Taichi sets every array
  argument, or argpack member, anew at each launch, about 10 us each);
* ``steps(method)``: how many steps each method below takes (0 for FILTER_GRID: the
  model has no phase grid, the band variant is refused);
* ``grid_shape``: the (n, n) grid of x for the band variant (None without one).

Taichi side (``@ti.func`` methods of ``kind``, each taking the model's arrays (mr, mi)
first). A method runs as steps j = 0, 1, ..., steps(method) - 1, one call each, in
order; after each call the caller runs ``kind.transform(mr, mi)``, which performs the
transform (if any) the step left pending. Every transform of a kernel thus goes through
one call site of the FFT code, whose inlined butterflies would otherwise be compiled
once per call. Vectors live in the caller's flat arrays U (x-sized ones) and D (s-sized
ones), each given by its offset (U[xo + i] is x_i):

* ``set_point(mr, mi, j, U, xo)``: evaluate F and F' at x = U[xo:] from now on;
* ``forward(mr, mi, j, D, do)``: D[do:] = F(x) (for a model's own operators; NOPE does
  not call it);
* ``residual(mr, mi, j, D, fo, ro) -> f64``: D[ro:] = W (s - F(x)), s = D[fo:]; the
  steps' return values sum to ||s - F(x)||_W^2;
* ``adjoint_on_support(mr, mi, j, D, ro, U, go)``: U[go:] = F'(x)^* D[ro:] on the
  support (D[ro:] already weighted; the other entries of U[go:] are left as they are);
* ``derivative(mr, mi, j, U, ho, D, do) -> f64``: D[do:] = F'(x) U[ho:]; the steps'
  return values sum to ||F'(x) h||_W^2;
* ``filter_grid(mr, mi, j, U, go, H, fo)``: U[go:] <- support . Re F^-1(H[fo:] .
  F(U[go:])) on the model's grid (H[fo:]: a real filter in FFT order with the 1/n^2 of
  F^-1 folded in); a model without a grid defines it empty and has 0 steps of it;
* ``transform(mr, mi)``: run the pending transform and clear it.

A model may hold a quadratic prior in its residual rows, gradient and curvature; the
iteration is then the regularised one, unchanged.
"""

import numpy as np

# Methods of a model, as they appear in a kernel's schedule (column 0; column 1 is the
# step j). Codes below 100 are the model's, from 100 on the caller's own steps.
SET_POINT = 1
FORWARD = 2
RESIDUAL = 3
ADJOINT = 4
DERIVATIVE = 5
FILTER_GRID = 6


def check(model) -> None:
    """ValueError unless `model` carries the protocol's Python side."""
    for name in ("dtype", "unknowns", "data_size", "support", "kind", "arrays", "steps", "grid_shape"):
        if not hasattr(model, name):
            raise ValueError(f"model: {type(model).__name__} has no {name!r} (see taichi_kernels.model)")
    for name in ("set_point", "residual", "adjoint_on_support", "derivative", "filter_grid", "transform"):
        if not callable(getattr(model.kind, name, None)):
            raise ValueError(f"model: its kind has no ti.func {name!r} (see taichi_kernels.model)")
    sup = np.asarray(model.support)
    if sup.size and (sup.min() < 0 or sup.max() >= model.unknowns):
        raise ValueError("model: its support has an index outside its unknowns")
