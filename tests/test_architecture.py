"""The architecture holds: one learning stack over the Scheme protocol, a package without
circles (import-linter, run by .ci/run), small modules, no private names across packages."""

from __future__ import annotations

import ast
import pathlib

import gymnasium as gym
import numpy as np
import pytest

import lqmpc
from lqmpc.core import ParamSet, Scheme, SolutionBase
from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import paper_linear_mpc, paper_tree_mpc
from lqmpc.learning import (
    DPGActorCritic,
    LSTDCritic,
    QLearning,
    UpdateStrategy,
    epsilon_greedy,
    gaussian,
    rules,
)

ROOT = pathlib.Path(lqmpc.__file__).parent
MAX_LINES = 800


class RewardOnlyPlant(gym.Env):
    """A plain Gymnasium plant: x+ = A x + B u + noise, reward −(x'x + u'u), an empty info."""

    def __init__(self):
        self.A = np.array([[1.0, 0.25], [0.0, 1.0]])
        self.B = np.array([[0.0312], [0.25]])
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.x = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.5, 0.5, 2)
        return self.x.copy(), {}

    def step(self, action):
        u = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        reward = -float(self.x @ self.x + u @ u)
        self.x = self.A @ self.x + self.B @ u + self.np_random.normal(0, 0.01, 2)
        return self.x.copy(), reward, False, False, {}


def _schemes():
    mpc, th = paper_linear_mpc()
    tree, tth = paper_tree_mpc()
    return {"linear": (mpc, th), "tree": (tree, tth)}


@pytest.mark.parametrize("kind", ["linear", "tree"])
def test_every_scheme_implements_the_protocol(kind):
    mpc, th = _schemes()[kind]
    assert isinstance(mpc, Scheme) and isinstance(th, ParamSet)
    assert isinstance(th, mpc.theta_type)
    sol = mpc.value([0.1, 0.2], th)
    assert isinstance(sol, SolutionBase) and sol.success
    np.testing.assert_array_equal(mpc.grad_vector(sol), mpc.grad_theta(sol).flatten())


@pytest.mark.parametrize("kind", ["linear", "tree"])
@pytest.mark.parametrize("plant", ["paper", "reward-only"])
def test_the_same_agents_learn_on_any_scheme_and_plant(kind, plant):
    mpc, th = _schemes()[kind]
    env = PaperLinearSystem() if plant == "paper" else RewardOnlyPlant()
    q = QLearning(env, mpc, th, rules.sgd(1e-5), exploration=epsilon_greedy(0.3, 0.2))
    q.reset(seed=3)
    h = q.run(12)
    assert h.n == 12 and q.counters.updates >= 10
    assert not np.array_equal(q.theta_vector, th.flatten())
    if plant == "reward-only":  # the cost is −reward when the plant reports none
        x, u = h.states[0], h.actions[0]
        assert h.costs[0] == pytest.approx(x @ x + u @ u)
    batch = QLearning(env, mpc.clone(), th, rules.sgd(1e-5), update_strategy=4,
                      exploration=gaussian(0.1))
    batch.reset(seed=3)
    batch.run(9)
    assert batch.counters.replacements == 2
    dpg = DPGActorCritic(env, mpc.clone(), th, rules.sgd(1e-4), critic=LSTDCritic(),
                         update_strategy=UpdateStrategy(5))
    dpg.reset(seed=3)
    dpg.run(10)
    assert dpg.counters.updates == 2 and dpg.counters.sensitivity_failures == 0


def test_the_same_agents_learn_on_the_nonlinear_scheme():
    from lqmpc.evaporator import U_LB, U_UB, Evaporator, EvaporatorEnv, initial_theta
    from lqmpc.nmpc import NonlinearMPC

    model = Evaporator()
    tune = initial_theta(model, gamma=0.99)
    mpc = NonlinearMPC(model, 8, gamma=0.99, u_lb=U_LB, u_ub=U_UB, w=100.0, u_guess=tune.u_s)
    assert isinstance(mpc, Scheme)
    th = tune.theta.replace(learnable=("x_l", "c_f"))
    env = EvaporatorEnv(model=model, constraint_weight=100.0)
    q = QLearning(env, mpc, th, rules.sgd(1e-9), exploration=epsilon_greedy(0.5, 1.0),
                  update_strategy=3, allow_subgradient=True)
    q.reset(seed=1)
    q.run(4)
    assert q.counters.updates == 4 and q.counters.replacements == 1
    dpg = DPGActorCritic(env, mpc.clone(), th, rules.sgd(1e-6), critic=LSTDCritic(),
                         update_strategy=3, exploration=epsilon_greedy(1.0, 5.0))
    dpg.reset(seed=1)
    dpg.run(4)
    assert dpg.counters.updates == 1


def test_a_discrete_action_space_is_refused_with_the_reason():
    from lqmpc.exceptions import ParameterError

    class Discrete(RewardOnlyPlant):
        def __init__(self):
            super().__init__()
            self.action_space = gym.spaces.Discrete(3)

    mpc, th = paper_linear_mpc()
    with pytest.raises(ParameterError, match="Box action space"):
        QLearning(Discrete(), mpc, th, rules.sgd(1e-5))


def _modules():
    for p in sorted(ROOT.rglob("*.py")):
        rel = p.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield p, parts


def test_no_module_is_over_800_lines():
    long = {str(p.relative_to(ROOT.parent)): n for p, _ in _modules()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long


def test_no_private_name_is_imported_across_subpackages():
    bad = []
    for p, parts in _modules():
        for node in ast.walk(ast.parse(p.read_text())):
            if not isinstance(node, ast.ImportFrom):
                continue
            if node.level:
                base = parts[: len(parts) - node.level + (p.name == "__init__.py")]
                target = [*base, *(node.module.split(".") if node.module else [])]
            else:
                target = (node.module or "").split(".")
            if target[0] != "lqmpc" or len(target) < 2 or len(parts) < 2:
                continue
            if target[1] == parts[1]:
                continue  # the same subpackage
            for alias in node.names:
                private_name = alias.name.startswith("_") and not alias.name.startswith("__")
                private_mod = any(t.startswith("_") and not t.startswith("__")
                                  for t in target[2:])
                if private_name or private_mod:
                    bad.append((".".join(parts), ".".join(target), alias.name))
    assert not bad
