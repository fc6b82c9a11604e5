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

__all__ = ["MPCSpec", "GeneralSpec", "make_spec", "FORMS", "auto_form", "positive_int",
           "GENERAL_OPTIONS", "AUTO_MIN_TAIL"]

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
    general : GeneralSpec or None
        The general terms (stage rows, terminal set, rates, per-stage or hard bounds,
        per-solve parameters); None for the default scheme, whose QP is unchanged.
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
    general: Any = None

    def replace(self, **changes: Any) -> MPCSpec:
        """Return a copy with some attributes replaced (not re-validated)."""
        return dataclasses.replace(self, **changes)


#: The keyword arguments of :class:`lqmpc.LinearMPC` that make a scheme *general*.
GENERAL_OPTIONS = ("C", "D", "e", "w_c", "w2_c", "C_f", "e_f", "w_cf", "w2_cf", "C_eq",
                   "e_eq", "R_du", "du_lb", "du_ub", "x_hard", "per_solve")


@dataclasses.dataclass(frozen=True, eq=False)
class GeneralSpec:
    """The general terms of a linear MPC scheme (see :class:`lqmpc.LinearMPC`).

    Attributes
    ----------
    u_lb, u_ub : ndarray, shape (N, nu)
        Hard input bounds per stage.
    x_lb, x_ub : ndarray, shape (N+1, nx)
        State bounds per stage (nominal values; θ's ``x_lb``/``x_ub`` are added).
    x_hard : ndarray of bool, shape (nx,)
        States whose bounds are hard on ``x_1..x_N`` (no slack; not imposed on ``x_0 = s``).
    C, D : ndarray, shapes (nc, nx), (nc, nu)
        Stage rows ``C x_k + D u_k ≤ e_k + θ.e``, ``k = 0..N-1``.
    e : ndarray, shape (N, nc)
        Their right-hand sides per stage.
    w_c, w2_c : ndarray, shape (nc,)
        ℓ1 and quadratic slack weights per row; a row with both zero is hard.
    C_f, e_f, w_cf, w2_cf : ndarray
        Terminal rows ``C_f x_N ≤ e_f + θ.e_f`` and their slack weights.
    C_eq, e_eq : ndarray
        Terminal equality ``C_eq x_N = e_eq`` (hard).
    R_du : ndarray, shape (nu, nu)
        Input-rate weight: ``Σ_k γ^k (u_k − u_{k−1})ᵀ R_du (u_k − u_{k−1})``.
    du_lb, du_ub : ndarray, shape (nu,)
        Hard rate bounds ``du_lb ≤ u_k − u_{k−1} ≤ du_ub`` (``±inf``: none).
    """

    u_lb: Array
    u_ub: Array
    x_lb: Array
    x_ub: Array
    x_hard: NDArray[np.bool_]
    C: Array
    D: Array
    e: Array
    w_c: Array
    w2_c: Array
    C_f: Array
    e_f: Array
    w_cf: Array
    w2_cf: Array
    C_eq: Array
    e_eq: Array
    R_du: Array
    du_lb: Array
    du_ub: Array

    @property
    def nc(self) -> int:
        """Number of stage rows."""
        return int(self.C.shape[0])

    @property
    def ncf(self) -> int:
        """Number of terminal rows."""
        return int(self.C_f.shape[0])

    @property
    def has_rate(self) -> bool:
        """Whether a rate penalty or a rate bound is present."""
        return bool(np.any(self.R_du) or np.isfinite(self.du_lb).any()
                    or np.isfinite(self.du_ub).any())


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
AUTO_MIN_TAIL = 0.03


def auto_form(horizon: int, nx: int, nu: int, gamma: float = 1.0,
              riccati: bool = True) -> str:
    """Return the form ``"auto"`` picks: condensed while N·nx ≤ 200, N·nu ≤ 100, γ^N ≥ 0.03.

    ``riccati``: whether the sparse form would be solved by the Riccati interior point
    (``solver="auto"`` on the default QP); otherwise (OSQP: general terms or an explicit
    sparse solver) the bounds are N·nx ≤ 320, N·nu ≤ 160.

    The size crossover is the one measured by ``benchmarks/bench_scaling.py``: the dense
    condensed QP with DAQP is faster than the sparse QP with OSQP up to ``N·nx ≈ 320``
    (nx = 2: N ≤ 160; N = 20: nx ≤ 16), and faster than the sparse QP with the Riccati
    interior point up to ``N·nx ≈ 200``: on random systems (nu = nx/2, 2026-12-22) the
    condensed Vθ was faster at N·nx ≤ 180 ((2, 1, 80): 0.84 against 1.2 ms; (6, 3, 30):
    1.2 against 1.7 ms; (8, 4, 20) equal) and slower at N·nx ≥ 240 ((2, 1, 120): 1.8 against
    1.6 ms; (8, 4, 30): 2.1 against 0.84 ms; (12, 6, 20): 4.6 against 0.86 ms; (16, 8, 20):
    6.4 against 0.95 ms; (2, 1, 160): 4.7 against 2.1 ms).
    The discount bound is measured by ``benchmarks/bench_long_horizon.py``: with
    ``γ^N`` below :data:`AUTO_MIN_TAIL` the discounted tail of the horizon is nearly flat
    and degenerate, and the dense active-set solve needs hundreds of iterations or fails
    (the paper's example, γ = 0.9: 0.2 s at N = 80, 22 of 40 states failed at N = 160),
    while the sparse form with the Riccati interior point (``solver="auto"``) solves it.
    The bound was 10⁻³ until the Riccati backend gained its exact active-set phase; then the
    paper's example crossed over between N = 33 (γ^N = 0.031; condensed + DAQP 0.8–0.9 ms,
    sparse + Riccati 1.7–4.8 ms) and N = 36 (0.023; 5.5–13 ms against 1.4–2.8 ms), with a
    condensed Hessian of condition ≈ 600 only: DAQP's iterations, not ill-conditioning.
    """
    cap = 200 if riccati else 320
    small = horizon * nx <= cap and 2 * horizon * nu <= cap and gamma**horizon >= AUTO_MIN_TAIL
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
    riccati: bool = True,
    **general: Any,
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
    unknown = sorted(set(general) - set(GENERAL_OPTIONS))
    if unknown:
        raise OptionError(f"unknown LinearMPC option(s) {unknown}; the general ones are "
                          f"{list(GENERAL_OPTIONS)}")
    staged = {}
    for name, val in (("u_lb", u_lb), ("u_ub", u_ub), ("x_lb", x_lb), ("x_ub", x_ub)):
        if val is not None and np.ndim(val) == 2:
            rows = horizon if name.startswith("u") else horizon + 1
            n = nu if name.startswith("u") else nx
            staged[name] = _staged(val, name, rows, n)
    if staged:  # the structural checks below see the loosest bound of every entry
        u_lb = staged["u_lb"][0] if "u_lb" in staged else u_lb
        u_ub = staged["u_ub"][0] if "u_ub" in staged else u_ub
        x_lb = staged["x_lb"].min(axis=0) if "x_lb" in staged else x_lb
        x_ub = staged["x_ub"].max(axis=0) if "x_ub" in staged else x_ub
    x_hard = _bool_mask(general.get("x_hard", False), "x_hard", nx)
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
    soft_bounded = bounded[~x_hard[bounded]]
    for name in ("w", "w_f"):
        if np.any(weights[name][soft_bounded]
                  + weights[name.replace("w", "w2")][soft_bounded] <= 0):
            raise ParameterError(
                f"{name} must be > 0 for every state with a finite bound (a slack "
                "without cost leaves the bound meaningless); make the bound infinite instead"
            )
    if not isinstance(form, str):
        raise OptionError(f"form must be a string, one of {FORMS}; got {form!r}")
    check_choice(form, "form", FORMS)
    if form == "auto":  # the sparse form of general terms is not solved by Riccati
        plain = not staged and not any(v is not None and v is not False
                                       for v in general.values())
        form = auto_form(horizon, nx, nu, gamma, riccati and plain)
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
    gen = None
    if staged or any(k != "per_solve" and general[k] is not None for k in general) \
            or general.get("per_solve"):
        if pre is not None:
            raise OptionError("prestabilize is not available with the general terms "
                              f"({sorted(k for k in general if general[k] is not None)})")
        gen = _general_spec(nx, nu, horizon, staged, u_lb_a, u_ub_a, x_lb_a, x_ub_a,
                            x_hard, general)
    return MPCSpec(
        nx=nx, nu=nu, horizon=horizon, gamma=gamma, u_lb=u_lb_a, u_ub=u_ub_a, x_lb=x_lb_a,
        x_ub=x_ub_a, w=w_a, w_f=w_f_a, w2=w2_a, w2_f=w2_f_a, bounded_states=bounded,
        constrain_x0=bool(constrain_x0), constrain_stages=bool(constrain_stages),
        constrain_terminal=bool(constrain_terminal), discount_f=bool(discount_f),
        discount_slack=bool(discount_slack), form=form, prestabilize=pre, general=gen,
    )


def _staged(value: Any, name: str, rows: int, n: int) -> Array:
    """Return a per-stage bound of shape ``(rows, n)`` (no NaN)."""
    reject_complex(value, name)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name} must be numeric; got {value!r}") from exc
    if arr.shape != (rows, n):
        from ..exceptions import DimensionError

        raise DimensionError(f"{name} per stage must have shape ({rows}, {n}); got {arr.shape}")
    if np.isnan(arr).any():
        raise ParameterError(f"{name} must not contain NaN")
    return arr


def _bool_mask(value: Any, name: str, n: int) -> NDArray[np.bool_]:
    """``True``/``False`` or a boolean vector of length ``n``."""
    if value is None or value is False or value is True:
        return np.full(n, bool(value))
    arr = np.asarray(value)
    if arr.dtype != bool or arr.shape != (n,):
        raise ParameterError(f"{name} must be True, False or a boolean vector of length {n}; "
                             f"got {value!r}")
    return arr.copy()


def _rows(value: Any, name: str, ncols: int | None, nrows: int | None = None) -> Array:
    """Return a row matrix ``(nrows, ncols)``."""
    if value is None:
        return np.zeros((0 if nrows is None else nrows, ncols or 0))
    arr = as_matrix(value, name, (nrows, ncols))
    return arr.copy()


def _weights(value: Any, name: str, n: int) -> Array:
    arr = _vec(value, name, n, 0.0, f"(one per row, {n} rows)")
    if np.any(~np.isfinite(arr)) or np.any(arr < 0):
        raise ParameterError(f"{name} must be finite and ≥ 0")
    return arr


def _general_spec(nx, nu, N, staged, u_lb, u_ub, x_lb, x_ub, x_hard, g) -> GeneralSpec:
    """Validate the general options of :class:`lqmpc.LinearMPC` (names in the messages)."""
    from ..exceptions import DimensionError

    ul = staged.get("u_lb", np.tile(u_lb, (N, 1)))
    uu = staged.get("u_ub", np.tile(u_ub, (N, 1)))
    xl = staged.get("x_lb", np.tile(x_lb, (N + 1, 1)))
    xu = staged.get("x_ub", np.tile(x_ub, (N + 1, 1)))
    for name, lo, hi in (("u", ul, uu), ("x", xl, xu)):
        if np.any(lo > hi):
            raise ParameterError(f"{name}_lb must be ≤ {name}_ub elementwise (every stage)")
        if np.any(lo == np.inf) or np.any(hi == -np.inf):
            raise ParameterError(f"{name}_lb must not be +inf nor {name}_ub -inf")
    C = g.get("C")
    D = g.get("D")
    e = g.get("e")
    if (C is None) != (e is None) or (D is not None and C is None):
        raise ParameterError("stage rows need C and e (and optionally D): C x_k + D u_k ≤ e")
    Cm = _rows(C, "C", nx)
    nc = Cm.shape[0]
    Dm = np.zeros((nc, nu)) if D is None else _rows(D, "D", nu, nc)
    if nc:
        reject_complex(e, "e")
        ea = np.array(e, dtype=float)
        if ea.ndim <= 1:
            ea = np.tile(as_vector(np.atleast_1d(ea), "e", nc, finite=False,
                                   context=f"(nc={nc} rows of C)"), (N, 1))
        elif ea.shape != (N, nc):
            raise DimensionError(f"e must have shape ({nc},) or ({N}, {nc}) (per stage); "
                                 f"got {ea.shape}")
        if np.isnan(ea).any() or np.any(ea == -np.inf):
            raise ParameterError("e must not contain NaN or -inf")
    else:
        ea = np.zeros((N, 0))
    w_c = _weights(g.get("w_c"), "w_c", nc)
    w2_c = _weights(g.get("w2_c"), "w2_c", nc)
    C_f = g.get("C_f")
    e_f = g.get("e_f")
    if (C_f is None) != (e_f is None):
        raise ParameterError("a terminal set needs C_f and e_f: C_f x_N ≤ e_f")
    Cf = _rows(C_f, "C_f", nx)
    ncf = Cf.shape[0]
    ef = _vec(e_f, "e_f", ncf, 0.0, f"(ncf={ncf} rows of C_f)")
    if np.any(ef == -np.inf):
        raise ParameterError("e_f must not contain -inf")
    w_cf = _weights(g.get("w_cf"), "w_cf", ncf)
    w2_cf = _weights(g.get("w2_cf"), "w2_cf", ncf)
    C_eq = g.get("C_eq")
    e_eq = g.get("e_eq")
    if (C_eq is None) != (e_eq is None):
        raise ParameterError("a terminal equality needs C_eq and e_eq: C_eq x_N = e_eq")
    Ce = _rows(C_eq, "C_eq", nx)
    ee = _vec(e_eq, "e_eq", Ce.shape[0], 0.0, f"({Ce.shape[0]} rows of C_eq)")
    if not np.isfinite(ee).all():
        raise ParameterError("e_eq must be finite")
    R = g.get("R_du")
    if R is None:
        Rm = np.zeros((nu, nu))
    else:
        Rm = np.diag(_vec(R, "R_du", nu, 0.0, f"(nu={nu})")) if np.ndim(R) <= 1 \
            else as_matrix(R, "R_du", (nu, nu), symmetric=True).copy()
        if not np.isfinite(Rm).all() or np.linalg.eigvalsh(Rm).min() < -1e-12 * max(
                1.0, float(np.abs(Rm).max())):
            raise ParameterError("R_du must be finite and positive semidefinite")
    dl = _vec(g.get("du_lb"), "du_lb", nu, -np.inf, f"(nu={nu})")
    du = _vec(g.get("du_ub"), "du_ub", nu, np.inf, f"(nu={nu})")
    if np.any(dl > du) or np.any(dl == np.inf) or np.any(du == -np.inf):
        raise ParameterError("du_lb must be ≤ du_ub elementwise (and neither +inf/-inf)")
    return GeneralSpec(u_lb=ul, u_ub=uu, x_lb=xl, x_ub=xu, x_hard=x_hard, C=Cm, D=Dm, e=ea,
                       w_c=w_c, w2_c=w2_c, C_f=Cf, e_f=ef, w_cf=w_cf, w2_cf=w2_cf, C_eq=Ce,
                       e_eq=ee, R_du=Rm, du_lb=dl, du_ub=du)
