"""numba kernels of the BHM update (private): the local design of a batch and its EM loop.

A scan's update touches a few thousand weights and runs a few dozen sparse products; in numpy
each product and each bookkeeping step of the design is a pass over memory plus a call's
overhead, which together cost more than the arithmetic. These kernels do the same operations
in compiled loops:

* :func:`local_design` builds the CSR design of points over one or more hinge lattices (and
  a bias column) restricted to the nodes the points reach, numbered in increasing flat index
  per lattice, lattices in order, the bias last (the neighbours are those of
  :meth:`potmap.features.HingeGrid.features`: the stencil offsets within the kernel radius);
* :func:`em_update` runs the Jaakkola-Jordan variational EM of
  :meth:`potmap.models.bhm.BayesianHilbertMap._update_diag`: Jacobi-preconditioned CG for the
  exact mean-field mean, the diagonal precisions, the M-step of ``xi``. The product
  ``F^T diag(2 lambda) F v`` is one pass over the rows of ``F``.

All kernels are serial and cached on disk (``cache=True``), so the JIT cost is paid once per
machine; :func:`warm_up` compiles (or loads) them, e.g. before timing.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["bounds", "local_design", "em_update", "warm_up"]


@njit(cache=True, nogil=True)
def _lam2(xi):  # pragma: no cover - compiled
    # 2 lambda(xi), lambda = tanh(xi/2) / (4 xi), series 1/8 - xi^2/96 near 0
    out = np.empty(xi.shape[0])
    for i in range(xi.shape[0]):
        a = abs(xi[i])
        if a < 1e-4:
            out[i] = 2.0 * (0.125 - a * a / 96.0)
        else:
            out[i] = 2.0 * np.tanh(a / 2.0) / (4.0 * a)
    return out


@njit(cache=True, nogil=True)
def bounds(X):  # pragma: no cover - compiled
    """``(xmin, ymin, xmax, ymax)`` of points ``X`` (n >= 1, 2) (numpy's ``X.min(0)`` on two
    columns is a slow strided reduction)."""
    x0, y0, x1, y1 = X[0, 0], X[0, 1], X[0, 0], X[0, 1]
    for i in range(1, X.shape[0]):
        x0 = min(x0, X[i, 0])
        y0 = min(y0, X[i, 1])
        x1 = max(x1, X[i, 0])
        y1 = max(y1, X[i, 1])
    return x0, y0, x1, y1


@njit(cache=True, nogil=True)
def local_design(X, origins, spacings, shapes, gs, r2, stencils, st_ptr, starts,
                 bias_index):  # pragma: no cover - compiled
    """CSR design ``(active, indptr, indices, data)`` of points ``X`` (n, 2).

    Lattice ``l`` has its first node at ``origins[l]``, spacing ``spacings[l]``, ``shapes[l]``
    nodes, exponent scale ``gs[l] = gamma * spacing**2`` and reach ``r2[l] = (radius /
    spacing)**2`` in spacings squared; its stencil offsets are ``stencils[st_ptr[l]:st_ptr[l +
    1]]`` and its first weight index ``starts[l]``. ``bias_index >= 0`` adds a bias column (the
    last) of ones, weight ``bias_index``. A neighbour is kept where it lies within the reach
    and on its lattice; its value is ``exp(-gs * d2)``.
    """
    n = X.shape[0]
    n_lat = origins.shape[0]
    counts = np.zeros(n + 1, dtype=np.int64)
    boxes = np.zeros((n_lat, 4), dtype=np.int64)
    base = np.empty((n_lat, n, 2), dtype=np.int64)
    frac = np.empty((n_lat, n, 2))
    lut_ptr = np.zeros(n_lat + 1, dtype=np.int64)
    srange = np.zeros((n_lat, 4), dtype=np.int64)  # stencil rows min, max; columns min, max
    # pass 1: each point's base cell, the window box (cut to the lattice), the window size
    for lat in range(n_lat):
        s0, s1 = st_ptr[lat], st_ptr[lat + 1]
        smin0, smin1 = stencils[s0, 0], stencils[s0, 1]
        smax0, smax1 = smin0, smin1
        for s in range(s0, s1):
            smin0 = min(smin0, stencils[s, 0])
            smin1 = min(smin1, stencils[s, 1])
            smax0 = max(smax0, stencils[s, 0])
            smax1 = max(smax1, stencils[s, 1])
        srange[lat, 0], srange[lat, 1], srange[lat, 2], srange[lat, 3] = smin0, smax0, smin1, smax1
        lo0, lo1 = 1 << 62, 1 << 62
        hi0, hi1 = -(1 << 62), -(1 << 62)
        for i in range(n):
            for a in range(2):
                u = (X[i, a] - origins[lat, a]) / spacings[lat]
                u = min(max(u, -1e15), 1e15)  # far points: no int64 overflow (never valid)
                f = np.floor(u)
                base[lat, i, a] = np.int64(f)
                frac[lat, i, a] = u - f
            lo0 = min(lo0, base[lat, i, 0])
            lo1 = min(lo1, base[lat, i, 1])
            hi0 = max(hi0, base[lat, i, 0])
            hi1 = max(hi1, base[lat, i, 1])
        lo0 = max(lo0 + smin0, 0)
        lo1 = max(lo1 + smin1, 0)
        hi0 = min(hi0 + smax0, shapes[lat, 0] - 1)
        hi1 = min(hi1 + smax1, shapes[lat, 1] - 1)
        if n == 0 or hi0 < lo0 or hi1 < lo1:
            lo0, lo1, hi0, hi1 = 0, 0, -1, -1
        boxes[lat, 0], boxes[lat, 1], boxes[lat, 2], boxes[lat, 3] = lo0, lo1, hi0, hi1
        lut_ptr[lat + 1] = lut_ptr[lat] + (hi0 - lo0 + 1) * (hi1 - lo1 + 1)
    # pass 2: each (point, offset)'s window cell (-1 where out of reach or off the lattice)
    # and feature; mark the cells reached, count each row's entries. The squared exponential
    # is separable, exp(-g (ex^2 + ey^2)) = exp(-g ex^2) exp(-g ey^2), so a point needs one exp
    # per stencil row and column instead of one per offset.
    n_off = st_ptr[n_lat]
    cell = np.full((n, n_off), -1, dtype=np.int64)
    val = np.empty((n, n_off))
    span = 0
    for s in range(n_off):
        span = max(span, abs(stencils[s, 0]), abs(stencils[s, 1]))
    ex2 = np.empty(2 * span + 1)
    ey2 = np.empty(2 * span + 1)
    kx = np.empty(2 * span + 1)
    ky = np.empty(2 * span + 1)
    lut = np.full(lut_ptr[n_lat], -1, dtype=np.int64)
    for lat in range(n_lat):
        lo0, lo1, hi0, hi1 = boxes[lat, 0], boxes[lat, 1], boxes[lat, 2], boxes[lat, 3]
        if hi0 < lo0:
            continue
        wj = hi1 - lo1 + 1
        off = lut_ptr[lat]
        g = gs[lat]
        for i in range(n):
            fx, fy = frac[lat, i, 0], frac[lat, i, 1]
            for d in range(srange[lat, 0], srange[lat, 1] + 1):
                e = fx - d
                ex2[d + span] = e * e
                kx[d + span] = np.exp(-(g * e * e))
            for d in range(srange[lat, 2], srange[lat, 3] + 1):
                e = fy - d
                ey2[d + span] = e * e
                ky[d + span] = np.exp(-(g * e * e))
            b0, b1 = base[lat, i, 0], base[lat, i, 1]
            for s in range(st_ptr[lat], st_ptr[lat + 1]):
                di, dj = stencils[s, 0], stencils[s, 1]
                if ex2[di + span] + ey2[dj + span] > r2[lat]:
                    continue
                ii = b0 + di
                jj = b1 + dj
                if ii < lo0 or ii > hi0 or jj < lo1 or jj > hi1:
                    continue
                c = off + (ii - lo0) * wj + (jj - lo1)
                cell[i, s] = c
                val[i, s] = kx[di + span] * ky[dj + span]
                lut[c] = 0
                counts[i + 1] += 1
    # number the marked cells in increasing window order, lattice by lattice
    n_active = 0
    for c in range(lut.shape[0]):
        if lut[c] == 0:
            lut[c] = n_active
            n_active += 1
        else:
            lut[c] = -1
    has_bias = bias_index >= 0
    active = np.empty(n_active + (1 if has_bias else 0), dtype=np.int64)
    for lat in range(n_lat):
        lo0, lo1, hi0, hi1 = boxes[lat, 0], boxes[lat, 1], boxes[lat, 2], boxes[lat, 3]
        if hi0 < lo0:
            continue
        wj = hi1 - lo1 + 1
        ny = shapes[lat, 1]
        for c in range(lut_ptr[lat], lut_ptr[lat + 1]):
            k = lut[c]
            if k >= 0:
                w = c - lut_ptr[lat]
                active[k] = starts[lat] + (w // wj + lo0) * ny + (w % wj + lo1)
    if has_bias:
        active[n_active] = bias_index
        for i in range(n):
            counts[i + 1] += 1
    indptr = np.empty(n + 1, dtype=np.uint32)
    indptr[0] = 0
    for i in range(n):
        counts[i + 1] += counts[i]
        indptr[i + 1] = counts[i + 1]
    nnz = counts[n]
    indices = np.empty(nnz, dtype=np.uint32)
    data = np.empty(nnz)
    # pass 3: fill the rows (lattices in order, stencil order within one, the bias last)
    for i in range(n):
        pos = counts[i]
        for s in range(n_off):
            c = cell[i, s]
            if c >= 0:
                indices[pos] = lut[c]
                data[pos] = val[i, s]
                pos += 1
        if has_bias:
            indices[pos] = n_active
            data[pos] = 1.0
    return active, indptr, indices, data


@njit(cache=True, nogil=True)
def _rows(indptr, indices, data, v, square):  # pragma: no cover - compiled
    # F v (square=False) or F**2 v (square=True)
    n = indptr.shape[0] - 1
    out = np.zeros(n)
    for i in range(n):
        s = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            d = data[k]
            s += (d * d if square else d) * v[indices[k]]
        out[i] = s
    return out


@njit(cache=True, nogil=True)
def _cols(indptr, indices, data, u, m, square):  # pragma: no cover - compiled
    # F^T u (square=False) or (F**2)^T u (square=True), F with m columns
    out = np.zeros(m)
    for i in range(indptr.shape[0] - 1):
        ui = u[i]
        for k in range(indptr[i], indptr[i + 1]):
            d = data[k]
            out[indices[k]] += (d * d if square else d) * ui
    return out


@njit(cache=True, nogil=True)
def _precision_times(indptr, indices, data, lam2, p0, v, out):  # pragma: no cover - compiled
    # out = F^T diag(lam2) F v + p0 * v, one pass over the rows
    for j in range(v.shape[0]):
        out[j] = p0[j] * v[j]
    for i in range(indptr.shape[0] - 1):
        s = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            s += data[k] * v[indices[k]]
        s *= lam2[i]
        for k in range(indptr[i], indptr[i + 1]):
            out[indices[k]] += data[k] * s


@njit(cache=True, nogil=True)
def _dot(a, b):  # pragma: no cover - compiled
    # a plain loop: numba's np.dot calls BLAS, which threads long vectors (and on a loaded
    # machine waking its thread pool costs far more than the product)
    s = 0.0
    for j in range(a.shape[0]):
        s += a[j] * b[j]
    return s


@njit(cache=True, nogil=True)
def _pcg(indptr, indices, data, lam2, p0, b, diag, x, rtol, maxiter):  # pragma: no cover
    # Jacobi-preconditioned CG on P = F^T diag(lam2) F + diag(p0), from x (updated in place)
    m = b.shape[0]
    ap = np.empty(m)
    _precision_times(indptr, indices, data, lam2, p0, x, ap)
    r = b - ap
    bnorm = np.sqrt(_dot(b, b))
    if bnorm == 0.0:
        bnorm = 1.0
    z = r / diag
    p = z.copy()
    rz = _dot(r, z)
    res = np.sqrt(_dot(r, r)) / bnorm
    it = 0
    while res > rtol and it < maxiter:
        _precision_times(indptr, indices, data, lam2, p0, p, ap)
        alpha = rz / _dot(p, ap)
        rr = 0.0
        for j in range(m):
            x[j] += alpha * p[j]
            r[j] -= alpha * ap[j]
            rr += r[j] * r[j]
        res = np.sqrt(rr) / bnorm
        it += 1
        if res <= rtol:
            break
        rz_new = 0.0
        for j in range(m):
            z[j] = r[j] / diag[j]
            rz_new += r[j] * z[j]
        beta = rz_new / rz
        for j in range(m):
            p[j] = z[j] + beta * p[j]
        rz = rz_new
    return it, res


@njit(cache=True, nogil=True)
def em_update(indptr, indices, data, y, m0, p0, n_iter, tol, rtol,
              maxiter):  # pragma: no cover - compiled
    """Variational EM of one batch on the weights its design ``F`` (CSR) touches.

    ``m0``, ``p0`` are the prior means and precisions of those weights, held fixed. Returns
    ``(mean, diag_precision, iterations, converged, change, cg_iterations)``.
    """
    m_w = m0.shape[0]
    b = p0 * m0 + _cols(indptr, indices, data, y - 0.5, m_w, False)
    # xi from the prior predictive
    fm = _rows(indptr, indices, data, m0, False)
    xi = np.sqrt(fm * fm + _rows(indptr, indices, data, 1.0 / p0, True))
    m = m0.copy()
    diag = p0.copy()
    converged = False
    change = np.inf
    it = 0
    cg_total = 0
    for it in range(1, n_iter + 1):
        lam2 = _lam2(xi)
        diag = p0 + _cols(indptr, indices, data, lam2, m_w, True)
        cg, _ = _pcg(indptr, indices, data, lam2, p0, b, diag, m, rtol, maxiter)
        cg_total += cg
        fm = _rows(indptr, indices, data, m, False)
        xi_new = np.sqrt(fm * fm + _rows(indptr, indices, data, 1.0 / diag, True))
        change = 0.0
        for i in range(xi.shape[0]):
            c = abs(xi_new[i] - xi[i]) / (1.0 + xi_new[i])
            if c > change:
                change = c
        xi = xi_new
        if change <= tol:
            converged = True
            break
    return m, diag, it, converged, change, cg_total


def warm_up() -> None:
    """Compile the kernels (or load them from numba's cache) on a tiny input."""
    X = np.array([[0.3, 0.4], [1.2, 0.7]])
    bounds(X)
    st = np.array([[0, 0], [0, 1], [1, 0], [1, 1]], dtype=np.int64)
    active, indptr, indices, data = local_design(
        X, np.zeros((1, 2)), np.ones(1), np.array([[3, 3]], dtype=np.int64), np.ones(1),
        np.full(1, 2.0), st, np.array([0, 4], dtype=np.int64), np.zeros(1, dtype=np.int64), 9)
    em_update(indptr, indices, data, np.array([1.0, 0.0]), np.zeros(active.size),
              np.ones(active.size), 2, 1e-2, 1e-5, 50)
