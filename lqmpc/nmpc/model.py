"""What the ENMPC needs from its model: the :class:`DiscreteModel` protocol."""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

__all__ = ["DiscreteModel"]

Array = NDArray[np.float64]


class DiscreteModel(Protocol):
    """What :class:`NonlinearMPC` needs from a model ``x⁺ = f(x, u)`` (batched over stages).

    ``linearize(x, u)`` with ``x (N, nx)``, ``u (N, nu)`` returns ``(f (N, nx), A (N, nx, nx),
    B (N, nx, nu))``; ``hessian_vector(x, u, lam)`` returns ``∇²_{(x,u)}(lamᵀ f)`` of shape
    ``(N, nx + nu, nx + nu)``; ``step(x, u)`` returns ``f``. An optional
    ``linearize_hessian(x, u, lam)`` returning ``(f, A, B, ∇²(lamᵀf))`` in one call is used when
    present. :class:`lqmpc.evaporator.Evaporator` implements all of them.
    """

    nx: int
    nu: int

    def step(self, x: Array, u: Array) -> Array:  # pragma: no cover - protocol
        """``f(x, u)``."""
        ...

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:  # pragma: no cover
        """``(f, ∂f/∂x, ∂f/∂u)``."""
        ...

    def hessian_vector(self, x: Array, u: Array, lam: Array) -> Array:  # pragma: no cover
        """``∇²(lamᵀ f)``."""
        ...
