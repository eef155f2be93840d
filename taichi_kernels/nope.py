"""NOPE (paper eq. n2, docs/spec.md section 4) in Taichi, written once for any forward model of
the protocol in ``taichi_kernels.model``; with the phase-space sensor model
(``TaichiSensorCore``) it is ``fwfs_rt.Nope`` on a ``backend="taichi"`` sensor.
(No `from __future__ import annotations` here: Taichi reads the annotations.)

The iteration, guards and statuses of ``cpp/include/fwfs/nope.hpp``: start x_0 = x_-1
(flat, a given start, or the previous call's result); for k = 0, 1, ...

    psi_k   = x_k + (k-1)/(k+alpha-1) (x_k - x_(k-1))        (in the model's dtype)
    r_k     = W (s - F(psi_k)),  ||s - F(psi_k)||_W = sqrt(<s - F, W (s - F)>)
    g_k     = F'(psi_k)^* r_k             (bands: g_k <- w_b P_b g_k, b = k mod B)
    omega_k = ||g_k||^2 / ||F'(psi_k) g_k||_W^2       (steepest descent; or fixed)
    x_k+1   = psi_k + omega_k g_k

on the model's support; norms and the step in double. Stops: the iteration count, or
the discrepancy principle ||s - F(psi_k)||_W <= tau delta (then psi_k is returned).
Guards: a non-finite frame ends the call before any iteration ("non_finite_frame", the
start returned, the warm state kept); a non-finite numerator or denominator of the step
("non_finite_step"), a denominator <= 0 ("zero_step"), or a non-finite step or new
iterate ("non_finite_step") end it with the last finite iterate. Finiteness is tested
on the bits (exponent all ones), which no floating-point optimisation can fold away.

Execution: one kernel launch runs every iteration of a call (``iterate``; a launch
costs 50-100 us of Python and argument set-up, a fifth of an iteration at N = 128): a
serial loop over the iterations, each a serial loop over the iteration's schedule, rows
of (step, j) built once per solver: NOPE's own steps (extrapolation, the discrepancy
test, ||g||^2, the guarded update) and the model's method steps (``_step``), each
followed by ``kind.transform`` (the model's one FFT call site); the scalars (the residual
norm, ||g||^2, ||F' g||_W^2, the step, the status) are locals of that loop. The kernel is
compiled once per model kind. The data stay in Taichi ndarrays between calls (three per
solver: real rows x_k, x_(k-1), psi, g, the warm state, the frame, r, F' g and the band
filters; f64 options and residual norms; int32 sizes, the support and the schedule);
numpy arrays are copied in by one launch (``start``: frame, start) and out by one
(``finish``: result, residual norms, iterates). ``TaichiNopeCore.step_times`` times each
row of the schedule on its own (``time_steps``), for profiling.
"""

import math

import numpy as np

from . import import_taichi, init, timed_first_call
from . import model as protocol

ti = import_taichi()

# NOPE's own steps in the schedule
EXTRAPOLATE, CHECK_RESIDUAL, GRADIENT_NORM, UPDATE = 100, 101, 102, 103
STEP_NAMES = {EXTRAPOLATE: "extrapolate", CHECK_RESIDUAL: "check residual", GRADIENT_NORM: "gradient norm",
              UPDATE: "update", protocol.SET_POINT: "set_point", protocol.RESIDUAL: "residual",
              protocol.ADJOINT: "adjoint_on_support", protocol.DERIVATIVE: "derivative",
              protocol.FILTER_GRID: "filter_grid"}
# statuses, the order of NopeStatus in nope.hpp
COMPLETED, DISCREPANCY, ZERO_STEP, NON_FINITE_STEP, NON_FINITE_FRAME = range(5)
STATUSES = ("completed", "discrepancy", "zero_step", "non_finite_step", "non_finite_frame")
# rows of the real array: x-sized (x_k and x_(k-1) alternate between rows X0 and X1:
# x_k in X0 for even k), then s-sized, then the band filters (x-sized each)
U_X0, U_X1, U_PSI, U_G, U_WARM = range(5)
N_U = 5
D_FRAME, D_R, D_DG = range(3)
N_D = 3
# the f64 array: options, then the residual norms
F_ALPHA, F_TAU, F_BOUND, F_FIXED = range(4)
F_NORMS = 4
# the int array's header, then the support's indices, then the schedule (rows of 2)
I_NX, I_ND, I_NS, I_STEPS, I_STEEPEST, I_BANDS, I_SUP, I_SCHED = range(8)
I_HEADER = 8
# start modes
START_FLAT, START_GIVEN, START_WARM = range(3)


@ti.func
def finite(x: ti.f64) -> ti.i32:
    """1 when x is finite: its exponent bits are not all ones."""
    return ti.i32(((ti.bit_cast(x, ti.u64) >> ti.u64(52)) & ti.u64(0x7FF)) != ti.u64(0x7FF))


@ti.func
def _step(kind: ti.template(), mr: ti.template(), mi: ti.template(), nr: ti.template(), nf: ti.template(),
          ni: ti.template(), iterates: ti.template(), k, record, e, rr, num, den, status):
    """Row e of the schedule in iteration k (x_k in row X0 for even k, else X1): NOPE's
    own step or a model step, whose transform (if any) is left pending. rr, num, den: the
    iteration's sums so far (||s - F||_W^2, ||g||^2, ||F' g||_W^2), status its status;
    returns them updated."""
    dt = kind.dt
    nx, nd, ns, sup = ni[I_NX], ni[I_ND], ni[I_NS], ni[I_SUP]
    cur, prev = (U_X0, U_X1) if k % 2 == 0 else (U_X1, U_X0)
    xc, xp, psi, g = cur * nx, prev * nx, U_PSI * nx, U_G * nx
    frame, r, dg = N_U * nx + D_FRAME * nd, N_U * nx + D_R * nd, N_U * nx + D_DG * nd
    what, j = ni[ni[I_SCHED] + 2 * e], ni[ni[I_SCHED] + 2 * e + 1]
    if what == EXTRAPOLATE:
        beta = ti.cast((k - 1.0) / (k + nf[F_ALPHA] - 1.0), dt)
        for q in range(ns):
            i = ni[sup + q]
            x = nr[xc + i]
            nr[psi + i] = x + beta * (x - nr[xp + i])
    elif what == protocol.SET_POINT:
        kind.set_point(mr, mi, j, nr, psi)
    elif what == protocol.RESIDUAL:
        rr += kind.residual(mr, mi, j, nr, frame, r)
    elif what == CHECK_RESIDUAL:
        res = ti.sqrt(rr)
        nf[F_NORMS + k] = res
        if nf[F_TAU] > 0 and res <= nf[F_BOUND]:
            for q in range(ns):
                i = ni[sup + q]
                nr[xc + i] = nr[psi + i]
            status = DISCREPANCY
    elif what == protocol.ADJOINT:
        kind.adjoint_on_support(mr, mi, j, nr, r, nr, g)
    elif what == protocol.FILTER_GRID:
        hb = N_U * nx + N_D * nd + (k % ti.max(ni[I_BANDS], 1)) * nx  # band k mod B's filter
        kind.filter_grid(mr, mi, j, nr, g, nr, hb)
    elif what == GRADIENT_NORM:
        for q in range(ns):
            gi = ti.cast(nr[g + ni[sup + q]], ti.f64)
            num += gi * gi
    elif what == protocol.DERIVATIVE:
        den += kind.derivative(mr, mi, j, nr, g, nr, dg)
    elif what == UPDATE:
        omega = nf[F_FIXED]
        if ni[I_STEEPEST]:
            if not (finite(num) and finite(den)):
                status = NON_FINITE_STEP
            elif not den > 0:
                status = ZERO_STEP
            else:
                omega = num / den
        if status == COMPLETED:
            # x_(k+1) = psi + omega g over x_(k-1); x_k stays intact for a guard
            om = ti.cast(omega, dt)
            bad = 1 - finite(ti.cast(om, ti.f64))
            for q in range(ns):
                i = ni[sup + q]
                v = nr[psi + i] + om * nr[g + i]
                nr[xp + i] = v
                bad |= 1 - finite(ti.cast(v, ti.f64))
            if bad:
                status = NON_FINITE_STEP
            elif record:
                for i in range(nx):
                    iterates[k, i] = nr[xp + i]
    return rr, num, den, status


@ti.kernel
def iterate(kind: ti.template(), mr: ti.types.ndarray(ndim=1), mi: ti.types.ndarray(ndim=1),
            nr: ti.types.ndarray(ndim=1), nf: ti.types.ndarray(dtype=ti.f64, ndim=1),
            ni: ti.types.ndarray(dtype=ti.i32, ndim=1), iterates: ti.types.ndarray(ndim=2), iterations: ti.i32,
            record: ti.i32) -> ti.i32:
    """Iterations k = 0 .. iterations - 1 of NOPE on the model (kind, mr, mi), until one
    ends with a status other than COMPLETED: iteration k reads x_k in row X0 (k even) or
    X1 and writes x_(k+1) over x_(k-1). Returns status + 8 * (iterations evaluated)."""
    status = COMPLETED
    evaluated = 0
    ti.loop_config(serialize=True)
    for k in range(iterations):
        rr, num, den = 0.0, 0.0, 0.0
        for e in range(ni[I_STEPS]):
            rr, num, den, status = _step(kind, mr, mi, nr, nf, ni, iterates, k, record, e, rr, num, den, status)
            kind.transform(mr, mi)
            if status != COMPLETED:
                break
        evaluated = k + 1
        if status != COMPLETED:
            break
    return status + 8 * evaluated


@ti.kernel
def time_steps(kind: ti.template(), mr: ti.types.ndarray(ndim=1), mi: ti.types.ndarray(ndim=1),
               nr: ti.types.ndarray(ndim=1), nf: ti.types.ndarray(dtype=ti.f64, ndim=1),
               ni: ti.types.ndarray(dtype=ti.i32, ndim=1), iterates: ti.types.ndarray(ndim=2), k: ti.i32,
               e0: ti.i32, e1: ti.i32, reps: ti.i32) -> ti.f64:
    """Rows e0 <= e < e1 of iteration k's schedule, each with its transform, `reps` times
    over (for timing a step: its results are not used; returns the sums, so that nothing
    is optimised away)."""
    rr, num, den = 0.0, 0.0, 0.0
    status = COMPLETED
    ti.loop_config(serialize=True)
    for _ in range(reps):
        for e in range(e0, e1):
            rr, num, den, status = _step(kind, mr, mi, nr, nf, ni, iterates, k, 0, e, rr, num, den, status)
            kind.transform(mr, mi)
    return rr + num + den + status


@ti.kernel
def start(dt: ti.template(), nr: ti.types.ndarray(ndim=1), ni: ti.types.ndarray(dtype=ti.i32, ndim=1),
          frame: ti.types.ndarray(ndim=1), x0: ti.types.ndarray(ndim=1), mode: ti.i32) -> ti.i32:
    """Copies the frame in and sets x_0 = x_-1 (0, x0 or the warm state) in rows X0, X1;
    returns NON_FINITE_FRAME when the frame has a NaN or an infinity."""
    nx, nd = ni[I_NX], ni[I_ND]
    bad = 0
    ti.loop_config(serialize=True)
    for _ in range(1):
        for i in range(nx):
            v = ti.cast(0, dt)
            if mode == START_GIVEN:
                v = x0[i]
            elif mode == START_WARM:
                v = nr[U_WARM * nx + i]
            nr[U_X0 * nx + i] = v
            nr[U_X1 * nx + i] = v
        for i in range(nd):
            f = frame[i]
            nr[N_U * nx + D_FRAME * nd + i] = f
            bad |= 1 - finite(ti.cast(f, ti.f64))
    return NON_FINITE_FRAME if bad else COMPLETED


@ti.kernel
def finish(nr: ti.types.ndarray(ndim=1), nf: ti.types.ndarray(dtype=ti.f64, ndim=1),
           ni: ti.types.ndarray(dtype=ti.i32, ndim=1), iterates: ti.types.ndarray(ndim=2), cur: ti.i32,
           out: ti.types.ndarray(ndim=1), store: ti.i32, norms: ti.types.ndarray(dtype=ti.f64, ndim=1),
           count: ti.i32, history: ti.types.ndarray(ndim=2), recorded: ti.i32):
    """out = row cur (and the warm state when `store`); the first `count` residual norms
    and `recorded` iterates out."""
    nx = ni[I_NX]
    ti.loop_config(serialize=True)
    for _ in range(1):
        for i in range(nx):
            out[i] = nr[cur * nx + i]
            if store:
                nr[U_WARM * nx + i] = nr[cur * nx + i]
        for k in range(count):
            norms[k] = nf[F_NORMS + k]
        for k in range(recorded):
            for i in range(nx):
                history[k, i] = iterates[k, i]


class TaichiNopeCore:
    """The interface of fwfs_rt._core.NopeF32/F64 on a model of ``taichi_kernels.model``
    (``TaichiSensorCore``). step: "steepest" or "fixed" (then fixed_step [rad^2 / frame
    units^2]); tau, delta: the discrepancy principle (tau = 0: off); bands: (filter,
    weight) pairs, filters over the model's grid in FFT order."""

    def __init__(self, model, iterations, alpha, step, fixed_step, tau, delta, warm_start, bands):
        init()
        protocol.check(model)
        self.model = model
        self.iterations, self.alpha = int(iterations), float(alpha)
        if self.iterations < 1:
            raise ValueError(f"iterations: must be >= 1, got {self.iterations}")
        if not (math.isfinite(self.alpha) and self.alpha >= 3.0):
            raise ValueError(f"alpha: must be finite and >= 3, got {self.alpha}")
        if step not in ("steepest", "fixed"):
            raise ValueError(f"step: expected 'steepest' or 'fixed', got {step!r}")
        self.steepest, self.fixed_step = step == "steepest", float(fixed_step)
        if not self.steepest and not (math.isfinite(self.fixed_step) and self.fixed_step > 0):
            raise ValueError("fixed_step: must be finite and > 0")
        self.tau, self.delta, self.warm_start = float(tau), float(delta), bool(warm_start)
        if self.tau != 0.0 and not (math.isfinite(self.tau) and self.tau > 1.0):
            raise ValueError(f"tau: the discrepancy principle needs tau > 1, got {self.tau}")
        if self.tau != 0.0 and not (math.isfinite(self.delta) and self.delta >= 0.0):
            raise ValueError("delta: the noise level must be finite and >= 0")
        self.dtype = dtype = np.dtype(model.dtype)
        self._dt = dt = ti.f32 if dtype == np.float32 else ti.f64
        nx, nd = int(model.unknowns), int(model.data_size)
        self._nx, self._nd = nx, nd
        filters = []
        for b, (f, w) in enumerate(bands):
            if model.grid_shape is None or model.steps(protocol.FILTER_GRID) == 0:
                raise ValueError("bands: the frequency-dependent variant needs a model of the phase on a grid")
            f = np.asarray(f, np.float64)
            if f.size != nx:
                raise ValueError(f"bands: band {b} filter must have N*N values")
            if not (math.isfinite(float(w)) and np.all(np.isfinite(f))):
                raise ValueError("bands: filters and weights must be finite")
            # the weight and F^-1's 1/N^2 folded in
            filters.append((f.reshape(-1) * float(w) / nx).astype(dtype))
        self.bands = len(filters)
        # the real array: zero, so that g is zero off the support, always
        real = np.zeros(N_U * nx + N_D * nd + self.bands * nx, dtype)
        if filters:
            real[N_U * nx + N_D * nd:] = np.concatenate(filters)
        self._nr = ti.ndarray(dt, real.shape)
        self._nr.from_numpy(real)
        f64 = np.zeros(F_NORMS + self.iterations)
        f64[[F_ALPHA, F_TAU, F_BOUND, F_FIXED]] = self.alpha, self.tau, self.tau * self.delta, self.fixed_step
        self._nf = ti.ndarray(ti.f64, f64.shape)
        self._nf.from_numpy(f64)
        support = np.ascontiguousarray(model.support, np.int32)
        sched = np.asarray(self._schedule(model), np.int32).reshape(-1)
        header = np.zeros(I_HEADER, np.int64)
        header[[I_NX, I_ND, I_NS, I_STEPS, I_STEEPEST, I_BANDS]] = (nx, nd, support.size, sched.size // 2,
                                                                    int(self.steepest), self.bands)
        header[I_SUP], header[I_SCHED] = I_HEADER, I_HEADER + support.size
        ints = np.concatenate([header, support, sched]).astype(np.int32)
        self._ni = ti.ndarray(ti.i32, ints.shape)
        self._ni.from_numpy(ints)
        self._iterates = None                  # (iterations, nx), made on the first recording
        self._no_iterates = ti.ndarray(dt, (1, 1))
        self._no_x0 = np.zeros(1, dtype)
        self._norms_out = np.zeros(self.iterations, np.float64)
        self._no_history = np.zeros((1, 1), dtype)
        self.warm = False

    def _schedule(self, model):
        """Rows (step, j) of one iteration."""
        m = lambda method: [(method, j) for j in range(model.steps(method))]  # noqa: E731
        rows = [(EXTRAPOLATE, 0)] + m(protocol.SET_POINT) + m(protocol.RESIDUAL) + [(CHECK_RESIDUAL, 0)]
        rows += m(protocol.ADJOINT)
        if self.bands:
            rows += m(protocol.FILTER_GRID)
        if self.steepest:
            rows += [(GRADIENT_NORM, 0)] + m(protocol.DERIVATIVE)
        return rows + [(UPDATE, 0)]

    @property
    def fft_may_allocate(self) -> bool:
        """False: every buffer of the solver and its model is made at construction."""
        return bool(getattr(self.model, "fft_may_allocate", False))

    @property
    def has_warm_state(self) -> bool:
        return self.warm

    def reset(self):
        self.warm = False

    def reconstruct(self, frame, phi0, out, history=None):
        """Runs the iteration on frame; writes the result to out. Returns (iterations,
        status, residual norms); history, when given, receives x_1 ... x_iterations."""
        name = self.dtype.name
        frame = np.ascontiguousarray(frame, self.dtype).reshape(-1)
        if phi0 is not None:
            mode, x0 = START_GIVEN, np.ascontiguousarray(phi0, self.dtype).reshape(-1)
        else:
            mode, x0 = (START_WARM if self.warm_start and self.warm else START_FLAT), self._no_x0
        record = history is not None
        if record and self._iterates is None:
            self._iterates = ti.ndarray(self._dt, (self.iterations, self._nx))
        iterates = self._iterates if record else self._no_iterates
        status = timed_first_call(f"nope start ({name})", start, self._dt, self._nr, self._ni, frame, x0, mode)
        done, evaluated = 0, 0
        if status == COMPLETED:
            kind, (mr, mi) = self.model.kind, self.model.arrays
            packed = timed_first_call(f"nope iteration ({name})", iterate, kind, mr, mi, self._nr, self._nf,
                                      self._ni, iterates, self.iterations, int(record))
            status, evaluated = packed % 8, packed // 8
            done = evaluated if status == COMPLETED else evaluated - 1
        store = status != NON_FINITE_FRAME
        hist = history.reshape(history.shape[0], -1) if record else self._no_history
        flat_out = np.ascontiguousarray(out).reshape(-1)
        timed_first_call(f"nope finish ({name})", finish, self._nr, self._nf, self._ni, iterates,
                         U_X0 if done % 2 == 0 else U_X1, flat_out, int(store), self._norms_out, evaluated, hist,
                         done if record else 0)
        if not np.shares_memory(flat_out, out):
            out[...] = flat_out.reshape(out.shape)
        if store:
            self.warm = True
        return done, STATUSES[status], [float(v) for v in self._norms_out[:evaluated]]

    def step_times(self, frame, reps: int = 20, rounds: int = 7) -> list:
        """The time of each row of an iteration's schedule, its transform included: rows
        (step name, j, median [us] over `rounds` launches of `reps` repetitions each), in
        the schedule's order, at the state the last iteration of a call on `frame`
        leaves (a profiling aid: it compiles a kernel of its own; the warm state is
        dropped)."""
        import time

        out = np.zeros(self._nx, self.dtype)
        self.reconstruct(frame, None, out)
        kind, (mr, mi) = self.model.kind, self.model.arrays
        k = self.iterations - 1
        rows = np.asarray(self._schedule(self.model)).reshape(-1, 2)
        args = (kind, mr, mi, self._nr, self._nf, self._ni, self._no_iterates, k)
        timed_first_call(f"nope step timing ({self.dtype.name})", time_steps, *args, 0, 1, 1)
        result = []
        for e, (what, j) in enumerate(rows):
            samples = []
            for _ in range(rounds):
                t0 = time.perf_counter_ns()
                time_steps(*args, e, e + 1, reps)
                samples.append((time.perf_counter_ns() - t0) / 1e3 / reps)
            result.append((STEP_NAMES[int(what)], int(j), float(np.median(samples))))
        self.warm = False
        return result
