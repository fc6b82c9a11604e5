"""Experiments: one runner for any agent and plant, and the paper's examples as presets.

* :mod:`.runner` — :func:`run_agent` (chunked history, atomic checkpoints and exact resume,
  progress, divergence handling) and :func:`greedy_rollout` (held-out closed loops);
* :mod:`.checkpoint` — what a checkpoint holds; :mod:`.store` — the history on disk in chunks
  (constant memory), read back exactly; :mod:`.io` — atomic files and JSON;
* :mod:`.metrics` — window statistics of any run; :mod:`.figures` — the three figures of any
  run (every state and input with its bounds, θ by field) and mean ± band across seeds;
* :mod:`.config` and :mod:`.linear` — the linear example (section "Linear MPC"):
  :class:`LinearConfig`, :func:`build_agent`, :func:`run_learning`, the two variants
  (full θ / no model adaptation), several seeds in parallel with joblib;
* :mod:`.evaporator` — the evaporation process (section "Evaporation Process"), batch
  Q-learning and batch DPG as configurations of the agents of :mod:`lqmpc.learning`;
* :mod:`.sweep` — grids of settings × seeds (joblib; Dask or Ray clusters).
"""

from __future__ import annotations

from .checkpoint import load_checkpoint, save_checkpoint
from .config import (
    ALGORITHMS,
    DEFAULT_LEARNING_RATES,
    NO_MODEL_LEARNABLE,
    PRESETS,
    LinearConfig,
    build_agent,
    env_seed,
)
from .figures import Bounds, plot_run, plot_seeds
from .linear import (
    VARIANTS,
    RunResult,
    comparison_table,
    greedy_evaluation,
    reproduce_linear,
    reproduce_seeds,
    run_learning,
)
from .metrics import run_metrics, window_stats
from .runner import AgentRun, Rollout, greedy_rollout, run_agent
from .store import ChunkedHistory, HistoryReader

__all__ = [
    "ALGORITHMS",
    "DEFAULT_LEARNING_RATES",
    "NO_MODEL_LEARNABLE",
    "PRESETS",
    "VARIANTS",
    "LinearConfig",
    "RunResult",
    "AgentRun",
    "Rollout",
    "Bounds",
    "ChunkedHistory",
    "HistoryReader",
    "build_agent",
    "env_seed",
    "comparison_table",
    "run_metrics",
    "window_stats",
    "load_checkpoint",
    "save_checkpoint",
    "greedy_evaluation",
    "greedy_rollout",
    "run_agent",
    "run_learning",
    "plot_run",
    "plot_seeds",
    "reproduce_linear",
    "reproduce_seeds",
]
