"""The coefficients of the float sincos in cpp/include/fwfs/sensor.hpp (detail::sincos):
minimax polynomials on [-pi/4, pi/4] for

    sin r = r + r^3 (a0 + a1 z + a2 z^2),   cos r = 1 - z/2 + z^2 (b0 + b1 z + b2 z^2),   z = r^2,

found by Lawson's iteratively reweighted least squares (weights multiplied by the error
at every round, which drives the weighted least-squares fit to the equi-ripple one):
sin fitted to its relative error, cos to its absolute error. Prints the coefficients as
float32 and the float32 evaluation's largest error against double sin and cos.

    python bench/sincos_coefficients.py
"""

import numpy as np


def lawson(a: np.ndarray, y: np.ndarray, rounds: int = 300) -> np.ndarray:
    w = np.full(len(y), 1.0 / len(y))
    for _ in range(rounds):
        s = np.sqrt(w)
        c = np.linalg.lstsq(a * s[:, None], y * s, rcond=None)[0]
        w *= np.abs(a @ c - y)
        w /= w.sum()
    return c


def main() -> None:
    r = np.linspace(1e-6, np.pi / 4, 20001)
    z = r * r
    basis = np.stack([np.ones_like(z), z, z * z], 1)
    ws = r**3 / np.sin(r)          # the residual in (sin - r) / r^3, as sin's relative error
    a = lawson(basis * ws[:, None], (np.sin(r) - r) / r**3 * ws)
    wc = z**2                      # the residual in (cos - 1 + z/2) / z^2, as cos's absolute error
    b = lawson(basis * wc[:, None], (np.cos(r) - 1 + z / 2) / z**2 * wc)
    f = np.float32
    rf = r.astype(f)
    zf = rf * rf
    sp = ((f(a[2]) * zf + f(a[1])) * zf + f(a[0])) * zf * rf + rf
    cp = ((f(b[2]) * zf + f(b[1])) * zf + f(b[0])) * zf * zf - f(0.5) * zf + f(1)
    print("sin: a0..a2 =", ", ".join(f"{f(v):.10e}f" for v in a))
    print("cos: b0..b2 =", ", ".join(f"{f(v):.10e}f" for v in b))
    print(f"float32 error on [0, pi/4]: sin {np.abs(sp - np.sin(r)).max():.3g}, "
          f"cos {np.abs(cp - np.cos(r)).max():.3g}")


if __name__ == "__main__":
    main()
