"""The paper's linear example on the generic runner: learning, metrics, figures, seeds.

Layout of an output folder (one seed)::

    out/
      metrics.json          both variants' metrics and the comparison
      comparison.md         side-by-side table: full θ vs no model adaptation
      full/                 θ = (V0, x̲, x̄, b, f, A, B)
        metrics.json  history.npz  checkpoint.json  trajectories.png  parameters.png  cost_td.png
        history/            the steps in chunk files (written during the run)
      no-model/             θ = (V0, x̲, x̄, f)
        ...

Memory stays constant however long the run: the steps go to ``history/`` in chunks
(:func:`~.runner.run_agent`), the metrics read the first and last 10 % back (exactly),
``history.npz`` is streamed from the chunks and the figures use a subsample of at most
:data:`FIGURE_POINTS` steps. With several seeds each seed gets ``out/seed-<k>/`` and ``out/``
holds the aggregated metrics and the mean ± band figures.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..envs import PaperLinearSystem
from ..exceptions import ParameterError
from ..learning import History
from .config import NO_MODEL_LEARNABLE, LinearConfig, build_agent
from .figures import Bounds
from .io import write_json
from .lock import FolderLock
from .metrics import run_metrics
from .progress import Progress, StepReporter, progress_scope
from .runner import greedy_rollout, run_agent
from .store import DEFAULT_CHUNK, HistoryReader

__all__ = [
    "RunResult",
    "backend_record",
    "greedy_evaluation",
    "run_learning",
    "reproduce_linear",
    "reproduce_seeds",
    "comparison_table",
    "aggregate_metrics",
    "summary_line",
    "VARIANTS",
    "VIOLATIONS",
    "PAPER_BOUNDS",
    "EVAL_SEED_OFFSET",
    "FIGURE_POINTS",
]

#: Most time steps drawn per figure (every s-th step beyond it).
FIGURE_POINTS = 20_000
#: The two variants of the paper's linear example.
VARIANTS = ("full", "no-model")
#: The constraint the paper counts: ``x₁ ≥ 0`` (a violation is ``x₁ < 0``).
VIOLATIONS = {"violations_x1_ge_0": lambda x: np.asarray(x)[:, 0] < 0}
#: Offset of the held-out evaluation plant seed from the run's seed (``1000 + seed``).
EVAL_SEED_OFFSET = 1000


def _reference() -> dict[str, float]:
    ref = {}
    for name, true in (("A", PaperLinearSystem.A_TRUE), ("B", PaperLinearSystem.B_TRUE)):
        for idx in np.ndindex(true.shape):
            ref[f"{name}[{','.join(map(str, idx))}]"] = float(true[idx])
    return ref


#: What the figures of the linear example draw: the plant's bounds, the real A and B.
PAPER_BOUNDS = Bounds(x_lb=PaperLinearSystem.X_LB, x_ub=PaperLinearSystem.X_UB,
                      u_lb=[-1.0], u_ub=[1.0], reference=_reference())


class RunResult(NamedTuple):
    """Outcome of :func:`run_learning`.

    ``history`` is an in-memory :class:`~lqmpc.learning.History` when the run had no output
    folder, otherwise a :class:`~.store.HistoryReader` of its chunks (same attributes,
    loaded from disk on access).
    """

    metrics: dict[str, Any]
    history: History | HistoryReader
    out: Path | None
    diverged: str | None


def greedy_evaluation(agent, theta, steps: int, seed: int) -> dict[str, Any]:
    """Run ``πθ`` greedily on a fresh copy of the agent's plant; mean stage cost, violations.

    The plant is reset with ``seed`` (held out: :func:`run_learning` uses
    ``EVAL_SEED_OFFSET + config.seed``), so two θ evaluated with the same seed see the same
    noise (the plant draws its noise independently of the action). A failed solve keeps the
    previous input (counted in ``failed_solves``).

    Returns
    -------
    dict
        ``stage_cost`` (mean of the plant's stage cost ``L``), ``violations_x1_ge_0`` (steps
        with ``x₁ < 0`` after the step), ``failed_solves``, ``steps``, ``plant_seed``.
    """
    r = greedy_rollout(agent.mpc, theta, agent.env, steps, seed)
    viol = int(np.count_nonzero(r.states[1:, 0] < 0))
    return r.summary(violations_x1_ge_0=viol, plant_seed=int(seed))


def run_learning(
    config: LinearConfig,
    out: Path | None = None,
    *,
    checkpoint_every: int = 0,
    resume: bool = False,
    progress: bool | Callable[[int, int], None] = False,
    chunk: int = 250,
    desc: str = "",
    figures: bool = True,
    history_chunk: int = DEFAULT_CHUNK,
    eval_steps: int = 0,
) -> RunResult:
    """Learn for ``config.steps`` steps; write metrics, history, figures into ``out``.

    Parameters
    ----------
    config : LinearConfig
        The run.
    out : Path, optional
        Output folder (nothing is written if None; the history is then kept in memory).
    checkpoint_every : int
        Write ``out/checkpoint.json`` every this many steps (0: only at the end).
    resume : bool
        Continue from ``out/checkpoint.json`` when it exists (its config must match).
    progress : bool or callable
        A tqdm progress bar, or ``progress(done, total)`` called after every chunk.
    chunk : int
        Steps between progress updates.
    desc : str
        Label of the progress bar.
    figures : bool
        Write the three PNG figures (from at most :data:`FIGURE_POINTS` steps).
    history_chunk : int
        Steps per history chunk file in ``out/history/`` (the most steps held in memory).
    eval_steps : int
        After learning, run the start and the learned θ greedily for this many steps on the
        same held-out noise (plant seed ``EVAL_SEED_OFFSET + seed``, no exploration):
        ``metrics["evaluation"]`` (:func:`greedy_evaluation`). 0: none.

    Returns
    -------
    RunResult
        ``diverged`` holds the divergence message if the run stopped early (the last good
        state is then in ``out/checkpoint-last-good.pkl``).
    """
    if int(eval_steps) != eval_steps or eval_steps < 0:
        raise ParameterError(f"eval_steps must be a non-negative integer; got {eval_steps!r}")
    out = None if out is None else Path(out)
    agent = build_agent(config)
    res = run_agent(agent, config.steps, out, config=config.to_dict(),
                    checkpoint_every=checkpoint_every, resume=resume, progress=progress,
                    chunk=chunk, desc=desc or config.algorithm, history_chunk=history_chunk)
    hist = res.history
    metrics = run_metrics(hist, config.to_dict(), counters=agent.counters,
                          wall_time=res.wall_time, violations=VIOLATIONS,
                          reference={"A": PaperLinearSystem.A_TRUE,
                                     "B": PaperLinearSystem.B_TRUE})
    metrics["backend"] = backend_record(agent, config.backend)
    if res.diverged is not None:
        metrics["diverged"] = res.diverged
    elif eval_steps:
        seed = EVAL_SEED_OFFSET + config.seed
        # each θ runs on a freshly built scheme, so that the evaluation depends on (config, θ)
        # only, not on the warm starts the learning left in the solver
        fresh = build_agent(config, reset=False)
        metrics["evaluation"] = {
            "start": greedy_evaluation(fresh, fresh.theta, eval_steps, seed),
            "learned": greedy_evaluation(build_agent(config, reset=False), agent.theta,
                                         eval_steps, seed),
        }
    if out is not None:
        hist.export_npz(out / "history.npz")
        write_json(out / "metrics.json", metrics)
        if figures:
            from .figures import plot_run

            plot_run(hist.to_arrays(max_points=FIGURE_POINTS), out, title=desc,
                     bounds=PAPER_BOUNDS)
    return RunResult(metrics, hist, out, res.diverged)


def backend_record(agent: Any, asked: str) -> dict[str, Any]:
    """How the run took its steps: ``metrics["backend"]`` of :func:`run_learning`.

    ``asked`` (the config's backend), ``used`` (``"compiled"`` or ``"python"``, as at the end
    of the run) and ``reason`` (why the Python path; None if compiled). The same for a
    resumed run as for an uninterrupted one.
    """
    return {"asked": asked, "used": agent.backend_in_use,
            "reason": getattr(agent, "backend_reason", None)}


def summary_line(label: str, metrics: dict[str, Any]) -> str:
    """One line on a finished run: steps, time, stage cost and TD error first → last 10 %."""
    w = metrics["windows"]
    wall = metrics.get("timing", {}).get("wall_time_s")
    took = f" in {wall:.1f} s" if wall is not None else ""
    line = (f"{label}: {metrics['steps']} steps{took}; stage cost "
            f"{w['early']['stage_cost']['mean']:.4g} → {w['late']['stage_cost']['mean']:.4g}, "
            f"TD error {w['early']['td_error']['mean']:.3g} → "
            f"{w['late']['td_error']['mean']:.3g}, x1 < 0 {w['early']['violations_x1_ge_0']} → "
            f"{w['late']['violations_x1_ge_0']} (first → last 10 %)")
    if metrics.get("diverged"):
        line += f"; diverged: {metrics['diverged']}"
    return line


def _variant_config(config: LinearConfig, variant: str) -> LinearConfig:
    if variant == "full":
        return config
    return config.replace(learnable=NO_MODEL_LEARNABLE)


def _run_variant(config, variant, out, checkpoint_every, resume, progress, figures=True,
                 eval_steps=0):
    desc = f"{variant} (seed {config.seed})"
    res = run_learning(
        _variant_config(config, variant), None if out is None else Path(out) / variant,
        checkpoint_every=checkpoint_every, resume=resume, progress=progress,
        desc=desc, figures=figures, eval_steps=eval_steps,
    )
    if isinstance(progress, StepReporter):
        progress.finish(summary_line(desc, res.metrics))
    return res.metrics


def reproduce_linear(
    config: LinearConfig,
    out: Path,
    *,
    variants: Sequence[str] = VARIANTS,
    checkpoint_every: int = 0,
    resume: bool = False,
    progress: bool | str | Progress = True,
    jobs: int = 1,
    figures: bool = True,
    eval_steps: int = 0,
) -> dict[str, Any]:
    """Run the variants of the linear example for one seed and compare them.

    Returns the summary written to ``out/metrics.json``: each variant's metrics and the
    comparison table (also in ``out/comparison.md``). ``eval_steps``: see
    :func:`run_learning` (the held-out greedy evaluation then joins the table).
    ``progress``: one bar over the steps of every variant, fed by the workers when
    ``jobs > 1`` (a mode of :func:`~.progress.resolve_mode`: True is ``"auto"``, a bar on a
    terminal and one line per finished run otherwise; ``"lines"``; False: nothing), or a
    :class:`~.progress.Progress` to report to.
    """
    out = Path(out)
    with FolderLock(out):
        return _reproduce_linear(config, out, variants, checkpoint_every, resume, progress,
                                 jobs, figures, eval_steps)


def _reproduce_linear(config, out, variants, checkpoint_every, resume, progress, jobs,
                      figures, eval_steps) -> dict[str, Any]:
    prog, scope = progress_scope(progress, desc=f"linear example, seed {config.seed}")
    with scope:
        reps = [prog.add(f"{v} (seed {config.seed})", config.steps) for v in variants]
        if jobs > 1 and len(variants) > 1:
            from joblib import Parallel, delayed

            ms = Parallel(n_jobs=min(jobs, len(variants)))(
                delayed(_run_variant)(config, v, out, checkpoint_every, resume, rep, figures,
                                      eval_steps)
                for v, rep in zip(variants, reps, strict=True)
            )
            results = dict(zip(variants, ms, strict=True))
        else:
            results = {v: _run_variant(config, v, out, checkpoint_every, resume, rep, figures,
                                       eval_steps)
                       for v, rep in zip(variants, reps, strict=True)}
    md, table = comparison_table(results)
    summary = {"variants": results, "comparison": table}
    write_json(out / "metrics.json", summary)
    header = (f"# Linear example: {config.algorithm}, preset {config.preset}, "
              f"{config.steps} steps, seed {config.seed}\n\n")
    (out / "comparison.md").write_text(header + md)
    return summary


def reproduce_seeds(
    config: LinearConfig,
    seeds: Sequence[int],
    out: Path,
    *,
    variants: Sequence[str] = VARIANTS,
    checkpoint_every: int = 0,
    resume: bool = False,
    jobs: int = 1,
    progress: bool | str | Progress = True,
    seed_figures: bool = False,
) -> dict[str, Any]:
    """Run several seeds in parallel (joblib) and aggregate them (mean ± band figures).

    Per-seed figures are written only with ``seed_figures``; the band figures always.
    ``progress``: one bar over the steps of every run, as in :func:`reproduce_linear`.
    """
    from joblib import Parallel, delayed

    out = Path(out)
    seeds = list(seeds)
    if len(set(seeds)) != len(seeds) or not seeds:
        raise ParameterError(f"seeds must be distinct and at least one; got {seeds}")
    with FolderLock(out):
        return _reproduce_seeds(config, seeds, out, variants, checkpoint_every, resume, jobs,
                                progress, seed_figures, Parallel, delayed)


def _reproduce_seeds(config, seeds, out, variants, checkpoint_every, resume, jobs, progress,
                     seed_figures, Parallel, delayed) -> dict[str, Any]:
    tasks = [(s, v) for s in seeds for v in variants]
    results: dict[tuple[int, str], dict] = {}
    prog, scope = progress_scope(progress, desc=f"linear example, {len(seeds)} seeds")
    with scope:
        reps = [prog.add(f"{v} (seed {s})", config.steps) for s, v in tasks]
        try:
            par = Parallel(n_jobs=jobs, return_as="generator")
        except ValueError:  # a parallel_config backend without generators (Ray)
            par = Parallel(n_jobs=jobs)
        gen = par(
            delayed(_run_variant)(config.replace(seed=s), v, out / f"seed-{s}",
                                  checkpoint_every, resume, rep, seed_figures)
            for (s, v), rep in zip(tasks, reps, strict=True)
        )
        for (s, v), m in zip(tasks, gen, strict=True):
            results[(s, v)] = m
    from .figures import plot_seeds

    summary: dict[str, Any] = {"config": config.to_dict(), "seeds": list(seeds), "variants": {}}
    for v in variants:
        per_seed = [results[(s, v)] for s in seeds]
        summary["variants"][v] = aggregate_metrics(per_seed)
        arrays = [dict(np.load(out / f"seed-{s}" / v / "history.npz")) for s in seeds]
        plot_seeds(arrays, out / v, title=f"{v}, {len(seeds)} seeds", bounds=PAPER_BOUNDS)
    for s in seeds:
        md, _ = comparison_table({v: results[(s, v)] for v in variants})
        (out / f"seed-{s}" / "comparison.md").write_text(md)
    rows = ["| metric | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    for w in ("early", "late"):
        for key in ("stage_cost", "td_error", "violations_x1_ge_0"):
            cells = [
                f"{summary['variants'][v][w][key]['mean']:.4g} ± "
                f"{summary['variants'][v][w][key]['std']:.2g}" for v in variants
            ]
            rows.append(f"| {key} ({w} 10 %) | " + " | ".join(cells) + " |")
    (out / "comparison.md").write_text(
        f"# Linear example, {config.algorithm}, seeds {seeds[0]}..{seeds[-1]} "
        "(mean ± std)\n\n" + "\n".join(rows) + "\n"
    )
    write_json(out / "metrics.json", summary)
    return summary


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
