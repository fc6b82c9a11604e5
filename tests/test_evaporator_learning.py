"""Reduced-length tests of the evaporator's batch Q-learning (lqmpc.experiments.evaporator)."""

import json

import numpy as np
import pytest

from lqmpc.exceptions import CheckpointError, DivergenceError, ParameterError
from lqmpc.experiments import load_checkpoint
from lqmpc.experiments.evaporator import (
    EvaporatorConfig,
    build,
    build_agent,
    naive_theta,
    reproduce_evaporator,
    run_learning,
    step_factor,
    theta_scales,
)
from lqmpc.learning import DPGActorCritic, QLearning
from lqmpc.learning.rules import rms_normalised

SHORT = EvaporatorConfig(steps=40, policy_update_every=20, horizon=10, eval_steps=15,
                         eval_episodes=1, w=100.0, learning_rate=1e-3)


def test_config_validation():
    with pytest.raises(ParameterError):
        EvaporatorConfig(init="bogus")
    with pytest.raises(ParameterError):
        EvaporatorConfig(rule="adam")
    with pytest.raises(ParameterError):
        EvaporatorConfig(steps=0)
    with pytest.raises(ParameterError, match="step_decay"):
        EvaporatorConfig(step_decay=-1.0)
    with pytest.raises(ParameterError, match="explore_scale"):
        EvaporatorConfig(explore_scale=float("nan"))
    with pytest.raises(ParameterError, match="epsilon"):
        EvaporatorConfig(epsilon=1.5)


def test_robbins_monro_factor():
    assert step_factor(EvaporatorConfig(step_decay=0.0), 10**6) == 1.0  # the paper's α
    assert step_factor(EvaporatorConfig(), 10**4) == pytest.approx(0.5)  # default κ = 10⁴
    cfg = EvaporatorConfig(step_decay=500.0)
    assert step_factor(cfg, 0) == 1.0
    assert step_factor(cfg, 1500) == pytest.approx(0.25)


def test_scales_and_naive_guess():
    th = naive_theta()
    s = theta_scales(th)
    assert s.shape == (th.n_learnable,) and np.all(s > 0)
    assert np.allclose(th.H_l, np.eye(4)) and np.all(th.c_f == 0) and np.all(th.H_Vf == 0)


def test_normalised_rule_zero_td_gives_zero_step():
    rule = rms_normalised(1e-4, np.ones(3), 1000.0)
    st = rule.init(np.zeros(3))
    g = np.array([1e5, 1.0, 0.0])
    H = np.outer(g, g)  # the TD Hessian ∇Q∇Qᵀ (second_order=True): its diagonal is g²
    step, st = rule.update(-0.0 * g, st, np.zeros(3), H)
    assert np.all(step == 0)
    step, st = rule.update(-500.0 * g, st, np.zeros(3), H)
    # relative step α τ/τ_s · g/rms: ±α/2 on the non-zero entries, 0 where g = 0
    assert np.allclose(step, [5e-5, 5e-5, 0.0])


def test_literal_sgd_with_paper_alpha_is_unusable():
    # θ̃ ← θ̃ + α τ ∇Q on the raw θ with α = 1e-4: one step moves entries by many times
    # their own size (|τ| ≈ 1e3, |∇Q| ≈ 3e5), which is why the default rule is normalised
    cfg = EvaporatorConfig(steps=1, horizon=10, rule="sgd", learning_rate=1e-4, eval_steps=0)
    try:
        res = run_learning(cfg)
    except DivergenceError:
        return
    th = res["hist"]["theta"]
    assert (np.abs(th[-1] - th[0]) / theta_scales(res["theta0"])).max() > 10.0


def test_batch_q_learning_is_a_configuration_of_the_q_learning_agent():
    agent = build_agent(EvaporatorConfig(steps=4, policy_update_every=2, horizon=5))
    assert type(agent) is QLearning and not agent.on_policy
    assert agent.update_strategy.frequency == 2 and agent.second_order is True
    assert agent.behaviour_mpc is not agent.mpc
    dpg = build_agent(EvaporatorConfig(steps=4, policy_update_every=2, horizon=5,
                                       algorithm="dpg"))
    assert type(dpg) is DPGActorCritic and dpg.critic.batch


def test_reduced_learning_run_and_resume(tmp_path):
    res = run_learning(SHORT, tmp_path, checkpoint_every=20)
    h = res["hist"]
    assert h["theta"].shape == (SHORT.steps + 1, res["theta0"].n_learnable)
    c = res["counters"]
    assert c["replacements"] == 2 and c["updates"] >= 35
    assert c["explored"] >= 1
    ev = res["theta"].min_eigenvalues()
    assert ev["H_l"] > 0 and ev["H_Vf"] > 0
    assert not res["theta"].allclose(res["theta0"])  # learning moved θ
    # the checkpoint holds the steps taken (layout and tail; the chunks hold the rest)
    data = load_checkpoint(tmp_path / "checkpoint.json")
    assert data["format"] == 3 and data["history"]["theta"].shape[0] == SHORT.steps + 1
    # resume: extending the run from its final checkpoint continues where it stopped
    longer = EvaporatorConfig(**{**SHORT.to_dict(), "steps": 50})
    res2 = run_learning(longer, tmp_path, resume=True)
    assert res2["hist"]["theta"].shape[0] == 51
    assert np.array_equal(res2["hist"]["theta"][:41], h["theta"])
    other = EvaporatorConfig(**{**SHORT.to_dict(), "w": 10.0})
    with pytest.raises(CheckpointError, match="different configuration"):
        run_learning(other, tmp_path, resume=True)


def test_deterministic_plant_leaves_theta_essentially_unchanged():
    cfg = EvaporatorConfig(**{**SHORT.to_dict(), "noise_scale": 0.0, "steps": 8,
                              "eval_steps": 0})
    res = run_learning(cfg)
    th = res["hist"]["theta"]
    rel = np.abs(th[-1] - th[0]) / theta_scales(res["theta0"])
    assert rel.max() < 1e-4


def test_reproduce_writes_metrics_and_figures(tmp_path):
    summary = reproduce_evaporator(SHORT, [0], tmp_path, progress=False)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["seeds"] == [0] and not m["diverged"]
    for k in ("improvement_economic_cost_pct", "X2_difference", "full_run_estimate_s"):
        assert k in m and k in summary
    seed = tmp_path / "seed-0"
    assert (seed / "learning.png").exists() and (seed / "closed_loop.png").exists()
    per = json.loads((seed / "metrics.json").read_text())
    assert np.isfinite(per["evaluation"]["improvement_pct"]["economic_cost"])


def test_build_uses_the_same_weight_in_plant_and_scheme():
    parts = build(EvaporatorConfig(w=100.0, horizon=5))
    assert np.all(parts["env"].constraint_weight == 100.0)
    assert np.all(parts["mpc"].w == 100.0)


def test_step_decay_shrinks_the_steps_and_is_reproducible():
    # same seed → same plant, same exploration; with κ small the later steps are smaller
    base = EvaporatorConfig(**{**SHORT.to_dict(), "steps": 12, "eval_steps": 0,
                               "step_decay": 0.0})
    const = run_learning(base)["hist"]["theta"]
    decayed = EvaporatorConfig(**{**base.to_dict(), "step_decay": 1.0})
    rm = run_learning(decayed)["hist"]["theta"]
    assert np.array_equal(rm, run_learning(decayed)["hist"]["theta"])
    # the first step is α itself (factor 1), step k is scaled by 1/(1 + k)
    assert np.allclose(rm[1], const[1])
    assert np.abs(rm[-1] - rm[-2]).max() < np.abs(const[-1] - const[-2]).max()


def test_cli_passes_the_learning_options():
    import argparse

    from lqmpc.cli import reproduce_evaporator as cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    a = p.parse_args(["--step-decay", "5000", "--explore-scale", "10"])
    assert a.step_decay == 5000.0 and a.explore_scale == 10.0


def test_parallel_seeds_give_the_same_runs_as_serial(tmp_path):
    cfg = EvaporatorConfig(**{**SHORT.to_dict(), "steps": 6, "eval_steps": 0})
    serial = reproduce_evaporator(cfg, [0, 1], tmp_path / "serial", progress=False,
                                  figures=False)
    parallel = reproduce_evaporator(cfg, [0, 1], tmp_path / "parallel", jobs=2,
                                    progress=False, figures=False)
    assert serial["seeds"] == parallel["seeds"] == [0, 1]
    for s in (0, 1):
        a = np.load(tmp_path / "serial" / f"seed-{s}" / "history.npz")
        b = np.load(tmp_path / "parallel" / f"seed-{s}" / "history.npz")
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])
