"""qpsolvers adapter: any solver qpsolvers knows (interior-point ones included), stateless.

qpsolvers gives breadth, not speed: every call rebuilds the problem. Rows with
``l == u`` become equalities ``A z = b``, the other rows ``G z ≤ h`` (both sides where
finite), the simple bounds ``lb ≤ z ≤ ub``. The duals are mapped back to the
convention of :mod:`lqmpc.mpc.qp`.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..exceptions import MissingDependencyError, OptionError
from .base import RawResult, check_known

#: qpsolvers solvers that want sparse matrices
_SPARSE_SOLVERS = ("clarabel", "osqp", "scs", "highs", "piqp", "proxqp", "qpalm", "ecos", "mosek")



def check_options(options: object) -> dict:
    """Return ``options`` as a dict: anything (passed through to the qpsolvers solver unchecked)."""
    return check_known("qpsolvers", options, None)

class QpsolversBackend:
    """Stateless adapter calling :func:`qpsolvers.solve_problem`.

    ``options`` are passed through to the chosen solver unchecked (qpsolvers forwards them as
    keyword arguments; what a solver does with a name it does not know is the solver's
    business — Clarabel, for example, raises). Use the daqp or osqp backends for checked
    options.
    """

    #: every call solves from scratch (a cold retry would repeat the same solve)
    stateless = True

    def __init__(self, builder, options: dict, is_q: bool, solver: str) -> None:
        try:
            import qpsolvers
        except ImportError as exc:  # pragma: no cover
            raise MissingDependencyError(
                "the qpsolvers backend needs `pip install qpsolvers`"
            ) from exc
        if solver not in qpsolvers.available_solvers:
            raise OptionError(
                f"unknown solver 'qpsolvers:{solver}'; installed qpsolvers solvers: "
                f"{', '.join(qpsolvers.available_solvers)}"
            )
        self._qps = qpsolvers
        self.name = f"qpsolvers:{solver}"
        self.solver = solver
        self.builder = builder
        self.options = check_options(options)
        self.is_q = is_q

    def solve(self, data, vec, warm: bool = True) -> RawResult:
        """Solve from scratch with the chosen qpsolvers solver."""
        nb, n = self.builder.n_bounded, self.builder.n
        C = sp.csr_matrix(data.C) if sp.issparse(data.C) else np.asarray(data.C)
        sparse = sp.issparse(C) or self.solver in _SPARSE_SOLVERS
        lo, hi = vec.l, vec.u
        eq = np.isclose(lo, hi, rtol=0.0, atol=0.0)
        up = ~eq & np.isfinite(hi)
        dn = ~eq & np.isfinite(lo)
        lb = np.full(n, -np.inf)
        ub = np.full(n, np.inf)
        lb[:nb] = vec.lb
        ub[:nb] = vec.ub

        if sparse and not sp.issparse(C):
            C = sp.csr_matrix(C)

        def rows(mask):
            sub = C[np.flatnonzero(mask)]
            return sp.csc_matrix(sub) if sparse else sub

        G_parts, h_parts = [], []
        if up.any():
            G_parts.append(rows(up))
            h_parts.append(hi[up])
        if dn.any():
            G_parts.append(-rows(dn))
            h_parts.append(-lo[dn])
        G = None
        if G_parts:
            G = sp.vstack(G_parts, format="csc") if sparse else np.vstack(G_parts)
        h = np.concatenate(h_parts) if h_parts else None
        A = rows(eq) if eq.any() else None
        b = hi[eq] if eq.any() else None
        if sp.issparse(data.P):  # the sparse builder stores the upper triangle
            P = sp.csc_matrix(data.P + sp.triu(data.P, 1).T)
        else:
            P = sp.csc_matrix(data.P) if sparse else np.asarray(data.P)
        prob = self._qps.Problem(P, vec.q, G, h, A, b, lb, ub)
        t0 = time.perf_counter()
        try:
            sol = self._qps.solve_problem(prob, solver=self.solver, **self.options)
        except Exception as exc:  # noqa: BLE001 - any solver crash is a failed status
            return RawResult(np.full(n, np.nan), np.full(nb + lo.size, np.nan), "failed", 0,
                             time.perf_counter() - t0, repr(exc))
        elapsed = time.perf_counter() - t0
        if not sol.found or sol.x is None:
            return RawResult(np.full(n, np.nan), np.full(nb + lo.size, np.nan), "failed", 0,
                             elapsed, f"{self.solver} found no solution")
        yg = np.zeros(lo.size)
        i = 0
        if up.any():
            yg[up] += sol.z[i : i + up.sum()]
            i += up.sum()
        if dn.any():
            yg[dn] -= sol.z[i : i + dn.sum()]
        if eq.any():
            yg[eq] = sol.y
        zb = sol.z_box if sol.z_box is not None else np.zeros(n)
        y = np.concatenate([zb[:nb], yg])
        it = sol.extras.get("iter", 0) if isinstance(sol.extras, dict) else 0
        return RawResult(np.array(sol.x, dtype=float), y, "optimal", int(it or 0), elapsed)
