r"""Held-out evaluations: :class:`Monitor`, :func:`evaluate_policy`, :class:`Evaluate`.

* :class:`Monitor` — a Gymnasium wrapper that records every finished episode of the plant it
  wraps (cost, discounted cost, length, constraint violations), for the learning plant as well
  as an evaluation plant.
* :func:`evaluate_policy` — the greedy policy ``πθ`` (``eq:ENMPC:Policy``) on a copy of a plant
  for a number of seeded episodes: the mean discounted closed-loop cost
  ``E[Σ_k γᵏ L(s_k, πθ(s_k))]``, the quantity the learning minimises.
* :class:`Evaluate` — runs an agent in chunks and evaluates its θ on held-out episodes on a
  schedule; keeps the best θ seen, stops early when the evaluations stop improving
  (``patience``) and, at the end (or when the run diverges), **rolls back** to the best θ.
* :class:`LineSearch` — the backtracking line search of the batch agents' policy updates.

Evaluations work on a copy of the plant and a clone of the scheme (:meth:`Scheme.clone`), so
the learning run itself — its plant's random stream and its solvers' warm starts — is exactly
the run without evaluations; only the final θ differs when rollback picks an earlier one.
The plant steps the evaluations take are counted (``Evaluate.plant_steps``): a fair
comparison with a gradient-free method gives it the same total.
"""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from ..exceptions import DivergenceError, ParameterError
from .base import stage_cost
from .history import History

__all__ = ["plant_p", "Monitor", "EpisodeRecord", "EvalResult", "EvalRecord", "evaluate_policy",
           "Evaluate", "LineSearch"]

Array = NDArray[np.float64]


class EpisodeRecord(NamedTuple):
    """One finished episode of a :class:`Monitor`.

    Attributes
    ----------
    cost, discounted_cost : float
        ``Σ L_k`` and ``Σ γᵏ L_k``.
    length : int
        Steps.
    violations : int
        Steps whose ``info["violation"]`` (if the plant reports one) was positive.
    end_step : int
        Plant steps taken by the wrapper when the episode ended.
    """

    cost: float
    discounted_cost: float
    length: int
    violations: int
    end_step: int


class Monitor(gym.Wrapper):
    """Record the episodes of a plant (see :class:`EpisodeRecord`); everything else passes through.

    An episode ends when the plant terminates or truncates, or when ``reset`` starts a new one
    after at least one step. The wrapper pickles and deep-copies with its plant.

    Parameters
    ----------
    env : gymnasium.Env
        The plant.
    gamma : float
        Discount of :attr:`EpisodeRecord.discounted_cost`.

    Examples
    --------
    >>> import numpy as np
    >>> from lqmpc.envs import PaperLinearSystem
    >>> env = Monitor(PaperLinearSystem(max_episode_steps=3), gamma=0.9)
    >>> _ = env.reset(seed=0)
    >>> for _ in range(3):
    ...     _ = env.step(np.array([0.0]))
    >>> len(env.episodes), env.episodes[0].length
    (1, 3)
    """

    def __init__(self, env: gym.Env, gamma: float = 1.0) -> None:
        super().__init__(env)
        self.gamma = float(gamma)
        self.episodes: list[EpisodeRecord] = []
        self.total_steps = 0
        self._cost = self._disc = 0.0
        self._len = self._viol = 0

    def _close_episode(self) -> None:
        if self._len:
            self.episodes.append(EpisodeRecord(self._cost, self._disc, self._len, self._viol,
                                               self.total_steps))
        self._cost = self._disc = 0.0
        self._len = self._viol = 0

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the plant (closing an unfinished episode)."""
        self._close_episode()
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step the plant and account the step to the current episode."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        L = stage_cost(reward, info)
        self._cost += L
        self._disc += self.gamma ** self._len * L
        self._len += 1
        self.total_steps += 1
        viol = info.get("violation")
        if viol is not None and np.any(np.asarray(viol) > 0):
            self._viol += 1
        if terminated or truncated:
            self._close_episode()
        return obs, reward, terminated, truncated, info


class EvalResult(NamedTuple):
    """Outcome of :func:`evaluate_policy`.

    Attributes
    ----------
    cost : float
        Mean discounted cost over the episodes (``inf`` if θ could not be solved).
    std : float
        Standard deviation over the episodes.
    episode_costs : ndarray
        Discounted cost of each episode.
    steps : int
        Plant steps taken.
    failed_solves : int
        Steps whose solve failed (the previous input was applied).
    """

    cost: float
    std: float
    episode_costs: Array
    steps: int
    failed_solves: int


def evaluate_policy(scheme: Any, theta: Any, env: gym.Env, *, episodes: int, seed: int,
                    steps: int | None = None, gamma: float | None = None,
                    copy_env: bool = True) -> EvalResult:
    """Mean discounted cost of the greedy ``πθ`` over seeded episodes on (a copy of) a plant.

    Episode ``e`` resets the plant with ``seed + e`` and runs until it terminates or
    truncates, or for ``steps`` steps. Two θ evaluated with the same seed see the same initial
    states and noise (plants that draw their noise independently of the action, as those of
    :mod:`lqmpc.envs` do). A failed solve applies the previous input (zero before the first
    success); a θ the scheme rejects gives ``cost = inf``.

    Parameters
    ----------
    scheme : Scheme
        The scheme (pass a clone to keep another user's warm starts untouched).
    theta : ParamSet
        The parameters evaluated.
    env : gymnasium.Env
        The plant (deep-copied unless ``copy_env=False``).
    episodes : int
        Number of episodes.
    seed : int
        Seed of the first episode.
    steps : int, optional
        Longest episode (required for a plant that never truncates).
    gamma : float, optional
        Discount (default the scheme's).
    copy_env : bool
        Work on a deep copy of ``env``.
    """
    if isinstance(episodes, bool) or int(episodes) != episodes or episodes < 1:
        raise ParameterError(f"episodes must be an integer ≥ 1; got {episodes!r}")
    plant = copy.deepcopy(env) if copy_env else env
    if steps is None and getattr(plant, "max_episode_steps", None) is None \
            and getattr(plant.spec, "max_episode_steps", None) is None:
        raise ParameterError("the plant never truncates: give steps=... (the episode length)")
    g = float(scheme.gamma if gamma is None else gamma)
    out = np.empty(int(episodes))
    taken = failed = 0
    for e in range(int(episodes)):
        s, info = plant.reset(seed=int(seed) + e)
        s = np.asarray(s, dtype=float)
        u = np.zeros(scheme.nu)
        total, k = 0.0, 0
        while steps is None or k < steps:
            kw = plant_p(plant, info)
            try:
                sol = scheme.value(s, theta, **kw)
            except ParameterError:
                return EvalResult(float("inf"), float("nan"), out[:e], taken, failed)
            if sol.success:
                u = np.array(sol.u0, dtype=float)
            else:
                failed += 1
            s, reward, term, trunc, info = plant.step(u)
            s = np.asarray(s, dtype=float)
            total += g**k * stage_cost(reward, info)
            k += 1
            if term or trunc:
                break
        taken += k
        out[e] = total
    return EvalResult(float(out.mean()), float(out.std()), out, taken, failed)


def plant_p(plant: Any, info: Any) -> dict[str, Any]:
    """Return the plant's per-solve parameters (``info["p"]`` or ``plant.mpc_p()``) as keywords.

    ``{}`` when the plant reports none (see :mod:`lqmpc.learning.base` for the convention).
    """
    p = info.get("p") if isinstance(info, dict) else None
    if p is None:
        getter = getattr(plant, "mpc_p", None)
        p = getter() if callable(getter) else None
    return {} if p is None else {"p": p}


class EvalRecord(NamedTuple):
    """One evaluation of :class:`Evaluate`: at which step, the cost and the θ evaluated."""

    step: int
    cost: float
    std: float
    theta: Array


class Evaluate:
    """Run an agent with held-out evaluations on a schedule, early stopping and rollback.

    Parameters
    ----------
    agent : Agent
        A reset agent.
    every : int
        Learning steps between evaluations.
    episodes : int
        Episodes per evaluation.
    seed : int
        Seed of the evaluation episodes (the same episodes every time, disjoint from the
        learning plant's seeds if you choose it so: the evaluation's selection of the best θ is
        then a *validation*; report the final θ on yet other seeds).
    env : gymnasium.Env, optional
        Evaluation plant (default a copy of the agent's plant).
    steps : int, optional
        Longest evaluation episode (see :func:`evaluate_policy`).
    rollback : bool
        At the end of :meth:`run` (or when it diverges) the agent takes the best θ evaluated.
    patience : int, optional
        Stop when this many evaluations in a row did not improve on the best by ``min_delta``
        (relative). None: never stop early.
    min_delta : float
        Relative improvement that counts.

    Attributes
    ----------
    results : list of EvalRecord
        Every evaluation, the first of the θ before learning.
    best : EvalRecord or None
        The best so far.
    plant_steps : int
        Plant steps taken by the evaluations.
    diverged : str or None
        The divergence message if the run stopped on one (the agent was rolled back).
    stopped_early : bool
        Whether ``patience`` ended the run.

    Examples
    --------
    >>> from lqmpc.examples import double_integrator
    >>> from lqmpc.learning import QLearning
    >>> p = double_integrator()
    >>> agent = QLearning(p.make_env(), p.scheme(), p.theta)
    >>> _ = agent.reset(seed=100)
    >>> ev = Evaluate(agent, every=20, episodes=1, seed=10_000)
    >>> hist = ev.run(40)
    >>> [r.step for r in ev.results], ev.plant_steps
    ([0, 20, 40], 180)
    """

    def __init__(self, agent: Any, *, every: int = 500, episodes: int = 5, seed: int = 10_000,
                 env: gym.Env | None = None, steps: int | None = None, rollback: bool = True,
                 patience: int | None = None, min_delta: float = 0.0) -> None:
        for name, v in (("every", every), ("episodes", episodes)):
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ParameterError(f"{name} must be an integer ≥ 1; got {v!r}")
        if patience is not None and (int(patience) != patience or patience < 1):
            raise ParameterError(f"patience must be an integer ≥ 1 or None; got {patience!r}")
        self.agent = agent
        self.every, self.episodes, self.seed = int(every), int(episodes), int(seed)
        self.env = copy.deepcopy(agent.env if env is None else env)
        self.steps = steps
        self.rollback = bool(rollback)
        self.patience = patience
        self.min_delta = float(min_delta)
        self.scheme = agent.mpc.clone()
        self.results: list[EvalRecord] = []
        self.best: EvalRecord | None = None
        self.plant_steps = 0
        self.diverged: str | None = None
        self.stopped_early = False
        self._since_best = 0

    def evaluate(self) -> EvalRecord:
        """Evaluate the agent's θ now (recorded; the best is updated)."""
        theta = self.agent.theta
        r = evaluate_policy(self.scheme, theta, self.env, episodes=self.episodes,
                            seed=self.seed, steps=self.steps, gamma=self.agent.gamma)
        self.plant_steps += r.steps
        rec = EvalRecord(int(self.agent.counters.steps), r.cost, r.std,
                         self.agent.theta_vector)
        self.results.append(rec)
        if self.best is None or rec.cost < self.best.cost - self.min_delta * abs(self.best.cost):
            self.best = rec
            self._since_best = 0
        else:
            self._since_best += 1
        return rec

    def run(self, steps: int, *, history: History | None = None, callback: Any = None
            ) -> History:
        """Learn for ``steps`` steps, evaluating every ``every`` steps (and before the first).

        Returns the history (all steps taken; fewer if the run stopped early or diverged).
        """
        agent = self.agent
        if history is None:
            history = History.allocate(steps, agent.mpc.nx, agent.mpc.nu, agent.theta)
            history.theta[0] = agent.theta_vector
        if not self.results:
            self.evaluate()
        done = 0
        while done < steps:
            n = min(self.every, steps - done)
            try:
                agent.run(n, history=history, callback=callback)
            except DivergenceError as exc:
                self.diverged = str(exc)
                break
            done += n
            self.evaluate()
            if self.patience is not None and self._since_best >= self.patience:
                self.stopped_early = True
                break
        if (self.rollback or self.diverged) and self.best is not None:
            agent.set_theta(self.best.theta)
        return history


    # -------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Return the agent's :meth:`~lqmpc.learning.base.Agent.state_dict` and the evaluations.

        ``Evaluate.run(n)``, saved, restored with :meth:`load_state_dict` and followed by
        ``run(m)`` continues as ``run(n + m)`` would when ``every`` divides ``n`` and
        ``rollback=False`` (a rollback happens at the end of every ``run`` call: split a run
        with ``rollback=False`` and roll back at the end with ``agent.set_theta(ev.best.theta)``).
        Plain data: the records as dicts, the best one by its index.
        """
        best = None if self.best is None else next(
            i for i, r in enumerate(self.results) if r is self.best)
        return {"class": type(self).__name__, "agent": self.agent.state_dict(),
                "results": [{**r._asdict(), "theta": np.array(r.theta)} for r in self.results],
                "best": best, "plant_steps": self.plant_steps, "diverged": self.diverged,
                "stopped_early": self.stopped_early, "since_best": self._since_best}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (the agent's state included)."""
        if state.get("class") != type(self).__name__:
            raise ParameterError(
                f"checkpoint is for {state.get('class')!r}, not {type(self).__name__!r}")
        self.agent.load_state_dict(state["agent"])
        self.results = [EvalRecord(int(r["step"]), float(r["cost"]), float(r["std"]),
                                   np.array(r["theta"], dtype=float))
                        for r in state["results"]]
        b = state["best"]
        self.best = None if b is None else self.results[int(b)]
        self.plant_steps = int(state["plant_steps"])
        self.diverged = state["diverged"]
        self.stopped_early = bool(state["stopped_early"])
        self._since_best = int(state["since_best"])


class LineSearch(NamedTuple):
    r"""Backtracking line search on a batch agent's policy update (opt-in).

    At a batch update — batch Q-learning replacing the behaviour θ by θ̃
    (``eq:Qlearning:OffPolicy``), batch DPG's actor step — the candidates
    ``θ_t = θ + t (θ_new − θ)``, ``t = 1, shrink, shrink², …`` (``max_tries`` of them) are
    compared with θ on ``objective`` (default: the greedy discounted cost on ``episodes``
    seeded episodes of a copy of the plant, :func:`evaluate_policy`, the same episodes for
    every candidate); the first with ``f(θ_t) ≤ f(θ) + tolerance·|f(θ)|`` is taken, and if
    none is the update is refused (counted in ``rejected_updates``, recorded as a safeguard
    event). The plant steps it spends are counted in the agent's ``line_search_steps``.

    Parameters
    ----------
    objective : callable, optional
        ``objective(theta) -> float`` to minimise instead of the closed-loop cost.
    episodes, seed, steps
        Episodes of the default objective (see :func:`evaluate_policy`).
    shrink : float
        Factor between candidates, in ``(0, 1)``.
    max_tries : int
        Candidates tried.
    tolerance : float
        Relative increase of ``f`` still accepted.
    """

    objective: Any = None
    episodes: int = 2
    seed: int = 30_000
    steps: int | None = None
    shrink: float = 0.5
    max_tries: int = 3
    tolerance: float = 0.0

    def search(self, agent: Any, base: Array, new: Array) -> tuple[Array | None, float, int]:
        """Return ``(accepted θ vector or None, t, plant steps spent)`` for ``base → new``."""
        if not 0.0 < self.shrink < 1.0 or self.max_tries < 1:
            raise ParameterError("LineSearch needs 0 < shrink < 1 and max_tries ≥ 1")
        template = agent.theta
        used = 0
        scheme = getattr(agent, "_line_search_scheme", None)
        if scheme is None:
            scheme = agent._line_search_scheme = agent.mpc.clone()

        def f(vec: Array) -> float:
            nonlocal used
            th = template.unflatten(vec)
            if self.objective is not None:
                return float(self.objective(th))
            r = evaluate_policy(scheme, th, agent.env, episodes=self.episodes, seed=self.seed,
                                steps=self.steps, gamma=agent.gamma)
            used += r.steps
            return r.cost

        f0 = f(base)
        t = 1.0
        for _ in range(self.max_tries):
            cand = base + t * (new - base)
            if f(cand) <= f0 + self.tolerance * abs(f0):
                return cand, t, used
            t *= self.shrink
        return None, t, used
