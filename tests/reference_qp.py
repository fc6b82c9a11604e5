"""An independent reference for the linear MPC scheme: its definition solved by cvxpy + Clarabel.

Written from the module docstring of :mod:`lqmpc.mpc.linear` (``eq:param_nmpc:valuefunction``),
never from lqmpc's QP builders; used by the reliability tests (issue 14).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

__all__ = ["reference", "problem_of"]


def _factor(H):
    """``F`` with ``H = F Fᵀ`` (H symmetric positive semidefinite)."""
    lam, V = np.linalg.eigh(0.5 * (H + H.T))
    return V * np.sqrt(np.maximum(lam, 0.0))


def _stage_masks(P):
    N = P["N"]
    on = np.zeros(N + 1, bool)
    on[0] = P["constrain_x0"]
    on[1:N] = P["constrain_stages"]
    on[N] = P["constrain_terminal"]
    lo, hi = P["x_lb"] + P["dx_lb"], P["x_ub"] + P["dx_ub"]
    bounded = np.isfinite(P["x_lb"]) | np.isfinite(P["x_ub"])
    mask = on[:, None] & bounded[None, :]
    g = P["gamma"] ** np.arange(N + 1)
    d = g if P["discount_slack"] else np.ones(N + 1)
    Wl = np.vstack([np.tile(P["w"], (N, 1)), P["w_f"][None]]) * d[:, None] * mask
    Wq = np.vstack([np.tile(P["w2"], (N, 1)), P["w2_f"][None]]) * d[:, None] * mask
    return lo, hi, mask, g, Wl, Wq


def reference(P, s, a=None):
    """Solve the scheme of :mod:`lqmpc.mpc.linear`'s docstring with cvxpy + Clarabel.

    ``min V0 + λθ(x0) + Σ_k [γ^k (l(x_k, u_k) + wᵀσ_k + ½ w2ᵀσ_k²) + d_k fᵀ[x_k; u_k]]
    + γ^N (Vf(x_N) + w_fᵀσ_N + ½ w2_fᵀσ_N²)`` s.t. ``x_{k+1} = A x_k + B u_k + b``,
    ``x_0 = s``, ``u_lb ≤ u_k ≤ u_ub``, ``x̲ + θ.x_lb − σ_k ≤ x_k ≤ x̄ + θ.x_ub + σ_k`` on the
    constrained stages, ``σ ≥ 0`` (and ``u_0 = a`` for Qθ). Returns ``(status, value, u0,
    scale)`` with ``scale`` the sum of the absolute values of the cost terms at the optimum.
    """
    nx, nu, N = P["nx"], P["nu"], P["N"]
    lo, hi, mask, g, Wl, Wq = _stage_masks(P)
    x = cp.Variable((N + 1, nx))
    u = cp.Variable((N, nu))
    sig = cp.Variable((N + 1, nx), nonneg=True)
    cons = [x[0] == s, x[1:] == x[:-1] @ P["A"].T + u @ P["B"].T + np.tile(P["b"], (N, 1)),
            cp.multiply(~mask, sig) == 0]
    for j in range(nu):
        if np.isfinite(P["u_lb"][j]):
            cons.append(u[:, j] >= P["u_lb"][j])
        if np.isfinite(P["u_ub"][j]):
            cons.append(u[:, j] <= P["u_ub"][j])
    if a is not None:
        cons.append(u[0] == a)
    for j in range(nx):
        rows = np.flatnonzero(mask[:, j])
        if rows.size and np.isfinite(lo[j]):
            cons.append(x[rows, j] >= lo[j] - sig[rows, j])
        if rows.size and np.isfinite(hi[j]):
            cons.append(x[rows, j] <= hi[j] + sig[rows, j])
    Z = cp.hstack([x[:N], u])
    df = g[:N] if P["discount_f"] else np.ones(N)
    cost = (P["V0"] + 0.5 * s @ P["H_lam"] @ s + P["h_lam"] @ s + P["c_lam"]
            + 0.5 * cp.sum_squares(cp.multiply(np.sqrt(g[:N])[:, None], Z @ _factor(P["H_l"])))
            + g[:N] @ (Z @ P["h_l"]) + P["c_l"] * g[:N].sum() + df @ (Z @ P["f"])
            + g[N] * (0.5 * cp.sum_squares(_factor(P["H_Vf"]).T @ x[N]) + P["h_Vf"] @ x[N]
                      + P["c_Vf"])
            + cp.sum(cp.multiply(Wl, sig)) + 0.5 * cp.sum(cp.multiply(Wq, cp.square(sig))))
    prob = cp.Problem(cp.Minimize(cost), cons)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError:
        return "solver_error", np.nan, None, np.nan
    if prob.status != "optimal":
        return prob.status, np.nan, None, np.nan
    X, Uv, Sg = x.value, u.value, np.maximum(sig.value, 0.0)
    Zv = np.hstack([X[:N], Uv])
    aZ = np.abs(Zv)
    scale = (abs(P["V0"]) + 0.5 * np.abs(s) @ np.abs(P["H_lam"]) @ np.abs(s)
             + np.abs(P["h_lam"]) @ np.abs(s) + abs(P["c_lam"])
             + g[:N] @ (0.5 * np.einsum("ki,ij,kj->k", aZ, np.abs(P["H_l"]), aZ)
                        + aZ @ np.abs(P["h_l"]) + abs(P["c_l"]))
             + df @ (aZ @ np.abs(P["f"]))
             + g[N] * (0.5 * np.abs(X[N]) @ np.abs(P["H_Vf"]) @ np.abs(X[N])
                       + np.abs(P["h_Vf"]) @ np.abs(X[N]) + abs(P["c_Vf"]))
             + np.sum(Wl * Sg + 0.5 * Wq * Sg**2))
    return "optimal", float(prob.value), Uv[0].copy(), float(scale)



def problem_of(mpc, theta) -> dict:
    """The definition's data of a nominal scheme and θ (options from the validated spec)."""
    sp, v = mpc.spec, theta.values
    P = {"nx": sp.nx, "nu": sp.nu, "N": sp.horizon, "gamma": sp.gamma, "u_lb": sp.u_lb,
         "u_ub": sp.u_ub, "x_lb": sp.x_lb, "x_ub": sp.x_ub, "dx_lb": np.asarray(v["x_lb"]),
         "dx_ub": np.asarray(v["x_ub"]), "w": sp.w, "w_f": sp.w_f, "w2": sp.w2, "w2_f": sp.w2_f,
         "constrain_x0": sp.constrain_x0, "constrain_stages": sp.constrain_stages,
         "constrain_terminal": sp.constrain_terminal, "discount_f": sp.discount_f,
         "discount_slack": sp.discount_slack}
    for k in ("A", "B", "b", "H_l", "h_l", "f", "H_Vf", "h_Vf", "H_lam", "h_lam"):
        P[k] = np.asarray(v[k], dtype=float)
    for k in ("V0", "c_l", "c_Vf", "c_lam"):
        P[k] = float(v[k])
    return P
