"""Learning on an MPC scheme (section "Reinforcement-Learning for ENMPC").

One stack for every :class:`~lqmpc.core.scheme.Scheme` (linear, tree, nonlinear) and any
Gymnasium environment:

* :mod:`.rules` — optax-style ``init``/``update`` learning rules on the flat θ (``sgd``,
  ``newton``, RMS-normalised and normalised steps, schedules, clipping, projections, NaN
  guard, ``chain``);
* :mod:`.exploration` — none, ε-greedy with saturated Gaussian, Gaussian;
* :mod:`.update` — :class:`UpdateStrategy`, the cadence of the policy updates;
* :mod:`.history` — :class:`StepRecord`, :class:`Counters`, :class:`History`;
* :mod:`.base` — :class:`Agent`, what every agent shares;
* :mod:`.qlearning` — :class:`QLearning` (``eq:Qlearning:OnPolicy``, ``eq:Qlearning:OffPolicy``),
  :func:`lstd_q_learning`, :func:`fd_q_hessian`;
* :mod:`.dpg` — :class:`DPGActorCritic` (``eq:PiGrad``) with a :class:`CompatibleCritic` or an
  :class:`LSTDCritic`;
* :mod:`.compiled` — the compiled (numba) loop of ``QLearning(backend="compiled")``.
"""

from __future__ import annotations

from . import exploration, rules
from .base import Agent, stage_cost
from .dpg import (
    CompatibleCritic,
    DPGActorCritic,
    LSTDCritic,
    affine_features,
    fit_lstd_critic,
    quadratic_features,
)
from .exploration import Exploration, epsilon_greedy, gaussian, no_exploration
from .history import (
    FLAG_EXPLORED,
    FLAG_FAILED_SOLVE,
    FLAG_FALLBACK,
    FLAG_REPLACED,
    FLAG_SKIPPED,
    FLAG_SUBGRADIENT,
    FLAG_UPDATED,
    Counters,
    History,
    StepRecord,
)
from .qlearning import QLearning, fd_q_hessian, lstd_q_learning
from .rules import GradientTransformation
from .update import UpdateStrategy

__all__ = [
    "rules",
    "exploration",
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
