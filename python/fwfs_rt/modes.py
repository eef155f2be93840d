"""Low-order modes on a pupil, for naming what a sensor sees badly.

The Zernike polynomials come from aotools (``aotools.zernikeArray``, Noll order) on the
pupil's bounding box and are orthonormalised over the pupil's pixels (Gram-Schmidt in
Noll order), so that projections are exact on the discrete pupil.
"""

from __future__ import annotations

import numpy as np

__all__ = ["NOLL_NAMES", "zernike_basis", "name_mode"]

NOLL_NAMES = {
    1: "piston", 2: "tilt x", 3: "tilt y", 4: "defocus", 5: "astigmatism 45", 6: "astigmatism 0",
    7: "coma y", 8: "coma x", 9: "trefoil y", 10: "trefoil x", 11: "spherical",
    12: "secondary astigmatism 0", 13: "secondary astigmatism 45", 14: "tetrafoil 0",
    15: "tetrafoil 45",
}


def zernike_basis(pupil, count: int = 15) -> np.ndarray:
    """(count, n_p) orthonormal Zernike-like modes over the pupil pixels (Noll 1..count)."""
    from aotools import zernikeArray

    on = np.asarray(pupil) > 0
    rows, cols = np.flatnonzero(on.any(axis=1)), np.flatnonzero(on.any(axis=0))
    box = max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1)
    z = zernikeArray(count, int(box))
    full = np.zeros((count, *on.shape))
    full[:, rows[0]:rows[0] + box, cols[0]:cols[0] + box] = z[:, :on.shape[0] - rows[0],
                                                                :on.shape[1] - cols[0]]
    q, _ = np.linalg.qr(full[:, on].T)     # Gram-Schmidt in Noll order
    signs = np.sign(np.sum(q * full[:, on].T, axis=0))
    return (q * signs).T


def name_mode(mode_on_pupil, basis) -> tuple[str, float]:
    """The Zernike mode closest to a pupil vector and the fraction of its energy there."""
    v = np.asarray(mode_on_pupil, dtype=np.float64)
    v = v / np.linalg.norm(v)
    c = basis @ v
    j = int(np.argmax(np.abs(c)))
    return NOLL_NAMES.get(j + 1, f"Z{j + 1}"), float(c[j] ** 2)
