r"""What every MPC scheme of the package is: the :class:`Scheme` and :class:`Solution` protocols.

A *scheme* is the function approximator of the paper: for parameters θ it defines

* ``Vθ(s)`` (``eq:param_nmpc:valuefunction``): :meth:`Scheme.value`,
* ``Qθ(s, a)`` (``eq:param_nmpc`` with ``u0 = a``, ``eq:Input:Embedding``):
  :meth:`Scheme.action_value`,
* ``πθ(s)`` (``eq:ENMPC:Policy``): :meth:`Scheme.policy`,
* ``∇θVθ``/``∇θQθ`` from the primal-dual solution (``eq:NMPCVgradient``,
  ``eq:NMPCQgradient``): :meth:`Scheme.grad_theta`,
* ``∇θπθ`` from the KKT system (``eq:dpolicy_dtheta``): :meth:`Scheme.policy_sensitivity`.

:class:`lqmpc.LinearMPC`, :class:`lqmpc.TreeMPC` and :class:`lqmpc.nmpc.NonlinearMPC`
implement it, and the learning agents of :mod:`lqmpc.learning` are written against it only.
:class:`SolutionBase` holds the fields every solution shares; :func:`check_differentiable` is
the one place that decides whether a solution may be differentiated.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import DifferentiationError, InfeasibleError, SolverError
from .params import ParamSet

__all__ = [
    "Scheme",
    "Solution",
    "SolutionBase",
    "SchemeMixin",
    "check_differentiable",
    "is_usable",
]

Array = NDArray[np.float64]


@runtime_checkable
class Solution(Protocol):
    """What a scheme's solve returns (``Vθ(s)`` for ``kind="V"``, ``Qθ(s, a)`` for ``"Q"``)."""

    kind: str
    s: Array
    a: Array | None
    theta: Any
    value: float
    u0: Array
    status: str
    success: bool
    n_weakly_active: int
    licq: bool


@runtime_checkable
class Scheme(Protocol):
    """The MPC scheme as a function approximator (see the module docstring).

    Attributes
    ----------
    nx, nu : int
        State and input dimensions.
    gamma : float
        Discount factor of the scheme.
    u_lb, u_ub : ndarray
        Hard input bounds (``±inf`` where unbounded): an action outside them makes
        ``Qθ(s, a)`` infeasible.
    theta_type : type
        The :class:`~lqmpc.core.params.ParamSet` subclass the scheme takes.
    """

    nx: int
    nu: int
    gamma: float
    u_lb: Array
    u_ub: Array
    theta_type: type

    def value(self, s: ArrayLike, theta: Any, *, warm: bool = True) -> Solution:
        """Solve ``Vθ(s)``."""
        ...

    def action_value(self, s: ArrayLike, a: ArrayLike, theta: Any, *,
                     warm: bool = True) -> Solution:
        """Solve ``Qθ(s, a)``."""
        ...

    def policy(self, s: ArrayLike, theta: Any) -> Array:
        """``πθ(s)``; raises :class:`~lqmpc.exceptions.SolverError` on a failed solve."""
        ...

    def grad_theta(self, solution: Any, *, allow_subgradient: bool = False) -> Any:
        """``∇θ`` of the solved value as a θ of the same kind (``.flatten()``: the vector)."""
        ...

    def grad_vector(self, solution: Any, *, allow_subgradient: bool = False) -> Array:
        """``grad_theta(solution).flatten()``, possibly without building the θ."""
        ...

    def policy_sensitivity(self, s: ArrayLike | Any, theta: Any = None, *,
                           solution: Any = None, allow_subgradient: bool = False) -> Array:
        """``∇θπθ(s)``, shape ``(n_learnable, nu)``."""
        ...

    def clone(self) -> Scheme:
        """Return an independent scheme with the same options and fresh warm starts."""
        ...


@dataclasses.dataclass(frozen=True, eq=False)
class SolutionBase:
    """The fields every scheme's solution shares.

    Attributes
    ----------
    kind : {"V", "Q"}
        Which problem was solved.
    s, a : ndarray
        State (and, for Qθ, the imposed first input; None for Vθ).
    theta : ParamSet
        The parameters of the solve.
    value : float
        Optimal value (NaN unless ``success``).
    u0 : ndarray
        First input of the optimal sequence, πθ(s) for ``kind="V"`` (NaN unless ``success``).
    status : str
        ``"optimal"`` or the reason of the failure (e.g. ``"infeasible"``, ``"inaccurate"``,
        ``"max_iter"``).
    success : bool
        True only for a verified optimal solution.
    iterations : int
        Iterations of the solver.
    solve_time : float
        Seconds spent solving.
    kkt_residual : float
        Scaled KKT residual at the returned point.
    n_weakly_active : int
        Constraints at their bound with a (numerically) zero multiplier: the value function
        is then only subdifferentiable.
    licq : bool
        Whether the constraints at their bounds are linearly independent.
    message : str
        Details on failure.
    """

    kind: str
    s: Array
    a: Array | None
    theta: Any
    value: float
    u0: Array
    status: str
    success: bool
    iterations: int
    solve_time: float
    kkt_residual: float
    n_weakly_active: int
    licq: bool
    message: str = ""

    def is_optimal(self) -> bool:
        """Whether the solve succeeded and was verified."""
        return self.success


def is_usable(solution: Any) -> bool:
    """Whether ``solution`` succeeded with a finite value (what a learning step may use)."""
    return bool(solution.success) and bool(np.isfinite(solution.value))


def check_differentiable(solution: Any, allow_subgradient: bool, *,
                         expected: type | tuple[type, ...] = SolutionBase) -> None:
    """Refuse to differentiate ``solution`` unless it is a verified, differentiable point.

    Parameters
    ----------
    solution : SolutionBase
        The solve to differentiate.
    allow_subgradient : bool
        Accept weakly active constraints and LICQ failures (a subgradient, not a gradient).
    expected : type or tuple of type
        The solution class(es) the calling scheme produces.

    Raises
    ------
    DifferentiationError
        ``solution`` is not of the expected type, the solve failed or was not verified, or
        (unless ``allow_subgradient``) a constraint is weakly active or LICQ fails.
    """
    if not isinstance(solution, expected):
        names = (expected,) if isinstance(expected, type) else expected
        raise DifferentiationError(
            f"expected a solution of type {' or '.join(t.__name__ for t in names)}; got "
            f"{type(solution).__name__}"
        )
    if not solution.success:
        raise DifferentiationError(
            f"cannot differentiate a failed solve (status {solution.status!r}); "
            "its numbers are not an optimum"
        )
    if not allow_subgradient and (solution.n_weakly_active or not solution.licq):
        raise DifferentiationError(
            f"{solution.n_weakly_active} weakly active constraint(s) / LICQ "
            f"{'holds' if solution.licq else 'fails'}: the value function is not "
            "differentiable here; pass allow_subgradient=True to accept a subgradient"
        )


class SchemeMixin:
    """Shared parts of the schemes.

    :meth:`policy`, :meth:`grad_vector` and :meth:`clone`, written once for every scheme.
    """

    def policy(self, s: ArrayLike, theta: ParamSet) -> Array:
        """πθ(s) = u0⋆ (``eq:ENMPC:Policy``).

        Raises
        ------
        InfeasibleError
            The problem is infeasible (a :class:`~lqmpc.exceptions.SolverError`).
        SolverError
            The solve failed or could not be verified.
        """
        sol = self.value(s, theta)  # type: ignore[attr-defined]
        if not sol.success:
            cls = InfeasibleError if sol.status == "infeasible" else SolverError
            raise cls(f"Vθ(s) solve failed with status {sol.status!r}: {sol.message}")
        return np.array(sol.u0, dtype=float)

    def grad_vector(self, solution: Any, *, allow_subgradient: bool = False) -> Array:
        """``grad_theta(solution, ...).flatten()``: ∇θ in the learnable entries."""
        return self.grad_theta(  # type: ignore[attr-defined]
            solution, allow_subgradient=allow_subgradient).flatten()

    def clone(self) -> Any:
        """Return an independent scheme with the same options and fresh solver workspaces.

        Useful when two θ are solved in alternation (e.g. batch Q-learning's behaviour θ and
        learned θ̃), so that each keeps its own warm start and assembled QP.
        """
        import copy

        return copy.deepcopy(self)
