"""The validated structure of a linear MPC scheme: what the QP builders read.

:class:`MPCSpec` holds everything that fixes the QP's *structure* (dimensions, horizon,
discount, bounds, slack weights, which stages are constrained, the form and its
prestabilisation); θ fills its numbers. :func:`make_spec` validates the options of
:class:`lqmpc.LinearMPC` by name and builds it; the builders of :mod:`lqmpc.mpc.condensed`
and :mod:`lqmpc.mpc.sparse` take the spec, never the scheme object.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.validation import as_matrix, as_vector, check_choice, check_gamma, reject_complex
from ..exceptions import OptionError, ParameterError

__all__ = ["MPCSpec", "make_spec", "FORMS", "auto_form", "positive_int", "AUTO_MIN_TAIL"]

Array = NDArray[np.float64]

#: Values of ``LinearMPC(form=...)``.
FORMS = ("auto", "condensed", "sparse")


@dataclasses.dataclass(frozen=True, eq=False)
class MPCSpec:
    """Structure of the linear MPC QP (see :class:`lqmpc.LinearMPC` for the meanings).

    Attributes
    ----------
    nx, nu, horizon : int
        Dimensions and the prediction horizon ``N``.
    gamma : float
        Discount factor.
    u_lb, u_ub, x_lb, x_ub : ndarray
        Hard input bounds and nominal (relaxed) state bounds; ``±inf`` where unbounded.
    w, w_f, w2, w2_f : ndarray
        ℓ1 and quadratic slack weights of the stage and terminal state bounds.
    bounded_states : ndarray of int
        States with a finite bound (only they get slacks and bound rows).
    constrain_x0, constrain_stages, constrain_terminal : bool
        Which stages carry the state bounds.
    discount_f, discount_slack : bool
        Whether ``f`` and the slack penalties are discounted by ``γ^k``.
    form : {"condensed", "sparse"}
        The QP form (``"auto"`` already resolved).
    prestabilize : None, "lqr" or ndarray
        Condensed form only: the prestabilising gain (``"lqr"``: θ's LQR gain).
    """

    nx: int
    nu: int
    horizon: int
    gamma: float
    u_lb: Array
    u_ub: Array
    x_lb: Array
    x_ub: Array
    w: Array
    w_f: Array
    w2: Array
    w2_f: Array
    bounded_states: NDArray[np.intp]
    constrain_x0: bool
    constrain_stages: bool
    constrain_terminal: bool
    discount_f: bool
    discount_slack: bool
    form: str
    prestabilize: Any = None

    def replace(self, **changes: Any) -> MPCSpec:
        """Return a copy with some attributes replaced (not re-validated)."""
        return dataclasses.replace(self, **changes)


def positive_int(value: Any, name: str) -> int:
    """Return ``value`` as an int ≥ 1, or raise :class:`ParameterError` naming ``name``.

    Integers and integral floats are accepted; booleans, strings, NaN, ``inf`` and anything
    that is not a real number are not.
    """
    ok = False
    if not isinstance(value, (bool, str, bytes, complex)):
        try:
            ok = float(value) == int(value) and int(value) >= 1 and math.isfinite(float(value))
        except (TypeError, ValueError, OverflowError):
            ok = False
    if not ok:
        raise ParameterError(f"{name} must be a positive integer; got {value!r}")
    return int(value)


#: ``form="auto"`` leaves the condensed form when the last stage weighs less than this
#: fraction of the first (``γ^N``; see :func:`auto_form`).
AUTO_MIN_TAIL = 1e-3


def auto_form(horizon: int, nx: int, nu: int, gamma: float = 1.0) -> str:
    """Return the form ``"auto"`` picks: condensed while N·nx ≤ 320, N·nu ≤ 160, γ^N ≥ 10⁻³.

    The size crossover is the one measured by ``benchmarks/bench_scaling.py``: the dense
    condensed QP with DAQP is faster up to ``N·nx ≈ 320`` (nx = 2: N ≤ 160; N = 20:
    nx ≤ 16). The discount bound is measured by ``benchmarks/bench_long_horizon.py``: with
    ``γ^N`` below :data:`AUTO_MIN_TAIL` the discounted tail of the horizon is nearly flat
    and degenerate, and the dense active-set solve needs hundreds of iterations or fails
    (the paper's example, γ = 0.9: 0.2 s at N = 80, 22 of 40 states failed at N = 160),
    while the sparse form with the Riccati interior point (``solver="auto"``) solves it.
    """
    small = horizon * nx <= 320 and horizon * nu <= 160 and gamma**horizon >= AUTO_MIN_TAIL
    return "condensed" if small else "sparse"


def _vec(v: ArrayLike | None, name: str, n: int, default: float, context: str) -> Array:
    if v is None:
        return np.full(n, default)
    reject_complex(v, name)
    try:
        arr = np.asarray(v, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name} must be numeric; got {v!r}") from exc
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    arr = as_vector(arr, name, n, finite=False, context=context)
    if np.any(np.isnan(arr)):
        raise ParameterError(f"{name} must not contain NaN")
    return arr.copy()


def make_spec(
    nx: Any,
    nu: Any,
    horizon: Any,
    *,
    gamma: float = 1.0,
    u_lb: ArrayLike | None = None,
    u_ub: ArrayLike | None = None,
    x_lb: ArrayLike | None = None,
    x_ub: ArrayLike | None = None,
    w: ArrayLike | float = 1e2,
    w_f: ArrayLike | float | None = None,
    w2: ArrayLike | float = 0.0,
    w2_f: ArrayLike | float | None = None,
    constrain_x0: bool = True,
    constrain_stages: bool = True,
    constrain_terminal: bool = True,
    discount_f: bool = False,
    discount_slack: bool = True,
    form: str = "auto",
    prestabilize: bool | ArrayLike | None = False,
) -> MPCSpec:
    """Validate the structural options of :class:`lqmpc.LinearMPC` and build the spec.

    Raises
    ------
    ParameterError
        A dimension that is not a positive integer, NaN bounds, ``lb > ub``, negative or
        non-finite weights, a bounded state without slack cost, ``gamma`` outside (0, 1].
    OptionError
        An unknown ``form``, or ``prestabilize`` without the condensed form.
    DimensionError
        A bound or weight of the wrong length.
    """
    nx = positive_int(nx, "nx")
    nu = positive_int(nu, "nu")
    horizon = positive_int(horizon, "horizon")
    gamma = check_gamma(gamma)
    ctx = f"(nx={nx}, nu={nu})"
    u_lb_a = _vec(u_lb, "u_lb", nu, -np.inf, ctx)
    u_ub_a = _vec(u_ub, "u_ub", nu, np.inf, ctx)
    x_lb_a = _vec(x_lb, "x_lb", nx, -np.inf, ctx)
    x_ub_a = _vec(x_ub, "x_ub", nx, np.inf, ctx)
    for name, arr, bad in (("u_lb", u_lb_a, np.inf), ("u_ub", u_ub_a, -np.inf),
                           ("x_lb", x_lb_a, np.inf), ("x_ub", x_ub_a, -np.inf)):
        if np.any(arr == bad):
            raise ParameterError(
                f"{name} must not be {bad} (a bound that no value satisfies); got {arr}"
            )
    if np.any(u_lb_a > u_ub_a):
        raise ParameterError("u_lb must be ≤ u_ub elementwise")
    if np.any(x_lb_a > x_ub_a):
        raise ParameterError("x_lb must be ≤ x_ub elementwise")
    w_a = _vec(w, "w", nx, 0.0, ctx)
    w_f_a = w_a.copy() if w_f is None else _vec(w_f, "w_f", nx, 0.0, ctx)
    w2_a = _vec(w2, "w2", nx, 0.0, ctx)
    w2_f_a = w2_a.copy() if w2_f is None else _vec(w2_f, "w2_f", nx, 0.0, ctx)
    weights = {"w": w_a, "w_f": w_f_a, "w2": w2_a, "w2_f": w2_f_a}
    for name, arr in weights.items():
        if np.any(~np.isfinite(arr)) or np.any(arr < 0):
            raise ParameterError(f"{name} must be finite and ≥ 0")
    bounded = np.flatnonzero(np.isfinite(x_lb_a) | np.isfinite(x_ub_a))
    for name in ("w", "w_f"):
        if np.any(weights[name][bounded] + weights[name.replace("w", "w2")][bounded] <= 0):
            raise ParameterError(
                f"{name} must be > 0 for every state with a finite bound (a slack "
                "without cost leaves the bound meaningless); make the bound infinite instead"
            )
    if not isinstance(form, str):
        raise OptionError(f"form must be a string, one of {FORMS}; got {form!r}")
    check_choice(form, "form", FORMS)
    if form == "auto":
        form = auto_form(horizon, nx, nu, gamma)
    if prestabilize is False or prestabilize is None:
        pre: Any = None
    elif prestabilize is True:
        if form != "condensed":
            raise OptionError("prestabilize needs form='condensed'")
        pre = "lqr"
    else:
        if form != "condensed":
            raise OptionError("prestabilize needs form='condensed'")
        pre = as_matrix(prestabilize, "prestabilize", (nu, nx)).copy()
    return MPCSpec(
        nx=nx, nu=nu, horizon=horizon, gamma=gamma, u_lb=u_lb_a, u_ub=u_ub_a, x_lb=x_lb_a,
        x_ub=x_ub_a, w=w_a, w_f=w_f_a, w2=w2_a, w2_f=w2_f_a, bounded_states=bounded,
        constrain_x0=bool(constrain_x0), constrain_stages=bool(constrain_stages),
        constrain_terminal=bool(constrain_terminal), discount_f=bool(discount_f),
        discount_slack=bool(discount_slack), form=form, prestabilize=pre,
    )
