"""Experiments: the reproduction of the paper's linear example (section "Linear MPC").

* :mod:`.config` — :class:`LinearConfig` and :func:`build_agent` (presets, algorithms);
* :mod:`.runner` — learning with atomic checkpoints and exact resume, the two variants
  (full θ / no model adaptation), several seeds in parallel with joblib;
* :mod:`.store` — the history on disk in chunks (constant memory), read back exactly;
* :mod:`.metrics` — the statistics the paper reports, comparison tables;
* :mod:`.figures` — the paper's three figures (and mean ± band across seeds).
"""

from __future__ import annotations

from .config import (
    ALGORITHMS,
    DEFAULT_LEARNING_RATES,
    NO_MODEL_LEARNABLE,
    PRESETS,
    LinearConfig,
    build_agent,
    env_seed,
)
from .metrics import comparison_table, run_metrics, window_stats
from .runner import (
    VARIANTS,
    RunResult,
    greedy_evaluation,
    load_checkpoint,
    reproduce_linear,
    reproduce_seeds,
    run_learning,
    save_checkpoint,
)
from .store import ChunkedHistory, HistoryReader

__all__ = [
    "ALGORITHMS",
    "DEFAULT_LEARNING_RATES",
    "NO_MODEL_LEARNABLE",
    "PRESETS",
    "VARIANTS",
    "LinearConfig",
    "RunResult",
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
    "run_learning",
    "reproduce_linear",
    "reproduce_seeds",
]
