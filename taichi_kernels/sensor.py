"""The sensor model in Taichi kernels (``fwfs_rt.Sensor(..., backend="taichi")``).

Same operators and conventions as ``cpp/include/fwfs/sensor.hpp``: u = chi exp(-i phi),
A_c = F^-1(M_c . F(u)), I = sum_c w_c |A_c|^2, I'h = sum_c w_c 2 Re(conj(A_c) T_c(-i h u)),
I'^* r = sum_c w_c 2 Re(i conj(u) T_c^*(A_c W r)). Pointwise work runs in Taichi kernels
(``ops.py``); the FFTs are numpy's (pocketfft), handed complex arrays assembled from the
kernels' real and imaginary parts.
"""

from __future__ import annotations

import numpy as np

from . import init, ops, timed_first_call


class TaichiSensorCore:
    """The interface of fwfs_rt._core.SensorF32/F64, implemented with Taichi kernels."""

    def __init__(self, pupil, masks, weights, pixel_weights, dtype, threads: int = 1):
        init(threads)
        self.dtype = np.dtype(dtype)
        self.cdtype = np.complex64 if self.dtype == np.float32 else np.complex128
        self.n = pupil.shape[0]
        self.chi = np.ascontiguousarray(pupil, self.dtype)
        self.masks = [(np.ascontiguousarray(m.real, self.dtype), np.ascontiguousarray(m.imag, self.dtype))
                      for m in masks]
        self.weights = [float(w) for w in weights]
        self.channels = len(self.masks)
        self.pixel_weights = (np.ones_like(self.chi) if pixel_weights is None
                              else np.ascontiguousarray(pixel_weights, self.dtype))
        shape = self.chi.shape
        new = lambda: np.zeros(shape, self.dtype)  # noqa: E731
        self.ur, self.ui = new(), new()
        self.fields = [(new(), new()) for _ in self.masks]
        self.tr, self.ti, self.sr, self.si = new(), new(), new(), new()
        self.fft_description = "numpy.fft (pocketfft) between Taichi kernels"
        self.scalar = lambda v: np.array([v], self.dtype)  # noqa: E731  (kernel scalars)
        self.fft_may_allocate = True

    def _split(self, c, re, im):
        re[...] = c.real
        im[...] = c.imag

    def _fft(self, re, im, inverse=False):
        z = (re + 1j * im).astype(self.cdtype)
        return np.fft.ifft2(z) if inverse else np.fft.fft2(z)

    def set_phase(self, phi):
        timed_first_call("pupil_field", ops.pupil_field, self.chi, phi, self.ur, self.ui)
        self._split(self._fft(self.ur, self.ui), self.sr, self.si)
        for (mr, mi), (ar, ai) in zip(self.masks, self.fields):
            timed_first_call("complex_product", ops.complex_product, mr, mi, self.sr, self.si, self.tr, self.ti, 0)
            self._split(self._fft(self.tr, self.ti, inverse=True), ar, ai)

    def _intensity(self, out):
        for c, ((ar, ai), w) in enumerate(zip(self.fields, self.weights)):
            # w |a|^2 = w Re(conj(a) a)
            timed_first_call("add_real_conj_product", ops.add_real_conj_product,
                             ar, ai, ar, ai, self.scalar(w), out, int(c == 0))

    def intensity(self, phi, out):
        self.set_phase(phi)
        self._intensity(out)

    def _derivative(self, h, out):
        timed_first_call("times_minus_i_h", ops.times_minus_i_h, h, self.ur, self.ui, self.tr, self.ti)
        V = self._fft(self.tr, self.ti)
        vr, vi = np.ascontiguousarray(V.real, self.dtype), np.ascontiguousarray(V.imag, self.dtype)
        for c, ((mr, mi), (ar, ai), w) in enumerate(zip(self.masks, self.fields, self.weights)):
            ops.complex_product(mr, mi, vr, vi, self.tr, self.ti, 0)
            self._split(self._fft(self.tr, self.ti, inverse=True), self.sr, self.si)
            timed_first_call("add_real_conj_product", ops.add_real_conj_product,
                             ar, ai, self.sr, self.si, self.scalar(2.0 * w), out, int(c == 0))

    def derivative(self, phi, h, out):
        self.set_phase(phi)
        self._derivative(h, out)

    def _adjoint(self, r, out, weighted=True):
        rw = np.ascontiguousarray(r * self.pixel_weights if weighted else r, self.dtype)
        acc = np.zeros(self.chi.shape, self.cdtype)
        for (mr, mi), (ar, ai), w in zip(self.masks, self.fields, self.weights):
            timed_first_call("field_times_residual", ops.field_times_residual, ar, ai, rw, self.tr, self.ti)
            self._split(self._fft(self.tr, self.ti), self.sr, self.si)
            ops.complex_product(mr, mi, self.sr, self.si, self.tr, self.ti, 1)
            acc += w * (self.tr + 1j * self.ti)
        z = np.fft.ifft2(acc)
        self._split(z, self.sr, self.si)
        timed_first_call("adjoint_output", ops.adjoint_output, self.ur, self.ui, self.sr, self.si, out)

    def adjoint(self, phi, r, out):
        self.set_phase(phi)
        self._adjoint(r, out)
