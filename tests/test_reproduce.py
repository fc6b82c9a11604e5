"""Tests of lqmpc.experiments and ``lqmpc reproduce``: outputs, determinism, exact resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from lqmpc.cli import main
from lqmpc.cli.args import parse_seeds
from lqmpc.experiments import (
    LinearConfig,
    build_agent,
    env_seed,
    greedy_evaluation,
    load_checkpoint,
    reproduce_linear,
    reproduce_seeds,
    run_learning,
)


def _strip_timing(m):
    if isinstance(m, dict):
        return {k: _strip_timing(v) for k, v in m.items() if k != "timing"}
    return m


def test_parse_seeds():
    assert parse_seeds("3..6") == [3, 4, 5, 6]
    assert parse_seeds("1,4") == [1, 4]
    assert parse_seeds("7") == [7]
    with pytest.raises(Exception, match="A..B"):
        parse_seeds("6..3")


def test_mpcrl_seed_derivation():
    assert env_seed(LinearConfig(preset="mpcrl", seed=69)) == 228341314
    assert env_seed(LinearConfig(preset="paper", seed=69)) == 69


def test_cli_writes_figures_metrics_and_comparison(tmp_path):
    out = tmp_path / "r"
    rc = main(["reproduce", "linear", "--steps", "60", "--out", str(out), "--no-progress",
               "--checkpoint-every", "25"])
    assert rc == 0
    for v in ("full", "no-model"):
        for f in ("trajectories.png", "parameters.png", "cost_td.png", "metrics.json",
                  "history.npz", "checkpoint.json"):
            assert (out / v / f).stat().st_size > 0, f
    summary = json.loads((out / "metrics.json").read_text())
    full = summary["variants"]["full"]
    assert full["steps"] == 60
    assert set(full["windows"]) == {"window_steps", "early", "late"}
    assert "violations_x1_ge_0" in full["windows"]["late"]
    assert full["timing"]["steps_per_second"] > 0
    assert set(full["final_theta"]) >= {"A[0,0]", "b[0]", "x_lb[0]", "f[2]", "V0"}
    assert "b[0]" not in summary["variants"]["no-model"]["final_theta"]
    assert "stage cost, last 10 %" in (out / "comparison.md").read_text()
    hist = np.load(out / "full" / "history.npz")
    assert hist["theta"].shape == (61, 16)


@pytest.mark.parametrize("algorithm", ["q-learning", "batch-q", "lstd-q", "dpg"])
def test_same_seed_identical_metrics(tmp_path, algorithm):
    cfg = LinearConfig(algorithm=algorithm, steps=40, seed=3, policy_update_every=15)
    a = run_learning(cfg, tmp_path / "a", figures=False)
    b = run_learning(cfg, tmp_path / "b", figures=False)
    assert _strip_timing(a.metrics) == _strip_timing(b.metrics)
    np.testing.assert_array_equal(a.history.theta, b.history.theta)
    c = run_learning(cfg.replace(seed=4), None)
    assert not np.array_equal(a.history.costs, c.history.costs)


@pytest.mark.parametrize("algorithm", ["q-learning", "lstd-q"])
def test_resume_from_checkpoint_reproduces_uninterrupted_run(tmp_path, algorithm):
    cfg = LinearConfig(algorithm=algorithm, steps=50, seed=2)
    full = run_learning(cfg, tmp_path / "full", checkpoint_every=10, figures=False)
    # "interrupted" after 20 steps: a shorter run leaves its checkpoint behind
    part = tmp_path / "part"
    run_learning(cfg.replace(steps=20), part, checkpoint_every=10, figures=False)
    assert load_checkpoint(part / "checkpoint.json")["history"]["costs"].size == 20
    resumed = run_learning(cfg, part, checkpoint_every=10, resume=True, figures=False)
    np.testing.assert_array_equal(resumed.history.theta, full.history.theta)
    np.testing.assert_array_equal(resumed.history.states, full.history.states)
    assert _strip_timing(resumed.metrics) == _strip_timing(full.metrics)


def test_resume_refuses_other_configuration(tmp_path):
    run_learning(LinearConfig(steps=10), tmp_path, checkpoint_every=5, figures=False)
    with pytest.raises(ValueError, match="different configuration"):
        run_learning(LinearConfig(steps=20, seed=9), tmp_path, resume=True)


@pytest.mark.parametrize("algorithm", ["q-learning", "lstd-q"])
def test_compiled_backend_runs_the_main_job_agents(tmp_path, algorithm):
    """backend='compiled' reaches the agent, its runs match the Python path's first steps."""
    from lqmpc.experiments import build_agent

    cfg = LinearConfig(algorithm=algorithm, steps=50, seed=2, backend="compiled")
    agent = build_agent(cfg)
    assert agent.backend == "compiled"
    comp = run_learning(cfg, tmp_path / "c", figures=False)
    py = run_learning(cfg.replace(backend="python"), tmp_path / "p", figures=False)
    assert comp.metrics["config"]["backend"] == "compiled"
    assert py.metrics["config"]["backend"] == "python"
    # 1e-8 over the first 8 steps: at step 9 (seed 2) the Qθ solve is degenerate (a weakly
    # active slack row, multipliers not unique) and DAQP's accepted point lies 3e-8 from the
    # compiled solver's exact one, 1.4e-6 in Qθ through the slack price; the chaos of the
    # run then grows the difference (see tests/test_fused.py)
    np.testing.assert_allclose(comp.history.theta[:9], py.history.theta[:9], rtol=0,
                               atol=1e-8)
    assert comp.metrics["counters"]["steps"] == py.metrics["counters"]["steps"] == 50
    assert build_agent(cfg.replace(backend="python")).backend == "python"


def test_compiled_backend_refusals_name_backend(tmp_path):
    from lqmpc.exceptions import ParameterError

    for kw in ({"algorithm": "dpg"}, {"clip_step": 0.1}, {"scheme": "tree"}):
        with pytest.raises(ParameterError, match="backend='compiled'.*" + next(iter(kw))):
            LinearConfig(backend="compiled", **kw)
    with pytest.raises(ValueError, match="backend"):
        LinearConfig(backend="fast")
    # part of the configuration: to_dict/from_dict, old dicts read as python, resume checks it
    cfg = LinearConfig(backend="compiled", steps=10)
    assert LinearConfig.from_dict(cfg.to_dict()) == cfg
    old = {k: v for k, v in cfg.to_dict().items() if k != "backend"}
    assert LinearConfig.from_dict(old).backend == "python"
    run_learning(cfg, tmp_path, checkpoint_every=5, figures=False)
    with pytest.raises(ValueError, match="different configuration"):
        run_learning(cfg.replace(steps=20, backend="python"), tmp_path, resume=True)


def test_cli_backend_flag(tmp_path):
    out = tmp_path / "c"
    rc = main(["reproduce", "linear", "--backend", "compiled", "--steps", "40", "--variants",
               "full", "--out", str(out), "--no-progress", "--no-figures"])
    assert rc == 0
    metrics = json.loads((out / "full" / "metrics.json").read_text())
    assert metrics["config"]["backend"] == "compiled" and metrics["steps"] == 40
    with pytest.raises(SystemExit):
        main(["reproduce", "linear", "--backend", "fast", "--out", str(out)])


def test_kill_and_resume_subprocess(tmp_path):
    """SIGKILL a real run after a checkpoint; --resume gives the uninterrupted θ trajectory."""
    args = [sys.executable, "-m", "lqmpc", "reproduce", "linear", "--steps", "800",
            "--variants", "full", "--checkpoint-every", "100", "--no-progress", "--no-figures"]
    ref = tmp_path / "ref"
    subprocess.run([*args, "--out", str(ref)], check=True, capture_output=True)
    out = tmp_path / "killed"
    proc = subprocess.Popen([*args, "--out", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ckpt = out / "full" / "checkpoint.json"
    t0 = time.time()
    while not ckpt.exists() and time.time() - t0 < 60 and proc.poll() is None:
        time.sleep(0.02)
    killed = proc.poll() is None
    if killed:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    if killed:
        n = load_checkpoint(ckpt)["history"]["costs"].size
        assert 100 <= n < 800
    subprocess.run([*args, "--out", str(out), "--resume"], check=True, capture_output=True)
    a = np.load(ref / "full" / "history.npz")
    b = np.load(out / "full" / "history.npz")
    np.testing.assert_array_equal(a["theta"], b["theta"])
    np.testing.assert_array_equal(a["costs"], b["costs"])


def test_divergence_stops_with_last_good_checkpoint(tmp_path, capsys):
    rc = main(["reproduce", "linear", "--steps", "200", "--learning-rate", "10",
               "--variants", "full", "--out", str(tmp_path), "--no-progress", "--no-figures"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "diverged" in err and "checkpoint-last-good.json" in err
    data = load_checkpoint(tmp_path / "full" / "checkpoint-last-good.json")
    assert np.all(np.isfinite(data["agent"]["vec"]))
    m = json.loads((tmp_path / "full" / "metrics.json").read_text())
    assert m["steps"] < 200 and "diverged" in m


def test_several_seeds_in_parallel(tmp_path):
    summary = reproduce_seeds(LinearConfig(steps=30), [1, 2], tmp_path, jobs=2,
                              progress=False)
    assert summary["seeds"] == [1, 2]
    for v in ("full", "no-model"):
        assert (tmp_path / v / "cost_td_band.png").exists()
        assert (tmp_path / v / "parameters_band.png").exists()
        assert len(summary["variants"][v]["late"]["stage_cost"]["values"]) == 2
    assert (tmp_path / "seed-2" / "full" / "metrics.json").exists()
    assert "±" in (tmp_path / "comparison.md").read_text()


def _check_paper_behaviour(summary, *, steps):
    """The acceptance points of the paper's narrative (section "Linear MPC")."""
    full = summary["variants"]["full"]
    nomodel = summary["variants"]["no-model"]
    early, late = full["windows"]["early"], full["windows"]["late"]
    # the stage cost falls, violations of x1 >= 0 become rarer
    assert late["stage_cost"]["mean"] < 0.4 * early["stage_cost"]["mean"]
    assert late["violations_x1_ge_0"] < 0.5 * early["violations_x1_ge_0"]
    # the TD error shrinks towards zero
    assert abs(late["td_error"]["mean"]) < 0.25 * abs(early["td_error"]["mean"])
    # b adapts mostly in its first entry (seed 1, |Δb₀|/|Δb₁|: 3.6 at 10⁵ steps, 2.8 at
    # 5·10⁵, 2.4 at 10⁶)
    db = full["b_change"]
    assert abs(db["b[0]"]) > 2 * abs(db["b[1]"])
    # no system identification: the model does not approach the real A, B
    for name in ("A", "B"):
        mv = full["model_vs_real"][name]
        assert mv["distance_final"] > 0.8 * mv["distance_initial"]
    # learning without model adaptation ends worse
    assert nomodel["windows"]["late"]["stage_cost"]["mean"] > late["stage_cost"]["mean"]
    assert full["steps"] == nomodel["steps"] == steps


def test_reproduction_shows_paper_behaviour_short(tmp_path):
    summary = reproduce_linear(LinearConfig(steps=3000), tmp_path, progress=False, jobs=1,
                               figures=False)
    _check_paper_behaviour(summary, steps=3000)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_reproduction_shows_paper_behaviour_default_length(tmp_path, request, backend):
    """The README's main run (minutes on 2 cores): only with ``-m slow`` or LQMPC_SLOW=1.

    The documented numbers were measured with the Python path (``backend="python"``); the
    compiled loop must show the same behaviour (select it with ``-k "default_length and
    compiled"``).
    """
    from lqmpc.cli.reproduce import DEFAULT_STEPS

    if "slow" not in (request.config.getoption("markexpr") or "") and not os.environ.get(
        "LQMPC_SLOW"
    ):
        pytest.skip("long reproduction run: select it with -m slow (or LQMPC_SLOW=1)")

    summary = reproduce_linear(LinearConfig(steps=DEFAULT_STEPS, backend=backend), tmp_path,
                               progress=False, jobs=2)
    _check_paper_behaviour(summary, steps=DEFAULT_STEPS)
    # at the default length the TD error averages to ≈ 0 and the violations die out
    # (seed 1 measured: TD 0.119 → 0.0046 per 50 000 steps, violations ≈ 3400 → 0)
    w = summary["variants"]["full"]["windows"]
    assert abs(w["late"]["td_error"]["mean"]) < 0.1 * abs(w["early"]["td_error"]["mean"])
    assert w["late"]["violations_x1_ge_0"] <= 0.02 * w["early"]["violations_x1_ge_0"]


def test_cli_tree_scheme(tmp_path):
    from lqmpc.cli import main

    out = tmp_path / "tree"
    rc = main(["reproduce", "linear", "--scheme", "tree", "--tree-weights", "0.2,0.3,0.5",
               "--steps", "40", "--variants", "full", "--out", str(out), "--no-progress",
               "--no-figures"])
    assert rc == 0
    metrics = json.loads((out / "full" / "metrics.json").read_text())
    assert metrics["steps"] == 40
    assert metrics["config"]["scheme"] == "tree"
    assert {"logits[0]", "logits[1]", "logits[2]"} <= set(metrics["final_theta"])


def test_held_out_greedy_evaluation(tmp_path):
    """``--eval-steps``: start and learned θ run greedily on the same held-out noise."""
    out = tmp_path / "tree"
    rc = main(["reproduce", "linear", "--scheme", "tree", "--exploration", "epsilon-greedy",
               "--epsilon", "0.2", "--explore-scale", "0.3", "--learning-rate", "1e-4",
               "--steps", "300", "--seed", "3", "--variants", "full", "--out", str(out),
               "--no-progress", "--no-figures", "--eval-steps", "100"])
    assert rc == 0
    ev = json.loads((out / "full" / "metrics.json").read_text())["evaluation"]
    assert ev["start"]["steps"] == ev["learned"]["steps"] == 100
    assert ev["start"]["plant_seed"] == ev["learned"]["plant_seed"] == 1003
    # each evaluation is an independent greedy rollout of its θ on a fresh scheme: it depends
    # on (config, θ) only, not on the solver's warm starts left by the learning
    config = LinearConfig(scheme="tree", exploration="epsilon-greedy", epsilon=0.2,
                          explore_scale=0.3, learning_rate=1e-4, steps=300, seed=3)
    agent = build_agent(config, reset=False)
    again = greedy_evaluation(agent, agent.theta, 100, 1003)
    assert again == ev["start"]
    final = json.loads((out / "full" / "metrics.json").read_text())["final_theta"]
    assert list(final) == list(agent.theta.labels())
    learned = agent.theta.unflatten(np.array(list(final.values())))
    assert greedy_evaluation(build_agent(config, reset=False), learned, 100, 1003) == ev["learned"]
    assert ev["learned"]["stage_cost"] != ev["start"]["stage_cost"]
    assert "held-out greedy stage cost, learned θ" in (out / "comparison.md").read_text()
    with pytest.raises(Exception, match="eval_steps"):
        run_learning(config.replace(steps=5), eval_steps=-1)
