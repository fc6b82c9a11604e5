"""Tests of the evaporator model, its derivatives, the steady state and the plant."""

import warnings

import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env
from scipy.integrate import solve_ivp

from lqmpc import OptionError, ParameterError
from lqmpc.evaporator import (
    DISTURBANCE_STD,
    NOMINAL_DISTURBANCE,
    PUBLISHED_STEADY_STATE,
    U_LB,
    U_UB,
    X_LB,
    X_UB,
    Evaporator,
    EvaporatorEnv,
    EvaporatorParameters,
    optimal_steady_state,
)
from lqmpc.kernels import evaporator as KE

MODEL = Evaporator()
RNG = np.random.default_rng(1234)
# points spread over the operating box (states in bounds, inputs anywhere in their box)
X_PTS = RNG.uniform(X_LB, X_UB, size=(12, 2))
U_PTS = RNG.uniform(U_LB, U_UB, size=(12, 2))


@pytest.fixture(scope="module")
def steady():
    return optimal_steady_state(MODEL)


# ---------------------------------------------------------------------- steady state


def test_optimal_steady_state_matches_published(steady):
    """g = 90 reproduces Amrit et al. (2013) / Zanon et al. (2016): X2=25, P2≈49.74, ..."""
    pub = PUBLISHED_STEADY_STATE
    # the published values carry 3 decimals: agree to their last digit
    np.testing.assert_allclose(steady.x, [pub["X2"], pub["P2"]], atol=1e-3)
    np.testing.assert_allclose(steady.u, [pub["P100"], pub["F200"]], atol=1e-3)
    assert abs(steady.x[0] - 25.0) < 1e-10  # the quality bound is active
    assert steady.active_lb.tolist() == [True, False, False, False]
    assert not steady.active_ub.any()
    assert steady.kkt_residual < 1e-10
    # it is a fixed point of the RK4 map and an equilibrium of the ODE
    np.testing.assert_allclose(MODEL.step(steady.x, steady.u), steady.x, atol=1e-10)
    np.testing.assert_allclose(MODEL.rhs(steady.x, steady.u), 0.0, atol=1e-10)
    assert steady.cost == pytest.approx(6210.3845, abs=1e-3)


def test_steady_state_multipliers(steady):
    """KKT: ∇L + [F_xᵀ − I; F_uᵀ]ν − μ_lb + μ_ub = 0 with μ_lb(X2) > 0 (strictly active)."""
    _, A, B = MODEL.linearize(steady.x, steady.u)
    G = np.hstack([A - np.eye(2), B])
    stat = MODEL.economic_gradient(steady.x, steady.u) + G.T @ steady.nu
    np.testing.assert_allclose(stat, steady.mu_lb - steady.mu_ub, atol=1e-9)
    assert steady.mu_lb[0] == pytest.approx(60.29, abs=0.01)
    # the multiplier is the sensitivity of the optimal cost to the bound X2 >= 25
    hi = optimal_steady_state(MODEL, x_lb=[25.01, 40.0])
    lo = optimal_steady_state(MODEL, x_lb=[24.99, 40.0])
    assert (hi.cost - lo.cost) / 0.02 == pytest.approx(steady.mu_lb[0], rel=1e-4)


def test_table_g55_gives_another_operating_point():
    """The table's g = 55 moves the optimum to the steam-pressure bound (the slip resolved)."""
    ss = optimal_steady_state(Evaporator(EvaporatorParameters(g=55.0)))
    assert ss.u[0] == pytest.approx(400.0, abs=1e-6)
    assert ss.x[1] == pytest.approx(44.82, abs=0.01)


def test_discounted_steady_state_satisfies_its_condition():
    g = 0.95
    ss = optimal_steady_state(MODEL, gamma=g)
    _, A, B = MODEL.linearize(ss.x, ss.u)
    G = np.hstack([A - np.eye(2) / g, B])
    stat = MODEL.economic_gradient(ss.x, ss.u) + G.T @ ss.nu
    np.testing.assert_allclose(stat, ss.mu_lb - ss.mu_ub, atol=1e-8)
    np.testing.assert_allclose(MODEL.step(ss.x, ss.u), ss.x, atol=1e-10)
    assert ss.x[0] == pytest.approx(25.0) and ss.gamma == g


# ---------------------------------------------------------------------- model


def test_algebraic_relations_at_nominal(steady):
    alg = MODEL.algebraic(steady.x, steady.u)
    # steady state: F2 X2 = F1 X1 and F4 = F5
    assert float(alg.F2) * 25.0 == pytest.approx(10.0 * 5.0, rel=1e-12)
    assert float(alg.F4) == pytest.approx(float(alg.F5), rel=1e-9)
    assert float(alg.T100) == pytest.approx(0.1538 * steady.u[0] + 90.0)
    L = 10.09 * (alg.F2 + 50.0) + 600.0 * alg.F100 + 0.6 * steady.u[1]
    assert float(MODEL.economic_cost(steady.x, steady.u)) == pytest.approx(float(L))


def test_rk4_discretisation_error_against_tight_reference():
    """Documented accuracy of the 2-substep RK4 over Ts = 1 min."""
    worst = 0.0
    for x, u in zip(X_PTS[:6], U_PTS[:6], strict=True):
        ref = solve_ivp(lambda t, y, u=u: MODEL.rhs(y, u), (0.0, 1.0), x, method="DOP853",
                        rtol=1e-12, atol=1e-12).y[:, -1]
        worst = max(worst, float(np.abs(MODEL.step(x, u) - ref).max()))
    assert worst < 5e-3  # anywhere in the box; ≈1e-4 near the operating point
    fine = Evaporator(substeps=8)
    x, u = np.array([25.0, 50.0]), np.array([190.0, 215.0])
    ref = solve_ivp(lambda t, y: MODEL.rhs(y, u), (0.0, 1.0), x, method="DOP853",
                    rtol=1e-12, atol=1e-12).y[:, -1]
    assert np.abs(MODEL.step(x, u) - ref).max() < 1e-4
    assert np.abs(fine.step(x, u) - ref).max() < 1e-6


def test_batched_evaluation_matches_loop():
    xb, A, B = MODEL.linearize(X_PTS, U_PTS)
    for i in range(X_PTS.shape[0]):
        xi, Ai, Bi = MODEL.linearize(X_PTS[i], U_PTS[i])
        np.testing.assert_allclose(xb[i], xi, rtol=0, atol=1e-12)
        np.testing.assert_allclose(A[i], Ai, rtol=0, atol=1e-14)
        np.testing.assert_allclose(B[i], Bi, rtol=0, atol=1e-14)
    np.testing.assert_allclose(MODEL.step(X_PTS, U_PTS), xb, rtol=0, atol=1e-12)


def _fd_jacobian(fun, w, h):
    cols = []
    for j in range(w.size):
        e = np.zeros_like(w)
        e[j] = h * max(1.0, abs(w[j]))
        cols.append((fun(w + e) - fun(w - e)) / (2 * e[j]))
    return np.stack(cols, axis=-1)


def test_rhs_jacobian_against_finite_differences():
    for x, u in zip(X_PTS[:5], U_PTS[:5], strict=True):
        _, Jx, Ju = MODEL.rhs_jacobian(x, u)
        w = np.concatenate([x, u])
        Jfd = _fd_jacobian(lambda w: MODEL.rhs(w[:2], w[2:]), w, 1e-6)
        np.testing.assert_allclose(np.hstack([Jx, Ju]), Jfd, rtol=1e-6, atol=1e-9)


def test_step_jacobian_exact_to_machine_precision():
    """Forward sensitivities vs complex-step derivative of step() (no cancellation: ~1e-16)
    and vs central finite differences (truncation/rounding limited: 1e-7)."""
    for x, u in zip(X_PTS, U_PTS, strict=True):
        _, A, B = MODEL.linearize(x, u)
        J = np.hstack([A, B])
        w = np.concatenate([x, u])
        Jcs = np.empty((2, 4))
        for j in range(4):
            wc = w.astype(complex)
            wc[j] += 1e-30j
            Jcs[:, j] = MODEL.step(wc[:2], wc[2:]).imag / 1e-30
        np.testing.assert_allclose(J, Jcs, rtol=1e-13, atol=1e-15)
        Jfd = _fd_jacobian(lambda w: MODEL.step(w[:2], w[2:]), w, 1e-6)
        np.testing.assert_allclose(J, Jfd, rtol=1e-6, atol=1e-8)


def test_hessian_vector_against_finite_differences():
    lam = RNG.normal(size=(X_PTS.shape[0], 2)) * [600.0, 300.0]
    H = MODEL.hessian_vector(X_PTS, U_PTS, lam)
    np.testing.assert_allclose(H, np.swapaxes(H, -1, -2), atol=1e-12)
    for i in range(4):
        w = np.concatenate([X_PTS[i], U_PTS[i]])

        def grad(w, i=i):
            _, A, B = MODEL.linearize(w[:2], w[2:])
            return lam[i] @ np.hstack([A, B])

        Hfd = _fd_jacobian(grad, w, 1e-6)
        np.testing.assert_allclose(H[i], Hfd, rtol=1e-5, atol=1e-6 * np.abs(H[i]).max())


def test_economic_gradient_and_affinity():
    for x, u in zip(X_PTS[:4], U_PTS[:4], strict=True):
        w = np.concatenate([x, u])
        g = MODEL.economic_gradient(x, u)
        gfd = _fd_jacobian(lambda w: np.atleast_1d(MODEL.economic_cost(w[:2], w[2:])), w, 1e-6)
        np.testing.assert_allclose(g, gfd[0], rtol=1e-8, atol=1e-8)
    # L is affine in (x, u): constant gradient, zero Hessian
    np.testing.assert_allclose(MODEL.economic_gradient(X_PTS[0], U_PTS[0]),
                               MODEL.economic_gradient(X_PTS[1], U_PTS[1]), atol=1e-10)
    assert not MODEL.economic_hessian(X_PTS, U_PTS).any()


def test_model_validation():
    with pytest.raises(ParameterError, match="sample_time"):
        Evaporator(sample_time=0.0)
    with pytest.raises(ParameterError, match="substeps"):
        Evaporator(substeps=0)
    with pytest.raises(ParameterError, match="M"):
        EvaporatorParameters(M=-1.0)
    with pytest.raises(ParameterError, match="last dimension 2"):
        MODEL.step([1.0, 2.0, 3.0], [1.0, 2.0])
    assert "g=90" in repr(MODEL)


# ---------------------------------------------------------------------- plant


def test_env_passes_gymnasium_checker():
    env = EvaporatorEnv(max_episode_steps=5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    msgs = [str(w.message) for w in caught]
    assert all(("infinity" in m) or ("normalized" in m) or ("render" in m) for m in msgs), msgs


def test_env_seeded_and_reproducible(steady):
    def roll(seed):
        env = EvaporatorEnv()
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(5):
            obs, r, term, trunc, info = env.step(steady.u)
            out.append(obs)
            assert r == -info["cost"] and not term and not trunc
        return np.array(out)

    np.testing.assert_array_equal(roll(3), roll(3))
    assert not np.array_equal(roll(3), roll(4))
    np.testing.assert_allclose(roll(3)[0], steady.x)  # default start: optimal steady state


def test_env_deterministic_plant_is_the_model(steady):
    env = EvaporatorEnv(noise_scale=0.0)
    x, _ = env.reset(seed=0, options={"x0": [30.0, 55.0]})
    u = np.array([250.0, 150.0])
    x1, _, _, _, info = env.step(u)
    np.testing.assert_array_equal(x1, MODEL.step([30.0, 55.0], u))
    np.testing.assert_array_equal(info["disturbance"], NOMINAL_DISTURBANCE)
    assert info["cost"] == pytest.approx(float(MODEL.economic_cost([30.0, 55.0], u)))


def test_env_cost_penalty_and_clipping():
    env = EvaporatorEnv(noise_scale=0.0)
    env.reset(seed=0, options={"x0": [23.0, 85.0]})  # X2 2 below, P2 5 above
    _, _, _, _, info = env.step([500.0, 50.0])
    np.testing.assert_array_equal(info["action"], [400.0, 100.0])
    assert info["clipped"]
    np.testing.assert_allclose(info["violation"], [2.0, 0.0, 0.0, 5.0])
    assert info["penalty"] == pytest.approx(7.0)
    eco = float(MODEL.economic_cost([23.0, 85.0], [400.0, 100.0]))
    assert info["economic_cost"] == pytest.approx(eco)
    assert info["cost"] == pytest.approx(eco + 7.0)
    assert env.stage_cost([23.0, 85.0], [400.0, 100.0]) == pytest.approx(eco + 7.0)
    env2 = EvaporatorEnv(noise_scale=0.0, constraint_weight=[10.0, 0.0])
    assert env2.stage_cost([23.0, 85.0], [400.0, 100.0]) == pytest.approx(eco + 20.0)


def test_env_disturbance_statistics():
    env = EvaporatorEnv()
    env.reset(seed=7)
    d = np.array([env.sample_disturbance() for _ in range(20000)])
    np.testing.assert_allclose(d.mean(axis=0), NOMINAL_DISTURBANCE, atol=0.15)
    np.testing.assert_allclose(d.std(axis=0), DISTURBANCE_STD, rtol=0.03)
    assert d[:, :2].min() >= 0.0  # X1, F1 clipped at zero
    # consecutive draws are independent
    c = np.corrcoef(d[:-1, 2], d[1:, 2])[0, 1]
    assert abs(c) < 0.03


def test_env_errors():
    env = EvaporatorEnv()
    with pytest.raises(ResetNeeded):
        env.step([200.0, 200.0])
    with pytest.raises(ResetNeeded):
        _ = env.state
    with pytest.raises(OptionError):
        env.reset(options={"bad": 1})
    with pytest.raises(ParameterError):
        EvaporatorEnv(noise_scale=-1.0)
    with pytest.raises(ParameterError):
        EvaporatorEnv(max_episode_steps=0)
    env = EvaporatorEnv(x0=lambda rng: rng.uniform([25, 40], [30, 60]), max_episode_steps=2)
    x, _ = env.reset(seed=1)
    assert 25 <= x[0] <= 30
    env.step([200.0, 200.0])
    *_, trunc, _ = env.step([200.0, 200.0])
    assert trunc


@pytest.mark.skipif(not KE.HAVE_NUMBA, reason="numba not importable; numpy path in use")
def test_compiled_model_kernels_agree_with_numpy_twins():
    """The compiled RK4 map, Jacobians and complex-step Hessian equal the numpy twins to
    rounding, for one disturbance and for a disturbance per row, and for any batch shape."""
    lam = RNG.normal(size=(X_PTS.shape[0], 2)) * [600.0, 300.0]
    d_rows = NOMINAL_DISTURBANCE + RNG.normal(size=(X_PTS.shape[0], 4)) * DISTURBANCE_STD
    p, h, ns = MODEL.pvec, MODEL.rk4_step, MODEL.substeps
    for d in (None, d_rows):
        dd = MODEL.disturbance if d is None else d
        np.testing.assert_allclose(MODEL.step(X_PTS, U_PTS, d),
                                   KE.step_numpy(p, h, ns, X_PTS, U_PTS, dd), rtol=1e-14,
                                   atol=1e-12)
        for a, b in zip(MODEL.linearize(X_PTS, U_PTS, d),
                        KE.linearize_numpy(p, h, ns, X_PTS, U_PTS, dd), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-14)
        for a, b in zip(MODEL.linearize_hessian(X_PTS, U_PTS, lam, d),
                        KE.linearize_hessian_numpy(p, h, ns, X_PTS, U_PTS, lam, dd),
                        strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
    # broadcasting: one state against a (3, 4) batch of inputs
    u = U_PTS.reshape(3, 4, 2)
    F, A, B = MODEL.linearize(X_PTS[0], u)
    assert F.shape == (3, 4, 2) and A.shape == (3, 4, 2, 2)
    F0, A0, _ = KE.linearize_numpy(p, h, ns, X_PTS[0], u, MODEL.disturbance)
    np.testing.assert_allclose(F, F0, rtol=1e-14)
    np.testing.assert_allclose(A, A0, rtol=1e-13, atol=1e-14)
