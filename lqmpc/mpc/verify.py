r"""The acceptance test of a solve: what ``success=True`` promises.

A point the backend returns, verified by :func:`lqmpc.mpc.kkt.kkt_check` (the KKT residual of
the QP it solved), is accepted only if it also passes the tests here, each invariant to a
scaling of the states, the inputs or the cost:

* every number is finite (the value, the primal ``z`` and the duals ``y``);
* the stationarity of the QP holds *row by row*: ``|(Pz + q + [I 0]ᵀy_b + Cᵀy_g)_i|`` relative
  to the sum of the absolute values of the terms of row ``i`` (a scaled-down cost or a
  badly scaled variable cannot hide behind the largest entry of the QP), with the
  multipliers of infinite bounds dropped (dual feasibility);
* the duality gap ``Σ y⁺(hi − v) + y⁻(v − lo)`` — what a multiplier on a bound that is not
  active lets the value exceed the optimum — is below ``100·tol`` of the cost's scale;
* the returned trajectory satisfies the model: the dynamics of every step, relative to the
  magnitudes of their own terms, and the input bounds (``u_0 = a`` for Qθ);
* the reported value equals the cost of the returned trajectory, recomputed from θ and the
  scheme's definition (``eq:param_nmpc:valuefunction``; :mod:`lqmpc.kernels.verify`) rather
  than from the QP data, relative to the sum of the absolute values of the cost's terms.

Every test uses the threshold ``100·tol`` of the KKT verification (``tol`` of
:class:`lqmpc.LinearMPC`, default ``1e-8``): an exact point passes them all to rounding
(``1e-13`` or less on the paper's example), a 0.2 % error in the value or the inputs fails.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..kernels.kkt import kkt_relative, kkt_relative_numpy
from ..kernels.verify import check_point

__all__ = ["Verdict", "stage_data", "theta_data", "accept", "judge", "no_action",
           "ACCEPT_FACTOR", "SOFT_FACTOR"]

Array = NDArray[np.float64]

#: Every relative test passes below ``ACCEPT_FACTOR · tol`` (the KKT verification's bound).
ACCEPT_FACTOR = 100.0
#: The violations of the relaxed state bounds may be worth up to ``SOFT_FACTOR · tol`` of the
#: cost's scale: an active-set solver meets a constraint to its primal tolerance (DAQP:
#: ``1e-6`` in the units of the state), which on the paper's examples is worth up to ``1e-4``
#: of the value.
SOFT_FACTOR = 5e4


class Verdict(NamedTuple):
    """The outcome of :func:`accept`.

    Attributes
    ----------
    ok : bool
        Every test passed.
    value : float
        The cost of the returned trajectory recomputed from θ.
    scale : float
        Sum of the absolute values of that cost's terms.
    stationarity, dynamics, inputs : float
        Largest relative residuals (see the module docstring).
    gap : float
        The duality gap, in the units of the cost.
    bounds : float
        What the violations of the relaxed state bounds are worth in the cost.
    reason : str
        The first failed test, in words ("" when ``ok``).
    """

    ok: bool
    value: float
    scale: float
    stationarity: float
    gap: float
    dynamics: float
    inputs: float
    bounds: float
    reason: str


def stage_data(layout: Any) -> tuple[Array, ...]:
    """Return the per-scheme part of :func:`accept`'s data: ``(g, df, wl, wq, u_lb, u_ub)``.

    ``γ^k``, the weights of ``f``, the ℓ1 and quadratic slack weights per stage (shape
    ``(N+1, nx)``, discount included, zero rows for the stages without state bounds; stage 0
    carries ``w``/``w2`` when ``constrain_x0``) and the hard input bounds.
    """
    spec = layout.spec
    N, nx = layout.N, layout.nx
    wl = np.zeros((N + 1, nx))
    wq = np.zeros((N + 1, nx))
    if spec.constrain_x0:
        wl[0] = spec.w
        wq[0] = spec.w2
    bi = layout.bi
    for k in layout.cstages:
        d = layout.gpow[k] if spec.discount_slack else 1.0
        wl[k, bi] = d * (spec.w_f if k == N else spec.w)[bi]
        wq[k, bi] = d * (spec.w2_f if k == N else spec.w2)[bi]
    c = np.ascontiguousarray
    return (c(layout.gpow, dtype=float), c(layout.disc_f, dtype=float), wl, wq,
            c(spec.u_lb, dtype=float), c(spec.u_ub, dtype=float))


def theta_data(layout: Any, theta: Any, models: tuple[Array, Array, Array, Array]
               ) -> tuple[tuple[Array, ...], tuple[Array, ...]]:
    """Return the per-θ part of :func:`accept`'s data: ``(model, cost)`` (see the kernel).

    ``models``: ``(A, B, b, W)`` of the scenarios, stacked.
    """
    c = np.ascontiguousarray
    v = theta.values
    lo, hi = layout.bounds_offsets(theta)
    A, B, b, W = models
    model = (c(A, dtype=float), c(B, dtype=float), c(b, dtype=float), c(W, dtype=float),
             c(lo, dtype=float), c(hi, dtype=float))
    consts = np.array([float(v["c_l"]), float(v["c_Vf"]), float(v["V0"] + v["c_lam"]),
                       float(abs(v["V0"]) + abs(v["c_lam"]))])
    cost = tuple(c(v[k], dtype=float) for k in ("H_l", "h_l", "f", "H_Vf", "h_Vf", "H_lam",
                                                "h_lam")) + (consts,)
    return model, cost


def _relative_kkt(data: Any, vec: Any, z: Array, y: Array) -> tuple[float, float]:
    """:func:`lqmpc.kernels.kkt.kkt_relative` for dense or sparse (upper-triangle ``P``) data."""
    nb = vec.nb
    if not sp.issparse(data.P):
        return kkt_relative(np.asarray(data.P), np.asarray(data.C), vec.q, vec.lo_all,
                            vec.hi_all, z, y, nb)
    ex = data.extra
    if "P_csr" not in ex:
        ex["P_csr"] = sp.csr_matrix(data.P + sp.triu(data.P, 1).T)
        ex["C_csr"] = sp.csr_matrix(data.C)
        ex["CT_csr"] = sp.csr_matrix(data.C.T)
    if "absP_csr" not in ex:
        ex["absP_csr"] = abs(ex["P_csr"])
        ex["absCT_csr"] = abs(ex["CT_csr"])
    return kkt_relative_numpy(_Sparse(ex["P_csr"], ex["absP_csr"]),
                              _Sparse(ex["C_csr"], None, ex["CT_csr"], ex["absCT_csr"]),
                              vec.q, vec.lo_all, vec.hi_all, z, y, nb)


class _Sparse:
    """A CSR matrix with its absolute value and transpose, for :func:`kkt_relative_numpy`."""

    def __init__(self, M, absM=None, T=None, absT=None):
        self.M, self.absM, self._T, self.absT = M, absM, T, absT

    def __matmul__(self, x):
        return self.M @ x

    def __abs__(self):
        return _Sparse(self.absM, None, self.absT, None)

    @property
    def T(self):  # noqa: N802 - numpy's name
        return _Sparse(self._T, self.absT)


def accept(
    data: Any,
    vec: Any,
    z: Array,
    y: Array,
    value: float,
    layout: tuple,
    K: Array,
    sigma0: Array,
    per_theta: tuple[tuple[Array, ...], tuple[Array, ...]],
    stages: tuple[Array, ...],
    s: Array,
    a: Array | None,
    tol: float,
    shared: bool = False,
) -> Verdict:
    """Run the acceptance tests of the module docstring on a verified point.

    Parameters
    ----------
    data, vec : QPData, QPVectors
        The QP the point solves (``vec.nb`` simple bounds first).
    z, y : ndarray
        Its primal and dual vectors.
    value : float
        The value the scheme would report.
    layout : tuple
        Where the primal (states, inputs, slacks of every scenario) lies in ``z``:
        :meth:`lqmpc.mpc.qp.QPLayout.verify_layout`.
    K : ndarray
        The prestabilising gain (zeros without).
    sigma0 : ndarray
        The closed-form stage-0 slack.
    per_theta : tuple
        :func:`theta_data` of θ.
    stages : tuple
        :func:`stage_data` of the scheme.
    s, a : ndarray
        State and, for Qθ, the imposed ``u_0`` (None for Vθ).
    tol : float
        The scheme's tolerance.
    shared : bool
        The tree's shared slacks.
    """
    stat, gap = _relative_kkt(data, vec, z, y)  # inf unless z, y and the row sums are finite
    if not (math.isfinite(value) and math.isfinite(stat)):
        return judge(value, stat, gap, (0.0, 0.0, 0.0, 0.0, 0.0), tol)
    aa = no_action(K.shape[0]) if a is None else np.ascontiguousarray(a, dtype=float)
    point = check_point(s, z, layout, K, np.ascontiguousarray(sigma0), per_theta[0],
                        per_theta[1], stages, bool(shared), aa)
    return judge(value, stat, gap, point, tol)


def judge(value: float, stat: float, gap: float, point: tuple, tol: float) -> Verdict:
    """Return the verdict of :func:`accept` from its numbers.

    ``stat, gap``: :func:`lqmpc.kernels.kkt.kkt_relative`; ``point``: ``(J, scale, dyn, inp,
    soft)`` of :func:`lqmpc.kernels.verify.check_point` (not read when ``value`` or ``stat``
    is not finite).
    """
    if not (math.isfinite(value) and math.isfinite(stat)):
        return Verdict(False, float("nan"), float("nan"), np.inf, np.inf, np.inf, np.inf,
                       np.inf, "the point or its value is not finite")
    thr = ACCEPT_FACTOR * tol
    J, scale, dyn, inp, soft = point
    reason = ""
    if not stat <= thr:
        reason = f"relative stationarity residual {stat:.2g} > {thr:.2g}"
    elif not dyn <= thr:
        reason = f"the returned states violate the model (relative residual {dyn:.2g})"
    elif not inp <= thr:
        reason = f"the returned inputs violate their bounds (relative {inp:.2g})"
    elif not gap <= thr * (scale + 1e-300):
        reason = (f"duality gap {gap:.2g} (a multiplier on a bound that is not active), "
                  f"relative {gap / max(scale, 1e-300):.2g} of the cost")
    elif not soft <= SOFT_FACTOR * tol * (scale + 1e-300):
        reason = (f"the returned states violate their (relaxed) bounds by what is worth "
                  f"{soft:.2g} in the cost (relative {soft / max(scale, 1e-300):.2g})")
    elif not abs(value - J) <= thr * (scale + 1e-300):
        reason = (f"the value {value:.10g} differs from the cost {J:.10g} of the returned "
                  f"trajectory (relative {abs(value - J) / max(scale, 1e-300):.2g})")
    return Verdict(not reason, J, scale, stat, gap, dyn, inp, soft, reason)


def no_action(nu: int) -> Array:
    """Return the read-only ``a`` of a Vθ solve for :func:`check_point` (``[nan] * nu``)."""
    return _NO_A[nu]


class _NoAction(dict):
    """``nu -> [nan] * nu``: the ``a`` of a Vθ solve, built once per size."""

    def __missing__(self, nu: int) -> Array:
        out = np.full(nu, np.nan)
        out.setflags(write=False)
        self[nu] = out
        return out


_NO_A = _NoAction()
