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
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.validation import as_scalar, as_vector
from ..exceptions import ParameterError
from ..kernels import evaporator as kernels

__all__ = [
    "EvaporatorParameters",
    "Evaporator",
    "AlgebraicStates",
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

    @property
    def pvec(self) -> Array:
        """The constants as the parameter vector of :mod:`lqmpc.kernels.evaporator`."""
        return self._pvec

    @property
    def rk4_step(self) -> float:
        """The RK4 sub-step ``h = Ts / substeps`` in minutes."""
        return self.sample_time / self.substeps

    # ------------------------------------------------------------------ continuous model
    def _d(self, d: ArrayLike | None) -> Array:
        return self.disturbance if d is None else _batch(d, 4, "d")

    @staticmethod
    def _flat(x: Array, u: Array, d: Array, *more: Array) -> tuple | None:
        """Real inputs broadcast and flattened to ``(n, ·)`` for the compiled kernels.

        Returns ``(batch_shape, x, u, d, *more)`` or None when the compiled path does not
        apply (numba missing, or complex inputs: the complex-step callers use numpy).
        """
        if not kernels.HAVE_NUMBA:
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

    def _inputs(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None
                ) -> tuple[Array, Array, Array, tuple | None]:
        """Return validated ``x, u``, the disturbance and their :meth:`_flat` form (or None)."""
        x, u, dd = _batch(x, 2, "x"), _batch(u, 2, "u"), self._d(d)
        return x, u, dd, self._flat(x, u, dd)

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
        return kernels.rhs_jacobian_numpy(self._pvec, _batch(x, 2, "x"), _batch(u, 2, "u"),
                                          self._d(d), jac=False)[0]

    def rhs_jacobian(
        self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None
    ) -> tuple[Array, Array, Array]:
        """Return ``(ẋ, ∂ẋ/∂x, ∂ẋ/∂u)`` (analytic).

        Shapes ``(..., 2)``, ``(..., 2, 2)`` and ``(..., 2, 2)``.
        """
        return kernels.rhs_jacobian_numpy(self._pvec, _batch(x, 2, "x"), _batch(u, 2, "u"),
                                          self._d(d))

    # ------------------------------------------------------------------ discrete model
    def step(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> Array:
        """Return the RK4 map ``x⁺ = F(x, u, d)`` over one sampling time."""
        x, u, dd, flat = self._inputs(x, u, d)
        if flat is not None:
            shape, xf, uf, df = flat
            return kernels.step(self._pvec, self.rk4_step, self.substeps, xf, uf,
                                df).reshape(*shape, 2)
        return kernels.step_numpy(self._pvec, self.rk4_step, self.substeps, x, u, dd)

    def linearize(
        self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None
    ) -> tuple[Array, Array, Array]:
        """Return ``(F(x, u), ∂F/∂x, ∂F/∂u)`` of the RK4 map, exact to rounding.

        The forward sensitivities ``S = ∂x_i/∂(x, u)`` are propagated through every RK4
        stage with the analytic ODE Jacobian (internal numerical differentiation of the
        integrator), so the result is the derivative of :meth:`step` itself.
        """
        x, u, dd, flat = self._inputs(x, u, d)
        if flat is not None:
            shape, xf, uf, df = flat
            F, A, B = kernels.linearize(self._pvec, self.rk4_step, self.substeps, xf, uf, df)
            return F.reshape(*shape, 2), A.reshape(*shape, 2, 2), B.reshape(*shape, 2, 2)
        return kernels.linearize_numpy(self._pvec, self.rk4_step, self.substeps, x, u, dd)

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
        if kernels.HAVE_NUMBA and lam.shape[-1:] == (2,):
            dd = self._d(d)
            flat = self._flat(_batch(x, 2, "x"), _batch(u, 2, "u"), dd, lam)
            if flat is not None:
                shape, xf, uf, df, lf = flat
                F, A, B, H = kernels.linearize_hessian(
                    self._pvec, self.rk4_step, self.substeps, xf, uf, df, lf)
                return (F.reshape(*shape, 2), A.reshape(*shape, 2, 2),
                        B.reshape(*shape, 2, 2), H.reshape(*shape, 4, 4))
        dd = None if d is None else np.asarray(d, dtype=float)
        return kernels.linearize_hessian_numpy(self._pvec, self.rk4_step, self.substeps, x, u,
                                               lam, self._d(dd))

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
