r"""The fixed sparsity pattern of the ENMPC's SQP subproblem: :class:`SparseNLPQP`.

Structure is built once, numbers every iteration: the QP of every SQP iteration has the
same pattern (the model's ``A_k, B_k`` and every Hessian block dense and structural), so
:class:`SparseNLPQP` maps the per-iteration numbers (stage Hessian blocks, the
linearisation) to the data arrays of fixed CSC matrices, and holds the pattern of the full
KKT matrix ``[[P, Aᵀ], [A, 0]]`` from which the active-set solves select their rows.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

__all__ = ["SparseNLPQP", "pattern", "rowcol"]

Array = NDArray[np.float64]
IntArray = NDArray[np.intp]


def pattern(rows: Sequence[int] | NDArray, cols: Sequence[int] | NDArray,
            src: Sequence[int] | NDArray, shape: tuple[int, int]
            ) -> tuple[sp.csc_matrix, IntArray]:
    """CSC pattern of the entries ``(rows[e], cols[e])`` and, in CSC order, their ``src[e]``.

    ``M.data[:] = values[src_csc]`` then fills the matrix from a value vector.
    """
    order = np.arange(len(rows), dtype=float) + 1.0
    M = sp.coo_matrix((order, (rows, cols)), shape=shape).tocsc()
    M.sort_indices()
    perm = M.data.astype(int) - 1
    if perm.size != len(rows):  # pragma: no cover - duplicate entries would be a bug
        raise RuntimeError("duplicate entries in a QP pattern; this is a bug in lqmpc")
    return M, np.asarray(src, dtype=int)[perm]


def rowcol(M: sp.csc_matrix) -> tuple[IntArray, IntArray]:
    """Row and column of every stored entry of ``M`` (CSC order)."""
    return M.indices.astype(int), np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))


class SparseNLPQP:
    """Fixed-pattern sparse QP of one SQP iteration (OSQP layout ``lo ≤ A z ≤ hi``).

    Variables ``z = [u_0..u_{N-1}, σ_1..σ_N, x_1..x_N]``; rows ``[I_{n_b} 0; C]`` with the
    ``n_b = N(nu + nx)`` simple bounds (inputs, slacks) first, then the dynamics
    ``x_{k+1} − A_k x_k − B_k u_k = c_k`` (``x_1 − B_0 u_0 = c_0``), then
    ``x_k + σ_k ≥ x_l`` and ``x_k − σ_k ≤ x_u`` for ``k = 1..N``.

    Attributes
    ----------
    n, m : int
        Variables and rows.
    n_u, n_s, n_b : int
        Inputs, slacks and simple-bound rows (``n_u + n_s``).
    r_dyn, r_lo, r_up : int
        First row of the dynamics, of ``x + σ ≥ x_l`` and of ``x − σ ≤ x_u``.
    P_pattern, P_src, A_pattern, A_src
        Upper triangle of ``P`` and the constraint matrix, with the sources of their
        values (see :meth:`P_values`, :meth:`A_values`).
    Pfull_pattern, Pfull_src, AT_pattern, AT_src
        The full symmetric ``P`` and ``Aᵀ`` (CSC), sourced from ``P``'s and ``A``'s data:
        the matrix-vector products of the KKT test.
    K_rows, K_cols, K_src : ndarray
        Row, column and value source (in ``[P data, A data]``) of every entry of the full
        KKT matrix ``[[P, Aᵀ], [A, 0]]`` (CSC order).
    ineq_rows, ineq_mask : ndarray
        The inequality rows (all but the dynamics), as indices and as a mask.
    slack_rows : tuple of ndarray
        Rows ``σ ≥ 0``, ``x + σ ≥ x_l`` and ``x − σ ≤ x_u`` of every slack, in slack order.
    """

    def __init__(self, nx: int, nu: int, N: int) -> None:
        self.nx, self.nu, self.N = nx, nu, N
        nz = nx + nu
        self.n_u = N * nu
        self.n_s = N * nx
        self.n_b = self.n_u + self.n_s
        self.ix0 = self.n_b
        self.n = self.n_b + N * nx
        self.m_dyn = N * nx
        self.m = self.n_b + 3 * N * nx  # all rows of OSQP's A
        self.r_dyn = self.n_b
        self.r_lo = self.n_b + N * nx
        self.r_up = self.n_b + 2 * N * nx
        # ---- P (upper triangle): values from v = [Hs.ravel(), HN.ravel()]
        pr, pc, ps = [], [], []
        for k in range(N):
            if k == 0:
                loc = [(nx + j, self.iu(0) + j) for j in range(nu)]
            else:
                loc = [(i, self.ixk(k) + i) for i in range(nx)]
                loc += [(nx + j, self.iu(k) + j) for j in range(nu)]
            for p_loc, gp in loc:
                for q_loc, gq in loc:
                    if gp <= gq:
                        pr.append(gp)
                        pc.append(gq)
                        ps.append(k * nz * nz + p_loc * nz + q_loc)
        baseN = N * nz * nz
        for i in range(nx):
            for j in range(nx):
                gi, gj = self.ixk(N) + i, self.ixk(N) + j
                if gi <= gj:
                    pr.append(gi)
                    pc.append(gj)
                    ps.append(baseN + i * nx + j)
        self.P_pattern, self.P_src = pattern(pr, pc, ps, (self.n, self.n))
        # ---- A (OSQP): values from v = [1, -1, (-A).ravel(), (-B).ravel()]
        ar, ac, asrc = [], [], []
        for i in range(self.n_b):
            ar.append(i)
            ac.append(i)
            asrc.append(0)
        offA, offB = 2, 2 + N * nx * nx
        for k in range(N):
            for i in range(nx):
                r = self.r_dyn + k * nx + i
                ar.append(r)
                ac.append(self.ixk(k + 1) + i)
                asrc.append(0)
                for j in range(nu):
                    ar.append(r)
                    ac.append(self.iu(k) + j)
                    asrc.append(offB + k * nx * nu + i * nu + j)
                if k >= 1:
                    for j in range(nx):
                        ar.append(r)
                        ac.append(self.ixk(k) + j)
                        asrc.append(offA + k * nx * nx + i * nx + j)
        for k in range(1, N + 1):
            for i in range(nx):
                for r0, sgn in ((self.r_lo, 0), (self.r_up, 1)):
                    r = r0 + (k - 1) * nx + i
                    ar.append(r)
                    ac.append(self.ixk(k) + i)
                    asrc.append(0)
                    ar.append(r)
                    ac.append(self.isk(k) + i)
                    asrc.append(sgn)
        self.A_pattern, self.A_src = pattern(ar, ac, asrc, (self.m, self.n))
        self.P_rc = rowcol(self.P_pattern)
        self.A_rc = rowcol(self.A_pattern)
        self._kkt_structure()

    def _kkt_structure(self) -> None:
        """Row sets and the patterns of the full ``P``, ``Aᵀ`` and KKT matrices."""
        N, nx, n, m = self.N, self.nx, self.n, self.m
        self.ineq_rows = np.r_[0 : self.r_dyn, self.r_lo : m]
        j = np.arange(N * nx)
        self.slack_rows = (self.n_u + j, self.r_lo + j, self.r_up + j)
        self.ineq_mask = np.zeros(m, dtype=np.bool_)
        self.ineq_mask[self.ineq_rows] = True
        # full KKT matrix [[P, Aᵀ], [A, 0]] of size n + m; values from [P data, A data]
        pr, pc = self.P_rc
        ar, ac = self.A_rc
        nP = pr.size
        off = np.flatnonzero(pr != pc)
        rows = np.concatenate([pr, pc[off], n + ar, ac])
        cols = np.concatenate([pc, pr[off], ac, n + ar])
        src = np.concatenate([np.arange(nP), off, nP + np.arange(ar.size),
                              nP + np.arange(ar.size)])
        K, ksrc = pattern(rows, cols, src, (n + m, n + m))
        # the full symmetric P and Aᵀ (CSC), for the matrix-vector products of the KKT test
        self.Pfull_pattern, self.Pfull_src = pattern(
            np.concatenate([pr, pc[off]]), np.concatenate([pc, pr[off]]),
            np.concatenate([np.arange(nP), off]), (n, n))
        self.AT_pattern, self.AT_src = pattern(ac, ar, np.arange(ar.size), (n, m))
        self.K_rows = K.indices.astype(np.int64)
        self.K_cols = np.repeat(np.arange(n + m), np.diff(K.indptr))
        self.K_src = ksrc

    def iu(self, k: int) -> int:
        """Index of ``u_k``."""
        return k * self.nu

    def isk(self, k: int) -> int:
        """Index of ``σ_k`` (``k ≥ 1``)."""
        return self.n_u + (k - 1) * self.nx

    def ixk(self, k: int) -> int:
        """Index of ``x_k`` (``k ≥ 1``)."""
        return self.ix0 + (k - 1) * self.nx

    def workspace(self) -> tuple[sp.csc_matrix, sp.csc_matrix, sp.csc_matrix, sp.csc_matrix]:
        """Fresh float copies ``(P, A, Pfull, Aᵀ)`` of the patterns, to be refilled in place."""
        out = []
        for M in (self.P_pattern, self.A_pattern, self.Pfull_pattern, self.AT_pattern):
            W = M.copy()
            W.data = W.data.astype(float)
            out.append(W)
        return out[0], out[1], out[2], out[3]

    def P_values(self, Hs: Array, HN: Array) -> Array:
        """Return the data of ``P`` (CSC order) from the stage and terminal blocks."""
        return np.concatenate([Hs.ravel(), HN.ravel()])[self.P_src]

    def A_values(self, A: Array, B: Array) -> Array:
        """Return the data of OSQP's constraint matrix (CSC order) from the linearisation."""
        return np.concatenate([[1.0, -1.0], (-A).ravel(), (-B).ravel()])[self.A_src]

    def pack(self, x: Array, u: Array, sig: Array) -> Array:
        """``z`` from states ``(N+1, nx)``, inputs ``(N, nu)`` and slacks ``(N+1, nx)``."""
        return np.concatenate([u.ravel(), sig[1:].ravel(), x[1:].ravel()])

    def unpack(self, z: Array, s: Array) -> tuple[Array, Array, Array]:
        """States (with ``x_0 = s``), inputs, slacks (stage-0 slack left zero)."""
        N, nx, nu = self.N, self.nx, self.nu
        u = z[: self.n_u].reshape(N, nu)
        sig = np.vstack([np.zeros(nx), z[self.n_u : self.n_b].reshape(N, nx)])
        x = np.vstack([s, z[self.ix0 :].reshape(N, nx)])
        return x, u, sig
