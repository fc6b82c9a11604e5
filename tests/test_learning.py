"""Tests of lqmpc.learning: rules, exploration, agents, safeguards, the LSTD sign test."""

from __future__ import annotations

import numpy as np
import pytest

from lqmpc import DivergenceError, LinearMPC, ParameterError, Theta
from lqmpc.envs import LinearSystemEnv, PaperLinearSystem
from lqmpc.examples import mpcrl_linear_mpc, paper_linear_mpc
from lqmpc.experiments.serialize import from_data, to_data
from lqmpc.learning import (
    FLAG_FAILED_SOLVE,
    FLAG_FALLBACK,
    FLAG_REPLACED,
    FLAG_UPDATED,
    DPGActorCritic,
    QLearning,
    epsilon_greedy,
    fd_q_hessian,
    gaussian,
    lstd_q_learning,
    no_exploration,
    rules,
)
from lqmpc.lqr import dlqr

# ---------------------------------------------------------------------- rules


def test_sgd_is_the_paper_update():
    """θ ← θ + α τ ∇Q (eq:Qlearning:OnPolicy:Update) from the TD-loss gradient −τ∇Q."""
    rule = rules.sgd(0.5)
    p = np.array([1.0, 2.0])
    st = rule.init(p)
    g = np.array([0.2, -1.0])
    step, st = rule.update(rules.td_gradient(3.0, g), st, p)
    np.testing.assert_allclose(step, 0.5 * 3.0 * g)
    assert st.count == 1


def test_sgd_schedule_and_bad_rate():
    rule = rules.sgd(lambda k: 1.0 / (k + 1))
    st = rule.init(np.zeros(1))
    s1, st = rule.update(np.ones(1), st)
    s2, st = rule.update(np.ones(1), st)
    np.testing.assert_allclose([s1[0], s2[0]], [-1.0, -0.5])
    with pytest.raises(ParameterError, match="learning_rate"):
        rules.sgd(-1.0)


def test_newton_rank_one_is_normalised_td_step():
    """With H = ∇Q∇Qᵀ the regularised Newton step is α τ ∇Q / (‖∇Q‖² + shift)."""
    g = np.array([0.3, -2.0, 1.0])
    tau = 0.7
    rule = rules.newton(0.05)
    st = rule.init(np.zeros(3))
    step, st = rule.update(rules.td_gradient(tau, g), st, np.zeros(3), rules.td_hessian(tau, g))
    shift = st.shift
    assert 1e-3 <= shift < 2e-3
    np.testing.assert_allclose(step, 0.05 * tau * g / (g @ g + shift), rtol=1e-10)


def test_newton_needs_hessian_and_averages():
    rule = rules.newton(1.0, averaging=0.5)
    st = rule.init(np.zeros(2))
    with pytest.raises(ParameterError, match="Hessian"):
        rule.update(np.ones(2), st, np.zeros(2))
    H = np.diag([2.0, 4.0])
    s1, st = rule.update(np.ones(2), st, np.zeros(2), H)
    np.testing.assert_allclose(s1, -np.ones(2) / np.diag(H))  # bias-corrected: H itself
    s2, st = rule.update(np.ones(2), st, np.zeros(2), 3 * H)
    np.testing.assert_allclose(st.hessian, 0.25 * H + 0.5 * 3 * H)
    # bias-corrected weighted mean of H and 3H: (0.25 H + 1.5 H) / 0.75
    np.testing.assert_allclose(s2, -np.ones(2) / np.diag(H * 1.75 / 0.75))


def test_regularised_cholesky_pd_and_indefinite():
    L, tau = rules.regularised_cholesky(np.diag([1.0, 2.0]))
    assert tau == 0.0
    np.testing.assert_allclose(L @ L.T, np.diag([1.0, 2.0]))
    H = np.array([[1.0, 0.0], [0.0, -3.0]])
    L, tau = rules.regularised_cholesky(H)
    assert tau > 3.0
    assert np.all(np.linalg.eigvalsh(L @ L.T) > 0)
    with pytest.raises(ParameterError):
        rules.regularised_cholesky(np.array([[np.nan]]))


def test_clipping_and_box_projection():
    p = np.array([0.0, 0.9])
    rule = rules.chain(rules.clip(0.5), rules.project_box([-1.0, -1.0], [1.0, 1.0]))
    st = rule.init(p)
    step, _ = rule.update(np.array([2.0, 0.3]), st, p)
    np.testing.assert_allclose(p + step, [0.5, 1.0])
    rule = rules.clip_by_norm(1.0)
    step, _ = rule.update(np.array([3.0, 4.0]), rule.init(p), p)
    np.testing.assert_allclose(step, [0.6, 0.8])


def test_project_spd_keeps_hessians_positive_definite():
    th = Theta.create(1, 1, H_l=np.eye(2), learnable=("V0", "H_l"))
    p = th.flatten()
    rule = rules.chain(rules.sgd(1.0), rules.project_spd(th, min_eigenvalue=1e-3))
    st = rule.init(p)
    g = np.zeros(p.size)
    g[1:] = np.array([[3.0, 0.0], [0.0, 0.0]]).ravel()  # step −3 on H_l[0,0]
    step, _ = rule.update(g, st, p)
    H = th.unflatten(p + step).H_l
    assert np.linalg.eigvalsh(H).min() >= 1e-3 - 1e-12
    assert H[1, 1] == pytest.approx(1.0)


def test_skip_nonfinite_counts():
    rule = rules.chain(rules.sgd(1.0), rules.skip_nonfinite())
    st = rule.init(np.zeros(2))
    step, st = rule.update(np.array([np.nan, 1.0]), st, np.zeros(2))
    assert np.all(step == 0) and st[1].skipped == 1


# ---------------------------------------------------------------------- exploration


def test_epsilon_greedy_saturates_and_explores_at_rate():
    ex = epsilon_greedy(0.1, scale=5.0)
    st = ex.init(3)
    lb, ub = np.array([-1.0]), np.array([1.0])
    acts = []
    for _ in range(2000):
        a, st = ex.sample(np.array([0.2]), st, lb, ub)
        acts.append(a[0])
    acts = np.array(acts)
    assert np.all((acts >= -1) & (acts <= 1))
    assert 140 < st.moves < 260  # 10 % of 2000 = 200, ±4σ
    assert np.mean(acts == 0.2) > 0.85
    a, _ = no_exploration().sample(np.array([1.5]), no_exploration().init(0), lb, ub)
    assert a[0] == 1.0


# ---------------------------------------------------------------------- LSTD sign test


def _lqr_problem(horizon=2, gamma=0.9, sigma=0.1):
    """Two-state LQR with the true model in the MPC; θ* = (V0*, H_Vf* = 2P) is known."""
    A = np.array([[1.0, 0.2], [0.0, 0.9]])
    B = np.array([[0.0], [0.5]])
    Qc, Rc = np.eye(2), 0.5 * np.eye(1)
    sol = dlqr(A, B, Qc, Rc, gamma=gamma)
    P = np.asarray(sol.S)
    cov = np.diag([sigma**2, sigma**2])
    V0_star = gamma * np.trace(P @ cov) / (1.0 - gamma)

    def noise(rng):
        return sigma * rng.standard_normal(2)

    env = LinearSystemEnv(A, B, noise=noise, stage_cost=(Qc, Rc), x0=[1.0, -1.0])
    # loose, never active state bounds: DAQP's Model.update fails on an MPC without general
    # constraint rows (reported; see the learning notes)
    mpc = LinearMPC(2, 1, horizon, gamma=gamma, x_lb=[-1e3, -1e3], x_ub=[1e3, 1e3], w=1.0)
    H_l = 2 * np.block([[Qc, np.zeros((2, 1))], [np.zeros((1, 2)), Rc]])
    return env, mpc, A, B, H_l, P, V0_star


def test_td_hessian_sign_matches_finite_differences_of_the_loss():
    """H = ∇Q∇Qᵀ − τ∇²Q is the Hessian of ½τ² (target fixed); the + sign is wrong."""
    env, mpc, A, B, H_l, P, _ = _lqr_problem(horizon=2)
    th = Theta.create(2, 1, A=A, B=B, H_l=H_l, H_Vf=1.3 * P, V0=0.2,
                      learnable=("V0", "H_Vf"))
    s, a, target = np.array([0.8, -0.5]), np.array([0.3]), 5.0
    q = mpc.action_value(s, a, th)
    tau = target - q.value
    g = mpc.grad_theta(q).flatten()
    hq = fd_q_hessian(mpc, q)
    assert np.abs(hq).max() > 1e-3  # Q is not affine in H_Vf for N = 2 (u1 is optimised)

    def loss(vec):
        return 0.5 * (target - mpc.action_value(s, a, th.unflatten(vec), warm=False).value) ** 2

    vec, h = th.flatten(), 1e-4
    n = vec.size
    Hfd = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            ei, ej = np.eye(n)[i] * h, np.eye(n)[j] * h
            Hfd[i, j] = (loss(vec + ei + ej) - loss(vec + ei - ej) - loss(vec - ei + ej)
                         + loss(vec - ei - ej)) / (4 * h * h)
    H = rules.td_hessian(tau, g, hq)
    np.testing.assert_allclose(H, Hfd, atol=2e-5 * np.abs(Hfd).max() + 1e-6)
    wrong = np.outer(g, g) + tau * hq
    assert np.abs(wrong - Hfd).max() > 100 * np.abs(H - Hfd).max()


def test_lstd_converges_to_the_known_lqr_optimum():
    """Second-order Q-learning on an LQR case recovers θ* = (V0*, H_Vf* = 2P).

    Scalar plant x+ = 0.9x + u + e, e ~ N(0, 0.3²), L = x² + ½u², γ = 0.5, the true model in
    a one-step MPC: with Vf = ½·(2P)x² the MPC is exact, so Vθ*(s) = Ps² + V0* with
    V0* = γPσ²/(1 − γ) (P from lqmpc.lqr.dlqr), a TD fixed point with zero error. Started
    50 % off in H_Vf and +0.9 off in V0, the Polyak average of θ over the last 1000 of 2000
    steps is within 6 % (H_Vf) and 0.08 (V0) of θ*; the seeds 0..4 give ≤ 3.3 % and ≤ 0.04.
    """
    gamma, sigma = 0.5, 0.3
    A, B, Qc, Rc = np.array([[0.9]]), np.array([[1.0]]), np.eye(1), 0.5 * np.eye(1)
    P = float(np.asarray(dlqr(A, B, Qc, Rc, gamma=gamma).S)[0, 0])
    V0_star = gamma * P * sigma**2 / (1 - gamma)
    env = LinearSystemEnv(
        A, B, noise=lambda r: sigma * r.standard_normal(1), stage_cost=(Qc, Rc),
        x0=lambda r: r.uniform(-2, 2, 1), max_episode_steps=10,
    )
    mpc = LinearMPC(1, 1, 1, gamma=gamma, x_lb=[-1e3], x_ub=[1e3], w=1.0)
    th = Theta.create(1, 1, A=A, B=B, H_l=2 * np.diag([1.0, 0.5]), H_Vf=[[0.5 * P]], V0=1.0,
                      learnable=("V0", "H_Vf"))
    agent = lstd_q_learning(
        env, mpc, th, learning_rate=lambda k: 0.2 / (1 + k / 200), exploration=gaussian(1.0),
        extra_rules=(rules.project_spd(th, min_eigenvalue=0.1),),
    )
    agent.reset(seed=0)
    hist = agent.run(2000)
    V0, H = hist.theta[1000:].mean(axis=0)
    assert H == pytest.approx(2 * P, rel=0.06)
    assert V0 == pytest.approx(V0_star, abs=0.08)


# ---------------------------------------------------------------------- agents


#: Thresholds on (closed-loop cost with the learned θ) / (with the initial θ), both frozen and
#: greedy on the same 400-step noise realisation (seed 11). Measured when written: q 0.29,
#: batch 0.25, lstd 0.08, dpg 0.13; the thresholds leave room for solver-level differences
#: (the runs are chaotic in the details) while still demanding a large improvement.
RATIO = {"q": 0.6, "batch": 0.6, "lstd": 0.3, "dpg": 0.4}


def _closed_loop_cost(mpc, theta, seed, steps, cost="paper"):
    env = PaperLinearSystem(cost=cost)
    s, _ = env.reset(seed=seed)
    total = np.empty(steps)
    for k in range(steps):
        s, _, _, _, info = env.step(mpc.policy(s, theta))
        total[k] = info["cost"]
    return float(total.mean())


def _improvement(mpc, theta0, theta1, cost="paper", seed=11, steps=400):
    """Closed-loop cost of the learned θ over that of the initial θ, same noise, frozen."""
    return (_closed_loop_cost(mpc, theta1, seed, steps, cost)
            / _closed_loop_cost(mpc, theta0, seed, steps, cost))


def test_q_learning_on_policy_improves_closed_loop_cost():
    """eq:Qlearning:OnPolicy, α = 1e-6 (paper): the last quarter costs less than the fixed MPC."""
    mpc, th = paper_linear_mpc()
    agent = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6))
    agent.reset(seed=1)
    hist = agent.run(1200)
    assert agent.counters.updates == 1200
    assert np.all(np.isfinite(hist.theta))
    assert _improvement(mpc, th, agent.theta) < RATIO["q"]


def test_lstd_q_learning_improves_closed_loop_cost_mpcrl_preset():
    mpc, th = mpcrl_linear_mpc()
    agent = lstd_q_learning(PaperLinearSystem(cost="mpcrl"), mpc, th, learning_rate=5e-2)
    agent.reset(seed=228341314)
    agent.run(1500)
    assert _improvement(mpc, th, agent.theta, cost="mpcrl") < RATIO["lstd"]


def test_batch_q_learning_keeps_behaviour_fixed_between_replacements():
    mpc, th = paper_linear_mpc()
    mpc_b, _ = paper_linear_mpc()
    agent = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6), policy_update_every=50,
                      behaviour_mpc=mpc_b)
    agent.reset(seed=2)
    b0 = agent.behaviour_theta.flatten()
    agent.run(49)
    np.testing.assert_array_equal(agent.behaviour_theta.flatten(), b0)
    assert not np.array_equal(agent.theta.flatten(), b0)
    hist = agent.run(1)
    assert hist.flags[0] & FLAG_REPLACED
    np.testing.assert_array_equal(agent.behaviour_theta.flatten(), agent.theta.flatten())
    assert agent.counters.replacements == 1


def test_batch_q_learning_improves_closed_loop_cost():
    mpc, th = paper_linear_mpc()
    mpc_b, _ = paper_linear_mpc()
    agent = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6), policy_update_every=200,
                      behaviour_mpc=mpc_b)
    agent.reset(seed=1)
    agent.run(1200)
    assert agent.counters.replacements == 6
    assert _improvement(mpc, th, agent.theta) < RATIO["batch"]


def test_dpg_improves_closed_loop_cost():
    """eq:PiGrad: DPG lowers the closed-loop cost on most seeds (the median of five).

    Over 800 steps the run is chaotic: with ``sgd(1e-4)`` 10 of seeds 1–12 improve (ratio
    0.06–0.31) and two end ≈ 8× worse (the learned x̲ relaxed to ≈ −0.3); one seed alone
    flips with the last bits of the QP solver's answer, so the claim is over five seeds.
    """
    ratios = []
    for seed in range(1, 6):
        mpc, th = paper_linear_mpc(learnable=("x_lb", "f"))
        agent = DPGActorCritic(PaperLinearSystem(), mpc, th, rules.sgd(1e-4),
                               critic_learning_rate=1e-2, exploration=gaussian(0.1),
                               actor_delay=100)
        agent.reset(seed=seed)
        agent.run(800)
        ratios.append(_improvement(mpc, th, agent.theta))
    assert sum(r < 1 for r in ratios) >= 3, ratios
    assert np.median(ratios) < RATIO["dpg"], ratios


def test_same_seed_same_history():
    def run():
        mpc, th = paper_linear_mpc()
        agent = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6),
                          exploration=epsilon_greedy(0.2, 0.3))
        agent.reset(seed=5)
        return agent.run(60)

    h1, h2 = run(), run()
    for k in ("states", "actions", "costs", "td_errors", "theta", "flags"):
        np.testing.assert_array_equal(getattr(h1, k), getattr(h2, k))


@pytest.mark.parametrize("algorithm", ["q", "batch", "lstd", "dpg"])
def test_checkpoint_resume_reproduces_the_theta_trajectory(algorithm):
    def make():
        if algorithm == "dpg":
            mpc, th = paper_linear_mpc(learnable=("x_lb", "f"))
            return DPGActorCritic(PaperLinearSystem(), mpc, th, rules.sgd(1e-3))
        mpc, th = paper_linear_mpc()
        if algorithm == "lstd":
            return lstd_q_learning(PaperLinearSystem(), mpc, th,
                                   exploration=epsilon_greedy(0.3, 0.2))
        if algorithm == "batch":
            return QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6),
                             policy_update_every=7, behaviour_mpc=paper_linear_mpc()[0])
        return QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6))

    full = make()
    full.reset(seed=3)
    h_full = full.run(40)

    first = make()
    first.reset(seed=3)
    h = first.run(17)
    blob = to_data(first.state_dict())
    resumed = make()  # a fresh process would build the same objects
    resumed.load_state_dict(from_data(*blob))
    h = resumed.run(23, history=h)
    np.testing.assert_array_equal(h.theta, h_full.theta)
    np.testing.assert_array_equal(h.costs, h_full.costs)
    assert resumed.counters == full.counters


def test_an_in_memory_checkpoint_restores_after_the_agent_ran_on():
    """``state_dict()`` copies the exploration's generator: running on does not consume it."""
    def make():
        mpc, th = paper_linear_mpc()
        return QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6),
                         exploration=epsilon_greedy(0.3, 0.2), backend="python")

    full = make()
    full.reset(seed=4)
    h_full = full.run(40)
    agent = make()
    agent.reset(seed=4)
    h = agent.run(15)
    state = agent.state_dict()  # kept in memory, not pickled
    agent.run(10)  # the agent goes on (and draws from its generator)
    agent.load_state_dict(state)
    h = agent.run(25, history=h)
    np.testing.assert_array_equal(h.theta, h_full.theta)
    np.testing.assert_array_equal(h.actions, h_full.actions)


def test_failed_solves_are_skipped_and_counted(monkeypatch):
    mpc, th = paper_linear_mpc()
    agent = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6))
    agent.reset(seed=0)
    real = mpc.action_value
    calls = {"n": 0}

    def flaky(s, a, theta, **kw):
        calls["n"] += 1
        sol = real(s, a, theta, **kw)
        if calls["n"] % 3 == 0:
            return mpc._failed("Q", sol.s, sol.a, theta, "failed", "injected failure")
        return sol

    monkeypatch.setattr(mpc, "action_value", flaky)
    hist = agent.run(9)
    assert agent.counters.failed_solves == 3
    assert agent.counters.skipped_updates == 3
    assert agent.counters.updates == 6
    assert np.count_nonzero(hist.flags & FLAG_FAILED_SOLVE) == 3
    assert np.count_nonzero(hist.flags & FLAG_UPDATED) == 6
    assert np.all(np.isfinite(hist.theta))


def test_divergence_stops_with_last_good_theta():
    mpc, th = paper_linear_mpc()
    agent = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e3), max_abs_theta=1e3)
    agent.reset(seed=0)
    with pytest.raises(DivergenceError, match="diverged"):
        agent.run(50)
    assert np.all(np.isfinite(agent.theta_vector))
    assert np.max(np.abs(agent.theta_vector)) <= 1e3


def test_policy_fallback_when_v_solve_fails(monkeypatch):
    mpc, th = paper_linear_mpc()
    agent = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-6))
    agent.reset(seed=0)
    agent.run(2)
    plan = np.array(agent._plan.u)
    real = mpc.value

    def broken(s, theta, **kw):
        sol = real(s, theta, **kw)
        return mpc._failed("V", sol.s, None, theta, "failed", "injected")

    monkeypatch.setattr(mpc, "value", broken)
    agent.run(1)
    np.testing.assert_allclose(agent._action, np.clip(plan[1], -1, 1))
    assert agent.counters.fallback_actions == 0  # planned, not applied yet
    hist = agent.run(1)  # applies it (and plans the next fallback from the same plan)
    assert agent.counters.fallback_actions == 1
    assert hist.flags[0] & FLAG_FALLBACK
    np.testing.assert_allclose(hist.actions[0], np.clip(plan[1], -1, 1))
    np.testing.assert_allclose(agent._action, np.clip(plan[2], -1, 1))


def test_dpg_counts_only_due_actor_steps_as_skipped():
    """Steps between two actor updates are not "skipped updates"; a due step not taken is."""
    from lqmpc.learning import UpdateStrategy
    from lqmpc.learning.history import FLAG_SKIPPED

    mpc, th = paper_linear_mpc()
    agent = DPGActorCritic(PaperLinearSystem(), mpc, th, rules.sgd(1e-7),
                           update_strategy=UpdateStrategy(5))
    agent.reset(seed=2)
    hist = agent.run(20)
    due = agent.counters.updates + agent.counters.skipped_updates
    assert due == 4  # steps 5, 10, 15, 20
    assert np.count_nonzero(hist.flags & FLAG_SKIPPED) == agent.counters.skipped_updates
    assert np.count_nonzero(hist.flags & FLAG_UPDATED) == agent.counters.updates
