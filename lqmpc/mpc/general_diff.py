r"""Derivatives and acceptance of the general linear MPC (:mod:`lqmpc.mpc.general`).

* :func:`theta_jacobian`: the exact Jacobian of the sparse QP's data w.r.t. θ (the data are
  affine in θ: unit steps, stored sparse);
* :func:`grad_lagrangian`: ``∇θℒ`` at the sparse primal-dual point (``eq:NMPCVgradient``,
  ``eq:NMPCQgradient``), the gradient of Vθ/Qθ;
* :func:`sensitivity_data`: that Jacobian, dense, for the KKT system of
  :func:`lqmpc.mpc.sensitivity.kkt_sensitivity` (``eq:dpolicy_dtheta``);
* :func:`general_accept`: the acceptance test of :mod:`lqmpc.mpc.verify` for the general
  scheme (the trajectory's cost recomputed from θ and ``p`` by
  :mod:`lqmpc.kernels.general`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ..exceptions import DimensionError
from ..kernels.general import general_check
from .general import GeneralSparseBuilder, p_vector
from .qp import QPData, QPVectors
from .sensitivity import kkt_sensitivity
from .verify import _NO_A, Verdict, _relative_kkt, judge

__all__ = ["grad_lagrangian", "theta_jacobian", "general_accept", "general_judge",
           "check_data", "sensitivity_data",
           "check_shapes", "as_xi", "p_of", "jacobian_of", "grad_all_general",
           "grad_theta_general", "sensitivity_general", "general_fallbacks"]

Array = NDArray[np.float64]


def _flat(sb: GeneralSparseBuilder, d: QPData) -> Array:
    """Return the θ-dependent numbers of the sparse data (infinite bounds as 0).

    Blocks ``P.data, C.data, q0, Q_ξ, l0, u0, L_ξ`` (the order of
    :func:`lqmpc.mpc.sensitivity.flat_qp_data`; ``L_ξ`` is θ-independent), then ``c0, c_ξ,
    C_ξξ``.
    """
    return np.concatenate([
        d.P.data, d.C.data, d.q0, d.Qs.ravel(),
        np.where(np.isfinite(d.l0), d.l0, 0.0), np.where(np.isfinite(d.u0), d.u0, 0.0),
        np.zeros(sb.m * sb.n_xi), [d.c0], d.cs, d.Css.ravel(),
    ])


def theta_jacobian(sb: GeneralSparseBuilder, zero: Any, which: Any = None) -> dict[str, Any]:
    """Return the exact Jacobian of the sparse data w.r.t. entries of θ (affine data).

    ``zero``: a θ of the scheme's kind with every field zero. Column ``j`` moves entry
    ``which[j]`` of the full flat θ (default: every entry; symmetric fields along their
    symmetric direction). Stored sparse.
    """
    base_d = sb.assemble(zero)
    base = _flat(sb, base_d)
    cols = []
    values = dict(zero.values)
    pos = 0
    keep = None if which is None else set(int(w) for w in which)
    for name, shape in zero.shapes().items():
        n = int(np.prod(shape)) if shape else 1
        sym = name in type(zero).SYMMETRIC
        for i in range(n):
            pos += 1
            if keep is not None and pos - 1 not in keep:
                continue
            e = np.zeros(n)
            e[i] = 1.0
            arr = e.reshape(shape) if shape else e.reshape(())
            if sym:
                arr = 0.5 * (arr + arr.T)
            vals = dict(values)
            vals[name] = arr
            diff = _flat(sb, sb.assemble_values(vals)) - base
            cols.append(sp.csc_matrix(diff[:, None]))
    D = sp.hstack(cols, format="csc") if cols else sp.csc_matrix((base.size, 0))
    sizes = [base_d.P.data.size, base_d.C.data.size, sb.n, sb.n * sb.n_xi, sb.m, sb.m,
             sb.m * sb.n_xi, 1, sb.n_xi, sb.n_xi * sb.n_xi]
    Pr = base_d.P.indices.copy()
    Pc = np.repeat(np.arange(sb.n), np.diff(base_d.P.indptr))
    Cr = base_d.C.indices.copy()
    Cc = np.repeat(np.arange(sb.n), np.diff(base_d.C.indptr))
    return {"D": D, "offs": np.cumsum([0, *sizes]), "P_rc": (Pr, Pc), "C_rc": (Cr, Cc)}


def grad_lagrangian(sb: GeneralSparseBuilder, jac: dict, zs: Array, ys: Array, xi: Array,
                    lo: Array, hi: Array) -> Array:
    """``∇θℒ`` at the sparse primal-dual point, for every entry of θ (the flat order).

    ``ℒ = ½zᵀPz + qᵀz + const + Σ_i y_i (row_i z − bound_i)`` with the bound of the
    active side (``y_i > 0``: upper, ``y_i < 0``: lower); the simple bounds do not depend
    on θ. ``lo``, ``hi``: the general rows' bounds of the solve (unused except for their
    sides' finiteness).
    """
    del lo, hi
    D, offs = jac["D"], jac["offs"]
    Pr, Pc = jac["P_rc"]
    Cr, Cc = jac["C_rc"]
    nb = sb.n_bounded
    yg = ys[nb:]
    w = np.empty(offs[-1])
    w[offs[0]:offs[1]] = np.where(Pr == Pc, 0.5, 1.0) * zs[Pr] * zs[Pc]
    w[offs[1]:offs[2]] = yg[Cr] * zs[Cc]
    w[offs[2]:offs[3]] = zs
    w[offs[3]:offs[4]] = np.outer(zs, xi).ravel()
    w[offs[4]:offs[5]] = -np.minimum(yg, 0.0)
    w[offs[5]:offs[6]] = -np.maximum(yg, 0.0)
    w[offs[6]:offs[7]] = 0.0
    w[offs[7]] = 1.0
    w[offs[8]:offs[9]] = xi
    w[offs[9]:offs[10]] = 0.5 * np.outer(xi, xi).ravel()
    return D.T @ w


# ------------------------------------------------------------------ acceptance
def general_accept(builder: Any, data: QPData, vec: QPVectors, z: Array, y: Array,
                   value: float, theta: Any, s: Array, a: Array | None, p: Array | None,
                   tol: float) -> Verdict:
    """Run the acceptance test of :mod:`lqmpc.mpc.verify` for a general scheme.

    Row-wise stationarity and the duality gap of the QP solved; the trajectory (simulated
    from ``s`` with θ's model and the preview for the condensed form, read and checked
    against the model for the sparse one) within the input bounds and ``u_0 = a``; the
    reported value equal to the trajectory's cost recomputed from θ and ``p``
    (:mod:`lqmpc.kernels.general`). The verdict: :func:`general_judge`.
    """
    condensed = builder.form == "condensed"
    sb = builder.sb if condensed else builder
    stat, gap = _relative_kkt(data, vec, z, y)
    if not (math.isfinite(value) and math.isfinite(stat)):
        return general_judge(value, stat, gap, None, tol)
    model0, cost = check_data(data, theta)
    D, XR, UR, UP = sb.p_blocks(p)
    point = general_check(
        s, z, sb.n_u, sb.ix0, condensed, (*model0, D),
        (XR, UR, UP), cost, sb.check_stages, _NO_A[sb.nu] if a is None else
        np.ascontiguousarray(a, dtype=float))
    return general_judge(value, stat, gap, point, tol, vec.const)


def check_data(data: QPData, theta: Any) -> tuple:
    """Return ``((A, B, b), cost)``, the per-θ data of :func:`~lqmpc.kernels.general.general_check`.

    ``cost = (H_l, h_l, f, H_Vf, h_Vf, H_lam, h_lam, consts)`` (contiguous copies; cached
    in ``data.extra["gcheck"]``).
    """
    per = data.extra.get("gcheck")
    if per is None:
        v = theta.values
        c = np.ascontiguousarray
        consts = np.array([float(v["V0"] + v["c_lam"]), abs(float(v["V0"])) +
                           abs(float(v["c_lam"])), float(v["c_l"]), float(v["c_Vf"])])
        per = data.extra["gcheck"] = (
            (c(v["A"], dtype=float), c(v["B"], dtype=float), c(v["b"], dtype=float)),
            tuple(c(v[k], dtype=float) for k in ("H_l", "h_l", "f", "H_Vf", "h_Vf", "H_lam",
                                                 "h_lam")) + (consts,))
    return per


#: The QP's value ``½zᵀPz + qᵀz + c`` is exact only to the rounding of its terms, which can
#: cancel (``‖u − r‖²`` expands to ``uᵀu − 2rᵀu + rᵀr``) where the trajectory's cost, computed
#: from the differences, is ≈ 0: the cost scale of the value test is at least this fraction
#: of ``|c| + |value − c|`` (far below the tolerance wherever the cost itself is not ≈ 0).
ROUNDING_FLOOR = 1e-6


def general_judge(value: float, stat: float, gap: float, point: tuple | None,
                  tol: float, const: float = 0.0) -> Verdict:
    """Return the verdict of :func:`general_accept` from its numbers.

    ``stat, gap``: :func:`lqmpc.kernels.kkt.kkt_relative`; ``point``: ``(J, scale, dyn,
    inp)`` of :func:`lqmpc.kernels.general.general_check` (not read when ``value`` or
    ``stat`` is not finite); ``const``: the QP's constant ``c`` (the cost scale is at least
    ``ROUNDING_FLOOR · (|c| + |value − c|)``). The tests of
    :func:`lqmpc.mpc.verify.judge` in its order (stationarity, the model, the input bounds,
    the duality gap, the value against the trajectory's cost; the general scheme's relaxed
    rows are in the QP's checks, so no separate test of the state bounds), after a test
    that the trajectory is finite.
    """
    if not (math.isfinite(value) and math.isfinite(stat)):
        return judge(value, stat, gap, (0.0, 0.0, 0.0, 0.0, 0.0), tol)
    J, scale, dyn, inp = point
    if not math.isfinite(J):
        return Verdict(False, float("nan"), float("nan"), stat, gap, np.inf, np.inf, np.inf,
                       "the trajectory is not finite")
    scale = max(scale, ROUNDING_FLOOR * (abs(const) + abs(value - const)))
    return judge(value, stat, gap, (J, scale, dyn, inp, 0.0), tol)


def check_shapes(theta: Any, spec: Any) -> None:
    """Refuse a θ whose ``e``/``e_f`` do not match the scheme's rows (names the field)."""
    g = spec.general
    for name, n in (("e", g.nc), ("e_f", g.ncf)):
        if name in theta.values and theta.values[name].shape != (n,):
            raise DimensionError(
                f"θ field {name} has shape {theta.values[name].shape}; this scheme has {n} "
                f"{'stage' if name == 'e' else 'terminal'} row(s): use mpc.default_theta()")


def sensitivity_data(sb: GeneralSparseBuilder, jac: dict, cols: Any) -> Array:
    """Return the dense data Jacobian (for :func:`~lqmpc.mpc.sensitivity.kkt_sensitivity`)."""
    D = jac["D"][:, cols]
    return D[: jac["offs"][7]].toarray()


def as_xi(s: Array, p: Array | None, sb: GeneralSparseBuilder) -> Array:
    """``ξ = [s; p]``."""
    return np.concatenate((s, sb._zero_p() if p is None else p))


def p_of(mpc: Any, p: ArrayLike | None) -> Array | None:
    """Validate ``p`` for a scheme (None stays None: zero parameters)."""
    if p is None:
        return None
    return p_vector(p, mpc.nx, mpc.nu, mpc.horizon)


# ------------------------------------------------------------------ the scheme's entry points
def jacobian_of(mpc: Any, theta: Any, learnable_only: bool = True) -> dict:
    """Return the θ-Jacobian of ``mpc``'s general sparse QP along θ's learnable entries (or all).

    Cached on the scheme per θ kind, row counts and learnable entries.
    """
    which = theta.flat_index() if learnable_only else None
    key = (type(theta), tuple(theta.shapes().items()),
           None if which is None else which.tobytes())
    cache = mpc.__dict__.setdefault("_jac", {})
    jac = cache.get(key)
    if jac is None:
        vals = {k: np.zeros(sh) for k, sh in theta.shapes().items()}
        zero = type(theta)._trusted(mpc.nx, mpc.nu, vals, (), {}, check=False)
        if len(cache) > 16:
            cache.clear()
        jac = cache[key] = theta_jacobian(mpc._sparse_reference(), zero, which)
    return jac


def grad_all_general(mpc: Any, solution: Any, learnable_only: bool = True) -> Array:
    """∇θℒ along the learnable (or every) entry of θ, at the solution's sparse point."""
    sb = mpc._sparse_reference()
    pd = solution.primal_dual
    xi = as_xi(solution.s, solution.p, sb)
    return grad_lagrangian(sb, jacobian_of(mpc, solution.theta, learnable_only), pd.zs,
                           pd.ys, xi, None, None)


def grad_theta_general(mpc: Any, solution: Any) -> Any:
    """:meth:`lqmpc.LinearMPC.grad_theta` of a general scheme: every field of θ."""
    out = grad_all_general(mpc, solution, False)
    th = solution.theta
    grads = {}
    i = 0
    for name, shape in th.shapes().items():
        n = int(np.prod(shape)) if shape else 1
        grads[name] = out[i:i + n].reshape(shape)
        i += n
    return type(th)._trusted(th.nx, th.nu, grads, th.learnable, th.masks, check=False)


def sensitivity_general(mpc: Any, sol: Any) -> Array:
    """``d(z_sparse)/dθ_learnable`` of a general scheme's Vθ solution (the KKT system)."""
    sb = mpc._sparse_reference()
    th = sol.theta
    data = mpc._data(th)
    if mpc.form != "sparse":
        data = data.extra["sparse"]
    vec = sb.vectors(data, sol.s, sol.a, sol.p)
    pd = sol.primal_dual
    jac = jacobian_of(mpc, th)
    Dl = sensitivity_data(sb, jac, slice(None))
    return kkt_sensitivity(sb, data, vec, pd.zs, pd.ys, as_xi(sol.s, sol.p, sb), Dl,
                           jac["offs"], mpc.tol, P_rc=jac["P_rc"], C_rc=jac["C_rc"])


def general_fallbacks(mpc: Any, ill: bool, condensed_max: int) -> tuple[str, ...]:
    """Return the forms a general scheme tries after its own QP (its QP in the other form)."""
    from ..solvers import resolve_solver

    if mpc.form == "sparse":
        small = mpc.builder.n_bounded <= condensed_max
        own = ("sparse",) if mpc.solver != resolve_solver("auto", "sparse") else ()
        return ("ruiz", *own, "condensed") if small else ("ruiz", *own)
    own = ("condensed",) if mpc.solver != resolve_solver("auto", "condensed") else ()
    labels = (*own, "sparse", "sparse+ruiz")
    return labels if ill else ("ruiz", *labels)
