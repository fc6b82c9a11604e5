"""Verification of a QP solution and the exact re-solve on its active set.

* :func:`kkt_check`: the scaled KKT residual, the weakly active rows and the objective (the
  compiled test of :mod:`lqmpc.kernels.kkt`; its numpy twin for sparse data);
* :func:`refine`: the exact primal-dual point on the active set identified from ``(z, y)``,
  with a primal-dual repair of the working set;
* :func:`active_sets`: the strongly and weakly active constraints (for the sensitivities);
* :func:`licq`: whether the constraints at their bounds are linearly independent.

``data``/``vec`` are :class:`~lqmpc.mpc.qp.QPData`/:class:`~lqmpc.mpc.qp.QPVectors`;
``builder`` supplies ``n``, ``n_bounded``. Dual convention: :mod:`lqmpc.mpc.qp`.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..kernels.kkt import kkt_dense, kkt_dense_numpy

__all__ = ["active_sets", "refine", "kkt_check", "licq", "backend_licq", "interior_weak"]


def active_sets(vec, data, builder, z, y, tol):
    """Strongly active simple bounds / general rows and the number of weakly active ones."""
    nb = builder.n_bounded
    yb, yg = y[:nb], y[nb:]
    Cz = data.C @ z
    zb = z[:nb]
    scale_b = 1.0 + np.abs(zb)
    scale_g = 1.0 + np.abs(Cz)
    ytol = 1e3 * tol * (1.0 + np.max(np.abs(y), initial=0.0))
    ptol_b = 1e3 * tol * scale_b
    ptol_g = 1e3 * tol * scale_g
    eq_b = vec.lb == vec.ub
    eq_g = vec.l == vec.u
    at_b = eq_b | (np.abs(zb - vec.lb) <= ptol_b) | (np.abs(zb - vec.ub) <= ptol_b)
    at_g = eq_g | (np.abs(Cz - vec.l) <= ptol_g) | (np.abs(Cz - vec.u) <= ptol_g)
    act_b = eq_b | (at_b & (np.abs(yb) > ytol))
    act_g = eq_g | (at_g & (np.abs(yg) > ytol))
    n_weak = int(np.count_nonzero(at_b & ~act_b) + np.count_nonzero(at_g & ~act_g))
    return act_b, act_g, n_weak


def refine(data, vec, builder, z, y, tol, max_repairs: int = 8):
    """Exact primal-dual solution on an active set identified from ``(z, y)``; None on failure.

    The starting working set is read from the duals' signs (and the primal at its bound).
    The equality-constrained QP on it is solved exactly (KKT system); if the result is
    primal infeasible the most violated constraint joins the working set, if a multiplier
    has the wrong sign the worst one leaves it (a primal-dual active-set repair), until the
    point is primal and dual feasible or ``max_repairs`` is reached.
    """
    nb, n = builder.n_bounded, builder.n
    yb, yg = y[:nb], y[nb:]
    Cz = data.C @ z
    zb = z[:nb]
    ytol = 1e-7 * (1.0 + np.max(np.abs(y), initial=0.0))
    ptol = 1e-6
    eq_b = vec.lb == vec.ub
    eq_g = vec.l == vec.u
    # working set: +1 upper, -1 lower, 0 inactive (equalities are -1 with l = u)
    wb = np.zeros(nb, dtype=int)
    wg = np.zeros(yg.size, dtype=int)
    wb[(yb < -ytol) | ((np.abs(zb - vec.lb) < ptol) & (yb < 0))] = -1
    wb[(yb > ytol) | ((np.abs(zb - vec.ub) < ptol) & (yb > 0))] = 1
    wg[(yg < -ytol) | ((np.abs(Cz - vec.l) < ptol) & (yg < 0))] = -1
    wg[(yg > ytol) | ((np.abs(Cz - vec.u) < ptol) & (yg > 0))] = 1
    wb[eq_b] = -1
    wg[eq_g] = -1
    sparse = sp.issparse(data.P)
    if sparse:
        Pf = data.P + sp.triu(data.P, 1).T
        Ib = sp.eye(nb, n, format="csr")
        Cr = sp.csr_matrix(data.C)
    else:
        Ib = np.eye(nb, n)
    scale = 1.0 + np.max(np.abs(y), initial=0.0)
    for _ in range(max_repairs):
        rb = np.flatnonzero(wb)
        rg = np.flatnonzero(wg)
        bb = np.where(wb[rb] < 0, vec.lb[rb], vec.ub[rb])
        bg = np.where(wg[rg] < 0, vec.l[rg], vec.u[rg])
        if not (np.all(np.isfinite(bb)) and np.all(np.isfinite(bg))):
            return None
        rhs = np.concatenate([-vec.q, bb, bg])
        try:
            if sparse:
                Ca = sp.vstack([Ib[rb], Cr[rg]], format="csc")
                K = sp.bmat([[Pf, Ca.T], [Ca, None]], format="csc")
                sol = spla.splu(K).solve(rhs)
            else:
                Ca = np.vstack([Ib[rb], data.C[rg]])
                na = Ca.shape[0]
                K = np.block([[data.P, Ca.T], [Ca, np.zeros((na, na))]])
                # numpy, not scipy.linalg.solve: the latter leaks ~700 B on every
                # LinAlgError (scipy 1.17.1), and singular working sets are routine here
                sol = np.linalg.solve(K, rhs)
        except (RuntimeError, np.linalg.LinAlgError, sla.LinAlgError, ValueError):
            return None
        if not np.all(np.isfinite(sol)):
            return None
        z_new = sol[:n]
        lam = sol[n:]
        y_new = np.zeros_like(y)
        y_new[rb] = lam[: rb.size]
        y_new[nb + rg] = lam[rb.size :]
        # primal violations of rows outside the working set
        zbn = z_new[:nb]
        Czn = data.C @ z_new
        pscale = 1e-9 * (1.0 + np.max(np.abs(z_new), initial=0.0))
        viol = np.concatenate([
            np.where(wb == 0, np.maximum(vec.lb - zbn, zbn - vec.ub), 0.0),
            np.where(wg == 0, np.maximum(vec.l - Czn, Czn - vec.u), 0.0),
        ])
        # wrong-signed multipliers in the working set (equalities are free)
        sgn = np.concatenate([np.where(eq_b, 0, wb), np.where(eq_g, 0, wg)])
        wrong = np.where(sgn != 0, -sgn * y_new, 0.0)
        worst_v = int(np.argmax(viol)) if viol.size else 0
        worst_d = int(np.argmax(wrong)) if wrong.size else 0
        if viol.size and viol[worst_v] > pscale:
            zz = np.concatenate([zbn, Czn])
            lo = np.concatenate([vec.lb, vec.l])
            side = -1 if zz[worst_v] < lo[worst_v] else 1
            if worst_v < nb:
                wb[worst_v] = side
            else:
                wg[worst_v - nb] = side
            continue
        if wrong.size and wrong[worst_d] > 1e-9 * scale:
            if worst_d < nb:
                wb[worst_d] = 0
            else:
                wg[worst_d - nb] = 0
            continue
        return z_new, y_new
    return None


def kkt_check(data, vec, builder, z, y, tol):
    """Return ``(residual, n_weakly_active, ½zᵀPz + qᵀz)``.

    The residual is the max of stationarity ``‖Pz + q + [I 0]ᵀy_b + Cᵀy_g‖∞``, primal
    infeasibility and complementarity/dual-sign violation (``y < 0`` only at an active lower
    bound, ``y > 0`` only at an active upper bound), each scaled by the data magnitude.
    A constraint is weakly active when it is at its bound (within ``1e3·tol``) with a
    multiplier below ``1e3·tol`` (relative); equality rows never are.
    """
    if not sp.issparse(data.P):
        return kkt_dense(data.P, data.C, vec.q, vec.lo_all, vec.hi_all, vec.eq_all, z, y,
                         builder.n_bounded, tol)
    ex = data.extra
    if "P_csr" not in ex:  # full symmetric P and C in CSR, built once per θ
        ex["P_csr"] = sp.csr_matrix(data.P + sp.triu(data.P, 1).T)
        ex["C_csr"] = sp.csr_matrix(data.C)
        ex["CT_csr"] = sp.csr_matrix(data.C.T)
    return kkt_dense_numpy(ex["P_csr"], _CT(ex), vec.q, vec.lo_all, vec.hi_all, vec.eq_all,
                           z, y, builder.n_bounded, tol)


#: the band of ``slack / multiplier`` (both scaled) in which a row of an interior point is
#: read as degenerate, and the size below which both must lie (:func:`interior_weak`)
INTERIOR_BAND = 1e4
INTERIOR_SMALL = 1e-3


def interior_weak(data, vec, builder, z, y) -> int:
    """Count the rows of an interior point ``(z, y)`` that are at a kink of the value.

    :func:`kkt_check` reads a row as weakly active when it is at its bound with a small
    multiplier: right for an active-set point, where the slack ``s_i`` of a row at its bound
    is zero to rounding. An interior point with complementarity products ``s_i |y_i| ≲ μ``
    (the Riccati interior point's final iterate, kept when its residual is at rounding) is
    on the central path instead: a strictly complementary row has one of ``s_i``, ``|y_i|``
    of order one and the other of order μ, but a **degenerate** row (``s_i = y_i = 0`` at the
    optimum, where ``Vθ`` has a kink) has both of order ``√μ`` — e.g. ``s ≈ 1e-4``,
    ``|y| ≈ 4e-7`` in the tail of the paper's example at N = 80, which the bound test misses.
    Such a row is counted here: scaled slack ``s_i / (1 + |r_i|)`` and multiplier
    ``|y_i| / (1 + ‖y‖∞)`` within a factor ``INTERIOR_BAND`` of each other and both below
    ``INTERIOR_SMALL``. Equality rows never count.
    """
    nb = builder.n_bounded
    r = np.concatenate((z[:nb], data.C @ z))
    slack = np.minimum(np.abs(r - vec.lo_all), np.abs(vec.hi_all - r)) / (1.0 + np.abs(r))
    mult = np.abs(y) / (1.0 + np.max(np.abs(y), initial=0.0))
    small = (np.maximum(slack, mult) <= INTERIOR_SMALL) & ~vec.eq_all
    balanced = (slack <= INTERIOR_BAND * mult) & (mult <= INTERIOR_BAND * slack)
    return int(np.count_nonzero(small & balanced))


class _CT:
    """``C`` with a cached transpose, for the sparse KKT check (``C @ z`` and ``C.T @ y``)."""

    __slots__ = ("C", "T")

    def __init__(self, ex: dict) -> None:
        self.C = ex["C_csr"]
        self.T = ex["CT_csr"]

    def __matmul__(self, z):
        return self.C @ z

    @property
    def shape(self):
        return self.C.shape


#: above this many variables the LICQ test uses a sparse LU instead of a dense SVD
_LICQ_DENSE_MAX = 300


def licq(data, vec, builder, z, tol, dense_max: int | None = None) -> bool:
    """Whether the constraints at their bounds are linearly independent (rank test).

    Up to ``dense_max`` variables (default ``_LICQ_DENSE_MAX`` = 300) a dense SVD, above it a
    sparse LU of ``J Jᵀ``.
    """
    nb, n = builder.n_bounded, builder.n
    Cz = data.C @ z
    zz = np.concatenate((z[:nb], Cz))
    ptol = 1e3 * tol * (1.0 + np.abs(zz))
    at = (np.abs(zz - vec.lo_all) <= ptol) | (np.abs(vec.hi_all - zz) <= ptol) | vec.eq_all
    if not at.any():
        return True
    if n <= (_LICQ_DENSE_MAX if dense_max is None else dense_max):  # small: dense rank test
        Cd = data.C.toarray() if sp.issparse(data.C) else np.asarray(data.C)
        J = np.vstack([np.eye(nb, n), Cd])[at]
        return bool(np.linalg.matrix_rank(J) == J.shape[0])
    # large: full row rank of the sparse J ⇔ J Jᵀ nonsingular (sparse LU detects it)
    J = sp.vstack([sp.eye(nb, n, format="csr"), sp.csr_matrix(data.C)], format="csr")[at]
    try:
        lu = spla.splu(sp.csc_matrix(J @ J.T))
    except RuntimeError:  # "matrix is exactly singular"
        return False
    d = np.abs(lu.U.diagonal())
    return bool(d.min() > 1e-12 * max(1.0, d.max()))


def backend_licq(backend, data, vec, builder, z, tol) -> bool:
    """LICQ at ``z`` as the backend decides it: its own test where it has one, else :func:`licq`.

    A backend's ``licq`` (the Riccati backend's stage-wise test) may return None: it cannot
    decide, and the rank test decides (with the backend's ``licq_dense_max``, if any).
    """
    own = getattr(backend, "licq", None)
    out = None if own is None else own(data, vec, builder, z, tol)
    if out is None:
        out = licq(data, vec, builder, z, tol,
                   dense_max=getattr(backend, "licq_dense_max", None))
    return out
