"""An independent reference for the general linear MPC: its definition solved by cvxpy + Clarabel.

Written from the module docstring of :mod:`lqmpc.mpc.general` and the parameters of
:class:`lqmpc.LinearMPC` (stage rows, terminal rows and equality, rates, per-stage and hard
bounds, references, a disturbance preview), never from lqmpc's builders.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

__all__ = ["reference_general"]


def _factor(H):
    lam, V = np.linalg.eigh(0.5 * (H + H.T))
    return V * np.sqrt(np.maximum(lam, 0.0))


def reference_general(P, th, s, p, a=None):
    """Solve the general scheme for the problem ``P`` (a dict of options), θ values ``th``
    (a dict), state ``s`` and per-solve parameters ``p`` (a dict of full-size arrays).

    Returns ``(status, value, u0)``.
    """
    nx, nu, N, gam = P["nx"], P["nu"], P["N"], P["gamma"]
    g = gam ** np.arange(N + 1)
    dsl = g if P.get("discount_slack", True) else np.ones(N + 1)
    xr, ur, d, up = p["x_ref"], p["u_ref"], p["d"], p["u_prev"]
    x = cp.Variable((N + 1, nx))
    u = cp.Variable((N, nu))
    cons = [x[0] == s, x[1:] == x[:N] @ th["A"].T + u @ th["B"].T + th["b"][None, :] + d]
    cost = th["V0"] + 0.5 * s @ th["H_lam"] @ s + th["h_lam"] @ s + th["c_lam"]
    Z = cp.hstack([x[:N], u])
    DZ = Z - np.hstack([xr[:N], ur])
    F = _factor(th["H_l"])
    df = g[:N] if P.get("discount_f", False) else np.ones(N)
    cost += (0.5 * cp.sum_squares(cp.multiply(np.sqrt(g[:N])[:, None], DZ @ F))
             + g[:N] @ (DZ @ th["h_l"]) + th["c_l"] * g[:N].sum() + df @ (Z @ th["f"]))
    FV = _factor(th["H_Vf"])
    dN = x[N] - xr[N]
    cost += g[N] * (0.5 * cp.sum_squares(FV.T @ dN) + th["h_Vf"] @ dN + th["c_Vf"])
    DU = u - cp.vstack([up[None, :], u[:N - 1]]) if N > 1 else u - up[None, :]
    if np.any(P["R_du"]):
        cost += cp.sum_squares(cp.multiply(np.sqrt(g[:N])[:, None], DU @ _factor(P["R_du"])))
    for i in range(nu):
        if np.isfinite(P["du_lb"][i]):
            cons.append(DU[:, i] >= P["du_lb"][i])
        if np.isfinite(P["du_ub"][i]):
            cons.append(DU[:, i] <= P["du_ub"][i])
    fin = np.isfinite(P["u_lb"])
    if fin.any():
        cons.append(u[fin] >= P["u_lb"][fin])
    fin = np.isfinite(P["u_ub"])
    if fin.any():
        cons.append(u[fin] <= P["u_ub"][fin])
    # state bounds: soft (one slack per stage and state) or hard on x_1..x_N
    on = np.zeros(N + 1, bool)
    on[0] = P["constrain_x0"]
    on[1:N] = P["constrain_stages"]
    on[N] = P["constrain_terminal"]
    lo = P["x_lb"] + th["x_lb"][None, :]
    hi = P["x_ub"] + th["x_ub"][None, :]
    has = on[:, None] & (np.isfinite(lo) | np.isfinite(hi))
    hard = has & P["x_hard"][None, :]
    hard[0] = False
    soft = has & ~P["x_hard"][None, :]
    W1 = np.vstack([np.tile(P["w"], (N, 1)), P["w_f"][None]]) * dsl[:, None] * soft
    W2 = np.vstack([np.tile(P["w2"], (N, 1)), P["w2_f"][None]]) * dsl[:, None] * soft
    sg = cp.Variable((N + 1, nx), nonneg=True)
    cons.append(cp.multiply(~soft, sg) == 0)
    cost += cp.sum(cp.multiply(W1, sg)) + 0.5 * cp.sum(cp.multiply(W2, cp.square(sg)))
    for M, side in ((lo, -1), (hi, 1)):
        sel = (soft | hard) & np.isfinite(M)
        if sel.any():
            slack = cp.multiply(soft[sel].astype(float), sg[sel])
            if side < 0:
                cons.append(x[sel] >= M[sel] - slack)
            else:
                cons.append(x[sel] <= M[sel] + slack)
    # stage rows, k = 0..N-1 (a row without D is not imposed at k = 0)
    nc = P["C"].shape[0]
    if nc:
        act = np.ones((N, nc), bool)
        act[0] = np.any(P["D"] != 0, axis=1)
        softc = (P["w_c"] > 0) | (P["w2_c"] > 0)
        G = x[:N] @ P["C"].T + u @ P["D"].T
        rhs = P["e"] + th["e"][None, :]
        sc = cp.Variable((N, nc), nonneg=True)
        Sm = act & softc[None, :]
        cons.append(cp.multiply(~Sm, sc) == 0)
        cost += cp.sum(cp.multiply(dsl[:N, None] * P["w_c"][None, :] * Sm, sc)) + 0.5 * cp.sum(
            cp.multiply(dsl[:N, None] * P["w2_c"][None, :] * Sm, cp.square(sc)))
        cons.append(G[act] <= rhs[act] + sc[act])
    ncf = P["C_f"].shape[0]
    if ncf:
        softf = (P["w_cf"] > 0) | (P["w2_cf"] > 0)
        sf = cp.Variable(ncf, nonneg=True)
        cons.append(cp.multiply(~softf, sf) == 0)
        cost += dsl[N] * (P["w_cf"] @ sf + 0.5 * P["w2_cf"] @ cp.square(sf))
        cons.append(P["C_f"] @ x[N] <= P["e_f"] + th["e_f"] + sf)
    if P["C_eq"].shape[0]:
        cons.append(P["C_eq"] @ x[N] == P["e_eq"])
    if a is not None:
        cons.append(u[0] == a)
    prob = cp.Problem(cp.Minimize(cost), cons)
    try:
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12,
                   tol_feas=1e-12, tol_ktratio=1e-10, max_iter=500)
    except cp.error.SolverError:
        return "solver_error", np.nan, None
    if prob.status not in ("optimal",):
        return prob.status, np.nan, None
    return "optimal", float(prob.value), np.asarray(u.value[0], dtype=float)
