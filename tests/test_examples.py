"""Tests of lqmpc.examples: the paper's scheme and the mpcrl preset."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import (
    PAPER_A0,
    PAPER_B0,
    PAPER_LEARNABLE,
    mpcrl_linear_mpc,
    paper_linear_mpc,
)
from lqmpc.learning import lstd_q_learning

GAMMA, N = 0.9, 10
W = np.array([100.0, 100.0])


def _perturbed(theta, seed=0, scale=0.05):
    rng = np.random.default_rng(seed)
    return theta.unflatten(theta.flatten() + scale * rng.standard_normal(theta.n_learnable))


def test_paper_scheme_defaults():
    mpc, th = paper_linear_mpc()
    assert th.learnable == tuple(k for k in th.learnable if k in PAPER_LEARNABLE)
    assert set(th.learnable) == set(PAPER_LEARNABLE)
    np.testing.assert_array_equal(th.A, PAPER_A0)
    np.testing.assert_array_equal(th.B, PAPER_B0)
    assert mpc.horizon == N and mpc.gamma == GAMMA
    assert not mpc.constrain_terminal
    np.testing.assert_allclose(mpc.w, 0.5 * W)


def _mpcrl_objective(sol, th):
    """mpcrl's objective, written out from its example (see lqmpc.examples.mpcrl_linear_mpc)."""
    x, u, sg = sol.x, sol.u, sol.sigma
    S = sla.solve_discrete_are(PAPER_A0, PAPER_B0, 0.5 * np.eye(2), 0.25 * np.eye(1))
    J = float(th.V0) + x[N] @ S @ x[N]
    for k in range(N):
        z = np.r_[x[k], u[k]]
        J += th.f @ z + 0.5 * GAMMA**k * (x[k] @ x[k] + 0.5 * u[k] @ u[k] + W @ sg[k + 1])
    return J


@pytest.mark.parametrize("s", [[0.0, 0.15], [-0.2, 0.5], [1.5, -0.9], [0.3, 1.4]])
def test_mpcrl_preset_matches_mpcrl_formulation(s):
    """Value = mpcrl's objective at the solution; bounds on x_1..x_N only; slacks minimal."""
    mpc, th0 = mpcrl_linear_mpc()
    th = _perturbed(th0)
    sol = mpc.value(np.array(s), th)
    assert sol.success
    assert sol.value == pytest.approx(_mpcrl_objective(sol, th), rel=1e-10, abs=1e-12)
    lb = np.array([0.0, -1.0]) + th.x_lb
    ub = np.array([1.0, 1.0]) + th.x_ub
    x, sg = sol.x[1:], sol.sigma[1:]
    np.testing.assert_allclose(sg, np.maximum(0, np.maximum(lb - x, x - ub)), atol=1e-8)
    np.testing.assert_allclose(sol.sigma[0], 0.0)  # x_0 = s carries no bound
    np.testing.assert_allclose(sol.x[1:], sol.x[:-1] @ th.A.T + sol.u @ th.B.T + th.b,
                               atol=1e-9)


def test_mpcrl_preset_initial_parameters():
    _, th = mpcrl_linear_mpc()
    np.testing.assert_array_equal(th.x_ub, [1.0, 0.0])
    np.testing.assert_array_equal(th.x_lb, [0.0, 0.0])
    S = th.H_Vf * GAMMA**N / 2
    np.testing.assert_allclose(S, [[3.382023, 1.436767], [1.436767, 2.499306]], atol=1e-6)
    mpc2, th2 = paper_linear_mpc(variant="mpcrl")
    assert th2.allclose(th)
    assert mpc2.constrain_terminal and not mpc2.constrain_x0


def test_mpcrl_preset_reproduces_mpcrl_first_steps():
    """mpcrl's stored run (tests/data_test_examples.mat, seed 69 → env seed 228341314)."""
    mpc, th = mpcrl_linear_mpc()
    agent = lstd_q_learning(PaperLinearSystem(cost="mpcrl"), mpc, th, learning_rate=5e-2)
    agent.reset(seed=228341314)
    h = agent.run(5)
    np.testing.assert_allclose(
        h.actions[:, 0], [-0.23608, -0.17599, -0.14949, -0.20903, -0.14157], atol=2e-5)
    np.testing.assert_allclose(
        h.costs, [0.02518, 0.56603, 0.01004, 0.01389, 0.00581], atol=2e-5)
    np.testing.assert_allclose(
        h.td_errors, [0.00069, 0.55584, -0.00033, -0.01140, 2.35563], atol=2e-5)
