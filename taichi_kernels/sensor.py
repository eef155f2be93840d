"""The phase-space sensor model in Taichi (``fwfs_rt.Sensor(..., backend="taichi")``), and
the model NOPE iterates on (the protocol of ``taichi_kernels.model``).
(No `from __future__ import annotations` here: Taichi reads the annotations.)

Same operators and conventions as ``cpp/include/fwfs/sensor.hpp``:

    u = chi exp(-i phi),  A_c = T_c u,  T_c w = F^-1(M_c . F(w))
    I(phi)      = sum_c w_c |A_c|^2
    I'(phi) h   = sum_c w_c 2 Re(conj(A_c) . T_c(-i h u))
    I'(phi)^* r = sum_c w_c 2 Re(i conj(u) . T_c^*(A_c . W r)),  T_c^* w = F^-1(conj(M_c) . F(w))

F the unnormalised DFT (numpy fft2), F^-1 its inverse; the 1/N^2 of F^-1 is folded into
the stored masks, so the unnormalised backward transform gives F^-1. Phases [rad], frames
in model units, (N, N) arrays row-major (flat index i N + j).

Storage (two flat Taichi ndarrays per sensor, made once, ``arrays``): a real one of SIMD
vectors (``taichi_kernels.fft``'s layout: rows of R = ceil(N / L) vectors of L lanes)
with the complex planes (X the FFT input, zero off the pupil; S = F(u)^T, later
V = F(-i h u)^T in the same plane; B a channel's work plane; ACC the adjoint's sum; T1,
T2 the FFT's buffers; then the fields A_c and the masks M_c^T), chi and u on the pupil's
pixels only (L pixels a vector, in the support's order), W as a real sheet (N rows of R
vectors), the channel weights (one broadcast vector each) and the FFT twiddles; an
int32 one with the sizes and offsets (the header), the FFT stages, the pupil's flat
indices and their positions in a plane. Spectra are kept transposed, as
``fft.transform2d`` leaves them (F2(x)^T), and the masks are stored transposed to match,
so no transform transposes back. Transforms of fields on the pupil are pruned: the
forward one transforms only the pupil's column blocks in its first pass, the adjoint's
last backward one computes only the pupil's column blocks.

Every pixel loop runs on whole vectors (L pixels of a row at once); NOPE's vectors (the
protocol's U and D: flat, row-major, scalar) are read L entries into a vector and
written back lane by lane. Loops over the pupil's pixels (the support) are scalar, on
single lanes of the planes.

Execution: every kernel is one serial task, a loop over steps on the calling thread,
with one call site of the FFT (``kind.transform``). A parallel loop costs a hand-off to
Taichi's thread pool and back, measured at 80-130 us here (a kernel with one small
parallel loop: 95-155 us, serialised: 15-22 us), more than a whole 2-D FFT takes at
N = 128 (~35 us); and every loop of a kernel is compiled on its own, so a kernel with a
parallel loop per FFT pass would compile every FFT pass's butterflies again. `threads`
sets Taichi's thread count for the other kernels (masks, PCuReD).
"""

import numpy as np

from . import import_taichi, init, timed_first_call
from . import model as protocol
from .fft import FftPlan, butterflies, lanes, to_plane, transform2d

ti = import_taichi()

# complex planes of the vector array (fft.py's layout, plane p at vector index p PV)
P_X, P_SV, P_B, P_ACC, P_T1, P_T2 = range(6)
P_FIELDS = 6  # A_0 ... A_(nc-1), then M_0^T ... M_(nc-1)^T
# the int array's header: N, channels, R (vectors per row), PV (vectors per plane), the
# pupil's column blocks cb0 <= b < cb1, pupil pixels, then offsets (the pupil's flat
# indices, their positions in a plane and the FFT stages in the int array; chi and u on
# the pupil, W, channel weights and twiddles in the vector array),
# then the job register: a transform pending (0/1), source and destination planes, sign
# (+1 forward, -1 backward), the source's column blocks and the destination's
# (fft.transform2d's arguments)
H_N, H_NC, H_R, H_PV, H_CB0, H_CB1, H_NS, H_SUP, H_POS, H_STAGES, H_CHI, H_UP, H_W, H_CW, H_TW = range(15)
H_JOB = 15
J_PENDING, J_SRC, J_DST, J_SIGN, J_A1, J_B1, J_A2, J_B2 = range(8)
HEADER = H_JOB + 8


@ti.data_oriented
class SensorKind:
    """The ti.funcs of the phase-space sensor model for one dtype (``taichi_kernels.model``);
    one instance per dtype and set of FFT butterflies, shared by every sensor with them.
    A sensor's data: `mr` (vectors of L = `lanes` of the dtype: the complex planes, chi
    and u on the pupil, W, the channel weights, the FFT twiddles) and `mi` (int32: the
    header, the FFT stages, the pupil's flat indices and their positions in a plane)."""

    _kinds = {}

    @classmethod
    def get(cls, dtype, radices):
        """The kind of a dtype and of a set of FFT butterflies (``fft.butterflies(N)``:
        the kernels compile only the butterflies their N needs)."""
        key = (np.dtype(dtype), tuple(radices))
        if key not in cls._kinds:
            cls._kinds[key] = cls(*key)
        return cls._kinds[key]

    def __init__(self, dtype, radices):
        self.dtype = np.dtype(dtype)
        self.dt = ti.f32 if self.dtype == np.float32 else ti.f64
        self.L = lanes(self.dtype)
        self.radices = tuple(radices)

    # ---- helpers -----------------------------------------------------------------
    @ti.func
    def base(self, mi: ti.template(), p):
        """Vector index of complex plane p's first vector."""
        return p * mi[H_PV]

    @ti.func
    def schedule(self, mi: ti.template(), src, dst, sign, a1, b1, a2, b2):
        """Leave dst = F2(src)^T pending (fft.transform2d: src zero outside its column
        blocks a1..b1, dst computed on its column blocks a2..b2)."""
        mi[H_JOB + J_PENDING] = 1
        mi[H_JOB + J_SRC] = src
        mi[H_JOB + J_DST] = dst
        mi[H_JOB + J_SIGN] = sign
        mi[H_JOB + J_A1] = a1
        mi[H_JOB + J_B1] = b1
        mi[H_JOB + J_A2] = a2
        mi[H_JOB + J_B2] = b2

    @ti.func
    def load_row(self, D: ti.template(), off, n, i, b):
        """The vector of D[off + i n + j], j = b L + l for the lanes l (0 past column n - 1)."""
        L = ti.static(self.L)
        o = off + i * n + b * L
        v = ti.Vector.zero(self.dt, L)
        if (b + 1) * L <= n:
            v = ti.Vector([D[o + l] for l in ti.static(range(L))])
        else:  # the last block of a row, n not a multiple of L
            for l in range(n - b * L):
                v[l] = D[o + l]
        return v

    @ti.func
    def store_row(self, D: ti.template(), off, n, i, b, v):
        """D[off + i n + j] = lane l of v, j = b L + l < n."""
        L = ti.static(self.L)
        o = off + i * n + b * L
        if (b + 1) * L <= n:
            for l in ti.static(range(L)):
                D[o + l] = v[l]
        else:
            for l in range(n - b * L):
                D[o + l] = v[l]

    @ti.func
    def to_f64(self, v):
        """The vector v in double (lane by lane: Taichi's cast of a whole vector fails to
        compile without scalarisation)."""
        if ti.static(self.dt == ti.f64):
            return v
        else:
            return ti.Vector([ti.cast(v[l], ti.f64) for l in ti.static(range(self.L))])

    @ti.func
    def pixel(self, mi: ti.template(), i):
        """(vector offset of pixel i's row block in a plane, its lane), i = row N + column."""
        n, R = mi[H_N], mi[H_R]
        col = i % n
        return 2 * ((i // n) * R + col // self.L), col % self.L

    @ti.func
    def pupil_pixel(self, mi: ti.template(), tables, q):
        """(flat index, vector offset in a plane, lane) of the pupil's pixel q, tables =
        (mi[H_SUP], mi[H_POS]) read before the loop (the offset and lane are tabulated:
        no integer division in the pupil's loops)."""
        pos = mi[tables[1] + q]
        return mi[tables[0] + q], pos // self.L, pos % self.L

    @ti.func
    def cmul_planes(self, mr: ti.template(), mi: ti.template(), out, a, b):
        """Plane out = plane a . plane b (complex, rows 0..N-1)."""
        oa, pa, pb = self.base(mi, out), self.base(mi, a), self.base(mi, b)
        for v in range(mi[H_N] * mi[H_R]):
            xr, xi = mr[pa + 2 * v], mr[pa + 2 * v + 1]
            yr, yi = mr[pb + 2 * v], mr[pb + 2 * v + 1]
            mr[oa + 2 * v] = xr * yr - xi * yi
            mr[oa + 2 * v + 1] = xr * yi + xi * yr

    @ti.func
    def add_conj_product(self, mr: ti.template(), mi: ti.template(), c, accumulate):
        """ACC (+)= w_c conj(M_c^T) . B."""
        pacc, pm, pb = self.base(mi, P_ACC), self.base(mi, P_FIELDS + mi[H_NC] + c), self.base(mi, P_B)
        w = mr[mi[H_CW] + c]
        for v in range(mi[H_N] * mi[H_R]):
            xr, xi = mr[pm + 2 * v], mr[pm + 2 * v + 1]
            yr, yi = mr[pb + 2 * v], mr[pb + 2 * v + 1]
            vr, vi = w * (xr * yr + xi * yi), w * (xr * yi - xi * yr)
            if accumulate:
                vr += mr[pacc + 2 * v]
                vi += mr[pacc + 2 * v + 1]
            mr[pacc + 2 * v] = vr
            mr[pacc + 2 * v + 1] = vi

    @ti.func
    def add_real_conj_product(self, mr: ti.template(), mi: ti.template(), c, D: ti.template(), do, accumulate,
                              norm) -> ti.f64:
        """D[do:] (+)= 2 w_c Re(conj(A_c) . B); with `norm`, returns sum W D[do:]^2, summed
        as the core does: in the dtype over blocks of about 1024 pixels (whole rows; the
        lanes apart), the blocks in double (so that an overflow of the norm is met
        alike)."""
        n, R = mi[H_N], mi[H_R]
        pa, pb, pw = self.base(mi, P_FIELDS + c), self.base(mi, P_B), mi[H_W]
        w = ti.cast(2, self.dt) * mr[mi[H_CW] + c]
        rows = ti.max(1, 1024 // n)
        total = 0.0
        block = ti.Vector.zero(self.dt, self.L)
        for i in range(n):
            for b in range(R):
                v = i * R + b
                d = w * (mr[pa + 2 * v] * mr[pb + 2 * v] + mr[pa + 2 * v + 1] * mr[pb + 2 * v + 1])
                if accumulate:
                    d += self.load_row(D, do, n, i, b)
                self.store_row(D, do, n, i, b, d)
                if norm:
                    block += mr[pw + v] * d * d
            if norm and (i % rows == rows - 1 or i == n - 1):
                total += ti.cast(block.sum(), ti.f64)
                block = ti.Vector.zero(self.dt, self.L)
        return total

    # ---- the model protocol ----------------------------------------------------------
    @ti.func
    def set_point(self, mr: ti.template(), mi: ti.template(), j, U: ti.template(), xo):
        """Step 0: u = chi exp(-i x) on the pupil (x = U[xo:]), kept on the pupil and in
        plane X, S = F(X)^T pending. Step 1 + c: A_c = M_c^T . S, A_c = F^-1(A_c)^T pending
        (the field, in natural order)."""
        R, L = mi[H_R], ti.static(self.L)
        if j == 0:
            px, pchi, pup = self.base(mi, P_X), mi[H_CHI], mi[H_UP]
            tables = ti.Vector([mi[H_SUP], mi[H_POS]])
            for q in range(mi[H_NS]):
                i, v, l = self.pupil_pixel(mi, tables, q)
                x, a = U[xo + i], mr[pchi + q // L][q % L]
                ur, ui = a * ti.cos(x), -a * ti.sin(x)
                mr[pup + 2 * (q // L)][q % L], mr[pup + 2 * (q // L) + 1][q % L] = ur, ui
                mr[px + v][l], mr[px + v + 1][l] = ur, ui
            self.schedule(mi, P_X, P_SV, 1, mi[H_CB0], mi[H_CB1], 0, R)
        else:
            c = j - 1
            self.cmul_planes(mr, mi, P_FIELDS + c, P_FIELDS + mi[H_NC] + c, P_SV)
            self.schedule(mi, P_FIELDS + c, P_FIELDS + c, -1, 0, R, 0, R)

    @ti.func
    def forward(self, mr: ti.template(), mi: ti.template(), j, D: ti.template(), do):
        """D[do:] = I(x) = sum_c w_c |A_c|^2 (one step)."""
        n, R, nc, pcw, pv = mi[H_N], mi[H_R], mi[H_NC], mi[H_CW], mi[H_PV]
        pa = self.base(mi, P_FIELDS)
        for i in range(n):
            for b in range(R):
                v = 2 * (i * R + b)
                s = ti.Vector.zero(self.dt, self.L)
                for c in range(nc):
                    p = pa + c * pv + v
                    s += mr[pcw + c] * (mr[p] * mr[p] + mr[p + 1] * mr[p + 1])
                self.store_row(D, do, n, i, b, s)

    @ti.func
    def residual(self, mr: ti.template(), mi: ti.template(), j, D: ti.template(), fo, ro) -> ti.f64:
        """D[ro:] = W (s - I(x)), s = D[fo:]; returns sum W (s - I)^2, in double (one step)."""
        n, R, nc, pcw, pw, pv = mi[H_N], mi[H_R], mi[H_NC], mi[H_CW], mi[H_W], mi[H_PV]
        pa = self.base(mi, P_FIELDS)
        total = ti.Vector.zero(ti.f64, self.L)
        for i in range(n):
            for b in range(R):
                v = 2 * (i * R + b)
                r = self.load_row(D, fo, n, i, b)
                for c in range(nc):
                    p = pa + c * pv + v
                    r = r - mr[pcw + c] * (mr[p] * mr[p] + mr[p + 1] * mr[p + 1])  # (-= on a vector miscompiles)
                wr = mr[pw + i * R + b] * r
                self.store_row(D, ro, n, i, b, wr)
                total += self.to_f64(wr) * self.to_f64(r)
        return total.sum()

    @ti.func
    def adjoint_on_support(self, mr: ti.template(), mi: ti.template(), j, D: ti.template(), ro, U: ti.template(),
                           go):
        """Steps c < nc: (ACC (+)= w_(c-1) conj(M_(c-1)^T) B for c > 0), B = A_c . D[ro:],
        B = F(B)^T pending. Step nc: the last channel's term, ACC = F^-1(ACC^T) on the
        pupil's column blocks pending. Step nc + 1: U[go:] = 2 Re(i conj(u) ACC)
        = -2 Im(conj(u) ACC) on the pupil."""
        n, R, nc = mi[H_N], mi[H_R], mi[H_NC]
        if j <= nc:
            if j > 0:
                self.add_conj_product(mr, mi, j - 1, j > 1)
            if j < nc:
                pb, pa = self.base(mi, P_B), self.base(mi, P_FIELDS + j)
                for i in range(n):
                    for b in range(R):
                        v = 2 * (i * R + b)
                        r = self.load_row(D, ro, n, i, b)
                        mr[pb + v], mr[pb + v + 1] = mr[pa + v] * r, mr[pa + v + 1] * r
                self.schedule(mi, P_B, P_B, 1, 0, R, 0, R)
            else:
                self.schedule(mi, P_ACC, P_ACC, -1, 0, R, mi[H_CB0], mi[H_CB1])
        else:
            pz, pup, L = self.base(mi, P_ACC), mi[H_UP], ti.static(self.L)
            tables = ti.Vector([mi[H_SUP], mi[H_POS]])
            for q in range(mi[H_NS]):
                i, v, l = self.pupil_pixel(mi, tables, q)
                zr, zi = mr[pz + v][l], mr[pz + v + 1][l]
                ur, ui = mr[pup + 2 * (q // L)][q % L], mr[pup + 2 * (q // L) + 1][q % L]
                U[go + i] = ti.cast(-2, self.dt) * (ur * zi - ui * zr)

    @ti.func
    def derivative(self, mr: ti.template(), mi: ti.template(), j, U: ti.template(), ho, D: ti.template(),
                   do) -> ti.f64:
        """Step 0: X = -i h u on the pupil (h = U[ho:]), V = F(X)^T pending (over S, no
        longer needed). Step 1 + c: (D[do:] (+)= 2 w_(c-1) Re(conj(A_(c-1)) B) for c > 0),
        B = M_c^T V,
        B = F^-1(B^T) pending. Step nc + 1: the last channel's term; returns
        ||I'(x) h||_W^2."""
        nc, R, L = mi[H_NC], mi[H_R], ti.static(self.L)
        total = 0.0
        if j == 0:
            px, pup = self.base(mi, P_X), mi[H_UP]
            tables = ti.Vector([mi[H_SUP], mi[H_POS]])
            for q in range(mi[H_NS]):
                i, v, l = self.pupil_pixel(mi, tables, q)
                h = U[ho + i]
                # -i h (a + i b) = h b - i h a
                ur, ui = mr[pup + 2 * (q // L)][q % L], mr[pup + 2 * (q // L) + 1][q % L]
                mr[px + v][l], mr[px + v + 1][l] = h * ui, -h * ur
            self.schedule(mi, P_X, P_SV, 1, mi[H_CB0], mi[H_CB1], 0, R)
        else:
            if j >= 2:
                total = self.add_real_conj_product(mr, mi, j - 2, D, do, j > 2, j == nc + 1)
            if j <= nc:
                c = j - 1
                self.cmul_planes(mr, mi, P_B, P_FIELDS + nc + c, P_SV)
                self.schedule(mi, P_B, P_B, -1, 0, R, 0, R)
        return total

    @ti.func
    def filter_grid(self, mr: ti.template(), mi: ti.template(), j, U: ti.template(), go, H: ti.template(), ho):
        """Step 0: B = U[go:] (zero off the pupil), B = F(B)^T pending. Step 1:
        B = H[ho:] . B (B transposed: its row k2, lane k1 is H's entry k1 N + k2),
        B = F^-1(B^T) on the pupil's column blocks pending. Step 2: U[go:] = Re B on the
        pupil."""
        n, R = mi[H_N], mi[H_R]
        L = ti.static(self.L)
        pb = self.base(mi, P_B)
        if j == 0:
            for i in range(n):
                for b in range(R):
                    v = 2 * (i * R + b)
                    mr[pb + v], mr[pb + v + 1] = self.load_row(U, go, n, i, b), ti.Vector.zero(self.dt, L)
            self.schedule(mi, P_B, P_B, 1, mi[H_CB0], mi[H_CB1], 0, R)
        elif j == 1:
            for k2 in range(n):
                for b in range(R):
                    v = 2 * (k2 * R + b)
                    h = ti.Vector.zero(self.dt, L)
                    for l in range(ti.min(L, n - b * L)):
                        h[l] = H[ho + (b * L + l) * n + k2]
                    mr[pb + v], mr[pb + v + 1] = mr[pb + v] * h, mr[pb + v + 1] * h
            self.schedule(mi, P_B, P_B, -1, 0, R, mi[H_CB0], mi[H_CB1])
        else:
            tables = ti.Vector([mi[H_SUP], mi[H_POS]])
            for q in range(mi[H_NS]):
                i, v, l = self.pupil_pixel(mi, tables, q)
                U[go + i] = mr[pb + v][l]

    @ti.func
    def transform(self, mr: ti.template(), mi: ti.template()):
        """Run the pending transform (fft.transform2d, the model's only call of it)."""
        if mi[H_JOB + J_PENDING]:
            transform2d(self.L, self.dt, self.radices, mr, mi, mi[H_STAGES], mi[H_TW], mi[H_N],
                        self.base(mi, mi[H_JOB + J_SRC]), self.base(mi, mi[H_JOB + J_DST]), self.base(mi, P_T1),
                        self.base(mi, P_T2),
                        mi[H_JOB + J_A1], mi[H_JOB + J_B1], mi[H_JOB + J_A2], mi[H_JOB + J_B2],
                        ti.cast(mi[H_JOB + J_SIGN], self.dt))
            mi[H_JOB + J_PENDING] = 0


# ---- the operators' kernel ----------------------------------------------------------
OP_INTENSITY, OP_DERIVATIVE, OP_ADJOINT = 0, 1, 2


@ti.kernel
def operate(kind: ti.template(), mr: ti.types.ndarray(ndim=1), mi: ti.types.ndarray(ndim=1),
            mw: ti.types.ndarray(ndim=1), op: ti.i32, phi: ti.types.ndarray(ndim=2), arg: ti.types.ndarray(ndim=2),
            out: ti.types.ndarray(ndim=2)):
    """Sets the phase phi, then out = I(phi) (op 0), I'(phi) arg (op 1) or I'(phi)^* arg
    (op 2: W applied, zero off the pupil). Work rows in mw (scalar, N^2 each): x, h or the
    adjoint (U0, U1), the frame-sized result and W arg (D0, D1). One serial task."""
    n = mi[H_N]
    n2 = n * n
    u0, u1, d0, d1 = 0, n2, 2 * n2, 3 * n2
    n_set = mi[H_NC] + 1
    n_op = 1 if op == OP_INTENSITY else mi[H_NC] + 2
    ti.loop_config(serialize=True)
    for e in range(n_set + n_op):
        if e == 0:
            for i, j in ti.ndrange(n, n):
                mw[u0 + i * n + j] = phi[i, j]
                if op == OP_DERIVATIVE:
                    mw[u1 + i * n + j] = arg[i, j]
                elif op == OP_ADJOINT:
                    v, l = kind.pixel(mi, i * n + j)
                    mw[d1 + i * n + j] = mr[mi[H_W] + v // 2][l] * arg[i, j]
                    mw[u1 + i * n + j] = ti.cast(0, kind.dt)
        if e < n_set:
            kind.set_point(mr, mi, e, mw, u0)
        elif op == OP_INTENSITY:
            kind.forward(mr, mi, e - n_set, mw, d0)
        elif op == OP_DERIVATIVE:
            kind.derivative(mr, mi, e - n_set, mw, u1, mw, d0)
        else:
            kind.adjoint_on_support(mr, mi, e - n_set, mw, d1, mw, u1)
        kind.transform(mr, mi)
        if e == n_set + n_op - 1:
            for i, j in ti.ndrange(n, n):
                out[i, j] = mw[u1 + i * n + j] if op == OP_ADJOINT else mw[d0 + i * n + j]


def _sheet(a, L, dtype):
    """A real (n, n) array as n rows of R vectors of L lanes (zero past column n - 1)."""
    n = a.shape[0]
    R = -(-n // L)
    out = np.zeros((n, R * L), dtype)
    out[:, :n] = a
    return out.reshape(n * R, L)


class TaichiSensorCore:
    """The interface of fwfs_rt._core.SensorF32/F64 on the Taichi kernels, and a model of
    the protocol in ``taichi_kernels.model`` (unknowns: the phase on the N x N grid;
    support: the pupil's pixels)."""

    def __init__(self, pupil, masks, weights, pixel_weights, dtype, threads: int = 1):
        init(threads)
        self.dtype = np.dtype(dtype)
        chi = np.ascontiguousarray(pupil, self.dtype)
        n = chi.shape[0]
        self.kind = SensorKind.get(self.dtype, butterflies(n))
        dt, L = self.kind.dt, self.kind.L
        masks = [np.asarray(m) for m in masks]
        if not masks or len(masks) != len(weights):
            raise ValueError("masks: need at least one channel and one weight per channel")
        for c, m in enumerate(masks):
            if m.shape != (n, n):
                raise ValueError(f"masks: channel {c} has shape {m.shape}, the pupil is ({n}, {n})")
        self.n, self.channels = n, len(masks)
        nc, n2 = self.channels, n * n
        self.chi = chi
        self.pixel_weights = (np.ones_like(chi) if pixel_weights is None
                              else np.ascontiguousarray(pixel_weights, self.dtype))
        on = np.flatnonzero(chi.ravel() != 0)
        if on.size == 0:
            raise ValueError("pupil: has no non-zero pixel")
        cols = on % n
        # the pupil's column blocks cb0 <= b < cb1 (L columns each)
        self.column_blocks = (int(cols.min()) // L, int(cols.max()) // L + 1)
        self.support = on.astype(np.int32)
        self.unknowns = self.data_size = n2
        self.grid_shape = (n, n)
        self.plan = FftPlan(n, self.dtype)
        pv = self.plan.plane_vectors
        # the vector array: planes (zero but the masks), chi and u on the pupil (pixel q in
        # lane q % L of vector q // L; u's real and imaginary vectors alternate), W, the
        # channel weights, the twiddles
        planes = np.zeros((P_FIELDS + 2 * nc, pv, L), self.dtype)
        scale = 1.0 / n2  # F^-1's 1/N^2, folded into the masks
        for c, m in enumerate(masks):
            planes[P_FIELDS + nc + c] = to_plane(np.asarray(m, np.complex128).T * scale, L, self.dtype)
        nv = -(-on.size // L)  # vectors of a pupil-sized row
        chi_pupil = np.zeros(nv * L, self.dtype)
        chi_pupil[:on.size] = chi.reshape(-1)[on]
        cw = np.repeat(np.asarray(weights, self.dtype).reshape(-1, 1), L, axis=1)
        parts = [planes.reshape(-1, L), chi_pupil.reshape(nv, L), np.zeros((2 * nv, L), self.dtype),
                 _sheet(self.pixel_weights, L, self.dtype), cw, self.plan.vectors()]
        offsets = np.cumsum([0] + [p.shape[0] for p in parts])
        if offsets[-1] * L >= 2 ** 31:
            raise ValueError(f"N={n}, {nc} channels: the sensor's arrays exceed the kernels' 32-bit indices")
        self.mr = ti.ndarray(ti.types.vector(L, dt), int(offsets[-1]))
        self.mr.from_numpy(np.concatenate(parts))
        # the operators' work rows (scalar)
        self.mw = ti.ndarray(dt, 4 * n2)
        # the int array
        header = np.zeros(HEADER, np.int64)
        header[[H_N, H_NC, H_R, H_PV, H_CB0, H_CB1, H_NS]] = (n, nc, self.plan.blocks, pv, *self.column_blocks,
                                                              on.size)
        header[H_STAGES] = HEADER
        header[H_SUP] = HEADER + self.plan.stages.size
        header[H_POS] = header[H_SUP] + on.size
        header[[H_CHI, H_UP, H_W, H_CW, H_TW]] = offsets[1:6]
        R = self.plan.blocks
        positions = 2 * ((on // n) * R + cols // L) * L + cols % L  # vector offset * L + lane
        ints = np.concatenate([header, self.plan.stages, self.support, positions]).astype(np.int64)
        if ints.max() >= 2 ** 31:
            raise ValueError(f"N={n}: the sensor's tables exceed the kernels' 32-bit indices")
        ints = ints.astype(np.int32)
        self.mi = ti.ndarray(ti.i32, ints.shape)
        self.mi.from_numpy(ints)
        self.arrays = (self.mr, self.mi)
        c0, c1 = self.column_blocks
        self.fft_description = (f"{self.plan.description}; in one serial Taichi kernel per call; the pupil "
                                f"fields' forward transforms and the adjoint's last backward one pruned to the "
                                f"pupil's columns {c0 * L}..{min(n, c1 * L) - 1}")
        self.fft_may_allocate = False  # every buffer is made here; no call allocates

    def steps(self, method: int) -> int:
        """Steps of a protocol method (taichi_kernels.model)."""
        nc = self.channels
        return {protocol.SET_POINT: nc + 1, protocol.FORWARD: 1, protocol.RESIDUAL: 1,
                protocol.ADJOINT: nc + 2, protocol.DERIVATIVE: nc + 2, protocol.FILTER_GRID: 3}[method]

    def _run(self, op, phi, arg, out):
        timed_first_call(f"sensor operators ({self.dtype.name})", operate, self.kind, self.mr, self.mi, self.mw, op,
                         phi, arg, out)

    def intensity(self, phi, out):
        self._run(OP_INTENSITY, phi, phi, out)

    def derivative(self, phi, h, out):
        self._run(OP_DERIVATIVE, phi, h, out)

    def adjoint(self, phi, r, out):
        self._run(OP_ADJOINT, phi, r, out)
