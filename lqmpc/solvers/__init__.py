"""QP solver adapters behind one interface.

Each adapter is one module with a trailing underscore (``osqp_``, ``daqp_``,
``qpsolvers_``) so that it never shadows the real package. An adapter is *persistent*:
it is created once per problem kind (Vθ or Qθ) and keeps the solver's workspace, so a
new θ is a value update and a new state is a vector update, each warm-started from the
previous solution.

Every adapter returns a :class:`RawResult` whose duals follow the convention of
:mod:`lqmpc.qp`: ``P z + q + [I 0]ᵀ y_b + Cᵀ y_g = 0``, negative at an active lower
bound, positive at an active upper bound.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from ..exceptions import OptionError

__all__ = ["RawResult", "make_backend", "BACKENDS"]


@dataclasses.dataclass
class RawResult:
    """What a backend returns: primal ``z``, duals ``y = (y_b, y_g)`` and a status."""

    z: NDArray[np.float64]
    y: NDArray[np.float64]
    status: str  # "optimal" | "infeasible" | "max_iter" | "failed"
    iterations: int
    solve_time: float
    message: str = ""
    #: the point solves the KKT system of its active set exactly (active-set solve or a
    #: successful polish); otherwise lqmpc refines it
    exact: bool = False


#: Backend names accepted by :class:`lqmpc.LinearMPC` (``"qpsolvers:<name>"`` also works).
BACKENDS = ("daqp", "osqp", "qpsolvers")


def make_backend(name: str, builder, options: dict, is_q: bool):
    """Create the persistent adapter called ``name`` for ``builder``'s QP."""
    if name == "daqp":
        from .daqp_ import DaqpBackend

        return DaqpBackend(builder, options, is_q)
    if name == "osqp":
        from .osqp_ import OsqpBackend

        return OsqpBackend(builder, options, is_q)
    if name == "qpsolvers" or name.startswith("qpsolvers:"):
        from .qpsolvers_ import QpsolversBackend

        solver = name.split(":", 1)[1] if ":" in name else "clarabel"
        return QpsolversBackend(builder, options, is_q, solver)
    raise OptionError(
        f"unknown solver {name!r}; choose one of 'auto', 'daqp', 'osqp', 'qpsolvers:<name>'"
    )
