"""PCuReD's preprocessing and CuReD line integrations in Taichi kernels: the algorithm of
``cpp/include/fwfs/pcured.hpp`` (see its header), the same steps in the same order, so
that both give the same commands (tests/test_taichi.py). The preprocessing runs in
parallel over subapertures; each CuReD pass is one serial kernel (its line sweeps
depend on the lines before); the domains are combined in numpy.
(No `from __future__ import annotations` here: Taichi reads the annotations.)
"""

import numpy as np

from . import import_taichi, init

ti = import_taichi()
nd = ti.types.ndarray()


@ti.kernel
def preprocess(valid: nd, sx: nd, sy: nd, hx: nd, hy: nd, dx: nd, dy: nd):
    """dx(i, j) = sum_t hx_t sx(i, j + t), dy likewise along columns; valid pixels only."""
    n = valid.shape[0]
    lx, ly = hx.shape[0] // 2, hy.shape[0] // 2
    for i, j in valid:
        vx, vy = 0.0, 0.0
        if valid[i, j]:
            for t in range(-lx, lx + 1):
                if 0 <= j + t < n and valid[i, j + t]:
                    vx += hx[t + lx] * sx[i, j + t]
            for t in range(-ly, ly + 1):
                if 0 <= i + t < n and valid[i + t, j]:
                    vy += hy[t + ly] * sy[i + t, j]
        dx[i, j], dy[i, j] = vx, vy


@ti.kernel
def preprocess_rows(valid: nd, sx: nd, sy: nd, wx: nd, wy: nd, dx: nd, dy: nd):
    """The row-global preprocessing (docs/spec.md 9.2): dx(c, t) = sum wx[c, t, m, k, u]
    s_m(c + k - w, u) over valid inputs (m = 0: sx, 1: sy), dy(t, c) = sum wy[c, t, m, k, u]
    s_m(u, c + k - w); in parallel over chords and positions, each sum in the C++
    reference's (m, k, u) order."""
    n = valid.shape[0]
    w = wx.shape[3] // 2
    for c, t in ti.ndrange(n, n):
        vx, vy = 0.0, 0.0
        if valid[c, t]:
            for m, k, u in ti.ndrange(2, 2 * w + 1, n):
                cc = c + k - w
                if 0 <= cc < n and valid[cc, u]:
                    vx += wx[c, t, m, k, u] * (sx[cc, u] if m == 0 else sy[cc, u])
        if valid[t, c]:
            for m, k, u in ti.ndrange(2, 2 * w + 1, n):
                cc = c + k - w
                if 0 <= cc < n and valid[u, cc]:
                    vy += wy[c, t, m, k, u] * (sx[u, cc] if m == 0 else sy[u, cc])
        dx[c, t] = vx
        dy[t, c] = vy


@ti.func
def sub(valid: nd, i: ti.i32, j: ti.i32, r0: ti.i32, r1: ti.i32, c0: ti.i32, c1: ti.i32) -> ti.i32:
    res = 0
    if r0 <= i < r1 and c0 <= j < c1:
        res = valid[i, j]
    return res


@ti.kernel
def cured_pass(direction: ti.i32, r0: ti.i32, r1: ti.i32, c0: ti.i32, c1: ti.i32, valid: nd, dx: nd, dy: nd,
               seg: nd, val: nd, seg_off: nd, seg_set: nd, seg_first: nd, part: nd, count: nd):
    """One CuReD pass (direction +1: lines j - i, carrying a = dx + dy; -1: lines i + j,
    carrying -b = dy - dx) over the corner box rows r0..r1, columns c0..c1."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        lo = c0 - r1 if direction > 0 else r0 + c0
        hi = c1 - r0 if direction > 0 else r1 + c1
        segments = 0
        for q in range(lo, hi + 1):
            ilo = ti.max(r0, c0 - q if direction > 0 else q - c1)
            ihi = ti.min(r1, c1 - q if direction > 0 else q - c0)
            for i in range(ilo, ihi + 1):
                j = i + q if direction > 0 else q - i
                pi = i - 1
                pj = j - 1 if direction > 0 else j + 1
                linked = 0
                if pi >= r0:
                    linked = sub(valid, pi, pj, r0, r1, c0, c1) if direction > 0 else sub(valid, pi, j, r0, r1, c0, c1)
                if linked:
                    seg[i, j] = seg[pi, pj]
                    step = dx[pi, pj] + dy[pi, pj] if direction > 0 else -(dx[pi, j] - dy[pi, j])
                    val[i, j] = val[pi, pj] + step
                else:
                    seg[i, j] = segments
                    val[i, j] = 0.0
                    seg_off[segments] = 0.0
                    seg_set[segments] = 0
                    segments += 1
        anchored0, anchored1 = 0, 0
        for sweep in range(2):
            forward = sweep == 0
            for qq in range(hi - lo + 1):
                q = lo + qq if forward else hi - qq
                ilo = ti.max(r0, c0 - q if direction > 0 else q - c1)
                ihi = ti.min(r1, c1 - q if direction > 0 else q - c0)
                for i in range(ilo, ihi + 1):
                    j = i + q if direction > 0 else q - i
                    sgm = seg[i, j]
                    if seg_set[sgm] or seg_first[sgm]:
                        continue
                    total, m = 0.0, 0
                    for ii in range(i, ihi + 1):
                        jj = ii + q if direction > 0 else q - ii
                        if seg[ii, jj] != sgm:
                            break
                        pi, pj, si, sj, d = 0, 0, 0, 0, 0.0
                        if direction > 0:
                            pi = ii + 1 if forward else ii - 1
                            pj = jj - 1 if forward else jj + 1
                            si = ii if forward else pi
                            sj = jj - 1 if forward else jj
                        else:
                            pi = ii - 1 if forward else ii + 1
                            pj = jj - 1 if forward else jj + 1
                            si = pi if forward else ii
                            sj = pj if forward else jj
                        if r0 <= pi <= r1 and c0 <= pj <= c1 and sub(valid, si, sj, r0, r1, c0, c1):
                            if direction > 0:
                                d = dx[si, sj] - dy[si, sj]
                            else:
                                d = dx[si, sj] + dy[si, sj]
                            if not forward:
                                d = -d
                            if seg_set[seg[pi, pj]]:
                                total += val[pi, pj] + seg_off[seg[pi, pj]] + d - val[ii, jj]
                                m += 1
                    seg_first[sgm] = 1
                    if m:
                        seg_off[sgm] = total / m
                        seg_set[sgm] = 1
                for i in range(ilo, ihi + 1):
                    j = i + q if direction > 0 else q - i
                    seg_first[seg[i, j]] = 0
                if forward:
                    for i in range(ilo, ihi + 1):
                        j = i + q if direction > 0 else q - i
                        sgm = seg[i, j]
                        parity = (i + j) % 2
                        sj = j if direction > 0 else j - 1
                        step = sub(valid, i, sj, r0, r1, c0, c1)
                        done = anchored0 if parity == 0 else anchored1
                        if not seg_set[sgm] and not done and step:
                            seg_set[sgm] = 1
                            if parity == 0:
                                anchored0 = 1
                            else:
                                anchored1 = 1
        mean0, mean1, m0, m1 = 0.0, 0.0, 0, 0
        for i in range(r0, r1 + 1):
            for j in range(c0, c1 + 1):
                touched = 0
                for di in range(-1, 1):
                    for dj in range(-1, 1):
                        if sub(valid, i + di, j + dj, r0, r1, c0, c1):
                            touched = 1
                if seg_set[seg[i, j]] and touched:
                    part[i, j] = val[i, j] + seg_off[seg[i, j]]
                    count[i, j] = 1
                    if (i + j) % 2 == 0:
                        mean0 += part[i, j]
                        m0 += 1
                    else:
                        mean1 += part[i, j]
                        m1 += 1
        if m0:
            mean0 /= m0
        if m1:
            mean1 /= m1
        for i in range(r0, r1 + 1):
            for j in range(c0, c1 + 1):
                if count[i, j]:
                    part[i, j] -= mean0 if (i + j) % 2 == 0 else mean1


class TaichiPCuReD:
    """The interface of fwfs_rt._core.PCuReDF32/F64, in Taichi kernels."""

    def __init__(self, n, valid, active, taps_x, taps_y, domains=1):
        init()
        self.n, self.k = int(n), int(n) + 1
        self.valid = np.ascontiguousarray(np.asarray(valid, np.int32).reshape(n, n))
        self.active = np.asarray(active, np.int64)
        self.hx, self.hy = np.asarray(taps_x, np.float64), np.asarray(taps_y, np.float64)
        self.cuts = [d * n // domains for d in range(domains + 1)]
        k = self.k
        self.dx, self.dy = np.zeros((n, n)), np.zeros((n, n))
        self.seg, self.val = np.zeros((k, k), np.int32), np.zeros((k, k))
        self.seg_off, self.seg_set, self.seg_first = np.zeros(k * k), np.zeros(k * k, np.int32), np.zeros(k * k, np.int32)
        self.wx = self.wy = None

    def set_row_operators(self, wx, wy):
        """The row-global preprocessing in place of the taps (the core's method: wx, wy of
        shape (n, n, 2, 2w + 1, n), float64)."""
        n = self.n
        wx, wy = np.asarray(wx), np.asarray(wy)
        for name, a in (("wx", wx), ("wy", wy)):
            if a.dtype != np.float64 or a.ndim != 5 or a.shape[:3] != (n, n, 2) or a.shape[4] != n \
                    or a.shape[3] % 2 == 0 or a.shape != wx.shape:
                raise ValueError(f"{name}: expected a float64 array of shape ({n}, {n}, 2, 2w + 1, {n}), "
                                 f"got {a.dtype} {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: has a non-finite coefficient")
        self.wx, self.wy = np.ascontiguousarray(wx), np.ascontiguousarray(wy)

    @property
    def row_width(self) -> int:
        return -1 if self.wx is None else self.wx.shape[3] // 2

    @property
    def actuators(self) -> int:
        return self.active.size

    def _pass(self, direction, r0, r1, c0, c1):
        part, count = np.zeros((self.k, self.k)), np.zeros((self.k, self.k), np.int32)
        cured_pass(direction, r0, r1, c0, c1, self.valid, self.dx, self.dy, self.seg, self.val,
                   self.seg_off, self.seg_set, self.seg_first, part, count)
        return part, count

    def reconstruct(self, sx, sy, out):
        if self.wx is None:
            preprocess(self.valid, np.asarray(sx, np.float64), np.asarray(sy, np.float64), self.hx, self.hy,
                       self.dx, self.dy)
        else:
            preprocess_rows(self.valid, np.ascontiguousarray(sx, np.float64), np.ascontiguousarray(sy, np.float64),
                            self.wx, self.wy, self.dx, self.dy)
        k = self.k
        acc, hits, placed = np.zeros((k, k)), np.zeros((k, k), np.int32), np.zeros((k, k), bool)
        parity = np.add.outer(np.arange(k), np.arange(k)) % 2
        d = len(self.cuts) - 1
        for bi in range(d):
            for bj in range(d):
                r0, r1, c0, c1 = self.cuts[bi], self.cuts[bi + 1], self.cuts[bj], self.cuts[bj + 1]
                p1, n1 = self._pass(+1, r0, r1, c0, c1)
                p2, n2 = self._pass(-1, r0, r1, c0, c1)
                c = (n1 > 0).astype(np.int32) + (n2 > 0)
                box = np.zeros((k, k), bool)
                box[r0:r1 + 1, c0:c1 + 1] = True
                part = np.where(c > 0, (np.where(n1 > 0, p1, 0) + np.where(n2 > 0, p2, 0)) / np.maximum(c, 1), 0.0)
                have = box & (c > 0)
                shared = have & placed
                for p in (0, 1):
                    sel = shared & (parity == p)
                    shift = np.mean(acc[sel] / hits[sel] - part[sel]) if sel.any() else 0.0
                    put = have & (parity == p)
                    acc[put] += part[put] + shift
                hits[have] += 1
                placed |= have
        flat = np.where(hits > 0, acc / np.maximum(hits, 1), 0.0).ravel()[self.active]
        out[...] = flat - flat.mean()
