r"""Compiled kernels of the evaporator model (:mod:`lqmpc.evaporator`), with their numpy twins.

The per-stage RK4 map of the evaporator ODE with forward sensitivities (section
"Evaporation Process"; the model is documented in :mod:`lqmpc.evaporator.model`). On the
paper's horizon (``N = 20``) one numpy evaluation costs ~100 small array operations (~1 ms
with the complex step of the Hessian); the same loop compiled costs ~20 µs.

Every function takes the parameter vector ``p`` of :attr:`lqmpc.evaporator.Evaporator.pvec`
(``a, b, c, d, e, f, g, h, M, C, UA2, Cp, λ, λ_s, F3`` in that order), the RK4 sub-step
``h = Ts / ns`` and the number of sub-steps ``ns``:

* :func:`rhs_jacobian_numpy` — ``(ẋ, ∂ẋ/∂x, ∂ẋ/∂u)`` of the ODE (vectorised numpy; twin of
  the scalar kernel ``rhs_point_nb``);
* :func:`step` — the RK4 map ``x⁺ = F(x, u, d)``;
* :func:`linearize` — ``(F, ∂F/∂x, ∂F/∂u)``, the sensitivities propagated through every
  RK4 stage (exact to rounding);
* :func:`linearize_hessian` — ``(F, ∂F/∂x, ∂F/∂u, ∇²(λᵀF))``, the Hessian by a complex
  step (``ε = 1e-30``) of the exact Jacobian.

The compiled kernels (``*_nb``) take rows ``x, u (n, 2)``, ``d (1 or n, 4)`` and
``lam (n, 2)``; the numpy twins (``*_numpy``) take any broadcastable batch and complex
inputs (the complex-step callers use them). ``step``, ``linearize`` and
``linearize_hessian`` are the compiled kernels when numba imports, else the twins.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._numba import HAVE_NUMBA, njit

__all__ = [
    "HAVE_NUMBA",
    "rhs_jacobian_numpy",
    "step",
    "step_nb",
    "step_numpy",
    "linearize",
    "linearize_nb",
    "linearize_numpy",
    "linearize_hessian",
    "linearize_hessian_nb",
    "linearize_hessian_numpy",
]

Array = NDArray[Any]


# ---------------------------------------------------------------------------- ODE


@njit
def rhs_point_nb(p, X2, P2, P100, F200, X1, F1, T1, T200):  # noqa: D103 - twin: rhs_jacobian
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


def rhs_jacobian_numpy(p: Array, x: Array, u: Array, d: Array, jac: bool = True
                       ) -> tuple[Array, Array | None, Array | None]:
    """Return ``(ẋ, ∂ẋ/∂x, ∂ẋ/∂u)`` of the ODE (analytic; ``None, None`` unless ``jac``).

    ``x, u`` of shape ``(..., 2)`` and ``d`` of shape ``(..., 4)`` broadcast; complex inputs
    are accepted. Shapes ``(..., 2)``, ``(..., 2, 2)`` and ``(..., 2, 2)``.
    """
    a, b, c, dd_, e, f, g, hh, M, C, UA2, Cp, lam, _lam_s, F3 = p
    X2, P2 = x[..., 0], x[..., 1]
    P100, F200 = u[..., 0], u[..., 1]
    X1, F1, T1, T200 = d[..., 0], d[..., 1], d[..., 2], d[..., 3]
    T2 = a * P2 + b * X2 + c
    T3 = dd_ * P2 + e
    T100 = f * P100 + g
    UA1 = hh * (F1 + F3)
    Q100 = UA1 * (T100 - T2)
    kappa = UA2 / (2.0 * Cp)
    r = F200 / (F200 + kappa)  # = 1 / (1 + UA2 / (2 Cp F200))
    Q200 = UA2 * (T3 - T200) * r
    F4 = (Q100 - F1 * Cp * (T2 - T1)) / lam
    F5 = Q200 / lam
    F2 = F1 - F4
    xdot = np.stack([(F1 * X1 - F2 * X2) / M, (F4 - F5) / C], axis=-1)
    if not jac:
        return xdot, None, None
    # analytic derivatives w.r.t. (X2, P2, P100, F200):
    # dF4 = (−(UA1 + F1 Cp) b, −(UA1 + F1 Cp) a, UA1 f, 0)/λ,
    # dF5 = (0, UA2 d r, 0, UA2 (T3 − T200) r')/λ with r' = κ/(F200 + κ)²
    J = np.zeros((*xdot.shape[:-1], 2, 4), dtype=xdot.dtype)
    cT2 = -(UA1 + F1 * Cp) / lam
    dF4 = (cT2 * b, cT2 * a, UA1 * f / lam)
    dF5_P2 = UA2 * dd_ * r / lam
    dF5_F200 = UA2 * (T3 - T200) * kappa / (F200 + kappa) ** 2 / lam
    xm = X2 / M
    J[..., 0, 0] = dF4[0] * xm - F2 / M
    J[..., 0, 1] = dF4[1] * xm
    J[..., 0, 2] = dF4[2] * xm
    J[..., 1, 0] = dF4[0] / C
    J[..., 1, 1] = (dF4[1] - dF5_P2) / C
    J[..., 1, 2] = dF4[2] / C
    J[..., 1, 3] = -dF5_F200 / C
    return xdot, J[..., :2], J[..., 2:]


# ---------------------------------------------------------------------------- RK4


@njit
def rk4_point_nb(p, h, ns, x0, x1, u0, u1, d, S, dk, kk, St, jac):  # noqa: D103
    # RK4 over ``ns`` substeps from (x0, x1); S (2, 4) receives the sensitivities;
    # ``dk (4, 2, 4)``, ``kk (4, 2)`` and ``St (2, 4)`` are scratch arrays of S's dtype.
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
            f0, f1, j00, j01, j02, j10, j11, j12, j13 = rhs_point_nb(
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


@njit
def step_nb(p, h, ns, x, u, d):  # noqa: D103 - twin of step_numpy
    n = x.shape[0]
    out = np.empty((n, 2))
    S, St, kk, dk = np.empty((2, 4)), np.empty((2, 4)), np.empty((4, 2)), np.empty((4, 2, 4))
    for k in range(n):
        out[k, 0], out[k, 1] = rk4_point_nb(p, h, ns, x[k, 0], x[k, 1], u[k, 0], u[k, 1],
                                            d[k % d.shape[0]], S, dk, kk, St, False)
    return out


def step_numpy(p: Array, h: float, ns: int, x: Array, u: Array, d: Array) -> Array:
    """RK4 map over ``ns`` sub-steps of length ``h`` (input and ``d`` held constant)."""
    for _ in range(ns):
        k1 = rhs_jacobian_numpy(p, x, u, d, jac=False)[0]
        k2 = rhs_jacobian_numpy(p, x + 0.5 * h * k1, u, d, jac=False)[0]
        k3 = rhs_jacobian_numpy(p, x + 0.5 * h * k2, u, d, jac=False)[0]
        k4 = rhs_jacobian_numpy(p, x + h * k3, u, d, jac=False)[0]
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


@njit
def linearize_nb(p, h, ns, x, u, d):  # noqa: D103 - twin of linearize_numpy
    n = x.shape[0]
    F = np.empty((n, 2))
    A = np.empty((n, 2, 2))
    B = np.empty((n, 2, 2))
    S, St, kk, dk = np.empty((2, 4)), np.empty((2, 4)), np.empty((4, 2)), np.empty((4, 2, 4))
    for k in range(n):
        F[k, 0], F[k, 1] = rk4_point_nb(p, h, ns, x[k, 0], x[k, 1], u[k, 0], u[k, 1],
                                        d[k % d.shape[0]], S, dk, kk, St, True)
        for i in range(2):
            for j in range(2):
                A[k, i, j] = S[i, j]
                B[k, i, j] = S[i, 2 + j]
    return F, A, B


def linearize_numpy(p: Array, h: float, ns: int, x: Array, u: Array, d: Array
                    ) -> tuple[Array, Array, Array]:
    """``(F, ∂F/∂x, ∂F/∂u)`` of the RK4 map, exact to rounding.

    The sensitivities ``S = ∂x/∂(x₀, u)`` are propagated through every stage with the
    analytic ODE Jacobian (internal numerical differentiation of the integrator).
    """
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], d.shape[:-1])
    dtype = np.result_type(x, u, d, float)
    x = np.broadcast_to(x, (*shape, 2)).astype(dtype)
    u = np.broadcast_to(u, (*shape, 2)).astype(dtype)
    S = np.zeros((*shape, 2, 4), dtype=dtype)
    S[..., :, :2] = np.eye(2)

    def stage(xs, Ss):
        f, Jx, Ju = rhs_jacobian_numpy(p, xs, u, d)
        dk = Jx @ Ss
        dk[..., 2:] += Ju
        return f, dk

    for _ in range(ns):
        k1, dk1 = stage(x, S)
        k2, dk2 = stage(x + 0.5 * h * k1, S + 0.5 * h * dk1)
        k3, dk3 = stage(x + 0.5 * h * k2, S + 0.5 * h * dk2)
        k4, dk4 = stage(x + h * k3, S + h * dk3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        S = S + (h / 6.0) * (dk1 + 2.0 * dk2 + 2.0 * dk3 + dk4)
    return x, S[..., :2], S[..., 2:]


@njit
def linearize_hessian_nb(p, h, ns, x, u, d, lam):  # noqa: D103 - twin of the numpy one
    # complex step of the exact Jacobian along each of the 4 directions (ε = 1e-30)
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
            f0, f1 = rk4_point_nb(p, h, ns, w[0], w[1], w[2], w[3], dc, S, dk, kk, St, True)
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


def linearize_hessian_numpy(p: Array, h: float, ns: int, x: Array, u: Array, lam: Array,
                            d: Array) -> tuple[Array, Array, Array, Array]:
    """``(F, ∂F/∂x, ∂F/∂u, ∇²_{(x,u)}(λᵀF))`` from one complex-step evaluation.

    Column ``j`` of the Hessian is ``Im(λᵀ ∂F/∂w (w + i ε e_j)) / ε`` for ``w = (x, u)`` and
    ``ε = 1e-30`` (exact to rounding; symmetrised); the real parts are the exact values.
    ``d`` broadcasts against the batch of ``x, u, lam``.
    """
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], lam.shape[:-1])
    w = np.concatenate(
        [np.broadcast_to(x, (*shape, 2)), np.broadcast_to(u, (*shape, 2))], axis=-1
    )
    eps = 1e-30
    wc = np.broadcast_to(w[..., None, :], (*shape, 4, 4)).astype(complex)
    wc = wc + 1j * eps * np.eye(4)
    # d gets the axis of the 4 directions
    Fc, A, B = linearize_numpy(p, h, ns, wc[..., :2], wc[..., 2:], d[..., None, :])
    J = np.concatenate([A, B], axis=-1)  # (..., 4 (direction j), 2, 4)
    Hc = np.einsum("...i,...jik->...kj", lam, J.imag) / eps
    H = 0.5 * (Hc + np.swapaxes(Hc, -1, -2))
    return Fc[..., 0, :].real, A[..., 0, :, :].real, B[..., 0, :, :].real, H


if HAVE_NUMBA:  # pragma: no cover - the choice depends on the installation
    step, linearize, linearize_hessian = step_nb, linearize_nb, linearize_hessian_nb
else:  # pragma: no cover
    step, linearize, linearize_hessian = step_numpy, linearize_numpy, linearize_hessian_numpy
