"""Metrics of a learning run of the linear example (what section "Linear MPC" reports).

Everything in :func:`run_metrics` except the ``"timing"`` entry is a deterministic function of
the recorded history, so the same seed gives identical metrics.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..envs import PaperLinearSystem
from ..learning import History

__all__ = ["window_stats", "run_metrics", "comparison_table", "aggregate_metrics"]


def _stats(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "std": float("nan"),
                "mean_abs": float("nan"), "n": 0}
    return {
        "mean": float(x.mean()), "median": float(np.median(x)), "std": float(x.std()),
        "mean_abs": float(np.abs(x).mean()), "n": int(x.size),
    }


def _window(history, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x₁``, stage costs and TD errors of steps ``[start, stop)`` (in memory or on disk)."""
    if hasattr(history, "read"):  # HistoryReader: read only the window
        d = history.read(start, stop, ("states", "costs", "td_errors"))
        return d["states"][:, 0], d["costs"], d["td_errors"]
    sl = slice(start, stop)
    return history.states[sl, 0], history.costs[sl], history.td_errors[sl]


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


def window_stats(history: History, frac: float = 0.1) -> dict[str, Any]:
    """Stage cost, TD error and x₁ ≥ 0 violations over the first and last ``frac`` of steps.

    ``history`` is a :class:`~lqmpc.learning.History` or a chunked
    :class:`~lqmpc.experiments.HistoryReader` (only the two windows are read from disk).
    """
    n = history.n
    w = max(1, int(round(frac * n)))
    out: dict[str, Any] = {"window_steps": w}
    for name, (a, b) in (("early", (0, w)), ("late", (n - w, n))):
        x1, costs, td = _window(history, a, b)
        out[name] = {
            "stage_cost": _stats(costs),
            "td_error": _stats(td),
            "violations_x1_ge_0": int(np.count_nonzero(x1 < 0)),
            "violation_rate": float(np.mean(x1 < 0)),
        }
    return out


def _named(labels, vec) -> dict[str, float]:
    return {lab: float(v) for lab, v in zip(labels, vec, strict=True)}


def run_metrics(
    history: History, config: dict[str, Any], *, counters: Any = None,
    wall_time: float | None = None, frac: float = 0.1,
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
    """
    labels = list(history.labels)
    th0, th1 = _theta_at(history, 0), _theta_at(history, history.n)
    m: dict[str, Any] = {
        "config": config,
        "steps": int(history.n),
        "windows": window_stats(history, frac),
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
    real = {"A": PaperLinearSystem.A_TRUE, "B": PaperLinearSystem.B_TRUE}
    model: dict[str, Any] = {}
    for name, true in real.items():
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


def comparison_table(results: dict[str, dict[str, Any]]) -> tuple[str, dict[str, Any]]:
    """Side-by-side table of several runs' key metrics (markdown and a dict)."""
    rows = [
        ("stage cost, first 10 %", lambda m: m["windows"]["early"]["stage_cost"]["mean"]),
        ("stage cost, last 10 %", lambda m: m["windows"]["late"]["stage_cost"]["mean"]),
        ("TD error mean, first 10 %", lambda m: m["windows"]["early"]["td_error"]["mean"]),
        ("TD error mean, last 10 %", lambda m: m["windows"]["late"]["td_error"]["mean"]),
        ("mean abs TD error, last 10 %", lambda m: m["windows"]["late"]["td_error"]["mean_abs"]),
        ("x1 < 0, first 10 %", lambda m: m["windows"]["early"]["violations_x1_ge_0"]),
        ("x1 < 0, last 10 %", lambda m: m["windows"]["late"]["violations_x1_ge_0"]),
        ("stage cost, whole run", lambda m: m["stage_cost_total_mean"]),
    ]
    if all("evaluation" in m for m in results.values()):
        rows += [
            (f"held-out greedy stage cost, {w} θ",
             lambda m, w=w: m["evaluation"][w]["stage_cost"]) for w in ("start", "learned")
        ] + [
            (f"held-out greedy x1 < 0, {w} θ",
             lambda m, w=w: m["evaluation"][w]["violations_x1_ge_0"])
            for w in ("start", "learned")
        ]
    names = list(results)
    table: dict[str, Any] = {}
    lines = ["| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, fn in rows:
        vals = [fn(results[n]) for n in names]
        table[label] = dict(zip(names, vals, strict=True))
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in vals]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", table


def aggregate_metrics(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and standard deviation across seeds of the window statistics."""
    def collect(fn):
        v = np.array([fn(m) for m in per_seed], dtype=float)
        return {"mean": float(v.mean()), "std": float(v.std()), "values": v.tolist()}

    out: dict[str, Any] = {"seeds": [m["config"]["seed"] for m in per_seed]}
    for w in ("early", "late"):
        out[w] = {
            "stage_cost": collect(lambda m, w=w: m["windows"][w]["stage_cost"]["mean"]),
            "td_error": collect(lambda m, w=w: m["windows"][w]["td_error"]["mean"]),
            "violations_x1_ge_0": collect(lambda m, w=w: m["windows"][w]["violations_x1_ge_0"]),
        }
    return out
