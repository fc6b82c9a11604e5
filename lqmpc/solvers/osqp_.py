"""OSQP adapter: set up once, then only ``update(q=, l=, u=, Px=, Ax=)``.

The constraint matrix handed to OSQP is ``[I_nb 0; C]`` (simple bounds first) with a
sparsity pattern fixed at the first setup; every later θ is a value update of ``Px``
and ``Ax`` in that pattern, and every state a vector update, warm-started from the
previous primal-dual pair. Polishing is on by default; :class:`lqmpc.LinearMPC` then
re-solves the KKT system on the identified active set, so multipliers are exact.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..exceptions import MissingDependencyError
from .base import RawResult, check_known

#: OSQP only has to identify the active set: polishing (or lqmpc's own active-set
#: refinement when polishing fails) then makes the point exact, so moderate tolerances
#: are the fast choice (≈80 instead of ≈130 iterations at 1e-7 on the paper example).
DEFAULTS = {
    "eps_abs": 1e-4,
    "eps_rel": 1e-4,
    "polishing": True,
    "polish_refine_iter": 5,
    "max_iter": 4000,
    "verbose": False,
    "warm_starting": True,
    # a fixed ρ-update interval: OSQP's automatic one is derived from measured times,
    # which makes iterates (and so results) depend on machine load
    "adaptive_rho_interval": 25,
    "check_termination": 5,
}


def _fixed_pattern(M) -> sp.csc_matrix:
    """CSC copy of ``M`` with every stored (or, if dense, every) entry structural."""
    if sp.issparse(M):
        out = sp.csc_matrix(M, copy=True)
        out.sort_indices()
        return out
    M = np.asarray(M)
    r, c = np.nonzero(np.ones_like(M, dtype=bool))
    return sp.csc_matrix((M[r, c], (r, c)), shape=M.shape)


#: OSQP's names that are not fields of its settings structure (aliases and enumerations)
_EXTRA_OPTIONS = ("solver_type", "cg_preconditioner", "polish", "warm_start")


def known_options() -> tuple[str, ...]:
    """Return the settings OSQP knows (its settings structure's fields, aliases), sorted."""
    import osqp

    fields = [k for k in vars(osqp.OSQP().ext.OSQPSettings) if not k.startswith("_")]
    return tuple(sorted({*fields, *_EXTRA_OPTIONS}))



def check_options(options: object) -> dict:
    """Return ``options`` as a dict: OSQP's settings (the settings structure's fields, aliases)."""
    return check_known("osqp", options, known_options())

class OsqpBackend:
    """Persistent OSQP workspace for one problem kind (Vθ or Qθ).

    ``options`` are OSQP settings (``eps_abs``, ``max_iter``, ``polishing``, …), merged over
    :data:`DEFAULTS`; an unknown key raises :class:`~lqmpc.exceptions.OptionError` naming the
    known ones.
    """

    name = "osqp"

    def __init__(self, builder, options: dict, is_q: bool) -> None:
        try:
            import osqp
        except ImportError as exc:  # pragma: no cover
            raise MissingDependencyError("the osqp backend needs `pip install osqp`") from exc
        self._osqp = osqp
        self.builder = builder
        self.settings = dict(DEFAULTS)
        self.settings.update(check_options(options))
        self.is_q = is_q
        self.solver = None
        self._data_id = None

    def _matrices(self, data):
        nb, n = self.builder.n_bounded, self.builder.n
        if sp.issparse(data.P):
            P = sp.triu(data.P, format="csc")
            P = _fixed_pattern(P)
        else:
            P = _fixed_pattern(np.triu(data.P) + np.triu(np.ones_like(data.P)) * 0.0)
            P = sp.triu(P, format="csc")
            # keep the full upper triangle structural even where values are zero
            r, c = np.triu_indices(n)
            P = sp.csc_matrix((np.asarray(data.P)[r, c], (r, c)), shape=(n, n))
        C = _fixed_pattern(data.C)
        Ib = sp.eye(nb, n, format="csc")
        A = sp.vstack([Ib, C], format="csc")
        if not sp.issparse(data.C):
            # dense C: rebuild A with all entries of C structural
            rows_b = np.arange(nb)
            rc, cc = np.nonzero(np.ones(data.C.shape, dtype=bool))
            rr = np.concatenate([rows_b, nb + rc])
            cl = np.concatenate([rows_b, cc])
            vals = np.concatenate([np.ones(nb), np.asarray(data.C)[rc, cc]])
            A = sp.csc_matrix((vals, (rr, cl)), shape=(nb + data.C.shape[0], n))
        A.sort_indices()
        P.sort_indices()
        return P, A

    def solve_exact(self, data, vec) -> RawResult:
        """Last resort: DAQP's active-set solve on the dense form of the same QP."""
        import daqp

        P = data.P.toarray() if sp.issparse(data.P) else np.asarray(data.P)
        if sp.issparse(data.P):
            P = P + np.triu(P, 1).T
        C = data.C.toarray() if sp.issparse(data.C) else np.asarray(data.C)
        nb, n = self.builder.n_bounded, self.builder.n
        # DAQP wants the simple bounds on the leading variables: all of z gets bounds
        lo = np.concatenate([vec.lb, np.full(n - nb, -np.inf), vec.l])
        hi = np.concatenate([vec.ub, np.full(n - nb, np.inf), vec.u])
        sense = np.where(lo == hi, 5, 0).astype(np.int32)
        t0 = time.perf_counter()
        x, _f, flag, info = daqp.solve(P, vec.q, C, hi, lo, sense, eps_prox=-1.0,
                                       iter_limit=10000)
        lam = np.asarray(info["lam"], dtype=float)
        y = np.concatenate([lam[:nb], lam[n:]])
        status = "optimal" if flag > 0 else "failed"
        return RawResult(np.asarray(x, dtype=float), y, status, int(info["iterations"]),
                         time.perf_counter() - t0, f"DAQP fallback exitflag {flag}",
                         exact=flag > 0)

    def solve_tight(self, data, vec) -> RawResult:
        """Re-solve to tight tolerances (the fallback when the active set was not found)."""
        if self.solver is None:  # no workspace yet (or dropped): set one up first
            self.solve(data, vec, False)
        self.solver.update_settings(eps_abs=1e-10, eps_rel=1e-10, max_iter=50000)
        try:
            return self.solve(data, vec, True)
        finally:
            self.solver.update_settings(
                eps_abs=self.settings["eps_abs"], eps_rel=self.settings["eps_rel"],
                max_iter=self.settings["max_iter"],
            )

    def solve(self, data, vec, warm: bool = True) -> RawResult:
        """Solve; a new ``data`` object means new matrix values (same pattern)."""
        lo = vec.lo_all
        hi = vec.hi_all
        t0 = time.perf_counter()
        if self.solver is None:
            P, A = self._matrices(data)
            self._P_nnz, self._A_nnz = P.nnz, A.nnz
            self.solver = self._osqp.OSQP()
            self.solver.setup(P, vec.q, A, lo, hi, **self.settings)
            self._data_id = id(data)
        else:
            if self._data_id != id(data):
                P, A = self._matrices(data)
                if P.nnz != self._P_nnz or A.nnz != self._A_nnz:  # pragma: no cover
                    raise RuntimeError("sparsity pattern changed; this is a bug in lqmpc")
                self.solver.update(q=vec.q, l=lo, u=hi, Px=P.data, Ax=A.data)
                self._data_id = id(data)
            else:
                self.solver.update(q=vec.q, l=lo, u=hi)
            if not warm:
                self.solver.warm_start(x=np.zeros(self.builder.n), y=np.zeros(lo.size))
        res = self.solver.solve(raise_error=False)
        elapsed = time.perf_counter() - t0
        st = str(res.info.status).lower()
        if st == "solved":
            status = "optimal"
        elif "infeasible" in st and "primal" in st:
            status = "infeasible"
        elif "inaccurate" in st:
            status = "inaccurate"
        elif "maximum iterations" in st:
            status = "max_iter"
        else:
            status = "failed"
        polished = int(getattr(res.info, "status_polish", 0)) == 1
        return RawResult(
            np.array(res.x, dtype=float), np.array(res.y, dtype=float), status,
            int(res.info.iter), elapsed, str(res.info.status), exact=polished,
        )
