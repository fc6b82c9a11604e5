"""The evaporator's runs: learning on the generic runner, held-out evaluation, seeds."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...evaporator import X_LB
from ...exceptions import ParameterError
from ...learning.rules import ProjectionState
from ...nmpc import NMPCTheta
from ..io import json_ready, write_json
from ..lock import FolderLock
from ..progress import Progress, StepReporter, progress_scope
from ..runner import greedy_rollout, run_agent
from .agents import build, build_agent
from .config import FULL_RUN, EvaporatorConfig, theta_scales
from .figures import plot_closed_loop, plot_learning

__all__ = ["run_learning", "closed_loop", "evaluate", "run_seed", "reproduce_evaporator",
           "summary_line", "HISTORY_KEYS"]

Array = NDArray[np.float64]

#: The history arrays of a result (and of ``history.npz``), from the recorder's fields.
HISTORY_KEYS = {"theta": "theta", "td": "td_errors", "cost": "costs", "x": "states",
                "u": "actions", "flags": "flags"}


def _projections(state: Any) -> int:
    """Projections counted by the :class:`~lqmpc.learning.rules.ProjectionState` in a state."""
    if isinstance(state, ProjectionState):
        return int(state.projections)
    if isinstance(state, tuple) and not hasattr(state, "_fields"):
        return sum(_projections(s) for s in state)
    return 0


def run_learning(
    config: EvaporatorConfig,
    out: Path | None = None,
    *,
    checkpoint_every: int = 500,
    resume: bool = False,
    progress: bool | Callable[[int, int], None] = False,
    desc: str = "",
) -> dict[str, Any]:
    """Learn for ``config.steps`` steps with the agent of ``config``; return the run.

    Batch Q-learning or batch DPG (``config.algorithm``), built by
    :func:`~lqmpc.experiments.evaporator.build_agent` and run by
    :func:`lqmpc.experiments.run_agent`.

    Parameters
    ----------
    config : EvaporatorConfig
        The run.
    out : Path, optional
        Output folder of the checkpoints (``checkpoint.json``) and the chunked history
        (``history/``); None: in memory only.
    checkpoint_every : int
        Steps between checkpoints (0: only at the end).
    resume : bool
        Continue from ``out/checkpoint.json`` if it exists (same config required). The NMPC's
        warm starts are rebuilt by replaying the last solves: a resumed run agrees with an
        uninterrupted one to the SQP tolerance, not bit for bit.
    progress : bool or callable
        A progress bar, or ``progress(k, steps)`` after every chunk of steps.
    desc : str
        Label of the progress bar.

    Returns
    -------
    dict
        ``theta0``/``theta`` (:class:`NMPCTheta`), ``hist`` (arrays ``theta (k+1, n)``,
        ``td``, ``cost``, ``x``, ``u``, ``flags``), ``counters``, ``labels``, ``wall_s``,
        ``diverged`` (None, or the message).
    """
    parts = build(config)
    agent = build_agent(config, parts)
    theta0 = agent.theta
    res = run_agent(agent, config.steps, out, config=config.to_dict(),
                    checkpoint_every=checkpoint_every, resume=resume, progress=progress,
                    desc=desc or f"{config.algorithm} seed {config.seed}")
    arrays = res.history.to_arrays()
    counters = dict(agent.counters._asdict())
    counters["pd_projections"] = _projections(agent._rule_state)
    return {
        "theta0": theta0,
        "theta": agent.theta,
        "hist": {key: np.asarray(arrays[field]) for key, field in HISTORY_KEYS.items()},
        "counters": counters,
        "labels": theta0.labels(),
        "wall_s": res.wall_time,
        "diverged": res.diverged,
    }


def closed_loop(config: EvaporatorConfig, theta: NMPCTheta, env_seed: int) -> dict[str, Array]:
    """Greedy closed loop of ``θ`` on the plant seeded with ``env_seed`` (a fresh ENMPC).

    Before the first successful solve the steady-state input of the economic tuning is
    applied; a failed solve keeps the last input (counted in ``failed_solves``).
    """
    parts = build(config)
    r = greedy_rollout(parts["behaviour"], theta, parts["env"], config.eval_steps, env_seed,
                       u_start=parts["tune"].u_s, info_keys=("economic_cost",), copy_env=False)
    return {"x": r.states[:-1], "u": r.actions, "economic_cost": r.infos["economic_cost"],
            "cost": r.costs, "failed_solves": np.array(r.failed_solves)}


def evaluate(config: EvaporatorConfig, theta0: NMPCTheta, theta: NMPCTheta) -> dict[str, Any]:
    """Nominal vs learned θ on ``config.eval_episodes`` held-out noise realisations.

    Plant seeds ``10_000 + 100·seed + e`` never occur in learning (which uses ``seed``).
    """
    per = []
    for e in range(config.eval_episodes):
        es = 10_000 + 100 * config.seed + e
        nom = closed_loop(config, theta0, es)
        rl = closed_loop(config, theta, es)
        per.append({"env_seed": es, "nominal": nom, "rl": rl})
    def agg(key, which):
        return float(np.mean([p[which][key].mean() for p in per]))
    def agg_x2(which):
        return float(np.mean([p[which]["x"][:, 0].mean() for p in per]))
    def viol(which):
        return float(np.mean([np.maximum(0.0, X_LB[0] - p[which]["x"][:, 0]).mean()
                              for p in per]))
    out = {
        "episodes": per,
        "nominal": {"economic_cost": agg("economic_cost", "nominal"),
                    "cost": agg("cost", "nominal"), "X2": agg_x2("nominal"),
                    "X2_violation": viol("nominal")},
        "rl": {"economic_cost": agg("economic_cost", "rl"), "cost": agg("cost", "rl"),
               "X2": agg_x2("rl"), "X2_violation": viol("rl")},
    }
    n, r = out["nominal"], out["rl"]
    out["improvement_pct"] = {
        "economic_cost": 100.0 * (n["economic_cost"] - r["economic_cost"]) / n["economic_cost"],
        "cost": 100.0 * (n["cost"] - r["cost"]) / n["cost"],
    }
    out["X2_difference"] = r["X2"] - n["X2"]
    return out


def run_seed(
    config: EvaporatorConfig,
    out: Path,
    *,
    checkpoint_every: int = 500,
    resume: bool = False,
    figures: bool = True,
    progress: bool | Callable[[int, int], None] = False,
) -> dict[str, Any]:
    """Learn, evaluate and write ``metrics.json`` (+ figures, θ) for one seed to ``out``.

    ``progress`` is passed to :func:`run_learning`; a
    :class:`~lqmpc.experiments.progress.StepReporter` also gets the seed's one-line summary
    when it is done.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = run_learning(config, out, checkpoint_every=checkpoint_every, resume=resume,
                       progress=progress, desc=f"seed {config.seed}")
    if res["diverged"] is not None:
        m = {"config": config.to_dict(), "diverged": res["diverged"]}
        write_json(out / "metrics.json", m)
        if isinstance(progress, StepReporter):
            progress.finish(f"seed {config.seed}: diverged: {res['diverged']}")
        return m
    t1 = time.perf_counter()
    ev = evaluate(config, res["theta0"], res["theta"]) if config.eval_steps else None
    eval_wall = time.perf_counter() - t1
    th = res["hist"]["theta"]
    scales = theta_scales(res["theta0"])
    rel = np.abs(th[-1] - th[0]) / scales
    td = res["hist"]["td"]
    td = td[np.isfinite(td)]  # DPG has no TD error in its first batch; skipped steps neither
    n_tail = max(1, min(1000, td.size // 4))
    first, last = td[:n_tail], td[-n_tail:]
    m: dict[str, Any] = {
        "config": config.to_dict(),
        "counters": res["counters"],
        "learning_wall_s": res["wall_s"],
        "eval_wall_s": eval_wall,
        "s_per_step": res["wall_s"] / max(1, config.steps),
        "theta_rel_change_max": float(rel.max()),
        "theta_rel_change": dict(zip(res["labels"], rel.tolist(), strict=True)),
        "td_mean_first": float(first.mean()) if td.size else float("nan"),
        "td_mean_last": float(last.mean()) if td.size else float("nan"),
        "td_abs_mean_first": float(np.abs(first).mean()) if td.size else float("nan"),
        "td_abs_mean_last": float(np.abs(last).mean()) if td.size else float("nan"),
        "min_eigenvalues_final": res["theta"].min_eigenvalues(),
        "train_X2_mean": float(res["hist"]["x"][:, 0].mean()),
    }
    if ev is not None:
        m["evaluation"] = {k: v for k, v in ev.items() if k != "episodes"}
    write_json(out / "metrics.json", json_ready(m))
    write_json(out / "theta.json",
               {"initial": res["theta0"].to_dict(), "learned": res["theta"].to_dict()})
    np.savez_compressed(out / "history.npz", **res["hist"])
    if figures:
        plot_learning(res, out, scales)
        if ev is not None:
            plot_closed_loop(ev, out)
    if isinstance(progress, StepReporter):
        progress.finish(summary_line(m))
    return m


def summary_line(metrics: dict[str, Any]) -> str:
    """One line on a finished seed: steps, time, TD error first → last, held-out result."""
    cfg = metrics["config"]
    line = (f"seed {cfg['seed']}: {cfg['steps']} steps in {metrics['learning_wall_s']:.1f} s; "
            f"TD error {metrics['td_mean_first']:.3g} → {metrics['td_mean_last']:.3g}")
    ev = metrics.get("evaluation")
    if ev is not None:
        line += (f"; held-out cost {ev['improvement_pct']['cost']:+.2f} % lower than nominal, "
                 f"X2 {ev['X2_difference']:+.3g}")
    return line


def _run_one(args):
    config, out, kw = args
    return run_seed(config, out, **kw)


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0,
            "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


def reproduce_evaporator(
    config: EvaporatorConfig,
    seeds: list[int],
    out: Path,
    *,
    jobs: int = 1,
    checkpoint_every: int = 500,
    resume: bool = False,
    figures: bool = True,
    progress: bool | str | Progress = True,
) -> dict[str, Any]:
    """Run ``seeds`` (in ``jobs`` processes), write ``out/seed-K/`` and ``out/metrics.json``.

    Returns the summary: per-seed improvement (economic cost and total cost, %), X2
    difference, and their mean/std/min/max across seeds. ``progress``: one bar over the
    steps of every seed, fed by the workers (see
    :func:`lqmpc.experiments.linear.reproduce_linear`).
    """
    out = Path(out)
    seeds = [int(s) for s in seeds]
    if len(set(seeds)) != len(seeds) or not seeds:
        raise ParameterError(f"seeds must be distinct and at least one; got {seeds}")
    with FolderLock(out):
        return _reproduce(config, seeds, out, jobs, checkpoint_every, resume, figures,
                          progress)


def _reproduce(config: EvaporatorConfig, seeds: list[int], out: Path, jobs: int,
               checkpoint_every: int, resume: bool, figures: bool, progress: Any
               ) -> dict[str, Any]:
    t0 = time.perf_counter()
    prog, scope = progress_scope(progress, desc=f"evaporator, {len(seeds)} seed(s)")
    with scope:
        tasks = [(dataclasses.replace(config, seed=s), out / f"seed-{s}",
                  {"checkpoint_every": checkpoint_every, "resume": resume, "figures": figures,
                   "progress": prog.add(f"seed {s}", config.steps)}) for s in seeds]
        if jobs > 1:  # joblib's processes (loky) also cap each worker's BLAS threads (to
            # cores // jobs), so parallel seeds do not oversubscribe the cores: two DPG seeds
            # on two cores ran at 4.5 ms per step, against 11 in a ProcessPoolExecutor
            from joblib import Parallel, delayed

            per = Parallel(n_jobs=jobs)(delayed(_run_one)(t) for t in tasks)
        else:
            per = [_run_one(t) for t in tasks]
    wall = time.perf_counter() - t0
    ok = [m for m in per if "evaluation" in m]
    summary: dict[str, Any] = {
        "config": {k: v for k, v in config.to_dict().items() if k != "seed"},
        "seeds": list(seeds),
        "wall_s": wall,
        "diverged": {s: m["diverged"] for s, m in zip(seeds, per, strict=True)
                     if "diverged" in m},
    }
    if ok:
        ev = [m["evaluation"] for m in ok]
        sps = float(np.mean([m["s_per_step"] for m in ok]))
        summary.update({
            "improvement_economic_cost_pct": _stats(
                [e["improvement_pct"]["economic_cost"] for e in ev]),
            "improvement_cost_pct": _stats([e["improvement_pct"]["cost"] for e in ev]),
            "X2_difference": _stats([e["X2_difference"] for e in ev]),
            "X2_violation_nominal": _stats([e["nominal"]["X2_violation"] for e in ev]),
            "X2_violation_rl": _stats([e["rl"]["X2_violation"] for e in ev]),
            "theta_rel_change_max": _stats([m["theta_rel_change_max"] for m in ok]),
            "s_per_learning_step": sps,
            "full_run_estimate_s": sps * FULL_RUN["steps"],
            "per_seed": {int(m["config"]["seed"]): {
                "improvement_pct": m["evaluation"]["improvement_pct"],
                "X2_difference": m["evaluation"]["X2_difference"],
                "counters": m["counters"]} for m in ok},
        })
    write_json(out / "metrics.json", json_ready(summary))
    return summary
