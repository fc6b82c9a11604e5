"""Tests of the scenario-tree MPC (lqmpc.tree).

References are independent of the tree code where possible: the nominal LinearMPC (one
scenario, or identical scenarios), the other QP form, central finite differences of the
value and of the policy, and the closed loop on the paper's plant.
"""

from __future__ import annotations

import numpy as np
import pytest

from lqmpc import DifferentiationError, DimensionError, OptionError, ParameterError, Theta
from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import PAPER_LEARNABLE, paper_linear_mpc, paper_tree_mpc
from lqmpc.learning import DPGActorCritic, QLearning, rules
from lqmpc.learning.exploration import epsilon_greedy
from lqmpc.tree import (
    TreeMPC,
    TreeStructured,
    TreeTheta,
    softmax,
)

#: Every field whose gradient the tests check (model offsets of the tree included).
FULL = (*PAPER_LEARNABLE, "logits", "dA", "dB", "db")
#: States away from the kinks of Vθ (no weakly active constraint at the default θ).
STATES = ([0.3, -0.2], [0.02, -0.4], [0.1, 0.8])
FORMS = ("condensed", "sparse")


def _tree(form="condensed", slacks="per_scenario", robust_horizon=1, W=(0.5, 0.3, 0.2),
          learnable=FULL, **kw):
    mpc, th = paper_tree_mpc(form=form, slacks=slacks, robust_horizon=robust_horizon,
                             learnable=learnable, constrain_x0=False,
                             constrain_terminal=True, **kw)
    return mpc, th.replace(W=W)


def _fd(fun, vec, h=1e-6):
    out = []
    for j in range(vec.size):
        e = vec.copy()
        e[j] += h
        fp = np.asarray(fun(e), dtype=float)
        e[j] -= 2 * h
        fm = np.asarray(fun(e), dtype=float)
        out.append((fp - fm) / (2 * h))
    return np.array(out)


# ---------------------------------------------------------------------- reduction


@pytest.mark.parametrize("form", FORMS)
def test_one_scenario_reduces_exactly_to_linear_mpc(form):
    mpc, th = paper_linear_mpc(form=form)
    tree = TreeMPC.from_mpc(mpc, n_scenarios=1, form=form)
    tth = TreeTheta.from_theta(th, W=[1.0], learnable=(*th.learnable, "logits"))
    assert tth.W.tolist() == [1.0]
    for s in ([0.0, 0.15], [0.3, -0.2], [-0.05, 0.5]):
        a, b = mpc.value(s, th), tree.value(s, tth)
        # the tree QP is the nominal one number for number: identical results
        assert b.success and a.value == b.value
        np.testing.assert_array_equal(a.u0, b.u0)
        ga = mpc.grad_theta(a, allow_subgradient=True)
        gb = tree.grad_theta(b, allow_subgradient=True)
        # same numbers; LinearMPC's condensed gradient is a compiled kernel whose summation
        # order differs from the structured one, hence rounding-level (not bitwise) equality
        np.testing.assert_allclose(ga.flatten(), gb.flatten()[:-1], rtol=1e-13, atol=1e-15)
        assert gb["logits"].tolist() == [0.0]  # one scenario: W ≡ 1
        np.testing.assert_array_equal(a.x, b.x)
        qa, qb = mpc.action_value(s, [0.3], th), tree.action_value(s, [0.3], tth)
        assert qa.value == qb.value
        np.testing.assert_allclose(
            mpc.grad_theta(qa, allow_subgradient=True).flatten(),
            tree.grad_theta(qb, allow_subgradient=True).flatten()[:-1], rtol=1e-13, atol=1e-15,
        )


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("robust_horizon", [1, 4])
def test_identical_scenarios_equal_nominal(form, robust_horizon):
    """N_s copies of the nominal model, any W: the tree's optimum is the nominal one."""
    mpc, th = paper_linear_mpc(form="condensed", constrain_x0=False, constrain_terminal=True)
    tree = TreeMPC.from_mpc(mpc, n_scenarios=3, robust_horizon=robust_horizon, form=form)
    tth = TreeTheta.from_theta(th, W=[0.6, 0.3, 0.1])
    for s in STATES:
        a, b = mpc.value(s, th), tree.value(s, tth)
        assert b.success
        assert b.value == pytest.approx(a.value, rel=1e-9, abs=1e-10)
        np.testing.assert_allclose(b.u0, a.u0, atol=1e-8)
        np.testing.assert_allclose(b.primal_dual.stack("x"), np.broadcast_to(a.x, (3, 11, 2)),
                                   atol=1e-7)
        # identical scenarios duplicate every active constraint (LICQ fails, the split of
        # the multipliers is not unique), but their sum, hence ∇θ of the shared fields, is
        gb = tree.grad_theta(b, allow_subgradient=True)
        np.testing.assert_allclose(gb.base.flatten(), mpc.grad_theta(a).flatten(),
                                   rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------------- forms agree


@pytest.mark.parametrize("slacks", ["per_scenario", "shared"])
@pytest.mark.parametrize("robust_horizon", [1, 3])
def test_sparse_and_condensed_agree(slacks, robust_horizon):
    mc, th = _tree("condensed", slacks, robust_horizon)
    ms, _ = _tree("sparse", slacks, robust_horizon)
    assert ms.solver == "osqp" and mc.solver == "daqp"
    for s in STATES:
        a, b = mc.value(s, th), ms.value(s, th)
        assert a.success and b.success
        assert b.value == pytest.approx(a.value, rel=1e-9, abs=1e-10)
        np.testing.assert_allclose(b.u0, a.u0, atol=1e-8)
        np.testing.assert_allclose(mc.grad_theta(a).flatten(), ms.grad_theta(b).flatten(),
                                   rtol=1e-7, atol=1e-8)
        np.testing.assert_allclose(a.primal_dual.stack("chi"), b.primal_dual.stack("chi"),
                                   atol=1e-7)
        # the value is the expectation of the scenario costs
        assert th.W @ mc.scenario_costs(a) == pytest.approx(a.value, rel=1e-12, abs=1e-12)
        qa, qb = mc.action_value(s, [-0.4], th), ms.action_value(s, [-0.4], th)
        assert qb.value == pytest.approx(qa.value, rel=1e-9, abs=1e-10)


def test_shared_inputs_and_slacks():
    mpc, th = _tree("sparse", "shared", robust_horizon=3)
    sol = mpc.value([0.02, -0.4], th)
    pd = sol.primal_dual
    assert isinstance(pd, TreeStructured)
    us = pd.stack("u")
    np.testing.assert_allclose(us[:, :3], np.broadcast_to(us[0, :3], us[:, :3].shape))
    assert not np.allclose(us[0, 3:], us[1, 3:])  # the tails differ between scenarios
    sig = pd.stack("sigma")
    np.testing.assert_allclose(sig, np.broadcast_to(sig[0], sig.shape))
    assert sol.u.shape == (10, 1) and sol.x.shape == (11, 2)
    np.testing.assert_allclose(sol.u, np.tensordot(th.W, us, axes=1))


def test_osqp_fixed_pattern_across_theta_updates():
    mpc, th = _tree("sparse")
    ref, _ = _tree("condensed")
    for k, W in enumerate(([0.5, 0.3, 0.2], [0.1, 0.1, 0.8], [0.98, 0.01, 0.01])):
        th_k = th.replace(W=W, b=[0.01 * k, 0.0])
        for s in STATES:
            a, b = ref.value(s, th_k), mpc.value(s, th_k)  # warm-started value updates
            assert b.value == pytest.approx(a.value, rel=1e-9, abs=1e-10)


# ---------------------------------------------------------------------- gradients


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("slacks", ["per_scenario", "shared"])
def test_gradients_match_finite_differences(form, slacks):
    mpc, th = _tree(form, slacks, robust_horizon=2)
    vec = th.flatten()
    for s in STATES[:2]:
        sol = mpc.value(s, th)
        assert sol.n_weakly_active == 0
        g = mpc.grad_theta(sol).flatten()
        fd = _fd(lambda v, s=s: mpc.value(s, th.unflatten(v), warm=False).value, vec)
        # central differences of a piecewise-quadratic value: O(h²)=0 on a fixed active set;
        # 1e-6 covers the rounding of (V(θ+h) − V(θ−h))/2h at h = 1e-6
        np.testing.assert_allclose(g, fd, atol=1e-6 * (1 + np.abs(fd).max()))
        q = mpc.action_value(s, [0.2], th)
        gq = mpc.grad_theta(q).flatten()
        fq = _fd(lambda v, s=s: mpc.action_value(s, [0.2], th.unflatten(v), warm=False).value,
                 vec)
        np.testing.assert_allclose(gq, fq, atol=1e-6 * (1 + np.abs(fq).max()))


def test_logit_gradient_is_softmax_projected_and_updates_stay_on_simplex():
    mpc, th = _tree("condensed", learnable=("logits",))
    sol = mpc.value(STATES[0], th)
    g = mpc.grad_theta(sol)
    J = mpc.scenario_costs(sol)
    W = th.W
    np.testing.assert_allclose(g["logits"], W * (J - W @ J), rtol=1e-12)
    assert abs(g["logits"].sum()) < 1e-12
    th2 = th.unflatten(th.flatten() - 10.0 * g.flatten())
    assert np.all(th2.W > 0) and th2.W.sum() == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("form", FORMS)
def test_policy_sensitivity_matches_finite_differences(form):
    mpc, th = _tree(form, robust_horizon=2)
    vec = th.flatten()
    for s in (STATES[0], STATES[2]):
        sol = mpc.value(s, th)
        S = mpc.policy_sensitivity(s, th, solution=sol)
        assert S.shape == (th.n_learnable, 1)
        fd = _fd(lambda v, s=s: mpc.value(s, th.unflatten(v), warm=False).u0, vec)
        assert np.abs(fd).max() > 1.0  # the policy does depend on θ here
        np.testing.assert_allclose(S, fd, atol=1e-6 * (1 + np.abs(fd).max()))


def test_policy_sensitivity_jacobian_cache_follows_theta_and_learnable():
    """The per-θ data Jacobian is reused across states, not across learnable sets or θ."""
    mpc, th = _tree(robust_horizon=2)
    sub = th.replace(learnable=["f", "b"])
    moved = th.replace(f=th.values["f"] + 0.01)
    for s in STATES[:2]:
        for theta in (th, sub, moved, th):
            fresh, _ = _tree(robust_horizon=2)
            np.testing.assert_allclose(mpc.policy_sensitivity(s, theta),
                                       fresh.policy_sensitivity(s, theta), atol=1e-9)
    assert mpc.policy_sensitivity(STATES[0], sub).shape == (sub.n_learnable, 1)


def test_refuses_to_differentiate_failed_or_q_solutions():
    mpc, th = _tree()
    bad = mpc.action_value(STATES[0], [2.0], th)  # outside the hard input bounds
    assert bad.status == "infeasible" and not bad.success
    with pytest.raises(DifferentiationError, match="failed solve"):
        mpc.grad_theta(bad)
    q = mpc.action_value(STATES[0], [0.1], th)
    with pytest.raises(DifferentiationError, match="kind 'V'"):
        mpc.policy_sensitivity(STATES[0], th, solution=q)


# ---------------------------------------------------------------------- θ


def test_tree_theta_flatten_roundtrip_and_dict():
    _, th = _tree()
    v = th.flatten()
    assert v.size == th.n_learnable == len(th.labels())
    labels = th.labels()
    i = labels.index("logits[0]")
    assert labels[i : i + 4] == ["logits[0]", "logits[1]", "logits[2]", "dA[0,0,0]"]
    th2 = th.unflatten(v)
    assert isinstance(th2, TreeTheta) and th2.allclose(th)
    th3 = TreeTheta.from_dict(th.to_dict())
    assert th3.allclose(th, rtol=0) and th3.learnable == th.learnable
    np.testing.assert_allclose(th.W, [0.5, 0.3, 0.2])
    A1, B1, b1 = th.scenario_model(0)
    np.testing.assert_array_equal(b1, th.b + [-0.1, 0.0])
    assert softmax([0.0, np.log(3.0)]).tolist() == pytest.approx([0.25, 0.75])


# ---------------------------------------------------------------------- bad input


def test_bad_probabilities_name_the_argument():
    with pytest.raises(DimensionError, match=r"W must have length 3"):
        paper_tree_mpc(W=[0.5, 0.5])
    with pytest.raises(ParameterError, match=r"W must be ≥ 0; got W\[1\] = -0.2"):
        TreeTheta.create(2, 1, W=[1.2, -0.2])
    with pytest.raises(ParameterError, match="W must sum to 1"):
        TreeTheta.create(2, 1, W=[0.5, 0.4])
    with pytest.raises(ParameterError, match=r"W\[0\] = 0"):
        TreeTheta.create(2, 1, W=[0.0, 1.0])
    with pytest.raises(ParameterError, match="W or logits, not both"):
        TreeTheta.create(2, 1, W=[0.5, 0.5], logits=[0.0, 0.0])
    with pytest.raises(ParameterError, match="finite"):
        TreeTheta.create(2, 1, W=[np.nan, 0.5])
    _, th = _tree()
    with pytest.raises(DimensionError, match="W must have length 3"):
        th.replace(W=[1.0])


def test_bad_shapes_name_the_argument():
    with pytest.raises(DimensionError, match=r"dA must have shape \(2, 2, 2\)"):
        TreeTheta.create(2, 1, n_scenarios=2, dA=np.zeros((2, 2)))
    with pytest.raises(DimensionError, match=r"db has 3 scenario\(s\).*n_scenarios says 2"):
        TreeTheta.create(2, 1, n_scenarios=2, db=np.zeros((3, 2)))
    with pytest.raises(DimensionError, match=r"dB has 1 scenario\(s\).*W says 2"):
        TreeTheta.create(2, 1, W=[0.5, 0.5], dB=np.zeros((1, 2, 1)))
    with pytest.raises(DimensionError, match=r"θ field A must have shape"):
        TreeTheta.create(2, 1, n_scenarios=2, A=np.eye(3))
    with pytest.raises(ParameterError, match="give n_scenarios"):
        TreeTheta.create(2, 1)
    with pytest.raises(ParameterError, match="unknown θ field"):
        TreeTheta.create(2, 1, n_scenarios=1, learnable=("W",))
    mpc, th = _tree()
    with pytest.raises(DimensionError, match="theta has 2 scenario"):
        mpc.value([0.0, 0.0], TreeTheta.from_theta(th.base, W=[0.5, 0.5]))
    with pytest.raises(ParameterError, match="TreeTheta"):
        mpc.value([0.0, 0.0], th.base)
    assert isinstance(th.base, Theta) and not isinstance(th.base, TreeTheta)
    with pytest.raises(DimensionError, match="s must have length 2"):
        mpc.value([0.0, 0.0, 0.0], th)


def test_bad_scheme_options():
    with pytest.raises(ParameterError, match="robust_horizon"):
        TreeMPC(2, 1, 5, n_scenarios=2, robust_horizon=6)
    with pytest.raises(ParameterError, match="n_scenarios"):
        TreeMPC(2, 1, 5, n_scenarios=0)
    with pytest.raises(OptionError, match="slacks"):
        TreeMPC(2, 1, 5, n_scenarios=2, slacks="worst")
    with pytest.raises(OptionError, match="prestabilize"):
        TreeMPC(2, 1, 5, n_scenarios=2, form="condensed", prestabilize=True)


# ---------------------------------------------------------------------- learning


def test_drop_in_for_the_learning_agents():
    mpc, th = paper_tree_mpc(constrain_x0=False, constrain_terminal=True)
    agent = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-4), second_order=True)
    agent.reset(seed=0)
    hist = agent.run(20)
    assert agent.counters.updates == 20 and isinstance(agent.theta, TreeTheta)
    assert hist.theta.shape == (21, th.n_learnable)
    state = agent.state_dict()
    agent.run(5)
    again = QLearning(PaperLinearSystem(), mpc, th, rules.sgd(1e-4), second_order=True)
    again.reset(seed=0)
    again.load_state_dict(state)
    again.run(5)
    np.testing.assert_array_equal(again.theta_vector, agent.theta_vector)
    dpg = DPGActorCritic(PaperLinearSystem(), mpc, th, rules.sgd(1e-5))
    dpg.reset(seed=0)
    dpg.run(10)
    assert dpg.counters.updates > 0


def _rollout(mpc, theta, seed, steps):
    env = PaperLinearSystem()
    s, _ = env.reset(seed=seed)
    cost, viol = 0.0, 0
    for _ in range(steps):
        s, _, _, _, info = env.step(mpc.policy(s, theta))
        cost += info["cost"]
        viol += bool(s[0] < 0)
    return cost / steps, viol


def test_learning_tree_vs_nominal():
    """Short version of the comparison of ``benchmarks/bench_tree.py --learning``.

    Same algorithm (on-policy Q-learning, ``eq:Qlearning:OnPolicy``, ``α = 1e-5``, the step
    size at which neither scheme diverged on any seed of the sweep), seed and length; the
    frozen start and learned policies run on the same evaluation noise. What holds (and is
    asserted): the learned tree is far better than the learned nominal scheme, with fewer
    ``x₁ ≥ 0`` violations. What does *not* hold *without exploration*: Q-learning does not
    improve the tree over its start (measured: 0.0367 → 0.0388 over 2·10⁴ steps, 5 seeds);
    the threshold only bounds the drift. With exploration it does (next test).
    """
    steps, eval_steps, alpha = 800, 300, 1e-5
    nominal, th_n = paper_linear_mpc(constrain_x0=False, constrain_terminal=True)
    tree, th_t = paper_tree_mpc(constrain_x0=False, constrain_terminal=True)
    results = {}
    for name, mpc, th in (("nominal", nominal, th_n), ("tree", tree, th_t)):
        agent = QLearning(PaperLinearSystem(), mpc, th,
                          rules.chain(rules.sgd(alpha), rules.skip_nonfinite()))
        agent.reset(seed=3)
        agent.run(steps)
        results[name] = (_rollout(mpc, th, 103, eval_steps),
                         _rollout(mpc, agent.theta, 103, eval_steps))
    (t0, v0), (t1, v1) = results["tree"]
    (n0, nv0), (n1, nv1) = results["nominal"]
    assert n1 < 0.5 * n0 and nv1 < nv0  # the nominal scheme learns (violations die out)
    assert t1 < 0.7 * n1  # the learned tree beats the learned nominal scheme
    assert v1 < nv1  # with fewer x₁ ≥ 0 violations
    assert abs(t1 - t0) < 0.1 * t0  # the tree barely moves from its start


def test_exploring_q_learning_improves_the_tree():
    """With ε-greedy exploration, Q-learning improves the well-weighted tree over its start.

    Without exploration ``a = πθ(s)`` always, so ``Qθ(s, a) = Vθ(s)`` and the TD error never
    sees how ``Q`` depends on the action (test above: the tree drifts). With ``a = sat(πθ(s)
    + e)`` in 20 % of the steps (``e ~ N(0, 0.3²)``), measured on seeds 1–3 after 800 steps at
    α = 1e-4 (300 greedy evaluation steps): 0.0377 → 0.0319, 0.0312, 0.0303 with 0, 2, 0
    violations. The nominal scheme diverges at this α (its start violates x₁ ≥ 0 on half the
    steps); learned without exploration at α = 1e-5 it reaches 0.107 (23 violations) here.
    """
    tree, th = paper_tree_mpc(constrain_x0=False, constrain_terminal=True)
    agent = QLearning(PaperLinearSystem(), tree, th,
                      rules.chain(rules.sgd(1e-4), rules.skip_nonfinite()),
                      exploration=epsilon_greedy(0.2, 0.3))
    agent.reset(seed=3)
    agent.run(800)
    (c0, v0), (c1, v1) = _rollout(tree, th, 103, 300), _rollout(tree, agent.theta, 103, 300)
    assert c1 < 0.9 * c0 and v1 <= v0  # measured 0.0377 → 0.0303, 0 → 0 violations


def test_learning_improves_a_misweighted_tree():
    """Q-learning (eq:Qlearning:OnPolicy, α = 1e-4) of a tree whose W overweights e = 0.

    Start W = (0.02, 0.08, 0.9) on e ∈ {−0.1, −0.05, 0}: the tree underestimates the noise
    and violates x₁ ≥ 0. Measured over 5000 steps and seeds 1–3 (``/`` = start → learned,
    1000 evaluation steps): cost 0.083 → 0.034, 0.082 → 0.032, 0.088 → 0.035 and violations
    57 → 14, 54 → 12, 60 → 16, where the nominal scheme learned the same way reached 0.035
    (0 violations), 0.088 (32) and diverged. Short version: 800 steps (measured 0.095 → 0.040,
    16 → 4 violations on all three seeds); thresholds at half the measured gain.
    """
    tree, th = paper_tree_mpc(W=[0.02, 0.08, 0.9], constrain_x0=False, constrain_terminal=True)
    agent = QLearning(PaperLinearSystem(), tree, th,
                      rules.chain(rules.sgd(1e-4), rules.skip_nonfinite()))
    agent.reset(seed=2)
    agent.run(800)
    (c0, v0), (c1, v1) = _rollout(tree, th, 103, 300), _rollout(tree, agent.theta, 103, 300)
    assert c1 < 0.7 * c0 and v1 < v0
