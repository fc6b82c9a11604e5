r"""The QP subproblem of one SQP iteration: its numbers, the KKT test and its solution.

Each SQP iteration (:mod:`lqmpc.nmpc.sqp`) linearises the model along the current iterate
``(x̄, ū)`` (time-varying ``A_k, B_k`` and ``c_k = f(x̄_k, ū_k) + c_f − A_k x̄_k − B_k ū_k``)
and solves the sparse QP

``min ½ zᵀ(P_J + M) z + (q_J − M z̄)ᵀ z  s.t.  x_{k+1} = A_k x_k + B_k u_k + c_k``, bounds,

in the *new iterate* ``z = (u, σ, x)`` (layout :class:`~lqmpc.nmpc.layout.SparseNLPQP`),
with ``½zᵀP_J z + q_Jᵀz`` the (quadratic) cost and
``M = blockdiag_k ∇²_{(x_k,u_k)} (χ_{k+1}ᵀ f(x_k, u_k))`` the model curvature weighted by the
current dynamics multipliers (exact Hessian of the Lagrangian: the costs are quadratic, so
the model's second derivatives are the only non-trivial part). Every stage block
``γᵏ H_l + M_k`` (and ``γᴺ H_Vf``) is projected onto the PSD cone by eigenvalue clipping, so
the QP is always convex; ``hessian="gauss-newton"`` drops ``M``.

The QP (``qp_method="active-set"``, the default) is first solved by primal-dual active-set
iterations: the equality-constrained QP on the active set read from the current SQP
iterate (sparse LU of its KKT matrix), accepted only when primal feasible with multipliers
of the right sign (a certificate of optimality of the convex QP), else the wrong-signed
rows leave, the violated rows enter and it solves again. When the iterations fail, a loose
OSQP solve (``eps = 1e-6``) supplies the active set for the same iterations, and only then
the tight OSQP solve of ``qp_method="osqp"`` (every QP an OSQP ``update(q, l, u, Px, Ax)`` at
``eps = 1e-9``, warm-started from the current primal-dual iterate, then refined on its
active set). Row multipliers ``y`` follow OSQP: ``y < 0`` at a lower, ``y > 0`` at an upper
bound; the dynamics rows' ``y`` is ``−χ``.

:class:`QPSubproblemMixin` is the part of :class:`~lqmpc.nmpc.scheme.NonlinearMPC` that
does this; the compiled kernels are in :mod:`lqmpc.kernels.nmpc`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from ..kernels.nmpc import active_set_update, identify_active_set, kkt_residual, kkt_select
from .solution import WarmStart
from .theta import NMPCTheta

__all__ = ["QPSubproblemMixin", "psd_project", "HESSIANS", "QP_METHODS", "OSQP_DEFAULTS",
           "OSQP_SCREEN"]

Array = NDArray[np.float64]

#: Lagrangian Hessians of the SQP subproblems.
HESSIANS = ("exact", "gauss-newton")
#: How the SQP subproblems are solved.
QP_METHODS = ("active-set", "osqp")

#: Settings of the tight OSQP solve (``qp_method="osqp"`` and the last fallback).
OSQP_DEFAULTS: dict[str, Any] = {
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "polishing": True,
    "polish_refine_iter": 5,
    "max_iter": 4000,
    "verbose": False,
    "warm_starting": True,
    "check_termination": 5,
}

#: Settings of the loose OSQP solve of ``qp_method="active-set"``: its only job is to find
#: the active set, which the exact equality-constrained solve then certifies. A fixed
#: ``adaptive_rho_interval`` makes the iteration count deterministic (OSQP's default times
#: the setup to choose it).
OSQP_SCREEN: dict[str, Any] = {
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "polishing": False,
    "max_iter": 4000,
    "verbose": False,
    "warm_starting": True,
    "check_termination": 10,
    "adaptive_rho_interval": 25,
}


def psd_project(H: Array, floor: float) -> tuple[Array, bool]:
    """Batched eigenvalue clipping of symmetric blocks at ``floor``; returns (H, modified).

    For ``floor = 0`` a (cheap) batched Cholesky factorisation that succeeds proves every
    block positive definite, and the blocks are returned unchanged without an eigensolve.
    """
    if floor == 0.0:
        try:
            np.linalg.cholesky(H)
        except np.linalg.LinAlgError:
            pass
        else:
            return H, False
    lam, V = np.linalg.eigh(H)
    if np.all(lam >= floor):
        return H, False
    lam = np.maximum(lam, floor)
    return np.einsum("...ij,...j,...kj->...ik", V, lam, V), True


class QPSubproblemMixin:
    """The SQP subproblem of :class:`~lqmpc.nmpc.scheme.NonlinearMPC` (see the module notes).

    Uses the scheme's ``qp`` (the layout), ``model``, ``horizon``, ``nx``, ``nu``, ``gpow``,
    ``hessian``, ``qp_method``, ``active_set_iter``, ``osqp_settings``, ``qp_paths`` and the
    workspace it sets up in ``_init_workspace()``.
    """

    def _init_workspace(self) -> None:
        """Set up the refilled matrices and the numbers independent of θ and the iterate."""
        qp, N = self.qp, self.horizon
        self._P, self._Am, self._Pfull, self._AT = qp.workspace()
        self._lbu = np.tile(self.u_lb, N)
        self._ubu = np.tile(self.u_ub, N)
        self._zeros_s = np.zeros(N * self.nx)
        self._inf_s = np.full(N * self.nx, np.inf)
        self._q_slack = self._wk[1:].ravel()
        self._theta_cache: dict[str, Any] | None = None

    def _theta_data(self, theta: NMPCTheta) -> dict[str, Array]:
        """Return the QP numbers that depend on θ only (cached for the last θ seen)."""
        cache = self._theta_cache
        if cache is not None and cache["theta"] is theta:
            return cache
        v = theta.values
        N, nx, g = self.horizon, self.nx, self.gpow
        Hl = v["H_l"]
        HN, _ = psd_project(g[N] * v["H_Vf"], 0.0)
        qu = g[:N, None] * v["h_l"][nx:]
        qx = np.empty((N, nx))
        qx[: N - 1] = g[1:N, None] * v["h_l"][:nx]
        qx[N - 1] = g[N] * v["h_Vf"]
        cache = {
            "theta": theta,
            "Hs": g[:N, None, None] * Hl,
            "HN": HN,
            "dHN": HN - g[N] * v["H_Vf"],
            "qu": qu,
            "qx": qx,
            "xl": np.tile(v["x_l"], N),
            "xu": np.tile(v["x_u"], N),
        }
        self._theta_cache = cache
        return cache

    def _qp_data(self, s: Array, theta: NMPCTheta, X: Array, U: Array, y: Array,
                 a: Array | None) -> dict[str, Array]:
        """Linearise at ``(X, U)`` and build the QP numbers (``F, A, B, q, lo, hi, P, Ax``)."""
        v = theta.values
        qp, N, nx, nu = self.qp, self.horizon, self.nx, self.nu
        td = self._theta_data(theta)
        Hl = v["H_l"]
        chi = -y[qp.r_dyn : qp.r_dyn + N * nx].reshape(N, nx)
        Hm = None
        if self.hessian == "exact" and np.any(chi != 0.0):
            if hasattr(self.model, "linearize_hessian"):  # one call for both (optional API)
                F, A, B, Hm = self.model.linearize_hessian(X[:N], U, chi)
            else:
                F, A, B = self.model.linearize(X[:N], U)
                Hm = self.model.hessian_vector(X[:N], U, chi)
        else:
            F, A, B = self.model.linearize(X[:N], U)
        F = np.asarray(F, dtype=float) + v["c_f"]
        A = np.asarray(A, dtype=float)
        B = np.asarray(B, dtype=float)
        HN, dHN = td["HN"], td["dHN"]
        if Hm is None:
            # no model curvature: the blocks are γᵏ H_l (θ keeps H_l ≻ 0 in practice)
            Hs = td["Hs"].copy()
        else:
            Hs = td["Hs"] + np.asarray(Hm, dtype=float)
        # convexify: stage 0 only through its input block, the others as a whole
        Hs[0][nx:, nx:], _ = psd_project(Hs[0][nx:, nx:], 0.0)
        if N > 1:
            Hs[1:], _ = psd_project(Hs[1:], 0.0)
        dH = Hs - td["Hs"]
        # linear term q = q_J − ΔH z̄
        qu = td["qu"].copy()
        qu[0] += Hl[nx:, :nx] @ s
        qx = td["qx"].copy()
        qu -= np.einsum("kij,kj->ki", dH[:, nx:, nx:], U)
        if N > 1:
            Z = np.concatenate([X[1:N], U[1:]], axis=1)
            qu[1:] -= np.einsum("kij,kj->ki", dH[1:, nx:, :nx], X[1:N])
            qx[: N - 1] -= np.einsum("kij,kj->ki", dH[1:, :nx, :], Z)
        qx[N - 1] -= dHN @ X[N]
        q = np.concatenate([qu.ravel(), self._q_slack, qx.ravel()])
        # rows
        c = F - np.einsum("kij,kj->ki", A, X[:N]) - np.einsum("kij,kj->ki", B, U)
        c[0] = F[0] - B[0] @ U[0]
        c = c.ravel()
        lbu, ubu = self._lbu, self._ubu
        if a is not None:
            lbu = lbu.copy()
            ubu = ubu.copy()
            lbu[:nu] = a
            ubu[:nu] = a
        lo = np.concatenate([lbu, self._zeros_s, c, td["xl"], -self._inf_s])
        hi = np.concatenate([ubu, self._inf_s, c, self._inf_s, td["xu"]])
        Pdata = qp.P_values(Hs, HN)
        Adata = qp.A_values(A, B)
        return {"F": F, "A": A, "B": B, "q": q, "lo": lo, "hi": hi, "P": Pdata, "Ax": Adata}

    def _matrices(self, d: dict[str, Array]) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """Return the QP's ``P`` (upper triangle) and constraint matrix with ``d``'s numbers.

        The matrices are kept by the scheme and refilled in place (fixed pattern), so they
        are valid until the next call.
        """
        qp = self.qp
        self._P.data[:] = d["P"]
        self._Am.data[:] = d["Ax"]
        self._Pfull.data[:] = d["P"][qp.Pfull_src]
        self._AT.data[:] = d["Ax"][qp.AT_src]
        return self._P, self._Am

    def _kkt_inputs(self, X: Array, z: Array, y: Array, d: dict[str, Array]) -> tuple:
        """Return the arguments of :func:`lqmpc.kernels.nmpc.kkt_residual` at ``(z, y)``."""
        self._matrices(d)
        Pf, AT, Am = self._Pfull, self._AT, self._Am
        return (Pf.indptr, Pf.indices, Pf.data, AT.indptr, AT.indices, AT.data,
                Am.indptr, Am.indices, Am.data, z, y, d["q"], d["lo"], d["hi"], d["F"], X,
                self.qp.ineq_mask)

    def _kkt(self, X: Array, z: Array, y: Array, d: dict[str, Array]
             ) -> tuple[float, float, float, int]:
        """Scaled KKT residual of the NLP at (z, y) with the linearisation ``d`` at z.

        Returns ``(residual, stationarity, dynamics defect, weakly active count)``
        (:func:`lqmpc.kernels.nmpc.kkt_residual`).
        """
        res, r_stat, r_dyn, n_weak = kkt_residual(*self._kkt_inputs(X, z, y, d))
        return float(res), float(r_stat), float(r_dyn), int(n_weak)

    def _osqp_solve(self, d: dict[str, Array], z0: Array, y0: Array, screen: bool,
                    ws: WarmStart) -> tuple[Array, Array, str, int]:
        """One OSQP solve (the loose screening solver or the tight one), warm-started."""
        attr = "solver_screen" if screen else "solver"
        solver = getattr(ws, attr)
        if solver is None:
            P, Am = self._matrices(d)
            solver = self._osqp.OSQP()
            settings = OSQP_SCREEN if screen else self.osqp_settings
            solver.setup(P, d["q"], Am, d["lo"], d["hi"], **settings)
            setattr(ws, attr, solver)
        else:
            solver.update(q=d["q"], l=d["lo"], u=d["hi"], Px=d["P"], Ax=d["Ax"])
        solver.warm_start(x=z0, y=y0)
        res = solver.solve(raise_error=False)
        st = str(res.info.status).lower()
        z = np.array(res.x, dtype=float)
        y = np.array(res.y, dtype=float)
        nit = int(res.info.iter)
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(y))):
            return z, y, "nonfinite", nit
        return z, y, st, nit

    def _qp_solve(self, d: dict[str, Array], z0: Array, y0: Array, ws: WarmStart
                  ) -> tuple[Array, Array, str, int]:
        """Solve the SQP subproblem; returns ``(z, y, status, iterations)``.

        ``iterations`` counts OSQP iterations plus equality-constrained (active-set) solves.
        """
        nit = 0
        paths = self.qp_paths
        if self.qp_method == "active-set":
            ref = self._refine(d, z0, y0, self.active_set_iter)
            if ref is not None:
                paths["active_set"] += 1
                return ref[0], ref[1], "solved", ref[2]
            nit += self.active_set_iter
            z, y, st, n_os = self._osqp_solve(d, z0, y0, True, ws)
            nit += n_os
            if st != "nonfinite":
                ref = self._refine(d, z, y, self.active_set_iter)
                if ref is not None:
                    paths["screen"] += 1
                    return ref[0], ref[1], "solved", nit + ref[2]
                nit += self.active_set_iter
        z, y, st, n_os = self._osqp_solve(d, z0, y0, False, ws)
        nit += n_os
        if st == "nonfinite":
            paths["failed"] += 1
            return z, y, st, nit
        ref = self._refine(d, z, y, 1)
        if ref is not None:
            # the refined point satisfies the QP's KKT conditions exactly on its active set and
            # is primal and dual feasible: a certificate of optimality, whatever OSQP's status
            paths["osqp"] += 1
            return ref[0], ref[1], "solved", nit + ref[2]
        if st != "solved":
            paths["failed"] += 1
            return z, y, st, nit
        paths["osqp"] += 1
        return z, y, "solved", nit

    def _kkt_matrix(self, d: dict[str, Array], rows: NDArray[np.intp],
                    P_data: Array | None = None) -> sp.csc_matrix:
        """``[[P, A_aᵀ], [A_a, 0]]`` (CSC) for the active ``rows``, assembled from the patterns."""
        qp = self.qp
        n = qp.n
        pv = d["P"] if P_data is None else P_data
        keep = np.zeros(n + qp.m, dtype=bool)
        keep[:n] = True
        keep[n + rows] = True
        data, indices, indptr = kkt_select(qp.K_rows, qp.K_cols, qp.K_src,
                                           np.concatenate([pv, d["Ax"]]), keep)
        size = n + rows.size
        return sp.csc_matrix((data, indices, indptr), shape=(size, size))

    def _resolve_determined_slacks(self, d: dict[str, Array], low: NDArray[np.bool_],
                                   up: NDArray[np.bool_]) -> None:
        r"""Keep one row per slack of a state that the active input rows determine.

        When every input ``u_0..u_{k-1}`` lies on an active row (always ``u_0`` for Qθ,
        whose embedding ``u_0 = a`` is the equality ``lo = hi = a`` of its bound rows), the
        dynamics rows fix the state: ``x_1 = c_0 + B_0 u_0`` and
        ``x_{j+1} = c_j + A_j x_j + B_j u_j``. Of the three rows of one slack, ``σ ≥ 0``,
        ``x + σ ≥ x_l`` and ``x − σ ≤ x_u`` (the slack is in no other row), any two active
        ones are then linearly dependent with the input and dynamics rows: the KKT matrix is
        singular and the split of the slack weight ``γᵏ w_i = μ_σ + μ_lb + μ_ub`` is not
        unique. Such a pair (or triple) is replaced by the single row that the known state
        selects: the ``x_l`` row when ``x < x_l`` (``σ > 0``, ``μ_lb = γᵏ w_i``), the ``x_u``
        row when ``x > x_u``, else ``σ ≥ 0`` (``μ_lb = μ_ub = 0``), each by more than half
        the certificate's feasibility tolerance ``1e-9 (1 + |x|)``. That is the exact
        solution of the component, so the active-set step keeps it. A single active row is
        left to the certificate. Updates ``low, up`` in place.
        """
        qp, N, nx, nu = self.qp, self.horizon, self.nx, self.nu
        lo, hi = d["lo"], d["hi"]
        A, B = d["A"], d["B"]
        sr, lr_, ur = qp.slack_rows
        x = None
        for k in range(N):
            iu = slice(qp.iu(k), qp.iu(k) + nu)
            lu, uu = low[iu], up[iu]
            if not np.all(lu | uu):
                return
            u = np.where(lu, lo[iu], hi[iu])
            c = lo[qp.r_dyn + k * nx : qp.r_dyn + (k + 1) * nx]
            x = c + B[k] @ u if k == 0 else c + A[k] @ x + B[k] @ u
            j = slice(k * nx, (k + 1) * nx)
            rs, rl, ru = sr[j], lr_[j], ur[j]
            n_act = (low[rs] | up[rs]).astype(int) + low[rl] + up[ru]
            conflict = n_act >= 2
            if not conflict.any():
                continue
            tol = 0.5e-9 * (1.0 + np.abs(x))
            with np.errstate(invalid="ignore"):
                pick_l = x < lo[rl] - tol
                pick_u = ~pick_l & (x > hi[ru] + tol)
            pick_s = ~(pick_l | pick_u)
            for rows_, pick, side in ((rs, pick_s, low), (rl, pick_l, low), (ru, pick_u, up)):
                r = rows_[conflict]
                low[r] = False
                up[r] = False
                side[r] = pick[conflict]

    def _refine(self, d: dict[str, Array], z: Array, y: Array, max_solves: int
                ) -> tuple[Array, Array, int] | None:
        """Primal-dual active-set iterations on the QP, from the active set of ``(z, y)``.

        The first active set is read from ``(z, y)`` (rows with a multiplier of the right
        sign, or at their bound with a right-signed multiplier); each iteration solves the
        equality-constrained QP on it exactly (sparse LU of the KKT matrix) and stops when
        the solution is primal feasible with multipliers of the right sign, a certificate of
        optimality for the convex QP. Otherwise the rows with a wrong-signed multiplier
        leave, the violated rows enter (the primal-dual active-set update) and it solves
        again, at most ``max_solves`` times. Returns ``(z, y, solves)`` or None.
        """
        _, Am = self._matrices(d)
        lo, hi = d["lo"], d["hi"]
        low, up, ymax = identify_active_set(Am @ z, y, lo, hi)
        if self.qp_method == "active-set":  # a wrong-signed dual on an infinite side: inactive
            low &= lo > -np.inf
            up &= hi < np.inf
        n = self.qp.n
        rhs_q = -d["q"]
        sr, lr_, ur = self.qp.slack_rows
        for it in range(1, max_solves + 1):
            if self.qp_method == "active-set":
                # a slack in no active row has no curvature and no constraint (singular KKT):
                # fix it at its bound σ = 0; the active-set step frees it when that is wrong
                act = low | up
                free = ~(act[sr] | act[lr_] | act[ur])
                low[sr[free]] = True
                self._resolve_determined_slacks(d, low, up)
            rows = np.flatnonzero(low | up)
            b = np.where(low, lo, hi)[rows]
            if not np.all(np.isfinite(b)):
                return None
            K = self._kkt_matrix(d, rows)
            try:
                sol = spla.splu(K).solve(np.concatenate([rhs_q, b]))
            except RuntimeError:
                return None
            if not np.all(np.isfinite(sol)):
                return None
            zr = sol[:n]
            yr = np.zeros_like(y)
            yr[rows] = sol[n:]
            # certified optimal, or the primal-dual active-set update of (low, up)
            if active_set_update(Am @ zr, yr, lo, hi, low, up, ymax):
                return zr, yr, it
        return None
