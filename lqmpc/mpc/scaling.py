r"""Ruiz equilibration of the canonical QP: solve a badly scaled problem in balanced units.

For the QP of :mod:`lqmpc.mpc.qp`, ``min ½zᵀPz + qᵀz`` s.t. ``lb ≤ z_b ≤ ub``, ``l ≤ Cz ≤ u``,
the change of variables ``z = D ẑ`` with the row scaling ``E`` of ``C`` and the cost scaling
``c`` gives the equivalent QP

.. math::

    \min_{ẑ}\; ½ ẑ^\top (c D P D) ẑ + (c D q)^\top ẑ
    \quad\text{s.t.}\quad lb/D_b ≤ ẑ_b ≤ ub/D_b,\quad E l ≤ (E C D) ẑ ≤ E u,

whose simple bounds stay simple bounds. :func:`ruiz` chooses ``D`` and ``E`` by Ruiz's
iteration (every column of ``[P; C]`` and every row of ``C`` scaled towards unit ∞-norm,
each step by the inverse square root of the norm, as OSQP's), then ``c`` so that the
scaled Hessian's mean column norm is one. The duals map back as
``y_b = ŷ_b / (c D_b)``, ``y_g = E ŷ_g / c`` (:func:`unscale`), with the signs of
:mod:`lqmpc.mpc.qp` kept (``D, E, c > 0``). Sparsity patterns are kept entry for entry
(the values of ``P.data``/``C.data`` are scaled in place), so a persistent backend can take
the scaled data as a value update.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .qp import QPData, QPVectors

__all__ = ["Scaling", "ruiz", "scale_data", "scale_vectors", "unscale"]

Array = NDArray[np.float64]

#: Bounds of one Ruiz step (as OSQP's), so that a zero column cannot blow the scaling up.
_STEP = (1e-4, 1e4)


@dataclasses.dataclass(frozen=True)
class Scaling:
    """A diagonal scaling of the QP: ``z = D ẑ``, rows ``E C``, cost ``c``."""

    D: Array
    E: Array
    c: float


def _abs_cols_rows(P: Any, C: Any) -> tuple[Array, Array, Array]:
    """∞-norms of the columns of ``P`` (full symmetric) and of ``C``, and of ``C``'s rows."""
    if sp.issparse(P):
        Pf = abs(sp.csc_matrix(P + sp.triu(P, 1).T))
        p_col = Pf.max(axis=0).toarray().ravel()
    else:
        p_col = np.abs(P).max(axis=0, initial=0.0)
    if sp.issparse(C):
        Ca = abs(sp.csc_matrix(C))
        c_col = Ca.max(axis=0).toarray().ravel() if C.shape[0] else np.zeros(C.shape[1])
        c_row = Ca.max(axis=1).toarray().ravel() if C.shape[0] else np.zeros(0)
    else:
        Ca = np.abs(C)
        c_col = Ca.max(axis=0, initial=0.0)
        c_row = Ca.max(axis=1, initial=0.0)
    return p_col, c_col, c_row


def _inv_sqrt(norm: Array) -> Array:
    out = np.ones_like(norm)
    pos = norm > 0
    out[pos] = 1.0 / np.sqrt(norm[pos])
    return np.clip(out, *_STEP)


def scale_data(data: QPData, S: Scaling) -> QPData:
    """Return the matrices of the scaled QP (``c D P D``, ``E C D``).

    Only ``P`` and ``C`` are read by a backend; the other fields are those of ``data``.
    """
    D, E, c = S.D, S.E, S.c
    if sp.issparse(data.P):
        P = sp.csc_matrix(data.P, copy=True)
        rows, cols = P.indices, np.repeat(np.arange(P.shape[1]), np.diff(P.indptr))
        P.data = P.data * (c * D[rows] * D[cols])
    else:
        P = (c * D[:, None]) * np.asarray(data.P) * D[None, :]
    if sp.issparse(data.C):
        C = sp.csc_matrix(data.C, copy=True)
        rows, cols = C.indices, np.repeat(np.arange(C.shape[1]), np.diff(C.indptr))
        C.data = C.data * (E[rows] * D[cols])
    else:
        C = E[:, None] * np.asarray(data.C) * D[None, :]
    return dataclasses.replace(data, P=P, C=C, extra={})


def ruiz(data: QPData, nb: int, iterations: int = 25) -> Scaling:
    """Ruiz equilibration of ``data`` (see the module docstring); ``nb`` simple bounds."""
    del nb  # the simple bounds stay unit rows of ẑ: they do not enter the norms
    n = data.P.shape[0]
    m = data.C.shape[0]
    D = np.ones(n)
    E = np.ones(m)
    S = Scaling(D, E, 1.0)
    for _ in range(iterations):
        cur = scale_data(data, S)
        p_col, c_col, c_row = _abs_cols_rows(cur.P, cur.C)
        dD = _inv_sqrt(np.maximum(p_col, c_col))
        dE = _inv_sqrt(c_row)
        if np.all(np.abs(dD - 1) < 1e-3) and np.all(np.abs(dE - 1) < 1e-3):
            break
        S = Scaling(S.D * dD, S.E * dE, 1.0)
    cur = scale_data(data, S)
    p_col = _abs_cols_rows(cur.P, cur.C)[0]
    mean = float(p_col.mean()) if p_col.size else 0.0
    qn = float(np.abs(S.D * data.q0).max(initial=0.0))
    ref = mean if mean > 0 else qn
    c = float(np.clip(1.0 / ref, *_STEP)) if ref > 0 else 1.0
    return Scaling(S.D, S.E, c)


def scale_vectors(vec: QPVectors, S: Scaling) -> QPVectors:
    """Return the per-solve vectors of the scaled QP (``c D q``, ``lb/D_b``, ``E l``, …)."""
    nb = vec.nb
    row = np.concatenate((1.0 / S.D[:nb], S.E))
    return QPVectors(S.c * S.D * vec.q, vec.lo_all * row, vec.hi_all * row, vec.eq_all,
                     vec.const, nb)


def unscale(z_hat: Array, y_hat: Array, S: Scaling, nb: int) -> tuple[Array, Array]:
    """Primal and duals of the original QP from those of the scaled one."""
    z = S.D * z_hat
    y = np.empty_like(y_hat)
    y[:nb] = y_hat[:nb] / (S.c * S.D[:nb])
    y[nb:] = S.E * y_hat[nb:] / S.c
    return z, y
