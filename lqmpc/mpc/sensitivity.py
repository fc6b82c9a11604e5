"""Sensitivities of the linear MPC QP: ``∂(z, y)/∂θ`` from the KKT system on the active set.

The QP data of the sparse form are affine in θ, so their Jacobian (:func:`sensitivity_map`)
is exact from unit steps and built once per structure. :func:`kkt_sensitivity` solves the
KKT system of the strongly active set for ``dz/dθ`` (``eq:dpolicy_dtheta``: the first ``nu``
entries of ``z`` are ``u0``, so ``∇θπθ`` is its first block). Used by :class:`lqmpc.LinearMPC`
and :class:`lqmpc.TreeMPC`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from ..exceptions import DifferentiationError
from .kkt import active_sets
from .qp import QPData, Structured

if TYPE_CHECKING:  # pragma: no cover
    from ..core.params import ParamSet
    from .sparse import SparseBuilder

__all__ = ["kkt_sensitivity", "csc_rowcol", "to_sparse_pd", "flat_qp_data", "sensitivity_map",
           "data_offsets"]

Array = NDArray[np.float64]


def flat_qp_data(d: QPData) -> Array:
    """Every number of the sparse QP data (infinite bounds as 0), for the data Jacobian.

    In the order ``P.data, C.data, q0, Qs, l0, u0, Ls`` (see :func:`data_offsets`).
    """
    return np.concatenate([
        d.P.data, d.C.data, d.q0, d.Qs.ravel(),
        np.where(np.isfinite(d.l0), d.l0, 0.0), np.where(np.isfinite(d.u0), d.u0, 0.0),
        d.Ls.ravel(),
    ])


def data_offsets(d: QPData) -> NDArray[np.intp]:
    """Offsets of the blocks of :func:`flat_qp_data` (``P.data, C.data, q0, Qs, l0, u0, Ls``)."""
    sizes = [d.P.data.size, d.C.data.size, d.q0.size, d.Qs.size, d.l0.size, d.u0.size,
             d.Ls.size]
    return np.cumsum([0, *sizes])


def sensitivity_map(sb: SparseBuilder, zero: ParamSet) -> dict[str, Any]:
    """Linear map from every θ entry to the sparse QP's data (the data are affine in θ).

    ``zero`` is a θ of the scheme's kind with every field zero. Column ``j`` of ``D`` is the
    change of :func:`flat_qp_data` along entry ``j`` of the full flat θ (every field,
    canonical order, row-major: the positions of :meth:`ParamSet.flat_index`); a symmetric
    field moves along the symmetric direction of its entry.
    """
    base_flat = flat_qp_data(sb.assemble(zero))
    d0 = sb.assemble(zero)
    cols = []
    for name, shape in zero.shapes().items():
        n = int(np.prod(shape)) if shape else 1
        sym = name in type(zero).SYMMETRIC
        for i in range(n):
            e = np.zeros(n)
            e[i] = 1.0
            arr = e.reshape(shape) if shape else e.reshape(())
            if sym:
                arr = 0.5 * (arr + arr.T)  # symmetric direction, counted per entry
            cols.append(flat_qp_data(sb.assemble(zero.replace(**{name: arr}))) - base_flat)
    D = np.column_stack(cols)
    # entries of P.data/C.data in CSC order -> (row, col) via the pattern
    return {"D": D, "offs": data_offsets(d0), "P_rc": csc_rowcol(d0.P),
            "C_rc": csc_rowcol(d0.C)}


def kkt_sensitivity(sb, data, vec, z, y, s, Dl, offs, tol, *, P_rc=None, C_rc=None) -> Array:
    """``dz/dθ`` of a sparse-form QP solution by the KKT system on its active set.

    ``Dl`` is the data Jacobian along the learnable coordinates, its rows the numbers of
    ``P.data, C.data, q0, Qs, l0, u0, Ls`` (split at ``offs``); ``P_rc``, ``C_rc`` the (row,
    column) of the stored entries of ``P`` (upper triangle) and ``C`` (computed if omitted).
    Returns shape ``(n_learnable, n)``; ``u0`` occupies the first ``nu`` columns.
    """
    dP, dC = Dl[offs[0]:offs[1]], Dl[offs[1]:offs[2]]
    dq0, dQs = Dl[offs[2]:offs[3]], Dl[offs[3]:offs[4]]
    dl0, du0, dLs = Dl[offs[4]:offs[5]], Dl[offs[5]:offs[6]], Dl[offs[6]:offs[7]]
    n, nb, m, nx = sb.n, sb.n_bounded, sb.m, s.size
    nth = Dl.shape[1]
    Pr, Pc = csc_rowcol(data.P) if P_rc is None else P_rc
    Cr, Cc = csc_rowcol(data.C) if C_rc is None else C_rc
    yg = y[nb:]
    # d(stationarity)/dθ = dP z (P stores the upper triangle) + dq + dCᵀ y_g
    J = np.zeros((n, nth))
    np.add.at(J, Pr, z[Pc, None] * dP)
    off = Pr != Pc
    np.add.at(J, Pc[off], z[Pr[off], None] * dP[off])
    J += dq0 + np.einsum("inj,n->ij", dQs.reshape(n, nx, nth), s)
    np.add.at(J, Cc, yg[Cr, None] * dC)
    act_b, act_g, _ = active_sets(vec, data, sb, z, y, tol)
    # d(primal residual)/dθ of the active rows: dC z − d(bound)
    Jg = np.zeros((m, nth))
    np.add.at(Jg, Cr, z[Cc, None] * dC)
    dLs_s = np.einsum("inj,n->ij", dLs.reshape(m, nx, nth), s)
    lower = (yg < 0) & (vec.l != vec.u)
    Jg -= np.where(lower[:, None], dl0 + dLs_s, du0 + dLs_s)
    # KKT on the active set
    Pfull = data.P + sp.triu(data.P, 1).T
    Ib = sp.eye(nb, n, format="csr")
    rows_b = np.flatnonzero(act_b)
    rows_g = np.flatnonzero(act_g)
    Ca = sp.vstack([Ib[rows_b], sp.csr_matrix(data.C)[rows_g]], format="csc")
    K = sp.bmat([[Pfull, Ca.T], [Ca, None]], format="csc")
    rhs = np.vstack([J, np.zeros((rows_b.size, nth)), Jg[rows_g]])
    try:
        sol_kkt = spla.splu(K).solve(-rhs)
    except RuntimeError as exc:
        raise DifferentiationError(
            "the KKT matrix on the active set is singular (LICQ or second-order "
            "sufficient conditions fail); ∇θπθ is not defined here"
        ) from exc
    return sol_kkt[:n].T


def csc_rowcol(M: sp.csc_matrix) -> tuple[Array, Array]:
    """Row and column of every stored entry of the CSC matrix ``M`` (in storage order)."""
    cols = np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))
    return M.indices.copy(), cols


def to_sparse_pd(sb: SparseBuilder, pd: Structured, is_q: bool) -> tuple[Array, Array]:
    """Primal-dual vectors of the sparse form from a structured solution."""
    ix = sb.ix_c
    z = np.concatenate([pd.u.ravel(), pd.sigma[ix].ravel(), pd.x[1:].ravel()])
    yu = pd.nu_ub - pd.nu_lb
    if is_q:
        yu = yu.copy()
        yu[0] = pd.zeta
    yb = np.concatenate([yu.ravel(), -pd.mu_sigma[ix].ravel()])
    yg = np.concatenate([-pd.chi.ravel(), -pd.mu_lb[ix].ravel(), pd.mu_ub[ix].ravel()])
    return z, np.concatenate([yb, yg])
