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
Batched evaluation is an optional extension outside the protocol (a scheme need not have
it): :class:`lqmpc.LinearMPC` (and :class:`lqmpc.TreeMPC`, which inherits it) adds
``value_batch``, ``action_value_batch``, ``policy_batch``, ``grad_theta_batch`` and
``policy_sensitivity_batch`` over ``(B, nx)`` states, returning arrays with a per-sample
status (:mod:`lqmpc.mpc.batch`).
:class:`SolutionBase` holds the fields every solution shares; :func:`check_differentiable` is
the one place that decides whether a solution may be differentiated.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import (
    DifferentiationError,
    DimensionError,
    InfeasibleError,
    ParameterError,
    SolverError,
)
from .params import ParamSet

__all__ = [
    "Scheme",
    "Solution",
    "SolutionBase",
    "SchemeKey",
    "SchemeMixin",
    "check_differentiable",
    "check_point",
    "check_theta_kind",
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


def _frozen(value: Any) -> Any:
    """Return a hashable, exactly comparable form of a structure entry (arrays as tuples)."""
    if isinstance(value, np.ndarray):
        return ("array", value.shape, tuple(value.ravel().tolist()))
    if isinstance(value, (list, tuple)):
        return tuple(_frozen(v) for v in value)
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclasses.dataclass(frozen=True)
class SchemeKey:
    """The identity of a scheme's structure, carried by every solution it produces.

    Two schemes have equal keys exactly when they are of the same class and have the same
    structure (dimensions, horizon, bounds, weights, form, …): a solution of one is then a
    solution of the other's problem, and its layout (the QP's variables and rows, which the
    gradients read) is the same. A clone or an unpickled copy of a scheme keeps its key.
    Build one with :meth:`of`.

    Attributes
    ----------
    scheme : str
        The scheme's class name.
    items : tuple of (str, object)
        The structure, entry by entry (arrays as hashable tuples).
    """

    scheme: str
    items: tuple[tuple[str, Any], ...]

    @classmethod
    def of(cls, scheme: object, structure: Any) -> SchemeKey:
        """Key of ``scheme`` from its structure (a dataclass, e.g. an ``MPCSpec``, or a dict)."""
        if dataclasses.is_dataclass(structure):
            pairs = [(f.name, getattr(structure, f.name)) for f in dataclasses.fields(structure)]
        else:
            pairs = list(dict(structure).items())
        return cls(type(scheme).__name__, tuple((k, _frozen(v)) for k, v in pairs))

    def difference(self, other: Any) -> str:
        """Describe the first entry in which ``other`` differs from this key ("" if none)."""
        if not isinstance(other, SchemeKey):
            return "it carries no scheme identity"
        if other.scheme != self.scheme:
            return f"it was produced by a {other.scheme}, not a {self.scheme}"
        mine = dict(self.items)
        theirs = dict(other.items)
        for name in dict.fromkeys([*mine, *theirs]):
            if mine.get(name, "<absent>") != theirs.get(name, "<absent>"):
                return (f"it was produced by a {other.scheme} with {name}="
                        f"{_show(theirs.get(name))}; this scheme has "
                        f"{name}={_show(mine.get(name))}")
        return ""


def _show(value: Any) -> str:
    if isinstance(value, tuple) and len(value) == 3 and value[0] == "array":
        return repr(np.array(value[2]).reshape(value[1]).tolist())
    return repr(value)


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
    origin : SchemeKey or None
        The identity of the scheme that produced the solution (None: unknown); a scheme
        refuses to differentiate a solution of another (:func:`check_differentiable`).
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
    origin: Any = dataclasses.field(default=None, repr=False, compare=False)

    def is_optimal(self) -> bool:
        """Whether the solve succeeded and was verified."""
        return self.success


def is_usable(solution: Any) -> bool:
    """Whether ``solution`` succeeded with a finite value (what a learning step may use)."""
    return bool(solution.success) and bool(np.isfinite(solution.value))


def check_theta_kind(theta: Any, cls: type, what: str, nx: int, nu: int) -> None:
    """Refuse a θ that is not a ``cls`` (named ``what`` in the message) of this nx and nu.

    Raises
    ------
    ParameterError
        ``theta`` is not an instance of ``cls``.
    DimensionError
        Its ``nx`` or ``nu`` is not the scheme's.
    """
    if not isinstance(theta, cls):
        raise ParameterError(f"theta must be {what}; got {type(theta).__name__}")
    if theta.nx != nx or theta.nu != nu:
        raise DimensionError(
            f"theta has nx={theta.nx}, nu={theta.nu}; this scheme has nx={nx}, nu={nu}")


def check_differentiable(solution: Any, allow_subgradient: bool, *,
                         expected: type | tuple[type, ...] = SolutionBase,
                         origin: SchemeKey | None = None) -> None:
    """Refuse to differentiate ``solution`` unless it is a verified, differentiable point.

    Parameters
    ----------
    solution : SolutionBase
        The solve to differentiate.
    allow_subgradient : bool
        Accept weakly active constraints and LICQ failures (a subgradient, not a gradient).
    expected : type or tuple of type
        The solution class(es) the calling scheme produces.
    origin : SchemeKey, optional
        The calling scheme's key: the solution must carry an equal one (it was produced by
        this scheme, a clone, or a scheme of the same structure). None skips the test.

    Raises
    ------
    DifferentiationError
        ``solution`` is not of the expected type, was produced by another scheme, the solve
        failed or was not verified, or (unless ``allow_subgradient``) a constraint is weakly
        active or LICQ fails.
    """
    if not isinstance(solution, expected):
        names = (expected,) if isinstance(expected, type) else expected
        raise DifferentiationError(
            f"expected a solution of type {' or '.join(t.__name__ for t in names)}; got "
            f"{type(solution).__name__}"
        )
    if origin is not None and solution.origin != origin:
        raise DifferentiationError(
            "cannot differentiate a solution of another scheme: "
            f"{origin.difference(solution.origin)}"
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


def check_point(solution: Any, s: Array, theta: ParamSet) -> None:
    """Refuse a ``solution`` that was not solved at this state ``s`` and parameters ``theta``.

    Raises
    ------
    DifferentiationError
        The solution's ``s`` differs from ``s``, or its θ from ``theta`` (the message names
        the first differing field, or the learnable entries).
    """
    if solution.s.shape != s.shape or not np.array_equal(solution.s, s):
        raise DifferentiationError(
            f"the solution was solved at s={np.array2string(solution.s, precision=6)}, not at "
            f"the given s={np.array2string(s, precision=6)}"
        )
    th = solution.theta
    if th is theta:
        return
    if type(th) is not type(theta) or th.shapes() != theta.shapes():
        raise DifferentiationError(
            f"the solution was solved with a {type(th).__name__} of shapes {th.shapes()}, not "
            f"with the given {type(theta).__name__}"
        )
    for name in type(theta).FIELDS:
        if not np.array_equal(th.values[name], theta.values[name]):
            raise DifferentiationError(
                f"the solution was solved with another θ: field {name} differs from the "
                "given theta"
            )
    if th.learnable != theta.learnable or th.flat_index().tolist() != theta.flat_index().tolist():
        raise DifferentiationError(
            "the solution's θ has other learnable entries than the given theta "
            f"({list(th.labels())} vs {list(theta.labels())})"
        )


class SchemeMixin:
    """Shared parts of the schemes.

    :meth:`policy`, :meth:`grad_vector` and :meth:`clone`, written once for every scheme.
    """

    def policy(self, s: ArrayLike, theta: ParamSet, **kw: Any) -> Array:
        """πθ(s) = u0⋆ (``eq:ENMPC:Policy``).

        Keyword arguments (e.g. the per-solve parameters ``p=`` of a general
        :class:`lqmpc.LinearMPC`) are passed to ``value``.

        Raises
        ------
        InfeasibleError
            The problem is infeasible (a :class:`~lqmpc.exceptions.SolverError`).
        SolverError
            The solve failed or could not be verified.
        """
        sol = self.value(s, theta, **kw)  # type: ignore[attr-defined]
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
