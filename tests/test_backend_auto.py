"""``backend="auto"``: the compiled loop whenever it applies, else the Python path with a reason.

References: the agent built with ``backend="compiled"`` (same numbers, bit for bit, where the
loop applies) and with ``backend="python"`` (same numbers, bit for bit, where it does not).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import mpcrl_linear_mpc, paper_linear_mpc
from lqmpc.exceptions import ParameterError
from lqmpc.experiments import LinearConfig, run_learning
from lqmpc.experiments.config import build_agent
from lqmpc.kernels import fused as fk
from lqmpc.learning import DPGActorCritic, QLearning, compiled, lstd_q_learning, rules

pytestmark = pytest.mark.skipif(not fk.HAVE_NUMBA, reason="the compiled loop needs numba")

SEED = 228341314
_FIELDS = ("states", "actions", "costs", "td_errors", "flags", "theta")


def _same(h1, h2) -> None:
    for name in _FIELDS:
        assert np.array_equal(getattr(h1, name), getattr(h2, name), equal_nan=True), name


def _lstd(backend: str, **kw) -> QLearning:
    mpc, theta = mpcrl_linear_mpc()
    agent = lstd_q_learning(PaperLinearSystem(cost="mpcrl"), mpc, theta, backend=backend, **kw)
    agent.reset(seed=SEED)
    return agent


def test_auto_takes_the_compiled_loop_when_it_applies():
    auto = _lstd("auto")
    assert auto.backend == "auto" and auto.backend_in_use == "compiled"
    assert auto.backend_reason is None
    h_auto = auto.run(200)
    assert auto._fused_stats["compiled_steps"] == 200
    _same(h_auto, _lstd("compiled").run(200))


def test_auto_falls_back_with_the_reason_and_is_the_python_path(caplog):
    """A rule the loop does not implement: the Python path, bit for bit, and the reason."""
    clip = (rules.clip_by_norm(1.0), rules.skip_nonfinite())
    with caplog.at_level(logging.INFO, logger="lqmpc.learning.compiled"):
        auto = _lstd("auto", extra_rules=clip)
    assert auto.backend_in_use == "python"
    assert "rule" in auto.backend_reason
    assert any("Python path" in r.getMessage() and "rule" in r.getMessage()
               for r in caplog.records)
    h_auto = auto.run(60)
    assert auto._fused_stats["compiled_steps"] == 0
    python = _lstd("python", extra_rules=clip)
    assert python.backend_reason == compiled.PYTHON_ASKED
    _same(h_auto, python.run(60))


@pytest.mark.parametrize("config, word", [
    (LinearConfig(algorithm="dpg"), "critic=CompatibleCritic"),
    (LinearConfig(scheme="tree"), "mpc=TreeMPC"),
    (LinearConfig(clip_step=1.0), "rule"),
])
def test_every_unsupported_case_has_a_reason(config, word):
    agent = build_agent(config.replace(steps=5, backend="auto"))
    assert agent.backend == "auto" and agent.backend_in_use == "python"
    assert word in agent.backend_reason


def test_auto_rechecks_at_every_run():
    """A change that rules the loop out (a wrapped plant) is seen by the next run()."""
    import gymnasium as gym

    agent = _lstd("auto")
    agent.run(10)
    assert agent.backend_in_use == "compiled"
    class Wrapped(gym.Wrapper):
        pass

    agent.env = Wrapped(agent.env)
    agent.run(3)
    assert agent.backend_in_use == "python" and "env=" in agent.backend_reason
    assert agent._fused_stats["compiled_steps"] == 10


def test_dpg_backend_argument():
    """The default DPG agent runs compiled under "auto"; the compatible critic does not."""
    mpc, theta = paper_linear_mpc()
    with pytest.raises(ParameterError, match="critic=CompatibleCritic"):
        DPGActorCritic(PaperLinearSystem(), mpc, theta, rules.sgd(1e-3), backend="compiled")
    with pytest.raises(ParameterError, match="backend"):
        DPGActorCritic(PaperLinearSystem(), mpc, theta, backend="numba")
    agent = DPGActorCritic(PaperLinearSystem(), mpc, theta, rules.sgd(1e-3), backend="auto")
    assert agent.backend_in_use == "python" and "CompatibleCritic" in agent.backend_reason
    agent = DPGActorCritic(PaperLinearSystem(), mpc, theta, backend="auto")
    assert agent.backend_in_use == "compiled" and agent.backend_reason is None


def test_main_job_backend_auto_runs_compiled_and_records_the_backend(tmp_path):
    """The reproduction runs compiled under ``backend="auto"``; metrics.json says so.

    The default stays the Python path (the stored reference numbers of the main job).
    """
    assert LinearConfig().backend == "python"
    config = LinearConfig(steps=300, backend="auto")
    res = run_learning(config, tmp_path / "run", figures=False)
    assert res.metrics["backend"] == {"asked": "auto", "used": "compiled", "reason": None}
    ref = run_learning(config.replace(backend="compiled"), None)
    assert np.array_equal(res.history.theta, ref.history.theta)
    py = run_learning(config.replace(backend="python", steps=20), None)
    assert py.metrics["backend"]["used"] == "python"
    assert py.metrics["backend"]["reason"] == compiled.PYTHON_ASKED
