"""Tests of lqmpc.lqr against independent references.

References: closed-form roots of the scalar DARE, scipy.linalg.solve_discrete_are and
control.dare on the sqrt(gamma)-scaled problem, explicit Bellman backups written here
with numpy, and numpy eigenvalues of the LMI results.
"""

import dataclasses

import control
import numpy as np
import pytest
import scipy.linalg as sla

from lqmpc import DimensionError, InfeasibleError, ParameterError, RiccatiError
from lqmpc.lqr import (
    QuadraticCost,
    cost_rotation,
    dare_residual,
    dare_solutions,
    dlqr,
    is_strictly_dissipative,
    modified_stage_cost,
    q_function,
    riccati_recursion,
    rotation_lmi,
)

GAMMAS = [0.5, 0.9, 0.99, 1.0]


# ----------------------------------------------------------------------------- helpers


def random_problem(rng, n, m, *, cross=True):
    """Random (A, B) with spectral radius 1.2 and a well-conditioned PD weight W >= I."""
    A = rng.normal(size=(n, n))
    A *= 1.2 / max(1e-9, np.abs(np.linalg.eigvals(A)).max())
    B = rng.normal(size=(n, m))
    M = rng.normal(size=(n + m, n + m))
    W = M @ M.T / (n + m) + np.eye(n + m)
    Q, N, R = W[:n, :n], W[:n, n:], W[n:, n:]
    if not cross:
        N = np.zeros((n, m))
    return A, B, Q, R, N


def riccati_map(A, B, Q, R, N, S, gamma):
    """Right-hand side minus S of eq:starSstarK, written independently of the library."""
    G = R + gamma * B.T @ S @ B
    F = N + gamma * A.T @ S @ B
    return Q + gamma * A.T @ S @ A - F @ np.linalg.inv(G) @ F.T - S


def wrong_model(rng, A, B, scale=0.3, *, K=None, gamma=1.0):
    """Perturbed model; with K given, redraw until sqrt(gamma)(A_hat - B_hat K) is stable.

    The finite-horizon Riccati recursion started at the fixed point S is exact in theory
    (Theorem 1) but propagates rounding errors like sqrt(gamma) (A_hat - B_hat K)^k, so
    long-horizon checks use a model under which K_star is stabilizing.
    """
    n, m = B.shape
    while True:
        Ah, Bh = A + scale * rng.normal(size=(n, n)), B + scale * rng.normal(size=(n, m))
        if K is None or np.abs(np.linalg.eigvals(np.sqrt(gamma) * (Ah - Bh @ K))).max() < 0.95:
            return Ah, Bh


def quad(W, s, a):
    z = np.concatenate([s, a])
    return float(z @ W @ z)


# ----------------------------------------------------------------------------- paper example


def test_paper_scalar_example_true_system():
    sol = dlqr(1.0, 1.0, 1.0, 2.0, 0.0)
    assert sol.S[0, 0] == pytest.approx(2.0, abs=1e-12)
    assert sol.K[0, 0] == pytest.approx(0.5, abs=1e-12)
    assert sol.closed_loop_eigvals[0] == pytest.approx(0.5)
    assert sol.stabilizing


def test_paper_scalar_example_modified_cost_and_model_dare():
    cost = modified_stage_cost(1.0, 1.0, 1.0, 2.0, 0.0, 2.0, 1.0)
    assert cost.T[0, 0] == pytest.approx(-5.0, abs=1e-12)
    assert cost.R[0, 0] == pytest.approx(2.0, abs=1e-12)
    assert cost.N[0, 0] == pytest.approx(-2.0, abs=1e-12)
    assert cost.constant == 0.0
    np.testing.assert_allclose(cost.W, [[-5.0, -2.0], [-2.0, 2.0]], atol=1e-12)

    sols = dare_solutions(2.0, 1.0, cost.T, cost.R, cost.N)
    assert len(sols) == 2
    stab, non = sols
    assert stab.stabilizing and not non.stabilizing
    assert stab.S[0, 0] == pytest.approx(7.0, abs=1e-10)
    assert stab.K[0, 0] == pytest.approx(4.0 / 3.0, abs=1e-10)
    assert stab.closed_loop_eigvals[0].real == pytest.approx(2.0 / 3.0, abs=1e-10)
    assert non.S[0, 0] == pytest.approx(2.0, abs=1e-10)
    assert non.K[0, 0] == pytest.approx(0.5, abs=1e-10)  # = K_star
    assert non.closed_loop_eigvals[0].real == pytest.approx(1.5, abs=1e-10)

    model = dlqr(2.0, 1.0, cost.T, cost.R, cost.N)
    assert model.S[0, 0] == pytest.approx(7.0, abs=1e-10)
    assert model.K[0, 0] == pytest.approx(4.0 / 3.0, abs=1e-10)


def test_paper_example_finite_horizon_keeps_k_star_with_terminal_v_star():
    # Theorem 1: terminal V_star = 2 s^2 keeps K_star = 0.5 for all horizons although the
    # model closed loop 2 - 0.5 = 1.5 is unstable; a zero terminal cost drifts to K_hat = 4/3.
    rec = riccati_recursion(2.0, 1.0, -5.0, 2.0, -2.0, 2.0, 50)
    np.testing.assert_allclose(rec.K[:, 0, 0], 0.5, atol=1e-12)
    np.testing.assert_allclose(rec.P[:, 0, 0], 2.0, atol=1e-12)
    drift = riccati_recursion(2.0, 1.0, -5.0, 2.0, -2.0, 3.0, 200)
    assert drift.K[0, 0, 0] == pytest.approx(4.0 / 3.0, abs=1e-8)


@pytest.mark.parametrize("gamma", GAMMAS)
@pytest.mark.parametrize("seed", range(4))
def test_scalar_dare_solutions_match_quadratic_roots(gamma, seed):
    # Scalar DARE with b = 1 on the scaled pair (a', b') = sqrt(gamma) (a, 1):
    # S^2 b'^2 + S (r - q b'^2 - a'^2 r + 2 a' b' n) + (n^2 - q r) = 0.
    rng = np.random.default_rng(seed)
    a, q, r, n0 = rng.normal() * 2, rng.normal() * 3, abs(rng.normal()) + 0.5, rng.normal()
    ap, bp = np.sqrt(gamma) * a, np.sqrt(gamma)
    coeffs = [bp**2, r - q * bp**2 - ap**2 * r + 2 * ap * bp * n0, n0**2 - q * r]
    roots = np.roots(coeffs)
    real_roots = sorted(
        x.real for x in roots if abs(x.imag) < 1e-9 and abs(r + bp**2 * x.real) > 1e-9
    )
    found = sorted(float(s.S[0, 0]) for s in dare_solutions(a, 1.0, q, r, n0, gamma=gamma))
    np.testing.assert_allclose(found, real_roots, rtol=1e-9, atol=1e-9)


# ----------------------------------------------------------------------------- random systems


def _random_cases(count):
    rng = np.random.default_rng(12345)
    for i in range(count):
        n = int(rng.integers(1, 7))
        m = int(rng.integers(1, 4))
        gamma = GAMMAS[i % 4]
        yield rng, n, m, gamma, bool(i % 2)


def test_dlqr_matches_scipy_and_control_on_random_systems():
    # Reference tolerance 1e-8 relative: the weights are >= I and A has spectral radius
    # 1.2, so the DARE is well conditioned and both references are accurate to ~1e-11.
    for rng, n, m, gamma, cross in _random_cases(200):
        A, B, Q, R, N = random_problem(rng, n, m, cross=cross)
        sol = dlqr(A, B, Q, R, N, gamma=gamma)
        As, Bs = np.sqrt(gamma) * A, np.sqrt(gamma) * B
        X = sla.solve_discrete_are(As, Bs, Q, R, s=N)
        Xc, _, Kc = control.dare(As, Bs, Q, R, S=N)
        ref = np.linalg.norm(X)
        assert np.linalg.norm(sol.S - X) <= 1e-8 * ref, (n, m, gamma)
        assert np.linalg.norm(sol.S - Xc) <= 1e-8 * ref, (n, m, gamma)
        # control.dare's gain is for the scaled pair: K = (R + Bs^T X Bs)^{-1}(N^T + Bs^T X As)
        assert np.linalg.norm(sol.K - Kc) <= 1e-8 * max(1.0, np.linalg.norm(Kc))
        scale = max(1.0, np.linalg.norm(sol.S))
        assert np.linalg.norm(riccati_map(A, B, Q, R, N, sol.S, gamma)) <= 1e-9 * scale
        assert sol.residual <= 1e-9
        # eq:lqr_optimal_feedback, and what 'stabilizing' means
        lhs = (R + gamma * B.T @ sol.S @ B) @ sol.K
        np.testing.assert_allclose(lhs, N.T + gamma * B.T @ sol.S @ A, atol=1e-9 * scale)
        np.testing.assert_allclose(
            np.sort_complex(sol.closed_loop_eigvals),
            np.sort_complex(np.linalg.eigvals(A - B @ sol.K)),
        )
        assert np.abs(np.sqrt(gamma) * sol.closed_loop_eigvals).max() < 1.0
        assert sol.stabilizing


def test_dare_solutions_on_random_systems_contains_the_stabilizing_one():
    for rng, n, m, gamma, cross in _random_cases(24):
        n = min(n, 4)
        A, B, Q, R, N = random_problem(rng, n, m, cross=cross)
        sols = dare_solutions(A, B, Q, R, N, gamma=gamma)
        stab = [s for s in sols if s.stabilizing]
        assert len(stab) == 1
        assert sols[0] is stab[0]
        np.testing.assert_allclose(stab[0].S, dlqr(A, B, Q, R, N, gamma=gamma).S, atol=1e-8)
        for s in sols:
            scale = max(1.0, np.linalg.norm(s.S))
            assert np.linalg.norm(riccati_map(A, B, Q, R, N, s.S, gamma)) <= 1e-8 * scale
            np.testing.assert_allclose(s.S, s.S.T)
        # no duplicates
        for i, s in enumerate(sols):
            for t in sols[i + 1 :]:
                assert np.abs(s.S - t.S).max() > 1e-6


def test_dlqr_indefinite_cost_matches_enumerated_stabilizing_solution():
    rng = np.random.default_rng(7)
    checked = indefinite = 0
    for _ in range(40):
        n, m = 3, 2
        A, B, Q, R, N = random_problem(rng, n, m)
        Ah, Bh = wrong_model(rng, A, B)
        cost = modified_stage_cost(A, B, Q, R, N, Ah, Bh, gamma=0.95)
        indefinite += bool(np.linalg.eigvalsh(cost.W).min() < 0)
        try:
            sol = dlqr(Ah, Bh, cost.T, cost.R, cost.N, gamma=0.95)
        except RiccatiError:
            continue
        stab = [
            s for s in dare_solutions(Ah, Bh, cost.T, cost.R, cost.N, gamma=0.95) if s.stabilizing
        ]
        np.testing.assert_allclose(sol.S, stab[0].S, atol=1e-8 * max(1.0, np.abs(sol.S).max()))
        assert dare_residual(Ah, Bh, cost.T, cost.R, cost.N, sol.S, gamma=0.95) <= 1e-9
        checked += 1
    assert checked >= 10
    assert indefinite >= 5  # the point of the test: L_hat is often indefinite


# ----------------------------------------------------------------------------- Theorem 1


@pytest.mark.parametrize("gamma", GAMMAS)
def test_theorem1_lqr_case(gamma):
    rng = np.random.default_rng(int(gamma * 100))
    for _ in range(3):
        n, m = 3, 2
        A, B, Q, R, N = random_problem(rng, n, m)
        Sigma = None if gamma == 1.0 else 0.1 * np.eye(n)
        true = dlqr(A, B, Q, R, N, gamma=gamma)
        S, K = true.S, true.K
        Ah, Bh = wrong_model(rng, A, B, scale=0.5, K=K, gamma=gamma)
        cost = modified_stage_cost(A, B, Q, R, N, Ah, Bh, gamma=gamma, Sigma=Sigma)
        # eq:hatL:Detail, independently
        np.testing.assert_allclose(
            cost.T + gamma * Ah.T @ S @ Ah, Q + gamma * A.T @ S @ A, atol=1e-10
        )
        np.testing.assert_allclose(
            cost.N + gamma * Ah.T @ S @ Bh, N + gamma * A.T @ S @ B, atol=1e-10
        )
        np.testing.assert_allclose(
            cost.R + gamma * Bh.T @ S @ Bh, R + gamma * B.T @ S @ B, atol=1e-10
        )
        V0 = 0.0 if Sigma is None else gamma / (1 - gamma) * np.trace(S @ Sigma)
        assert cost.constant == pytest.approx((1 - gamma) * V0, rel=1e-12, abs=1e-14)
        # S_hat = S, K_hat = K_star satisfy eq:hatShatK
        lhs = cost.T + gamma * Ah.T @ S @ Ah
        np.testing.assert_allclose(lhs, S + (cost.N + gamma * Ah.T @ S @ Bh) @ K, atol=1e-9)
        np.testing.assert_allclose(
            (cost.R + gamma * Bh.T @ S @ Bh) @ K, cost.N.T + gamma * Bh.T @ S @ Ah, atol=1e-9
        )
        # the MPC policy with model, L_hat and terminal V_star is K_star for N = 1..50
        rec = riccati_recursion(Ah, Bh, cost.T, cost.R, cost.N, S, 50, gamma=gamma)
        for k in range(50):
            np.testing.assert_allclose(rec.K[k], K, atol=1e-8)
            np.testing.assert_allclose(rec.P[k], S, atol=1e-8)
        # Q_hat = Q_star on random (s, a): Q_hat = L_hat + gamma V_star(A_hat s + B_hat a)
        qstar = q_function(A, B, Q, R, N, S, gamma=gamma, Sigma=Sigma)
        for _ in range(20):
            s, a = rng.normal(size=n), rng.normal(size=m)
            sp = Ah @ s + Bh @ a
            q_hat = cost.evaluate(s, a) + gamma * (sp @ S @ sp + V0)
            assert q_hat == pytest.approx(qstar.evaluate(s, a), rel=1e-10, abs=1e-10)
        np.testing.assert_allclose(qstar.greedy_gain(), K, atol=1e-9)


def test_theorem1_unstable_model_short_horizons():
    # K_star need not stabilize the model (as in the paper's example); the recursion still
    # returns K_star, up to rounding amplified by the unstable model closed loop.
    rng = np.random.default_rng(99)
    A, B, Q, R, N = random_problem(rng, 2, 1)
    true = dlqr(A, B, Q, R, N)
    Ah, Bh = A + np.diag([1.5, 1.5]), B
    assert np.abs(np.linalg.eigvals(Ah - Bh @ true.K)).max() > 1.0
    cost = modified_stage_cost(A, B, Q, R, N, Ah, Bh)
    for horizon in range(1, 11):
        rec = riccati_recursion(Ah, Bh, cost.T, cost.R, cost.N, true.S, horizon)
        np.testing.assert_allclose(rec.K[0], true.K, atol=1e-7)


def test_q_function_matrix_and_batch_evaluation():
    rng = np.random.default_rng(3)
    A, B, Q, R, N = random_problem(rng, 2, 1)
    sol = dlqr(A, B, Q, R, N, gamma=0.9)
    q = q_function(A, B, Q, R, N, sol.S, gamma=0.9, Sigma=np.diag([0.2, 0.1]))
    assert q.V0 == pytest.approx(0.9 / 0.1 * np.trace(sol.S @ np.diag([0.2, 0.1])))
    assert q.n == 2 and q.m == 1
    s, a = rng.normal(size=(5, 2)), rng.normal(size=(5, 1))
    vals = q.evaluate(s, a)
    assert vals.shape == (5,)
    for i in range(5):
        # Bellman backup of V(s) = s^T S s + V0 (eq:Bellman1), noise adds Tr(S Sigma)
        sp = A @ s[i] + B @ a[i]
        ref = quad(np.block([[Q, N], [N.T, R]]), s[i], a[i]) + 0.9 * (
            sp @ sol.S @ sp + np.trace(sol.S @ np.diag([0.2, 0.1])) + q.V0
        )
        assert vals[i] == pytest.approx(ref, rel=1e-10)
    assert q(s[0], a[0]) == pytest.approx(vals[0])
    # V(s) = min_a Q(s, a) = s^T S s + V0
    x = rng.normal(size=2)
    assert q(x, -sol.K @ x) == pytest.approx(x @ sol.S @ x + q.V0, rel=1e-10)


def test_results_are_immutable():
    sol = dlqr(1.0, 1.0, 1.0, 2.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sol.S = np.eye(1)
    with pytest.raises(ValueError):
        sol.S[0, 0] = 3.0
    cost = QuadraticCost(T=np.eye(1), N=np.zeros((1, 1)), R=np.eye(1))
    assert cost.W.shape == (2, 2)


# ----------------------------------------------------------------------------- Theorem 2


def test_cost_rotation_is_lambda_minus_discounted_lambda_of_successor():
    # [s;a]^T dW_L [s;a] = Lambda(s,a) - gamma Lambda(s+, -K s+) with
    # Lambda(s,a) = (a + K s)^T dR (a + K s) + s^T dS s   (dN = +K^T dR for a = -K s)
    rng = np.random.default_rng(11)
    n, m, gamma = 3, 2, 0.9
    K = rng.normal(size=(m, n))
    Ah, Bh = rng.normal(size=(n, n)), rng.normal(size=(n, m))
    M = rng.normal(size=(n, n))
    dS = M + M.T
    L = rng.normal(size=(m, m))
    dR = L @ L.T
    dW = cost_rotation(K, dS, dR, Ah, Bh, gamma=gamma)
    np.testing.assert_allclose(dW, dW.T)

    def lam(s, a):
        u = a + K @ s
        return u @ dR @ u + s @ dS @ s

    for _ in range(20):
        s, a = rng.normal(size=n), rng.normal(size=m)
        sp = Ah @ s + Bh @ a
        ref = lam(s, a) - gamma * lam(sp, -K @ sp)
        assert quad(dW, s, a) == pytest.approx(ref, rel=1e-10, abs=1e-10)
        # eq:PiPreservation:Condition:L2
        assert lam(s, a) >= lam(s, -K @ s) - 1e-12


@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_theorem2_rotation_preserves_policy_and_shifts_values(gamma):
    rng = np.random.default_rng(21 + int(10 * gamma))
    n, m, horizon = 3, 2, 30
    for _ in range(3):
        A, B, Q, R, N = random_problem(rng, n, m)
        true = dlqr(A, B, Q, R, N, gamma=gamma)
        S, K = true.S, true.K
        Ah, Bh = wrong_model(rng, A, B, scale=0.5, K=K, gamma=gamma)
        W_hat = modified_stage_cost(A, B, Q, R, N, Ah, Bh, gamma=gamma).W
        M = rng.normal(size=(n, n))
        dS = M + M.T
        L = rng.normal(size=(m, m))
        dR = L @ L.T
        W_bar = W_hat + cost_rotation(K, dS, dR, Ah, Bh, gamma=gamma)
        # rotated terminal cost V_f = V_star + Lambda(s, pi(s)) = s^T (S + dS) s
        rec_bar = riccati_recursion(
            Ah, Bh, W_bar[:n, :n], W_bar[n:, n:], W_bar[:n, n:], S + dS, horizon, gamma=gamma
        )
        rec_hat = riccati_recursion(
            Ah, Bh, W_hat[:n, :n], W_hat[n:, n:], W_hat[:n, n:], S, horizon, gamma=gamma
        )
        for k in range(horizon):
            np.testing.assert_allclose(rec_bar.K[k], K, atol=1e-7)
            np.testing.assert_allclose(rec_hat.K[k], K, atol=1e-7)
            np.testing.assert_allclose(rec_bar.P[k], rec_hat.P[k] + dS, atol=1e-7)
        # Q_bar_N(s, a) = Q_hat_N(s, a) + Lambda(s, a), with Q_N = L + gamma V_{N-1}(s+)
        for _ in range(10):
            s, a = rng.normal(size=n), rng.normal(size=m)
            sp = Ah @ s + Bh @ a
            q_bar = quad(W_bar, s, a) + gamma * sp @ rec_bar.P[1] @ sp
            q_hat = quad(W_hat, s, a) + gamma * sp @ rec_hat.P[1] @ sp
            u = a + K @ s
            lam = u @ dR @ u + s @ dS @ s
            assert q_bar == pytest.approx(q_hat + lam, rel=1e-9, abs=1e-9)


# ----------------------------------------------------------------------------- LMIs


def _two_state_economic():
    A = np.array([[1.0, 0.25], [0.0, 1.0]])
    B = np.array([[0.03], [0.25]])
    Q, R, N = np.eye(2), np.array([[0.5]]), np.zeros((2, 1))
    Ah = np.array([[0.9, 0.35], [0.0, 1.1]])
    Bh = np.array([[0.05], [0.2]])
    return A, B, Q, R, N, Ah, Bh


def _check_rotation(res, W, K, Ah, Bh, gamma):
    expected = W + cost_rotation(K, res.dS, res.dR, Ah, Bh, gamma=gamma)
    np.testing.assert_allclose(res.rotated, expected, atol=1e-10)
    eig = np.linalg.eigvalsh(expected)
    assert res.min_eig == pytest.approx(eig.min(), abs=1e-12)
    assert np.linalg.eigvalsh(res.dR).min() >= -1e-12
    return eig


@pytest.mark.parametrize("gamma", [0.95, 1.0])
def test_rotation_lmi_makes_indefinite_economic_cost_positive_definite(gamma):
    A, B, Q, R, N, Ah, Bh = _two_state_economic()
    K = dlqr(A, B, Q, R, N, gamma=gamma).K
    W = modified_stage_cost(A, B, Q, R, N, Ah, Bh, gamma=gamma).W
    assert np.linalg.eigvalsh(W).min() < 0  # economic: L_hat indefinite
    res = rotation_lmi(W, K, Ah, Bh, gamma=gamma)
    assert res.feasible, res.message
    eig = _check_rotation(res, W, K, Ah, Bh, gamma)
    assert eig.min() > 1e-6
    assert "positive definite" in res.message


def test_rotation_lmi_paper_scalar_example_is_feasible():
    W = modified_stage_cost(1.0, 1.0, 1.0, 2.0, None, 2.0, 1.0).W
    res = rotation_lmi(W, 0.5, 2.0, 1.0, bound=100.0)
    assert res.feasible
    eig = _check_rotation(res, W, np.array([[0.5]]), np.array([[2.0]]), np.array([[1.0]]), 1.0)
    assert eig.min() > 0
    # A_hat - B_hat K_star = 1.5 is unstable: the rotated terminal S + dS must be negative
    assert 2.0 + res.dS[0, 0] < 0


def test_rotation_lmi_infeasible_when_closed_loop_on_unit_circle():
    # A_hat = 1.5: A_hat - B_hat K_star = 1 is on the unit circle; in the direction
    # a = -K_star s the rotated cost is (X - X) s^2 = 0 for every dS, so t <= 0.
    W = modified_stage_cost(1.0, 1.0, 1.0, 2.0, None, 1.5, 1.0).W
    res = rotation_lmi(W, 0.5, 1.5, 1.0)
    assert not res.feasible
    assert res.min_eig <= 1e-6
    assert "infeasible" in res.message
    _check_rotation(res, W, np.array([[0.5]]), np.array([[1.5]]), np.array([[1.0]]), 1.0)
    with pytest.raises(InfeasibleError, match="infeasible"):
        rotation_lmi(W, 0.5, 1.5, 1.0, raise_on_infeasible=True)
    # and the model's DARE has no stabilizing solution
    with pytest.raises(RiccatiError, match="unit circle"):
        dlqr(1.5, 1.0, W[0, 0], W[1, 1], W[0, 1])


def test_strict_dissipativity():
    A, B, Q, R, N, Ah, Bh = _two_state_economic()
    W = modified_stage_cost(A, B, Q, R, N, Ah, Bh).W
    res = is_strictly_dissipative(Ah, Bh, W)
    assert res.dissipative and res.storage is not None
    P = res.storage
    rng = np.random.default_rng(5)
    for _ in range(20):
        # eq:strict_diss: lambda(s+) - lambda(s) <= -rho + L(s, a), rho = min_eig ||z||^2
        s, a = rng.normal(size=2), rng.normal(size=1)
        sp = Ah @ s + Bh @ a
        lhs = sp @ P @ sp - s @ P @ s
        rho = res.min_eig * (s @ s + a @ a)
        assert lhs <= -rho + quad(W, s, a) + 1e-9
    # same as a rotation with dR = 0 and dS = P
    D = W + cost_rotation(np.zeros((1, 2)), P, np.zeros((1, 1)), Ah, Bh)
    assert np.linalg.eigvalsh(D).min() == pytest.approx(res.min_eig, abs=1e-10)
    # L(s, a) = -s^2 + a^2 with an input that does not act: never dissipative
    bad = is_strictly_dissipative(1.0, 0.0, np.diag([-1.0, 1.0]))
    assert not bad.dissipative and bad.storage is None
    assert bad.min_eig <= 0


# ----------------------------------------------------------------------------- Riccati errors


def test_dlqr_unstabilizable_pair():
    with pytest.raises(RiccatiError, match="not stabilizable"):
        dlqr(np.diag([2.0, 0.5]), [[0.0], [1.0]], np.eye(2), 1.0)
    # discounting can make the same pair stabilizable: sqrt(0.2) * 2 < 1
    assert dlqr(np.diag([2.0, 0.5]), [[0.0], [1.0]], np.eye(2), 1.0, gamma=0.2).stabilizing


def test_dlqr_input_hessian_not_positive_definite():
    with pytest.raises(RiccatiError, match="positive definite"):
        dlqr(0.5, 1.0, -10.0, -1.0)


def test_riccati_recursion_unbounded_stage():
    with pytest.raises(RiccatiError, match="stage 1"):
        riccati_recursion(1.0, 1.0, 1.0, 1.0, None, -5.0, 2)


def test_dare_solutions_too_many_states():
    n = 9
    with pytest.raises(ParameterError, match="at most 8 states"):
        dare_solutions(np.eye(n), np.ones((n, 1)), np.eye(n), 1.0)


# ----------------------------------------------------------------------------- bad inputs

A2, B2, Q2, R2, N2 = np.eye(2), np.ones((2, 1)), np.eye(2), np.eye(1), np.zeros((2, 1))
W3 = np.eye(3)
K2 = np.zeros((1, 2))

BAD_LQ = [
    (dict(A=np.ones((2, 3))), DimensionError, "A must be square"),
    (dict(B=np.ones((3, 1))), DimensionError, r"B must have shape \(2, \?\)"),
    (dict(Q=np.eye(3)), DimensionError, r"Q must have shape \(2, 2\)"),
    (dict(Q=np.array([[1.0, 2.0], [0.0, 1.0]])), ParameterError, "Q must be symmetric"),
    (dict(Q=np.array([[np.nan, 0.0], [0.0, 1.0]])), ParameterError, "Q must be finite"),
    (dict(A=np.array([[np.inf, 0.0], [0.0, 1.0]])), ParameterError, "A must be finite"),
    (dict(R=np.eye(2)), DimensionError, r"R must have shape \(1, 1\)"),
    (dict(N=np.zeros((1, 2))), DimensionError, r"N must have shape \(2, 1\)"),
    (dict(gamma=0.0), ParameterError, "gamma must lie in"),
    (dict(gamma=1.5), ParameterError, "gamma must lie in"),
]


def _lq_args(over):
    args = dict(A=A2, B=B2, Q=Q2, R=R2, N=N2, gamma=1.0)
    args.update(over)
    return args


@pytest.mark.parametrize(("over", "exc", "msg"), BAD_LQ)
def test_bad_inputs_dlqr_and_dare_solutions(over, exc, msg):
    a = _lq_args(over)
    with pytest.raises(exc, match=msg):
        dlqr(a["A"], a["B"], a["Q"], a["R"], a["N"], gamma=a["gamma"])
    with pytest.raises(exc, match=msg):
        dare_solutions(a["A"], a["B"], a["Q"], a["R"], a["N"], gamma=a["gamma"])


@pytest.mark.parametrize(("over", "exc", "msg"), BAD_LQ)
def test_bad_inputs_q_function_and_recursion(over, exc, msg):
    a = _lq_args(over)
    with pytest.raises(exc, match=msg):
        q_function(a["A"], a["B"], a["Q"], a["R"], a["N"], np.eye(2), gamma=a["gamma"])
    with pytest.raises(exc, match=msg):
        riccati_recursion(a["A"], a["B"], a["Q"], a["R"], a["N"], np.eye(2), 3, gamma=a["gamma"])
    with pytest.raises(exc, match=msg):
        dare_residual(a["A"], a["B"], a["Q"], a["R"], a["N"], np.eye(2), gamma=a["gamma"])


@pytest.mark.parametrize(("over", "exc", "msg"), BAD_LQ)
def test_bad_inputs_modified_stage_cost(over, exc, msg):
    a = _lq_args(over)
    with pytest.raises(exc, match=msg):
        modified_stage_cost(a["A"], a["B"], a["Q"], a["R"], a["N"], A2, B2, gamma=a["gamma"])


def test_bad_inputs_specific_arguments():
    with pytest.raises(DimensionError, match="S must have shape"):
        q_function(A2, B2, Q2, R2, N2, np.eye(3))
    with pytest.raises(ParameterError, match="S must be symmetric"):
        q_function(A2, B2, Q2, R2, N2, np.array([[1.0, 1.0], [0.0, 1.0]]))
    with pytest.raises(ParameterError, match="Sigma must be zero when gamma = 1"):
        q_function(A2, B2, Q2, R2, N2, np.eye(2), Sigma=np.eye(2))
    with pytest.raises(ParameterError, match="Sigma must be positive semi-definite"):
        q_function(A2, B2, Q2, R2, N2, np.eye(2), gamma=0.9, Sigma=-np.eye(2))
    with pytest.raises(DimensionError, match="Sigma must have shape"):
        modified_stage_cost(A2, B2, Q2, R2, N2, A2, B2, gamma=0.9, Sigma=np.eye(3))
    with pytest.raises(DimensionError, match="A_hat must have shape"):
        modified_stage_cost(A2, B2, Q2, R2, N2, np.eye(3), B2)
    with pytest.raises(DimensionError, match="B_hat must have shape"):
        modified_stage_cost(A2, B2, Q2, R2, N2, A2, np.ones((2, 2)))
    with pytest.raises(ParameterError, match="P_terminal must be symmetric"):
        riccati_recursion(A2, B2, Q2, R2, N2, np.array([[1.0, 1.0], [0.0, 1.0]]), 3)
    with pytest.raises(ParameterError, match="horizon must be a non-negative integer"):
        riccati_recursion(A2, B2, Q2, R2, N2, np.eye(2), -1)
    with pytest.raises(ParameterError, match="horizon"):
        riccati_recursion(A2, B2, Q2, R2, N2, np.eye(2), 2.5)
    with pytest.raises(DimensionError, match="s must have 2 entries"):
        q_function(A2, B2, Q2, R2, N2, np.eye(2)).evaluate([1.0, 2.0, 3.0], [1.0])


BAD_ROT = [
    (dict(K=np.zeros((2, 2))), DimensionError, r"K must have shape \(1, 2\)"),
    (dict(dS=np.eye(3)), DimensionError, r"dS must have shape \(2, 2\)"),
    (dict(dS=np.array([[0.0, 1.0], [0.0, 0.0]])), ParameterError, "dS must be symmetric"),
    (dict(dR=-np.eye(1)), ParameterError, "dR must be positive semi-definite"),
    (dict(dR=np.eye(2)), DimensionError, r"dR must have shape \(1, 1\)"),
    (dict(A_hat=np.ones((2, 3))), DimensionError, "A_hat must be square"),
    (dict(B_hat=np.ones((3, 1))), DimensionError, r"B_hat must have shape \(2, \?\)"),
    (dict(A_hat=np.array([[np.nan, 0], [0, 1]])), ParameterError, "A_hat must be finite"),
    (dict(gamma=-0.5), ParameterError, "gamma must lie in"),
]


@pytest.mark.parametrize(("over", "exc", "msg"), BAD_ROT)
def test_bad_inputs_cost_rotation(over, exc, msg):
    a = dict(K=K2, dS=np.zeros((2, 2)), dR=np.eye(1), A_hat=A2, B_hat=B2, gamma=1.0)
    a.update(over)
    with pytest.raises(exc, match=msg):
        cost_rotation(a["K"], a["dS"], a["dR"], a["A_hat"], a["B_hat"], gamma=a["gamma"])


BAD_LMI = [
    (dict(W=np.eye(2)), DimensionError, r"W must have shape \(3, 3\)"),
    (dict(W=np.triu(np.ones((3, 3)))), ParameterError, "W must be symmetric"),
    (dict(W=np.full((3, 3), np.nan)), ParameterError, "W must be finite"),
    (dict(A_hat=np.ones((2, 3))), DimensionError, "A_hat must be square"),
    (dict(B_hat=np.ones((3, 1))), DimensionError, "B_hat must have shape"),
    (dict(gamma=2.0), ParameterError, "gamma must lie in"),
    (dict(margin=-1.0), ParameterError, "margin must be non-negative"),
    (dict(bound=0.0), ParameterError, "bound must be positive"),
]


@pytest.mark.parametrize(("over", "exc", "msg"), BAD_LMI)
def test_bad_inputs_lmis(over, exc, msg):
    a = dict(W=W3, A_hat=A2, B_hat=B2, gamma=1.0, margin=1e-6, bound=10.0)
    a.update(over)
    opts = dict(gamma=a["gamma"], margin=a["margin"], bound=a["bound"])
    with pytest.raises(exc, match=msg):
        rotation_lmi(a["W"], K2, a["A_hat"], a["B_hat"], **opts)
    with pytest.raises(exc, match=msg):
        is_strictly_dissipative(a["A_hat"], a["B_hat"], a["W"], **opts)


def test_bad_inputs_rotation_lmi_gain_and_solver():
    from lqmpc import OptionError

    with pytest.raises(DimensionError, match="K must have shape"):
        rotation_lmi(W3, np.zeros((2, 1)), A2, B2)
    with pytest.raises(OptionError, match="unknown solver"):
        rotation_lmi(W3, K2, A2, B2, solver="NOPE")


def test_docstring_examples():
    import doctest

    import lqmpc.lqr.dissipativity
    import lqmpc.lqr.qfunction
    import lqmpc.lqr.riccati

    modules = (lqmpc.lqr.riccati, lqmpc.lqr.qfunction, lqmpc.lqr.dissipativity)
    results = [doctest.testmod(m, optionflags=doctest.NORMALIZE_WHITESPACE) for m in modules]
    assert sum(r.attempted for r in results) >= 10
    assert all(r.attempted > 0 for r in results)
    assert sum(r.failed for r in results) == 0


def test_package_reexports_every_public_name():
    import lqmpc.lqr
    from lqmpc.lqr import case_study, dissipativity, qfunction, riccati

    names = [n for m in (riccati, qfunction, dissipativity, case_study) for n in m.__all__]
    assert sorted(names) == sorted(lqmpc.lqr.__all__)
    for mod in (riccati, qfunction, dissipativity, case_study):
        for name in mod.__all__:
            assert getattr(lqmpc.lqr, name) is getattr(mod, name)
