r"""Bayesian optimisation of θ: the gradient-free baseline of the learning agents.

:func:`bayesian_optimisation` tunes the learnable entries of θ directly on the closed-loop cost
``J(θ) = E[Σ_k γᵏ L(s_k, πθ(s_k))]`` (``eq:ENMPC:Policy`` run greedily), estimated on plant
episodes, with Optuna's Tree-structured Parzen Estimator (TPE, a sequential model-based
Bayesian optimiser; ``sampler="gp"`` uses Optuna's Gaussian-process sampler, which needs
PyTorch). Optuna is an optional extra: ``pip install lqmpc[bo]`` (or ``pip install optuna``).

The search box is ``θ₀ ± radius · s`` per entry, ``s`` the magnitude of the entry's field
(:func:`~lqmpc.learning.safeguards.field_scales`); the first trial is θ₀ itself. Each trial
costs the plant steps of its episodes; the budget is a number of plant steps (the last trial
may end past it), so that BO and an agent can be compared at the same plant budget. A θ the
scheme rejects (e.g. a non-convex QP) is a failed trial (TPE avoids its neighbourhood).
Trial ``t`` runs episodes with seeds ``seed + episodes·t + e``, so trials see different
noise, as an agent would.
"""

from __future__ import annotations

import copy
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from ..core.params import ParamSet
from ..exceptions import MissingDependencyError, ParameterError
from .evaluate import evaluate_policy
from .safeguards import field_scales

__all__ = ["BOResult", "bayesian_optimisation"]

Array = NDArray[np.float64]


class BOResult(NamedTuple):
    """Outcome of :func:`bayesian_optimisation`.

    Attributes
    ----------
    theta : ParamSet
        The best θ found (by its trial's estimate).
    cost : float
        That estimate.
    costs : ndarray
        Every trial's estimate (``inf`` for failed trials), in order.
    plant_steps : int
        Plant steps used.
    trials : int
        Trials run.
    """

    theta: ParamSet
    cost: float
    costs: Array
    plant_steps: int
    trials: int


def _optuna() -> Any:
    try:
        import optuna
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependencyError(
            "Bayesian optimisation needs Optuna: pip install optuna (or lqmpc[bo])") from exc
    return optuna


def bayesian_optimisation(scheme: Any, theta: ParamSet, env: gym.Env, *, budget: int,
                          episodes: int = 1, seed: int = 0, radius: float = 0.5,
                          steps: int | None = None, gamma: float | None = None,
                          sampler: str = "tpe") -> BOResult:
    """Tune θ's learnable entries on the closed-loop cost with Optuna (see the module docstring).

    Parameters
    ----------
    scheme : Scheme
        The scheme (solved greedily; its warm starts are used).
    theta : ParamSet
        Initial θ (the first trial) and the layout of what is tuned.
    env : gymnasium.Env
        The plant (deep-copied).
    budget : int
        Plant steps to spend (trials run while the budget lasts).
    episodes : int
        Episodes per trial.
    seed : int
        Seed of the first trial's episodes and of the sampler.
    radius : float
        Half-width of the search box in units of the entries' scales.
    steps : int, optional
        Longest episode (see :func:`~lqmpc.learning.evaluate.evaluate_policy`).
    gamma : float, optional
        Discount (default the scheme's).
    sampler : {"tpe", "gp"}
        Optuna's sampler.

    Examples
    --------
    >>> from lqmpc.examples import double_integrator
    >>> p = double_integrator()
    >>> res = bayesian_optimisation(p.scheme(), p.theta, p.make_env(), budget=120, seed=1)
    >>> res.trials, res.plant_steps
    (2, 120)
    """
    optuna = _optuna()
    if isinstance(budget, bool) or int(budget) != budget or budget < 1:
        raise ParameterError(f"budget must be an integer ≥ 1; got {budget!r}")
    if not (np.isfinite(radius) and radius > 0):
        raise ParameterError(f"radius must be > 0; got {radius!r}")
    if sampler not in ("tpe", "gp"):
        raise ParameterError(f"sampler must be 'tpe' or 'gp'; got {sampler!r}")
    plant = copy.deepcopy(env)
    x0 = theta.flatten()
    half = radius * field_scales(theta)
    names = [f"x{i}" for i in range(x0.size)]
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    smp = (optuna.samplers.TPESampler(seed=int(seed)) if sampler == "tpe"
           else optuna.samplers.GPSampler(seed=int(seed)))
    study = optuna.create_study(direction="minimize", sampler=smp)
    study.enqueue_trial(dict(zip(names, x0.tolist(), strict=True)))
    used = 0
    costs: list[float] = []
    best_vec, best = x0, float("inf")
    while used < budget:
        trial = study.ask({n: optuna.distributions.FloatDistribution(float(x0[i] - half[i]),
                                                                      float(x0[i] + half[i]))
                           for i, n in enumerate(names)})
        vec = np.array([trial.params[n] for n in names])
        try:
            th = theta.unflatten(vec)
            r = evaluate_policy(scheme, th, plant, episodes=episodes,
                                seed=int(seed) + episodes * len(costs), steps=steps,
                                gamma=gamma, copy_env=False)
        except ParameterError:
            r = None
        used += 0 if r is None else r.steps
        if r is None or not np.isfinite(r.cost):
            costs.append(float("inf"))
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
            if r is None or r.steps == 0:
                used += 1  # a rejected θ still counts: it is one attempt at the plant
            continue
        costs.append(r.cost)
        study.tell(trial, r.cost)
        if r.cost < best:
            best, best_vec = r.cost, vec
    return BOResult(theta.unflatten(best_vec), best, np.array(costs), int(used), len(costs))
