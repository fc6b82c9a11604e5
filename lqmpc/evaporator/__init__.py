r"""The evaporation process of Gros & Zanon (section "Evaporation Process").

The forced-circulation evaporator of Newell & Lee (1989) as an economic-MPC benchmark:

* :mod:`~lqmpc.evaporator.model` — the model (:class:`Evaporator`: ODE, RK4 map, exact
  Jacobians and complex-step Hessians, the economic cost), its constants
  (:class:`EvaporatorParameters`, with the paper's ``g = 55`` read as ``g = 90``) and the
  paper's bounds and disturbances (:data:`X_LB`, :data:`NOMINAL_DISTURBANCE`, ...);
* :mod:`~lqmpc.evaporator.steady` — the economic optimal steady state
  (:func:`optimal_steady_state`) and the economic-based initial θ of the ENMPC
  (:func:`initial_theta`, via :func:`lqmpc.nmpc.economic_tuning`);
* :mod:`~lqmpc.evaporator.env` — the plant with random disturbances, a Gymnasium
  environment (:class:`EvaporatorEnv`).

The compiled model kernels are in :mod:`lqmpc.kernels.evaporator`.
"""

from .env import EvaporatorEnv
from .model import (
    DISTURBANCE_NAMES,
    DISTURBANCE_STD,
    NOMINAL_DISTURBANCE,
    PUBLISHED_STEADY_STATE,
    U_LB,
    U_UB,
    X_LB,
    X_UB,
    AlgebraicStates,
    Evaporator,
    EvaporatorParameters,
)
from .steady import SteadyState, initial_theta, optimal_steady_state

__all__ = [
    "EvaporatorParameters",
    "Evaporator",
    "AlgebraicStates",
    "SteadyState",
    "optimal_steady_state",
    "initial_theta",
    "EvaporatorEnv",
    "DISTURBANCE_NAMES",
    "NOMINAL_DISTURBANCE",
    "DISTURBANCE_STD",
    "X_LB",
    "X_UB",
    "U_LB",
    "U_UB",
    "PUBLISHED_STEADY_STATE",
]
