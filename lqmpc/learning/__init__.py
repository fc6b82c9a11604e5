"""Learning on an MPC scheme (section "Reinforcement-Learning for ENMPC").

One stack for every :class:`~lqmpc.core.scheme.Scheme` (linear, tree, nonlinear) and any
Gymnasium environment:

* :mod:`.rules` — optax-style ``init``/``update`` learning rules on the flat θ (``sgd``,
  ``newton``, ``adam``, ``rmsprop``, RMS-normalised and normalised steps, schedules, trust
  region, bounds, clipping, projections, NaN guard, ``chain``); :mod:`.schedules` — learning
  rate schedules as objects; :mod:`.defaults` — the rule of an agent given none;
* :mod:`.safeguards` — :class:`Safeguards`, the checks on every update (trust region, bounds,
  the learned model's stabilizability and conditioning), with backtracking and explanations;
* :mod:`.exploration` — none, ε-greedy with saturated Gaussian, Gaussian, Ornstein–Uhlenbeck,
  step-wise;
* :mod:`.replay` — :class:`ReplayBuffer`, uniform or prioritized by ``|τ|``;
* :mod:`.evaluate` — :class:`Monitor` and :class:`Evaluate` (held-out evaluations on a
  schedule, early stopping, rollback to the best θ), :func:`evaluate_policy`;
* :mod:`.bo` — :func:`bayesian_optimisation`, the gradient-free baseline (Optuna, optional);
* :mod:`.update` — :class:`UpdateStrategy`, the cadence of the policy updates;
* :mod:`.history` — :class:`StepRecord`, :class:`Counters`, :class:`History`;
* :mod:`.base` — :class:`Agent`, what every agent shares;
* :mod:`.qlearning` — :class:`QLearning` (``eq:Qlearning:OnPolicy``, ``eq:Qlearning:OffPolicy``),
  :func:`lstd_q_learning`, :func:`fd_q_hessian`;
* :mod:`.dpg` — :class:`DPGActorCritic` (``eq:PiGrad``) with a :class:`CompatibleCritic` or an
  :class:`LSTDCritic`;
* :mod:`.compiled` — the compiled (numba) loop of ``QLearning(backend="compiled")``.
* :mod:`.compiled_dpg` — the compiled loop of ``DPGActorCritic(backend="compiled")``.
"""

from __future__ import annotations

from . import exploration, rules, schedules
from .base import Agent, stage_cost
from .bo import BOResult, bayesian_optimisation
from .defaults import default_rule
from .dpg import (
    CompatibleCritic,
    DPGActorCritic,
    LSTDCritic,
    affine_features,
    fit_lstd_critic,
    natural_policy_step,
    quadratic_features,
)
from .evaluate import EvalRecord, EvalResult, Evaluate, LineSearch, Monitor, evaluate_policy
from .exploration import (
    Exploration,
    epsilon_greedy,
    gaussian,
    no_exploration,
    ornstein_uhlenbeck,
    stepwise,
)
from .history import (
    FLAG_EXPLORED,
    FLAG_FAILED_SOLVE,
    FLAG_FALLBACK,
    FLAG_REPLACED,
    FLAG_SAFEGUARD,
    FLAG_SKIPPED,
    FLAG_SUBGRADIENT,
    FLAG_UPDATED,
    Counters,
    History,
    StepRecord,
)
from .qlearning import QLearning, fd_q_hessian, lstd_q_learning
from .replay import ReplayBuffer
from .rules import GradientTransformation
from .safeguards import SafeguardError, SafeguardEvent, Safeguards
from .update import UpdateStrategy

__all__ = [
    "rules",
    "schedules",
    "exploration",
    "default_rule",
    "Safeguards",
    "SafeguardEvent",
    "SafeguardError",
    "ReplayBuffer",
    "Monitor",
    "Evaluate",
    "LineSearch",
    "EvalRecord",
    "EvalResult",
    "evaluate_policy",
    "BOResult",
    "bayesian_optimisation",
    "ornstein_uhlenbeck",
    "stepwise",
    "FLAG_SAFEGUARD",
    "GradientTransformation",
    "Exploration",
    "no_exploration",
    "epsilon_greedy",
    "gaussian",
    "UpdateStrategy",
    "Counters",
    "StepRecord",
    "History",
    "Agent",
    "stage_cost",
    "QLearning",
    "DPGActorCritic",
    "natural_policy_step",
    "CompatibleCritic",
    "LSTDCritic",
    "lstd_q_learning",
    "fd_q_hessian",
    "quadratic_features",
    "affine_features",
    "fit_lstd_critic",
    "FLAG_UPDATED",
    "FLAG_FAILED_SOLVE",
    "FLAG_SUBGRADIENT",
    "FLAG_SKIPPED",
    "FLAG_FALLBACK",
    "FLAG_EXPLORED",
    "FLAG_REPLACED",
]
