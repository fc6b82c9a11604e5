"""The one experiment runner: an agent, a number of steps, an output folder.

:func:`run_agent` takes any :class:`lqmpc.learning.Agent` (on any scheme and plant) and
learns for a number of steps with

* a chunked history on disk (``out/history/``, :class:`~.store.ChunkedHistory`), so memory
  stays constant however long the run;
* checkpoints every ``checkpoint_every`` steps (``out/checkpoint.json`` and its array file,
  atomic, data only, verified when read: :mod:`.checkpoint`) and an exact resume (the
  agent's state includes the plant and the random streams);
* an exclusive lock on ``out`` for the run (:class:`~.lock.FolderLock`);
* a progress bar (tqdm) or a progress callback — a
  :class:`~.progress.StepReporter` also gets the chunk's mean stage cost and TD error, which
  is how the workers of a parallel run feed one :class:`~.progress.Progress` bar;
* divergence handled: the run stops, the last good state goes to
  ``out/checkpoint-last-good.json`` and nothing recorded is lost.

:func:`greedy_rollout` runs a θ greedily on a copy of a plant (held-out evaluations). The
paper's examples are presets on these two: :mod:`lqmpc.experiments.linear` and
:mod:`lqmpc.experiments.evaporator`.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..exceptions import CheckpointError, DivergenceError, ParameterError
from ..learning import History
from ..learning.base import stage_cost
from ..learning.evaluate import plant_p
from .checkpoint import read_checkpoint, restore_history, save_checkpoint
from .io import json_default
from .lock import FolderLock
from .progress import StepReporter
from .store import DEFAULT_CHUNK, ChunkedHistory, HistoryReader

__all__ = [
    "CHECKPOINT",
    "LAST_GOOD",
    "HISTORY_DIR",
    "AgentRun",
    "run_agent",
    "Rollout",
    "greedy_rollout",
]

CHECKPOINT = "checkpoint.json"
LAST_GOOD = "checkpoint-last-good.json"
HISTORY_DIR = "history"


class AgentRun(NamedTuple):
    """Outcome of :func:`run_agent`.

    Attributes
    ----------
    history : History or HistoryReader
        The recorded steps: in memory without an output folder, else a reader of the chunks
        (same attributes, loaded from disk on access).
    wall_time : float
        Seconds of learning (a resumed run adds the checkpoint's).
    diverged : str or None
        The divergence message if the run stopped early.
    resumed_from : int
        Steps already taken when the run started (0: a fresh run).
    """

    history: History | HistoryReader
    wall_time: float
    diverged: str | None
    resumed_from: int


def _as_json(obj: Any) -> Any:
    """``obj`` as it reads back from JSON (tuples become lists), for comparisons."""
    return json.loads(json.dumps(obj, default=json_default))


class _StatsTap:
    """A recorder that forwards to ``inner`` and sums the stage costs and TD errors it sees."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self._sums = [0.0, 0, 0.0, 0]  # cost sum, count; finite TD sum, count

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def reserve(self, steps: int) -> None:
        self.inner.reserve(steps)

    def record(self, rec: Any, theta_after: Any) -> None:
        self.inner.record(rec, theta_after)
        sums = self._sums
        sums[0] += rec.cost
        sums[1] += 1
        if np.isfinite(rec.td_error):
            sums[2] += rec.td_error
            sums[3] += 1

    def extend(self, states, actions, costs, td_errors, flags, theta_after) -> None:
        self.inner.extend(states, actions, costs, td_errors, flags, theta_after)
        td = np.asarray(td_errors, dtype=float)
        fin = np.isfinite(td)
        sums = self._sums
        sums[0] += float(np.sum(costs))
        sums[1] += int(np.size(costs))
        sums[2] += float(td[fin].sum())
        sums[3] += int(fin.sum())

    def pop_stats(self) -> dict[str, float]:
        """Mean stage cost ``cost`` and mean TD error ``td`` since the last call (NaN: none)."""
        c, nc, t, nt = self._sums
        self._sums = [0.0, 0, 0.0, 0]
        return {"cost": c / nc if nc else float("nan"), "td": t / nt if nt else float("nan")}


def _positive(value: Any, name: str, *, zero: bool = False) -> int:
    if isinstance(value, bool) or int(value) != value or value < (0 if zero else 1):
        want = "≥ 0" if zero else "≥ 1"
        raise ParameterError(f"{name} must be an integer {want}; got {value!r}")
    return int(value)


def run_agent(
    agent: Any,
    steps: int,
    out: Path | str | None = None,
    *,
    config: Mapping[str, Any] | None = None,
    checkpoint_every: int = 0,
    resume: bool = False,
    progress: bool | Callable[[int, int], None] = False,
    chunk: int = 250,
    desc: str = "",
    history_chunk: int = DEFAULT_CHUNK,
) -> AgentRun:
    """Learn with ``agent`` until ``steps`` steps are recorded (checkpointed, resumable).

    The agent must have been :meth:`~lqmpc.learning.Agent.reset` (a fresh run) — a resumed
    run replaces its state with the checkpoint's.

    Parameters
    ----------
    agent : Agent
        The learner (its plant, scheme and rule).
    steps : int
        Total steps of the run (a resumed run continues to this number).
    out : Path, optional
        Output folder: ``history/`` and the checkpoints go there. None: nothing is written,
        the history stays in memory.
    config : mapping, optional
        The run's configuration (JSON-ready), stored in the checkpoints; a resume refuses a
        checkpoint whose config differs except in ``"steps"``.
    checkpoint_every : int
        Steps between checkpoints (0: only at the end).
    resume : bool
        Continue from ``out/checkpoint.json`` when it exists (its configuration must be this
        run's except for ``"steps"``, and it must not hold more than ``steps`` steps).
    progress : bool or callable
        A tqdm progress bar (its postfix: the chunk's mean stage cost ``L`` and TD error
        ``τ``), or ``progress(done, total)`` after every chunk of steps. A
        :class:`~.progress.StepReporter` is also called before the first step and gets
        ``cost=`` and ``td=``, the chunk's means.
    chunk : int
        Steps between progress updates.
    desc : str
        Label of the progress bar.
    history_chunk : int
        Steps per history chunk file (the most steps held in memory).

    Returns
    -------
    AgentRun
        The history, the learning time, the divergence message (None if none).

    Raises
    ------
    LockError
        Another run holds ``out``.
    CheckpointError
        The checkpoint to resume from is corrupted, edited, of another configuration, or
        holds more steps than ``steps``.
    """
    steps = _positive(steps, "steps", zero=True)
    checkpoint_every = _positive(checkpoint_every, "checkpoint_every", zero=True)
    chunk = _positive(chunk, "chunk")
    cfg = dict(config or {})
    out = None if out is None else Path(out)
    if out is None:
        return _run(agent, steps, None, cfg, checkpoint_every, resume, progress, chunk, desc,
                    history_chunk)
    with FolderLock(out):
        return _run(agent, steps, out, cfg, checkpoint_every, resume, progress, chunk, desc,
                    history_chunk)


def _run(agent: Any, steps: int, out: Path | None, cfg: dict[str, Any],
         checkpoint_every: int, resume: bool, progress: Any, chunk: int, desc: str,
         history_chunk: int) -> AgentRun:
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    ckpt = None if out is None else out / CHECKPOINT
    folder = None if out is None else out / HISTORY_DIR
    elapsed = 0.0
    if resume and ckpt is not None and not ckpt.exists() and (out / "checkpoint.pkl").exists():
        raise CheckpointError(
            f"{out / 'checkpoint.pkl'} is a checkpoint of an earlier lqmpc (a pickle, which "
            "this version does not read because unpickling can run code); start afresh "
            "without --resume")
    if resume and ckpt is not None and ckpt.exists():
        data = read_checkpoint(ckpt)
        saved = {k: v for k, v in data["config"].items() if k != "steps"}
        if saved != {k: v for k, v in _as_json(cfg).items() if k != "steps"}:
            raise CheckpointError(
                f"{ckpt} was written for a different configuration: {data['config']}"
            )
        hist = data["history"]
        n_saved = int(hist["n"]) if hist["kind"] == "chunked" else hist["arrays"]["costs"].size
        if n_saved > steps:
            raise CheckpointError(
                f"{ckpt} holds {n_saved} steps, more than the {steps} asked for; give "
                f"--steps {n_saved} or more to continue it")
        history = restore_history(ckpt, data, agent, folder, history_chunk, steps)
        agent.load_state_dict(data["agent"])
        elapsed = float(data["wall_time"])
    elif folder is None:
        history = History.allocate(steps, agent.mpc.nx, agent.mpc.nu, agent.theta)
        history.theta[0] = agent.theta_vector
    else:
        history = ChunkedHistory(folder, agent.mpc.nx, agent.mpc.nu, agent.theta,
                                 chunk=history_chunk)
    start = history.n
    bar = None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=history.n, desc=desc or type(agent).__name__,
                   unit="step", smoothing=0.1, mininterval=0.5)
    reporter = progress if isinstance(progress, StepReporter) else None
    recorder = _StatsTap(history) if bar is not None or reporter is not None else history
    if reporter is not None:
        reporter(history.n, steps)
    diverged = None
    next_ckpt = (history.n // checkpoint_every + 1) * checkpoint_every if checkpoint_every else 0
    try:
        while history.n < steps:
            n = min(chunk, steps - history.n)
            if checkpoint_every:
                n = min(n, next_ckpt - history.n)
            t0 = time.perf_counter()
            try:
                agent.run(n, history=recorder)
            except DivergenceError as exc:
                diverged = str(exc)
            elapsed += time.perf_counter() - t0
            if bar is not None:
                st = recorder.pop_stats()
                bar.set_postfix_str(f"L={st['cost']:.4g} τ={st['td']:.4g}", refresh=False)
                bar.n = history.n
                bar.refresh()
            elif reporter is not None:
                reporter(history.n, steps, **recorder.pop_stats())
            elif callable(progress):
                progress(history.n, steps)
            if diverged is not None:
                if out is not None:
                    save_checkpoint(out / LAST_GOOD, cfg, agent, history, elapsed)
                    diverged += (f" — stopped at step {history.n}; last good state saved to "
                                 f"{out / LAST_GOOD}")
                break
            if checkpoint_every and history.n >= next_ckpt and ckpt is not None:
                save_checkpoint(ckpt, cfg, agent, history, elapsed)
                next_ckpt += checkpoint_every
    finally:
        if bar is not None:
            bar.close()
    hist = history.close() if isinstance(history, ChunkedHistory) else history.trimmed()
    if ckpt is not None and diverged is None:  # after close(): the chunks hold every step
        save_checkpoint(ckpt, cfg, agent, history, elapsed)
    return AgentRun(hist, elapsed, diverged, start)


class Rollout(NamedTuple):
    """A greedy closed loop of :func:`greedy_rollout`.

    Attributes
    ----------
    states : ndarray, shape (steps + 1, nx)
        ``s_k`` before step ``k``; the last row is the state after the last step.
    actions : ndarray, shape (steps, nu)
        The applied ``a_k``.
    costs : ndarray
        Stage costs ``L(s_k, a_k)``.
    infos : dict of str to ndarray
        The plant's ``info`` entries named in ``info_keys``, one row per step.
    failed_solves : int
        Steps whose solve failed (the previous input was applied).
    """

    states: np.ndarray
    actions: np.ndarray
    costs: np.ndarray
    infos: dict[str, np.ndarray]
    failed_solves: int

    def summary(self, **extra: Any) -> dict[str, Any]:
        """Return ``stage_cost`` (summed step by step), ``failed_solves``, ``steps``, ``extra``."""
        n = int(self.costs.size)
        return {"stage_cost": sum(self.costs.tolist()) / max(n, 1),
                "failed_solves": int(self.failed_solves), "steps": n, **extra}


def greedy_rollout(scheme: Any, theta: Any, env: Any, steps: int, seed: int, *,
                   u_start: np.ndarray | None = None, info_keys: tuple[str, ...] = (),
                   copy_env: bool = True) -> Rollout:
    """Run ``πθ`` greedily for ``steps`` steps on (a copy of) ``env`` reset with ``seed``.

    Two θ evaluated with the same seed see the same plant noise (when the plant draws its
    noise independently of the action, as :mod:`lqmpc.envs` and the evaporator's do). A failed
    solve keeps the previous input (counted); before the first success the input is
    ``u_start`` (default zero).

    Parameters
    ----------
    scheme : Scheme
        The MPC scheme.
    theta : ParamSet
        Its parameters.
    env : gymnasium.Env
        The plant (deep-copied unless ``copy_env=False``).
    steps : int
        Length of the closed loop.
    seed : int
        Seed of the plant's reset.
    u_start : ndarray, optional
        Input applied before the first successful solve.
    info_keys : tuple of str
        Entries of the plant's ``info`` to record.
    copy_env : bool
        Work on a deep copy of ``env``.
    """
    steps = _positive(steps, "steps", zero=True)
    env = copy.deepcopy(env) if copy_env else env
    s, info = env.reset(seed=int(seed))
    s = np.asarray(s, dtype=float)
    u = np.zeros(scheme.nu) if u_start is None else np.array(u_start, dtype=float)
    X = np.empty((steps + 1, scheme.nx))
    U = np.empty((steps, scheme.nu))
    L = np.empty(steps)
    infos: dict[str, list] = {k: [] for k in info_keys}
    failed = 0
    for k in range(steps):
        sol = scheme.value(s, theta, **plant_p(env, info))  # the plant's p, if it has one
        if sol.success:
            u = np.array(sol.u0, dtype=float)
        else:
            failed += 1
        X[k] = s
        s, reward, _, _, info = env.step(u)
        s = np.asarray(s, dtype=float)
        U[k] = np.asarray(info.get("action", u), dtype=float)
        L[k] = stage_cost(reward, info)
        for key in info_keys:
            infos[key].append(info[key])
    X[steps] = s
    return Rollout(X, U, L, {k: np.asarray(v) for k, v in infos.items()}, failed)
