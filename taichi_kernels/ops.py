"""Pointwise Taichi kernels of the sensor model and NOPE (complex fields as separate real
and imaginary arrays; all arrays (N, N) unless said otherwise). Scalars are passed as
1-element arrays of the fields' dtype, so that one kernel serves float32 and float64
without a precision-losing cast."""

from . import import_taichi

ti = import_taichi()
nd = ti.types.ndarray()


@ti.kernel
def pupil_field(chi: nd, phi: nd, ur: nd, ui: nd):
    """u = chi exp(-i phi)."""
    for i, j in chi:
        ur[i, j] = chi[i, j] * ti.cos(phi[i, j])
        ui[i, j] = -chi[i, j] * ti.sin(phi[i, j])


@ti.kernel
def times_minus_i_h(h: nd, ur: nd, ui: nd, vr: nd, vi: nd):
    """v = -i h u."""
    for i, j in h:
        vr[i, j] = h[i, j] * ui[i, j]
        vi[i, j] = -h[i, j] * ur[i, j]


@ti.kernel
def complex_product(mr: nd, mi: nd, xr: nd, xi: nd, outr: nd, outi: nd, conj: ti.i32):
    """out = m x (conj(m) x when conj)."""
    for i, j in mr:
        a, b = mr[i, j], mi[i, j]
        if conj:
            b = -b
        outr[i, j] = a * xr[i, j] - b * xi[i, j]
        outi[i, j] = a * xi[i, j] + b * xr[i, j]


@ti.kernel
def add_real_conj_product(ar: nd, ai: nd, br: nd, bi: nd, w: nd, out: nd, first: ti.i32):
    """out (+)= w Re(conj(a) b)."""
    for i, j in ar:
        v = w[0] * (ar[i, j] * br[i, j] + ai[i, j] * bi[i, j])
        if first:
            out[i, j] = v
        else:
            out[i, j] += v


@ti.kernel
def field_times_residual(ar: nd, ai: nd, r: nd, outr: nd, outi: nd):
    """out = a r."""
    for i, j in ar:
        outr[i, j] = ar[i, j] * r[i, j]
        outi[i, j] = ai[i, j] * r[i, j]


@ti.kernel
def adjoint_output(ur: nd, ui: nd, zr: nd, zi: nd, out: nd):
    """out = 2 Re(i conj(u) z) = -2 Im(conj(u) z)."""
    for i, j in ur:
        out[i, j] = -2 * (ur[i, j] * zi[i, j] - ui[i, j] * zr[i, j])


@ti.kernel
def nesterov(phi: nd, prev: nd, beta: nd, psi: nd):
    """psi = phi + beta (phi - prev)."""
    for i, j in phi:
        psi[i, j] = phi[i, j] + beta[0] * (phi[i, j] - prev[i, j])


@ti.kernel
def residual(frame: nd, model: nd, weights: nd, r: nd) -> ti.f64:
    """r = W (frame - model); returns sum W (frame - model)^2."""
    total = 0.0
    for i, j in frame:
        d = frame[i, j] - model[i, j]
        r[i, j] = weights[i, j] * d
        total += weights[i, j] * d * d
    return total


@ti.kernel
def weighted_norm2(x: nd, weights: nd) -> ti.f64:
    total = 0.0
    for i, j in x:
        total += weights[i, j] * x[i, j] * x[i, j]
    return total


@ti.kernel
def axpy(psi: nd, omega: nd, g: nd, out: nd):
    """out = psi + omega g."""
    for i, j in psi:
        out[i, j] = psi[i, j] + omega[0] * g[i, j]
