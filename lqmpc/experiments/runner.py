"""Run the linear example: learning with checkpoints, metrics, figures, variants, seeds.

Layout of an output folder (one seed)::

    out/
      metrics.json          both variants' metrics and the comparison
      comparison.md         side-by-side table: full θ vs no model adaptation
      full/                 θ = (V0, x̲, x̄, b, f, A, B)
        metrics.json  history.npz  checkpoint.pkl  trajectories.png  parameters.png  cost_td.png
        history/            the steps in chunk files (written during the run)
      no-model/             θ = (V0, x̲, x̄, f)
        ...

Memory stays constant however long the run: with an output folder the steps go to
``history/`` in chunks of ``history_chunk`` steps (:class:`~.store.ChunkedHistory`), the
checkpoints hold only the unwritten tail, the metrics read the first and last 10 % back
(exactly), ``history.npz`` is streamed from the chunks and the figures use a subsample of at
most ``FIGURE_POINTS`` steps.

With several seeds each seed gets ``out/seed-<k>/`` and ``out/`` holds the aggregated metrics
and the mean ± band figures. Checkpoints are written atomically (temporary file + rename), so a
killed run resumes from the last complete one and continues exactly (the agents' state
includes the plant and the random streams, and :meth:`load_state_dict` rebuilds the solvers'
warm starts).
"""

from __future__ import annotations

import json
import os
import pickle
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..exceptions import DivergenceError, ParameterError
from ..learning import History
from .config import NO_MODEL_LEARNABLE, LinearConfig, build_agent
from .metrics import aggregate_metrics, comparison_table, run_metrics
from .store import DEFAULT_CHUNK, FIELDS, ChunkedHistory, HistoryReader

__all__ = [
    "RunResult",
    "save_checkpoint",
    "load_checkpoint",
    "greedy_evaluation",
    "run_learning",
    "reproduce_linear",
    "reproduce_seeds",
    "VARIANTS",
]

CHECKPOINT = "checkpoint.pkl"
LAST_GOOD = "checkpoint-last-good.pkl"
HISTORY_DIR = "history"
#: Most time steps drawn per figure (every s-th step beyond it).
FIGURE_POINTS = 20_000
#: The two variants of the paper's linear example.
VARIANTS = ("full", "no-model")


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


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def save_checkpoint(path: Path, config: LinearConfig, agent,
                    history: History | ChunkedHistory, wall_time: float) -> None:
    """Write config, agent state and the recorded history to ``path`` atomically.

    An in-memory :class:`~lqmpc.learning.History` is stored whole (format 1); a
    :class:`~.store.ChunkedHistory` only by its layout and unwritten tail (format 2: the
    chunk files hold the rest), so a checkpoint costs the same at step 10⁵ as at step 10³.
    """
    path = Path(path)
    if isinstance(history, ChunkedHistory):
        hstate = history.state()
        folder = Path(history.folder)
        try:
            hstate["folder"] = str(folder.resolve().relative_to(path.parent.resolve()))
        except ValueError:
            hstate["folder"] = str(folder.resolve())
        fmt, hist = 2, hstate
    else:
        fmt, hist = 1, history.to_arrays()
    blob = pickle.dumps({
        "format": fmt,
        "config": config.to_dict(),
        "agent": agent.state_dict(),
        "history": hist,
        "wall_time": float(wall_time),
    })
    _atomic_write(path, blob)


class _CheckpointHistory(Mapping):
    """The ``history`` arrays of a format-2 checkpoint, read from its chunks on access."""

    def __init__(self, folder: Path, state: dict[str, Any]) -> None:
        self.state = state
        self._reader = HistoryReader(folder, n=int(state["n_flushed"]), tail=state["tail"])

    def __getitem__(self, key: str) -> np.ndarray:
        if key == "labels":
            return np.array(self._reader.labels)
        return self._reader.read(fields=(key,))[key]

    def __iter__(self):
        return iter((*FIELDS, "labels"))

    def __len__(self) -> int:
        return len(FIELDS) + 1


def _read_checkpoint(path: Path) -> dict[str, Any]:
    with open(path, "rb") as fh:
        data = pickle.load(fh)
    if not isinstance(data, dict) or data.get("format") not in (1, 2):
        raise ParameterError(f"{path} is not an lqmpc checkpoint")
    return data


def _history_folder(path: Path, state: dict[str, Any]) -> Path:
    folder = Path(state["folder"])
    return folder if folder.is_absolute() else Path(path).parent / folder


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    ``data["history"]`` maps the names of :meth:`~lqmpc.learning.History.to_arrays` to the
    recorded arrays; for a chunked history they are read from its chunk files on access.
    """
    data = _read_checkpoint(Path(path))
    if data["format"] == 2:
        state = data["history"]
        data["history"] = _CheckpointHistory(_history_folder(path, state), state)
    return data


def _history_from_arrays(arr: dict[str, np.ndarray], capacity: int) -> History:
    n = int(arr["costs"].size)
    labels = tuple(str(s) for s in arr["labels"])
    h = History(
        np.full((capacity, arr["states"].shape[1]), np.nan),
        np.full((capacity, arr["actions"].shape[1]), np.nan),
        np.full(capacity, np.nan), np.full(capacity, np.nan),
        np.zeros(capacity, dtype=np.uint8),
        np.full((capacity + 1, arr["theta"].shape[1]), np.nan), labels, n,
    )
    h.states[:n], h.actions[:n], h.costs[:n] = arr["states"], arr["actions"], arr["costs"]
    h.td_errors[:n], h.flags[:n] = arr["td_errors"], arr["flags"]
    h.theta[: n + 1] = arr["theta"]
    return h


def _start_history(config: LinearConfig, agent, out: Path | None, chunk: int):
    if out is None:
        history = History.allocate(config.steps, agent.mpc.nx, agent.mpc.nu, agent.theta)
        history.theta[0] = agent.theta_vector
        return history
    return ChunkedHistory(out / HISTORY_DIR, agent.mpc.nx, agent.mpc.nu, agent.theta,
                          chunk=chunk)


def _resume(ckpt: Path, config: LinearConfig, agent, out: Path | None, chunk: int):
    data = _read_checkpoint(ckpt)
    saved = LinearConfig.from_dict(data["config"])
    if saved.replace(steps=config.steps) != config:
        raise ParameterError(
            f"{ckpt} was written for a different configuration: {data['config']}"
        )
    agent.load_state_dict(data["agent"])
    if data["format"] == 2:
        state = data["history"]
        history = ChunkedHistory.restore(_history_folder(ckpt, state), state)
    else:  # a whole in-memory history: carry it over into chunks
        arr = data["history"]
        history = _start_history(config, agent, out, chunk)
        if isinstance(history, ChunkedHistory):
            history.theta0[:] = arr["theta"][0]
            history.__init__(history.folder, history.nx, history.nu,
                             agent.theta.unflatten(arr["theta"][0]), chunk=chunk)
            history.extend_arrays({**arr, "theta": arr["theta"][1:]})
        else:  # pragma: no cover - resume needs an output folder
            history = _history_from_arrays(arr, max(config.steps, arr["costs"].size))
    return history, float(data["wall_time"])



#: Offset of the held-out evaluation plant seed from the run's seed (``1000 + seed``).
EVAL_SEED_OFFSET = 1000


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
    import copy

    env = copy.deepcopy(agent.env)
    s, _ = env.reset(seed=int(seed))
    u = np.zeros(agent.mpc.nu)
    cost, viol, failed = 0.0, 0, 0
    for _ in range(int(steps)):
        sol = agent.mpc.value(s, theta)
        if sol.success:
            u = sol.u0
        else:
            failed += 1
        s, _, _, _, info = env.step(u)
        cost += float(info["cost"])
        viol += bool(s[0] < 0)
    return {"stage_cost": cost / max(int(steps), 1), "violations_x1_ge_0": viol,
            "failed_solves": failed, "steps": int(steps), "plant_seed": int(seed)}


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
        Write ``out/checkpoint.pkl`` every this many steps (0: only at the end).
    resume : bool
        Continue from ``out/checkpoint.pkl`` when it exists (its config must match).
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
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    agent = build_agent(config)
    elapsed = 0.0
    ckpt = None if out is None else out / CHECKPOINT
    if resume and ckpt is not None and ckpt.exists():
        history, elapsed = _resume(ckpt, config, agent, out, history_chunk)
    else:
        history = _start_history(config, agent, out, history_chunk)
    bar = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.steps, initial=history.n, desc=desc or config.algorithm,
                   unit="step", smoothing=0.1, mininterval=0.5)
    diverged = None
    next_ckpt = (history.n // checkpoint_every + 1) * checkpoint_every if checkpoint_every else 0
    try:
        while history.n < config.steps:
            n = min(chunk, config.steps - history.n)
            if checkpoint_every:
                n = min(n, next_ckpt - history.n)
            t0 = time.perf_counter()
            try:
                agent.run(n, history=history)
            except DivergenceError as exc:
                diverged = str(exc)
            elapsed += time.perf_counter() - t0
            if bar is not None:
                bar.n = history.n
                bar.refresh()
            elif callable(progress):
                progress(history.n, config.steps)
            if diverged is not None:
                if out is not None:
                    save_checkpoint(out / LAST_GOOD, config, agent, history, elapsed)
                    diverged += (f" — stopped at step {history.n}; last good state saved to "
                                 f"{out / LAST_GOOD}")
                break
            if checkpoint_every and history.n >= next_ckpt and ckpt is not None:
                save_checkpoint(ckpt, config, agent, history, elapsed)
                next_ckpt += checkpoint_every
    finally:
        if bar is not None:
            bar.close()
    if isinstance(history, ChunkedHistory):
        hist: History | HistoryReader = history.close()
    else:
        hist = history.trimmed()
    metrics = run_metrics(hist, config.to_dict(), counters=agent.counters, wall_time=elapsed)
    if diverged is not None:
        metrics["diverged"] = diverged
    elif eval_steps:
        seed = EVAL_SEED_OFFSET + config.seed
        metrics["evaluation"] = {
            "start": greedy_evaluation(agent, build_agent(config, reset=False).theta,
                                       eval_steps, seed),
            "learned": greedy_evaluation(agent, agent.theta, eval_steps, seed),
        }
    if out is not None:
        if diverged is None:
            save_checkpoint(ckpt, config, agent, history, elapsed)
        hist.export_npz(out / "history.npz")
        _write_json(out / "metrics.json", metrics)
        if figures:
            from .figures import plot_run

            plot_run(hist.to_arrays(max_points=FIGURE_POINTS), out, title=desc)
    return RunResult(metrics, hist, out, diverged)


def _write_json(path: Path, obj: Any) -> None:
    _atomic_write(Path(path), (json.dumps(obj, indent=2, default=_json_default) + "\n").encode())


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def _variant_config(config: LinearConfig, variant: str) -> LinearConfig:
    if variant == "full":
        return config
    return config.replace(learnable=NO_MODEL_LEARNABLE)


def _run_variant(config, variant, out, checkpoint_every, resume, progress, figures=True,
                 eval_steps=0):
    res = run_learning(
        _variant_config(config, variant), None if out is None else Path(out) / variant,
        checkpoint_every=checkpoint_every, resume=resume, progress=progress,
        desc=f"{variant} (seed {config.seed})", figures=figures, eval_steps=eval_steps,
    )
    return res.metrics


def reproduce_linear(
    config: LinearConfig,
    out: Path,
    *,
    variants: Sequence[str] = VARIANTS,
    checkpoint_every: int = 0,
    resume: bool = False,
    progress: bool = True,
    jobs: int = 1,
    figures: bool = True,
    eval_steps: int = 0,
) -> dict[str, Any]:
    """Run the variants of the linear example for one seed and compare them.

    Returns the summary written to ``out/metrics.json``: each variant's metrics and the
    comparison table (also in ``out/comparison.md``). ``eval_steps``: see
    :func:`run_learning` (the held-out greedy evaluation then joins the table).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if jobs > 1 and len(variants) > 1:
        from joblib import Parallel, delayed

        ms = Parallel(n_jobs=min(jobs, len(variants)))(
            delayed(_run_variant)(config, v, out, checkpoint_every, resume, False, figures,
                                  eval_steps)
            for v in variants
        )
        results = dict(zip(variants, ms, strict=True))
    else:
        results = {v: _run_variant(config, v, out, checkpoint_every, resume, progress, figures,
                                   eval_steps)
                   for v in variants}
    md, table = comparison_table(results)
    summary = {"variants": results, "comparison": table}
    _write_json(out / "metrics.json", summary)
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
    progress: bool = True,
    seed_figures: bool = False,
) -> dict[str, Any]:
    """Run several seeds in parallel (joblib) and aggregate them (mean ± band figures).

    Per-seed figures are written only with ``seed_figures``; the band figures always.
    """
    from joblib import Parallel, delayed

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(s, v) for s in seeds for v in variants]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks), desc="runs", unit="run")
    results: dict[tuple[int, str], dict] = {}
    par = Parallel(n_jobs=jobs, return_as="generator")
    gen = par(
        delayed(_run_variant)(config.replace(seed=s), v, out / f"seed-{s}", checkpoint_every,
                              resume, False, seed_figures)
        for s, v in tasks
    )
    for (s, v), m in zip(tasks, gen, strict=True):
        results[(s, v)] = m
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    from .figures import plot_seeds

    summary: dict[str, Any] = {"config": config.to_dict(), "seeds": list(seeds), "variants": {}}
    for v in variants:
        per_seed = [results[(s, v)] for s in seeds]
        summary["variants"][v] = aggregate_metrics(per_seed)
        arrays = [dict(np.load(out / f"seed-{s}" / v / "history.npz")) for s in seeds]
        plot_seeds(arrays, out / v, title=f"{v}, {len(seeds)} seeds")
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
    _write_json(out / "metrics.json", summary)
    return summary
