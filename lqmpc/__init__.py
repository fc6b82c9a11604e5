"""lqmpc: linear MPC as the function approximator of reinforcement learning.

The method is Gros & Zanon, *Data-driven Economic NMPC using Reinforcement Learning*
(IEEE TAC 2020). Equation labels of the paper (``eq:...``) are cited in docstrings.
"""

from __future__ import annotations

from .exceptions import (
    DifferentiationError,
    DimensionError,
    DivergenceError,
    InfeasibleError,
    LqmpcError,
    MissingDependencyError,
    OptionError,
    ParameterError,
    RiccatiError,
    SolverError,
)
from .mpc import LinearMPC, MPCSolution
from .theta import THETA_FIELDS, Theta

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "LinearMPC",
    "MPCSolution",
    "THETA_FIELDS",
    "Theta",
    "DifferentiationError",
    "DimensionError",
    "DivergenceError",
    "InfeasibleError",
    "LqmpcError",
    "MissingDependencyError",
    "OptionError",
    "ParameterError",
    "RiccatiError",
    "SolverError",
]
