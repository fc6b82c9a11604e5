"""Compiled kernels of the ENMPC's SQP (:mod:`lqmpc.nmpc`), each next to its numpy twin.

The per-iteration hot path of :class:`lqmpc.nmpc.NonlinearMPC` on its fixed-pattern sparse
QP (layout :class:`lqmpc.nmpc.layout.SparseNLPQP`, rows ``lo ≤ A z ≤ hi`` with multipliers
``y``, ``y < 0`` at a lower and ``y > 0`` at an upper bound):

* :func:`kkt_residual`: the scaled KKT residual of the NLP (stationarity with the exact
  Jacobians, dynamics defect, primal feasibility, dual sign and complementarity) and the
  count of weakly active inequalities;
* :func:`identify_active_set`: the active set read from a primal-dual point;
* :func:`active_set_update`: the optimality certificate of an equality-constrained QP
  solution, or the primal-dual active-set update;
* :func:`kkt_select`: the CSC arrays of the KKT matrix ``[[P, A_aᵀ], [A_a, 0]]`` restricted
  to the active rows.

Each public name is the compiled kernel (``*_nb``) when numba imports
(:data:`lqmpc.kernels._numba.HAVE_NUMBA`) and the numpy twin (``*_numpy``, same semantics,
tested against the kernel) otherwise.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ._numba import HAVE_NUMBA, njit

__all__ = [
    "HAVE_NUMBA",
    "kkt_residual",
    "kkt_residual_nb",
    "kkt_residual_numpy",
    "identify_active_set",
    "identify_active_set_nb",
    "identify_active_set_numpy",
    "active_set_update",
    "active_set_update_nb",
    "active_set_update_numpy",
    "kkt_select",
    "kkt_select_nb",
    "kkt_select_numpy",
]

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------- KKT residual


@njit
def csc_matvec_nb(indptr, indices, data, x, nrows):  # noqa: D103 - compiled helper
    out = np.zeros(nrows)
    for j in range(indptr.size - 1):
        xj = x[j]
        for e in range(indptr[j], indptr[j + 1]):
            out[indices[e]] += data[e] * xj
    return out


@njit
def kkt_residual_nb(Pp, Pi, Px, Tp, Ti, Tx, Ap, Ai, Ax, z, y, q, lo, hi, F, X, ineq):  # noqa: D103
    n = z.size
    m = y.size
    grad = csc_matvec_nb(Pp, Pi, Px, z, n)
    aty = csc_matvec_nb(Tp, Ti, Tx, y, n)
    Az = csc_matvec_nb(Ap, Ai, Ax, z, m)
    gmax = 0.0
    smax = 0.0
    for i in range(n):
        g = grad[i] + q[i]
        gmax = max(gmax, abs(g))
        smax = max(smax, abs(g + aty[i]))
    ymax = 0.0
    for i in range(m):
        ymax = max(ymax, abs(y[i]))
    scale_d = 1.0 + max(gmax, ymax)
    r_stat = smax / scale_d
    dmax = 0.0
    for k in range(F.shape[0]):
        for i in range(F.shape[1]):
            dmax = max(dmax, abs(F[k, i] - X[k + 1, i]))
    xmax = 0.0
    for k in range(X.shape[0]):
        for i in range(X.shape[1]):
            xmax = max(xmax, abs(X[k, i]))
    r_dyn = dmax / (1.0 + xmax)
    r_feas = 0.0
    r_comp = 0.0
    ytol = 1e-7 * scale_d
    n_weak = 0
    for r in range(m):
        if not ineq[r]:
            continue
        a, lr, hr, yr = Az[r], lo[r], hi[r], y[r]
        sc = 1.0 + abs(a)
        r_feas = max(r_feas, (lr - a) / sc, (a - hr) / sc)
        if yr < 0:
            r_comp = max(r_comp, -yr * min(abs(a - lr), 1e6))
            if not np.isfinite(lr):
                r_comp = max(r_comp, -yr)
        elif yr > 0:
            r_comp = max(r_comp, yr * min(abs(hr - a), 1e6))
            if not np.isfinite(hr):
                r_comp = max(r_comp, yr)
        at = abs(a - lr) <= 1e-7 * sc or abs(a - hr) <= 1e-7 * sc
        if at and lr != hr and abs(yr) <= ytol:
            n_weak += 1
    r_comp = r_comp / scale_d
    res = max(max(r_stat, r_dyn), max(r_feas, r_comp))
    return res, r_stat, r_dyn, n_weak


def kkt_residual_numpy(Pp: NDArray, Pi: NDArray, Px: Array, Tp: NDArray, Ti: NDArray,
                       Tx: Array, Ap: NDArray, Ai: NDArray, Ax: Array, z: Array, y: Array,
                       q: Array, lo: Array, hi: Array, F: Array, X: Array, ineq: NDArray
                       ) -> tuple[float, float, float, int]:
    """Scaled KKT residual of the NLP at ``(z, y)``: ``(residual, stat, dyn, n_weak)``.

    Parameters
    ----------
    Pp, Pi, Px : ndarray
        CSC arrays of the full symmetric QP Hessian ``P`` (``n × n``).
    Tp, Ti, Tx : ndarray
        CSC arrays of ``Aᵀ`` (``n × m``).
    Ap, Ai, Ax : ndarray
        CSC arrays of the constraint matrix ``A`` (``m × n``), linearised at ``z``.
    z, y : ndarray
        Primal point (the QP layout) and row multipliers.
    q : ndarray
        Linear term of the QP at ``z``: ``P z + q = ∇J(z)`` (the curvature cancels at the
        linearisation point).
    lo, hi : ndarray
        Row bounds.
    F, X : ndarray
        ``f(x_k, u_k) + c_f`` (``(N, nx)``) and the states (``(N+1, nx)``).
    ineq : ndarray of bool
        The inequality rows.

    Returns
    -------
    residual : float
        ``max`` of the stationarity ``‖∇J + Aᵀy‖∞ / (1 + max(‖∇J‖∞, ‖y‖∞))``, the dynamics
        defect ``‖F − X₁..N‖∞ / (1 + ‖X‖∞)``, the relative primal infeasibility and the
        scaled complementarity / dual-sign violation.
    stat, dyn : float
        The stationarity and dynamics parts.
    n_weak : int
        Inequalities at a bound (relative ``1e-7``) with ``|y| ≤ 1e-7 (1 + max(‖∇J‖∞,
        ‖y‖∞))``, equalities excluded.
    """
    n, m = z.size, y.size
    Pfull = sp.csc_matrix((Px, Pi, Pp), shape=(n, n))
    AT = sp.csc_matrix((Tx, Ti, Tp), shape=(n, m))
    Am = sp.csc_matrix((Ax, Ai, Ap), shape=(m, n))
    grad = Pfull @ z + q  # = ∇J(z): the curvature cancels at z = z̄
    stat = grad + AT @ y
    scale_d = 1.0 + max(np.abs(grad).max(initial=0.0), np.abs(y).max(initial=0.0))
    r_stat = float(np.abs(stat).max(initial=0.0)) / scale_d
    defect = F - X[1:]
    r_dyn = float(np.abs(defect).max()) / (1.0 + float(np.abs(X).max()))
    Az = Am @ z
    rows = np.flatnonzero(ineq)
    Azr, lr, hr, yr = Az[rows], lo[rows], hi[rows], y[rows]
    sc = 1.0 + np.abs(Azr)
    with np.errstate(invalid="ignore"):
        r_feas = max(float(np.max((lr - Azr) / sc, initial=0.0)),
                     float(np.max((Azr - hr) / sc, initial=0.0)))
        gap_lo = np.where(yr < 0, -yr * np.minimum(np.abs(Azr - lr), 1e6), 0.0)
        gap_hi = np.where(yr > 0, yr * np.minimum(np.abs(hr - Azr), 1e6), 0.0)
        # a nonzero multiplier on an unbounded side is a dual-sign violation
        bad = np.where((yr < 0) & ~np.isfinite(lr), -yr, 0.0) + np.where(
            (yr > 0) & ~np.isfinite(hr), yr, 0.0)
    r_comp = max(float(gap_lo.max(initial=0.0)), float(gap_hi.max(initial=0.0)),
                 float(bad.max(initial=0.0))) / scale_d
    res = max(r_stat, r_dyn, r_feas, r_comp)
    ytol = 1e-7 * scale_d
    with np.errstate(invalid="ignore"):
        at = (np.abs(Azr - lr) <= 1e-7 * sc) | (np.abs(Azr - hr) <= 1e-7 * sc)
    eq = lr == hr
    n_weak = int(np.count_nonzero(at & ~eq & (np.abs(yr) <= ytol)))
    return res, r_stat, r_dyn, n_weak


# ---------------------------------------------------------------------------- active set


@njit
def identify_active_set_nb(Az, y, lo, hi):  # noqa: D103 - twin of identify_active_set_numpy
    m = y.size
    ymax = 0.0
    for i in range(m):
        ymax = max(ymax, abs(y[i]))
    ymax += 1.0
    ytol = 1e-7 * ymax
    low = np.zeros(m, dtype=np.bool_)
    up = np.zeros(m, dtype=np.bool_)
    for i in range(m):
        ptol = 1e-6 * (1.0 + abs(Az[i]))
        if lo[i] == hi[i]:
            low[i] = True
            continue
        low[i] = y[i] < -ytol or (abs(Az[i] - lo[i]) < ptol and y[i] < 0)
        up[i] = y[i] > ytol or (abs(Az[i] - hi[i]) < ptol and y[i] > 0)
    return low, up, ymax


def identify_active_set_numpy(Az: Array, y: Array, lo: Array, hi: Array
                              ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], float]:
    """Active set read from a primal-dual point: ``(low, up, 1 + ‖y‖∞)``.

    A row is active at its lower bound when it is an equality, has a multiplier
    ``y < −1e-7 (1 + ‖y‖∞)``, or lies at the bound (relative ``1e-6``) with ``y < 0``;
    likewise at its upper bound with ``y > 0``.
    """
    ymax = 1.0 + np.abs(y).max(initial=0.0)
    ytol = 1e-7 * ymax
    ptol = 1e-6 * (1.0 + np.abs(Az))
    eq = lo == hi
    with np.errstate(invalid="ignore"):
        low = eq | (y < -ytol) | ((np.abs(Az - lo) < ptol) & (y < 0))
        up = ~eq & ((y > ytol) | ((np.abs(Az - hi) < ptol) & (y > 0)))
    return low, up, float(ymax)


@njit
def active_set_update_nb(Azr, yr, lo, hi, low, up, ymax):  # noqa: D103 - twin of the numpy one
    m = yr.size
    ok = True
    new_low = np.empty(m, dtype=np.bool_)
    new_up = np.empty(m, dtype=np.bool_)
    for i in range(m):
        eq = lo[i] == hi[i]
        tol = 1e-9 * (1.0 + abs(Azr[i]))
        viol_lo = Azr[i] < lo[i] - tol
        viol_hi = Azr[i] > hi[i] + tol
        wrong_lo = low[i] and not eq and yr[i] > 1e-9 * ymax
        wrong_up = up[i] and yr[i] < -1e-9 * ymax
        if viol_lo or viol_hi or wrong_lo or wrong_up:
            ok = False
        new_low[i] = (low[i] and not wrong_lo) or (viol_lo and not up[i])
        new_up[i] = (up[i] and not wrong_up) or (viol_hi and not new_low[i])
    if ok:
        return True
    for i in range(m):
        low[i] = new_low[i]
        up[i] = new_up[i]
    return False


def active_set_update_numpy(Azr: Array, yr: Array, lo: Array, hi: Array,
                            low: NDArray[np.bool_], up: NDArray[np.bool_], ymax: float) -> bool:
    """Certify the equality-constrained solution or update ``low, up`` in place.

    Returns True when ``Azr`` is feasible (relative ``1e-9``) and every multiplier has the
    right sign (``1e-9 ymax``): the QP's optimality certificate. Otherwise the rows with a
    wrong-signed multiplier leave and the violated rows enter (primal-dual active-set step).
    """
    eq = lo == hi
    tol = 1e-9 * (1.0 + np.abs(Azr))
    with np.errstate(invalid="ignore"):
        viol_lo = Azr < lo - tol
        viol_hi = Azr > hi + tol
    wrong_lo = low & ~eq & (yr > 1e-9 * ymax)
    wrong_up = up & (yr < -1e-9 * ymax)
    if not (viol_lo.any() or viol_hi.any() or wrong_lo.any() or wrong_up.any()):
        return True
    new_low = (low & ~wrong_lo) | (viol_lo & ~up)
    up[:] = (up & ~wrong_up) | (viol_hi & ~new_low)
    low[:] = new_low
    return False


# ---------------------------------------------------------------------------- KKT matrix


@njit
def kkt_select_nb(K_rows, K_cols, K_src, vals, keep):  # noqa: D103 - twin of kkt_select_numpy
    nk = keep.size
    remap = np.empty(nk, dtype=np.int64)
    c = 0
    for i in range(nk):
        remap[i] = c
        if keep[i]:
            c += 1
    size = c
    cnt = 0
    for e in range(K_rows.size):
        if keep[K_rows[e]] and keep[K_cols[e]]:
            cnt += 1
    data = np.empty(cnt)
    indices = np.empty(cnt, dtype=np.int32)
    indptr = np.zeros(size + 1, dtype=np.int32)
    t = 0
    for e in range(K_rows.size):
        r, col = K_rows[e], K_cols[e]
        if keep[r] and keep[col]:
            data[t] = vals[K_src[e]]
            indices[t] = remap[r]
            indptr[remap[col] + 1] += 1
            t += 1
    for j in range(size):
        indptr[j + 1] += indptr[j]
    return data, indices, indptr


def kkt_select_numpy(K_rows: NDArray, K_cols: NDArray, K_src: NDArray, vals: Array,
                     keep: NDArray[np.bool_]) -> tuple[Array, NDArray, NDArray]:
    """CSC arrays ``(data, indices, indptr)`` of the rows and columns ``keep`` of the KKT.

    ``K_rows, K_cols`` are the row and column of every stored entry of the full KKT
    pattern (CSC order) and ``K_src`` the position of its value in ``vals``.
    """
    remap = np.cumsum(keep) - 1
    sel = keep[K_rows] & keep[K_cols]
    data = vals[K_src[sel]]
    counts = np.bincount(K_cols[sel], minlength=keep.size)[keep]
    indptr = np.zeros(counts.size + 1, dtype=np.int32)
    np.cumsum(counts, out=indptr[1:])
    return data, remap[K_rows[sel]].astype(np.int32), indptr


if HAVE_NUMBA:  # pragma: no cover - the choice depends on the installation
    kkt_residual = kkt_residual_nb
    identify_active_set = identify_active_set_nb
    active_set_update = active_set_update_nb
    kkt_select = kkt_select_nb
else:  # pragma: no cover
    kkt_residual = kkt_residual_numpy
    identify_active_set = identify_active_set_numpy
    active_set_update = active_set_update_numpy
    kkt_select = kkt_select_numpy
