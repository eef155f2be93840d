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

Storage (two flat Taichi ndarrays per sensor, made once, ``arrays``): a real one with the
complex planes (fft.py's layout: X the FFT input, zero off the pupil; U = u on the
pupil; S = F(u); V = F(-i h u); B a channel's work plane; ACC the adjoint's sum; TMP the
FFT's second buffer; then the fields A_c and the masks M_c), chi, W, the channel
weights, the FFT twiddles and the operators' work rows; an int32 one with the sizes and
offsets (the header), the FFT stages and the pupil's flat indices. Transforms of fields
on the pupil are pruned: the forward one transforms only the pupil's rows in its first
pass, the adjoint's last backward one computes only the pupil's rows.

Execution: every kernel is one serial task, a loop over steps on the calling thread,
with one call site of the FFT (``kind.transform``). A parallel loop costs a hand-off to
Taichi's thread pool and back, measured at 80-130 us here (a kernel with one small
parallel loop: 95-155 us, serialised: 15-22 us), more than an FFT pass takes at
N = 128; and every loop of a kernel is compiled on its own, so a kernel with a parallel
loop per FFT pass would compile every FFT pass's butterflies again. `threads` sets
Taichi's thread count for the other kernels (masks, PCuReD).
"""

import numpy as np

from . import import_taichi, init, timed_first_call
from . import model as protocol
from .fft import FftPlan, transform2d

ti = import_taichi()

# complex planes of the real array (fft.py's layout, plane p at real index 2 p N^2)
P_X, P_U, P_S, P_V, P_B, P_ACC, P_TMP = range(7)
P_FIELDS = 7  # A_0 ... A_(nc-1), then M_0 ... M_(nc-1)
# the int array's header: N, channels, the pupil's rows r0 <= i < r1, pupil pixels, then
# offsets (pupil indices and FFT stages in the int array; chi, W, channel weights,
# twiddles and the operators' work rows in the real array), then the job register: a
# transform pending (0/1), source and destination planes, rows first, zero the other
# rows, sign (+1 forward, -1 backward), first and end row (fft.transform2d's arguments)
H_N, H_NC, H_R0, H_R1, H_NS, H_SUP, H_STAGES, H_CHI, H_W, H_CW, H_TW, H_WORK = range(12)
H_JOB = 12
J_PENDING, J_SRC, J_DST, J_ROWS_FIRST, J_ZERO, J_SIGN, J_R0, J_R1 = range(8)
HEADER = H_JOB + 8


@ti.data_oriented
class SensorKind:
    """The ti.funcs of the phase-space sensor model for one dtype (``taichi_kernels.model``);
    one instance per dtype, shared by every sensor. A sensor's data: `mr` (real: the
    complex planes, chi, W, the channel weights, the FFT twiddles, the operators' work
    rows) and `mi` (int32: the header, the FFT stages, the pupil's flat indices)."""

    _by_dtype = {}

    @classmethod
    def get(cls, dtype):
        dtype = np.dtype(dtype)
        if dtype not in cls._by_dtype:
            cls._by_dtype[dtype] = cls(dtype)
        return cls._by_dtype[dtype]

    def __init__(self, dtype):
        self.dtype = np.dtype(dtype)
        self.dt = ti.f32 if self.dtype == np.float32 else ti.f64

    # ---- helpers -----------------------------------------------------------------
    @ti.func
    def base(self, mi: ti.template(), p):
        """Real index of complex plane p's first entry."""
        return 2 * p * mi[H_N] * mi[H_N]

    @ti.func
    def schedule(self, mi: ti.template(), src, dst, rows_first, zero_rest, sign, r0, r1):
        """Leave a 2-D transform of plane src into plane dst pending."""
        mi[H_JOB + J_PENDING] = 1
        mi[H_JOB + J_SRC] = src
        mi[H_JOB + J_DST] = dst
        mi[H_JOB + J_ROWS_FIRST] = rows_first
        mi[H_JOB + J_ZERO] = zero_rest
        mi[H_JOB + J_SIGN] = sign
        mi[H_JOB + J_R0] = r0
        mi[H_JOB + J_R1] = r1

    @ti.func
    def cmul_planes(self, mr: ti.template(), mi: ti.template(), out, a, b):
        """Plane out = plane a . plane b (complex, every pixel)."""
        oa, pa, pb = self.base(mi, out), self.base(mi, a), self.base(mi, b)
        for i in range(mi[H_N] * mi[H_N]):
            xr, xi = mr[pa + 2 * i], mr[pa + 2 * i + 1]
            yr, yi = mr[pb + 2 * i], mr[pb + 2 * i + 1]
            mr[oa + 2 * i] = xr * yr - xi * yi
            mr[oa + 2 * i + 1] = xr * yi + xi * yr

    @ti.func
    def add_conj_product(self, mr: ti.template(), mi: ti.template(), c, accumulate):
        """ACC (+)= w_c conj(M_c) . B."""
        pacc, pm, pb = self.base(mi, P_ACC), self.base(mi, P_FIELDS + mi[H_NC] + c), self.base(mi, P_B)
        w = mr[mi[H_CW] + c]
        for i in range(mi[H_N] * mi[H_N]):
            xr, xi = mr[pm + 2 * i], mr[pm + 2 * i + 1]
            yr, yi = mr[pb + 2 * i], mr[pb + 2 * i + 1]
            vr, vi = w * (xr * yr + xi * yi), w * (xr * yi - xi * yr)
            if accumulate:
                vr += mr[pacc + 2 * i]
                vi += mr[pacc + 2 * i + 1]
            mr[pacc + 2 * i] = vr
            mr[pacc + 2 * i + 1] = vi

    @ti.func
    def add_real_conj_product(self, mr: ti.template(), mi: ti.template(), c, D: ti.template(), do, accumulate,
                              norm) -> ti.f64:
        """D[do:] (+)= 2 w_c Re(conj(A_c) . B); with `norm`, returns sum W D[do:]^2, summed
        as the core does: in the dtype over blocks of 1024 pixels, the blocks in double
        (so that an overflow of the norm is met alike)."""
        pa, pb, pw = self.base(mi, P_FIELDS + c), self.base(mi, P_B), mi[H_W]
        w = ti.cast(2, self.dt) * mr[mi[H_CW] + c]
        n2 = mi[H_N] * mi[H_N]
        total = 0.0
        block = ti.cast(0, self.dt)
        for i in range(n2):
            v = w * (mr[pa + 2 * i] * mr[pb + 2 * i] + mr[pa + 2 * i + 1] * mr[pb + 2 * i + 1])
            if accumulate:
                v = D[do + i] + v
            D[do + i] = v
            if norm:
                block += mr[pw + i] * v * v
                if i % 1024 == 1023 or i == n2 - 1:
                    total += ti.cast(block, ti.f64)
                    block = ti.cast(0, self.dt)
        return total

    # ---- the model protocol ----------------------------------------------------------
    @ti.func
    def set_point(self, mr: ti.template(), mi: ti.template(), j, U: ti.template(), xo):
        """Step 0: u = chi exp(-i x) on the pupil (x = U[xo:]), S = F(u) pending.
        Step 1 + c: A_c = M_c S, A_c = F^-1(A_c) pending."""
        if j == 0:
            px, pu, pchi, sup = self.base(mi, P_X), self.base(mi, P_U), mi[H_CHI], mi[H_SUP]
            for q in range(mi[H_NS]):
                i = mi[sup + q]
                x, a = U[xo + i], mr[pchi + i]
                ur, ui = a * ti.cos(x), -a * ti.sin(x)
                mr[pu + 2 * i], mr[pu + 2 * i + 1] = ur, ui
                mr[px + 2 * i], mr[px + 2 * i + 1] = ur, ui
            self.schedule(mi, P_X, P_S, 1, 1, 1, mi[H_R0], mi[H_R1])
        else:
            c = j - 1
            self.cmul_planes(mr, mi, P_FIELDS + c, P_FIELDS + mi[H_NC] + c, P_S)
            self.schedule(mi, P_FIELDS + c, P_FIELDS + c, 0, 0, -1, 0, mi[H_N])

    @ti.func
    def forward(self, mr: ti.template(), mi: ti.template(), j, D: ti.template(), do):
        """D[do:] = I(x) = sum_c w_c |A_c|^2 (one step)."""
        pa, pcw, nc = self.base(mi, P_FIELDS), mi[H_CW], mi[H_NC]
        n2 = mi[H_N] * mi[H_N]
        for i in range(n2):
            v = ti.cast(0, self.dt)
            for c in range(nc):
                p = pa + 2 * (c * n2 + i)
                v += mr[pcw + c] * (mr[p] * mr[p] + mr[p + 1] * mr[p + 1])
            D[do + i] = v

    @ti.func
    def residual(self, mr: ti.template(), mi: ti.template(), j, D: ti.template(), fo, ro) -> ti.f64:
        """D[ro:] = W (s - I(x)), s = D[fo:]; returns sum W (s - I)^2 (one step)."""
        pa, pcw, pw, nc = self.base(mi, P_FIELDS), mi[H_CW], mi[H_W], mi[H_NC]
        n2 = mi[H_N] * mi[H_N]
        # two partial sums: halves the floating-point add chain of the reduction
        total0, total1 = 0.0, 0.0
        for i2 in range((n2 + 1) // 2):
            for h in ti.static(range(2)):
                i = 2 * i2 + h
                if i < n2:
                    r = D[fo + i]
                    for c in range(nc):
                        p = pa + 2 * (c * n2 + i)
                        r = r - mr[pcw + c] * (mr[p] * mr[p] + mr[p + 1] * mr[p + 1])
                    wr = mr[pw + i] * r
                    D[ro + i] = wr
                    if ti.static(h == 0):
                        total0 += ti.cast(wr, ti.f64) * ti.cast(r, ti.f64)
                    else:
                        total1 += ti.cast(wr, ti.f64) * ti.cast(r, ti.f64)
        return total0 + total1

    @ti.func
    def adjoint_on_support(self, mr: ti.template(), mi: ti.template(), j, D: ti.template(), ro, U: ti.template(),
                           go):
        """Steps c < nc: (ACC (+)= w_(c-1) conj(M_(c-1)) B for c > 0), B = A_c . D[ro:],
        B = F(B) pending. Step nc: the last channel's term, ACC = F^-1(ACC) on the pupil's
        rows pending. Step nc + 1: U[go:] = 2 Re(i conj(u) ACC) = -2 Im(conj(u) ACC) on
        the pupil."""
        nc = mi[H_NC]
        if j <= nc:
            if j > 0:
                self.add_conj_product(mr, mi, j - 1, j > 1)
            if j < nc:
                pb, pa = self.base(mi, P_B), self.base(mi, P_FIELDS + j)
                for i in range(mi[H_N] * mi[H_N]):
                    r = D[ro + i]
                    mr[pb + 2 * i], mr[pb + 2 * i + 1] = mr[pa + 2 * i] * r, mr[pa + 2 * i + 1] * r
                self.schedule(mi, P_B, P_B, 1, 0, 1, 0, mi[H_N])
            else:
                self.schedule(mi, P_ACC, P_ACC, 0, 0, -1, mi[H_R0], mi[H_R1])
        else:
            pz, pu, sup = self.base(mi, P_ACC), self.base(mi, P_U), mi[H_SUP]
            for q in range(mi[H_NS]):
                i = mi[sup + q]
                zr, zi = mr[pz + 2 * i], mr[pz + 2 * i + 1]
                ur, ui = mr[pu + 2 * i], mr[pu + 2 * i + 1]
                U[go + i] = ti.cast(-2, self.dt) * (ur * zi - ui * zr)

    @ti.func
    def derivative(self, mr: ti.template(), mi: ti.template(), j, U: ti.template(), ho, D: ti.template(),
                   do) -> ti.f64:
        """Step 0: X = -i h u on the pupil (h = U[ho:]), V = F(X) pending. Step 1 + c:
        (D[do:] (+)= 2 w_(c-1) Re(conj(A_(c-1)) B) for c > 0), B = M_c V, B = F^-1(B)
        pending. Step nc + 1: the last channel's term; returns ||I'(x) h||_W^2."""
        nc = mi[H_NC]
        total = 0.0
        if j == 0:
            px, pu, sup = self.base(mi, P_X), self.base(mi, P_U), mi[H_SUP]
            for q in range(mi[H_NS]):
                i = mi[sup + q]
                h = U[ho + i]
                # -i h (a + i b) = h b - i h a
                mr[px + 2 * i], mr[px + 2 * i + 1] = h * mr[pu + 2 * i + 1], -h * mr[pu + 2 * i]
            self.schedule(mi, P_X, P_V, 1, 1, 1, mi[H_R0], mi[H_R1])
        else:
            if j >= 2:
                total = self.add_real_conj_product(mr, mi, j - 2, D, do, j > 2, j == nc + 1)
            if j <= nc:
                c = j - 1
                self.cmul_planes(mr, mi, P_B, P_FIELDS + nc + c, P_V)
                self.schedule(mi, P_B, P_B, 0, 0, -1, 0, mi[H_N])
        return total

    @ti.func
    def filter_grid(self, mr: ti.template(), mi: ti.template(), j, U: ti.template(), go, H: ti.template(), ho):
        """Step 0: B = U[go:] (zero off the pupil), B = F(B) pending. Step 1: B = H[ho:] . B,
        B = F^-1(B) on the pupil's rows pending. Step 2: U[go:] = Re B on the pupil."""
        n = mi[H_N]
        pb = self.base(mi, P_B)
        if j == 0:
            for i in range(mi[H_R0] * n, mi[H_R1] * n):
                mr[pb + 2 * i], mr[pb + 2 * i + 1] = U[go + i], ti.cast(0, self.dt)
            self.schedule(mi, P_B, P_B, 1, 1, 1, mi[H_R0], mi[H_R1])
        elif j == 1:
            for i in range(n * n):
                h = H[ho + i]
                mr[pb + 2 * i], mr[pb + 2 * i + 1] = mr[pb + 2 * i] * h, mr[pb + 2 * i + 1] * h
            self.schedule(mi, P_B, P_B, 0, 0, -1, mi[H_R0], mi[H_R1])
        else:
            sup = mi[H_SUP]
            for q in range(mi[H_NS]):
                i = mi[sup + q]
                U[go + i] = mr[pb + 2 * i]

    @ti.func
    def transform(self, mr: ti.template(), mi: ti.template()):
        """Run the pending transform (fft.transform2d, the model's only call of it)."""
        if mi[H_JOB + J_PENDING]:
            transform2d(self.dt, mr, mi, mi[H_STAGES], mi[H_TW], mi[H_N], self.base(mi, mi[H_JOB + J_SRC]),
                        self.base(mi, mi[H_JOB + J_DST]), self.base(mi, P_TMP), mi[H_JOB + J_ROWS_FIRST],
                        mi[H_JOB + J_R0], mi[H_JOB + J_R1], mi[H_JOB + J_ZERO], ti.cast(mi[H_JOB + J_SIGN], self.dt))
            mi[H_JOB + J_PENDING] = 0


# ---- the operators' kernel ----------------------------------------------------------
OP_INTENSITY, OP_DERIVATIVE, OP_ADJOINT = 0, 1, 2


@ti.kernel
def operate(kind: ti.template(), mr: ti.types.ndarray(ndim=1), mi: ti.types.ndarray(ndim=1), op: ti.i32,
            phi: ti.types.ndarray(ndim=2), arg: ti.types.ndarray(ndim=2), out: ti.types.ndarray(ndim=2)):
    """Sets the phase phi, then out = I(phi) (op 0), I'(phi) arg (op 1) or I'(phi)^* arg
    (op 2: W applied, zero off the pupil). Work rows in mr: x, h or the adjoint (U0, U1),
    the frame-sized result and W arg (D0, D1). One serial task."""
    n = mi[H_N]
    n2 = n * n
    u0, u1 = mi[H_WORK], mi[H_WORK] + n2
    d0, d1 = mi[H_WORK] + 2 * n2, mi[H_WORK] + 3 * n2
    n_set = mi[H_NC] + 1
    n_op = 1 if op == OP_INTENSITY else mi[H_NC] + 2
    ti.loop_config(serialize=True)
    for e in range(n_set + n_op):
        if e == 0:
            for i, j in ti.ndrange(n, n):
                mr[u0 + i * n + j] = phi[i, j]
                if op == OP_DERIVATIVE:
                    mr[u1 + i * n + j] = arg[i, j]
                elif op == OP_ADJOINT:
                    mr[d1 + i * n + j] = mr[mi[H_W] + i * n + j] * arg[i, j]
                    mr[u1 + i * n + j] = ti.cast(0, kind.dt)
        if e < n_set:
            kind.set_point(mr, mi, e, mr, u0)
        elif op == OP_INTENSITY:
            kind.forward(mr, mi, e - n_set, mr, d0)
        elif op == OP_DERIVATIVE:
            kind.derivative(mr, mi, e - n_set, mr, u1, mr, d0)
        else:
            kind.adjoint_on_support(mr, mi, e - n_set, mr, d1, mr, u1)
        kind.transform(mr, mi)
        if e == n_set + n_op - 1:
            for i, j in ti.ndrange(n, n):
                out[i, j] = mr[u1 + i * n + j] if op == OP_ADJOINT else mr[d0 + i * n + j]


class TaichiSensorCore:
    """The interface of fwfs_rt._core.SensorF32/F64 on the Taichi kernels, and a model of
    the protocol in ``taichi_kernels.model`` (unknowns: the phase on the N x N grid;
    support: the pupil's pixels)."""

    def __init__(self, pupil, masks, weights, pixel_weights, dtype, threads: int = 1):
        init(threads)
        self.dtype = np.dtype(dtype)
        self.kind = SensorKind.get(self.dtype)
        dt = self.kind.dt
        chi = np.ascontiguousarray(pupil, self.dtype)
        n = chi.shape[0]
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
        rows = on // n
        self.rows = (int(rows.min()), int(rows.max()) + 1)  # the pupil's rows r0 <= i < r1
        self.support = on.astype(np.int32)
        self.unknowns = self.data_size = n2
        self.grid_shape = (n, n)
        self.plan = FftPlan(n, self.dtype)
        # the real array
        planes = np.zeros((P_FIELDS + 2 * nc, n, n, 2), self.dtype)
        scale = 1.0 / n2  # F^-1's 1/N^2, folded into the masks
        for c, m in enumerate(masks):
            m = np.asarray(m, np.complex128) * scale
            planes[P_FIELDS + nc + c, ..., 0] = m.real
            planes[P_FIELDS + nc + c, ..., 1] = m.imag
        parts = [planes.reshape(-1), chi.reshape(-1), self.pixel_weights.reshape(-1),
                 np.asarray(weights, self.dtype).reshape(-1), self.plan.twiddles, np.zeros(4 * n2, self.dtype)]
        offsets = np.cumsum([0] + [p.size for p in parts])
        if offsets[-1] >= 2 ** 31:
            raise ValueError(f"N={n}, {nc} channels: the sensor's arrays exceed the kernels' 32-bit indices")
        self.mr = ti.ndarray(dt, (int(offsets[-1]),))
        self.mr.from_numpy(np.concatenate(parts).astype(self.dtype))
        # the int array
        header = np.zeros(HEADER, np.int64)
        header[[H_N, H_NC, H_R0, H_R1, H_NS]] = n, nc, self.rows[0], self.rows[1], on.size
        header[H_STAGES] = HEADER
        header[H_SUP] = HEADER + self.plan.stages.size
        header[[H_CHI, H_W, H_CW, H_TW, H_WORK]] = offsets[1:6]
        ints = np.concatenate([header, self.plan.stages, self.support]).astype(np.int32)
        self.mi = ti.ndarray(ti.i32, ints.shape)
        self.mi.from_numpy(ints)
        self.arrays = (self.mr, self.mi)
        self.fft_description = (f"{self.plan.description}; in one serial Taichi kernel per call; fields on "
                                f"the pupil transformed on its rows {self.rows[0]}..{self.rows[1] - 1} only")
        self.fft_may_allocate = False  # every buffer is made here; no call allocates

    def steps(self, method: int) -> int:
        """Steps of a protocol method (taichi_kernels.model)."""
        nc = self.channels
        return {protocol.SET_POINT: nc + 1, protocol.FORWARD: 1, protocol.RESIDUAL: 1,
                protocol.ADJOINT: nc + 2, protocol.DERIVATIVE: nc + 2, protocol.FILTER_GRID: 3}[method]

    def _run(self, op, phi, arg, out):
        timed_first_call(f"sensor operators ({self.dtype.name})", operate, self.kind, self.mr, self.mi, op,
                         phi, arg, out)

    def intensity(self, phi, out):
        self._run(OP_INTENSITY, phi, phi, out)

    def derivative(self, phi, h, out):
        self._run(OP_DERIVATIVE, phi, h, out)

    def adjoint(self, phi, r, out):
        self._run(OP_ADJOINT, phi, r, out)
