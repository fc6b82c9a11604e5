"""The default DPG agent: batch LSTD critic and the natural actor step (issue 17).

``DPGActorCritic(env, mpc, θ₀)`` must improve the closed-loop cost of a suite problem it was
not tuned on (:func:`lqmpc.learning.dpg.natural_policy_step`); the old default (the online
compatible critic with an Adam actor step every step, ``actor_step="gradient"``) made θ worse
on the same runs (test cost ×1.4 to ×2.7 on seeds 200–202, 2026-12-22).
"""

from __future__ import annotations

import numpy as np
import pytest

from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import SUITE, paper_linear_mpc
from lqmpc.exceptions import ParameterError
from lqmpc.experiments.serialize import from_data, to_data
from lqmpc.learning import (
    CompatibleCritic,
    DPGActorCritic,
    LSTDCritic,
    UpdateStrategy,
    evaluate_policy,
    rules,
)
from lqmpc.learning.defaults import DEFAULT_NATURAL_STEP
from lqmpc.learning.dpg import natural_policy_step


def _test_cost(p, theta) -> float:
    return evaluate_policy(p.scheme(), theta, p.make_env(), episodes=3, seed=90_000).cost


def test_default_dpg_improves_a_suite_problem_on_every_seed():
    """eq:PiGrad with the defaults: the double integrator's held-out cost drops on 3 of 3 seeds.

    No rollback, no validation: the θ at the end of 1000 steps (four natural steps) is the
    one tested, on episodes the learning never saw.
    """
    p = SUITE["double_integrator"]()
    start = _test_cost(p, p.theta)
    ratios = []
    for seed in (200, 201, 202):
        agent = DPGActorCritic(p.make_env(), p.scheme(), p.theta)
        agent.reset(seed=seed)
        agent.run(1000)
        assert agent.counters.updates == 4 and agent.counters.rejected_updates == 0
        ratios.append(_test_cost(p, agent.theta) / start)
    assert all(r < 0.95 for r in ratios), ratios


def _batch(rng, m=40, n=5, nu=2, sigma=(0.1, 0.3)):
    G = rng.standard_normal((m, n, nu))
    dq = rng.standard_normal((m, nu))
    e = rng.standard_normal((m, nu)) * np.asarray(sigma)
    return G, dq, e


def test_natural_step_is_the_fisher_preconditioned_gradient_of_fixed_length():
    """Δθ ∝ −(F + λ̄I)⁻¹g (scaled coordinates), with RMS ‖Σ̂⁻¹JᵀΔθ‖ = β, written independently."""
    rng = np.random.default_rng(0)
    G, dq, e = _batch(rng)
    s = np.array([1.0, 2.0, 0.5, 1.0, 3.0])
    step = natural_policy_step(G, dq, e, s, step=0.3, ridge=1e-3)
    sig = np.sqrt((e ** 2).mean(0))
    # independent: stack the normalised sensitivities of all samples as a least-squares design
    rows = np.concatenate([(s[:, None] * G[k] / sig).T for k in range(G.shape[0])]) / np.sqrt(
        G.shape[0])
    F = rows.T @ rows
    g = (s[:, None] * np.einsum("kij,kj->ij", G, dq)).sum(1) / G.shape[0]
    d = np.linalg.solve(F + 1e-3 * np.trace(F) / 5 * np.eye(5), g)
    np.testing.assert_allclose(step / np.linalg.norm(step), -(s * d) / np.linalg.norm(s * d),
                               rtol=1e-10)
    moved = np.array([(G[k].T @ step) / sig for k in range(G.shape[0])])
    np.testing.assert_allclose(np.sqrt((moved ** 2).sum(1).mean()), 0.3, rtol=1e-10)
    assert g @ (step / s) < 0  # downhill on the cost


def test_natural_step_is_scale_free():
    """Costs ×100 (∇aQ ×100): the same step; actions ×10 (J, e ×10, ∇aQ ÷10): the same step."""
    rng = np.random.default_rng(1)
    G, dq, e = _batch(rng)
    s = np.ones(5)
    base = natural_policy_step(G, dq, e, s)
    np.testing.assert_allclose(natural_policy_step(G, 100 * dq, e, s), base, rtol=1e-12)
    np.testing.assert_allclose(natural_policy_step(10 * G, dq / 10, 10 * e, s), base,
                               rtol=1e-10)


def test_natural_step_needs_exploration_and_leaves_unexplored_inputs_out():
    rng = np.random.default_rng(2)
    G, dq, e = _batch(rng)
    s = np.ones(5)
    assert natural_policy_step(G, dq, np.zeros_like(e), s) is None
    assert natural_policy_step(G, np.zeros_like(dq), e, s) is None
    e1 = e.copy()
    e1[:, 1] = 0.0
    only0 = natural_policy_step(G[:, :, :1], dq[:, :1], e1[:, :1], s)
    np.testing.assert_allclose(natural_policy_step(G, dq, e1, s), only0, rtol=1e-12)
    with pytest.raises(ParameterError, match="step"):
        natural_policy_step(G, dq, e, s, step=0.0)


def test_a_given_rule_or_critic_step_keeps_the_compatible_gradient_path():
    """The old configurations are untouched: a rule, α_w or an actor delay → compatible critic."""
    mpc, th = paper_linear_mpc(learnable=("x_lb", "f"))
    for kw in ({"rule": rules.sgd(1e-4)}, {"critic_learning_rate": 1e-2}, {"actor_delay": 10},
               {"actor_step": "gradient"}):
        agent = DPGActorCritic(PaperLinearSystem(), mpc, th, **kw)
        assert isinstance(agent.critic, CompatibleCritic) and agent.actor_step == "gradient"
        assert agent.update_strategy.frequency == 1
    agent = DPGActorCritic(PaperLinearSystem(), mpc, th, actor_step="gradient")
    assert agent.critic.normalise  # the former fully default agent
    agent = DPGActorCritic(PaperLinearSystem(), mpc, th)
    assert isinstance(agent.critic, LSTDCritic) and agent.actor_step == "natural"
    assert agent.update_strategy == UpdateStrategy(250)
    with pytest.raises(ParameterError, match="actor_step"):
        DPGActorCritic(PaperLinearSystem(), mpc, th, actor_step="newton")
    with pytest.raises(ParameterError, match="LSTDCritic"):
        DPGActorCritic(PaperLinearSystem(), mpc, th, rules.sgd(1e-4), actor_step="natural")
    with pytest.raises(ParameterError, match="update_strategy"):
        DPGActorCritic(PaperLinearSystem(), mpc, th, critic=LSTDCritic())
    with pytest.raises(ParameterError, match="natural_step"):
        DPGActorCritic(PaperLinearSystem(), mpc, th, natural_step=-1.0)
    assert DEFAULT_NATURAL_STEP == 0.5


def test_lstd_batch_from_an_old_checkpoint_still_fits():
    """A checkpoint's batch rows without the exploration column load and fit."""
    mpc, th = paper_linear_mpc(learnable=("x_lb", "f"))
    agent = DPGActorCritic(PaperLinearSystem(), mpc, th)
    agent.reset(seed=0)
    agent.run(30)
    state = agent.critic.state()
    state["rows"] = [r[:6] for r in state["rows"]]
    agent.critic.load(state)
    G, dq, noise = agent.critic.fit_batch()
    assert G.shape[0] == 30 and dq.shape == (30, 1) and noise.shape == (0, 1)


def test_default_dpg_resumes_mid_batch_on_the_same_trajectory():
    """A checkpoint inside a batch (rows with their exploration) resumes exactly."""
    def make():
        p = SUITE["double_integrator"]()
        return DPGActorCritic(p.make_env(), p.scheme(), p.theta)

    full = make()
    full.reset(seed=7)
    h_full = full.run(520)
    first = make()
    first.reset(seed=7)
    h = first.run(380)
    resumed = make()
    resumed.load_state_dict(from_data(*to_data(first.state_dict())))
    h = resumed.run(140, history=h)
    np.testing.assert_array_equal(h.theta, h_full.theta)
    assert resumed.counters == full.counters and full.counters.updates == 2
