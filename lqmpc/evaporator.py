r"""The evaporation process of Gros & Zanon (section "Evaporation Process").

The forced-circulation evaporator of Newell & Lee (1989), as used by Wang & Cameron (1994),
Sonntag et al. (2006), Amrit et al. (2011/2013) and Zanon et al. (2016) for economic MPC:

.. math::

    M \dot X_2 = F_1 X_1 - F_2 X_2, \qquad C \dot P_2 = F_4 - F_5,

with the algebraic relations

.. math::

    T_2 &= a P_2 + b X_2 + c, & T_3 &= d P_2 + e, & T_{100} &= f P_{100} + g, \\
    U_{A1} &= h (F_1 + F_3), & Q_{100} &= U_{A1} (T_{100} - T_2), & F_{100} &= Q_{100}/λ_s, \\
    Q_{200} &= \frac{U_{A2} (T_3 - T_{200})}{1 + U_{A2}/(2 C_p F_{200})}, &
    F_5 &= Q_{200}/λ, & λ F_4 &= Q_{100} - F_1 C_p (T_2 - T_1), \\
    F_2 &= F_1 - F_4,

states ``x = (X2, P2)`` (product concentration in %, operating pressure in kPa), inputs
``u = (P100, F200)`` (steam pressure in kPa, cooling-water flow in kg/min) and the
disturbances ``d = (X1, F1, T1, T200)`` (feed concentration, feed flow, feed temperature,
cooling-water inlet temperature), constant in the control model. The economic stage cost
is ``L = 10.09 (F2 + F3) + 600 F100 + 0.6 F200``.

The constant ``g`` (resolution of the paper's table)
-----------------------------------------------------
Table ``tab:parameters`` of the paper prints ``g = 55``; this is a transcription slip (it
repeats ``e = 55``, the intercept of ``T3 = d P2 + e``). Every source the paper cites uses
the steam-saturation line ``T100 = 0.1538 P100 + 90`` of Newell & Lee: Amrit, Rawlings &
Angeli (2011), Zanon, Gros & Diehl (2016, section 8) and the TuneMPC example of the latter
(``examples/evaporation_process/main.py`` of jdeschut/tunempc, ``g = 90``). Only
``g = 90`` reproduces the published economic optimal steady state
``X2 = 25, P2 = 49.743, P100 = 191.713, F200 = 215.888`` (:func:`optimal_steady_state`,
checked in ``tests/test_evaporator.py``); with ``g = 55`` the optimum moves to
``P2 = 44.82, P100 = 400`` (the steam-pressure bound becomes active), a different
operating point. :class:`EvaporatorParameters` therefore defaults to ``g = 90``.

Discretisation
--------------
Time is in minutes (flows in kg/min, ``M`` in kg, ``C`` in kg/kPa). The sampling time is
``Ts = 1 min``: the TuneMPC implementation of Zanon et al.'s evaporator example integrates the
ODE over ``tf = 1`` per MPC stage (Amrit et al. are reported to use a 1 min sample too; that
was not checked against their paper here). The control model is the explicit classic
Runge–Kutta (RK4) map over ``Ts`` with ``substeps`` equal sub-intervals (default 2), input
and disturbance held constant over the interval (zero-order hold). At the optimal steady
state the linearised time constants are about 4.4 min and 30 min. Against a tight adaptive
reference (DOP853, tolerance 1e-13) the one-step error of the default map is about 1e-4 near
the operating point and below 5e-3 anywhere in the state/input box (``substeps=4``: 4e-6 and
2e-4); it is small next to the one-step effect of the plant's disturbances (≈0.5 in X2). The
*same* map is used by the plant (:class:`EvaporatorEnv`), so a noise-free plant coincides
with the control model exactly.

Derivatives
-----------
:meth:`Evaporator.linearize` propagates the exact forward sensitivities through the RK4
stages (the Jacobian of the discrete map, exact to rounding) using the analytic Jacobian of
the ODE right-hand side. The code is complex-safe, so second derivatives of ``χᵀ F(x, u)``
(:meth:`Evaporator.hessian_vector`) are complex-step derivatives of that exact Jacobian,
again exact to rounding (no subtractive cancellation).

Plant
-----
:class:`EvaporatorEnv` draws the disturbances ``X1, F1, T1, T200`` around their nominal
values ``(5, 10, 40, 25)`` with the spreads the paper gives, ``(1, 2, 8, 5)``, read as
**standard deviations** of independent Gaussians (the paper writes "variance σ = ..." but
uses the symbol of a standard deviation; a variance of 8 °C² would be a spread of 2.8 °C).
A new draw is made at every sampling instant and held over the interval (i.i.d. per step).
Draws of the two non-negative quantities ``X1`` and ``F1`` are clipped at 0 (a 5σ event for
``X1``). The paper's sentence lists the feed flow as "F_2"; ``F2`` is the product flow,
computed by the model, so the random flow is the feed flow ``F1``.

The penalty weight w = 1
------------------------
The paper fixes ``w = 1`` for the ℓ1 relaxation of the state bounds, in the plant cost and in
the ENMPC. At the optimal steady state the multiplier of ``X2 ≥ 25`` is ``μ ≈ 60.3``
(:attr:`SteadyState.mu_lb`), so with ``w = 1`` the relaxation is far from exact: the optimal
steady state of the *relaxed* economic problem is ``X2 ≈ 13.4`` at ``u = (100, 100)`` with
``L ≈ 4998`` (versus 6210 with the bound enforced). A scheme or a plant cost with ``w = 1``
therefore trades product quality for cost; keep this in mind when reading closed-loop results.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from numpy.typing import ArrayLike, NDArray

from .core.validation import as_scalar, as_vector
from .exceptions import OptionError, ParameterError, SolverError

__all__ = [
    "EvaporatorParameters",
    "Evaporator",
    "AlgebraicStates",
    "SteadyState",
    "optimal_steady_state",
    "initial_theta",
    "EvaporatorEnv",
    "DISTURBANCE_NAMES",
    "NOMINAL_DISTURBANCE",
    "DISTURBANCE_STD",
    "X_LB",
    "X_UB",
    "U_LB",
    "U_UB",
    "PUBLISHED_STEADY_STATE",
]

Array = NDArray[Any]

#: Names of the disturbance vector ``d`` in the order used everywhere.
DISTURBANCE_NAMES: tuple[str, ...] = ("X1", "F1", "T1", "T200")
#: Nominal disturbance (Table tab:parameters): X1 = 5 %, F1 = 10, T1 = 40, T200 = 25.
NOMINAL_DISTURBANCE = np.array([5.0, 10.0, 40.0, 25.0])
#: Standard deviations of the plant's disturbances (σ_X1 = 1, σ_F1 = 2, σ_T1 = 8, σ_T200 = 5).
DISTURBANCE_STD = np.array([1.0, 2.0, 8.0, 5.0])
#: State bounds ``(X2, P2)`` of the paper, relaxed in the plant cost and in the ENMPC.
X_LB = np.array([25.0, 40.0])
X_UB = np.array([100.0, 80.0])
#: Input bounds ``(P100, F200)`` (hard).
U_LB = np.array([100.0, 100.0])
U_UB = np.array([400.0, 400.0])
#: Economic optimal steady state reported by Amrit et al. (2013) and Zanon et al. (2016).
PUBLISHED_STEADY_STATE = {"X2": 25.0, "P2": 49.743, "P100": 191.713, "F200": 215.888}

for _a in (NOMINAL_DISTURBANCE, DISTURBANCE_STD, X_LB, X_UB, U_LB, U_UB):
    _a.setflags(write=False)


@dataclasses.dataclass(frozen=True)
class EvaporatorParameters:
    """Constant model parameters (Table tab:parameters, with ``g = 90``; see the module notes).

    The disturbances ``X1, F1, T1, T200`` are not parameters: they are the input ``d`` of the
    model functions (nominal values :data:`NOMINAL_DISTURBANCE`).
    """

    a: float = 0.5616
    b: float = 0.3126
    c: float = 48.43
    d: float = 0.507
    e: float = 55.0
    f: float = 0.1538
    g: float = 90.0
    h: float = 0.16
    M: float = 20.0
    C: float = 4.0
    UA2: float = 6.84
    Cp: float = 0.07
    lam: float = 38.5
    lam_s: float = 36.6
    F3: float = 50.0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = as_scalar(getattr(self, field.name), f"EvaporatorParameters.{field.name}")
            object.__setattr__(self, field.name, value)
        for name in ("M", "C", "UA2", "Cp", "lam", "lam_s"):
            if getattr(self, name) <= 0:
                raise ParameterError(f"EvaporatorParameters.{name} must be positive")


class AlgebraicStates(NamedTuple):
    """Algebraic variables of the model at one point (arrays broadcast like the inputs)."""

    T2: Array
    T3: Array
    T100: Array
    UA1: Array
    Q100: Array
    F100: Array
    Q200: Array
    F5: Array
    F4: Array
    F2: Array


class SteadyState(NamedTuple):
    """Economic optimal steady state of the discrete model and its multipliers.

    The point solves ``min L(x, u)`` subject to ``F(x, u) = x`` and the hard bounds (for
    ``gamma = 1``; for ``gamma < 1`` it is the stationary point of the discounted problem,
    see :func:`optimal_steady_state`). With ``w = (x, u)`` the multipliers satisfy

    ``∇L + [F_xᵀ − I/γ; F_uᵀ] ν − μ_lb + μ_ub = 0``,  ``μ_lb, μ_ub ≥ 0``,

    where ``μ_lb``/``μ_ub`` (length ``nx + nu``) belong to the lower/upper bounds of ``w``.

    Attributes
    ----------
    x, u : ndarray
        Steady state and input.
    cost : float
        ``L(x, u)``.
    nu : ndarray, shape (nx,)
        Multiplier of ``F(x, u) − x = 0`` (the paper's χ at a stationary trajectory).
    mu_lb, mu_ub : ndarray, shape (nx + nu,)
        Bound multipliers.
    active_lb, active_ub : ndarray of bool
        Bounds treated as active.
    gamma : float
        Discount the stationarity condition was written for.
    kkt_residual : float
        Max-norm of the stationarity and feasibility residuals.
    """

    x: Array
    u: Array
    cost: float
    nu: Array
    mu_lb: Array
    mu_ub: Array
    active_lb: Array
    active_ub: Array
    gamma: float
    kkt_residual: float


def _batch(x: ArrayLike, n: int, name: str) -> Array:
    arr = np.asarray(x)
    if arr.dtype.kind not in "fc":
        arr = arr.astype(float)
    if arr.shape[-1:] != (n,):
        raise ParameterError(f"{name} must have last dimension {n}; got shape {arr.shape}")
    return arr


class Evaporator:
    """The evaporator model: ODE, RK4 map, exact Jacobians and the economic cost.

    All functions accept batches: ``x`` of shape ``(..., 2)``, ``u`` of shape ``(..., 2)`` and
    ``d`` of shape ``(..., 4)`` (default :data:`NOMINAL_DISTURBANCE`) broadcast against each
    other. Complex inputs are accepted (complex-step differentiation).

    Parameters
    ----------
    params : EvaporatorParameters, optional
        Model constants (default: the paper's table with ``g = 90``).
    sample_time : float
        Sampling time ``Ts`` in minutes (default 1).
    substeps : int
        RK4 sub-intervals per sample (default 2).
    disturbance : array_like, shape (4,), optional
        The ``d`` the control-model methods use when none is passed (default nominal).

    Examples
    --------
    >>> import numpy as np
    >>> m = Evaporator()
    >>> x_s, u_s = np.array([25.0, 49.743]), np.array([191.713, 215.888])
    >>> bool(np.allclose(m.rhs(x_s, u_s), 0.0, atol=1e-3))
    True
    >>> xn, A, B = m.linearize(x_s, u_s)
    >>> A.shape, B.shape
    ((2, 2), (2, 2))
    """

    nx: ClassVar[int] = 2
    nu: ClassVar[int] = 2
    nd: ClassVar[int] = 4
    STATE_NAMES: ClassVar[tuple[str, ...]] = ("X2", "P2")
    INPUT_NAMES: ClassVar[tuple[str, ...]] = ("P100", "F200")

    def __init__(
        self,
        params: EvaporatorParameters | None = None,
        *,
        sample_time: float = 1.0,
        substeps: int = 2,
        disturbance: ArrayLike | None = None,
    ) -> None:
        self.params = EvaporatorParameters() if params is None else params
        if not isinstance(self.params, EvaporatorParameters):
            raise ParameterError("params must be an EvaporatorParameters")
        self.sample_time = as_scalar(sample_time, "sample_time")
        if self.sample_time <= 0:
            raise ParameterError(f"sample_time must be positive; got {self.sample_time}")
        if int(substeps) != substeps or substeps < 1:
            raise ParameterError(f"substeps must be a positive integer; got {substeps!r}")
        self.substeps = int(substeps)
        d = NOMINAL_DISTURBANCE if disturbance is None else disturbance
        self.disturbance = as_vector(d, "disturbance", 4).copy()
        self.disturbance.setflags(write=False)
        p = self.params
        self._pvec = np.array([p.a, p.b, p.c, p.d, p.e, p.f, p.g, p.h, p.M, p.C, p.UA2, p.Cp,
                               p.lam, p.lam_s, p.F3])

    def __repr__(self) -> str:
        return (
            f"Evaporator(sample_time={self.sample_time:g}, substeps={self.substeps}, "
            f"g={self.params.g:g})"
        )

    # ------------------------------------------------------------------ continuous model
    def _d(self, d: ArrayLike | None) -> Array:
        return self.disturbance if d is None else _batch(d, 4, "d")

    @staticmethod
    def _flat(x: Array, u: Array, d: Array, *more: Array) -> tuple | None:
        """Real inputs broadcast and flattened to ``(n, ·)`` for the compiled kernels.

        Returns ``(batch_shape, x, u, d, *more)`` or None when the compiled path does not
        apply (numba missing, or complex inputs: the complex-step callers use numpy).
        """
        if not HAVE_NUMBA:
            return None
        if (x.ndim == 2 and d.ndim == 1 and x.dtype == np.float64 and d.dtype == np.float64
                and all(a.shape == x.shape and a.dtype == np.float64 for a in (u, *more))):
            # the common case (one stage per row, one disturbance): no broadcasting
            return (x.shape[:1], np.ascontiguousarray(x), np.ascontiguousarray(u), d[None, :],
                    *(np.ascontiguousarray(a) for a in more))
        arrs = (x, u, d, *more)
        if any(a.dtype != np.float64 for a in arrs):
            return None
        shape = np.broadcast_shapes(*(a.shape[:-1] for a in arrs))
        n = int(np.prod(shape, dtype=int))
        out = [np.ascontiguousarray(np.broadcast_to(a, (*shape, a.shape[-1]))).reshape(n, -1)
               for a in arrs]
        return (shape, *out)

    def algebraic(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> AlgebraicStates:
        """Return the algebraic variables ``T2 ... F2`` at ``(x, u, d)``."""
        p = self.params
        x, u, d = _batch(x, 2, "x"), _batch(u, 2, "u"), self._d(d)
        X2, P2 = x[..., 0], x[..., 1]
        P100, F200 = u[..., 0], u[..., 1]
        X1, F1, T1, T200 = d[..., 0], d[..., 1], d[..., 2], d[..., 3]
        T2 = p.a * P2 + p.b * X2 + p.c
        T3 = p.d * P2 + p.e
        T100 = p.f * P100 + p.g
        UA1 = p.h * (F1 + p.F3)
        Q100 = UA1 * (T100 - T2)
        F100 = Q100 / p.lam_s
        Q200 = p.UA2 * (T3 - T200) / (1.0 + p.UA2 / (2.0 * p.Cp * F200))
        F5 = Q200 / p.lam
        F4 = (Q100 - F1 * p.Cp * (T2 - T1)) / p.lam
        F2 = F1 - F4
        del X1
        return AlgebraicStates(T2, T3, T100, UA1, Q100, F100, Q200, F5, F4, F2)

    def rhs(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> Array:
        """Continuous-time right-hand side ``(dX2/dt, dP2/dt)``, shape ``(..., 2)``."""
        return self._rhs_jac(x, u, d, jac=False)[0]

    def rhs_jacobian(
        self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None
    ) -> tuple[Array, Array, Array]:
        """Return ``(ẋ, ∂ẋ/∂x, ∂ẋ/∂u)`` (analytic).

        Shapes ``(..., 2)``, ``(..., 2, 2)`` and ``(..., 2, 2)``.
        """
        return self._rhs_jac(x, u, d, jac=True)

    def _rhs_jac(self, x, u, d, jac):
        p = self.params
        x, u, d = _batch(x, 2, "x"), _batch(u, 2, "u"), self._d(d)
        X2, P2 = x[..., 0], x[..., 1]
        P100, F200 = u[..., 0], u[..., 1]
        X1, F1, T1, T200 = d[..., 0], d[..., 1], d[..., 2], d[..., 3]
        T2 = p.a * P2 + p.b * X2 + p.c
        T3 = p.d * P2 + p.e
        T100 = p.f * P100 + p.g
        UA1 = p.h * (F1 + p.F3)
        Q100 = UA1 * (T100 - T2)
        kappa = p.UA2 / (2.0 * p.Cp)
        r = F200 / (F200 + kappa)  # = 1 / (1 + UA2 / (2 Cp F200))
        Q200 = p.UA2 * (T3 - T200) * r
        F4 = (Q100 - F1 * p.Cp * (T2 - T1)) / p.lam
        F5 = Q200 / p.lam
        F2 = F1 - F4
        xdot = np.stack([(F1 * X1 - F2 * X2) / p.M, (F4 - F5) / p.C], axis=-1)
        if not jac:
            return xdot, None, None
        # analytic derivatives w.r.t. (X2, P2, P100, F200):
        # dF4 = (−(UA1 + F1 Cp) b, −(UA1 + F1 Cp) a, UA1 f, 0)/λ,
        # dF5 = (0, UA2 d r, 0, UA2 (T3 − T200) r')/λ with r' = κ/(F200 + κ)²
        J = np.zeros((*xdot.shape[:-1], 2, 4), dtype=xdot.dtype)
        cT2 = -(UA1 + F1 * p.Cp) / p.lam
        dF4 = (cT2 * p.b, cT2 * p.a, UA1 * p.f / p.lam)
        dF5_P2 = p.UA2 * p.d * r / p.lam
        dF5_F200 = p.UA2 * (T3 - T200) * kappa / (F200 + kappa) ** 2 / p.lam
        xm = X2 / p.M
        J[..., 0, 0] = dF4[0] * xm - F2 / p.M
        J[..., 0, 1] = dF4[1] * xm
        J[..., 0, 2] = dF4[2] * xm
        J[..., 1, 0] = dF4[0] / p.C
        J[..., 1, 1] = (dF4[1] - dF5_P2) / p.C
        J[..., 1, 2] = dF4[2] / p.C
        J[..., 1, 3] = -dF5_F200 / p.C
        return xdot, J[..., :2], J[..., 2:]

    # ------------------------------------------------------------------ discrete model
    def step(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> Array:
        """Return the RK4 map ``x⁺ = F(x, u, d)`` over one sampling time."""
        x = _batch(x, 2, "x")
        u = _batch(u, 2, "u")
        dd = self._d(d)
        flat = self._flat(x, u, dd)
        if flat is not None:
            shape, xf, uf, df = flat
            return _step_nb(self._pvec, self.sample_time / self.substeps, self.substeps,
                            xf, uf, df).reshape(*shape, 2)
        return self._step_numpy(x, u, dd)

    def _step_numpy(self, x: Array, u: Array, dd: Array) -> Array:
        """Evaluate the RK4 map with numpy (twin of the kernel; the complex-step path)."""
        h = self.sample_time / self.substeps
        for _ in range(self.substeps):
            k1 = self.rhs(x, u, dd)
            k2 = self.rhs(x + 0.5 * h * k1, u, dd)
            k3 = self.rhs(x + 0.5 * h * k2, u, dd)
            k4 = self.rhs(x + h * k3, u, dd)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def linearize(
        self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None
    ) -> tuple[Array, Array, Array]:
        """Return ``(F(x, u), ∂F/∂x, ∂F/∂u)`` of the RK4 map, exact to rounding.

        The forward sensitivities ``S = ∂x_i/∂(x, u)`` are propagated through every RK4
        stage with the analytic ODE Jacobian (internal numerical differentiation of the
        integrator), so the result is the derivative of :meth:`step` itself.
        """
        x = _batch(x, 2, "x")
        u = _batch(u, 2, "u")
        dd = self._d(d)
        flat = self._flat(x, u, dd)
        if flat is not None:
            shape, xf, uf, df = flat
            F, A, B = _linearize_nb(self._pvec, self.sample_time / self.substeps,
                                    self.substeps, xf, uf, df)
            return F.reshape(*shape, 2), A.reshape(*shape, 2, 2), B.reshape(*shape, 2, 2)
        return self._linearize_numpy(x, u, dd)

    def _linearize_numpy(self, x: Array, u: Array, dd: Array) -> tuple[Array, Array, Array]:
        """Linearise with numpy (twin of the kernel; the complex-step path)."""
        shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], dd.shape[:-1])
        dtype = np.result_type(x, u, dd, float)
        x = np.broadcast_to(x, (*shape, 2)).astype(dtype)
        u = np.broadcast_to(u, (*shape, 2)).astype(dtype)
        S = np.zeros((*shape, 2, 4), dtype=dtype)
        S[..., :, :2] = np.eye(2)
        h = self.sample_time / self.substeps

        def stage(xs, Ss):
            f, Jx, Ju = self.rhs_jacobian(xs, u, dd)
            dk = Jx @ Ss
            dk[..., 2:] += Ju
            return f, dk

        for _ in range(self.substeps):
            k1, dk1 = stage(x, S)
            k2, dk2 = stage(x + 0.5 * h * k1, S + 0.5 * h * dk1)
            k3, dk3 = stage(x + 0.5 * h * k2, S + 0.5 * h * dk2)
            k4, dk4 = stage(x + h * k3, S + h * dk3)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            S = S + (h / 6.0) * (dk1 + 2.0 * dk2 + 2.0 * dk3 + dk4)
        return x, S[..., :2], S[..., 2:]

    def hessian_vector(
        self, x: ArrayLike, u: ArrayLike, lam: ArrayLike, d: ArrayLike | None = None
    ) -> Array:
        """Second derivative ``∇²_{(x,u)} (λᵀ F(x, u))``, shape ``(..., 4, 4)``.

        Complex-step derivative of the exact Jacobian (:meth:`linearize`): with
        ``w = (x, u)``, column ``j`` is ``Im(λᵀ ∂F/∂w (w + i ε e_j)) / ε`` for ``ε = 1e-30``,
        exact to rounding. The result is symmetrised.
        """
        return self.linearize_hessian(x, u, lam, d)[3]

    def linearize_hessian(
        self, x: ArrayLike, u: ArrayLike, lam: ArrayLike, d: ArrayLike | None = None
    ) -> tuple[Array, Array, Array, Array]:
        """Return ``(F, ∂F/∂x, ∂F/∂u, ∇²(λᵀF))`` from one complex-step evaluation.

        The real parts of the complex-step evaluation are the exact real values (the
        perturbation ``1e-30`` vanishes in rounding), so this costs one call instead of
        :meth:`linearize` plus :meth:`hessian_vector`.
        """
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        lam = np.asarray(lam, dtype=float)
        if HAVE_NUMBA and lam.shape[-1:] == (2,):
            dd = self._d(d)
            flat = self._flat(_batch(x, 2, "x"), _batch(u, 2, "u"), dd, lam)
            if flat is not None:
                shape, xf, uf, df, lf = flat
                F, A, B, H = _linearize_hessian_nb(
                    self._pvec, self.sample_time / self.substeps, self.substeps, xf, uf, df, lf)
                return (F.reshape(*shape, 2), A.reshape(*shape, 2, 2),
                        B.reshape(*shape, 2, 2), H.reshape(*shape, 4, 4))
        return self._linearize_hessian_numpy(x, u, lam, d)

    def _linearize_hessian_numpy(
        self, x: Array, u: Array, lam: Array, d: ArrayLike | None
    ) -> tuple[Array, Array, Array, Array]:
        """Evaluate :meth:`linearize_hessian` with numpy (twin of the kernel)."""
        shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], lam.shape[:-1])
        w = np.concatenate(
            [np.broadcast_to(x, (*shape, 2)), np.broadcast_to(u, (*shape, 2))], axis=-1
        )
        eps = 1e-30
        wc = np.broadcast_to(w[..., None, :], (*shape, 4, 4)).astype(complex)
        wc = wc + 1j * eps * np.eye(4)
        dd = None if d is None else np.asarray(d, dtype=float)[..., None, :]
        Fc, A, B = self._linearize_numpy(_batch(wc[..., :2], 2, "x"), _batch(wc[..., 2:], 2, "u"),
                                         self._d(dd))
        J = np.concatenate([A, B], axis=-1)  # (..., 4 (direction j), 2, 4)
        Hc = np.einsum("...i,...jik->...kj", lam, J.imag) / eps
        H = 0.5 * (Hc + np.swapaxes(Hc, -1, -2))
        return Fc[..., 0, :].real, A[..., 0, :, :].real, B[..., 0, :, :].real, H

    # ------------------------------------------------------------------ economic cost
    def economic_cost(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> Array:
        """``L = 10.09 (F2 + F3) + 600 F100 + 0.6 F200`` (no constraint penalty)."""
        alg = self.algebraic(x, u, d)
        u = _batch(u, 2, "u")
        return 10.09 * (alg.F2 + self.params.F3) + 600.0 * alg.F100 + 0.6 * u[..., 1]

    def economic_gradient(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> Array:
        """``∇_{(x,u)} L`` by complex step (exact to rounding), shape ``(..., 4)``."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        w = np.concatenate(
            [np.broadcast_to(x, (*shape, 2)), np.broadcast_to(u, (*shape, 2))], axis=-1
        )
        eps = 1e-30
        wc = w[..., None, :].astype(complex) + 1j * eps * np.eye(4)
        dd = None if d is None else np.asarray(d, dtype=float)[..., None, :]
        return self.economic_cost(wc[..., :2], wc[..., 2:], dd).imag / eps

    def economic_hessian(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> Array:
        """``∇²L``, shape ``(..., 4, 4)``: zero, since ``L`` is affine in ``(x, u)``.

        ``F2``, ``F100`` and ``F200`` are affine in ``(X2, P2, P100, F200)`` for fixed ``d``.
        """
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        return np.zeros((*shape, 4, 4))


# ---------------------------------------------------------------------- compiled kernels
#
# The per-stage RK4 with forward sensitivities, compiled (numba). On the paper's horizon
# (N = 20) one numpy evaluation costs ~100 small array operations (~1 ms with the complex
# step of the Hessian); the same loop compiled costs ~20 µs. The numpy methods
# ``Evaporator._step_numpy``, ``_linearize_numpy`` and ``_linearize_hessian_numpy`` are the
# reference twins (``tests/test_evaporator.py`` checks that they agree to rounding); they
# are used for complex inputs and when numba is missing.

try:  # pragma: no cover - exercised when numba is installed (a runtime dependency)
    import numba

    @numba.njit(cache=True, nogil=True)
    def _rhs_point(p, X2, P2, P100, F200, X1, F1, T1, T200):  # noqa: D103
        a, b, c, dd, e, f, g, hh, M, C, UA2, Cp, lam, _lam_s, F3 = (
            p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11],
            p[12], p[13], p[14])
        T2 = a * P2 + b * X2 + c
        T3 = dd * P2 + e
        T100 = f * P100 + g
        UA1 = hh * (F1 + F3)
        Q100 = UA1 * (T100 - T2)
        kappa = UA2 / (2.0 * Cp)
        r = F200 / (F200 + kappa)
        Q200 = UA2 * (T3 - T200) * r
        F4 = (Q100 - F1 * Cp * (T2 - T1)) / lam
        F5 = Q200 / lam
        F2 = F1 - F4
        f0 = (F1 * X1 - F2 * X2) / M
        f1 = (F4 - F5) / C
        cT2 = -(UA1 + F1 * Cp) / lam
        dF4_0 = cT2 * b
        dF4_1 = cT2 * a
        dF4_2 = UA1 * f / lam
        dF5_P2 = UA2 * dd * r / lam
        dF5_F200 = UA2 * (T3 - T200) * kappa / (F200 + kappa) ** 2 / lam
        xm = X2 / M
        j00 = dF4_0 * xm - F2 / M
        j01 = dF4_1 * xm
        j02 = dF4_2 * xm
        j10 = dF4_0 / C
        j11 = (dF4_1 - dF5_P2) / C
        j12 = dF4_2 / C
        j13 = -dF5_F200 / C
        return f0, f1, j00, j01, j02, j10, j11, j12, j13

    @numba.njit(cache=True, nogil=True)
    def _rk4_point(p, h, ns, x0, x1, u0, u1, d, S, dk, kk, St, jac):  # noqa: D103
        """RK4 over ``ns`` substeps from (x0, x1); S (2, 4) receives the sensitivities.

        ``dk (4, 2, 4)``, ``kk (4, 2)`` and ``St (2, 4)`` are scratch arrays of S's dtype.
        """
        X1, F1, T1, T200 = d[0], d[1], d[2], d[3]
        for i in range(2):
            for j in range(4):
                S[i, j] = 1.0 if i == j else 0.0
        for _ in range(ns):
            xs0, xs1 = x0, x1
            for i in range(2):
                for j in range(4):
                    St[i, j] = S[i, j]
            for st in range(4):
                f0, f1, j00, j01, j02, j10, j11, j12, j13 = _rhs_point(
                    p, xs0, xs1, u0, u1, X1, F1, T1, T200)
                kk[st, 0] = f0
                kk[st, 1] = f1
                if jac:
                    for j in range(4):
                        dk[st, 0, j] = j00 * St[0, j] + j01 * St[1, j]
                        dk[st, 1, j] = j10 * St[0, j] + j11 * St[1, j]
                    dk[st, 0, 2] += j02
                    dk[st, 1, 2] += j12
                    dk[st, 1, 3] += j13
                if st < 3:
                    cst = 0.5 * h if st < 2 else h
                    xs0 = x0 + cst * f0
                    xs1 = x1 + cst * f1
                    if jac:
                        for i in range(2):
                            for j in range(4):
                                St[i, j] = S[i, j] + cst * dk[st, i, j]
            x0 = x0 + (h / 6.0) * (kk[0, 0] + 2.0 * kk[1, 0] + 2.0 * kk[2, 0] + kk[3, 0])
            x1 = x1 + (h / 6.0) * (kk[0, 1] + 2.0 * kk[1, 1] + 2.0 * kk[2, 1] + kk[3, 1])
            if jac:
                for i in range(2):
                    for j in range(4):
                        S[i, j] = S[i, j] + (h / 6.0) * (
                            dk[0, i, j] + 2.0 * dk[1, i, j] + 2.0 * dk[2, i, j] + dk[3, i, j])
        return x0, x1

    @numba.njit(cache=True, nogil=True)
    def _step_nb(p, h, ns, x, u, d):  # noqa: D103
        n = x.shape[0]
        out = np.empty((n, 2))
        S, St, kk, dk = np.empty((2, 4)), np.empty((2, 4)), np.empty((4, 2)), np.empty((4, 2, 4))
        for k in range(n):
            out[k, 0], out[k, 1] = _rk4_point(p, h, ns, x[k, 0], x[k, 1], u[k, 0], u[k, 1],
                                              d[k % d.shape[0]], S, dk, kk, St, False)
        return out

    @numba.njit(cache=True, nogil=True)
    def _linearize_nb(p, h, ns, x, u, d):  # noqa: D103
        n = x.shape[0]
        F = np.empty((n, 2))
        A = np.empty((n, 2, 2))
        B = np.empty((n, 2, 2))
        S, St, kk, dk = np.empty((2, 4)), np.empty((2, 4)), np.empty((4, 2)), np.empty((4, 2, 4))
        for k in range(n):
            F[k, 0], F[k, 1] = _rk4_point(p, h, ns, x[k, 0], x[k, 1], u[k, 0], u[k, 1],
                                          d[k % d.shape[0]], S, dk, kk, St, True)
            for i in range(2):
                for j in range(2):
                    A[k, i, j] = S[i, j]
                    B[k, i, j] = S[i, 2 + j]
        return F, A, B

    @numba.njit(cache=True, nogil=True)
    def _linearize_hessian_nb(p, h, ns, x, u, d, lam):  # noqa: D103
        """Complex step of the exact Jacobian along each of the 4 directions (ε = 1e-30)."""
        n = x.shape[0]
        eps = 1e-30
        F = np.empty((n, 2))
        A = np.empty((n, 2, 2))
        B = np.empty((n, 2, 2))
        H = np.empty((n, 4, 4))
        Hc = np.empty((4, 4))
        S = np.empty((2, 4), dtype=np.complex128)
        St = np.empty((2, 4), dtype=np.complex128)
        kk = np.empty((4, 2), dtype=np.complex128)
        dk = np.empty((4, 2, 4), dtype=np.complex128)
        dc = np.empty(4, dtype=np.complex128)
        w = np.empty(4, dtype=np.complex128)
        for k in range(n):
            for i in range(4):
                dc[i] = d[k % d.shape[0], i]
            for jd in range(4):
                w[0], w[1], w[2], w[3] = x[k, 0], x[k, 1], u[k, 0], u[k, 1]
                w[jd] += 1j * eps
                f0, f1 = _rk4_point(p, h, ns, w[0], w[1], w[2], w[3], dc, S, dk, kk, St, True)
                if jd == 0:
                    F[k, 0], F[k, 1] = f0.real, f1.real
                    for i in range(2):
                        for j in range(2):
                            A[k, i, j] = S[i, j].real
                            B[k, i, j] = S[i, 2 + j].real
                for r in range(4):
                    Hc[r, jd] = (lam[k, 0] * S[0, r].imag + lam[k, 1] * S[1, r].imag) / eps
            for i in range(4):
                for j in range(4):
                    H[k, i, j] = 0.5 * (Hc[i, j] + Hc[j, i])
        return F, A, B, H

    HAVE_NUMBA = True
except Exception:  # pragma: no cover - numba missing or broken: the numpy twins are used
    HAVE_NUMBA = False


# ---------------------------------------------------------------------- steady state


def optimal_steady_state(
    model: Evaporator | None = None,
    *,
    gamma: float = 1.0,
    x_lb: ArrayLike = X_LB,
    x_ub: ArrayLike = X_UB,
    u_lb: ArrayLike = U_LB,
    u_ub: ArrayLike = U_UB,
    d: ArrayLike | None = None,
    guess: ArrayLike | None = None,
    active_tol: float = 1e-6,
) -> SteadyState:
    r"""Economic optimal steady state ``min L(x, u) s.t. F(x, u) = x``, hard bounds.

    Solved in two stages: SLSQP (scipy) with exact gradients identifies the point and the
    active bounds; Newton's method (``scipy.optimize.root``) on the KKT equations restricted
    to that active set then yields the point and the multipliers to rounding accuracy.

    For ``gamma < 1`` the stationarity condition is the one of a stationary trajectory of
    the discounted infinite-horizon problem ``min Σ γᵏ L(x_k, u_k)``,
    ``∇L + [F_xᵀ − I/γ; F_uᵀ] ν + ∇hᵀμ = 0`` (λ_{k+1} = γᵏ ν), which is the KKT condition of
    the steady-state problem for ``gamma = 1``; the active set of the ``gamma = 1`` problem
    is kept. This is the point around which the discounted economic MPC is locally
    equivalent to a tracking MPC (:func:`lqmpc.nmpc.economic_tuning`).

    Parameters
    ----------
    model : Evaporator, optional
        The control model (default: nominal).
    gamma : float
        Discount in ``(0, 1]``.
    x_lb, x_ub, u_lb, u_ub : array_like
        Hard bounds (default: the paper's).
    d : array_like, optional
        Disturbance (default: the model's nominal one).
    guess : array_like, shape (4,), optional
        Initial ``(X2, P2, P100, F200)`` for SLSQP.
    active_tol : float
        A bound is active when SLSQP's solution is within this (relative) distance of it.

    Returns
    -------
    SteadyState

    Raises
    ------
    SolverError
        SLSQP or the Newton refinement fails, or a multiplier has the wrong sign.

    Examples
    --------
    >>> ss = optimal_steady_state()
    >>> [round(float(v), 3) for v in (*ss.x, *ss.u)]
    [25.0, 49.743, 191.713, 215.888]
    """
    from scipy.optimize import minimize, root

    from .core.validation import check_gamma

    m = Evaporator() if model is None else model
    g = check_gamma(gamma)
    lo = np.concatenate([as_vector(x_lb, "x_lb", 2), as_vector(u_lb, "u_lb", 2)])
    hi = np.concatenate([as_vector(x_ub, "x_ub", 2), as_vector(u_ub, "u_ub", 2)])
    dd = None if d is None else as_vector(d, "d", 4)
    w0 = np.array([30.0, 50.0, 200.0, 200.0]) if guess is None else as_vector(guess, "guess", 4)

    def grad(w):
        return m.economic_gradient(w[:2], w[2:], dd)

    c_scale = 1.0 / max(1.0, abs(float(m.economic_cost(w0[:2], w0[2:], dd))))

    def cost_scaled(w):
        return c_scale * float(m.economic_cost(w[:2], w[2:], dd))

    def grad_scaled(w):
        return c_scale * grad(w)

    def cons(w):
        return m.step(w[:2], w[2:], dd) - w[:2]

    def cons_jac(w):
        _, A, B = m.linearize(w[:2], w[2:], dd)
        return np.hstack([A - np.eye(2), B])

    res = minimize(
        cost_scaled, w0, jac=grad_scaled, method="SLSQP", bounds=list(zip(lo, hi, strict=True)),
        constraints=[{"type": "eq", "fun": cons, "jac": cons_jac}],
        options={"ftol": 1e-12, "maxiter": 500},
    )
    if not res.success:
        raise SolverError(f"SLSQP failed on the steady-state problem: {res.message}")
    w = np.clip(res.x, lo, hi)
    scale = 1.0 + np.abs(w)
    act_lo = np.abs(w - lo) <= active_tol * scale
    act_hi = np.abs(w - hi) <= active_tol * scale
    ia = np.flatnonzero(act_lo | act_hi)
    bound_val = np.where(act_lo, lo, hi)[ia]
    sign = np.where(act_lo, -1.0, 1.0)[ia]  # ∇h of w_i ≥ lo is −e_i, of w_i ≤ hi is +e_i
    na = ia.size

    def kkt(v):
        ww, nu, mu = v[:4], v[4:6], v[6:]
        _, A, B = m.linearize(ww[:2], ww[2:], dd)
        G = np.hstack([A - np.eye(2) / g, B])
        stat = grad(ww) + G.T @ nu
        stat[ia] += sign * mu
        feas = m.step(ww[:2], ww[2:], dd) - ww[:2]
        return np.concatenate([stat, feas, ww[ia] - bound_val])

    # initial multipliers: least squares on the stationarity condition at SLSQP's point
    _, A, B = m.linearize(w[:2], w[2:], dd)
    G = np.hstack([A - np.eye(2) / g, B])
    Mx = np.hstack([G.T, np.zeros((4, na))])
    for c, i in enumerate(ia):
        Mx[i, 2 + c] = sign[c]
    mult0 = np.linalg.lstsq(Mx, -grad(w), rcond=None)[0]
    sol = root(kkt, np.concatenate([w, mult0]), method="hybr", options={"xtol": 1e-14})
    v = sol.x
    resid = float(np.max(np.abs(kkt(v))))
    if not np.isfinite(resid) or resid > 1e-7 * (1.0 + np.max(np.abs(grad(v[:4])))):
        raise SolverError(f"Newton refinement of the steady state failed: residual {resid:.3g}")
    ww, nu, mu = v[:4], v[4:6], v[6:]
    if np.any(mu < -1e-9 * (1.0 + np.abs(mu).max(initial=0.0))):
        raise SolverError(
            "a bound multiplier of the steady state is negative "
            f"({mu}); the active set of the gamma = 1 problem does not carry over"
        )
    mu_lb = np.zeros(4)
    mu_ub = np.zeros(4)
    mu_lb[ia[sign < 0]] = mu[sign < 0]
    mu_ub[ia[sign > 0]] = mu[sign > 0]
    x, u = ww[:2].copy(), ww[2:].copy()
    return SteadyState(
        x=x, u=u, cost=float(m.economic_cost(x, u, dd)), nu=nu.copy(), mu_lb=mu_lb,
        mu_ub=mu_ub, active_lb=act_lo, active_ub=act_hi, gamma=g, kkt_residual=resid,
    )


def initial_theta(
    model: Evaporator | None = None,
    *,
    gamma: float = 1.0,
    x_l: ArrayLike = X_LB,
    x_u: ArrayLike = X_UB,
    **options: Any,
) -> Any:
    """Economic-based initial tuning of the evaporator's ENMPC (paper, after Zanon et al. 2016).

    Computes the (discounted) economic optimal steady state (:func:`optimal_steady_state`,
    same ``gamma``) and calls :func:`lqmpc.nmpc.economic_tuning` with the exact gradient
    and Hessian of the economic cost there; ``c_f = 0`` and the nominal bounds.

    Parameters
    ----------
    model : Evaporator, optional
        Control model (default nominal).
    gamma : float
        Discount of the ENMPC.
    x_l, x_u : array_like
        Initial state bounds (default the paper's).
    **options
        Passed to :func:`lqmpc.nmpc.economic_tuning` (``margin``, ``bound``, ``solver``).

    Returns
    -------
    lqmpc.nmpc.TuningResult
        ``.theta`` is the initial θ.
    """
    from .nmpc import economic_tuning

    m = Evaporator() if model is None else model
    ss = optimal_steady_state(m, gamma=gamma)
    return economic_tuning(
        m, ss, cost_gradient=m.economic_gradient(ss.x, ss.u),
        cost_hessian=m.economic_hessian(ss.x, ss.u), gamma=gamma, x_l=x_l, x_u=x_u, **options,
    )


# ---------------------------------------------------------------------- plant


class EvaporatorEnv(gym.Env[Array, Array]):
    r"""The "real" evaporation process as a Gymnasium environment.

    At every step the disturbance ``d = (X1, F1, T1, T200)`` is drawn from
    ``N(NOMINAL_DISTURBANCE, diag(noise_scale · DISTURBANCE_STD)²)`` (i.i.d. per step, held
    over the sampling interval; ``X1, F1`` clipped at 0), and the state moves by the RK4 map
    of the model with that ``d``. The stage cost is

    .. math:: L(s, a, d) = 10.09 (F_2 + F_3) + 600 F_{100} + 0.6 F_{200}
              + w^\top \max(0, x_l - s) + w^\top \max(0, s - x_u),

    evaluated at the state before the step, the applied (clipped) action and the step's
    disturbance, with ``(x_l, x_u) = ((25, 40), (100, 80))`` and ``w = 1``.

    Conventions follow :mod:`lqmpc.envs`: ``reward = -cost``; actions outside
    ``[100, 400]²`` are clipped (``info["action"]`` is the applied one); randomness only
    from ``self.np_random``, seeded by ``reset(seed=...)``.

    Parameters
    ----------
    model : Evaporator, optional
        Plant model (its ``disturbance`` is the nominal mean); default nominal.
    noise_scale : float
        Multiplies the standard deviations; ``0`` gives the deterministic plant that
        coincides with the control model (the paper's side experiment).
    disturbance_std : array_like, shape (4,), optional
        Standard deviations (default :data:`DISTURBANCE_STD`).
    constraint_weight : float or array_like
        ``w`` of the ℓ1 penalty, scalar or per state (default 1).
    x0 : array_like or callable, optional
        Initial state, or ``x0(rng)``. Default: the economic optimal steady state.
    max_episode_steps : int, optional
        Truncation horizon.

    Notes
    -----
    ``info`` holds ``"cost"`` (``L``), ``"economic_cost"`` (without penalty),
    ``"penalty"``, ``"violation"`` (``max(0, h(s))`` with lower-bound rows first, shape
    ``(4,)``), ``"disturbance"`` (the draw used), ``"action"`` and ``"clipped"``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        *,
        model: Evaporator | None = None,
        noise_scale: float = 1.0,
        disturbance_std: ArrayLike | None = None,
        constraint_weight: ArrayLike = 1.0,
        x0: ArrayLike | Any = None,
        max_episode_steps: int | None = None,
    ) -> None:
        super().__init__()
        self.model = Evaporator() if model is None else model
        self.noise_scale = as_scalar(noise_scale, "noise_scale")
        if self.noise_scale < 0:
            raise ParameterError(f"noise_scale must be ≥ 0; got {self.noise_scale}")
        std = DISTURBANCE_STD if disturbance_std is None else disturbance_std
        self.disturbance_std = as_vector(std, "disturbance_std", 4).copy()
        if np.any(self.disturbance_std < 0):
            raise ParameterError("disturbance_std must be non-negative")
        w = as_vector(constraint_weight, "constraint_weight")
        if w.size == 1:
            w = np.full(2, w[0])
        self.constraint_weight = as_vector(w, "constraint_weight", 2).copy()
        if np.any(self.constraint_weight < 0):
            raise ParameterError("constraint_weight must be non-negative")
        self.x_lb, self.x_ub = X_LB.copy(), X_UB.copy()
        self.action_space = spaces.Box(U_LB.copy(), U_UB.copy(), (2,), np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self._x0 = x0
        self._x0_default: Array | None = None
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool) or int(max_episode_steps) != max_episode_steps
            or max_episode_steps < 1
        ):
            raise ParameterError(
                f"max_episode_steps must be a positive integer or None; got {max_episode_steps!r}"
            )
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self._x: Array | None = None
        self._steps = 0

    @property
    def state(self) -> Array:
        """Current state (copy)."""
        if self._x is None:
            raise ResetNeeded("call reset() before reading the state")
        return self._x.copy()

    def sample_disturbance(self) -> Array:
        """Draw one disturbance vector from ``self.np_random`` (always 4 normal draws)."""
        e = self.np_random.standard_normal(4)
        d = np.asarray(self.model.disturbance) + self.noise_scale * self.disturbance_std * e
        d[:2] = np.maximum(d[:2], 0.0)
        return d

    def constraint_violation(self, x: ArrayLike) -> Array:
        """``max(0, h(x))`` with ``h = (x_l − x, x − x_u)``, shape ``(4,)``."""
        x_ = as_vector(x, "x", 2)
        return np.maximum(0.0, np.concatenate([self.x_lb - x_, x_ - self.x_ub]))

    def stage_cost(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> float:
        """``L(x, u, d)`` (economic cost plus penalty); ``d`` defaults to nominal."""
        x_ = as_vector(x, "x", 2)
        u_ = as_vector(u, "u", 2)
        eco = float(self.model.economic_cost(x_, u_, d))
        w2 = np.concatenate([self.constraint_weight, self.constraint_weight])
        return eco + float(w2 @ self.constraint_violation(x_))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        """Reset; ``options={"x0": array}`` sets the initial state of this episode."""
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"x0"}
        if unknown:
            raise OptionError(f"unknown reset option(s) {sorted(unknown)}; only 'x0' is accepted")
        if "x0" in options:
            x0 = as_vector(options["x0"], 'options["x0"]', 2)
        elif callable(self._x0):
            x0 = as_vector(self._x0(self.np_random), "x0(rng)", 2)
        elif self._x0 is not None:
            x0 = as_vector(self._x0, "x0", 2)
        else:
            if self._x0_default is None:
                self._x0_default = optimal_steady_state(self.model).x
            x0 = self._x0_default
        self._x = np.array(x0, dtype=np.float64)
        self._steps = 0
        return self._x.copy(), {}

    def step(self, action: ArrayLike) -> tuple[Array, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` (clipped to ``[100, 400]²``) for one sampling time."""
        if self._x is None:
            raise ResetNeeded("call reset() before step()")
        a = as_vector(action, "action", 2)
        a_app = np.clip(a, U_LB, U_UB)
        x = self._x
        d = self.sample_disturbance()
        eco = float(self.model.economic_cost(x, a_app, d))
        viol = self.constraint_violation(x)
        w2 = np.concatenate([self.constraint_weight, self.constraint_weight])
        pen = float(w2 @ viol)
        x_next = np.asarray(self.model.step(x, a_app, d), dtype=np.float64)
        self._x = x_next
        self._steps += 1
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        cost = eco + pen
        info = {
            "cost": cost,
            "economic_cost": eco,
            "penalty": pen,
            "violation": viol,
            "disturbance": d,
            "action": a_app,
            "clipped": bool(np.any(a_app != a)),
        }
        return x_next.copy(), -cost, False, bool(truncated), info
