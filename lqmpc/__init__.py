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
from .mpc import THETA_FIELDS, LinearMPC, MPCSolution, Theta
from .tree import TreeMPC, TreeTheta

__version__ = "0.1.0"


def __getattr__(name: str):
    """Lazy access to the nonlinear (evaporator) classes, which cost more to import."""
    if name in ("NonlinearMPC", "NMPCTheta", "NMPCSolution"):
        from . import nmpc

        return getattr(nmpc, name)
    if name in ("Evaporator", "EvaporatorEnv"):
        from . import evaporator

        return getattr(evaporator, name)
    raise AttributeError(f"module 'lqmpc' has no attribute {name!r}")

__all__ = [
    "__version__",
    "LinearMPC",
    "MPCSolution",
    "TreeMPC",
    "TreeTheta",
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
