"""The general linear MPC (issue 15): options, statuses, per-solve parameters, agents, errors.

The numbers (V, Q, π and their θ-derivatives on random problems) are checked against an
independent oracle in :mod:`test_general_oracle`; here the contracts around them.
"""

from __future__ import annotations

import pickle
import threading

import gymnasium as gym
import numpy as np
import pytest

from lqmpc import LinearMPC, Theta
from lqmpc.envs import LinearSystemEnv
from lqmpc.exceptions import (
    DifferentiationError,
    DimensionError,
    InfeasibleError,
    OptionError,
    ParameterError,
)
from lqmpc.learning import DPGActorCritic, QLearning, rules
from lqmpc.mpc.condensed import CondensedBuilder
from lqmpc.mpc.general import GeneralSparseBuilder
from lqmpc.mpc.general_condensed import GeneralCondensedBuilder
from lqmpc.mpc.sparse import SparseBuilder
from lqmpc.mpc.theta import GeneralTheta

A2 = np.array([[1.0, 0.1], [0.0, 1.0]])
B2 = np.array([[0.0], [0.1]])


def _theta(mpc, **kw):
    return mpc.default_theta(A=A2, B=B2, H_l=np.diag([1.0, 1.0, 0.1]), H_Vf=np.eye(2), **kw)


def test_default_scheme_keeps_its_builders_and_key():
    for form, cls in (("condensed", CondensedBuilder), ("sparse", SparseBuilder)):
        mpc = LinearMPC(2, 1, 5, u_lb=-1, u_ub=1, x_lb=[-1, -1], x_ub=[1, 1], form=form)
        assert mpc.spec.general is None and type(mpc.builder) is cls
        assert mpc.theta_type is Theta
        assert all(not k.startswith("general") for k, _ in mpc._origin().items)


@pytest.mark.parametrize("form", ["condensed", "sparse"])
def test_general_builders_chosen(form):
    mpc = LinearMPC(2, 1, 5, C=[[1.0, 0.0]], D=[[0.5]], e=[1.0], form=form)
    cls = GeneralCondensedBuilder if form == "condensed" else GeneralSparseBuilder
    assert type(mpc.builder) is cls and mpc.theta_type is GeneralTheta
    th = _theta(mpc, learnable=("e",))
    assert isinstance(th, GeneralTheta) and th.labels() == ["e[0]"]


def test_per_solve_scheme_equals_default_scheme():
    kw = dict(gamma=0.95, u_lb=-1, u_ub=1, x_lb=[-1, -0.5], x_ub=[1, 0.5], w=[10, 10])
    base = LinearMPC(2, 1, 6, **kw)
    gen = LinearMPC(2, 1, 6, per_solve=True, **kw)
    th = _theta(base, learnable=("A", "x_lb", "H_l"))
    for s in ([0.5, 0.3], [-0.9, 0.6], [0.1, -0.2]):
        a, b = base.value(s, th), gen.value(s, th)
        assert a.success and b.success
        assert abs(a.value - b.value) <= 1e-10 * (1 + abs(a.value))
        np.testing.assert_allclose(a.u0, b.u0, atol=1e-10)
        np.testing.assert_allclose(base.grad_vector(a, allow_subgradient=True),
                                   gen.grad_vector(b, allow_subgradient=True), atol=1e-9)
        np.testing.assert_allclose(base.grad_theta(a, allow_subgradient=True).flatten(),
                                   gen.grad_theta(b, allow_subgradient=True).flatten(),
                                   atol=1e-9)


@pytest.mark.parametrize("form,solver", [("condensed", "daqp"), ("condensed", "osqp"),
                                         ("sparse", "osqp"), ("sparse", "qpsolvers")])
def test_infeasible_hard_problem_is_a_status(form, solver):
    # x_1 = x_0 + 0.1 x_0' ≥ 5 cannot be reached from the origin with |u| ≤ 1 in one step
    mpc = LinearMPC(2, 1, 1, u_lb=-1, u_ub=1, x_lb=[5.0, -np.inf], x_hard=True, form=form,
                    solver=solver)
    th = _theta(mpc)
    sol = mpc.value([0.0, 0.0], th)
    assert not sol.success and sol.status == "infeasible"
    assert np.isnan(sol.value) and np.isnan(sol.u0).all()
    with pytest.raises(DifferentiationError):
        mpc.grad_vector(sol)
    with pytest.raises(InfeasibleError):
        mpc.policy([0.0, 0.0], th)


def test_hard_rows_hold_and_soft_rows_cost():
    C, D, e = [[1.0, 0.0]], [[0.0]], [0.2]
    hard = LinearMPC(2, 1, 8, u_lb=-1, u_ub=1, C=C, D=D, e=e)
    soft = LinearMPC(2, 1, 8, u_lb=-1, u_ub=1, C=C, D=D, e=e, w_c=[0.01])
    th_h, th_s = _theta(hard), _theta(soft)
    s = np.array([0.0, 0.5])
    p = {"x_ref": [1.0, 0.0]}  # a reference beyond the row x ≤ 0.2
    sh, ss = hard.value(s, th_h, p=p), soft.value(s, th_s, p=p)
    assert sh.success and ss.success
    assert sh.x[1:-1, 0].max() <= 0.2 + 1e-9  # rows on k = 0..N-1
    assert ss.x[1:-1, 0].max() > 0.2 + 1e-3  # a cheap slack is used
    assert ss.value < sh.value


def test_terminal_equality_and_rate_bounds():
    mpc = LinearMPC(2, 1, 10, u_lb=-2, u_ub=2, C_eq=np.eye(2), e_eq=[0.0, 0.0],
                    R_du=1.0, du_lb=-0.3, du_ub=0.3)
    th = _theta(mpc)
    sol = mpc.value([0.05, 0.0], th, p={"u_prev": [0.1]})
    assert sol.success
    np.testing.assert_allclose(sol.x[-1], 0.0, atol=1e-9)
    du = np.diff(np.concatenate([[0.1], sol.u[:, 0]]))
    assert np.abs(du).max() <= 0.3 + 1e-9


def test_per_stage_bounds():
    N = 4
    u_ub = np.array([[1.0], [0.5], [0.2], [0.1]])
    mpc = LinearMPC(2, 1, N, u_lb=-u_ub, u_ub=u_ub)
    th = _theta(mpc)
    sol = mpc.value([3.0, 1.0], th)
    assert sol.success
    assert np.all(np.abs(sol.u[:, 0]) <= u_ub[:, 0] + 1e-9)
    np.testing.assert_array_equal(mpc.u_ub, [1.0])  # stage 0's bound: the applied input's
    with pytest.raises(DimensionError, match="u_ub per stage"):
        LinearMPC(2, 1, N, u_ub=np.ones((N + 1, 1)))


def test_a_new_p_changes_only_vectors(monkeypatch):
    mpc = LinearMPC(2, 1, 10, u_lb=-1, u_ub=1, C=[[1.0, 1.0]], D=[[0.0]], e=[2.0],
                    R_du=0.5)
    th = _theta(mpc)
    calls = []
    orig = type(mpc.builder).assemble
    monkeypatch.setattr(type(mpc.builder), "assemble",
                        lambda self, theta: calls.append(1) or orig(self, theta))
    vals = [mpc.value([0.1, 0.0], th, p={"x_ref": [r, 0.0], "u_prev": [0.0]}).value
            for r in np.linspace(-0.5, 0.5, 5)]
    assert len(calls) == 1  # assembled once, for θ; every new reference is a vector update
    assert len(set(np.round(vals, 12))) == 5


def test_p_errors_name_the_entry():
    mpc = LinearMPC(2, 1, 5, per_solve=True)
    th = _theta(mpc)
    with pytest.raises(ParameterError, match="unknown key"):
        mpc.value([0.0, 0.0], th, p={"xref": [0.0, 0.0]})
    with pytest.raises(DimensionError, match="x_ref"):
        mpc.value([0.0, 0.0], th, p={"x_ref": np.zeros((3, 2))})
    with pytest.raises(ParameterError, match="u_prev"):
        mpc.value([0.0, 0.0], th, p={"u_prev": [np.nan]})
    with pytest.raises(OptionError, match="per_solve=True"):
        LinearMPC(2, 1, 5).value([0.0, 0.0], th, p={"x_ref": [1.0, 0.0]})
    sol = mpc.value([0.0, 0.0], th, p={"x_ref": [1.0, 0.0]})
    with pytest.raises(DifferentiationError, match="per-solve"):
        mpc.policy_sensitivity([0.0, 0.0], th, solution=sol, p={"x_ref": [0.5, 0.0]},
                               allow_subgradient=True)


def test_option_errors():
    with pytest.raises(DimensionError):
        LinearMPC(2, 1, 5, C=np.ones((2, 3)), e=[1.0, 1.0])
    with pytest.raises(ParameterError, match="C and e"):
        LinearMPC(2, 1, 5, C=np.ones((1, 2)))
    with pytest.raises(ParameterError, match="R_du"):
        LinearMPC(2, 1, 5, R_du=[[-1.0]])
    with pytest.raises(ParameterError, match="du_lb"):
        LinearMPC(2, 1, 5, du_lb=[1.0], du_ub=[0.0])
    with pytest.raises(OptionError, match="prestabilize"):
        LinearMPC(2, 1, 5, R_du=1.0, form="condensed", prestabilize=True)
    mpc = LinearMPC(2, 1, 5, C=[[1.0, 0.0]], e=[1.0])
    with pytest.raises(DimensionError, match="e"):
        mpc.value([0.0, 0.0], GeneralTheta.create(2, 1, nc=2, A=A2, B=B2, H_l=np.eye(3)))
    from lqmpc import TreeMPC

    with pytest.raises(OptionError, match="TreeMPC"):
        TreeMPC(2, 1, 5, n_scenarios=2, R_du=1.0)


def test_general_scheme_pickles():
    mpc = LinearMPC(2, 1, 5, C=[[1.0, 0.0]], e=[1.0], R_du=0.1)
    th = _theta(mpc, learnable=("e", "A"))
    sol = mpc.value([0.3, 0.0], th, p={"u_prev": [0.2]})
    other = pickle.loads(pickle.dumps(mpc))
    sol2 = other.value([0.3, 0.0], th, p={"u_prev": [0.2]})
    assert sol2.value == pytest.approx(sol.value, rel=1e-12)
    np.testing.assert_allclose(other.grad_vector(sol2, allow_subgradient=True),
                               mpc.grad_vector(sol, allow_subgradient=True), atol=1e-12)


# ------------------------------------------------------------------ agents and environments
class _RefEnv(LinearSystemEnv):
    """A plant that reports a moving reference in ``info["p"]``."""

    def _p(self):
        k = getattr(self, "_k", 0)
        return {"x_ref": [0.3 * np.sin(0.2 * k), 0.0], "u_prev": self._u_prev}

    def reset(self, *, seed=None, options=None):
        self._k = 0
        self._u_prev = np.zeros(1)
        s, info = super().reset(seed=seed, options=options)
        info["p"] = self._p()
        return s, info

    def step(self, action):
        out = super().step(action)
        self._k += 1
        self._u_prev = np.asarray(action, dtype=float).copy()
        out[4]["p"] = self._p()
        return out


def _env():
    return _RefEnv(A2, B2, u_lb=-1, u_ub=1, x0=np.array([0.5, 0.0]), max_episode_steps=50)


def _record_p(mpc):
    """Wrap ``mpc.value`` on this instance; return the list of the ``p`` it is called with."""
    seen = []
    orig = LinearMPC.value

    def value(self, s, theta, *, warm=True, p=None):
        seen.append(p)
        return orig(self, s, theta, warm=warm, p=p)

    mpc.value = value.__get__(mpc)  # type: ignore[method-assign]
    return seen


@pytest.mark.parametrize("agent_cls", ["q", "dpg"])
def test_agents_pass_p_from_the_env(agent_cls):
    mpc = LinearMPC(2, 1, 5, gamma=0.9, u_lb=-1, u_ub=1, R_du=0.1)
    th = _theta(mpc, learnable=("h_l",))
    seen = _record_p(mpc)
    if agent_cls == "q":
        agent = QLearning(_env(), mpc, th, rules.sgd(1e-4))
    else:
        agent = DPGActorCritic(_env(), mpc, th)
    agent.reset(seed=0)
    agent.run(5)
    assert seen and all(p is not None and "x_ref" in p for p in seen)


def test_discrete_action_space_says_box():
    class Disc(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (2,))
        action_space = gym.spaces.Discrete(3)

        def reset(self, *, seed=None, options=None):
            return np.zeros(2), {}

        def step(self, a):
            return np.zeros(2), 0.0, False, False, {}

    mpc = LinearMPC(2, 1, 3)
    with pytest.raises(ParameterError, match="Box"):
        QLearning(Disc(), mpc, _theta(mpc, learnable=("b",)), rules.sgd(1e-3))


def test_unpicklable_env_without_state_dict():
    class Plant(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (2,))
        action_space = gym.spaces.Box(-1.0, 1.0, (1,))

        def __init__(self):
            self.lock = threading.Lock()
            self.x = np.zeros(2)

        def reset(self, *, seed=None, options=None):
            self.x = np.array([0.2, 0.0])
            return self.x.copy(), {}

        def step(self, a):
            self.x = A2 @ self.x + B2 @ np.asarray(a)
            return self.x.copy(), -float(self.x @ self.x), False, False, {}

    mpc = LinearMPC(2, 1, 3, u_lb=-1, u_ub=1)
    agent = QLearning(Plant(), mpc, _theta(mpc, learnable=("b",)), rules.sgd(1e-3))
    agent.reset(seed=0)
    with pytest.raises(ParameterError, match="must copy the plant Plant.*picklable"):
        agent.state_dict()


def test_compiled_loop_refuses_general_terms():
    pytest.importorskip("numba")
    from lqmpc.envs import PaperLinearSystem

    mpc = LinearMPC(2, 1, 5, u_lb=-1, u_ub=1, x_lb=[-1, -1], x_ub=[1, 1], R_du=0.1)
    th = _theta(mpc, learnable=("b",))
    with pytest.raises(ParameterError, match="general terms"):
        QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6), backend="compiled",
                  exploration=None)


@pytest.mark.parametrize("simulate", [True, False])
def test_general_check_kernel_matches_numpy_twin(simulate):
    pytest.importorskip("numba")
    from lqmpc.kernels.general import general_check_nb, general_check_numpy

    rng = np.random.default_rng(3)
    nx, nu, N, ns = 3, 2, 4, 5
    n_u = N * nu
    z = rng.standard_normal(n_u + ns + (N + 1) * nx)
    z[n_u:n_u + ns] = np.abs(z[n_u:n_u + ns])
    s = rng.standard_normal(nx)
    M = rng.standard_normal
    model = (M((nx, nx)), M((nx, nu)), M(nx), M((N, nx)))
    refs = (M((N + 1, nx)), M((N, nu)), M(nu))
    sym = lambda n: (lambda X: X + X.T)(M((n, n)))  # noqa: E731
    cost = (sym(nx + nu), M(nx + nu), M(nx + nu), sym(nx), M(nx), sym(nx), M(nx),
            np.array([0.3, 0.5, 0.1, -0.2]))
    stages = (0.9 ** np.arange(N + 1), np.ones(N), sym(nu), np.abs(M(ns)), np.abs(M(ns)),
              -np.ones((N, nu)), np.ones((N, nu)))
    for a in (np.full(nu, np.nan), z[:nu] + 0.1):
        ref = general_check_numpy(s, z, n_u, n_u + ns, simulate, model, refs, cost, stages, a)
        got = general_check_nb(s, z, n_u, n_u + ns, simulate, model, refs, cost, stages, a)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------ learnable entries
def test_learnable_masks_and_index_strings():
    mask = np.array([[False, True], [False, False]])
    th = Theta.create(2, 1, A=A2, B=B2, H_l=np.eye(3), H_Vf=np.eye(2),
                      learnable={"A": mask, "b": True})
    assert th.labels() == ["A[0,1]", "b[0]", "b[1]"]
    same = Theta.create(2, 1, A=A2, B=B2, H_l=np.eye(3), H_Vf=np.eye(2),
                        learnable=("A[0,1]", "b"))
    assert same.labels() == th.labels()
    new = th.unflatten([0.3, 1.0, 2.0])
    assert new.A[0, 1] == 0.3 and new.A[0, 0] == A2[0, 0] and list(new.b) == [1.0, 2.0]
    np.testing.assert_array_equal(new.flatten(), [0.3, 1.0, 2.0])
    with pytest.raises(DimensionError, match="field A"):
        Theta.create(2, 1, learnable={"A": np.ones((3, 3), bool)})
    with pytest.raises(ParameterError, match="out of range"):
        Theta.create(2, 1, learnable=("A[2,0]",))
    # the gradient follows the mask, in the default and the general scheme alike
    full = th.replace(learnable=("A", "b"))
    for mpc in (LinearMPC(2, 1, 5, u_lb=-1, u_ub=1),
                LinearMPC(2, 1, 5, u_lb=-1, u_ub=1, R_du=0.2)):
        sol, solf = mpc.value([0.4, 0.1], th), mpc.value([0.4, 0.1], full)
        g, gf = mpc.grad_vector(sol), mpc.grad_vector(solf)
        np.testing.assert_allclose(g, gf[[1, 4, 5]], rtol=1e-12, atol=1e-14)
        S = mpc.policy_sensitivity([0.4, 0.1], th, solution=sol)
        Sf = mpc.policy_sensitivity([0.4, 0.1], full, solution=solf)
        np.testing.assert_allclose(S, Sf[[1, 4, 5]], rtol=1e-10, atol=1e-14)


def test_rollouts_and_evaluation_pass_p_from_the_env():
    from lqmpc.experiments.runner import greedy_rollout
    from lqmpc.learning.evaluate import evaluate_policy

    mpc = LinearMPC(2, 1, 5, gamma=0.9, u_lb=-1, u_ub=1, R_du=0.1)
    th = _theta(mpc)
    seen = _record_p(mpc)
    roll = greedy_rollout(mpc, th, _env(), 6, 0)
    assert roll.failed_solves == 0
    res = evaluate_policy(mpc, th, _env(), episodes=1, seed=0, steps=4)
    assert res.failed_solves == 0
    assert len(seen) == 10 and all(p is not None and "x_ref" in p for p in seen)


def test_general_theta_in_data_only_checkpoints():
    from lqmpc.experiments.serialize import from_data, to_data

    th = GeneralTheta.create(2, 1, nc=2, ncf=1, e=[0.1, 0.2], A=A2,
                             learnable={"e": True, "A": np.array([[True, False], [False, False]])})
    tree, arrays = to_data({"theta": th})
    back = from_data(tree, arrays)["theta"]
    assert type(back) is GeneralTheta and back.labels() == th.labels() and back.allclose(th)


@pytest.mark.parametrize("solver", ["daqp", "activeset", "osqp"])
def test_zero_cost_optimum_is_optimal_not_inaccurate(solver):
    """A value ≈ 0 from cancelling QP terms (‖u − u₋₁‖² expanded) is accepted (rounding floor)."""
    mpc = LinearMPC(2, 1, 6, R_du=np.eye(1), du_lb=[-0.1], du_ub=[0.1], solver=solver)
    th = mpc.default_theta()
    for s in (np.zeros(2), np.array([0.1, 0.2])):
        for _ in range(2):  # the first (step-by-step) solve and a warm one
            sol = mpc.value(s, th, p={"u_prev": [0.3]})
            assert sol.success, sol.message
            assert abs(sol.value) < 1e-9
            np.testing.assert_allclose(sol.u0, [0.3], atol=1e-6)
        q = mpc.action_value(s, [0.25], th, p={"u_prev": [0.3]})
        assert q.success, q.message
        assert q.value == pytest.approx(0.05**2, abs=1e-9)  # one rate step of 0.05
