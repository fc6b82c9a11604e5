r"""The SQP iteration of the ENMPC: cost, merit function, line search and the solution record.

Globalisation: backtracking (Armijo) line search on the ℓ1 merit function
``φ(z) = J(z) + ρ ‖x_{k+1} − f(x_k, u_k) − c_f‖₁`` with ``ρ ≥ 1.1 ‖χ‖∞`` (inequalities are
linear, so every trial point satisfies them). Convergence: the scaled KKT residual of the NLP
(stationarity with exact Jacobians, dynamics defect, dual sign and complementarity) below
``tol``. A solve that does not converge has ``success=False`` and NaN value/``u0``.

``J`` is the cost ``eq:param_nmpc:cost``,
``J = λθ(x₀) + Σ_{k<N} γᵏ (lθ(x_k, u_k) + wᵀσ_k) + γᴺ (Vfθ(x_N) + w_fᵀσ_N)``.

:class:`SQPMixin` is the part of :class:`~lqmpc.nmpc.scheme.NonlinearMPC` that runs the
iteration; each step's QP comes from :class:`~lqmpc.nmpc.qp.QPSubproblemMixin`.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from .sensitivity import licq_holds
from .solution import Guess, NMPCSolution, WarmStart
from .theta import NMPCTheta

__all__ = ["SQPMixin"]

Array = NDArray[np.float64]


class SQPMixin:
    """SQP iterations of :class:`~lqmpc.nmpc.scheme.NonlinearMPC` (see the module notes).

    Uses the scheme's ``qp``, ``model``, ``horizon``, ``nx``, ``nu``, ``gpow``, ``_wk`` (the
    discounted slack weights), ``tol``, ``max_iter`` and the QP methods of
    :class:`~lqmpc.nmpc.qp.QPSubproblemMixin`.
    """

    def _min_slack(self, theta: NMPCTheta, X: Array) -> Array:
        """Return the smallest feasible slacks ``max(0, x_l − x, x − x_u)`` of the states."""
        v = theta.values
        with np.errstate(invalid="ignore"):
            return np.maximum(0.0, np.maximum(v["x_l"] - X, X - v["x_u"]))

    def _objective(self, s: Array, theta: NMPCTheta, X: Array, U: Array, sig: Array) -> float:
        """Return the cost ``J`` (``eq:param_nmpc:cost``) of a trajectory with slacks ``sig``."""
        v = theta.values
        N, g = self.horizon, self.gpow
        Z = np.hstack([X[:N], U])
        stage = 0.5 * np.einsum("ki,ij,kj->k", Z, v["H_l"], Z) + Z @ v["h_l"] + v["c_l"]
        xN = X[N]
        term = 0.5 * xN @ v["H_Vf"] @ xN + v["h_Vf"] @ xN + v["c_Vf"]
        lam = 0.5 * s @ v["H_lam"] @ s + v["h_lam"] @ s + v["c_lam"]
        return float(lam + g[:N] @ stage + g[N] * term + np.sum(self._wk * sig))

    def _gradient_z(self, s: Array, theta: NMPCTheta, X: Array, U: Array) -> Array:
        """∇_z J in the QP layout (slack part: discounted weights)."""
        v = theta.values
        N, nx, g = self.horizon, self.nx, self.gpow
        Z = np.hstack([X[:N], U])
        G = g[:N, None] * (Z @ v["H_l"] + v["h_l"])
        gx = np.empty((N, nx))
        gx[: N - 1] = G[1:, :nx]
        gx[N - 1] = g[N] * (v["H_Vf"] @ X[N] + v["h_Vf"])
        return np.concatenate([G[:, nx:].ravel(), self._wk[1:].ravel(), gx.ravel()])

    def _merit(self, s: Array, theta: NMPCTheta, X: Array, U: Array, sig: Array,
               rho: float) -> tuple[float, float]:
        """``(φ, ‖defect‖₁)``: the ℓ1 merit ``J + ρ ‖f(x_k, u_k) + c_f − x_{k+1}‖₁``."""
        v = theta.values
        F = self.model.step(X[:-1], U) + v["c_f"]
        cnorm = float(np.abs(F - X[1:]).sum())
        return self._objective(s, theta, X, U, sig) + rho * cnorm, cnorm

    def _sqp(self, kind: str, s: Array, a: Array | None, theta: NMPCTheta, init: Guess,
             t0: float, ws: WarmStart) -> NMPCSolution:
        """Run the SQP from ``init``; the OSQP workspaces and the warm start of ``ws``."""
        qp, N, nx = self.qp, self.horizon, self.nx
        X, U, y = init.x.copy(), init.u.copy(), init.y.copy()
        sig = self._min_slack(theta, X)
        sig[0] = 0.0
        z = qp.pack(X, U, sig)
        rho = 0.0
        qp_iters = 0
        status, message = "max_iter", f"no convergence in {self.max_iter} SQP iterations"
        res = float("inf")
        n_weak = 0
        it = 0
        d = None
        for it in range(self.max_iter + 1):  # noqa: B007 - `it` is reported
            d = self._qp_data(s, theta, X, U, y, a)
            if not (np.all(np.isfinite(d["P"])) and np.all(np.isfinite(d["Ax"]))
                    and np.all(np.isfinite(d["q"]))):
                status, message = "nonfinite", "the model or its derivatives returned NaN/inf"
                break
            res, _, _, n_weak = self._kkt(X, z, y, d)
            if res <= self.tol:
                status, message = "optimal", ""
                break
            if it == self.max_iter:
                break
            zq, yq, st, nit = self._qp_solve(d, z, y, ws)
            qp_iters += nit
            if st != "solved":
                status, message = "qp_failed", f"OSQP returned {st!r} at SQP iteration {it}"
                break
            dz = zq - z
            ydyn = yq[qp.r_dyn : qp.r_dyn + N * nx]
            rho = max(rho, 1.1 * float(np.abs(ydyn).max(initial=0.0)) + 1e-8)
            phi0, c0 = self._merit(s, theta, X, U, sig, rho)
            grad = self._gradient_z(s, theta, X, U)
            D = float(grad @ dz) - rho * c0
            alpha = 1.0
            accepted = False
            noise = 1e-13 * (1.0 + abs(phi0))
            while alpha >= 1e-8:
                zt = z + alpha * dz
                Xt, Ut, st_ = qp.unpack(zt, s)
                phit, _ = self._merit(s, theta, Xt, Ut, st_, rho)
                if np.isfinite(phit) and (
                    phit <= phi0 + 1e-4 * alpha * min(D, 0.0) or abs(alpha * D) <= noise
                ):
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                status = "line_search_failed"
                message = f"no acceptable step at SQP iteration {it} (D = {D:.3g})"
                break
            z = zt
            y = y + alpha * (yq - y)
            X, U, sig = qp.unpack(z, s)
        X, U, sig = qp.unpack(z, s)
        success = status == "optimal"
        licq = False
        if success:
            _, Am = self._matrices(d)
            v = theta.values
            licq = licq_holds(qp, Am @ z, d["lo"], d["hi"], d["A"], d["B"], s, v["x_l"],
                              v["x_u"])
            ws.last = Guess(X.copy(), U.copy(), y.copy())
        return self._package(kind, s, a, theta, X, U, sig, y, status, it, qp_iters, t0, res,
                             n_weak, licq, message)

    def _package(self, kind: str, s: Array, a: Array | None, theta: NMPCTheta, X: Array,
                 U: Array, sig: Array, y: Array, status: str, it: int, qp_iters: int,
                 t0: float, res: float, n_weak: int, licq: bool, message: str
                 ) -> NMPCSolution:
        """Build the :class:`NMPCSolution` of the iterate.

        The multipliers are read from the QP layout's ``y`` (signs as in :mod:`.qp`), those
        of stage 0 in closed form.
        """
        qp, N, nx, nu = self.qp, self.horizon, self.nx, self.nu
        v = theta.values
        success = status == "optimal"
        sig = sig.copy()
        sig[0] = self._min_slack(theta, X[:1])[0]
        yb_u = y[: qp.n_u].reshape(N, nu)
        nu_lb = np.maximum(-yb_u, 0.0)
        nu_ub = np.maximum(yb_u, 0.0)
        zeta = np.zeros(nu)
        if kind == "Q":
            zeta = yb_u[0].copy()
            nu_lb[0] = 0.0
            nu_ub[0] = 0.0
        mu_sigma = np.zeros((N + 1, nx))
        mu_sigma[1:] = np.maximum(-y[qp.n_u : qp.n_b].reshape(N, nx), 0.0)
        chi = -y[qp.r_dyn : qp.r_dyn + N * nx].reshape(N, nx)
        mu_lb = np.zeros((N + 1, nx))
        mu_ub = np.zeros((N + 1, nx))
        mu_lb[1:] = np.maximum(-y[qp.r_lo : qp.r_lo + N * nx].reshape(N, nx), 0.0)
        mu_ub[1:] = np.maximum(y[qp.r_up : qp.r_up + N * nx].reshape(N, nx), 0.0)
        # stage 0 (x0 = s): closed form, μ = w where the bound is violated
        with np.errstate(invalid="ignore"):
            mu_lb[0] = np.where(v["x_l"] > s, self._wk[0], 0.0)
            mu_ub[0] = np.where(s > v["x_u"], self._wk[0], 0.0)
            mu_sigma[0] = np.where((v["x_l"] > s) | (s > v["x_u"]), 0.0, self._wk[0])
            n_weak += int(np.count_nonzero((s == v["x_l"]) | (s == v["x_u"])))
        value = self._objective(s, theta, X, U, sig) if success else float("nan")
        u0 = U[0].copy() if success else np.full(nu, np.nan)
        return NMPCSolution(
            kind, s.copy(), None if a is None else a.copy(), theta, value, u0, status, success,
            it, time.perf_counter() - t0, res, n_weak, licq, message,
            x=X, u=U, sigma=sig, chi=chi, mu_lb=mu_lb, mu_ub=mu_ub, nu_lb=nu_lb, nu_ub=nu_ub,
            zeta=zeta, mu_sigma=mu_sigma, qp_iterations=qp_iters, _y=y.copy(),
        )
