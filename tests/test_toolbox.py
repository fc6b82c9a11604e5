"""The learning toolbox: Adam, RMSprop, schedules, exploration, replay, Monitor/Evaluate, BO,
the default rule and the suite problems.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from lqmpc.envs import GaussianNoise, LinearSystemEnv, PaperLinearSystem, QuadraticCost
from lqmpc.examples import SUITE, double_integrator, paper_linear_mpc
from lqmpc.exceptions import ParameterError
from lqmpc.learning import (
    DPGActorCritic,
    Evaluate,
    Monitor,
    QLearning,
    ReplayBuffer,
    default_rule,
    evaluate_policy,
    ornstein_uhlenbeck,
    rules,
    schedules,
    stepwise,
)
from lqmpc.learning.safeguards import field_scales

# ---------------------------------------------------------------------- rules


def test_adam_first_step_is_the_sign_and_the_second_follows_the_moments():
    """Kingma & Ba: the bias-corrected first step is −α·g/|g| for any scale of g."""
    rule = rules.adam(0.01, eps=0.0)
    g1, g2 = np.array([-3e4, 2e-4]), np.array([1e4, 1e-4])
    st = rule.init(np.zeros(2))
    s1, st = rule.update(g1, st)
    np.testing.assert_allclose(s1, [0.01, -0.01])
    s2, st = rule.update(g2, st)
    m = (0.9 * 0.1 * g1 + 0.1 * g2) / (1 - 0.9**2)
    v = (0.999 * 0.001 * g1**2 + 0.001 * g2**2) / (1 - 0.999**2)
    np.testing.assert_allclose(s2, -0.01 * m / np.sqrt(v), rtol=1e-12)
    assert st.count == 2


def test_rmsprop_matches_its_recursion_and_takes_schedules():
    rule = rules.rmsprop(schedules.InverseTime(1.0, 0.1), decay=0.5, eps=0.0)
    st = rule.init(np.zeros(1))
    s1, st = rule.update(np.array([2.0]), st)
    np.testing.assert_allclose(s1, [-0.1 * 2 / np.sqrt(0.5 * 4)])
    s2, st = rule.update(np.array([1.0]), st)  # α = 0.1/(1 + 1)
    np.testing.assert_allclose(s2, [-0.05 / np.sqrt(0.5 * 2 + 0.5)])


def test_schedules_are_values():
    assert schedules.Constant(0.3)(10**6) == 0.3
    assert schedules.inverse_time(100.0, 2.0)(100) == 1.0
    assert schedules.ExponentialDecay(1.0, 0.1, 10, floor=0.05)(10) == pytest.approx(0.1)
    assert schedules.ExponentialDecay(1.0, 0.1, 10, floor=0.05)(1000) == 0.05
    wc = schedules.WarmupCosine(2.0, warmup=4, steps=14)
    assert [wc(k) for k in (0, 3)] == [0.5, 2.0] and wc(14) == pytest.approx(0.0)
    s = schedules.InverseTime(10.0, 1.0)
    assert pickle.loads(pickle.dumps(s)) == s
    with pytest.raises(ParameterError):
        schedules.inverse_time(0.0)


def test_trust_region_and_bounds_rules():
    tr = rules.trust_region(0.5, 0.1)
    p = np.array([1.0, 0.0, -4.0])
    step, st = tr.update(np.array([2.0, -2.0, 1.0]), tr.init(p), p)
    np.testing.assert_allclose(step, [0.5, -0.1, 1.0])
    assert st.clipped == 1
    _, th = paper_linear_mpc()
    lo, hi = rules.bound_vectors(th, {"A": (0.0, 2.0), "A[0,1]": (None, 0.3)})
    labels = th.labels()
    assert (lo[labels.index("A[0,0]")], hi[labels.index("A[0,0]")]) == (0.0, 2.0)
    assert (lo[labels.index("A[0,1]")], hi[labels.index("A[0,1]")]) == (-np.inf, 0.3)
    assert np.isinf(hi[labels.index("V0")])
    with pytest.raises(ParameterError, match="lower ≤ upper"):
        rules.bound_vectors(th, {"V0": (1.0, 0.0)})


def test_default_rule_is_scale_free():
    """The same problem with costs ×1000: the default rule takes the same steps."""
    _, th = paper_linear_mpc()
    rule = default_rule(th)
    g = np.random.default_rng(0).standard_normal(th.n_learnable)
    a, _ = rule.update(g, rule.init(th.flatten()), th.flatten())
    b, _ = rule.update(1e3 * g, rule.init(th.flatten()), th.flatten())
    np.testing.assert_allclose(a, b, rtol=1e-6)
    np.testing.assert_allclose(np.abs(a), 3e-4 * field_scales(th), rtol=1e-6)


# ---------------------------------------------------------------------- exploration


def test_ornstein_uhlenbeck_is_correlated_and_stepwise_holds():
    lb, ub = np.array([-10.0]), np.array([10.0])
    ou = ornstein_uhlenbeck(0.1, theta=0.05)
    st = ou.init(1)
    a = []
    for _ in range(4000):
        x, st = ou.sample(np.zeros(1), st, lb, ub)
        a.append(x[0])
    a = np.array(a)
    corr = np.corrcoef(a[:-1], a[1:])[0, 1]
    assert corr > 0.9  # e₊ = 0.95 e + σξ: lag-one correlation 0.95
    assert np.std(a) == pytest.approx(0.1 / np.sqrt(1 - 0.95**2), rel=0.25)
    sw = stepwise(0.5, hold=5)
    st = sw.init(2)
    b = [sw.sample(np.zeros(1), st, lb, ub) for _ in range(1)]
    vals = []
    for _ in range(20):
        x, st = sw.sample(np.zeros(1), st, lb, ub)
        vals.append(x[0])
    assert len(set(vals[:5])) == 1 and len(set(vals[:10])) == 2
    assert b  # sampling is pure: the state passed in is not advanced


def test_correlated_exploration_drives_an_agent():
    mpc, th = paper_linear_mpc()
    agent = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6),
                      exploration=ornstein_uhlenbeck(0.1))
    agent.reset(seed=0)
    agent.run(5)
    assert agent.counters.explored == 5


# ---------------------------------------------------------------------- replay


def test_prioritized_replay_prefers_large_td_errors():
    buf = ReplayBuffer(100, prioritized=True, alpha=1.0, beta=1.0, seed=0)
    for k in range(10):
        buf.add(np.zeros(1), np.zeros(1), 0.0, np.zeros(1), False, 10.0 if k == 3 else 0.1)
    idx, w = buf.sample(2000)
    assert np.mean(idx == 3) == pytest.approx(10 / (10 + 9 * 0.1), abs=0.03)
    assert w[idx == 3].max() == pytest.approx(w.min()) and w.max() == 1.0
    buf.update_priorities(np.array([3]), np.array([0.1]))
    idx, _ = buf.sample(2000)
    assert np.mean(idx == 3) == pytest.approx(0.1, abs=0.03)


def test_replay_in_batch_q_learning_and_resume():
    mpc, th = paper_linear_mpc()

    def agent():
        a = QLearning(PaperLinearSystem(), mpc.clone(), th, rules.sgd(1e-6),
                      update_strategy=10, replay=ReplayBuffer(50, prioritized=True, seed=1),
                      replay_samples=2, replay_start=5)
        a.reset(seed=4)
        return a

    full = agent()
    full.run(12)
    assert full.counters.replayed == 2 * (12 - 4)
    half = agent()
    half.run(6)
    state = pickle.loads(pickle.dumps(half.state_dict()))
    resumed = agent()
    resumed.load_state_dict(state)
    resumed.run(6)
    np.testing.assert_array_equal(resumed.theta_vector, full.theta_vector)


# ---------------------------------------------------------------------- evaluation


def test_monitor_records_episodes():
    env = Monitor(PaperLinearSystem(max_episode_steps=4), gamma=0.5)
    env.reset(seed=0)
    costs = []
    for k in range(6):
        if k == 4:
            env.reset()
        _, r, *_ = env.step(np.array([0.2]))
        costs.append(-r)
    env.reset()
    assert [e.length for e in env.episodes] == [4, 2]
    assert env.episodes[0].cost == pytest.approx(sum(costs[:4]))
    assert env.episodes[0].discounted_cost == pytest.approx(
        sum(0.5**k * c for k, c in enumerate(costs[:4])))


def test_evaluate_policy_pairs_the_noise_and_is_deterministic():
    p = double_integrator()
    env = p.make_env()
    a = evaluate_policy(p.scheme(), p.theta, env, episodes=2, seed=5)
    b = evaluate_policy(p.scheme(), p.theta, env, episodes=2, seed=5)
    assert a.cost == b.cost and a.steps == 2 * p.episode_steps
    plant = LinearSystemEnv(np.eye(2), np.ones((2, 1)))
    with pytest.raises(ParameterError, match="never truncates"):
        evaluate_policy(p.scheme(), p.theta, plant, episodes=1, seed=0)


def test_evaluate_rolls_back_to_the_best_theta_and_leaves_the_run_alone():
    p = double_integrator()
    plain = QLearning(p.make_env(), p.scheme(), p.theta, rules.sgd(3e-2))
    plain.reset(seed=7)
    hp = plain.run(60)
    agent = QLearning(p.make_env(), p.scheme(), p.theta, rules.sgd(3e-2))
    agent.reset(seed=7)
    ev = Evaluate(agent, every=20, episodes=1, seed=123)
    he = ev.run(60)
    np.testing.assert_array_equal(he.theta, hp.theta)  # evaluations do not touch the run
    costs = [r.cost for r in ev.results]
    assert len(costs) == 4 and ev.best.cost == min(costs)
    np.testing.assert_array_equal(agent.theta_vector, ev.best.theta)
    assert ev.plant_steps == 4 * p.episode_steps


def test_evaluate_checkpoint_continues_the_run():
    """Evaluate.state_dict/load_state_dict: a split run equals the uninterrupted one."""
    p = double_integrator()

    def make():
        agent = QLearning(p.make_env(), p.scheme(), p.theta, rules.sgd(3e-2))
        agent.reset(seed=7)
        return Evaluate(agent, every=10, episodes=1, seed=123, rollback=False)

    whole = make()
    hw = whole.run(40)
    first = make()
    first.run(20)
    state = pickle.loads(pickle.dumps(first.state_dict()))
    second = make()
    second.load_state_dict(state)
    h2 = second.run(20)
    np.testing.assert_array_equal(second.agent.theta_vector, whole.agent.theta_vector)
    np.testing.assert_array_equal(h2.theta[h2.n], hw.theta[hw.n])
    assert [r.step for r in second.results] == [r.step for r in whole.results] == [
        0, 10, 20, 30, 40]
    np.testing.assert_allclose([r.cost for r in second.results],
                               [r.cost for r in whole.results], rtol=1e-12)
    assert second.best.step == whole.best.step and second.plant_steps == whole.plant_steps
    with pytest.raises(ParameterError, match="checkpoint is for"):
        second.load_state_dict(first.agent.state_dict())


def test_evaluate_stops_early():
    p = double_integrator()
    agent = QLearning(p.make_env(), p.scheme(), p.theta, rules.sgd(1e-12))
    agent.reset(seed=7)
    ev = Evaluate(agent, every=5, episodes=1, seed=1, patience=2, min_delta=0.5)
    hist = ev.run(100)
    assert ev.stopped_early and hist.n == 10


def test_bayesian_optimisation_spends_its_budget():
    pytest.importorskip("optuna")
    from lqmpc.learning import bayesian_optimisation

    p = double_integrator()
    res = bayesian_optimisation(p.scheme(), p.theta, p.make_env(), budget=300, seed=3)
    assert res.trials == 5 and res.plant_steps == 300
    assert res.costs[0] == pytest.approx(evaluate_policy(p.scheme(), p.theta, p.make_env(),
                                                         episodes=1, seed=3).cost)
    assert res.cost == min(res.costs)


# ---------------------------------------------------------------------- suite


@pytest.mark.filterwarnings("ignore:.*(infinity|symmetric and normalized).*:UserWarning")
@pytest.mark.parametrize("name", list(SUITE))
def test_suite_problem_plant_and_oracle(name):
    p = SUITE[name]()
    env = p.make_env()
    check_env(env, skip_render_check=True)
    env2 = pickle.loads(pickle.dumps(env))
    x, _ = env.reset(seed=3)
    y, _ = env2.reset(seed=3)
    np.testing.assert_array_equal(x, y)
    assert p.theta.learnable == p.oracle.learnable
    # the oracle's model is the plant's (its offset b is the disturbance's mean)
    np.testing.assert_allclose(p.oracle.A, p.plant["A"])
    np.testing.assert_allclose(p.oracle.B, p.plant["B"])
    np.testing.assert_allclose(p.oracle.b, p.plant["noise"].mean)
    assert not np.allclose(p.theta.flatten(), p.oracle.flatten())
    # the MPC's stage cost is the plant's: ½zᵀH_l z + h_lᵀz at z = (x, u)
    u = np.full(p.mpc.nu, 0.1)
    z = np.concatenate([x, u])
    l_mpc = 0.5 * z @ p.theta.H_l @ z + p.theta.h_l @ z
    assert env.stage_cost(x, u) == pytest.approx(
        l_mpc + env.constraint_weight @ env.constraint_violation(x))
    sol = p.mpc.value(x, p.oracle)
    assert sol.success


def test_economic_cost_is_indefinite_and_spring_chain_coupling_is_a_box():
    p = SUITE["economic_storage"]()
    assert np.linalg.eigvalsh(p.theta.H_l).min() < -0.5
    c = SUITE["spring_chain"]()
    assert c.mpc.x_ub[2] == 0.15 and "z3 = p2 - p1" in c.notes


def test_default_agents_run_on_a_suite_problem():
    p = SUITE["cartpole"]()
    for agent, steps in ((QLearning(p.make_env(), p.scheme(), p.theta), 20),
                         (DPGActorCritic(p.make_env(), p.scheme(), p.theta), 250)):
        agent.reset(seed=0)  # the default DPG agent steps after each batch of 250 steps
        agent.run(steps)
        assert agent.counters.updates > 0 and np.isfinite(agent.theta_vector).all()


def test_env_pieces_validate():
    with pytest.raises(ParameterError):
        GaussianNoise([-1.0])
    with pytest.raises(ValueError):
        QuadraticCost([[1.0, 2.0], [0.0, 1.0]])
    assert QuadraticCost(np.eye(2), [1.0, 0.0], 2.0)(np.array([1.0]), np.array([2.0])) == 5.5


def test_normalised_compatible_critic_is_scale_free():
    """Costs ×100 and features ×10: the normalised critic's prediction moves by the same α·τ."""
    from lqmpc.learning import CompatibleCritic

    preds = []
    for c, f in ((1.0, 1.0), (100.0, 10.0)):
        critic = CompatibleCritic(0.1, features=lambda s, f=f: f * np.array([1.0, *s]),
                                  normalise=True)
        critic.reset(2, 2, 1)
        J = f * np.array([[1.0], [0.5]])
        s = np.array([0.3, -0.2])
        tau = critic.observe(s, np.array([0.2]), np.array([0.0]), J, c * 1.5, s, True, 0.9)
        psi = J @ np.array([0.2])
        phi = f * np.array([1.0, *s])
        preds.append((critic.w @ psi + critic.v @ phi) / c)
        assert tau == pytest.approx(c * 1.5)
    assert preds[0] == pytest.approx(0.15) and preds[1] == pytest.approx(0.15)
