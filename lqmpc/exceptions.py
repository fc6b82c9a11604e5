"""Exceptions raised by lqmpc.

Every exception derives from :class:`LqmpcError` and from the built-in exception
a caller would naturally catch (``ValueError`` for bad input, ``RuntimeError`` for
solver trouble), so ``except ValueError`` keeps working in user code.
"""

from __future__ import annotations

__all__ = [
    "LqmpcError",
    "DimensionError",
    "ParameterError",
    "OptionError",
    "RiccatiError",
    "SolverError",
    "InfeasibleError",
    "DifferentiationError",
    "MissingDependencyError",
    "DivergenceError",
    "CheckpointError",
    "LockError",
]


class LqmpcError(Exception):
    """Base class of every error raised by lqmpc."""


class DimensionError(LqmpcError, ValueError):
    """An argument has the wrong shape or dimension."""


class ParameterError(LqmpcError, ValueError):
    """An argument has the right shape but an invalid value (NaN, not PSD, out of range...)."""


class OptionError(LqmpcError, ValueError):
    """An unknown option or solver name was requested."""


class RiccatiError(LqmpcError, ValueError):
    """A Riccati equation has no (stabilizing) solution; the message says why."""


class SolverError(LqmpcError, RuntimeError):
    """A QP solver failed or returned an inaccurate solution."""


class InfeasibleError(SolverError):
    """The optimisation problem is infeasible (e.g. hard input bounds that exclude ``a``)."""


class DifferentiationError(LqmpcError, RuntimeError):
    """Sensitivities were requested from a solution that cannot be differentiated."""


class MissingDependencyError(LqmpcError, ImportError):
    """An optional dependency is missing; the message names the ``pip install`` to run."""


class DivergenceError(LqmpcError, RuntimeError):
    """A learning run diverged (non-finite parameters or TD errors)."""


class CheckpointError(LqmpcError, ValueError):
    """A checkpoint is corrupted, edited, of another run, or cannot hold the state."""


class LockError(LqmpcError, RuntimeError):
    """An output folder is in use by another run (the message names the process)."""
