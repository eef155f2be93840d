"""Mixed-radix Stockham FFTs written in Taichi, for the fused sensor and NOPE kernels
(no `from __future__ import annotations` here: Taichi reads the annotations).

Conventions. The forward transform is X[k] = sum_j x[j] exp(-2 pi i j k / n) (numpy's
``fft``), the backward one the unnormalised x[j] = sum_k X[k] exp(+2 pi i j k / n)
(n times numpy's ``ifft``); a 2-D transform is the 1-D one along the rows, then along the
columns (separable: the order does not change the result). Complex arrays live in flat
real Taichi arrays, real and imaginary parts
interleaved; an n x n "plane" P of such an array holds element (i, j) at the real index
2 (P n^2 + i n + j) (its "base" is 2 P n^2). The functions below take plane bases.

Algorithm: Stockham autosort, decimation in frequency, mixed radix. With
n = p_0 p_1 ... p_(S-1), stage g (radix p = p_g, stride s = p_0 ... p_(g-1),
m = n / (s p)) maps a line x to y by

    y[k + s (p q + t)] = w^(q t) sum_(r < p) x[k + s (q + r m)] exp(-2 pi i r t / p),
    w = exp(-2 pi i / (n / s)),   q < m, k < s, t < p,

alternating between two buffers; after the last stage the line is in natural order (no
bit reversal). Radices 2, 3, 4 and 5 have their own butterflies, 8, 16 and 20 are
4 x 2, 4 x 4 and 4 x 5 butterflies with constant inner twiddles (n = 128: 16 x 8;
n = 160: 20 x 8), and every other prime p has a generic O(p^2) butterfly, so any n >= 1
is transformed. The twiddles w^(q t) and the generic butterflies' roots are tabulated in
double at plan time and stored in the transform's dtype; the backward transform uses
their conjugates (the factor `cs` = +1 forward, -1 backward, on every imaginary part of
a constant).

Use: `transform2d` is serial (the sensor and NOPE kernels are one serial task, see
``taichi_kernels.sensor``) and holds the only call of `lines`: Taichi inlines every
ti.func at each call, and the butterflies are most of a kernel's compilation time. The
column pass takes blocks of COL_BLOCK adjacent columns, with the columns innermost, so
that each butterfly reads and writes whole cache lines.
"""

import math

import numpy as np

from . import import_taichi, init, timed_first_call

ti = import_taichi()

#: Columns per block of the column pass (innermost loop).
COL_BLOCK = 32
#: Rows per block of the row pass (innermost loop: each stage's twiddles are loaded once
#: per block).
ROW_BLOCK = 8
#: Radices with their own butterfly (8, 16, 20 = 4 x 2, 4 x 4, 4 x 5); other primes use
#: the generic one.
FIXED_RADICES = (20, 16, 8, 5, 4, 3, 2)


def radices(n: int) -> list:
    """The stage radices of a length-n transform: the fewest stages of the radices with
    their own butterfly (FIXED_RADICES), ties broken towards larger radices (smaller
    sum of 1/p: fewer passes over the data per butterfly's work), largest first; then
    every other prime factor once per multiplicity (generic butterfly)."""
    if n < 1:
        raise ValueError(f"n: a transform length must be >= 1, got {n}")
    smooth, other = 1, []
    m = n
    for p in (2, 3, 5):
        while m % p == 0:
            m //= p
            smooth *= p
    p = 7
    while m > 1:
        while m % p == 0:
            other.append(p)
            m //= p
        p += 2

    best = {1: (0, 0.0, ())}

    def search(k):
        if k not in best:
            cands = [(search(k // r)[0] + 1, search(k // r)[1] + 1.0 / r, (r,) + search(k // r)[2])
                     for r in FIXED_RADICES if k % r == 0]
            best[k] = min(cands, key=lambda c: (c[0], c[1]))
        return best[k]

    return sorted(search(smooth)[2], reverse=True) + other


class FftPlan:
    """The tables of a length-n transform in a dtype.

    `stages` (int32): the stage count, then per stage radix p, stride s, m = n / (s p),
    the offset of its twiddles and of its roots (complex entries of `twiddles`).
    `twiddles` (real, interleaved complex): per stage w^(q t) for q < m, 1 <= t < p at
    q (p - 1) + t - 1, then, for a radix without its own butterfly, the roots
    exp(-2 pi i j / p), j < p. Kernels read both from flat arrays at given offsets.
    """

    def __init__(self, n: int, dtype):
        self.n = int(n)
        self.dtype = np.dtype(dtype)
        self.radices = radices(self.n)
        rows, table = [], []
        s, length = 1, self.n
        for p in self.radices:
            m = length // p
            toff = len(table)
            q, t = np.meshgrid(np.arange(m), np.arange(1, p), indexing="ij")
            table.extend(np.exp(-2j * np.pi * ((q * t) % length).ravel() / length))
            roff = len(table)
            if p not in FIXED_RADICES:
                table.extend(np.exp(-2j * np.pi * np.arange(p) / p))
            rows.append((p, s, m, toff, roff))
            s *= p
            length = m
        self.stages = np.concatenate([[len(rows)], np.asarray(rows, np.int64).reshape(-1)]).astype(np.int32)
        tw = np.asarray(table if table else [0j], np.complex128)
        self.twiddles = np.ascontiguousarray(np.stack([tw.real, tw.imag], -1).ravel(), self.dtype)

    @property
    def description(self) -> str:
        return f"Taichi Stockham FFT, n={self.n}: radix " + " x ".join(map(str, self.radices or [1]))


# ---- butterflies: DFTs of static size P on vectors (xr, xi) ---------------------------

@ti.func
def _rot(dt: ti.template(), ar, ai, k: ti.template(), P: ti.template(), cs):
    """(ar + i ai) exp(-2 pi i k / P) (conjugated root when cs = -1); the roots 1, -1, -i
    and i exactly, without multiplications."""
    c0 = ti.static(math.cos(2 * math.pi * k / P))
    s0 = ti.static(math.sin(2 * math.pi * k / P))
    rr, ri = ar, ai
    if ti.static(abs(s0) < 1e-12):
        if ti.static(c0 < 0):
            rr, ri = -ar, -ai
    elif ti.static(abs(c0) < 1e-12):
        if ti.static(s0 > 0):  # exp(-i pi/2) = -i (cs = -1: +i)
            rr, ri = cs * ai, -cs * ar
        else:
            rr, ri = -cs * ai, cs * ar
    else:
        c, s = ti.cast(c0, dt), ti.cast(s0, dt)
        rr, ri = ar * c + cs * s * ai, ai * c - cs * s * ar
    return rr, ri


@ti.func
def _dft_small(P: ti.template(), dt: ti.template(), xr, xi, cs):
    """DFT of size P in (2, 3, 4, 5): y_t = sum_r x_r exp(-2 pi i r t / P) (cs = -1: +i)."""
    yr, yi = xr, xi
    if ti.static(P == 2):
        yr = ti.Vector([xr[0] + xr[1], xr[0] - xr[1]])
        yi = ti.Vector([xi[0] + xi[1], xi[0] - xi[1]])
    elif ti.static(P == 4):
        t0r, t0i = xr[0] + xr[2], xi[0] + xi[2]
        t1r, t1i = xr[0] - xr[2], xi[0] - xi[2]
        t2r, t2i = xr[1] + xr[3], xi[1] + xi[3]
        # -i (x1 - x3) forward, +i backward
        t3r, t3i = cs * (xi[1] - xi[3]), -cs * (xr[1] - xr[3])
        yr = ti.Vector([t0r + t2r, t1r + t3r, t0r - t2r, t1r - t3r])
        yi = ti.Vector([t0i + t2i, t1i + t3i, t0i - t2i, t1i - t3i])
    elif ti.static(P == 3):
        h = ti.cast(ti.static(math.sqrt(3.0) / 2), dt) * cs
        sr, si = xr[1] + xr[2], xi[1] + xi[2]
        mr, mi = xr[0] - ti.cast(0.5, dt) * sr, xi[0] - ti.cast(0.5, dt) * si
        # y1,2 = m -/+ i (sqrt(3)/2) (x1 - x2) forward
        dr, di = h * (xr[1] - xr[2]), h * (xi[1] - xi[2])
        yr = ti.Vector([xr[0] + sr, mr + di, mr - di])
        yi = ti.Vector([xi[0] + si, mi - dr, mi + dr])
    elif ti.static(P == 5):
        c1 = ti.cast(ti.static(math.cos(2 * math.pi / 5)), dt)
        c2 = ti.cast(ti.static(math.cos(4 * math.pi / 5)), dt)
        s1 = ti.cast(ti.static(math.sin(2 * math.pi / 5)), dt) * cs
        s2 = ti.cast(ti.static(math.sin(4 * math.pi / 5)), dt) * cs
        b1r, b1i = xr[1] + xr[4], xi[1] + xi[4]
        b2r, b2i = xr[2] + xr[3], xi[2] + xi[3]
        d1r, d1i = xr[1] - xr[4], xi[1] - xi[4]
        d2r, d2i = xr[2] - xr[3], xi[2] - xi[3]
        e1r, e1i = xr[0] + c1 * b1r + c2 * b2r, xi[0] + c1 * b1i + c2 * b2i
        e2r, e2i = xr[0] + c2 * b1r + c1 * b2r, xi[0] + c2 * b1i + c1 * b2i
        # y_t = e -/+ i f: f1 = s1 d1 + s2 d2, f2 = s2 d1 - s1 d2
        f1r, f1i = s1 * d1r + s2 * d2r, s1 * d1i + s2 * d2i
        f2r, f2i = s2 * d1r - s1 * d2r, s2 * d1i - s1 * d2i
        yr = ti.Vector([xr[0] + b1r + b2r, e1r + f1i, e2r + f2i, e2r - f2i, e1r - f1i])
        yi = ti.Vector([xi[0] + b1i + b2i, e1i - f1r, e2i - f2r, e2i + f2r, e1i + f1r])
    return yr, yi


@ti.func
def _dft(P: ti.template(), dt: ti.template(), xr, xi, cs):
    """DFT of static size P. P = P1 P2 with P1 = 4, P2 in (2, 4, 5) for 8, 16 and 20: with
    r = P2 r1 + r2 and t = t1 + P1 t2, y_t = sum_r2 exp(-2 pi i r2 t2 / P2)
    [exp(-2 pi i r2 t1 / P) sum_r1 x_(P2 r1 + r2) exp(-2 pi i r1 t1 / P1)]."""
    yr, yi = xr, xi
    if ti.static(P in (2, 3, 4, 5)):
        yr, yi = _dft_small(P, dt, xr, xi, cs)
    else:
        P1 = ti.static(4)
        P2 = ti.static(P // 4)
        inner = [_dft_small(P1, dt, ti.Vector([xr[P2 * r1 + r2] for r1 in ti.static(range(P1))]),
                            ti.Vector([xi[P2 * r1 + r2] for r1 in ti.static(range(P1))]), cs)
                 for r2 in ti.static(range(P2))]
        tw = [[_rot(dt, inner[r2][0][t1], inner[r2][1][t1], r2 * t1, P, cs) for t1 in ti.static(range(P1))]
              for r2 in ti.static(range(P2))]
        outer = [_dft_small(P2, dt, ti.Vector([tw[r2][t1][0] for r2 in ti.static(range(P2))]),
                            ti.Vector([tw[r2][t1][1] for r2 in ti.static(range(P2))]), cs)
                 for t1 in ti.static(range(P1))]
        yr = ti.Vector([outer[t % P1][0][t // P1] for t in ti.static(range(P))])
        yi = ti.Vector([outer[t % P1][1][t // P1] for t in ti.static(range(P))])
    return yr, yi


# ---- stages --------------------------------------------------------------------------

@ti.func
def _stage(P: ti.template(), dt: ti.template(), Z: ti.template(), src, dst, es, bs, b0, b1, s, m, toff, cs):
    """One radix-P stage over the lines b0 <= b < b1: element e of line b at real index
    base + 2 (e es + b bs) of planes src (read) and dst (written); its twiddles from the
    real index toff of Z."""
    for q in range(m):
        wr = ti.Vector([Z[toff + 2 * (q * (P - 1) + t)] for t in ti.static(range(P - 1))])
        wi = ti.Vector([cs * Z[toff + 2 * (q * (P - 1) + t) + 1] for t in ti.static(range(P - 1))])
        istep = 2 * es * s * m  # between inputs r and r + 1
        ostep = 2 * es * s      # between outputs t and t + 1
        for k in range(s):
            ie = src + 2 * es * (k + s * q)
            oe = dst + 2 * es * (k + s * P * q)
            for b in range(b0, b1):
                i0 = ie + 2 * b * bs
                o0 = oe + 2 * b * bs
                xr = ti.Vector([Z[i0 + r * istep] for r in ti.static(range(P))])
                xi = ti.Vector([Z[i0 + r * istep + 1] for r in ti.static(range(P))])
                yr, yi = _dft(P, dt, xr, xi, cs)
                Z[o0] = yr[0]
                Z[o0 + 1] = yi[0]
                if m == 1:  # the last stage: q = 0, every twiddle is 1
                    for t in ti.static(range(1, P)):
                        Z[o0 + t * ostep] = yr[t]
                        Z[o0 + t * ostep + 1] = yi[t]
                else:
                    for t in ti.static(range(1, P)):
                        Z[o0 + t * ostep] = yr[t] * wr[t - 1] - yi[t] * wi[t - 1]
                        Z[o0 + t * ostep + 1] = yr[t] * wi[t - 1] + yi[t] * wr[t - 1]


@ti.func
def _stage_generic(dt: ti.template(), Z: ti.template(), src, dst, es, bs, b0, b1, p, s, m, toff, roff, cs):
    """One stage of any radix p (direct O(p^2) butterfly with tabulated roots)."""
    istep = 2 * es * s * m
    ostep = 2 * es * s
    for q in range(m):
        for k in range(s):
            for b in range(b0, b1):
                i0 = src + 2 * es * (k + s * q) + 2 * b * bs
                o0 = dst + 2 * es * (k + s * p * q) + 2 * b * bs
                for t in range(p):
                    ar = ti.cast(0, dt)
                    ai = ti.cast(0, dt)
                    for r in range(p):
                        j = roff + 2 * ((r * t) % p)
                        cr, ci = Z[j], cs * Z[j + 1]
                        xr, xi = Z[i0 + r * istep], Z[i0 + r * istep + 1]
                        ar += xr * cr - xi * ci
                        ai += xr * ci + xi * cr
                    if t > 0:
                        j = toff + 2 * (q * (p - 1) + t - 1)
                        cr, ci = Z[j], cs * Z[j + 1]
                        ar, ai = ar * cr - ai * ci, ar * ci + ai * cr
                    Z[o0 + t * ostep] = ar
                    Z[o0 + t * ostep + 1] = ai


@ti.func
def lines(dt: ti.template(), Z: ti.template(), I: ti.template(), so, to, n, src, dst, tmp, es, bs, b0, b1, cs):
    """Length-n transforms of the lines b0 <= b < b1 (element stride es, line stride bs,
    in complex entries) from plane src into plane dst, with plane tmp as the second
    buffer (plane bases: real indices into Z). src may equal dst (in place); tmp must
    differ from both. The plan: I[so] stages, rows of 5 from I[so + 1]; its twiddles
    from Z[to]. Serial: call it from inside a loop."""
    nst = I[so] if n > 1 else 0
    a = src
    for g in range(nst):
        # the buffers alternate so that the last stage writes dst (in place: tmp first,
        # and a final copy when the stage count is odd)
        b = dst
        if src == dst:
            if g % 2 == 0:
                b = tmp
        elif (nst - 1 - g) % 2 == 1:
            b = tmp
        row = so + 1 + 5 * g
        p, s, m = I[row], I[row + 1], I[row + 2]
        toff, roff = to + 2 * I[row + 3], to + 2 * I[row + 4]
        if p == 16:
            _stage(16, dt, Z, a, b, es, bs, b0, b1, s, m, toff, cs)
        elif p == 20:
            _stage(20, dt, Z, a, b, es, bs, b0, b1, s, m, toff, cs)
        elif p == 8:
            _stage(8, dt, Z, a, b, es, bs, b0, b1, s, m, toff, cs)
        elif p == 4:
            _stage(4, dt, Z, a, b, es, bs, b0, b1, s, m, toff, cs)
        elif p == 2:
            _stage(2, dt, Z, a, b, es, bs, b0, b1, s, m, toff, cs)
        elif p == 3:
            _stage(3, dt, Z, a, b, es, bs, b0, b1, s, m, toff, cs)
        elif p == 5:
            _stage(5, dt, Z, a, b, es, bs, b0, b1, s, m, toff, cs)
        else:
            _stage_generic(dt, Z, a, b, es, bs, b0, b1, p, s, m, toff, roff, cs)
        a = b
    if a != dst:  # in place with an odd stage count, or n = 1 out of place
        for e in range(n):
            for b in range(b0, b1):
                i = 2 * (e * es + b * bs)
                Z[dst + i] = Z[a + i]
                Z[dst + i + 1] = Z[a + i + 1]


@ti.func
def transform2d(dt: ti.template(), Z: ti.template(), I: ti.template(), so, to, n, src, dst, tmp, rows_first, r0, r1,
                zero_rest, cs):
    """2-D transform of an n x n plane, src -> dst (src may equal dst), tmp the second
    buffer: a pass along the rows r0 <= i < r1 only and a pass along all columns.

    rows_first = 1: rows, then columns; the rows outside r0..r1 are taken as zero (a field
    supported on those rows) and set to 0 in dst when zero_rest = 1 (else left as they
    are). rows_first = 0: columns (src -> dst), then rows r0..r1 in place: the other rows
    of the result are not computed (a result needed on those rows only).

    The plan's tables at I[so] and Z[to] (see `lines`). Serial, and the only caller of
    `lines`: a kernel that calls transform2d once (in a loop over its transforms)
    compiles the butterflies once."""
    for ps in range(2):
        rows_pass = 1 if (ps == 0) == (rows_first != 0) else 0
        a = src if ps == 0 else dst
        nl = (r1 - r0 + ROW_BLOCK - 1) // ROW_BLOCK if rows_pass else (n + COL_BLOCK - 1) // COL_BLOCK
        for l in range(nl):
            # rows: elements contiguous (es = 1), a block of ROW_BLOCK lines n apart;
            # columns: a block of COL_BLOCK adjacent lines (bs = 1), elements n apart
            es, bs, b0, b1 = n, 1, l * COL_BLOCK, ti.min(n, (l + 1) * COL_BLOCK)
            if rows_pass:
                es, bs, b0, b1 = 1, n, r0 + l * ROW_BLOCK, ti.min(r1, r0 + (l + 1) * ROW_BLOCK)
            lines(dt, Z, I, so, to, n, a, dst, tmp, es, bs, b0, b1, cs)
        if rows_pass and zero_rest:
            for i in range(n):
                if i < r0 or i >= r1:
                    for j in range(2 * n):
                        Z[dst + 2 * i * n + j] = ti.cast(0, dt)


# ---- a stand-alone 2-D transform (tests, benchmarks) ---------------------------------

@ti.kernel
def _fft2_kernel(dt: ti.template(), Z: ti.types.ndarray(ndim=1), I: ti.types.ndarray(ndim=1),
                 xr: ti.types.ndarray(ndim=2), xi: ti.types.ndarray(ndim=2), yr: ti.types.ndarray(ndim=2),
                 yi: ti.types.ndarray(ndim=2), cs: ti.f64, rows_first: ti.i32, r0: ti.i32, r1: ti.i32):
    """y = the 2-D transform of x (Z: planes 0 input, 1 output, 2 second buffer, then the
    twiddles; I: the stage table)."""
    n = xr.shape[0]
    ti.loop_config(serialize=True)
    for _ in range(1):
        for i, j in ti.ndrange(n, n):
            Z[2 * (i * n + j)] = xr[i, j]
            Z[2 * (i * n + j) + 1] = xi[i, j]
        transform2d(dt, Z, I, 0, 6 * n * n, n, 0, 2 * n * n, 4 * n * n, rows_first, r0, r1, 1, ti.cast(cs, dt))
        for i, j in ti.ndrange(n, n):
            yr[i, j] = Z[2 * n * n + 2 * (i * n + j)]
            yi[i, j] = Z[2 * n * n + 2 * (i * n + j) + 1]


class Fft2:
    """2-D transforms of n x n numpy arrays with the Taichi FFT (for tests and
    benchmarks; the sensor and NOPE kernels call `transform2d` directly)."""

    def __init__(self, n: int, dtype="float64"):
        init()
        self.plan = FftPlan(n, dtype)
        self.n, self.dtype = int(n), self.plan.dtype
        self._dt = ti.f32 if self.dtype == np.float32 else ti.f64
        z = np.concatenate([np.zeros(6 * self.n * self.n, self.dtype), self.plan.twiddles])
        self._z = ti.ndarray(self._dt, z.shape)
        self._z.from_numpy(z)
        self._i = ti.ndarray(ti.i32, self.plan.stages.shape)
        self._i.from_numpy(self.plan.stages)

    @property
    def description(self) -> str:
        return self.plan.description

    def _run(self, x, sign, rows_first=1, rows_from=0, rows_to=None):
        x = np.asarray(x)
        if x.shape != (self.n, self.n):
            raise ValueError(f"x: expected shape ({self.n}, {self.n}), got {x.shape}")
        xr = np.ascontiguousarray(x.real, self.dtype)
        xi = np.ascontiguousarray(x.imag if np.iscomplexobj(x) else np.zeros_like(xr), self.dtype)
        yr, yi = np.empty_like(xr), np.empty_like(xr)
        timed_first_call(f"fft2 stand-alone ({self.dtype.name})", _fft2_kernel, self._dt, self._z, self._i,
                         xr, xi, yr, yi, float(sign), int(rows_first), int(rows_from),
                         self.n if rows_to is None else int(rows_to))
        return yr + 1j * yi

    def forward(self, x):
        """numpy.fft.fft2(x)."""
        return self._run(x, 1.0)

    def backward(self, x):
        """n^2 numpy.fft.ifft2(x) (unnormalised)."""
        return self._run(x, -1.0)

    def forward_rows(self, x, r0, r1):
        """The forward transform of x with its rows outside r0 <= i < r1 taken as zero
        (the pruned transform of a field supported on those rows)."""
        return self._run(x, 1.0, 1, r0, r1)

    def backward_rows(self, x, r0, r1):
        """The backward transform of x on the rows r0 <= i < r1 only (columns first; the
        other rows of the result are not computed and returned as 0)."""
        y = self._run(x, -1.0, 0, r0, r1)
        y[:r0] = 0
        y[r1:] = 0
        return y
