"""The BHM update compiled with numba (private): the local design of a batch and its EM loop.

A scan's update touches a few thousand weights and runs a few dozen sparse products; in numpy
each product and each bookkeeping step of the design is a pass over memory plus a call's
overhead, which together cost more than the arithmetic. These functions do the same operations
in compiled loops:

* :func:`local_design` builds the CSR design of points over one or more hinge lattices (and
  a bias column) restricted to the nodes the points reach, numbered in the order the points
  first reach them, the bias last (the neighbours are those of
  :meth:`potmap.features.HingeGrid.features`: the stencil offsets within the kernel radius);
* :func:`em_update` runs the Jaakkola-Jordan variational EM of
  :meth:`potmap.models.bhm.BayesianHilbertMap._update_diag`: Jacobi-preconditioned CG for the
  exact mean-field mean, the diagonal precisions, the M-step of ``xi``. The product
  ``F^T diag(2 lambda) F v`` is one pass over the rows of ``F``.

All functions are serial and cached on disk (``cache=True``), so the JIT cost is paid once per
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
def local_design(X, origins, spacings, shapes, gs, r2, stencils, st_ptr, starts, bias_index,
                 lut):  # pragma: no cover - compiled
    """CSR design ``(active, indptr, indices, data)`` of points ``X`` (n, 2).

    Lattice ``l`` has its first node at ``origins[l]``, spacing ``spacings[l]``, ``shapes[l]``
    nodes, exponent scale ``gs[l] = gamma * spacing**2`` and reach ``r2[l] = (radius /
    spacing)**2`` in spacings squared; its stencil offsets are ``stencils[st_ptr[l]:st_ptr[l +
    1]]`` and its first weight index ``starts[l]``. ``bias_index >= 0`` adds a bias column (the
    last) of ones, weight ``bias_index``. A neighbour is kept where it lies within the reach
    and on its lattice; its value is ``exp(-gs * d2)``. The columns are the weights reached,
    numbered in the order the points first reach them (``active[k]`` is column ``k``'s weight).

    ``lut`` (int32, one entry per lattice weight, every entry -1) is scratch space: it maps a
    weight to its column while the design is built, and is all -1 again on return, so one
    array serves every call (no per-call work proportional to the area the points span).
    """
    n = X.shape[0]
    n_lat = origins.shape[0]
    n_off = st_ptr[n_lat]
    span = 0
    for s in range(n_off):
        span = max(span, abs(stencils[s, 0]), abs(stencils[s, 1]))
    w = 2 * span + 1
    kx = np.empty(w)
    ky = np.empty(w)
    ex2 = np.empty(w)
    ey2 = np.empty(w)
    col = np.empty(n * n_off, dtype=np.int32)  # each entry's column
    val = np.empty(n * n_off)
    rowlen = np.zeros(n, dtype=np.int64)
    act = np.empty(min(n * n_off, lut.shape[0]) + 1, dtype=np.int64)
    n_active = 0
    pos = 0
    for i in range(n):
        first = pos
        for lat in range(n_lat):
            g = gs[lat]
            inv = 1.0 / spacings[lat]
            # far points: clamped, so no int64 overflow (and never on the lattice)
            u0 = min(max((X[i, 0] - origins[lat, 0]) * inv, -1e15), 1e15)
            u1 = min(max((X[i, 1] - origins[lat, 1]) * inv, -1e15), 1e15)
            f0 = np.floor(u0)
            f1 = np.floor(u1)
            b0 = np.int64(f0)
            b1 = np.int64(f1)
            nx, ny = shapes[lat, 0], shapes[lat, 1]
            if b0 + span < 0 or b0 - span >= nx or b1 + span < 0 or b1 - span >= ny:
                continue
            fx = u0 - f0
            fy = u1 - f1
            for d in range(-span, span + 1):
                e = fx - d
                ex2[d + span] = e * e
                e = fy - d
                ey2[d + span] = e * e
            if g <= 100.0:
                # the squared exponential is separable, and along one axis exp(-g (f - d)^2)
                # follows from its neighbour in d by the factor exp(+-2 g f) exp(-g (2 d - 1)):
                # 4 exps per lattice and point instead of one per stencil row and column
                kx[span] = np.exp(-g * fx * fx)
                ky[span] = np.exp(-g * fy * fy)
                ux = np.exp(2.0 * g * fx)
                uy = np.exp(2.0 * g * fy)
                dx = 1.0 / ux
                dy = 1.0 / uy
                for d in range(1, span + 1):
                    c = np.exp(-g * (2 * d - 1))
                    kx[span + d] = kx[span + d - 1] * ux * c
                    ky[span + d] = ky[span + d - 1] * uy * c
                    kx[span - d] = kx[span - d + 1] * dx * c
                    ky[span - d] = ky[span - d + 1] * dy * c
            else:  # exp(2 g f) could overflow
                for d in range(w):
                    kx[d] = np.exp(-(g * ex2[d]))
                    ky[d] = np.exp(-(g * ey2[d]))
            start = starts[lat]
            reach = r2[lat]
            for s in range(st_ptr[lat], st_ptr[lat + 1]):
                di = stencils[s, 0] + span
                dj = stencils[s, 1] + span
                if ex2[di] + ey2[dj] > reach:
                    continue
                ii = b0 + di - span
                jj = b1 + dj - span
                if ii < 0 or ii >= nx or jj < 0 or jj >= ny:
                    continue
                weight = start + ii * ny + jj
                k = lut[weight]
                if k < 0:
                    k = n_active
                    lut[weight] = k
                    act[k] = weight
                    n_active += 1
                col[pos] = k
                val[pos] = kx[di] * ky[dj]
                pos += 1
        rowlen[i] = pos - first
    for k in range(n_active):
        lut[act[k]] = -1
    has_bias = bias_index >= 0
    nb = 1 if has_bias else 0
    indptr = np.empty(n + 1, dtype=np.uint32)
    indices = np.empty(pos + nb * n, dtype=np.uint32)
    data = np.empty(pos + nb * n)
    q = 0
    src = 0
    indptr[0] = 0
    for i in range(n):
        for k in range(src, src + rowlen[i]):
            indices[q] = col[k]
            data[q] = val[k]
            q += 1
        src += rowlen[i]
        if has_bias:
            indices[q] = n_active
            data[q] = 1.0
            q += 1
        indptr[i + 1] = q
    if has_bias:
        act[n_active] = bias_index
        n_active += 1
    return act[:n_active].copy(), indptr, indices, data


@njit(cache=True, nogil=True)
def _rows(indptr, indices, data, v, w):  # pragma: no cover - compiled
    # F v and F**2 w in one pass over the rows
    n = indptr.shape[0] - 1
    fv = np.empty(n)
    f2w = np.empty(n)
    for i in range(n):
        s = 0.0
        s2 = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            d = data[k]
            j = indices[k]
            s += d * v[j]
            s2 += d * d * w[j]
        fv[i] = s
        f2w[i] = s2
    return fv, f2w


@njit(cache=True, nogil=True)
def _cols(indptr, indices, data, u, m):  # pragma: no cover - compiled
    # F^T u, F with m columns
    out = np.zeros(m)
    for i in range(indptr.shape[0] - 1):
        ui = u[i]
        for k in range(indptr[i], indptr[i + 1]):
            out[indices[k]] += data[k] * ui
    return out


@njit(cache=True, nogil=True)
def _precision_times(indptr, indices, data, lam2, p0, v, out):  # pragma: no cover - compiled
    # out = F^T diag(lam2) F v + p0 * v, one pass over the rows; a row's product uses four
    # partial sums (a single chain of dependent adds is latency-bound: about 25 % slower)
    for j in range(v.shape[0]):
        out[j] = p0[j] * v[j]
    for i in range(indptr.shape[0] - 1):
        a = indptr[i]
        b = indptr[i + 1]
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        k = a
        while k + 3 < b:
            s0 += data[k] * v[indices[k]]
            s1 += data[k + 1] * v[indices[k + 1]]
            s2 += data[k + 2] * v[indices[k + 2]]
            s3 += data[k + 3] * v[indices[k + 3]]
            k += 4
        while k < b:
            s0 += data[k] * v[indices[k]]
            k += 1
        s = ((s0 + s1) + (s2 + s3)) * lam2[i]
        for k in range(a, b):
            out[indices[k]] += data[k] * s


@njit(cache=True, nogil=True)
def _precision_diag(indptr, indices, data, lam2, p0, v, out, diag):  # pragma: no cover
    # out = (F^T diag(lam2) F + diag(p0)) v as _precision_times, and in the same pass the
    # diagonal of that matrix, diag = p0 + (F**2)^T lam2 (an E-step's first product and its
    # Jacobi preconditioner)
    for j in range(v.shape[0]):
        out[j] = p0[j] * v[j]
        diag[j] = p0[j]
    for i in range(indptr.shape[0] - 1):
        a = indptr[i]
        b = indptr[i + 1]
        s = 0.0
        for k in range(a, b):
            s += data[k] * v[indices[k]]
        li = lam2[i]
        s *= li
        for k in range(a, b):
            d = data[k]
            j = indices[k]
            out[j] += d * s
            diag[j] += d * d * li


@njit(cache=True, nogil=True)
def _dot(a, b):  # pragma: no cover - compiled
    # a plain loop: numba's np.dot calls BLAS, which threads long vectors (and on a loaded
    # machine waking its thread pool costs far more than the product)
    s = 0.0
    for j in range(a.shape[0]):
        s += a[j] * b[j]
    return s


@njit(cache=True, nogil=True)
def _pcg(indptr, indices, data, lam2, p0, b, diag, x, rtol, maxiter, ap):  # pragma: no cover
    # Jacobi-preconditioned CG on P = F^T diag(lam2) F + diag(p0), from x (updated in place);
    # ap holds P x on entry (scratch afterwards)
    m = b.shape[0]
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
    b = p0 * m0 + _cols(indptr, indices, data, y - 0.5, m_w)
    # xi from the prior predictive
    fm, fv = _rows(indptr, indices, data, m0, 1.0 / p0)
    xi = np.sqrt(fm * fm + fv)
    m = m0.copy()
    diag = p0.copy()
    ap = np.empty(m_w)
    converged = False
    change = np.inf
    it = 0
    cg_total = 0
    for it in range(1, n_iter + 1):
        lam2 = _lam2(xi)
        diag = np.empty(m_w)
        _precision_diag(indptr, indices, data, lam2, p0, m, ap, diag)
        cg, _ = _pcg(indptr, indices, data, lam2, p0, b, diag, m, rtol, maxiter, ap)
        cg_total += cg
        fm, fv = _rows(indptr, indices, data, m, 1.0 / diag)
        xi_new = np.sqrt(fm * fm + fv)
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
    """Compile these functions (or load them from numba's cache) on a tiny input."""
    X = np.array([[0.3, 0.4], [1.2, 0.7]])
    bounds(X)
    st = np.array([[0, 0], [0, 1], [1, 0], [1, 1]], dtype=np.int64)
    active, indptr, indices, data = local_design(
        X, np.zeros((1, 2)), np.ones(1), np.array([[3, 3]], dtype=np.int64), np.ones(1),
        np.full(1, 2.0), st, np.array([0, 4], dtype=np.int64), np.zeros(1, dtype=np.int64), 9,
        np.full(9, -1, dtype=np.int32))
    em_update(indptr, indices, data, np.array([1.0, 0.0]), np.zeros(active.size),
              np.ones(active.size), 2, 1e-2, 1e-5, 50)


def lattice_arrays(blocks, n_lattice: int, bias: bool) -> tuple:
    """The lattices ``blocks`` (``(HingeGrid, first weight index)`` pairs) as the arguments of
    :func:`local_design` after ``X``, a bias column when ``bias``."""
    sts = [g.stencil() for g, _ in blocks]
    return (
        np.array([g.origin for g, _ in blocks], dtype=np.float64),
        np.array([g.spacing for g, _ in blocks], dtype=np.float64),
        np.array([g.shape for g, _ in blocks], dtype=np.int64),
        np.array([g.gamma * g.spacing ** 2 for g, _ in blocks], dtype=np.float64),
        np.array([(g.radius / g.spacing) ** 2 for g, _ in blocks], dtype=np.float64),
        np.ascontiguousarray(np.vstack(sts), dtype=np.int64),
        np.concatenate([[0], np.cumsum([st.shape[0] for st in sts])]).astype(np.int64),
        np.array([start for _, start in blocks], dtype=np.int64),
        int(n_lattice) if bias else -1,
        # the compiled scratch map of weights to columns (all -1 between calls)
        np.full(n_lattice, -1, dtype=np.int32),
    )
