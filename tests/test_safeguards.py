"""Safe learning: each safeguard forced into its case, with its outcome and its message.

A rule that returns a fixed step (``_fixed``) drives the agent into the case: a step that makes
the learned A unstable, one that makes (A, B) unstabilizable, one past the trust region, one
past a bound, one the scheme itself rejects (an indefinite reduced Hessian), and the issue's
case (a learned A of spectral radius 30, which the scheme reports as "not positive definite").
"""

from __future__ import annotations

import numpy as np
import pytest

from lqmpc import LinearMPC, Theta
from lqmpc.envs import LinearSystemEnv, PaperLinearSystem
from lqmpc.examples import paper_linear_mpc
from lqmpc.exceptions import DivergenceError, ParameterError
from lqmpc.kernels import fused as fk
from lqmpc.learning import (
    FLAG_SAFEGUARD,
    QLearning,
    SafeguardError,
    Safeguards,
    rules,
)
from lqmpc.learning.safeguards import check_model, diagnose, field_scales


def _fixed(step_of):
    """A rule whose step is ``step_of(params)`` whatever the gradient."""

    def update(updates, state, params=None, hessian=None):
        del updates, hessian
        return np.asarray(step_of(params), dtype=float), state

    return rules.GradientTransformation(lambda p: None, update)


def _system(learnable=("A", "B", "b"), A=((0.9, 0.2), (0.0, 0.8)), B=((0.0,), (1.0,)), **kw):
    mpc = LinearMPC(2, 1, 5, gamma=0.9, u_lb=[-1.0], u_ub=[1.0], x_lb=[-2.0, -2.0],
                    x_ub=[2.0, 2.0], form="condensed")
    theta = Theta.create(2, 1, A=A, B=B, H_l=np.eye(3), H_Vf=np.eye(2), learnable=learnable)
    env = LinearSystemEnv(np.array(A), np.array(B), u_lb=-1.0, u_ub=1.0,
                          x0=np.array([0.5, -0.3]))
    return env, mpc, theta


def _unit(theta, label, size):
    """The step that adds ``size`` to entry ``label`` only."""
    i = theta.labels().index(label)

    def step(params):
        d = np.zeros_like(params)
        d[i] = size
        return d

    return step


def test_a_step_that_makes_a_unstable_is_shrunk_and_explained():
    env, mpc, theta = _system()
    agent = QLearning(env, mpc, theta, _fixed(_unit(theta, "A[0,0]", 2.0)))
    agent.reset(seed=0)
    rec = agent.step()
    # ρ(A₀) = 0.9: the limit is max(1.5, 1.5·0.9) = 1.5; A[0,0] = 2.9 fails, 0.9 + 2/4 passes
    assert agent.theta.A[0, 0] == pytest.approx(1.4)
    assert rec.flags & FLAG_SAFEGUARD
    ev = agent.safeguard_events[-1]
    assert (ev.check, ev.label, ev.action) == ("spectral_radius", "A", "shrunk x0.25")
    assert ev.value == pytest.approx(2.9) and ev.limit == pytest.approx(1.5)
    assert "spectral radius 2.9" in ev.message and "shrunk to 0.25" in ev.message
    assert agent.counters.rejected_updates == 1 and agent.counters.updates == 1


def test_a_step_that_makes_a_unstable_raises_when_asked():
    env, mpc, theta = _system()
    agent = QLearning(env, mpc, theta, _fixed(_unit(theta, "A[0,0]", 2.0)),
                      safeguards=Safeguards(on_reject="raise"))
    agent.reset(seed=0)
    with pytest.raises(SafeguardError, match="spectral radius 2.9 > max_spectral_radius=1.5") \
            as info:
        agent.run(3)
    err = info.value
    assert (err.check, err.label, err.step) == ("spectral_radius", "A", 0)
    assert err.value == pytest.approx(2.9) and err.limit == pytest.approx(1.5)
    assert err.history is not None and err.history.n == 0  # nothing lost, nothing recorded
    assert agent.theta.A[0, 0] == pytest.approx(0.9)  # the agent keeps its last good θ


def test_a_step_that_skips_when_no_fraction_passes():
    env, mpc, theta = _system()
    agent = QLearning(env, mpc, theta, _fixed(_unit(theta, "A[0,0]", 1e3)),
                      safeguards=Safeguards(backtracks=2))
    agent.reset(seed=0)
    rec = agent.step()
    assert agent.theta.A[0, 0] == pytest.approx(0.9)
    assert not rec.flags & 1 and rec.flags & FLAG_SAFEGUARD  # not updated
    assert agent.safeguard_events[-1].action == "skipped"
    assert agent.counters.skipped_updates == 1


def test_a_step_that_makes_the_model_unstabilizable():
    # A has the unstable mode x₁ (1.1); B = [1, 1]ᵀ reaches it; B[0,0] → 0 would not
    env, mpc, theta = _system(A=((1.1, 0.0), (0.0, 0.5)), B=((1.0,), (1.0,)))
    agent = QLearning(env, mpc, theta, _fixed(_unit(theta, "B[0,0]", -1.0)),
                      safeguards=Safeguards(max_spectral_radius=None))
    agent.reset(seed=0)
    agent.step()
    ev = agent.safeguard_events[-1]
    assert (ev.check, ev.label, ev.action) == ("stabilizable", "(A, B)", "shrunk x0.5")
    assert "not stabilizable" in ev.message
    assert agent.theta.B[0, 0] == pytest.approx(0.5)


def test_an_initial_theta_that_fails_its_safeguard_is_refused():
    env, mpc, theta = _system(A=((1.1, 0.0), (0.0, 0.5)), B=((0.0,), (1.0,)))
    with pytest.raises(ParameterError, match="initial θ fails its own safeguard.*stabilizable"):
        QLearning(env, mpc, theta, rules.sgd(1e-3))


def test_an_update_past_the_trust_region_is_clipped():
    env, mpc, theta = _system()
    guard = Safeguards(trust_region=0.1, trust_absolute=0.01)
    agent = QLearning(env, mpc, theta, _fixed(lambda p: np.ones_like(p)), safeguards=guard)
    agent.reset(seed=0)
    before = agent.theta_vector
    rec = agent.step()
    step = agent.theta_vector - before
    # |Δθ_i| ≤ max(0.1·|θ_i|, 0.01): A[0,0] = 0.9 moves 0.09, b[0] = 0 moves 0.01
    labels = theta.labels()
    assert step[labels.index("A[0,0]")] == pytest.approx(0.09)
    assert step[labels.index("b[0]")] == pytest.approx(0.01)
    assert rec.flags & 1 and rec.flags & FLAG_SAFEGUARD
    ev = agent.safeguard_events[-1]
    assert ev.check == "trust_region" and ev.action == "clipped" and ev.value == 1.0
    assert agent.counters.clipped_updates == 1 and agent.counters.rejected_updates == 0


def test_the_trust_region_floor_defaults_to_the_field_scale():
    env, mpc, theta = _system()
    guard = Safeguards(trust_region=0.1).bind(theta, mpc)
    np.testing.assert_allclose(guard.absolute, 0.1 * field_scales(theta))
    assert field_scales(theta)[theta.labels().index("b[0]")] == 1.0  # a zero field: scale 1


def test_a_bound_on_one_entry_is_kept():
    env, mpc, theta = _system()
    guard = Safeguards(bounds={"b[0]": (None, 0.05), "A": (0.0, 0.95)})
    agent = QLearning(env, mpc, theta, _fixed(lambda p: 0.2 * np.ones_like(p)), safeguards=guard)
    agent.reset(seed=0)
    agent.step()
    th = agent.theta
    assert th.b[0] == pytest.approx(0.05) and th.b[1] == pytest.approx(0.2)  # only b[0] bound
    assert th.A[0, 0] == pytest.approx(0.95) and th.A[1, 1] == pytest.approx(0.95)
    assert th.A[0, 1] == pytest.approx(0.4)
    ev = agent.safeguard_events[-1]
    assert ev.check == "bounds" and ev.action == "clipped"


def test_bounds_name_unknown_entries():
    env, mpc, theta = _system()
    with pytest.raises(ParameterError, match="'H_l' is not a learnable θ field"):
        QLearning(env, mpc, theta, rules.sgd(1e-3), safeguards=Safeguards(bounds={"H_l": (0, 1)}))


def test_a_theta_the_scheme_rejects_is_reverted_with_its_cause():
    # H_l learnable: a step to H_uu = −5 makes the reduced Hessian indefinite; the model checks
    # pass, the scheme refuses the θ at the next solve and the agent reverts the update
    env, mpc, theta = _system(learnable=("H_l", "b"))
    agent = QLearning(env, mpc, theta, _fixed(_unit(theta, "H_l[2,2]", -6.0)))
    agent.reset(seed=0)
    agent.step()  # the update is taken (nothing checks the cost's convexity beforehand)
    assert agent.theta.H_l[2, 2] == pytest.approx(-5.0)
    agent.step()  # its solve is rejected: reverted, solved again with the previous θ
    ev = [e for e in agent.safeguard_events if e.check == "scheme"][0]
    assert ev.action == "reverted" and "not positive definite" in ev.message
    assert "learned: H_l" in ev.message
    assert agent.counters.rejected_updates >= 1
    assert np.isfinite(agent.theta_vector).all()


def test_the_issue_case_is_diagnosed_as_the_model_not_convexity():
    """Issue 17: a learned A of spectral radius 30, reported before as "not convex"."""
    mpc, theta = paper_linear_mpc()
    bad = theta.replace(A=30.0 * np.eye(2))
    text = diagnose(bad, theta, mpc)
    assert "spectral radius of A 30 (initially 1)" in text
    assert "none of them is learned" in text and "A[0,0] 1 → 30" in text
    # without safeguards the scheme's rejection (the condensed Hessian, cond ≈ 1e29) stops
    # the run, with the diagnosis instead of the old "not convex" verdict alone
    agent = QLearning(PaperLinearSystem(), mpc, theta,
                      _fixed(lambda p: np.where(np.isin(np.arange(p.size), [
                          theta.labels().index("A[0,0]"), theta.labels().index("A[1,1]")]),
                          29.0, 0.0) if p[theta.labels().index("A[0,0]")] < 2 else 0 * p),
                      safeguards=Safeguards.none())
    agent.reset(seed=0)
    with pytest.raises(DivergenceError, match="Diagnosis: spectral radius of A 30") as info:
        agent.run(5)
    assert info.value.history.n == 1
    # with the default safeguards the same step is refused before it is used
    agent = QLearning(PaperLinearSystem(), mpc, theta,
                      _fixed(_unit(theta, "A[0,0]", 29.0)))
    agent.reset(seed=0)
    agent.run(3)
    assert agent.theta.A[0, 0] < 1.5
    assert {e.check for e in agent.safeguard_events} == {"spectral_radius"}


def test_growth_check_of_a_long_unstable_horizon():
    mpc = LinearMPC(1, 1, 40, u_lb=[-1.0], u_ub=[1.0], x_lb=[-1.0], x_ub=[1.0],
                    form="condensed")
    th = Theta.create(1, 1, A=[[1.3]], B=[[1.0]], H_l=np.eye(2), learnable=("A",))
    res = check_model(th, mpc, max_spectral_radius=None, max_growth=1e4, stabilizable=True)
    assert res.check == "growth" and res.value == pytest.approx(1.3**40)
    assert "ill-conditioned" in res.message
    assert check_model(th, mpc, max_spectral_radius=None, max_growth=1e5,
                       stabilizable=True).ok


def test_safeguards_validate_their_options():
    with pytest.raises(ValueError, match="on_reject"):
        Safeguards(on_reject="ignore")
    with pytest.raises(ParameterError, match="trust_region"):
        Safeguards(trust_region=-1.0)
    with pytest.raises(ParameterError, match="backtracks"):
        Safeguards(backtracks=-1)


@pytest.mark.skipif(not fk.HAVE_NUMBA, reason="the compiled backend needs numba")
def test_compiled_loop_hands_a_clipped_step_to_the_python_path():
    """A trust region that binds now and then: the compiled run equals the Python run."""
    guard = Safeguards(trust_region=1e-3, trust_absolute=2e-5)
    runs = []
    for backend in ("python", "compiled"):
        mpc, theta = paper_linear_mpc()
        agent = QLearning(PaperLinearSystem(), mpc, theta, rules.sgd(1e-4), backend=backend,
                          safeguards=guard)
        agent.reset(seed=3)
        runs.append((agent.run(60), agent))
    (hp, ap), (hc, ac) = runs
    assert ap.counters.clipped_updates > 0
    assert ac.counters.clipped_updates == ap.counters.clipped_updates
    assert ac._fused_stats["compiled_steps"] > 0 and ac._fused_python_steps > 0
    np.testing.assert_allclose(hc.theta, hp.theta, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(hc.flags & FLAG_SAFEGUARD, hp.flags & FLAG_SAFEGUARD)


def test_line_search_on_batch_q_learning_refuses_a_worse_replacement():
    from lqmpc.learning import LineSearch

    env, mpc, theta = _system(learnable=("V0", "b"))
    i = theta.labels().index("V0")
    for size, replaced in ((+1.0, 0), (-1.0, 2)):
        agent = QLearning(env, mpc, theta, _fixed(_unit(theta, "V0", size)), update_strategy=3,
                          line_search=LineSearch(objective=lambda th: float(th.V0)))
        agent.reset(seed=0)
        agent.run(6)
        assert agent.counters.replacements == replaced
        if not replaced:  # V0 would rise: the behaviour θ is kept, the refusal recorded
            assert agent.behaviour_theta.flatten()[i] == 0.0
            assert agent.safeguard_events[-1].check == "line_search"
            assert agent.counters.rejected_updates == 2
        else:
            assert agent.behaviour_theta.flatten()[i] == -6.0


def test_line_search_on_the_closed_loop_shrinks_a_harmful_step():
    from lqmpc.learning import LineSearch

    env, mpc, theta = _system(learnable=("b",))
    env = LinearSystemEnv(env.A, env.B, u_lb=-1.0, u_ub=1.0, x0=np.array([0.5, -0.3]),
                          max_episode_steps=20)
    agent = QLearning(env, mpc, theta, _fixed(lambda p: np.full_like(p, 0.5)), update_strategy=2,
                      line_search=LineSearch(episodes=1, max_tries=4))
    agent.reset(seed=0)
    agent.run(2)
    # b = (1, 1) is a wrong model; the line search keeps the behaviour θ or a small step
    assert np.all(agent.behaviour_theta.b <= 1.0)
    assert agent.line_search_steps > 0


def test_one_matrix_model_checks_agree_with_the_stacked_checks():
    """The per-step path (one matrix, 2-D arrays, a sub-multiplicative shortcut) gives the
    verdicts of the stacked path that checks the compiled loop's blocks."""
    from lqmpc.learning.safeguards import _growth, _stabilizability

    rng = np.random.default_rng(7)
    for t in range(400):
        n, nu = int(rng.integers(1, 5)), int(rng.integers(1, 3))
        A = rng.normal(size=(n, n)) * rng.uniform(0.2, 2.5)
        B = rng.normal(size=(n, nu)) * (t % 5 != 0)  # B = 0: unstable modes unreachable
        N, lim = int(rng.integers(0, 30)), (None, 10.0, 1e3, 1e6)[t % 4]
        g1, g2 = _growth(A[None], N, lim)[0], _growth(np.stack([A, A]), N, lim)[0]
        if lim is None:
            assert g1 == pytest.approx(g2, rel=1e-12) or (np.isinf(g1) and np.isinf(g2))
        else:
            assert (g1 > lim) == (g2 > lim)
        p1, p2 = _stabilizability(A[None], B[None])[0], _stabilizability(
            np.stack([A, A]), np.stack([B, B]))[0]
        assert (p1 <= 1e-7) == (p2 <= 1e-7)
        assert p1 == pytest.approx(p2, abs=1e-7) or (np.isinf(p1) and np.isinf(p2))


def test_safeguard_events_survive_a_checkpoint(tmp_path):
    from lqmpc.experiments.checkpoint import read_checkpoint, save_checkpoint

    env, mpc, theta = _system()
    guard = Safeguards(trust_region=0.1, trust_absolute=0.01)
    agent = QLearning(env, mpc, theta, _fixed(lambda p: np.ones_like(p)), safeguards=guard)
    agent.reset(seed=0)
    history = agent.run(3)
    events = list(agent.safeguard_events)
    assert len(events) == 3 and all(e.check == "trust_region" for e in events)
    save_checkpoint(tmp_path / "checkpoint.json", {"what": "test"}, agent, history, 0.0)
    env2, mpc2, theta2 = _system()
    resumed = QLearning(env2, mpc2, theta2, _fixed(lambda p: np.ones_like(p)),
                        safeguards=guard)
    resumed.reset(seed=5)
    resumed.load_state_dict(read_checkpoint(tmp_path / "checkpoint.json")["agent"])
    assert list(resumed.safeguard_events) == events
    assert type(resumed.safeguard_events[0]).__name__ == "SafeguardEvent"
    # and the run continues as the uninterrupted one, events included
    agent.step()
    resumed.step()
    assert list(resumed.safeguard_events) == list(agent.safeguard_events)
    np.testing.assert_array_equal(resumed.theta_vector, agent.theta_vector)
