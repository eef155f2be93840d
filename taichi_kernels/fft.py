"""Mixed-radix Stockham FFTs written in Taichi on SIMD vectors, for the fused sensor and
NOPE kernels (no `from __future__ import annotations` here: Taichi reads the annotations).

Conventions. The forward transform is X[k] = sum_j x[j] exp(-2 pi i j k / n) (numpy's
``fft``), the backward one the unnormalised x[j] = sum_k X[k] exp(+2 pi i j k / n)
(n times numpy's ``ifft``).

Layout. Complex n x n arrays ("planes") live in a Taichi ndarray whose elements are
vectors of L lanes of the dtype (``lanes``: 16 float32 or 8 float64, one 64-byte SIMD
register; Taichi is started with ``real_matrix_scalarize=False``, so that a vector
element is loaded, computed on and stored as one SIMD value). A row of a plane is
R = ceil(n / L) vectors ("blocks" of L adjacent columns); element (i, j) of the plane
with base P (a vector index) has its real part in lane j % L of vector P + 2 (i R + j // L)
and its imaginary part in the same lane of the next vector. A plane has R L >= n rows
(the rows and lanes past n are padding, kept zero), 2 R^2 L vectors (``plane_vectors``).

Why. Taichi's CPU back end reloads an ndarray's data pointer after every store to it (it
cannot prove that the store leaves the kernel's argument buffer alone), so a loop that
stores to an ndarray is never auto-vectorised; explicit vector elements are the only way
to SIMD. A transform along the columns (element index i, the row) then runs on L columns
at once, one block per vector; a transform along the rows cannot (its elements are lanes
of one vector), so the rows are transposed and transformed as columns.

2-D transform (`transform2d`): dst = F2(src)^T, F2 the 2-D DFT, as a column pass (along
i, every block of src), a transpose in L x L tiles, and a column pass again. The result is
transposed: a field x gives its spectrum transposed, F2(x)^T, and a transposed spectrum
Y^T gives F2(Y^T)^T = F2(Y) in natural order (F2 commutes with the transpose), so the
sensor keeps its spectra (and masks) transposed and never transposes back. Pruned
transforms: src zero outside the column blocks a1 <= b < b1 (a field on the pupil's
columns) transforms only those in the first pass (the other tiles of the transpose are
zero); dst needed only on the column blocks a2 <= b < b2 (a result needed on the pupil)
computes only those in the second pass (and only their tiles in the transpose).

Algorithm of a column pass: Stockham autosort, decimation in frequency, mixed radix. With
n = p_0 p_1 ... p_(S-1), stage g (radix p = p_g, stride s = p_0 ... p_(g-1),
m = n / (s p)) maps a line x to y by

    y[k + s (p q + t)] = w^(q t) sum_(r < p) x[k + s (q + r m)] exp(-2 pi i r t / p),
    w = exp(-2 pi i / (n / s)),   q < m, k < s, t < p,

alternating between two buffers; after the last stage the line is in natural order (no
bit reversal). Radices 2, 3, 4 and 5 have their own butterflies, 8, 16 and 20 are
4 x 2, 4 x 4 and 4 x 5 butterflies with constant inner twiddles (n = 128: 16 x 8;
n = 160: 20 x 8), and every other prime p has a generic O(p^2) butterfly, so any n >= 1
is transformed. The twiddles w^(q t) and the generic butterflies' roots are tabulated in
double at plan time and stored in the transform's dtype, each broadcast to a whole
vector; the backward transform uses their conjugates (the factor `cs` = +1 forward, -1
backward, on every imaginary part of a constant).

Use: `transform2d` is serial (the sensor and NOPE kernels are one serial task, see
``taichi_kernels.sensor``) and holds the only call of `column_pass`: Taichi inlines every
ti.func at each call, and the butterflies are most of a kernel's compilation time.
"""

import math

import numpy as np

from . import import_taichi, init, timed_first_call

ti = import_taichi()

#: Radices with their own butterfly (8, 16, 20 = 4 x 2, 4 x 4, 4 x 5); other primes use
#: the generic one.
FIXED_RADICES = (20, 16, 8, 5, 4, 3, 2)
#: Bytes of one vector element (one AVX-512 register).
VECTOR_BYTES = 64


def lanes(dtype) -> int:
    """Lanes L of the vector elements for a dtype (16 float32, 8 float64)."""
    return VECTOR_BYTES // np.dtype(dtype).itemsize


def blocks(n: int, L: int) -> int:
    """Vectors per row of an n x n plane, R = ceil(n / L)."""
    return (int(n) + L - 1) // L


def plane_vectors(n: int, L: int) -> int:
    """Vectors of one plane: R L rows of R blocks, real and imaginary vectors."""
    R = blocks(n, L)
    return 2 * R * L * R


def to_plane(x, L: int, dtype) -> np.ndarray:
    """A complex (n, n) array as the vectors of a plane, shape (plane_vectors, L)."""
    x = np.asarray(x)
    n = x.shape[0]
    R = blocks(n, L)
    full = np.zeros((R * L, R * L), np.complex128)
    full[:n, :n] = x
    out = np.empty((R * L, R, 2, L), dtype)
    out[:, :, 0, :] = full.real.reshape(R * L, R, L)
    out[:, :, 1, :] = full.imag.reshape(R * L, R, L)
    return out.reshape(-1, L)


def from_plane(v, n: int) -> np.ndarray:
    """The complex (n, n) array held by the vectors of a plane (inverse of `to_plane`)."""
    L = v.shape[-1]
    R = blocks(n, L)
    v = np.asarray(v).reshape(R * L, R, 2, L)
    return (v[:, :, 0, :] + 1j * v[:, :, 1, :]).reshape(R * L, R * L)[:n, :n]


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
    the offset of its twiddles and of its roots (complex entries of the table).
    `twiddles` (complex table): per stage w^(q t) for q < m, 1 <= t < p at
    q (p - 1) + t - 1, then, for a radix without its own butterfly, the roots
    exp(-2 pi i j / p), j < p. `vectors()`: the table as kernels read it, entry e's real
    and imaginary parts broadcast to the vectors 2 e and 2 e + 1.
    """

    def __init__(self, n: int, dtype):
        self.n = int(n)
        self.dtype = np.dtype(dtype)
        self.lanes = lanes(self.dtype)
        self.blocks = blocks(self.n, self.lanes)
        self.plane_vectors = plane_vectors(self.n, self.lanes)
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
        self.twiddles = np.asarray(table if table else [0j], np.complex128)

    def vectors(self) -> np.ndarray:
        """The twiddle table broadcast to vectors, shape (2 entries, lanes), the dtype."""
        re_im = np.stack([self.twiddles.real, self.twiddles.imag], -1).reshape(-1, 1)
        return np.ascontiguousarray(np.broadcast_to(re_im, (re_im.shape[0], self.lanes)), self.dtype)

    @property
    def description(self) -> str:
        return (f"Taichi Stockham FFT, n={self.n}: radix " + " x ".join(map(str, self.radices or [1]))
                + f", {self.lanes}-lane vectors")


# ---- butterflies: DFTs of static size P on lists of vectors (xr, xi) ------------------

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
        rr, ri = ar * c + (cs * s) * ai, ai * c - (cs * s) * ar
    return rr, ri


@ti.func
def _dft_small(P: ti.template(), dt: ti.template(), xr: ti.template(), xi: ti.template(), cs):
    """DFT of size P in (2, 3, 4, 5): y_t = sum_r x_r exp(-2 pi i r t / P) (cs = -1: +i);
    xr, xi and the results: lists of P vectors."""
    if ti.static(P == 2):
        return [xr[0] + xr[1], xr[0] - xr[1]], [xi[0] + xi[1], xi[0] - xi[1]]
    elif ti.static(P == 4):
        t0r, t0i = xr[0] + xr[2], xi[0] + xi[2]
        t1r, t1i = xr[0] - xr[2], xi[0] - xi[2]
        t2r, t2i = xr[1] + xr[3], xi[1] + xi[3]
        # -i (x1 - x3) forward, +i backward
        t3r, t3i = cs * (xi[1] - xi[3]), -cs * (xr[1] - xr[3])
        return [t0r + t2r, t1r + t3r, t0r - t2r, t1r - t3r], [t0i + t2i, t1i + t3i, t0i - t2i, t1i - t3i]
    elif ti.static(P == 3):
        h = ti.cast(ti.static(math.sqrt(3.0) / 2), dt) * cs
        sr, si = xr[1] + xr[2], xi[1] + xi[2]
        mr, mi = xr[0] - ti.cast(0.5, dt) * sr, xi[0] - ti.cast(0.5, dt) * si
        # y1,2 = m -/+ i (sqrt(3)/2) (x1 - x2) forward
        dr, di = h * (xr[1] - xr[2]), h * (xi[1] - xi[2])
        return [xr[0] + sr, mr + di, mr - di], [xi[0] + si, mi - dr, mi + dr]
    else:  # P == 5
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
        return ([xr[0] + b1r + b2r, e1r + f1i, e2r + f2i, e2r - f2i, e1r - f1i],
                [xi[0] + b1i + b2i, e1i - f1r, e2i - f2r, e2i + f2r, e1i + f1r])


@ti.func
def _dft(P: ti.template(), dt: ti.template(), xr: ti.template(), xi: ti.template(), cs):
    """DFT of static size P. P = P1 P2 with P1 = 4, P2 in (2, 4, 5) for 8, 16 and 20: with
    r = P2 r1 + r2 and t = t1 + P1 t2, y_t = sum_r2 exp(-2 pi i r2 t2 / P2)
    [exp(-2 pi i r2 t1 / P) sum_r1 x_(P2 r1 + r2) exp(-2 pi i r1 t1 / P1)]."""
    if ti.static(P in (2, 3, 4, 5)):
        return _dft_small(P, dt, xr, xi, cs)
    else:
        P1 = ti.static(4)
        P2 = ti.static(P // 4)
        inner = [_dft_small(P1, dt, [xr[P2 * r1 + r2] for r1 in ti.static(range(P1))],
                            [xi[P2 * r1 + r2] for r1 in ti.static(range(P1))], cs)
                 for r2 in ti.static(range(P2))]
        tw = [[_rot(dt, inner[r2][0][t1], inner[r2][1][t1], r2 * t1, P, cs) for t1 in ti.static(range(P1))]
              for r2 in ti.static(range(P2))]
        outer = [_dft_small(P2, dt, [tw[r2][t1][0] for r2 in ti.static(range(P2))],
                            [tw[r2][t1][1] for r2 in ti.static(range(P2))], cs)
                 for t1 in ti.static(range(P1))]
        return ([outer[t % P1][0][t // P1] for t in ti.static(range(P))],
                [outer[t % P1][1][t // P1] for t in ti.static(range(P))])


# ---- a column pass -------------------------------------------------------------------

@ti.func
def _stage(P: ti.template(), dt: ti.template(), V: ti.template(), src, dst, R, b0, b1, s, m, toff, cs):
    """One radix-P stage of the columns of blocks b0 <= b < b1, plane src (read) into plane
    dst (written): element e of block b at vector base + 2 (e R + b); the twiddles from
    the vector toff of V."""
    istep = 2 * R * s * m  # between inputs r and r + 1
    ostep = 2 * R * s      # between outputs t and t + 1
    for q in range(m):
        wr = [V[toff + 2 * (q * (P - 1) + t)] for t in ti.static(range(P - 1))]
        wi = [cs * V[toff + 2 * (q * (P - 1) + t) + 1] for t in ti.static(range(P - 1))]
        for k in range(s):
            ie = src + 2 * R * (k + s * q)
            oe = dst + 2 * R * (k + s * P * q)
            for b in range(b0, b1):
                i0 = ie + 2 * b
                o0 = oe + 2 * b
                yr, yi = _dft(P, dt, [V[i0 + r * istep] for r in ti.static(range(P))],
                              [V[i0 + r * istep + 1] for r in ti.static(range(P))], cs)
                V[o0] = yr[0]
                V[o0 + 1] = yi[0]
                if m == 1:  # the last stage: q = 0, every twiddle is 1
                    for t in ti.static(range(1, P)):
                        V[o0 + t * ostep] = yr[t]
                        V[o0 + t * ostep + 1] = yi[t]
                else:
                    for t in ti.static(range(1, P)):
                        V[o0 + t * ostep] = yr[t] * wr[t - 1] - yi[t] * wi[t - 1]
                        V[o0 + t * ostep + 1] = yr[t] * wi[t - 1] + yi[t] * wr[t - 1]


@ti.func
def _stage_generic(L: ti.template(), dt: ti.template(), V: ti.template(), src, dst, R, b0, b1, p, s, m, toff, roff,
                   cs):
    """One stage of any radix p (direct O(p^2) butterfly with tabulated roots)."""
    istep = 2 * R * s * m
    ostep = 2 * R * s
    for q in range(m):
        for k in range(s):
            for b in range(b0, b1):
                i0 = src + 2 * R * (k + s * q) + 2 * b
                o0 = dst + 2 * R * (k + s * p * q) + 2 * b
                for t in range(p):
                    ar = ti.Vector.zero(dt, L)
                    ai = ti.Vector.zero(dt, L)
                    for r in range(p):
                        j = roff + 2 * ((r * t) % p)
                        cr, ci = V[j], cs * V[j + 1]
                        xr, xi = V[i0 + r * istep], V[i0 + r * istep + 1]
                        ar += xr * cr - xi * ci
                        ai += xr * ci + xi * cr
                    if t > 0:
                        j = toff + 2 * (q * (p - 1) + t - 1)
                        cr, ci = V[j], cs * V[j + 1]
                        ar, ai = ar * cr - ai * ci, ar * ci + ai * cr
                    V[o0 + t * ostep] = ar
                    V[o0 + t * ostep + 1] = ai


def butterflies(n: int) -> tuple:
    """The butterflies a length-n transform needs, for `column_pass`'s `radices`: its
    radices with their own butterfly, and GENERIC when it has another prime factor."""
    rs = radices(n)
    return tuple(sorted({p for p in rs if p in FIXED_RADICES})) + ((GENERIC,) if any(
        p not in FIXED_RADICES for p in rs) else ())


#: `column_pass`'s radices entry for the generic butterfly; ALL: every butterfly (any n).
GENERIC = 0
ALL = FIXED_RADICES + (GENERIC,)


@ti.func
def column_pass(L: ti.template(), dt: ti.template(), radices: ti.template(), V: ti.template(), I: ti.template(), so,
                to, n, src, dst, other, b0, b1, cs):
    """Length-n transforms of the columns of blocks b0 <= b < b1 (rows 0..n-1) of plane src
    into plane dst, with plane `other` as the second buffer (three distinct planes; plane
    bases are vector indices into V). The plan: I[so] stages, rows of 5 from I[so + 1];
    its twiddle vectors from V[to]. `radices` (static, `butterflies(n)` or ALL): the
    butterflies compiled in, each a large part of a kernel's compilation time. Serial:
    call it from inside a loop."""
    R = (n + L - 1) // L
    nst = I[so] if n > 1 else 0
    a = src
    for g in range(nst):
        # the buffers alternate so that the last stage writes dst
        b = dst if (nst - 1 - g) % 2 == 0 else other
        row = so + 1 + 5 * g
        p, s, m = I[row], I[row + 1], I[row + 2]
        toff, roff = to + 2 * I[row + 3], to + 2 * I[row + 4]
        fixed = 0
        for P in ti.static(FIXED_RADICES):
            if ti.static(P in radices):
                if p == P:
                    _stage(P, dt, V, a, b, R, b0, b1, s, m, toff, cs)
                    fixed = 1
        if ti.static(GENERIC in radices):
            if not fixed:
                _stage_generic(L, dt, V, a, b, R, b0, b1, p, s, m, toff, roff, cs)
        a = b
    if a != dst:  # n = 1: no stage
        for e in range(n):
            for b in range(b0, b1):
                V[dst + 2 * (e * R + b)] = V[a + 2 * (e * R + b)]
                V[dst + 2 * (e * R + b) + 1] = V[a + 2 * (e * R + b) + 1]


@ti.func
def transpose(L: ti.template(), dt: ti.template(), V: ti.template(), n, src, dst, ib0, ib1, jb0, jb1):
    """dst = src^T on the tiles of dst's column blocks ib0 <= ib < ib1 (every row): the
    L x L tile (ib, jb) of src goes to tile (jb, ib) of dst; src is taken as zero outside
    its column blocks jb0 <= jb < jb1 (those tiles of dst are set to 0, not read)."""
    R = (n + L - 1) // L
    for ib in range(ib0, ib1):
        for jb in range(R):
            if jb0 <= jb and jb < jb1:
                for h in range(2):  # real, imaginary part
                    s0 = src + 2 * (ib * L * R + jb) + h
                    d0 = dst + 2 * (jb * L * R + ib) + h
                    rows = [V[s0 + 2 * l * R] for l in ti.static(range(L))]
                    for k in ti.static(range(L)):
                        # row jb L + k of dst, block ib: lane l from lane k of row ib L + l of src
                        V[d0 + 2 * k * R] = ti.Vector([rows[l][k] for l in ti.static(range(L))])
            else:
                for k in range(2 * L):
                    V[dst + 2 * ((jb * L + k // 2) * R + ib) + k % 2] = ti.Vector.zero(dt, L)


@ti.func
def transform2d(L: ti.template(), dt: ti.template(), radices: ti.template(), V: ti.template(), I: ti.template(), so,
                to, n, src, dst, t1, t2, a1, b1, a2, b2, cs):
    """dst = F2(src)^T (see the module's docstring), src and dst planes (src may equal dst),
    t1 and t2 two other planes as buffers: a column pass of src's column blocks
    a1 <= b < b1 (src zero outside them) into t1, the transpose of t1 into t2 on t2's
    column blocks a2 <= b < b2, and a column pass of those blocks of t2 into dst (the
    other blocks of dst are left as they are). cs = +1 forward, -1 backward.

    The plan's tables at I[so] and V[to], the butterflies `radices` (see `column_pass`).
    Serial, and the only caller of `column_pass`: a kernel that calls transform2d once
    (in a loop over its transforms) compiles the butterflies once."""
    for ps in range(2):
        a, b, o, c0, c1 = src, t1, t2, a1, b1
        if ps == 1:
            a, b, o, c0, c1 = t2, dst, t1, a2, b2
        column_pass(L, dt, radices, V, I, so, to, n, a, b, o, c0, c1, cs)
        if ps == 0:
            transpose(L, dt, V, n, t1, t2, a2, b2, a1, b1)


# ---- a stand-alone 2-D transform (tests, benchmarks) ---------------------------------

@ti.kernel
def _fft2_kernel(L: ti.template(), dt: ti.template(), V: ti.types.ndarray(ndim=1),
                 I: ti.types.ndarray(dtype=ti.i32, ndim=1), n: ti.i32, to: ti.i32, cs: ti.f64, a1: ti.i32, b1: ti.i32,
                 a2: ti.i32, b2: ti.i32, reps: ti.i32):
    """Plane 1 = F2(plane 0)^T (planes 2, 3 the buffers; the twiddles from V[to]), `reps`
    times over (timing)."""
    pv = 2 * ((n + L - 1) // L) * ((n + L - 1) // L) * L
    ti.loop_config(serialize=True)
    for _ in range(reps):
        transform2d(L, dt, ALL, V, I, 0, to, n, 0, pv, 2 * pv, 3 * pv, a1, b1, a2, b2, ti.cast(cs, dt))


class Fft2:
    """2-D transforms of n x n numpy arrays with the Taichi FFT (for tests and
    benchmarks; the sensor and NOPE kernels call `transform2d` directly)."""

    def __init__(self, n: int, dtype="float64"):
        init()
        self.plan = FftPlan(n, dtype)
        self.n, self.dtype = int(n), self.plan.dtype
        self.L, self.R = self.plan.lanes, self.plan.blocks
        self._dt = ti.f32 if self.dtype == np.float32 else ti.f64
        self._pv = self.plan.plane_vectors
        v = np.concatenate([np.zeros((4 * self._pv, self.L), self.dtype), self.plan.vectors()])
        self._v = ti.ndarray(ti.types.vector(self.L, self._dt), v.shape[0])
        self._v.from_numpy(v)
        self._i = ti.ndarray(ti.i32, self.plan.stages.shape)
        self._i.from_numpy(self.plan.stages)

    @property
    def description(self) -> str:
        return self.plan.description

    def _run(self, x, sign, in_blocks=None, out_blocks=None):
        """F2(x)^T for sign +1 (forward) or -1 (backward), with the pruning of transform2d."""
        x = np.asarray(x)
        if x.shape != (self.n, self.n):
            raise ValueError(f"x: expected shape ({self.n}, {self.n}), got {x.shape}")
        v = self._v.to_numpy()
        v[:self._pv] = to_plane(x, self.L, self.dtype)
        v[self._pv:2 * self._pv] = 0
        self._v.from_numpy(v)
        a1, b1 = in_blocks or (0, self.R)
        a2, b2 = out_blocks or (0, self.R)
        timed_first_call(f"fft2 stand-alone ({self.dtype.name})", _fft2_kernel, self.L, self._dt, self._v, self._i,
                         self.n, 4 * self._pv, float(sign), a1, b1, a2, b2, 1)
        return from_plane(self._v.to_numpy()[self._pv:2 * self._pv], self.n)

    def time(self, sign=1.0, in_blocks=None, out_blocks=None, reps: int = 50, rounds: int = 7) -> float:
        """The median time [us] of one transform2d (on the data left by the last call),
        with the pruning of in_blocks / out_blocks (column blocks, see transform2d)."""
        import time

        a1, b1 = in_blocks or (0, self.R)
        a2, b2 = out_blocks or (0, self.R)
        args = (self.L, self._dt, self._v, self._i, self.n, 4 * self._pv, float(sign), a1, b1, a2, b2)
        timed_first_call(f"fft2 stand-alone ({self.dtype.name})", _fft2_kernel, *args, 1)
        samples = []
        for _ in range(rounds):
            t0 = time.perf_counter_ns()
            _fft2_kernel(*args, reps)
            samples.append((time.perf_counter_ns() - t0) / 1e3 / reps)
        return float(np.median(samples))

    def _blocks(self, r0, r1):
        return r0 // self.L, -(-r1 // self.L)

    def forward(self, x):
        """numpy.fft.fft2(x)."""
        return self._run(x, 1.0).T

    def backward(self, x):
        """n^2 numpy.fft.ifft2(x) (unnormalised)."""
        return self._run(x, -1.0).T

    def forward_rows(self, x, r0, r1):
        """The forward transform of x with its rows outside r0 <= i < r1 taken as zero (the
        pruned transform of a field supported on those rows): x^T is transformed with its
        first pass on the column blocks of r0..r1 only (F2(x^T)^T = F2(x))."""
        band = np.zeros_like(np.asarray(x))
        band[r0:r1] = np.asarray(x)[r0:r1]
        return self._run(band.T, 1.0, in_blocks=self._blocks(r0, r1))

    def backward_rows(self, x, r0, r1):
        """The backward transform of x on the rows r0 <= i < r1 only (returned as 0
        elsewhere): the result F2(x)^T computed on the column blocks of r0..r1 only."""
        y = self._run(x, -1.0, out_blocks=self._blocks(r0, r1)).T.copy()
        y[:r0] = 0
        y[r1:] = 0
        return y
