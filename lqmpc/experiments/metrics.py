"""Metrics of a learning run, for any scheme and plant (windows, θ, counters, timing).

Everything in :func:`run_metrics` except the ``"timing"`` entry is a deterministic function of
the recorded history, so the same seed gives identical metrics. Plant-specific quantities
enter as arguments: ``violations`` (named tests on the states, e.g. the linear example's
``x₁ < 0``) and ``reference`` (the real model's fields, e.g. ``A`` and ``B``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ..learning import History

__all__ = ["window_stats", "run_metrics", "stats"]

#: A named test on a window's states (rows: steps): which steps violate it.
Violations = Mapping[str, Callable[[np.ndarray], np.ndarray]]


def stats(x: np.ndarray) -> dict[str, float]:
    """``mean``, ``median``, ``std``, ``mean_abs`` and ``n`` of the finite entries of ``x``."""
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "std": float("nan"),
                "mean_abs": float("nan"), "n": 0}
    return {
        "mean": float(x.mean()), "median": float(np.median(x)), "std": float(x.std()),
        "mean_abs": float(np.abs(x).mean()), "n": int(x.size),
    }


def _window(history, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States, stage costs and TD errors of steps ``[start, stop)`` (in memory or on disk)."""
    if hasattr(history, "read"):  # HistoryReader: read only the window
        d = history.read(start, stop, ("states", "costs", "td_errors"))
        return d["states"], d["costs"], d["td_errors"]
    sl = slice(start, stop)
    return history.states[sl], history.costs[sl], history.td_errors[sl]


def _theta_at(history, k: int) -> np.ndarray:
    if hasattr(history, "theta_at"):
        return history.theta_at(k)
    return history.theta[k]


def _cost_mean(history) -> float:
    """Mean stage cost of the run, exactly rounded sum (the same in memory and in chunks)."""
    n = history.n
    if n == 0:
        return float("nan")
    if hasattr(history, "cost_sum"):
        return history.cost_sum() / n
    return math.fsum(history.costs[:n].tolist()) / n


def window_stats(history: History, frac: float = 0.1, *,
                 violations: Violations | None = None) -> dict[str, Any]:
    """Stage cost, TD error and violations over the first and last ``frac`` of steps.

    ``history`` is a :class:`~lqmpc.learning.History` or a chunked
    :class:`~lqmpc.experiments.HistoryReader` (only the two windows are read from disk).
    ``violations`` maps a name to a test ``states -> bool per step``: each gets its count
    per window; the first also gets ``violation_rate``.
    """
    n = history.n
    w = max(1, int(round(frac * n)))
    out: dict[str, Any] = {"window_steps": w}
    for name, (a, b) in (("early", (0, w)), ("late", (n - w, n))):
        states, costs, td = _window(history, a, b)
        entry: dict[str, Any] = {"stage_cost": stats(costs), "td_error": stats(td)}
        for i, (vname, test) in enumerate((violations or {}).items()):
            bad = np.asarray(test(states), dtype=bool)
            entry[vname] = int(np.count_nonzero(bad))
            if i == 0:
                entry["violation_rate"] = float(np.mean(bad))
        out[name] = entry
    return out


def _named(labels, vec) -> dict[str, float]:
    return {lab: float(v) for lab, v in zip(labels, vec, strict=True)}


def run_metrics(
    history: History, config: dict[str, Any], *, counters: Any = None,
    wall_time: float | None = None, frac: float = 0.1, violations: Violations | None = None,
    reference: Mapping[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """All metrics of one run (JSON-ready).

    Parameters
    ----------
    history : History or HistoryReader
        The recorded run (in memory, or chunks on disk: read window by window).
    config : dict
        The run's configuration (stored alongside).
    counters : Counters, optional
        The agent's event counts.
    wall_time : float, optional
        Seconds of learning (stored under ``"timing"`` with steps per second).
    frac : float
        Fraction of steps of the early and late windows (default 10 %).
    violations : mapping, optional
        Named tests on the states (see :func:`window_stats`).
    reference : mapping, optional
        The real values of model fields (e.g. ``{"A": A_true, "B": B_true}``): their
        initial and final distance to the learned ones goes to ``model_vs_real``.
    """
    labels = list(history.labels)
    th0, th1 = _theta_at(history, 0), _theta_at(history, history.n)
    m: dict[str, Any] = {
        "config": config,
        "steps": int(history.n),
        "windows": window_stats(history, frac, violations=violations),
        "stage_cost_total_mean": _cost_mean(history),
        "initial_theta": _named(labels, th0),
        "final_theta": _named(labels, th1),
    }
    if counters is not None:
        m["counters"] = dict(counters._asdict())
    db = {lab: th1[i] - th0[i] for i, lab in enumerate(labels) if lab.startswith("b[")}
    if db:
        m["b_change"] = db
        m["b_change_ratio_first_over_second"] = (
            float(abs(db["b[0]"]) / abs(db["b[1]"])) if db.get("b[1]") else float("inf")
        )
    model: dict[str, Any] = {}
    for name, true in (reference or {}).items():
        idx = [i for i, lab in enumerate(labels) if lab.startswith(name + "[")]
        if not idx:
            continue
        shape = true.shape
        init = th0[idx].reshape(shape)
        final = th1[idx].reshape(shape)
        model[name] = {
            "initial": init.tolist(), "final": final.tolist(), "real": true.tolist(),
            "distance_initial": float(np.linalg.norm(init - true)),
            "distance_final": float(np.linalg.norm(final - true)),
        }
    if model:
        m["model_vs_real"] = model
    if wall_time is not None:
        m["timing"] = {
            "wall_time_s": float(wall_time),
            "steps_per_second": float(history.n / wall_time) if wall_time > 0 else None,
        }
    return m
