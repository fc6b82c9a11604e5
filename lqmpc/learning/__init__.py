"""Learning on the MPC scheme (section "Reinforcement-Learning for ENMPC").

* :mod:`lqmpc.learning.rules` — optax-style ``init``/``update`` learning rules on the flat θ
  (``sgd``, ``newton``, clipping, projections, NaN guard, ``chain``).
* :mod:`lqmpc.learning.exploration` — none, ε-greedy with saturated Gaussian, Gaussian.
* :mod:`lqmpc.learning.agents` — :class:`QLearning` (``eq:Qlearning:OnPolicy``,
  ``eq:Qlearning:OffPolicy``), :func:`lstd_q_learning`, :class:`DPGActorCritic` (``eq:PiGrad``).
"""

from __future__ import annotations

from . import exploration, rules
from .agents import (
    FLAG_EXPLORED,
    FLAG_FAILED_SOLVE,
    FLAG_FALLBACK,
    FLAG_REPLACED,
    FLAG_SKIPPED,
    FLAG_SUBGRADIENT,
    FLAG_UPDATED,
    Counters,
    DPGActorCritic,
    History,
    QLearning,
    StepRecord,
    lstd_q_learning,
    quadratic_features,
)
from .exploration import Exploration, epsilon_greedy, gaussian, no_exploration
from .rules import GradientTransformation

__all__ = [
    "rules",
    "exploration",
    "GradientTransformation",
    "Exploration",
    "no_exploration",
    "epsilon_greedy",
    "gaussian",
    "Counters",
    "StepRecord",
    "History",
    "QLearning",
    "DPGActorCritic",
    "lstd_q_learning",
    "quadratic_features",
    "FLAG_UPDATED",
    "FLAG_FAILED_SOLVE",
    "FLAG_SUBGRADIENT",
    "FLAG_SKIPPED",
    "FLAG_FALLBACK",
    "FLAG_EXPLORED",
    "FLAG_REPLACED",
]
