"""The evaporator's batch deterministic policy gradient (DPGActorCritic with an LSTDCritic)."""

import argparse

import numpy as np
import pytest

from lqmpc.exceptions import ParameterError
from lqmpc.experiments.evaporator import (
    EvaporatorConfig,
    critic_features,
    run_learning,
    theta_scales,
)
from lqmpc.learning import FLAG_UPDATED
from lqmpc.learning import fit_lstd_critic as fit_critic

SHORT = EvaporatorConfig(steps=24, policy_update_every=8, horizon=10, eval_steps=0,
                         algorithm="dpg", epsilon=1.0, explore_scale=5.0,
                         learning_rate=2e-3, step_decay=0.0)


def test_lstd_critic_recovers_an_exact_linear_q():
    rng = np.random.default_rng(0)
    n, gamma = 200, 0.99
    phi, phi_next, psi = (rng.standard_normal((n, 6)) for _ in range(3))
    v, w = rng.standard_normal(6), rng.standard_normal(6)
    cost = (phi - gamma * phi_next) @ v + psi @ w  # the Bellman equation holds exactly
    v_hat, w_hat = fit_critic(phi, phi_next, psi, cost, gamma, ridge=0.0)
    np.testing.assert_allclose(v_hat, v, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(w_hat, w, rtol=1e-9, atol=1e-9)


def test_features_are_centred_and_scaled():
    f = critic_features(np.array([25.0, 50.0]), np.array([25.0, 50.0]))
    assert f.tolist() == [1.0, 0, 0, 0, 0, 0]


def test_dpg_run_steps_along_the_normalised_gradient_and_resumes(tmp_path):
    res = run_learning(SHORT, tmp_path, checkpoint_every=8)
    h, c = res["hist"], res["counters"]
    assert h["theta"].shape == (25, res["theta0"].n_learnable)
    assert c["replacements"] == 3 and c["updates"] == 3 and c["explored"] == 24
    assert c["failed_solves"] == 0 and c["sensitivity_failures"] == 0
    # each update is a step of length α in the normalised coordinates η = (θ − θ₀)/s
    eta = (h["theta"] - h["theta"][0]) / theta_scales(res["theta0"])
    jumps = np.flatnonzero(h["flags"] & FLAG_UPDATED) + 1
    assert jumps.tolist() == [8, 16, 24]
    for j in jumps:
        assert np.linalg.norm(eta[j] - eta[j - 1]) == pytest.approx(2e-3, rel=1e-9)
    assert np.isnan(h["td"][:8]).all() and np.isfinite(h["td"][8:]).all()
    ev = res["theta"].min_eigenvalues()
    assert ev["H_l"] > 0 and ev["H_Vf"] > 0
    # a longer run resumed from the checkpoint continues the same trajectory
    longer = EvaporatorConfig(**{**SHORT.to_dict(), "steps": 32})
    res2 = run_learning(longer, tmp_path, resume=True)
    assert res2["counters"]["replacements"] == 4
    assert np.array_equal(res2["hist"]["theta"][:25], h["theta"])


def test_dpg_options_are_validated():
    with pytest.raises(ParameterError, match="algorithm"):
        EvaporatorConfig(algorithm="ppo")
    from lqmpc.cli import reproduce_evaporator as cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    a = p.parse_args(["--algorithm", "dpg", "--epsilon", "0.5"])
    assert a.algorithm == "dpg" and a.epsilon == 0.5
    # unset options take the algorithm's defaults
    cfg = cli.config_from_args(a)
    assert cfg.algorithm == "dpg" and cfg.epsilon == 0.5 and cfg.explore_scale == 5.0
    assert cfg.learning_rate == 4e-3 and cfg.step_decay == 0.0
    cfg = cli.config_from_args(p.parse_args([]))
    assert cfg.algorithm == "batch-q" and cfg.epsilon == 0.1 and cfg.explore_scale == 1.0
    assert cfg.learning_rate == 1e-4 and cfg.step_decay == 1e4
    cfg = cli.config_from_args(p.parse_args(["--experiment", "naive", "--n-upd", "20000"]))
    assert cfg.init == "naive" and cfg.policy_update_every == 20000
