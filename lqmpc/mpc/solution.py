"""The solution of Vθ(s) or Qθ(s, a) of a linear (or tree) MPC scheme."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..core.scheme import SolutionBase
from .qp import Structured

__all__ = ["MPCSolution"]

Array = NDArray[np.float64]


@dataclasses.dataclass(frozen=True, eq=False)
class MPCSolution(SolutionBase):
    """The solution of Vθ(s) or Qθ(s, a) (the fields of :class:`~lqmpc.core.scheme.SolutionBase`).

    Attributes
    ----------
    kind : {"V", "Q"}
        Which problem was solved.
    s, a : ndarray
        State (and, for Qθ, the imposed first input).
    value : float
        Optimal value (NaN unless ``success``).
    u0 : ndarray
        First input of the optimal sequence, πθ(s) for ``kind="V"``.
    primal_dual : Structured
        States, inputs, slacks and every multiplier (see :class:`lqmpc.mpc.qp.Structured`
        for the sign conventions).
    status : str
        ``"optimal"``, ``"infeasible"``, ``"inaccurate"``, ``"max_iter"``, ``"failed"``.
    success : bool
        True only for a verified optimal solution (KKT residuals below tolerance).
    iterations : int
        Iterations of the backend.
    solve_time : float
        Seconds spent in the backend.
    kkt_residual : float
        Max of primal infeasibility, stationarity and dual-sign violation.
    n_weakly_active : int
        Constraints at their bound with a (numerically) zero multiplier; the gradient is
        then only a subgradient.
    licq : bool
        Whether the constraints at their bounds are linearly independent.
    backend, form : str
        Solver and QP form used.
    p : ndarray or None
        The per-solve parameter vector of a general scheme (None: zero or none).
    """

    _pd: Any = dataclasses.field(default=None, repr=False)
    backend: str = ""
    form: str = ""
    _z: Array | None = dataclasses.field(default=None, repr=False)
    _y: Array | None = dataclasses.field(default=None, repr=False)
    _aux: Any = dataclasses.field(default=None, repr=False)
    p: Array | None = dataclasses.field(default=None, repr=False)

    @classmethod
    def _trusted(cls, **fields: Any) -> MPCSolution:
        """Build from checked fields without the frozen dataclass's ``__init__`` (same object).

        The package's fast constructor: the fields not given take their defaults.
        """
        sol = object.__new__(cls)
        d = sol.__dict__
        d.update(_DEFAULTS)
        d.update(fields)
        return sol

    @functools.cached_property
    def primal_dual(self) -> Structured:
        """States, inputs, slacks and multipliers (recovered from the QP on first access)."""
        pd = self._pd
        return pd() if callable(pd) else pd

    @property
    def x(self) -> Array:
        """Predicted states, shape (N+1, nx)."""
        return self.primal_dual.x

    @property
    def u(self) -> Array:
        """Predicted inputs, shape (N, nu)."""
        return self.primal_dual.u

    @property
    def sigma(self) -> Array:
        """Slacks, shape (N+1, nx)."""
        return self.primal_dual.sigma


#: The defaults of :class:`MPCSolution`'s fields (those :meth:`MPCSolution._trusted` fills).
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(MPCSolution)
             if f.default is not dataclasses.MISSING}
