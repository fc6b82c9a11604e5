"""Tests of the SQP-based ENMPC (lqmpc.nmpc) on the evaporator.

References used here are independent of the SQP code: scipy's SLSQP on the same discretised
NLP (states, inputs and slacks as variables, written out below), SLSQP on the *economic* NMPC
for the local-equivalence check, and central finite differences of the optimal value.
"""

import numpy as np
import pytest
from scipy.optimize import minimize

from lqmpc import (
    DifferentiationError,
    DimensionError,
    OptionError,
    ParameterError,
    SolverError,
    lqr,
)
from lqmpc.evaporator import U_LB, U_UB, X_LB, X_UB, Evaporator, EvaporatorEnv, initial_theta
from lqmpc.nmpc import NMPC_THETA_FIELDS, NMPCTheta, NonlinearMPC, economic_tuning

GAMMA = 0.99
N = 20
MODEL = Evaporator()


@pytest.fixture(scope="module")
def tune():
    return initial_theta(MODEL, gamma=GAMMA)


@pytest.fixture(scope="module")
def mpc(tune):
    return NonlinearMPC(MODEL, N, gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, w=1.0, u_guess=tune.u_s)


def _states(n, seed):
    """States around the operating point, some violating X2 >= 25 at stage 0."""
    rng = np.random.default_rng(seed)
    return np.array([25.0, 54.0]) + rng.normal(size=(n, 2)) * [3.0, 6.0]


# ---------------------------------------------------------------------- references


def _slsqp(theta, s, u_start, a=None, w=1.0):
    """SLSQP on the discretised ENMPC: variables (u_0..u_{N-1}, x_1..x_N, σ_1..σ_N).

    Written independently of lqmpc.nmpc (only the model's step and Jacobian are shared).
    Near the operating point only the bound X2 >= x_l[0] can be active, so only its slack is
    a variable (one per stage); the returned solution is checked to leave every other bound
    of θ strictly inactive, which makes it a solution of the full problem too. Variables are
    scaled by the inverse square roots of the stage Hessian's diagonal so that SLSQP's
    quasi-Newton start (identity) is well conditioned.
    """
    v = theta.values
    nx = nu = 2
    g = GAMMA ** np.arange(N + 1)
    nv = N * (nu + nx + 1)
    sig0 = np.maximum(0.0, np.maximum(v["x_l"] - s, s - v["x_u"]))

    def split(z):
        U = z[: N * nu].reshape(N, nu)
        X = np.vstack([s, z[N * nu : N * (nu + nx)].reshape(N, nx)])
        return U, X, z[N * (nu + nx) :]

    def J(z):
        U, X, S = split(z)
        Z = np.hstack([X[:N], U])
        st = 0.5 * np.einsum("ki,ij,kj->k", Z, v["H_l"], Z) + Z @ v["h_l"] + v["c_l"]
        t = 0.5 * X[N] @ v["H_Vf"] @ X[N] + v["h_Vf"] @ X[N] + v["c_Vf"]
        lam = 0.5 * s @ v["H_lam"] @ s + v["h_lam"] @ s + v["c_lam"]
        return float(lam + g[:N] @ st + g[N] * t + w * sig0.sum() + w * g[1:] @ S)

    def dJ(z):
        U, X, _ = split(z)
        Z = np.hstack([X[:N], U])
        G = g[:N, None] * (Z @ v["H_l"] + v["h_l"])
        gx = np.zeros((N, nx))
        gx[: N - 1] = G[1:, :nx]
        gx[N - 1] = g[N] * (v["H_Vf"] @ X[N] + v["h_Vf"])
        return np.concatenate([G[:, nx:].ravel(), gx.ravel(), w * g[1:]])

    def ceq(z):
        U, X, _ = split(z)
        return (MODEL.step(X[:N], U) + v["c_f"] - X[1:]).ravel()

    def ceq_jac(z):
        U, X, _ = split(z)
        _, A, B = MODEL.linearize(X[:N], U)
        Jm = np.zeros((N * nx, nv))
        for k in range(N):
            r = slice(k * nx, (k + 1) * nx)
            Jm[r, k * nu : (k + 1) * nu] = B[k]
            Jm[r, N * nu + k * nx : N * nu + (k + 1) * nx] = -np.eye(nx)
            if k:
                Jm[r, N * nu + (k - 1) * nx : N * nu + k * nx] = A[k]
        return Jm

    Cin = np.zeros((N, nv))  # X2_k + σ_k >= x_l[0]
    for k in range(N):
        Cin[k, N * nu + k * nx] = 1.0
        Cin[k, N * (nu + nx) + k] = 1.0

    def cin(z):
        _, X, S = split(z)
        return X[1:, 0] + S - v["x_l"][0]

    U0 = np.tile(u_start, (N, 1))
    if a is not None:
        U0[0] = a
    X0 = [s]
    for k in range(N):
        X0.append(MODEL.step(X0[-1], U0[k]))
    X0 = np.array(X0)
    z0 = np.concatenate([U0.ravel(), X0[1:].ravel(), np.maximum(0.0, v["x_l"][0] - X0[1:, 0])])
    d = np.diag(v["H_l"])
    D = np.concatenate([np.tile(1 / np.sqrt(d[2:]), N), np.tile(1 / np.sqrt(d[:2]), N),
                        np.ones(N)])
    lo = np.concatenate([np.tile(U_LB, N), np.full(N * nx, -np.inf), np.zeros(N)])
    hi = np.concatenate([np.tile(U_UB, N), np.full(N * (nx + 1), np.inf)])
    if a is not None:
        lo[:2] = hi[:2] = a
    bnds = [(None if not np.isfinite(lb) else lb, None if not np.isfinite(ub) else ub)
            for lb, ub in zip((lo - z0) / D, (hi - z0) / D, strict=True)]
    J0 = J(z0)
    res = minimize(
        lambda xi: J(z0 + D * xi) - J0, np.zeros(nv), jac=lambda xi: D * dJ(z0 + D * xi),
        method="SLSQP", bounds=bnds,
        constraints=[
            {"type": "eq", "fun": lambda xi: ceq(z0 + D * xi),
             "jac": lambda xi: ceq_jac(z0 + D * xi) * D},
            {"type": "ineq", "fun": lambda xi: cin(z0 + D * xi), "jac": lambda xi: Cin * D},
        ],
        options={"ftol": 1e-13, "maxiter": 1000},
    )
    # status 8 ("positive directional derivative") is SLSQP stopping once it cannot improve in
    # floating point; accepted when the point is feasible (the comparison then tests it)
    assert res.status in (0, 8), res.message
    z = z0 + D * res.x
    assert np.abs(ceq(z)).max() < 1e-8 and cin(z).min() > -1e-8
    U, X, _ = split(z)
    # the bounds left out are strictly inactive: the point solves the full problem as well
    assert np.all(X[1:, 0] < v["x_u"][0]) and np.all(X[1:, 1] > v["x_l"][1])
    assert np.all(X[1:, 1] < v["x_u"][1])
    return J(z), U[0]


def _economic_slsqp(tune, s):
    """SLSQP on the economic NMPC min Σγᵏ L + γᴺ V̂f with hard state bounds (k ≥ 1)."""
    v = tune.theta.values
    nx = nu = 2
    g = GAMMA ** np.arange(N + 1)
    # V̂f = V̄f − Λ with the storage Λ(x) = pᵀdx + dxᵀ dS dx of the tuning
    xs = tune.x_s
    Hf = v["H_Vf"] - 2.0 * tune.dS
    hf = v["h_Vf"] - tune.p + 2.0 * tune.dS @ xs
    cf = float(v["c_Vf"] + tune.p @ xs - xs @ tune.dS @ xs)

    def split(z):
        return z[: N * nu].reshape(N, nu), np.vstack([s, z[N * nu :].reshape(N, nx)])

    def J(z):
        U, X = split(z)
        term = 0.5 * X[N] @ Hf @ X[N] + hf @ X[N] + cf
        return float(g[:N] @ MODEL.economic_cost(X[:N], U) + g[N] * term)

    def dJ(z):
        U, X = split(z)
        G = g[:N, None] * MODEL.economic_gradient(X[:N], U)
        gx = np.zeros((N, nx))
        gx[: N - 1] = G[1:, :nx]
        gx[N - 1] = g[N] * (Hf @ X[N] + hf)
        return np.concatenate([G[:, nx:].ravel(), gx.ravel()])

    def ceq(z):
        U, X = split(z)
        return (MODEL.step(X[:N], U) - X[1:]).ravel()

    def ceq_jac(z):
        U, X = split(z)
        _, A, B = MODEL.linearize(X[:N], U)
        Jm = np.zeros((N * nx, N * (nu + nx)))
        for k in range(N):
            r = slice(k * nx, (k + 1) * nx)
            Jm[r, k * nu : (k + 1) * nu] = B[k]
            Jm[r, N * nu + k * nx : N * nu + (k + 1) * nx] = -np.eye(nx)
            if k:
                Jm[r, N * nu + (k - 1) * nx : N * nu + k * nx] = A[k]
        return Jm

    U0 = np.tile(tune.u_s, (N, 1))
    X0 = [s]
    for k in range(N):
        X0.append(MODEL.step(X0[-1], U0[k]))
    z0 = np.concatenate([U0.ravel(), np.array(X0[1:]).ravel()])
    D = np.concatenate([np.tile([7.0, 15.0], N), np.tile([0.25, 1.6], N)])
    # near x_s only X2 >= 25 can be active; the other state bounds are left out (they are
    # far from active, and SLSQP's subproblems get much cheaper)
    lo = np.concatenate([np.tile(U_LB, N), np.tile([X_LB[0], -np.inf], N)])
    hi = np.concatenate([np.tile(U_UB, N), np.full(N * nx, np.inf)])
    bnds = [(None if not np.isfinite(lb) else lb, None if not np.isfinite(ub) else ub)
            for lb, ub in zip((lo - z0) / D, (hi - z0) / D, strict=True)]
    J0 = J(z0)
    res = minimize(
        lambda xi: J(z0 + D * xi) - J0, np.zeros(z0.size), jac=lambda xi: D * dJ(z0 + D * xi),
        method="SLSQP", bounds=bnds,
        constraints=[{"type": "eq", "fun": lambda xi: ceq(z0 + D * xi),
                      "jac": lambda xi: ceq_jac(z0 + D * xi) * D}],
        options={"ftol": 1e-13, "maxiter": 1000},
    )
    # SLSQP stops with "positive directional derivative" once it cannot improve in floating
    # point; accept that when the iterate is feasible (checked) and the KKT system holds
    assert res.status in (0, 8), res.message
    assert np.abs(ceq(z0 + D * res.x)).max() < 1e-8
    U, _ = split(z0 + D * res.x)
    return U[0], J(z0 + D * res.x)


# ---------------------------------------------------------------------- θ record


def test_theta_record_roundtrip_and_validation():
    th = NMPCTheta.create(2, 2, H_l=np.eye(4), x_l=[25, 40], x_u=[100, 80])
    assert list(th.learnable) == list(NMPC_THETA_FIELDS)
    assert th.n_learnable == 4 + 2 + 1 + 4 + 2 + 1 + 16 + 4 + 1 + 2 + 2 + 2
    vec = th.flatten()
    assert vec.size == th.n_learnable == len(th.labels())
    assert th.labels()[0] == "H_lam[0,0]" and th.labels()[-1] == "x_u[1]"
    assert th.unflatten(vec).allclose(th)
    back = NMPCTheta.from_dict(th.to_dict())
    assert back.allclose(th) and back.learnable == th.learnable
    sub = th.replace(learnable=("c_f", "x_l"))
    np.testing.assert_array_equal(sub.flatten(), [0.0, 0.0, 25.0, 40.0])
    assert sub.unflatten([1.0, 2.0, 20.0, 41.0]).c_f.tolist() == [1.0, 2.0]
    assert th.min_eigenvalues()["H_l"] == pytest.approx(1.0)
    default = NMPCTheta.create(2, 2)
    assert np.all(np.isneginf(default.x_l)) and np.all(np.isposinf(default.x_u))
    with pytest.raises(ParameterError, match="unknown"):
        NMPCTheta.create(2, 2, A=np.eye(2))
    with pytest.raises(DimensionError, match="H_l"):
        NMPCTheta.create(2, 2, H_l=np.eye(3))
    with pytest.raises(ParameterError, match="symmetric"):
        NMPCTheta.create(2, 2, H_Vf=[[1.0, 2.0], [0.0, 1.0]])
    with pytest.raises(ParameterError, match="x_l ≤ x_u"):
        NMPCTheta.create(2, 2, x_l=[1.0, 1.0], x_u=[0.0, 2.0])
    with pytest.raises(ParameterError, match="finite"):
        NMPCTheta.create(2, 2, c_l=np.inf)
    with pytest.raises(DimensionError):
        th.unflatten(np.zeros(3))


# ---------------------------------------------------------------------- initial tuning


def test_initial_tuning_structure(tune):
    th = tune.theta
    ss_x, ss_u = tune.x_s, tune.u_s
    zs = np.concatenate([ss_x, ss_u])
    assert th.min_eigenvalues()["H_l"] > 0 and th.min_eigenvalues()["H_Vf"] > 0
    assert tune.active == ("lb:x[0]",) and tune.rho[0] > 0
    np.testing.assert_array_equal(th.c_f, 0.0)
    np.testing.assert_array_equal(th.x_l, X_LB)
    np.testing.assert_array_equal(th.x_u, X_UB)
    # lθ(z_s) = L(z_s); ∇lθ(z_s) = q = μ_lb e_X2 (rotated gradient; only the active bound)
    L_s = float(MODEL.economic_cost(ss_x, ss_u))
    assert 0.5 * zs @ th.H_l @ zs + th.h_l @ zs + th.c_l == pytest.approx(L_s, rel=1e-12)
    np.testing.assert_allclose(th.H_l @ zs + th.h_l, tune.q, atol=1e-8)
    assert tune.q[0] > 50 and np.abs(tune.q[1:]).max() < 1e-8
    # Vfθ(x_s) = L_s/(1−γ), λθ(x_s) = 0
    Vf = 0.5 * ss_x @ th.H_Vf @ ss_x + th.h_Vf @ ss_x + th.c_Vf
    assert Vf == pytest.approx(L_s / (1 - GAMMA), rel=1e-12)
    lam = 0.5 * ss_x @ th.H_lam @ ss_x + th.h_lam @ ss_x + th.c_lam
    assert abs(lam) < 1e-6 * L_s
    # H/2 = W + dW(dS) + ρ e eᵀ, the rotation being lqr.cost_rotation with dR = 0
    _, A, B = MODEL.linearize(ss_x, ss_u)
    rot = lqr.cost_rotation(np.zeros((2, 2)), tune.dS, np.zeros((2, 2)), A, B, gamma=GAMMA)
    E = np.zeros((4, 4))
    E[0, 0] = tune.rho[0]
    np.testing.assert_allclose(tune.H / 2, tune.W + rot + E, atol=1e-10)
    # the economic Lagrangian Hessian alone is indefinite (hence the ρ-term)
    assert np.linalg.eigvalsh(tune.W).min() < 0
    # the terminal Hessian solves the DARE of the tracking cost
    M = tune.H / 2
    assert lqr.dare_residual(A, B, M[:2, :2], M[2:, 2:], M[:2, 2:], tune.P / 2,
                             gamma=GAMMA) < 1e-10


def test_economic_tuning_rejects_mismatched_gamma():
    from lqmpc.evaporator import optimal_steady_state

    ss = optimal_steady_state(MODEL, gamma=1.0)
    with pytest.raises(ParameterError, match="same gamma"):
        economic_tuning(MODEL, ss, cost_gradient=MODEL.economic_gradient(ss.x, ss.u),
                        cost_hessian=np.zeros((4, 4)), gamma=0.9, x_l=X_LB, x_u=X_UB)


def test_tuned_scheme_is_locally_equivalent_to_economic_nmpc(tune):
    """u0 and V of the tuned ENMPC (exact relaxation w = 1e3 > μ) and of the economic NMPC
    (SLSQP, hard bounds) differ by O(δ²) and O(δ³) for s = x_s + δ d."""
    hard = NonlinearMPC(MODEL, N, gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, w=1e4, u_guess=tune.u_s,
                        tol=1e-11)
    d = np.array([0.6, -0.8])
    du, dv = [], []
    for delta in (2.0, 1.0):
        s = tune.x_s + delta * d
        u_eco, v_eco = _economic_slsqp(tune, s)
        sol = hard.value(s, tune.theta)
        assert sol.success
        du.append(np.abs(sol.u0 - u_eco).max())
        dv.append(abs(sol.value - v_eco))
        # to first order the feedback is the economic one: u0 moves by ~10 per unit δ
        assert np.abs(sol.u0 - tune.u_s).max() > 5 * delta
    assert du[0] < 3e-2 and 3.0 < du[0] / du[1] < 5.5  # second order
    assert dv[0] < 3.0 and dv[0] / dv[1] > 6.0  # third order


# ---------------------------------------------------------------------- SQP vs SLSQP


def _check_against_slsqp(mpc, tune, states, q_every=1):
    """|ΔV| ≤ 1e-5 and |Δu0| ≤ 1e-5 in absolute terms (values are ≈6e5, inputs ≈200; the
    measured worst cases over 100 states are 6e-7 and 3.5e-6, SLSQP's own accuracy)."""
    rng = np.random.default_rng(5)
    for i, s in enumerate(states):
        sol = mpc.value(s, tune.theta)
        assert sol.success, sol.message
        v_ref, u_ref = _slsqp(tune.theta, s, tune.u_s)
        assert abs(sol.value - v_ref) <= 1e-5
        np.testing.assert_allclose(sol.u0, u_ref, rtol=0, atol=1e-5)
        if i % q_every == 0:
            a = np.clip(sol.u0 + rng.normal(size=2) * [20.0, 20.0], U_LB, U_UB)
            q = mpc.action_value(s, a, tune.theta)
            assert q.success, q.message
            q_ref, _ = _slsqp(tune.theta, s, tune.u_s, a=a)
            assert abs(q.value - q_ref) <= 1e-5
            np.testing.assert_array_equal(q.u0, a)
            assert q.value >= sol.value - 1e-6


def test_sqp_agrees_with_slsqp(mpc, tune):
    """Acceptance: value and u0 of Vθ agree with SLSQP to 1e-5 at 20 states (Qθ at 10)."""
    _check_against_slsqp(mpc, tune, _states(20, 0), q_every=2)


@pytest.mark.slow
def test_sqp_agrees_with_slsqp_at_many_states(request, mpc, tune):
    import os

    expr = request.config.getoption("markexpr") or ""
    wanted = ("slow" in expr and "not slow" not in expr) or os.environ.get("LQMPC_SLOW") == "1"
    if not wanted:
        pytest.skip("extended SLSQP comparison (100 states): run with -m slow (or LQMPC_SLOW=1)")
    _check_against_slsqp(mpc, tune, _states(100, 11))


# ---------------------------------------------------------------------- gradients


def _fd_gradient(mpc, theta, s, a, sol):
    base = theta.flatten()
    fd = np.empty_like(base)
    for i in range(base.size):
        h = 1e-4 * abs(base[i]) if base[i] != 0.0 else 1e-4  # relative step
        vals = []
        for sgn in (1.0, -1.0):
            e = base.copy()
            e[i] += sgn * h
            th = theta.unflatten(e)
            sp = (mpc.value(s, th, guess=sol) if a is None
                  else mpc.action_value(s, a, th, guess=sol))
            assert sp.success
            vals.append(sp.value)
        fd[i] = (vals[0] - vals[1]) / (2 * h)
    return fd


@pytest.mark.parametrize("case", ["V", "V-violating-x0", "Q"])
def test_gradient_matches_central_differences(tune, case):
    mpc = NonlinearMPC(MODEL, N, gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, u_guess=tune.u_s,
                       tol=1e-12)
    th = tune.theta
    s = {"V": tune.x_s + [1.0, -2.0], "V-violating-x0": np.array([24.0, 55.0]),
         "Q": tune.x_s + [0.5, 1.0]}[case]
    a = np.array([200.0, 230.0]) if case == "Q" else None
    sol = mpc.value(s, th) if a is None else mpc.action_value(s, a, th)
    assert sol.success and sol.n_weakly_active == 0
    g = mpc.grad_theta(sol).flatten()
    fd = _fd_gradient(mpc, th, s, a, sol)
    # truncation O(h²) and value noise (~1e-10 relative) bound the FD error at ~1e-6 relative
    err = np.abs(fd - g) / np.maximum(1.0, np.abs(g))
    assert err.max() < 1e-5, dict(zip(th.labels(), err, strict=True))
    if case == "V-violating-x0":
        assert mpc.grad_theta(sol).x_l[0] >= 1.0  # the stage-0 slack weight w = 1 counts


def test_policy_sensitivity_matches_central_differences(tune):
    mpc = NonlinearMPC(MODEL, N, gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, u_guess=tune.u_s,
                       tol=1e-12)
    th = tune.theta
    s = np.array([24.0, 55.0])
    sol = mpc.value(s, th)
    S = mpc.policy_sensitivity(sol)
    assert S.shape == (th.n_learnable, 2)
    base = th.flatten()
    fd = np.empty_like(S)
    for i in range(base.size):
        h = 1e-4 * abs(base[i]) if base[i] != 0.0 else 1e-4
        us = []
        for sgn in (1.0, -1.0):
            e = base.copy()
            e[i] += sgn * h
            sp = mpc.value(s, th.unflatten(e), guess=sol)
            assert sp.success
            us.append(sp.u0)
        fd[i] = (us[0] - us[1]) / (2 * h)
    err = np.abs(fd - S) / np.maximum(1.0, np.abs(S))
    assert err.max() < 1e-5, dict(zip(th.labels(), err.max(axis=1), strict=True))
    # λθ and the constants do not move the policy
    for name in ("H_lam", "h_lam", "c_lam", "c_l", "c_Vf"):
        rows = [i for i, lab in enumerate(th.labels()) if lab.split("[")[0] == name]
        np.testing.assert_array_equal(S[rows], 0.0)
    q = mpc.action_value(s, sol.u0, th)
    with pytest.raises(DifferentiationError, match="kind 'V'"):
        mpc.policy_sensitivity(q)


def test_q_at_policy_equals_v(mpc, tune):
    s = tune.x_s + [2.0, 3.0]
    v = mpc.value(s, tune.theta)
    q = mpc.action_value(s, v.u0, tune.theta, guess=v)
    assert q.value == pytest.approx(v.value, rel=1e-12)
    gv, gq = mpc.grad_theta(v).flatten(), mpc.grad_theta(q).flatten()
    np.testing.assert_allclose(gq, gv, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(q.zeta, 0.0, atol=1e-6 * np.abs(q.chi).max())
    for a in ([120.0, 390.0], [390.0, 120.0]):
        assert mpc.action_value(s, a, tune.theta).value > v.value


# ---------------------------------------------------------------------- solver behaviour


def test_multipliers_and_statuses(mpc, tune):
    s = np.array([22.0, 45.0])
    sol = mpc.value(s, tune.theta)
    assert sol.status == "optimal" and sol.kkt_residual <= mpc.tol
    for arr in (sol.mu_lb, sol.mu_ub, sol.nu_lb, sol.nu_ub, sol.mu_sigma):
        assert arr.min() >= 0.0
    assert sol.mu_lb[0, 0] == pytest.approx(1.0)  # violated stage-0 bound: μ = w
    np.testing.assert_allclose(sol.x[0], s)
    # slack of a state row: μ_lb + μ_σ = γᵏ w
    k = 3
    assert sol.mu_lb[k, 0] + sol.mu_sigma[k, 0] == pytest.approx(GAMMA ** k, rel=1e-6)
    np.testing.assert_allclose(sol.zeta, 0.0)
    # the predicted trajectory satisfies the model
    np.testing.assert_allclose(MODEL.step(sol.x[:-1], sol.u), sol.x[1:], atol=1e-8)


def test_failure_is_reported_not_used(tune):
    short = NonlinearMPC(MODEL, N, gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, max_iter=1)
    sol = short.value(np.array([35.0, 70.0]), tune.theta, warm=False)
    assert not sol.success and sol.status == "max_iter"
    assert np.isnan(sol.value) and np.all(np.isnan(sol.u0))
    with pytest.raises(DifferentiationError, match="failed"):
        short.grad_theta(sol)
    with pytest.raises(SolverError):
        short.policy(np.array([35.0, 70.0]), tune.theta)
    q = short.action_value([30.0, 50.0], [500.0, 200.0], tune.theta)
    assert q.status == "infeasible" and not q.success


def test_weakly_active_bound_refuses_gradient(mpc, tune):
    s = np.array([25.0, 52.0])  # exactly on x_l at stage 0: the value has a kink there
    sol = mpc.value(s, tune.theta)
    assert sol.success and sol.n_weakly_active >= 1
    with pytest.raises(DifferentiationError, match="weakly active"):
        mpc.grad_theta(sol)
    assert mpc.grad_theta(sol, allow_subgradient=True).x_l[0] >= 0.0


def test_closed_loop_warm_start_and_gauss_newton(tune):
    kw = dict(gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, u_guess=tune.u_s)
    mpc = NonlinearMPC(MODEL, N, **kw)
    cold = NonlinearMPC(MODEL, N, **kw)
    gn = NonlinearMPC(MODEL, N, hessian="gauss-newton", **kw)
    env = EvaporatorEnv()
    s, _ = env.reset(seed=2)
    warm_its, cold_its = [], []
    for _ in range(12):
        sol = mpc.value(s, tune.theta)  # warm: previous solution shifted by one stage
        ref = cold.value(s, tune.theta, warm=False)
        assert sol.success and ref.success
        warm_its.append(sol.iterations)
        cold_its.append(ref.iterations)
        np.testing.assert_allclose(ref.u0, sol.u0, atol=1e-6)
        sol_gn = gn.value(s, tune.theta)
        assert sol_gn.success
        np.testing.assert_allclose(sol_gn.u0, sol.u0, atol=1e-5)
        s, *_ = env.step(sol.u0)
    assert np.mean(warm_its) < np.mean(cold_its)
    assert max(warm_its) <= 5


def test_scheme_validation(tune):
    with pytest.raises(ParameterError, match="horizon"):
        NonlinearMPC(MODEL, 0, u_lb=U_LB, u_ub=U_UB)
    with pytest.raises(OptionError, match="hessian"):
        NonlinearMPC(MODEL, 5, u_lb=U_LB, u_ub=U_UB, hessian="bfgs")
    with pytest.raises(ParameterError, match="u_lb"):
        NonlinearMPC(MODEL, 5, u_lb=U_UB, u_ub=U_LB)
    mpc = NonlinearMPC(MODEL, 5, u_lb=U_LB, u_ub=U_UB)
    with pytest.raises(ParameterError, match="NMPCTheta"):
        mpc.value([25.0, 50.0], object())
    with pytest.raises(DimensionError):
        mpc.value([25.0, 50.0, 1.0], tune.theta)
    with pytest.raises(DimensionError):
        mpc.value([25.0, 50.0], NMPCTheta.create(3, 2))
    assert mpc.objective([25.0, 50.0], tune.theta, np.full((6, 2), 30.0),
                         np.full((5, 2), 200.0)) > 0


# ---------------------------------------------------------------------- QP strategies


def test_active_set_qp_method_matches_osqp_in_closed_loop(tune):
    """The default QP strategy (active-set solves, OSQP as fallback) and the OSQP path give
    the same SQP solutions: both end at a verified KKT point (tol 1e-9), and each accepted
    QP solution is the exact equality-constrained solve on its active set, so the closed
    loops agree to rounding (1e-8 on values of ~6e5, 1e-7 on inputs of ~200)."""
    kw = dict(gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, u_guess=tune.u_s)
    fast = NonlinearMPC(MODEL, N, **kw)
    ref = NonlinearMPC(MODEL, N, qp_method="osqp", **kw)
    assert fast.qp_method == "active-set"
    env = EvaporatorEnv()
    s, _ = env.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(8):
        a, b = fast.value(s, tune.theta), ref.value(s, tune.theta)
        assert a.success and b.success
        assert a.kkt_residual <= fast.tol and b.kkt_residual <= ref.tol
        np.testing.assert_allclose(a.value, b.value, rtol=1e-12, atol=1e-8)
        np.testing.assert_allclose(a.u0, b.u0, rtol=0, atol=1e-7)
        act = np.clip(a.u0 + rng.normal(size=2) * 5.0, U_LB, U_UB)
        qa, qb = fast.action_value(s, act, tune.theta), ref.action_value(s, act, tune.theta)
        assert qa.success and qb.success
        np.testing.assert_allclose(qa.value, qb.value, rtol=1e-12, atol=1e-8)
        np.testing.assert_allclose(fast.grad_theta(qa, allow_subgradient=True).flatten(),
                                   ref.grad_theta(qb, allow_subgradient=True).flatten(),
                                   rtol=1e-6, atol=1e-6)
        s, *_ = env.step(a.u0)


def test_deterministic_plant_at_the_kink_solves(tune):
    """On the noise-free plant started at the economic steady state (X2 = 25, the bound
    active at the optimum), Vθ and Qθ solves with exploratory actions all converge."""
    mpc = NonlinearMPC(MODEL, N, gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, u_guess=tune.u_s)
    mq = NonlinearMPC(MODEL, N, gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, u_guess=tune.u_s)
    env = EvaporatorEnv(noise_scale=0.0)
    s, _ = env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(15):
        v = mpc.value(s, tune.theta)
        assert v.success, v.message
        a = np.clip(v.u0 + rng.normal(size=2), U_LB, U_UB)
        q = mq.action_value(s, a, tune.theta)
        assert q.success, q.message
        s, *_ = env.step(a)


def _w1000(tune, **kw):
    return NonlinearMPC(MODEL, N, gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, w=1000.0,
                        u_guess=tune.u_s, **kw)


def test_q_with_its_first_state_on_the_bound_is_solved_on_the_active_set_path(tune):
    """Qθ(s, πθ(s)) at w = 1000, where Vθ's x_1 sits on x_l (X2 = 25): with u_0 = a fixed,
    x_1 = f(s, a) + c_f is fixed too, so the rows σ_1 ≥ 0 and x_1 + σ_1 ≥ x_l are linearly
    dependent with the embedding and the dynamics (the split of γw between μ_σ and μ_lb is
    not unique; the KKT matrix on both rows is singular). The active-set path keeps only
    σ_1 ≥ 0 there, so every QP is solved exactly without OSQP; the returned multiplier is
    the left derivative in x_l, the right one is larger by the whole weight γw."""
    s = tune.x_s + [0.3, 1.0]
    th = tune.theta
    v = _w1000(tune).value(s, th)
    assert v.success
    assert abs(v.x[1, 0] - th.x_l[0]) < 1e-9 and v.mu_lb[1, 0] > 1.0  # the premise
    mq = _w1000(tune)
    q = mq.action_value(s, v.u0, th)
    assert q.success and q.kkt_residual <= mq.tol
    assert q.value == pytest.approx(v.value, rel=1e-12)
    assert mq.qp_paths["active_set"] == q.iterations
    assert mq.qp_paths["screen"] == mq.qp_paths["osqp"] == mq.qp_paths["failed"] == 0
    assert q.mu_lb[1, 0] == 0.0
    assert q.mu_sigma[1, 0] == pytest.approx(GAMMA * 1000.0, rel=1e-12)
    assert q.n_weakly_active >= 1  # x_1 on x_l with μ_lb = 0: Qθ has a kink in x_l here
    g = mq.grad_theta(q, allow_subgradient=True).x_l[0]
    h = 1e-4
    lower = mq.action_value(s, v.u0, th.replace(x_l=th.x_l - [h, 0.0]), guess=q)
    upper = mq.action_value(s, v.u0, th.replace(x_l=th.x_l + [h, 0.0]), guess=q)
    assert lower.success and upper.success
    left, right = (q.value - lower.value) / h, (upper.value - q.value) / h
    # one-sided differences: O(h) truncation (curvature ~2e2 of the smooth part) ≈ 2e-5 rel
    assert left == pytest.approx(g, rel=1e-4)
    assert right - left == pytest.approx(GAMMA * 1000.0, rel=1e-3)


def test_determined_slack_rows_are_resolved_by_the_known_state(tune):
    """The resolution of :meth:`NonlinearMPC._resolve_determined_slacks` on its own: with
    u_0 fixed and both σ_1 ≥ 0 and x_1 + σ_1 ≥ x_l active, the row the known x_1 selects
    stays (σ row when x_1 ≥ x_l, else the x_l row); rows of free inputs are untouched."""
    mpc = _w1000(tune)
    s = tune.x_s + [0.3, 1.0]
    v = mpc.value(s, tune.theta)
    qp = mpc.qp
    sr, lr_, ur = qp.slack_rows
    for shift, keep_sigma in ((-1.0, True), (1.0, False)):
        th = tune.theta.replace(x_l=tune.theta.x_l + [shift, 0.0])
        d = mpc._qp_data(s, th, v.x, v.u, v._y, v.u0)  # Qθ data: u_0 = a
        low = np.zeros(qp.m, dtype=bool)
        up = np.zeros(qp.m, dtype=bool)
        low[: qp.nu] = True  # the embedding rows
        low[qp.r_dyn : qp.r_lo] = True
        low[sr] = True  # every slack at σ = 0 ...
        low[lr_[0]] = True  # ... and X2's stage-1 row too: dependent, singular KKT
        rank = np.linalg.matrix_rank(mpc._kkt_matrix(d, np.flatnonzero(low)).toarray())
        assert rank == qp.n + np.count_nonzero(low) - 1
        mpc._resolve_determined_slacks(d, low, up)
        assert low[sr[0]] == keep_sigma and low[lr_[0]] == (not keep_sigma)
        assert low[sr[1:]].all() and not low[lr_[1:]].any()  # single rows are left alone
        assert not up.any()
        rows = np.flatnonzero(low)
        assert np.linalg.matrix_rank(mpc._kkt_matrix(d, rows).toarray()) == qp.n + rows.size
        # with u_0 free (Vθ data, no active input row) nothing is determined
        d = mpc._qp_data(s, th, v.x, v.u, v._y, None)
        low = np.zeros(qp.m, dtype=bool)
        low[[sr[0], lr_[0]]] = True
        mpc._resolve_determined_slacks(d, low, np.zeros(qp.m, dtype=bool))
        assert low[sr[0]] and low[lr_[0]]


@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_closed_loop_at_w1000_needs_no_osqp(tune, noise):
    """At the experiment's w = 1000 (the optimum hugs X2 = 25, so Qθ's determined x_1 is
    often on its bound) Vθ and Qθ with greedy and exploratory actions all converge, and the
    SQP subproblems are solved on the active-set path; the loose OSQP solve is a rare
    fallback (≤ 10 %), the tight one is not needed."""
    mpc, mq = _w1000(tune), _w1000(tune)
    env = EvaporatorEnv(noise_scale=noise, constraint_weight=1000.0)
    s, _ = env.reset(seed=0)
    rng = np.random.default_rng(1)
    for k in range(12):
        v = mpc.value(s, tune.theta)
        assert v.success, v.message
        a = v.u0 if k % 2 else np.clip(v.u0 + rng.normal(size=2), U_LB, U_UB)
        q = mq.action_value(s, a, tune.theta)
        assert q.success and q.kkt_residual <= mq.tol, q.message
        s, *_ = env.step(a)
    for sch in (mpc, mq):
        p = sch.qp_paths
        assert p["osqp"] == p["failed"] == 0
        assert p["screen"] <= 0.1 * p["active_set"]


def test_compiled_kernels_agree_with_numpy_twins(mpc, tune):
    from lqmpc.kernels import nmpc as M

    if not M.HAVE_NUMBA:
        pytest.skip("numba not importable; numpy path in use")
    rng = np.random.default_rng(3)
    sol = mpc.value([26.0, 52.0], tune.theta, warm=False)
    assert sol.success
    qp = mpc.qp
    for scale in (0.0, 1e-3, 1.0):
        X = sol.x + scale * rng.normal(size=sol.x.shape)
        X[0] = sol.s
        U = sol.u + scale * rng.normal(size=sol.u.shape)
        y = sol._y + scale * rng.normal(size=sol._y.shape)
        z = qp.pack(X, U, sol.sigma)
        d = mpc._qp_data(sol.s, tune.theta, X, U, y, None)
        args = mpc._kkt_inputs(X, z, y, d)
        r1, r2 = M.kkt_residual_nb(*args), M.kkt_residual_numpy(*args)
        np.testing.assert_allclose(r1[:3], r2[:3], rtol=1e-12, atol=1e-300)
        assert r1[3] == r2[3]
        Az = mpc._matrices(d)[1] @ z
        lo, hi = d["lo"], d["hi"]
        ida = M.identify_active_set_nb(Az, y, lo, hi)
        idb = M.identify_active_set_numpy(Az, y, lo, hi)
        for p, q in zip(ida, idb, strict=True):
            np.testing.assert_array_equal(p, q)
        low_a, up_a, ymax = ida
        low_b, up_b = low_a.copy(), up_a.copy()
        yr = y * (rng.random(y.size) < 0.5)
        ok_a = M.active_set_update_nb(Az, yr, lo, hi, low_a, up_a, ymax)
        ok_b = M.active_set_update_numpy(Az, yr, lo, hi, low_b, up_b, ymax)
        assert ok_a == ok_b
        np.testing.assert_array_equal(low_a, low_b)
        np.testing.assert_array_equal(up_a, up_b)
        keep = np.ones(qp.n + qp.m, dtype=bool)
        keep[qp.n:] = rng.random(qp.m) < 0.5
        vals = rng.normal(size=d["P"].size + d["Ax"].size)
        args = (qp.K_rows, qp.K_cols, qp.K_src, vals, keep)
        for p, q in zip(M.kkt_select_nb(*args), M.kkt_select_numpy(*args), strict=True):
            np.testing.assert_array_equal(p, q)


def test_qp_method_validation():
    with pytest.raises(OptionError, match="qp_method"):
        NonlinearMPC(MODEL, 5, u_lb=U_LB, u_ub=U_UB, qp_method="daqp")
    with pytest.raises(ParameterError, match="active_set_iter"):
        NonlinearMPC(MODEL, 5, u_lb=U_LB, u_ub=U_UB, active_set_iter=0)


def test_inertia_from_the_ldl_factorisation_matches_the_eigenvalues():
    from lqmpc.nmpc.sensitivity import inertia as _inertia

    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 30))
        q, _ = np.linalg.qr(rng.standard_normal((n, n)))
        ev = rng.choice([-1.0, 0.0, 1.0], size=n) * rng.uniform(0.1, 10.0, size=n)
        k = q @ np.diag(ev) @ q.T
        assert _inertia(0.5 * (k + k.T), rtol=1e-8) == (
            int((ev > 0).sum()), int((ev < 0).sum()), int((ev == 0).sum()))
    # KKT matrices [[H, Aᵀ], [A, 0]] (zero diagonal block: 2 × 2 pivots): inertia (n, m, 0)
    for _ in range(100):
        n, m = int(rng.integers(2, 20)), int(rng.integers(1, 10))
        m = min(m, n)
        h = rng.standard_normal((n, n))
        a = rng.standard_normal((m, n))
        kkt = np.block([[h @ h.T + 0.1 * np.eye(n), a.T], [a, np.zeros((m, m))]])
        assert _inertia(kkt) == (n, m, 0)
    # a rank-deficient constraint block: a zero eigenvalue
    a = np.array([[1.0, 0.0], [1.0, 0.0]])
    kkt = np.block([[np.eye(2), a.T], [a, np.zeros((2, 2))]])
    assert _inertia(kkt)[2] == 1


def test_policy_sensitivity_rejects_an_inaccurate_kkt_solve(monkeypatch):
    """A wrong linear solve is reported as a DifferentiationError, never returned."""
    import lqmpc.nmpc.sensitivity as nm
    from lqmpc.exceptions import DifferentiationError
    from lqmpc.experiments.evaporator import EvaporatorConfig, build

    parts = build(EvaporatorConfig(horizon=5))
    mpc, th = parts["behaviour"], parts["theta0"]
    sol = mpc.value(np.array([25.5, 50.0]), th)
    good = mpc.policy_sensitivity(sol, allow_subgradient=True)
    assert np.all(np.isfinite(good))
    real_splu = nm.spla.splu

    class Perturbed:
        def __init__(self, K):
            self.lu = real_splu(K)

        def solve(self, b):
            x = self.lu.solve(b)
            return x + 1e-3 * np.abs(x).max()

    monkeypatch.setattr(nm.spla, "splu", Perturbed)
    with pytest.raises(DifferentiationError, match="inaccurate"):
        mpc.policy_sensitivity(sol, allow_subgradient=True)


# ---------------------------------------------------------------------- the Scheme protocol


def _fields(sol):
    return (sol.value, sol.u0, sol.x, sol.u, sol.sigma, sol.chi, sol.mu_lb, sol.mu_ub,
            sol.nu_lb, sol.nu_ub, sol.zeta, sol.mu_sigma, sol._y, sol.iterations,
            sol.qp_iterations, sol.kkt_residual, sol.n_weakly_active, sol.licq, sol.status)


def _assert_bitwise(a, b):
    for p, q in zip(_fields(a), _fields(b), strict=True):
        p, q = np.asarray(p), np.asarray(q)
        assert p.shape == q.shape and p.tobytes() == q.tobytes()


def test_one_scheme_for_both_kinds_equals_one_scheme_per_kind(tune):
    """Vθ and Qθ keep separate warm starts (and OSQP workspaces): alternating V and Q solves
    on one scheme give, bit for bit, the solutions of one scheme per kind (w = 1000, where
    the loose OSQP path is visited too)."""
    both, v_only, q_only = _w1000(tune), _w1000(tune), _w1000(tune)
    env = EvaporatorEnv(constraint_weight=1000.0)
    s, _ = env.reset(seed=4)
    rng = np.random.default_rng(2)
    for _ in range(10):
        v1, v2 = both.value(s, tune.theta), v_only.value(s, tune.theta)
        _assert_bitwise(v1, v2)
        a = np.clip(v1.u0 + rng.normal(size=2) * 5.0, U_LB, U_UB)
        q1, q2 = both.action_value(s, a, tune.theta), q_only.action_value(s, a, tune.theta)
        _assert_bitwise(q1, q2)
        assert v1.success and q1.success
        s, *_ = env.step(a)
    total = {k: v_only.qp_paths[k] + q_only.qp_paths[k] for k in both.qp_paths}
    assert both.qp_paths == total


def test_failed_warm_solve_is_retried_cold(tune):
    """A warm-started (or guessed) solve that fails is retried once from the cold guess
    inside the scheme: the caller gets the cold solution, bit for bit."""

    class FailsFirst(NonlinearMPC):
        calls = 0

        def _sqp(self, kind, s, a, theta, init, t0, ws):
            FailsFirst.calls += 1
            sol = super()._sqp(kind, s, a, theta, init, t0, ws)
            if FailsFirst.calls == 1:
                return self._failed(kind, s, a, theta, "max_iter", t0, "forced")
            return sol

    kw = dict(gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, u_guess=tune.u_s)
    s = tune.x_s + [1.0, 2.0]
    ref = NonlinearMPC(MODEL, N, **kw)
    prev = ref.value(s, tune.theta)
    for solve in ("value", "guess"):
        FailsFirst.calls = 0
        mpc = FailsFirst(MODEL, N, **kw)
        cold = NonlinearMPC(MODEL, N, **kw).value(s, tune.theta, warm=False)
        if solve == "value":
            mpc._warm["V"].last = ref._warm["V"].last  # a warm start to fail from
            sol = mpc.value(s, tune.theta)
        else:
            sol = mpc.value(s, tune.theta, guess=prev)
        assert FailsFirst.calls == 2 and sol.success
        _assert_bitwise(sol, cold)
    FailsFirst.calls = 0
    mpc = FailsFirst(MODEL, N, **kw)
    sol = mpc.value(s, tune.theta, warm=False)  # a cold solve is not retried
    assert FailsFirst.calls == 1 and sol.status == "max_iter" and not sol.success


def test_scheme_protocol_clone_and_deprecated_gradient(mpc, tune):
    from lqmpc.core.scheme import Scheme, Solution, SolutionBase
    from lqmpc.nmpc import NMPCSolution

    assert isinstance(mpc, Scheme) and mpc.theta_type is NMPCTheta
    assert (mpc.nx, mpc.nu, mpc.gamma) == (2, 2, GAMMA)
    s = tune.x_s + [1.0, -2.0]
    sol = mpc.value(s, tune.theta)
    assert isinstance(sol, Solution) and isinstance(sol, SolutionBase)
    assert isinstance(sol, NMPCSolution) and sol.licq and sol.n_weakly_active == 0
    g = mpc.grad_theta(sol)
    np.testing.assert_array_equal(mpc.grad_vector(sol), g.flatten())
    with pytest.warns(DeprecationWarning, match="grad_theta"):
        old = mpc.gradient(sol)
    np.testing.assert_array_equal(old.flatten(), g.flatten())
    np.testing.assert_array_equal(mpc.policy(s, tune.theta), mpc.value(s, tune.theta).u0)
    # clone: same options, fresh warm starts and counters, independent afterwards
    twin = mpc.clone()
    assert twin is not mpc and twin._warm["V"].last is None and twin._warm["Q"].last is None
    assert twin.qp_paths == dict.fromkeys(mpc.qp_paths, 0)
    fresh = NonlinearMPC(MODEL, N, gamma=GAMMA, u_lb=U_LB, u_ub=U_UB, w=1.0, u_guess=tune.u_s)
    _assert_bitwise(twin.value(s, tune.theta), fresh.value(s, tune.theta))
    assert mpc._warm["V"].last is not None


def test_policy_sensitivity_signatures(mpc, tune):
    """The protocol's ``policy_sensitivity(s, theta, *, solution=None)`` and the call with a
    solution as first argument give the same matrix; inconsistent arguments are refused."""
    s = np.array([24.0, 55.0])
    th = tune.theta
    sol = mpc.value(s, th)
    ref = mpc.policy_sensitivity(sol)
    np.testing.assert_array_equal(mpc.policy_sensitivity(s, th, solution=sol), ref)
    np.testing.assert_allclose(mpc.policy_sensitivity(s, th), ref, rtol=1e-9, atol=1e-12)
    assert ref.shape == (th.n_learnable, 2)
    with pytest.raises(ParameterError, match="once"):
        mpc.policy_sensitivity(sol, solution=sol)
    with pytest.raises(ParameterError, match="this s and theta"):
        mpc.policy_sensitivity(s + 1.0, th, solution=sol)
    with pytest.raises(ParameterError, match="needs theta"):
        mpc.policy_sensitivity(s)


def test_partly_learnable_theta_restricts_gradients_and_sensitivities(mpc, tune):
    """A θ with masked learnable entries gives the matching entries of the full ∇θ and rows
    of the full ∇θπθ (one row per entry of ``flatten``, in its order)."""
    s = np.array([24.0, 55.0])
    full = tune.theta
    part = full.replace(learnable=["H_l[0,1]", "c_f", "x_l[0]"])
    assert part.labels() == ["H_l[0,1]", "H_l[1,0]", "c_f[0]", "c_f[1]", "x_l[0]"]
    sf, sp = mpc.value(s, full, warm=False), mpc.value(s, part, warm=False)
    _assert_bitwise(sf, sp)
    idx = part.flat_index()
    np.testing.assert_array_equal(mpc.grad_vector(sp), mpc.grad_vector(sf)[idx])
    np.testing.assert_array_equal(mpc.policy_sensitivity(sp), mpc.policy_sensitivity(sf)[idx])


def test_licq_flag_agrees_with_the_rank_of_the_active_jacobian(tune):
    """``licq`` of every converged solve equals a dense rank test of the active rows of the
    QP's constraint matrix at the solution (dynamics, inputs at bounds or fixed by u_0 = a,
    slack rows at a bound), with the stage-0 slack (``s`` on a bound: dependent) apart.
    At w = 1000 the states ride on X2 = 25 (pairs of active slack rows: the reduced test
    runs); Qθ(s, πθ(s)) then has its x_1 fixed on the bound, where LICQ fails."""
    mpc = _w1000(tune)
    qp = mpc.qp
    env = EvaporatorEnv(constraint_weight=1000.0)
    s, _ = env.reset(seed=6)
    seen = set()
    sols = []
    for k in range(8):
        v = mpc.value(s, tune.theta)
        sols.append(v)
        sols.append(mpc.action_value(s, v.u0, tune.theta, guess=v))
        s, *_ = env.step(v.u0 + (k % 3 - 1) * 3.0)
    sols.append(mpc.value(np.array([25.0, 52.0]), tune.theta))  # s on x_l at stage 0
    for sol in sols:
        assert sol.success
        d = mpc._qp_data(sol.s, tune.theta, sol.x, sol.u, sol._y,
                         sol.a if sol.kind == "Q" else None)
        Am = mpc._matrices(d)[1].toarray()
        z = qp.pack(sol.x, sol.u, sol.sigma)
        Az = Am @ z
        sc = 1.0 + np.abs(Az)
        act = (np.abs(Az - d["lo"]) <= 1e-7 * sc) | (np.abs(Az - d["hi"]) <= 1e-7 * sc)
        act |= d["lo"] == d["hi"]
        J = Am[act]
        stage0 = not np.any((sol.s == tune.theta.x_l) | (sol.s == tune.theta.x_u))
        ref = stage0 and np.linalg.matrix_rank(J) == J.shape[0]
        assert sol.licq == ref
        seen.add((sol.kind, sol.licq))
    assert {("V", True), ("V", False), ("Q", False)} <= seen
