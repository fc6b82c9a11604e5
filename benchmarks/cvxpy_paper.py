"""The paper's linear MPC written in cvxpy (DPP), for the benchmarks against cvxpylayers.

Shared by ``bench_torch.py`` and ``bench_batch.py`` (imported from the benchmarks folder,
which is on ``sys.path`` when a script there runs).
"""

from __future__ import annotations

import numpy as np


def cvxpy_problem(mpc, theta):
    """The paper's linear MPC (as :func:`paper_linear_mpc` builds it) in cvxpy (DPP)."""
    import cvxpy as cp

    N, g = mpc.horizon, mpc.gamma
    H = theta.values["H_l"]
    S_N = theta.values["H_Vf"]
    w = np.asarray(mpc.w, dtype=float)
    x_lb, x_ub = np.asarray(mpc.x_lb, dtype=float), np.asarray(mpc.x_ub, dtype=float)
    p = {"s": cp.Parameter(2), "f": cp.Parameter(3), "A": cp.Parameter((2, 2)),
         "B": cp.Parameter((2, 1)), "b": cp.Parameter(2), "x_lb": cp.Parameter(2),
         "x_ub": cp.Parameter(2)}
    x = cp.Variable((N + 1, 2))
    u = cp.Variable((N, 1))
    sig = cp.Variable((N, 2), nonneg=True)
    cost, cons = 0, [x[0] == p["s"]]
    for k in range(N):
        z = cp.hstack([x[k], u[k]])
        cost += g ** k * (0.5 * cp.quad_form(z, H) + w @ sig[k]) + p["f"] @ z
        cons += [x[k + 1] == p["A"] @ x[k] + p["B"] @ u[k] + p["b"],
                 u[k] >= mpc.u_lb, u[k] <= mpc.u_ub,
                 x[k] >= x_lb + p["x_lb"] - sig[k], x[k] <= x_ub + p["x_ub"] + sig[k]]
    cost += g ** N * 0.5 * cp.quad_form(x[N], S_N)
    prob = cp.Problem(cp.Minimize(cost), cons)
    assert prob.is_dpp()
    return prob, p, u


def cvxpy_condensed(mpc, theta):
    """lqmpc's condensed QP of ``(mpc, θ)`` in cvxpy (DPP), the state ``s`` the parameter.

    ``min_z ½ zᵀP z + (q0 + Qs s)ᵀz`` s.t. ``lo0 + LS s ≤ [z_b; C z] ≤ hi0 + LS s`` (the
    finite rows only): the numbers :meth:`CondensedBuilder.vectors` hands the solver for
    ``s`` (Vθ; the constant ``c0 + csᵀs + ½sᵀCss s`` left out). Returns ``(problem, s, z)``;
    ``z[:nu]`` is πθ(s) (``eq:ENMPC:Policy``).
    """
    import cvxpy as cp

    data = mpc._data(theta)
    ex = data.extra
    P, C = np.asarray(data.P, float), np.asarray(data.C, float)
    n, nb = P.shape[0], mpc.builder.n_bounded
    R = np.vstack([np.eye(n)[:nb], C])
    LS, lo0, hi0 = ex["LS_all"], ex["lo0"], ex["hi0"]
    lf, hf = np.isfinite(lo0), np.isfinite(hi0)
    s, z = cp.Parameter(mpc.nx), cp.Variable(n)
    cost = 0.5 * cp.quad_form(z, cp.psd_wrap(0.5 * (P + P.T))) + (data.q0 + data.Qs @ s) @ z
    cons = [R[lf] @ z >= lo0[lf] + LS[lf] @ s, R[hf] @ z <= hi0[hf] + LS[hf] @ s]
    prob = cp.Problem(cp.Minimize(cost), cons)
    assert prob.is_dpp()
    return prob, s, z
