r"""Economic NMPC as the function approximator: SQP on sparse OSQP QPs, exact gradients.

:class:`NonlinearMPC` is the ENMPC scheme of section "Evaporation Process"
(``eq:param_nmpc:valuefunction`` with a nonlinear model)

.. math::

    V_θ(s) = \min_{x,u,σ}\; λ_θ(x_0)
        + \sum_{k=0}^{N-1} γ^k \big(l_θ(x_k,u_k) + w^\top σ_k\big)
        + γ^N \big(V^f_θ(x_N) + w_f^\top σ_N\big)

subject to ``x_{k+1} = f(x_k, u_k) + c_f``, ``x_0 = s``, ``u_lb ≤ u_k ≤ u_ub`` (hard) and
``x_l − σ_k ≤ x_k ≤ x_u + σ_k``, ``σ_k ≥ 0`` (``eq:Const:Relaxation``), where
``λ_θ, V^f_θ, l_θ`` are full quadratics ``½ vᵀH v + hᵀv + c`` (``v = x`` or ``v = [x; u]``) and
θ is :class:`NMPCTheta`, the paper's
``θ = (H_λ, h_λ, c_λ, H_Vf, h_Vf, c_Vf, H_l, h_l, c_l, c_f, x_l, x_u)``. ``Qθ(s, a)`` adds
``u_0 = a`` (``eq:Input:Embedding``) and ``πθ(s) = u_0⋆`` (``eq:ENMPC:Policy``).

Algorithm (SQP, exact Hessian)
------------------------------
Each iteration linearises the model along the current iterate ``(x̄, ū)`` (time-varying
``A_k, B_k`` and ``c_k = f(x̄_k, ū_k) + c_f − A_k x̄_k − B_k ū_k``) and solves the sparse QP

``min ½ zᵀ(P_J + M) z + (q_J − M z̄)ᵀ z  s.t.  x_{k+1} = A_k x_k + B_k u_k + c_k``, bounds,

in the *new iterate* ``z = (u, σ, x)``, with ``½zᵀP_J z + q_Jᵀz`` the (quadratic) cost and
``M = blockdiag_k ∇²_{(x_k,u_k)} (χ_{k+1}ᵀ f(x_k, u_k))`` the model curvature weighted by the
current dynamics multipliers (exact Hessian of the Lagrangian: the costs are quadratic, so
the model's second derivatives are the only non-trivial part). Every stage block
``γᵏ H_l + M_k`` (and ``γᴺ H_Vf``) is projected onto the PSD cone by eigenvalue clipping, so
OSQP always gets a convex QP; near a solution with a positive definite reduced Hessian the
blocks are PD and the method is Newton's (quadratic convergence). ``hessian="gauss-newton"``
drops ``M`` (linear convergence, robust when the multipliers are large).

The QP's sparsity pattern (``A_k, B_k`` and all Hessian blocks dense and structural) is
fixed at construction; every iteration only refills the numbers. Across time steps the
previous primal-dual solution is shifted by one stage. Each QP (``qp_method="active-set"``,
the default) is first solved by primal-dual active-set iterations: the equality-constrained
QP on the active set read from the current SQP iterate (sparse LU of its KKT matrix),
accepted only when primal feasible with multipliers of the right sign (a certificate of
optimality of the convex QP), else the wrong-signed rows leave, the violated rows enter and
it solves again. Near a solution the active set rarely changes, so one solve usually
suffices. A state that the active input rows fix (``x_1`` of Qθ, whose ``u_0 = a``) keeps
only the one of its slack rows (``σ ≥ 0``, ``x + σ ≥ x_l``, ``x − σ ≤ x_u``) that the known
state selects: two of them would be linearly dependent (a singular KKT matrix, a non-unique
split of the slack weight). When the iterations fail, a loose OSQP solve (``eps = 1e-6``) supplies
the active set for the same iterations, and only then the tight OSQP solve of
``qp_method="osqp"`` (every QP an OSQP ``update(q, l, u, Px, Ax)`` at ``eps = 1e-9``,
warm-started from the current primal-dual iterate, then refined on its active set). The
model's RK4 map, sensitivities and the NLP's KKT residual are compiled (numba) kernels with
numpy twins.

Globalisation: backtracking (Armijo) line search on the ℓ1 merit function
``φ(z) = J(z) + ρ ‖x_{k+1} − f(x_k, u_k) − c_f‖₁`` with ``ρ ≥ 1.1 ‖χ‖∞`` (inequalities are
linear, so every trial point satisfies them). Convergence: the scaled KKT residual of the NLP
(stationarity with exact Jacobians, dynamics defect, dual sign and complementarity) below
``tol``. A solve that does not converge has ``success=False`` and NaN value/``u0``.

Multipliers and gradients
-------------------------
Signs follow :mod:`lqmpc.qp`: ``chi[k]`` multiplies ``f(x_k, u_k) + c_f − x_{k+1}`` (the paper's
χ_{k+1}), ``mu_lb, mu_ub ≥ 0`` the rows ``x_l − σ − x ≤ 0`` and ``x − σ − x_u ≤ 0`` (stage 0,
where ``x_0 = s``, in closed form), ``nu_lb, nu_ub ≥ 0`` the input bounds and ``zeta`` the
embedding ``u_0 − a = 0``. :meth:`NonlinearMPC.gradient` is ``∇θℒ`` at the converged primal-dual
solution (``eq:NMPCQgradient``, ``eq:NMPCVgradient``), e.g. ``∇_{c_f} = Σ_k χ_{k+1}``,
``∇_{x_l} = Σ_k μ_lb,k``, ``∇_{H_l} = ½ Σ_k γᵏ z_k z_kᵀ``;
:meth:`NonlinearMPC.policy_sensitivity` is ``∇θπθ`` (``eq:dpolicy_dtheta``) from the KKT
system on the strongly active set with the exact (unconvexified) Lagrangian Hessian.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple, Protocol

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

from .core.validation import as_matrix, as_scalar, as_vector, check_choice, check_gamma
from .exceptions import (
    DifferentiationError,
    DimensionError,
    InfeasibleError,
    MissingDependencyError,
    OptionError,
    ParameterError,
    SolverError,
)

__all__ = [
    "NMPC_THETA_FIELDS",
    "nmpc_theta_shapes",
    "NMPCTheta",
    "DiscreteModel",
    "NMPCSolution",
    "NonlinearMPC",
    "TuningResult",
    "economic_tuning",
]

Array = NDArray[np.float64]

#: θ of the ENMPC in the order of the paper (section "Evaporation Process").
NMPC_THETA_FIELDS: dict[str, str] = {
    "H_lam": "Hessian of the initial cost λθ(x0) = ½x0ᵀH x0 + hᵀx0 + c",
    "h_lam": "gradient of λθ",
    "c_lam": "constant of λθ",
    "H_Vf": "Hessian of the terminal cost Vfθ(x) = ½xᵀHx + hᵀx + c",
    "h_Vf": "gradient of Vfθ",
    "c_Vf": "constant of Vfθ",
    "H_l": "Hessian of the stage cost lθ(x,u) = ½zᵀHz + hᵀz + c, z = [x; u]",
    "h_l": "gradient of lθ",
    "c_l": "constant of lθ",
    "c_f": "model offset, fθ(x, u) = f(x, u) + c_f",
    "x_l": "state lower bound (relaxed)",
    "x_u": "state upper bound (relaxed)",
}
_SYMMETRIC = ("H_lam", "H_Vf", "H_l")
_BOUNDS = ("x_l", "x_u")


def nmpc_theta_shapes(nx: int, nu: int) -> dict[str, tuple[int, ...]]:
    """Return the shape of every :class:`NMPCTheta` field for ``nx`` states, ``nu`` inputs."""
    nz = nx + nu
    return {
        "H_lam": (nx, nx), "h_lam": (nx,), "c_lam": (),
        "H_Vf": (nx, nx), "h_Vf": (nx,), "c_Vf": (),
        "H_l": (nz, nz), "h_l": (nz,), "c_l": (),
        "c_f": (nx,), "x_l": (nx,), "x_u": (nx,),
    }


def _readonly(a: ArrayLike) -> Array:
    arr = np.array(a, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


def _check_field(name: str, value: ArrayLike, shape: tuple[int, ...], nx: int, nu: int) -> Array:
    ctx = f"for nx={nx}, nu={nu}"
    finite = name not in _BOUNDS
    if len(shape) == 0:
        arr = np.asarray(value, dtype=float)
        if arr.size != 1:
            raise DimensionError(f"θ field {name} must be a scalar; got shape {arr.shape}")
        arr = arr.reshape(())
        if not np.isfinite(arr):
            raise ParameterError(f"θ field {name} must be finite; got {float(arr)}")
    elif len(shape) == 1:
        arr = as_vector(value, f"θ field {name}", shape[0], context=ctx, finite=finite)
        if np.any(np.isnan(arr)):
            raise ParameterError(f"θ field {name} must not contain NaN")
    else:
        arr = as_matrix(value, f"θ field {name}", shape, context=ctx, symmetric=name in _SYMMETRIC)
    return _readonly(arr)


def _inertia(K: Array, rtol: float = 1e-10) -> tuple[int, int, int]:
    """Inertia (positive, negative, zero eigenvalue counts) of the symmetric ``K``.

    By Sylvester's law of inertia it is that of the block-diagonal ``D`` of the
    Bunch–Kaufman factorisation ``K = L D Lᵀ`` (LAPACK ``dsytrf``): one O(n³/3)
    factorisation instead of a symmetric eigendecomposition (on the evaporator's 220 × 220
    KKT matrix ≈ 1–2 ms against 60–160 ms). Eigenvalues of ``D``'s 1 × 1 and 2 × 2 blocks
    below ``rtol · max|D|`` count as zero.
    """
    K = np.asarray(K, dtype=float)
    lwork = int(sla.lapack.dsytrf_lwork(K.shape[0], lower=1)[0])  # the blocked algorithm
    lu, ipiv, info = sla.lapack.dsytrf(K, lower=1, lwork=max(lwork, 1))
    if info < 0:  # pragma: no cover - an argument error, not a property of K
        raise ValueError(f"dsytrf: illegal argument {-info}")
    n = lu.shape[0]
    ev = np.diag(lu).copy()
    i = 0
    while i < n:
        if ipiv[i] < 0 and i + 1 < n:  # IPIV(k) = IPIV(k+1) < 0: a 2 × 2 block of D
            a, b, c = lu[i, i], lu[i + 1, i], lu[i + 1, i + 1]
            ev[i : i + 2] = np.linalg.eigvalsh(np.array([[a, b], [b, c]]))
            i += 2
        else:
            i += 1
    tol = rtol * max(1.0, float(np.abs(ev).max(initial=0.0)))
    n_pos, n_neg = int(np.sum(ev > tol)), int(np.sum(ev < -tol))
    return n_pos, n_neg, n - n_pos - n_neg


@dataclasses.dataclass(frozen=True, eq=False)
class NMPCTheta:
    """Parameters θ of the ENMPC (frozen, arrays read-only), the paper's list of fields.

    Not :class:`lqmpc.Theta`: that record holds a *linear* model (``A, B, b``) and bound
    *offsets*, whereas the ENMPC's model is ``f + c_f`` with ``f`` fixed and the paper learns
    the bounds ``x_l, x_u`` themselves. The API is the same (``create``, ``replace``,
    ``flatten``/``unflatten``, ``labels``, ``learnable``, ``to_dict``/``from_dict``), so a
    learning rule written against it works with either.

    Parameters
    ----------
    nx, nu : int
        State and input dimensions.
    values : dict of str to ndarray
        One array per field of :data:`NMPC_THETA_FIELDS`.
    learnable : tuple of str
        Fields :meth:`flatten` concatenates (canonical order, row-major). Default: all.

    Examples
    --------
    >>> th = NMPCTheta.create(2, 2, H_l=np.eye(4), x_l=[25, 40], x_u=[100, 80])
    >>> th.n_learnable
    41
    >>> th.unflatten(th.flatten()).allclose(th)
    True
    """

    nx: int
    nu: int
    values: Mapping[str, Array]
    learnable: tuple[str, ...] = tuple(NMPC_THETA_FIELDS)

    @classmethod
    def create(
        cls, nx: int, nu: int, *, learnable: Iterable[str] | None = None, **fields: ArrayLike
    ) -> NMPCTheta:
        """Create θ from keyword fields; missing fields are zero (bounds ``∓inf``).

        Raises
        ------
        ParameterError
            Unknown field, NaN/inf (``x_l``/``x_u`` may be infinite), non-symmetric Hessian,
            or ``x_l > x_u``.
        DimensionError
            A field of the wrong shape.
        """
        unknown = set(fields) - set(NMPC_THETA_FIELDS)
        if unknown:
            raise ParameterError(
                f"unknown θ field(s) {sorted(unknown)}; known fields: {list(NMPC_THETA_FIELDS)}"
            )
        values = {}
        for name, shape in nmpc_theta_shapes(nx, nu).items():
            if name in fields:
                values[name] = _check_field(name, fields[name], shape, nx, nu)
            else:
                fill = -np.inf if name == "x_l" else np.inf if name == "x_u" else 0.0
                values[name] = _readonly(np.full(shape, fill))
        learn = tuple(NMPC_THETA_FIELDS) if learnable is None else learnable
        return cls(int(nx), int(nu), values, _check_learnable(learn))

    def __post_init__(self) -> None:
        if set(self.values) != set(NMPC_THETA_FIELDS):
            raise ParameterError("NMPCTheta.values must hold every field of NMPC_THETA_FIELDS")
        object.__setattr__(self, "learnable", _check_learnable(self.learnable))
        if np.any(self.values["x_l"] > self.values["x_u"]):
            raise ParameterError("θ fields x_l and x_u must satisfy x_l ≤ x_u elementwise")

    def __getitem__(self, name: str) -> Array:
        """Return the array of field ``name``."""
        try:
            return self.values[name]
        except KeyError:
            raise KeyError(f"unknown θ field {name!r}; known: {list(NMPC_THETA_FIELDS)}") from None

    def __getattr__(self, name: str) -> Any:
        """Give attribute access to fields, e.g. ``theta.H_l``."""
        values = object.__getattribute__(self, "values")
        if name in values:
            return values[name]
        raise AttributeError(name)

    def __repr__(self) -> str:
        return f"NMPCTheta(nx={self.nx}, nu={self.nu}, learnable={list(self.learnable)})"

    def replace(self, *, learnable: Iterable[str] | None = None, **fields: ArrayLike) -> NMPCTheta:
        """Return a copy with some fields (and optionally ``learnable``) replaced."""
        unknown = set(fields) - set(NMPC_THETA_FIELDS)
        if unknown:
            raise ParameterError(f"unknown θ field(s) {sorted(unknown)}")
        shapes = nmpc_theta_shapes(self.nx, self.nu)
        values = dict(self.values)
        for name, val in fields.items():
            values[name] = _check_field(name, val, shapes[name], self.nx, self.nu)
        learn = self.learnable if learnable is None else _check_learnable(learnable)
        return NMPCTheta(self.nx, self.nu, values, learn)

    @property
    def n_learnable(self) -> int:
        """Length of :meth:`flatten`'s vector."""
        return int(sum(self.values[k].size for k in self.learnable))

    def labels(self) -> list[str]:
        """Names of the entries of :meth:`flatten`, e.g. ``["H_lam[0,0]", ..., "x_u[1]"]``."""
        out: list[str] = []
        for k in self.learnable:
            arr = self.values[k]
            if arr.ndim == 0:
                out.append(k)
            else:
                out.extend(f"{k}[{','.join(map(str, idx))}]" for idx in np.ndindex(arr.shape))
        return out

    def flatten(self) -> Array:
        """Concatenate the learnable fields (canonical order, row-major)."""
        if not self.learnable:
            return np.zeros(0)
        return np.concatenate([self.values[k].ravel() for k in self.learnable])

    def unflatten(self, vector: ArrayLike) -> NMPCTheta:
        """Inverse of :meth:`flatten` (symmetric fields are symmetrised)."""
        vec = as_vector(vector, "vector", self.n_learnable, context="(NMPCTheta.n_learnable)",
                        finite=False)
        if np.any(np.isnan(vec)):
            raise ParameterError("vector must not contain NaN")
        values = dict(self.values)
        i = 0
        for k in self.learnable:
            shape = self.values[k].shape
            n = self.values[k].size
            arr = vec[i : i + n].reshape(shape)
            if k in _SYMMETRIC:
                arr = 0.5 * (arr + arr.T)
            values[k] = _check_field(k, arr, shape, self.nx, self.nu)
            i += n
        return NMPCTheta(self.nx, self.nu, values, self.learnable)

    def min_eigenvalues(self) -> dict[str, float]:
        """Smallest eigenvalues of ``H_l`` and ``H_Vf`` (the paper checks both ``≻ 0``)."""
        return {k: float(np.linalg.eigvalsh(self.values[k]).min()) for k in ("H_l", "H_Vf")}

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python representation (lists; infinite bounds as ``±inf`` floats)."""
        return {
            "nx": self.nx, "nu": self.nu, "learnable": list(self.learnable),
            "values": {k: np.asarray(v).tolist() for k, v in self.values.items()},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> NMPCTheta:
        """Inverse of :meth:`to_dict`."""
        return cls.create(
            int(data["nx"]), int(data["nu"]), learnable=data["learnable"], **data["values"]
        )

    def allclose(self, other: NMPCTheta, *, rtol: float = 1e-12, atol: float = 0.0) -> bool:
        """Whether every field of ``other`` is close to this one's."""
        return all(
            np.allclose(self.values[k], other.values[k], rtol=rtol, atol=atol)
            for k in NMPC_THETA_FIELDS
        )


def _check_learnable(learnable: Iterable[str]) -> tuple[str, ...]:
    names = tuple(learnable)
    unknown = set(names) - set(NMPC_THETA_FIELDS)
    if unknown:
        raise ParameterError(
            f"learnable names unknown θ field(s) {sorted(unknown)}; "
            f"known: {list(NMPC_THETA_FIELDS)}"
        )
    return tuple(k for k in NMPC_THETA_FIELDS if k in names)


class DiscreteModel(Protocol):
    """What :class:`NonlinearMPC` needs from a model ``x⁺ = f(x, u)`` (batched over stages).

    ``linearize(x, u)`` with ``x (N, nx)``, ``u (N, nu)`` returns ``(f (N, nx), A (N, nx, nx),
    B (N, nx, nu))``; ``hessian_vector(x, u, lam)`` returns ``∇²_{(x,u)}(lamᵀ f)`` of shape
    ``(N, nx + nu, nx + nu)``; ``step(x, u)`` returns ``f``. An optional
    ``linearize_hessian(x, u, lam)`` returning ``(f, A, B, ∇²(lamᵀf))`` in one call is used when
    present. :class:`lqmpc.evaporator.Evaporator` implements all of them.
    """

    nx: int
    nu: int

    def step(self, x: Array, u: Array) -> Array:  # pragma: no cover - protocol
        """``f(x, u)``."""
        ...

    def linearize(self, x: Array, u: Array) -> tuple[Array, Array, Array]:  # pragma: no cover
        """``(f, ∂f/∂x, ∂f/∂u)``."""
        ...

    def hessian_vector(self, x: Array, u: Array, lam: Array) -> Array:  # pragma: no cover
        """``∇²(lamᵀ f)``."""
        ...


@dataclasses.dataclass(frozen=True, eq=False)
class NMPCSolution:
    """Solution of Vθ(s) or Qθ(s, a) by SQP.

    Attributes
    ----------
    kind : {"V", "Q"}
        Which problem was solved.
    s, a : ndarray
        State (and, for Qθ, the imposed first input).
    theta : NMPCTheta
        The parameters.
    value : float
        Optimal value; NaN unless ``success``.
    u0 : ndarray
        First input, πθ(s) for ``kind="V"``; NaN unless ``success``.
    x, u, sigma : ndarray
        Predicted states ``(N+1, nx)`` (``x[0] = s``), inputs ``(N, nu)`` and slacks
        ``(N+1, nx)`` of the last iterate (``sigma[0]`` is the closed-form stage-0 slack).
    chi : ndarray, shape (N, nx)
        ``chi[k]`` multiplies ``f(x_k, u_k) + c_f − x_{k+1}`` (the paper's χ_{k+1}).
    mu_lb, mu_ub : ndarray, shape (N+1, nx)
        ``≥ 0``; multiply ``x_l − σ_k − x_k ≤ 0`` and ``x_k − σ_k − x_u ≤ 0``.
    nu_lb, nu_ub : ndarray, shape (N, nu)
        ``≥ 0``; multiply ``u_lb − u_k ≤ 0`` and ``u_k − u_ub ≤ 0`` (zero at ``k = 0`` for Qθ).
    zeta : ndarray, shape (nu,)
        Multiplier of ``u_0 − a = 0`` (zero for Vθ).
    mu_sigma : ndarray, shape (N+1, nx)
        ``≥ 0``; multiplies ``−σ_k ≤ 0``.
    status : str
        ``"optimal"``, ``"infeasible"`` (Qθ with ``a`` outside the input bounds),
        ``"max_iter"``, ``"line_search_failed"``, ``"qp_failed"`` or ``"nonfinite"``.
    success : bool
        True only when the KKT residual is below the tolerance.
    iterations : int
        SQP iterations.
    qp_iterations : int
        QP iterations summed over the SQP iterations: OSQP iterations plus
        equality-constrained (active-set) solves.
    solve_time : float
        Wall-clock seconds of the whole solve.
    kkt_residual : float
        Scaled KKT residual of the NLP at the returned point.
    n_weakly_active : int
        Inequalities at their bound with a numerically zero multiplier.
    message : str
        Details on failure.
    """

    kind: str
    s: Array
    a: Array | None
    theta: NMPCTheta
    value: float
    u0: Array
    x: Array
    u: Array
    sigma: Array
    chi: Array
    mu_lb: Array
    mu_ub: Array
    nu_lb: Array
    nu_ub: Array
    zeta: Array
    mu_sigma: Array
    status: str
    success: bool
    iterations: int
    qp_iterations: int
    solve_time: float
    kkt_residual: float
    n_weakly_active: int
    message: str = ""
    _y: Array | None = dataclasses.field(default=None, repr=False)  # QP-layout duals

    def is_optimal(self) -> bool:
        """Whether the solve converged."""
        return self.success


class _Guess(NamedTuple):
    x: Array  # (N+1, nx), x[0] ignored
    u: Array  # (N, nu)
    y: Array  # OSQP-layout duals (may be zeros)


# ---------------------------------------------------------------------------- QP builder


class _SparseNLPQP:
    """Fixed-pattern sparse QP of one SQP iteration (OSQP layout).

    Variables ``z = [u_0..u_{N-1}, σ_1..σ_N, x_1..x_N]``; rows ``[I_{n_b} 0; C]`` with the
    ``n_b = N(nu + nx)`` simple bounds (inputs, slacks) first, then the dynamics
    ``x_{k+1} − A_k x_k − B_k u_k = c_k`` (``x_1 − B_0 u_0 = c_0``), then
    ``x_k + σ_k ≥ x_l`` and ``x_k − σ_k ≤ x_u`` for ``k = 1..N``.
    """

    def __init__(self, nx: int, nu: int, N: int) -> None:
        self.nx, self.nu, self.N = nx, nu, N
        nz = nx + nu
        self.n_u = N * nu
        self.n_s = N * nx
        self.n_b = self.n_u + self.n_s
        self.ix0 = self.n_b
        self.n = self.n_b + N * nx
        self.m_dyn = N * nx
        self.m = self.n_b + 3 * N * nx  # all rows of OSQP's A
        self.r_dyn = self.n_b
        self.r_lo = self.n_b + N * nx
        self.r_up = self.n_b + 2 * N * nx
        # ---- P (upper triangle): values from v = [Hs.ravel(), HN.ravel()]
        pr, pc, ps = [], [], []
        for k in range(N):
            if k == 0:
                loc = [(nx + j, self.iu(0) + j) for j in range(nu)]
            else:
                loc = [(i, self.ixk(k) + i) for i in range(nx)]
                loc += [(nx + j, self.iu(k) + j) for j in range(nu)]
            for p_loc, gp in loc:
                for q_loc, gq in loc:
                    if gp <= gq:
                        pr.append(gp)
                        pc.append(gq)
                        ps.append(k * nz * nz + p_loc * nz + q_loc)
        baseN = N * nz * nz
        for i in range(nx):
            for j in range(nx):
                gi, gj = self.ixk(N) + i, self.ixk(N) + j
                if gi <= gj:
                    pr.append(gi)
                    pc.append(gj)
                    ps.append(baseN + i * nx + j)
        self.P_pattern, self.P_src = _pattern(pr, pc, ps, (self.n, self.n))
        # ---- A (OSQP): values from v = [1, -1, (-A).ravel(), (-B).ravel()]
        ar, ac, asrc = [], [], []
        for i in range(self.n_b):
            ar.append(i)
            ac.append(i)
            asrc.append(0)
        offA, offB = 2, 2 + N * nx * nx
        for k in range(N):
            for i in range(nx):
                r = self.r_dyn + k * nx + i
                ar.append(r)
                ac.append(self.ixk(k + 1) + i)
                asrc.append(0)
                for j in range(nu):
                    ar.append(r)
                    ac.append(self.iu(k) + j)
                    asrc.append(offB + k * nx * nu + i * nu + j)
                if k >= 1:
                    for j in range(nx):
                        ar.append(r)
                        ac.append(self.ixk(k) + j)
                        asrc.append(offA + k * nx * nx + i * nx + j)
        for k in range(1, N + 1):
            for i in range(nx):
                for r0, sgn in ((self.r_lo, 0), (self.r_up, 1)):
                    r = r0 + (k - 1) * nx + i
                    ar.append(r)
                    ac.append(self.ixk(k) + i)
                    asrc.append(0)
                    ar.append(r)
                    ac.append(self.isk(k) + i)
                    asrc.append(sgn)
        self.A_pattern, self.A_src = _pattern(ar, ac, asrc, (self.m, self.n))
        self.P_rc = _rowcol(self.P_pattern)
        self.A_rc = _rowcol(self.A_pattern)

    def iu(self, k: int) -> int:
        """Index of ``u_k``."""
        return k * self.nu

    def isk(self, k: int) -> int:
        """Index of ``σ_k`` (``k ≥ 1``)."""
        return self.n_u + (k - 1) * self.nx

    def ixk(self, k: int) -> int:
        """Index of ``x_k`` (``k ≥ 1``)."""
        return self.ix0 + (k - 1) * self.nx

    def P_values(self, Hs: Array, HN: Array) -> Array:
        """Return the data of ``P`` (CSC order) from the stage and terminal blocks."""
        return np.concatenate([Hs.ravel(), HN.ravel()])[self.P_src]

    def A_values(self, A: Array, B: Array) -> Array:
        """Return the data of OSQP's constraint matrix (CSC order) from the linearisation."""
        return np.concatenate([[1.0, -1.0], (-A).ravel(), (-B).ravel()])[self.A_src]

    def pack(self, x: Array, u: Array, sig: Array) -> Array:
        """``z`` from states ``(N+1, nx)``, inputs ``(N, nu)`` and slacks ``(N+1, nx)``."""
        return np.concatenate([u.ravel(), sig[1:].ravel(), x[1:].ravel()])

    def unpack(self, z: Array, s: Array) -> tuple[Array, Array, Array]:
        """States (with ``x_0 = s``), inputs, slacks (stage-0 slack left zero)."""
        N, nx, nu = self.N, self.nx, self.nu
        u = z[: self.n_u].reshape(N, nu)
        sig = np.vstack([np.zeros(nx), z[self.n_u : self.n_b].reshape(N, nx)])
        x = np.vstack([s, z[self.ix0 :].reshape(N, nx)])
        return x, u, sig


def _pattern(rows, cols, src, shape) -> tuple[sp.csc_matrix, Array]:
    order = np.arange(len(rows), dtype=float) + 1.0
    M = sp.coo_matrix((order, (rows, cols)), shape=shape).tocsc()
    M.sort_indices()
    perm = M.data.astype(int) - 1
    if perm.size != len(rows):  # pragma: no cover - duplicate entries would be a bug
        raise RuntimeError("duplicate entries in a QP pattern; this is a bug in lqmpc")
    return M, np.asarray(src, dtype=int)[perm]


def _rowcol(M: sp.csc_matrix) -> tuple[Array, Array]:
    """Row and column of every stored entry of ``M`` (CSC order)."""
    return M.indices.astype(int), np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))


def _psd_project(H: Array, floor: float) -> tuple[Array, bool]:
    """Batched eigenvalue clipping of symmetric blocks at ``floor``; returns (H, modified).

    For ``floor = 0`` a (cheap) batched Cholesky factorisation that succeeds proves every
    block positive definite, and the blocks are returned unchanged without an eigensolve.
    """
    if floor == 0.0:
        try:
            np.linalg.cholesky(H)
        except np.linalg.LinAlgError:
            pass
        else:
            return H, False
    lam, V = np.linalg.eigh(H)
    if np.all(lam >= floor):
        return H, False
    lam = np.maximum(lam, floor)
    return np.einsum("...ij,...j,...kj->...ik", V, lam, V), True



try:  # pragma: no cover - exercised when numba is installed (a runtime dependency)
    import numba

    @numba.njit(cache=True, nogil=True)
    def _csc_matvec(indptr, indices, data, x, nrows):  # noqa: D103
        out = np.zeros(nrows)
        for j in range(indptr.size - 1):
            xj = x[j]
            for e in range(indptr[j], indptr[j + 1]):
                out[indices[e]] += data[e] * xj
        return out

    @numba.njit(cache=True, nogil=True)
    def _kkt_nb(Pp, Pi, Px, Tp, Ti, Tx, Ap, Ai, Ax, z, y, q, lo, hi, F, X,
                ineq):  # noqa: D103
        """Compiled twin of :meth:`NonlinearMPC._kkt_numpy` (same formulas, one pass)."""
        n = z.size
        m = y.size
        grad = _csc_matvec(Pp, Pi, Px, z, n)
        aty = _csc_matvec(Tp, Ti, Tx, y, n)
        Az = _csc_matvec(Ap, Ai, Ax, z, m)
        gmax = 0.0
        smax = 0.0
        for i in range(n):
            g = grad[i] + q[i]
            gmax = max(gmax, abs(g))
            smax = max(smax, abs(g + aty[i]))
        ymax = 0.0
        for i in range(m):
            ymax = max(ymax, abs(y[i]))
        scale_d = 1.0 + max(gmax, ymax)
        r_stat = smax / scale_d
        dmax = 0.0
        for k in range(F.shape[0]):
            for i in range(F.shape[1]):
                dmax = max(dmax, abs(F[k, i] - X[k + 1, i]))
        xmax = 0.0
        for k in range(X.shape[0]):
            for i in range(X.shape[1]):
                xmax = max(xmax, abs(X[k, i]))
        r_dyn = dmax / (1.0 + xmax)
        r_feas = 0.0
        r_comp = 0.0
        ytol = 1e-7 * scale_d
        n_weak = 0
        for r in range(m):
            if not ineq[r]:
                continue
            a, lr, hr, yr = Az[r], lo[r], hi[r], y[r]
            sc = 1.0 + abs(a)
            r_feas = max(r_feas, (lr - a) / sc, (a - hr) / sc)
            if yr < 0:
                r_comp = max(r_comp, -yr * min(abs(a - lr), 1e6))
                if not np.isfinite(lr):
                    r_comp = max(r_comp, -yr)
            elif yr > 0:
                r_comp = max(r_comp, yr * min(abs(hr - a), 1e6))
                if not np.isfinite(hr):
                    r_comp = max(r_comp, yr)
            at = abs(a - lr) <= 1e-7 * sc or abs(a - hr) <= 1e-7 * sc
            if at and lr != hr and abs(yr) <= ytol:
                n_weak += 1
        r_comp = r_comp / scale_d
        res = max(max(r_stat, r_dyn), max(r_feas, r_comp))
        return res, r_stat, r_dyn, n_weak

    @numba.njit(cache=True, nogil=True)
    def _identify_nb(Az, y, lo, hi):  # noqa: D103
        m = y.size
        ymax = 0.0
        for i in range(m):
            ymax = max(ymax, abs(y[i]))
        ymax += 1.0
        ytol = 1e-7 * ymax
        low = np.zeros(m, dtype=np.bool_)
        up = np.zeros(m, dtype=np.bool_)
        for i in range(m):
            ptol = 1e-6 * (1.0 + abs(Az[i]))
            if lo[i] == hi[i]:
                low[i] = True
                continue
            low[i] = y[i] < -ytol or (abs(Az[i] - lo[i]) < ptol and y[i] < 0)
            up[i] = y[i] > ytol or (abs(Az[i] - hi[i]) < ptol and y[i] > 0)
        return low, up, ymax

    @numba.njit(cache=True, nogil=True)
    def _as_update_nb(Azr, yr, lo, hi, low, up, ymax):  # noqa: D103
        m = yr.size
        ok = True
        new_low = np.empty(m, dtype=np.bool_)
        new_up = np.empty(m, dtype=np.bool_)
        for i in range(m):
            eq = lo[i] == hi[i]
            tol = 1e-9 * (1.0 + abs(Azr[i]))
            viol_lo = Azr[i] < lo[i] - tol
            viol_hi = Azr[i] > hi[i] + tol
            wrong_lo = low[i] and not eq and yr[i] > 1e-9 * ymax
            wrong_up = up[i] and yr[i] < -1e-9 * ymax
            if viol_lo or viol_hi or wrong_lo or wrong_up:
                ok = False
            new_low[i] = (low[i] and not wrong_lo) or (viol_lo and not up[i])
            new_up[i] = (up[i] and not wrong_up) or (viol_hi and not new_low[i])
        if ok:
            return True
        for i in range(m):
            low[i] = new_low[i]
            up[i] = new_up[i]
        return False

    @numba.njit(cache=True, nogil=True)
    def _kkt_select_nb(K_rows, K_cols, K_src, vals, keep):  # noqa: D103
        nk = keep.size
        remap = np.empty(nk, dtype=np.int64)
        c = 0
        for i in range(nk):
            remap[i] = c
            if keep[i]:
                c += 1
        size = c
        cnt = 0
        for e in range(K_rows.size):
            if keep[K_rows[e]] and keep[K_cols[e]]:
                cnt += 1
        data = np.empty(cnt)
        indices = np.empty(cnt, dtype=np.int32)
        indptr = np.zeros(size + 1, dtype=np.int32)
        t = 0
        for e in range(K_rows.size):
            r, col = K_rows[e], K_cols[e]
            if keep[r] and keep[col]:
                data[t] = vals[K_src[e]]
                indices[t] = remap[r]
                indptr[remap[col] + 1] += 1
                t += 1
        for j in range(size):
            indptr[j + 1] += indptr[j]
        return data, indices, indptr

    HAVE_NUMBA = True
except Exception:  # pragma: no cover - numba missing or broken: the numpy twin is used
    HAVE_NUMBA = False


def _identify_numpy(Az: Array, y: Array, lo: Array, hi: Array) -> tuple[Array, Array, float]:
    """Active set read from a primal-dual point: ``(low, up, 1 + ‖y‖∞)``.

    A row is active at its lower bound when it is an equality, has a multiplier
    ``y < −1e-7 (1 + ‖y‖∞)``, or lies at the bound (relative ``1e-6``) with ``y < 0``;
    likewise at its upper bound with ``y > 0``.
    """
    ymax = 1.0 + np.abs(y).max(initial=0.0)
    ytol = 1e-7 * ymax
    ptol = 1e-6 * (1.0 + np.abs(Az))
    eq = lo == hi
    with np.errstate(invalid="ignore"):
        low = eq | (y < -ytol) | ((np.abs(Az - lo) < ptol) & (y < 0))
        up = ~eq & ((y > ytol) | ((np.abs(Az - hi) < ptol) & (y > 0)))
    return low, up, float(ymax)


def _as_update_numpy(Azr: Array, yr: Array, lo: Array, hi: Array, low: Array, up: Array,
                     ymax: float) -> bool:
    """Certify the equality-constrained solution or update ``low, up`` in place.

    Returns True when ``Azr`` is feasible (relative ``1e-9``) and every multiplier has the
    right sign (``1e-9 ymax``): the QP's optimality certificate. Otherwise the rows with a
    wrong-signed multiplier leave and the violated rows enter (primal-dual active-set step).
    """
    eq = lo == hi
    tol = 1e-9 * (1.0 + np.abs(Azr))
    with np.errstate(invalid="ignore"):
        viol_lo = Azr < lo - tol
        viol_hi = Azr > hi + tol
    wrong_lo = low & ~eq & (yr > 1e-9 * ymax)
    wrong_up = up & (yr < -1e-9 * ymax)
    if not (viol_lo.any() or viol_hi.any() or wrong_lo.any() or wrong_up.any()):
        return True
    new_low = (low & ~wrong_lo) | (viol_lo & ~up)
    up[:] = (up & ~wrong_up) | (viol_hi & ~new_low)
    low[:] = new_low
    return False


def _kkt_select_numpy(K_rows: Array, K_cols: Array, K_src: Array, vals: Array, keep: Array
                      ) -> tuple[Array, Array, Array]:
    """CSC arrays ``(data, indices, indptr)`` of the rows and columns ``keep`` of the KKT."""
    remap = np.cumsum(keep) - 1
    sel = keep[K_rows] & keep[K_cols]
    data = vals[K_src[sel]]
    counts = np.bincount(K_cols[sel], minlength=keep.size)[keep]
    indptr = np.zeros(counts.size + 1, dtype=np.int32)
    np.cumsum(counts, out=indptr[1:])
    return data, remap[K_rows[sel]].astype(np.int32), indptr


if HAVE_NUMBA:  # pragma: no cover - the choice depends on the installation
    _identify, _as_update, _kkt_select = _identify_nb, _as_update_nb, _kkt_select_nb
else:  # pragma: no cover
    _identify, _as_update, _kkt_select = _identify_numpy, _as_update_numpy, _kkt_select_numpy


# ---------------------------------------------------------------------------- the scheme


_HESSIANS = ("exact", "gauss-newton")
_QP_METHODS = ("active-set", "osqp")

_OSQP_DEFAULTS = {
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "polishing": True,
    "polish_refine_iter": 5,
    "max_iter": 4000,
    "verbose": False,
    "warm_starting": True,
    "check_termination": 5,
}

#: Settings of the loose OSQP solve of ``qp_method="active-set"``: its only job is to find
#: the active set, which the exact equality-constrained solve then certifies. A fixed
#: ``adaptive_rho_interval`` makes the iteration count deterministic (OSQP's default times
#: the setup to choose it).
_OSQP_SCREEN = {
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "polishing": False,
    "max_iter": 4000,
    "verbose": False,
    "warm_starting": True,
    "check_termination": 10,
    "adaptive_rho_interval": 25,
}


class NonlinearMPC:
    """Parametric ENMPC scheme Vθ, Qθ, πθ for a nonlinear model, solved by SQP with OSQP.

    Parameters
    ----------
    model : DiscreteModel
        Nominal discrete-time model ``f`` (e.g. :class:`lqmpc.evaporator.Evaporator`).
    horizon : int
        Prediction horizon ``N ≥ 1``.
    gamma : float
        Discount in ``(0, 1]``.
    u_lb, u_ub : array_like
        Hard input bounds (finite).
    w : float or array_like
        ℓ1 slack weight of the stage state bounds (the paper's ``w = 1``).
    w_f : float or array_like, optional
        Terminal slack weight (default ``w``).
    hessian : {"exact", "gauss-newton"}
        Lagrangian Hessian of the QPs (see the module notes).
    tol : float
        KKT tolerance of the SQP (scaled; see :attr:`NMPCSolution.kkt_residual`).
    max_iter : int
        SQP iteration limit.
    u_guess : array_like, optional
        Input of the cold-start guess (default: the midpoint of the input bounds); the
        states of the cold guess are simulated from ``s`` with it.
    osqp_options : dict, optional
        OSQP settings overriding the defaults (``eps_abs = eps_rel = 1e-9``, polishing) of the
        tight OSQP solve.
    qp_method : {"active-set", "osqp"}
        How each SQP subproblem is solved. ``"osqp"``: OSQP with ``osqp_options``, its
        solution refined on its active set. ``"active-set"`` (default, same results, several
        times faster): primal-dual active-set iterations on the equality-constrained QP,
        started from the active set of the current SQP iterate (the warm start of the
        previous time step); if they do not certify an optimum within
        ``active_set_iter`` solves, a loose OSQP solve (tolerance 1e-6) supplies the active
        set, and only if that fails too the tight OSQP solve of ``"osqp"`` is used. Every
        accepted QP solution is an exact KKT point of the QP on its active set, primal and
        dual feasible; the SQP's own convergence test is unchanged.
    active_set_iter : int
        Most equality-constrained solves per active-set attempt.

    Attributes
    ----------
    qp_paths : dict of str to int
        How the SQP subproblems of this scheme were solved so far: ``"active_set"`` (from
        the SQP iterate's active set), ``"screen"`` (from the loose OSQP solve's active
        set), ``"osqp"`` (the tight OSQP solve, refined or not) and ``"failed"``. A
        diagnostic; the counts are never reset by the scheme.

    Examples
    --------
    >>> from lqmpc.evaporator import Evaporator, initial_theta
    >>> tune = initial_theta(gamma=0.99)
    >>> mpc = NonlinearMPC(Evaporator(), 10, gamma=0.99, u_lb=[100, 100], u_ub=[400, 400])
    >>> sol = mpc.value([25.0, 49.7], tune.theta)
    >>> sol.success, sol.status
    (True, 'optimal')
    """

    def __init__(
        self,
        model: DiscreteModel,
        horizon: int,
        *,
        gamma: float = 1.0,
        u_lb: ArrayLike,
        u_ub: ArrayLike,
        w: ArrayLike | float = 1.0,
        w_f: ArrayLike | float | None = None,
        hessian: str = "exact",
        tol: float = 1e-9,
        max_iter: int = 50,
        u_guess: ArrayLike | None = None,
        osqp_options: dict | None = None,
        qp_method: str = "active-set",
        active_set_iter: int = 8,
    ) -> None:
        try:
            import osqp
        except ImportError as exc:  # pragma: no cover
            raise MissingDependencyError("NonlinearMPC needs `pip install osqp`") from exc
        self._osqp = osqp
        for name in ("nx", "nu"):
            if not hasattr(model, name):
                raise ParameterError(f"model must have an attribute {name!r} (DiscreteModel)")
        self.model = model
        self.nx, self.nu = int(model.nx), int(model.nu)
        if int(horizon) != horizon or horizon < 1:
            raise ParameterError(f"horizon must be a positive integer; got {horizon!r}")
        self.horizon = N = int(horizon)
        self.gamma = check_gamma(gamma)
        self.u_lb = as_vector(u_lb, "u_lb", self.nu, context=f"(nu={self.nu})")
        self.u_ub = as_vector(u_ub, "u_ub", self.nu, context=f"(nu={self.nu})")
        if np.any(self.u_lb > self.u_ub):
            raise ParameterError("u_lb must be ≤ u_ub elementwise")

        def weight(v, name):
            arr = np.asarray(v, dtype=float)
            if arr.ndim == 0:
                arr = np.full(self.nx, float(arr))
            arr = as_vector(arr, name, self.nx, context=f"(nx={self.nx})")
            if np.any(arr < 0):
                raise ParameterError(f"{name} must be ≥ 0")
            return arr

        self.w = weight(w, "w")
        self.w_f = self.w.copy() if w_f is None else weight(w_f, "w_f")
        self.hessian = check_choice(hessian, "hessian", _HESSIANS)
        self.tol = as_scalar(tol, "tol")
        if self.tol <= 0:
            raise ParameterError(f"tol must be positive; got {self.tol}")
        if int(max_iter) != max_iter or max_iter < 1:
            raise ParameterError(f"max_iter must be a positive integer; got {max_iter!r}")
        self.max_iter = int(max_iter)
        ug = 0.5 * (self.u_lb + self.u_ub) if u_guess is None else u_guess
        self.u_guess = np.clip(as_vector(ug, "u_guess", self.nu), self.u_lb, self.u_ub)
        self.osqp_settings = dict(_OSQP_DEFAULTS)
        if osqp_options:
            self.osqp_settings.update(osqp_options)
        self.qp_method = check_choice(qp_method, "qp_method", _QP_METHODS)
        if int(active_set_iter) != active_set_iter or active_set_iter < 1:
            raise ParameterError(
                f"active_set_iter must be a positive integer; got {active_set_iter!r}")
        self.active_set_iter = int(active_set_iter)
        self.qp = _SparseNLPQP(self.nx, self.nu, N)
        self.gpow = self.gamma ** np.arange(N + 1)
        wk = np.tile(self.w, (N + 1, 1)) * self.gpow[:, None]
        wk[N] = self.gpow[N] * self.w_f
        self._wk = wk  # discounted slack weights per stage (N+1, nx)
        self._init_structures()
        self._solver = None
        self._solver_screen = None
        self._theta_cache: dict[str, Any] | None = None
        self._last: _Guess | None = None
        self._last_s: Array | None = None
        self.qp_paths = {"active_set": 0, "screen": 0, "osqp": 0, "failed": 0}

    # ------------------------------------------------------------------ θ helpers
    def default_theta(self, **fields: ArrayLike) -> NMPCTheta:
        """Return an :class:`NMPCTheta` for this scheme (zeros except the given fields)."""
        return NMPCTheta.create(self.nx, self.nu, **fields)

    def _check_theta(self, theta: NMPCTheta) -> NMPCTheta:
        if not isinstance(theta, NMPCTheta):
            raise ParameterError(f"theta must be an NMPCTheta; got {type(theta).__name__}")
        if theta.nx != self.nx or theta.nu != self.nu:
            raise DimensionError(
                f"theta has nx={theta.nx}, nu={theta.nu}; this scheme has nx={self.nx}, "
                f"nu={self.nu}"
            )
        return theta

    # ------------------------------------------------------------------ evaluation
    def objective(
        self, s: ArrayLike, theta: NMPCTheta, x: ArrayLike, u: ArrayLike,
        sigma: ArrayLike | None = None,
    ) -> float:
        """Cost ``eq:param_nmpc:cost`` of a trajectory (``x[0]`` is replaced by ``s``).

        ``sigma`` (shape ``(N+1, nx)``) defaults to the smallest feasible slacks
        ``max(0, x_l − x, x − x_u)``; ``sigma[0]`` is always the closed-form stage-0 slack.
        """
        s_arr = as_vector(s, "s", self.nx)
        X = np.array(as_matrix(x, "x", (self.horizon + 1, self.nx)))
        X[0] = s_arr
        U = as_matrix(u, "u", (self.horizon, self.nu))
        if sigma is None:
            sig = self._min_slack(theta, X)
        else:
            sig = np.array(as_matrix(sigma, "sigma", (self.horizon + 1, self.nx)))
            sig[0] = self._min_slack(theta, X[:1])[0]
        return self._objective(s_arr, theta, X, U, sig)

    def _min_slack(self, theta: NMPCTheta, X: Array) -> Array:
        v = theta.values
        with np.errstate(invalid="ignore"):
            return np.maximum(0.0, np.maximum(v["x_l"] - X, X - v["x_u"]))

    def _objective(self, s, theta, X, U, sig) -> float:
        v = theta.values
        N, g = self.horizon, self.gpow
        Z = np.hstack([X[:N], U])
        stage = 0.5 * np.einsum("ki,ij,kj->k", Z, v["H_l"], Z) + Z @ v["h_l"] + v["c_l"]
        xN = X[N]
        term = 0.5 * xN @ v["H_Vf"] @ xN + v["h_Vf"] @ xN + v["c_Vf"]
        lam = 0.5 * s @ v["H_lam"] @ s + v["h_lam"] @ s + v["c_lam"]
        return float(lam + g[:N] @ stage + g[N] * term + np.sum(self._wk * sig))

    def _gradient_z(self, s, theta, X, U) -> Array:
        """∇_z J in the QP layout (slack part: discounted weights)."""
        v = theta.values
        N, nx, g = self.horizon, self.nx, self.gpow
        Z = np.hstack([X[:N], U])
        G = g[:N, None] * (Z @ v["H_l"] + v["h_l"])
        gx = np.empty((N, nx))
        gx[: N - 1] = G[1:, :nx]
        gx[N - 1] = g[N] * (v["H_Vf"] @ X[N] + v["h_Vf"])
        return np.concatenate([G[:, nx:].ravel(), self._wk[1:].ravel(), gx.ravel()])

    # ------------------------------------------------------------------ public API
    def value(
        self, s: ArrayLike, theta: NMPCTheta, *, warm: bool = True,
        guess: NMPCSolution | None = None,
    ) -> NMPCSolution:
        """Solve Vθ(s) (``eq:param_nmpc:valuefunction``).

        Parameters
        ----------
        s : array_like
            Current state.
        theta : NMPCTheta
            Parameters.
        warm : bool
            Start from the previous solve of this scheme, shifted by one stage when ``s`` is
            closer to its predicted ``x_1`` than to its ``x_0`` (the next time step), and
            retry from a cold guess if that fails. ``False`` always starts cold.
        guess : NMPCSolution, optional
            Start from this solution (unshifted) instead.
        """
        return self._solve("V", s, None, theta, warm, guess)

    def action_value(
        self, s: ArrayLike, a: ArrayLike, theta: NMPCTheta, *, warm: bool = True,
        guess: NMPCSolution | None = None,
    ) -> NMPCSolution:
        """Solve Qθ(s, a) (``eq:param_nmpc`` with ``u_0 = a``); see :meth:`value`.

        An ``a`` outside the hard input bounds gives ``status="infeasible"``.
        """
        a_arr = as_vector(a, "a", self.nu, context=f"(nu={self.nu})")
        return self._solve("Q", s, a_arr, theta, warm, guess)

    def policy(self, s: ArrayLike, theta: NMPCTheta) -> Array:
        """πθ(s) = u0⋆; raises :class:`SolverError` when the solve fails."""
        sol = self.value(s, theta)
        if not sol.success:
            raise SolverError(f"Vθ(s) solve failed with status {sol.status!r}: {sol.message}")
        return sol.u0.copy()

    def reset_warm_start(self) -> None:
        """Forget the stored warm start (the next solve starts cold)."""
        self._last = None
        self._last_s = None

    # ------------------------------------------------------------------ guesses
    def _cold_guess(self, s: Array, a: Array | None) -> _Guess:
        N = self.horizon
        U = np.tile(self.u_guess, (N, 1))
        if a is not None:
            U[0] = a
        X = np.empty((N + 1, self.nx))
        X[0] = s
        for k in range(N):
            X[k + 1] = self.model.step(X[k], U[k])
        if not np.all(np.isfinite(X)):
            X[1:] = s
        return _Guess(X, U, np.zeros(self.qp.m))

    def _shift(self, g: _Guess) -> _Guess:
        qp, N, nx, nu = self.qp, self.horizon, self.nx, self.nu
        X = np.vstack([g.x[1:], g.x[-1:]])
        U = np.vstack([g.u[1:], g.u[-1:]])
        xN = self.model.step(g.x[N], g.u[N - 1])
        if np.all(np.isfinite(xN)):
            X[N] = xN
        y = g.y.copy()
        gi = 1.0 / self.gamma

        def shift_block(start, width):
            blk = g.y[start : start + N * width].reshape(N, width)
            y[start : start + N * width] = (gi * np.vstack([blk[1:], blk[-1:]])).ravel()

        shift_block(0, nu)
        shift_block(qp.n_u, nx)
        for r0 in (qp.r_dyn, qp.r_lo, qp.r_up):
            shift_block(r0, nx)
        return _Guess(X, U, y)

    def _initial(self, s, a, warm, guess) -> tuple[_Guess, str]:
        if guess is not None:
            if not isinstance(guess, NMPCSolution) or guess.x.shape != (self.horizon + 1, self.nx):
                raise ParameterError("guess must be an NMPCSolution of this scheme")
            y = np.zeros(self.qp.m) if guess._y is None else guess._y
            g, how = _Guess(guess.x.copy(), guess.u.copy(), y.copy()), "guess"
        elif warm and self._last is not None:
            last = self._last
            d0 = np.linalg.norm(s - last.x[0])
            d1 = np.linalg.norm(s - last.x[1])
            if d1 < d0:
                g, how = self._shift(last), "shifted"
            else:
                g, how = _Guess(last.x.copy(), last.u.copy(), last.y.copy()), "previous"
        else:
            return self._cold_guess(s, a), "cold"
        U = np.clip(g.u, self.u_lb, self.u_ub)
        if a is not None:
            U[0] = a
        X = g.x.copy()
        X[0] = s
        return _Guess(X, U, g.y), how

    # ------------------------------------------------------------------ solve
    def _solve(self, kind, s, a, theta, warm, guess) -> NMPCSolution:
        t0 = time.perf_counter()
        s_arr = as_vector(s, "s", self.nx, context=f"(nx={self.nx})")
        theta = self._check_theta(theta)
        if a is not None and (np.any(a < self.u_lb - 1e-12) or np.any(a > self.u_ub + 1e-12)):
            return self._failed(kind, s_arr, a, theta, "infeasible", t0,
                                "a lies outside the hard input bounds")
        init, how = self._initial(s_arr, a, warm, guess)
        sol = self._sqp(kind, s_arr, a, theta, init, t0)
        if not sol.success and how != "cold":
            retry = self._sqp(kind, s_arr, a, theta, self._cold_guess(s_arr, a), t0)
            if retry.success:
                sol = retry
        return sol

    def _failed(self, kind, s, a, theta, status, t0, message) -> NMPCSolution:
        N, nx, nu = self.horizon, self.nx, self.nu
        nan = np.full(nu, np.nan)
        z = np.zeros
        return NMPCSolution(
            kind, s, a, theta, float("nan"), nan, np.vstack([s, np.full((N, nx), np.nan)]),
            np.full((N, nu), np.nan), z((N + 1, nx)), z((N, nx)), z((N + 1, nx)),
            z((N + 1, nx)), z((N, nu)), z((N, nu)), z(nu), z((N + 1, nx)), status, False, 0, 0,
            time.perf_counter() - t0, float("inf"), 0, message,
        )

    def _theta_data(self, theta: NMPCTheta) -> dict[str, Array]:
        """Return the QP numbers that depend on θ only (cached for the last θ seen)."""
        cache = self._theta_cache
        if cache is not None and cache["theta"] is theta:
            return cache
        v = theta.values
        N, nx, g = self.horizon, self.nx, self.gpow
        Hl = v["H_l"]
        HN, _ = _psd_project(g[N] * v["H_Vf"], 0.0)
        qu = g[:N, None] * v["h_l"][nx:]
        qx = np.empty((N, nx))
        qx[: N - 1] = g[1:N, None] * v["h_l"][:nx]
        qx[N - 1] = g[N] * v["h_Vf"]
        cache = {
            "theta": theta,
            "Hs": g[:N, None, None] * Hl,
            "HN": HN,
            "dHN": HN - g[N] * v["H_Vf"],
            "qu": qu,
            "qx": qx,
            "xl": np.tile(v["x_l"], N),
            "xu": np.tile(v["x_u"], N),
        }
        self._theta_cache = cache
        return cache

    def _qp_data(self, s, theta, X, U, y, a):
        """Linearise at (X, U), build the QP numbers; return a dict."""
        v = theta.values
        qp, N, nx, nu = self.qp, self.horizon, self.nx, self.nu
        td = self._theta_data(theta)
        Hl = v["H_l"]
        chi = -y[qp.r_dyn : qp.r_dyn + N * nx].reshape(N, nx)
        Hm = None
        if self.hessian == "exact" and np.any(chi != 0.0):
            if hasattr(self.model, "linearize_hessian"):  # one call for both (optional API)
                F, A, B, Hm = self.model.linearize_hessian(X[:N], U, chi)
            else:
                F, A, B = self.model.linearize(X[:N], U)
                Hm = self.model.hessian_vector(X[:N], U, chi)
        else:
            F, A, B = self.model.linearize(X[:N], U)
        F = np.asarray(F, dtype=float) + v["c_f"]
        A = np.asarray(A, dtype=float)
        B = np.asarray(B, dtype=float)
        HN, dHN = td["HN"], td["dHN"]
        if Hm is None:
            # no model curvature: the blocks are γᵏ H_l (θ keeps H_l ≻ 0 in practice)
            Hs = td["Hs"].copy()
        else:
            Hs = td["Hs"] + np.asarray(Hm, dtype=float)
        # convexify: stage 0 only through its input block, the others as a whole
        Hs[0][nx:, nx:], _ = _psd_project(Hs[0][nx:, nx:], 0.0)
        if N > 1:
            Hs[1:], _ = _psd_project(Hs[1:], 0.0)
        dH = Hs - td["Hs"]
        # linear term q = q_J − ΔH z̄
        qu = td["qu"].copy()
        qu[0] += Hl[nx:, :nx] @ s
        qx = td["qx"].copy()
        qu -= np.einsum("kij,kj->ki", dH[:, nx:, nx:], U)
        if N > 1:
            Z = np.concatenate([X[1:N], U[1:]], axis=1)
            qu[1:] -= np.einsum("kij,kj->ki", dH[1:, nx:, :nx], X[1:N])
            qx[: N - 1] -= np.einsum("kij,kj->ki", dH[1:, :nx, :], Z)
        qx[N - 1] -= dHN @ X[N]
        q = np.concatenate([qu.ravel(), self._q_slack, qx.ravel()])
        # rows
        c = F - np.einsum("kij,kj->ki", A, X[:N]) - np.einsum("kij,kj->ki", B, U)
        c[0] = F[0] - B[0] @ U[0]
        c = c.ravel()
        lbu, ubu = self._lbu, self._ubu
        if a is not None:
            lbu = lbu.copy()
            ubu = ubu.copy()
            lbu[:nu] = a
            ubu[:nu] = a
        lo = np.concatenate([lbu, self._zeros_s, c, td["xl"], -self._inf_s])
        hi = np.concatenate([ubu, self._inf_s, c, self._inf_s, td["xu"]])
        Pdata = qp.P_values(Hs, HN)
        Adata = qp.A_values(A, B)
        return {"F": F, "A": A, "B": B, "q": q, "lo": lo, "hi": hi, "P": Pdata, "Ax": Adata}

    def _init_structures(self) -> None:
        """Build the fixed patterns once: the QP matrices and the full KKT matrix."""
        qp, N, nx = self.qp, self.horizon, self.nx
        self._P = qp.P_pattern.copy()
        self._P.data = self._P.data.astype(float)
        self._Am = qp.A_pattern.copy()
        self._Am.data = self._Am.data.astype(float)
        self._ineq_rows = np.r_[0 : qp.r_dyn, qp.r_lo : qp.m]
        j = np.arange(N * nx)
        self._slack_rows = (qp.n_u + j, qp.r_lo + j, qp.r_up + j)
        self._ineq_mask = np.zeros(qp.m, dtype=np.bool_)
        self._ineq_mask[self._ineq_rows] = True
        # bounds that do not depend on θ or the linearisation
        self._lbu = np.tile(self.u_lb, N)
        self._ubu = np.tile(self.u_ub, N)
        self._zeros_s = np.zeros(N * nx)
        self._inf_s = np.full(N * nx, np.inf)
        self._q_slack = self._wk[1:].ravel()
        # full KKT matrix [[P, Aᵀ], [A, 0]] of size n + m; values from [P data, A data]
        pr, pc = qp.P_rc
        ar, ac = qp.A_rc
        n, m = qp.n, qp.m
        nP = pr.size
        off = np.flatnonzero(pr != pc)
        rows = np.concatenate([pr, pc[off], n + ar, ac])
        cols = np.concatenate([pc, pr[off], ac, n + ar])
        src = np.concatenate([np.arange(nP), off, nP + np.arange(ar.size),
                              nP + np.arange(ar.size)])
        K, ksrc = _pattern(rows, cols, src, (n + m, n + m))
        # the full symmetric P and Aᵀ (CSC), for the matrix-vector products of the KKT test
        self._Pfull, self._Pfull_src = _pattern(
            np.concatenate([pr, pc[off]]), np.concatenate([pc, pr[off]]),
            np.concatenate([np.arange(nP), off]), (n, n))
        self._Pfull.data = self._Pfull.data.astype(float)
        self._AT, self._AT_src = _pattern(ac, ar, np.arange(ar.size), (n, m))
        self._AT.data = self._AT.data.astype(float)
        self._K_rows = K.indices.astype(np.int64)
        self._K_cols = np.repeat(np.arange(n + m), np.diff(K.indptr))
        self._K_src = ksrc

    def _matrices(self, d):
        """Return the QP's ``P`` (upper triangle) and constraint matrix with ``d``'s numbers.

        The two matrices are kept by the scheme and refilled in place (fixed pattern), so
        they are valid until the next call.
        """
        self._P.data[:] = d["P"]
        self._Am.data[:] = d["Ax"]
        self._Pfull.data[:] = d["P"][self._Pfull_src]
        self._AT.data[:] = d["Ax"][self._AT_src]
        return self._P, self._Am

    def _kkt(self, X, z, y, d) -> tuple[float, float, float, int]:
        """Scaled KKT residual of the NLP at (z, y) with the linearisation ``d`` at z.

        Returns ``(residual, stationarity, dynamics defect, weakly active count)``; the
        compiled kernel :func:`_kkt_nb` when numba is present, else :meth:`_kkt_numpy`.
        """
        if not HAVE_NUMBA:
            return self._kkt_numpy(X, z, y, d)
        self._matrices(d)
        Pf, AT, Am = self._Pfull, self._AT, self._Am
        res, r_stat, r_dyn, n_weak = _kkt_nb(
            Pf.indptr, Pf.indices, Pf.data, AT.indptr, AT.indices, AT.data,
            Am.indptr, Am.indices, Am.data, z, y, d["q"], d["lo"], d["hi"], d["F"], X,
            self._ineq_mask)
        return float(res), float(r_stat), float(r_dyn), int(n_weak)

    def _kkt_numpy(self, X, z, y, d) -> tuple[float, float, float, int]:
        """Evaluate :meth:`_kkt` with numpy (twin of the compiled kernel)."""
        _, Am = self._matrices(d)
        grad = self._Pfull @ z + d["q"]  # = ∇J(z): the curvature cancels at z = z̄
        stat = grad + self._AT @ y
        scale_d = 1.0 + max(np.abs(grad).max(initial=0.0), np.abs(y).max(initial=0.0))
        r_stat = float(np.abs(stat).max(initial=0.0)) / scale_d
        defect = d["F"] - X[1:]
        r_dyn = float(np.abs(defect).max()) / (1.0 + float(np.abs(X).max()))
        Az = Am @ z
        lo, hi = d["lo"], d["hi"]
        rows = self._ineq_rows
        Azr, lr, hr, yr = Az[rows], lo[rows], hi[rows], y[rows]
        sc = 1.0 + np.abs(Azr)
        with np.errstate(invalid="ignore"):
            r_feas = max(float(np.max((lr - Azr) / sc, initial=0.0)),
                         float(np.max((Azr - hr) / sc, initial=0.0)))
            gap_lo = np.where(yr < 0, -yr * np.minimum(np.abs(Azr - lr), 1e6), 0.0)
            gap_hi = np.where(yr > 0, yr * np.minimum(np.abs(hr - Azr), 1e6), 0.0)
            # a nonzero multiplier on an unbounded side is a dual-sign violation
            bad = np.where((yr < 0) & ~np.isfinite(lr), -yr, 0.0) + np.where(
                (yr > 0) & ~np.isfinite(hr), yr, 0.0)
        r_comp = max(float(gap_lo.max(initial=0.0)), float(gap_hi.max(initial=0.0)),
                     float(bad.max(initial=0.0))) / scale_d
        res = max(r_stat, r_dyn, r_feas, r_comp)
        # weakly active inequalities
        ytol = 1e-7 * scale_d
        with np.errstate(invalid="ignore"):
            at = (np.abs(Azr - lr) <= 1e-7 * sc) | (np.abs(Azr - hr) <= 1e-7 * sc)
        eq = lr == hr
        n_weak = int(np.count_nonzero(at & ~eq & (np.abs(yr) <= ytol)))
        return res, r_stat, r_dyn, n_weak

    def _osqp_solve(self, d, z0, y0, screen: bool) -> tuple[Array, Array, str, int]:
        """One OSQP solve (the loose screening solver or the tight one), warm-started."""
        attr = "_solver_screen" if screen else "_solver"
        solver = getattr(self, attr)
        if solver is None:
            P, Am = self._matrices(d)
            solver = self._osqp.OSQP()
            settings = _OSQP_SCREEN if screen else self.osqp_settings
            solver.setup(P, d["q"], Am, d["lo"], d["hi"], **settings)
            setattr(self, attr, solver)
        else:
            solver.update(q=d["q"], l=d["lo"], u=d["hi"], Px=d["P"], Ax=d["Ax"])
        solver.warm_start(x=z0, y=y0)
        res = solver.solve(raise_error=False)
        st = str(res.info.status).lower()
        z = np.array(res.x, dtype=float)
        y = np.array(res.y, dtype=float)
        nit = int(res.info.iter)
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(y))):
            return z, y, "nonfinite", nit
        return z, y, st, nit

    def _qp_solve(self, d, z0, y0) -> tuple[Array, Array, str, int]:
        """Solve the SQP subproblem; returns ``(z, y, status, iterations)``.

        ``iterations`` counts OSQP iterations plus equality-constrained (active-set) solves.
        """
        nit = 0
        paths = self.qp_paths
        if self.qp_method == "active-set":
            ref = self._refine(d, z0, y0, self.active_set_iter)
            if ref is not None:
                paths["active_set"] += 1
                return ref[0], ref[1], "solved", ref[2]
            nit += self.active_set_iter
            z, y, st, n_os = self._osqp_solve(d, z0, y0, screen=True)
            nit += n_os
            if st != "nonfinite":
                ref = self._refine(d, z, y, self.active_set_iter)
                if ref is not None:
                    paths["screen"] += 1
                    return ref[0], ref[1], "solved", nit + ref[2]
                nit += self.active_set_iter
        z, y, st, n_os = self._osqp_solve(d, z0, y0, screen=False)
        nit += n_os
        if st == "nonfinite":
            paths["failed"] += 1
            return z, y, st, nit
        ref = self._refine(d, z, y, 1)
        if ref is not None:
            # the refined point satisfies the QP's KKT conditions exactly on its active set and
            # is primal and dual feasible: a certificate of optimality, whatever OSQP's status
            paths["osqp"] += 1
            return ref[0], ref[1], "solved", nit + ref[2]
        if st != "solved":
            paths["failed"] += 1
            return z, y, st, nit
        paths["osqp"] += 1
        return z, y, "solved", nit

    def _kkt_matrix(self, d, rows: Array, P_data: Array | None = None) -> sp.csc_matrix:
        """``[[P, A_aᵀ], [A_a, 0]]`` (CSC) for the active ``rows``, assembled from the patterns."""
        qp = self.qp
        n = qp.n
        pv = d["P"] if P_data is None else P_data
        keep = np.zeros(n + qp.m, dtype=bool)
        keep[:n] = True
        keep[n + rows] = True
        data, indices, indptr = _kkt_select(self._K_rows, self._K_cols, self._K_src,
                                            np.concatenate([pv, d["Ax"]]), keep)
        size = n + rows.size
        return sp.csc_matrix((data, indices, indptr), shape=(size, size))

    def _resolve_determined_slacks(self, d, low: Array, up: Array) -> None:
        r"""Keep one row per slack of a state that the active input rows determine.

        When every input ``u_0..u_{k-1}`` lies on an active row (always ``u_0`` for Qθ,
        whose embedding ``u_0 = a`` is the equality ``lo = hi = a`` of its bound rows), the
        dynamics rows fix the state: ``x_1 = c_0 + B_0 u_0`` and
        ``x_{j+1} = c_j + A_j x_j + B_j u_j``. Of the three rows of one slack, ``σ ≥ 0``,
        ``x + σ ≥ x_l`` and ``x − σ ≤ x_u`` (the slack is in no other row), any two active
        ones are then linearly dependent with the input and dynamics rows: the KKT matrix is
        singular and the split of the slack weight ``γᵏ w_i = μ_σ + μ_lb + μ_ub`` is not
        unique. Such a pair (or triple) is replaced by the single row that the known state
        selects: the ``x_l`` row when ``x < x_l`` (``σ > 0``, ``μ_lb = γᵏ w_i``), the ``x_u``
        row when ``x > x_u``, else ``σ ≥ 0`` (``μ_lb = μ_ub = 0``), each by more than half
        the certificate's feasibility tolerance ``1e-9 (1 + |x|)``. That is the exact
        solution of the component, so the active-set step keeps it. A single active row is
        left to the certificate. Updates ``low, up`` in place.
        """
        qp, N, nx, nu = self.qp, self.horizon, self.nx, self.nu
        lo, hi = d["lo"], d["hi"]
        A, B = d["A"], d["B"]
        sr, lr_, ur = self._slack_rows
        x = None
        for k in range(N):
            iu = slice(qp.iu(k), qp.iu(k) + nu)
            lu, uu = low[iu], up[iu]
            if not np.all(lu | uu):
                return
            u = np.where(lu, lo[iu], hi[iu])
            c = lo[qp.r_dyn + k * nx : qp.r_dyn + (k + 1) * nx]
            x = c + B[k] @ u if k == 0 else c + A[k] @ x + B[k] @ u
            j = slice(k * nx, (k + 1) * nx)
            rs, rl, ru = sr[j], lr_[j], ur[j]
            n_act = (low[rs] | up[rs]).astype(int) + low[rl] + up[ru]
            conflict = n_act >= 2
            if not conflict.any():
                continue
            tol = 0.5e-9 * (1.0 + np.abs(x))
            with np.errstate(invalid="ignore"):
                pick_l = x < lo[rl] - tol
                pick_u = ~pick_l & (x > hi[ru] + tol)
            pick_s = ~(pick_l | pick_u)
            for rows_, pick, side in ((rs, pick_s, low), (rl, pick_l, low), (ru, pick_u, up)):
                r = rows_[conflict]
                low[r] = False
                up[r] = False
                side[r] = pick[conflict]

    def _refine(self, d, z, y, max_solves: int) -> tuple[Array, Array, int] | None:
        """Primal-dual active-set iterations on the QP, from the active set of ``(z, y)``.

        The first active set is read from ``(z, y)`` (rows with a multiplier of the right
        sign, or at their bound with a right-signed multiplier); each iteration solves the
        equality-constrained QP on it exactly (sparse LU of the KKT matrix) and stops when
        the solution is primal feasible with multipliers of the right sign, a certificate of
        optimality for the convex QP. Otherwise the rows with a wrong-signed multiplier
        leave, the violated rows enter (the primal-dual active-set update) and it solves
        again, at most ``max_solves`` times. Returns ``(z, y, solves)`` or None.
        """
        _, Am = self._matrices(d)
        lo, hi = d["lo"], d["hi"]
        low, up, ymax = _identify(Am @ z, y, lo, hi)
        if self.qp_method == "active-set":  # a wrong-signed dual on an infinite side: inactive
            low &= lo > -np.inf
            up &= hi < np.inf
        n = self.qp.n
        rhs_q = -d["q"]
        sr, lr_, ur = self._slack_rows
        for it in range(1, max_solves + 1):
            if self.qp_method == "active-set":
                # a slack in no active row has no curvature and no constraint (singular KKT):
                # fix it at its bound σ = 0; the active-set step frees it when that is wrong
                act = low | up
                free = ~(act[sr] | act[lr_] | act[ur])
                low[sr[free]] = True
                self._resolve_determined_slacks(d, low, up)
            rows = np.flatnonzero(low | up)
            b = np.where(low, lo, hi)[rows]
            if not np.all(np.isfinite(b)):
                return None
            K = self._kkt_matrix(d, rows)
            try:
                sol = spla.splu(K).solve(np.concatenate([rhs_q, b]))
            except RuntimeError:
                return None
            if not np.all(np.isfinite(sol)):
                return None
            zr = sol[:n]
            yr = np.zeros_like(y)
            yr[rows] = sol[n:]
            # certified optimal, or the primal-dual active-set update of (low, up)
            if _as_update(Am @ zr, yr, lo, hi, low, up, ymax):
                return zr, yr, it
        return None

    def _merit(self, s, theta, X, U, sig, rho) -> tuple[float, float]:
        v = theta.values
        F = self.model.step(X[:-1], U) + v["c_f"]
        cnorm = float(np.abs(F - X[1:]).sum())
        return self._objective(s, theta, X, U, sig) + rho * cnorm, cnorm

    def _sqp(self, kind, s, a, theta, init: _Guess, t0) -> NMPCSolution:
        qp, N, nx = self.qp, self.horizon, self.nx
        X, U, y = init.x.copy(), init.u.copy(), init.y.copy()
        sig = self._min_slack(theta, X)
        sig[0] = 0.0
        z = qp.pack(X, U, sig)
        rho = 0.0
        qp_iters = 0
        status, message = "max_iter", f"no convergence in {self.max_iter} SQP iterations"
        res = float("inf")
        n_weak = 0
        it = 0
        for it in range(self.max_iter + 1):  # noqa: B007 - `it` is reported
            d = self._qp_data(s, theta, X, U, y, a)
            if not (np.all(np.isfinite(d["P"])) and np.all(np.isfinite(d["Ax"]))
                    and np.all(np.isfinite(d["q"]))):
                status, message = "nonfinite", "the model or its derivatives returned NaN/inf"
                break
            res, _, _, n_weak = self._kkt(X, z, y, d)
            if res <= self.tol:
                status, message = "optimal", ""
                break
            if it == self.max_iter:
                break
            zq, yq, st, nit = self._qp_solve(d, z, y)
            qp_iters += nit
            if st != "solved":
                status, message = "qp_failed", f"OSQP returned {st!r} at SQP iteration {it}"
                break
            dz = zq - z
            ydyn = yq[qp.r_dyn : qp.r_dyn + N * nx]
            rho = max(rho, 1.1 * float(np.abs(ydyn).max(initial=0.0)) + 1e-8)
            phi0, c0 = self._merit(s, theta, X, U, sig, rho)
            grad = self._gradient_z(s, theta, X, U)
            D = float(grad @ dz) - rho * c0
            alpha = 1.0
            accepted = False
            noise = 1e-13 * (1.0 + abs(phi0))
            while alpha >= 1e-8:
                zt = z + alpha * dz
                Xt, Ut, st_ = qp.unpack(zt, s)
                phit, _ = self._merit(s, theta, Xt, Ut, st_, rho)
                if np.isfinite(phit) and (
                    phit <= phi0 + 1e-4 * alpha * min(D, 0.0) or abs(alpha * D) <= noise
                ):
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                status = "line_search_failed"
                message = f"no acceptable step at SQP iteration {it} (D = {D:.3g})"
                break
            z = zt
            y = y + alpha * (yq - y)
            X, U, sig = qp.unpack(z, s)
        X, U, sig = qp.unpack(z, s)
        success = status == "optimal"
        return self._package(kind, s, a, theta, X, U, sig, z, y, status, success, it, qp_iters,
                             t0, res, n_weak, message)

    def _package(self, kind, s, a, theta, X, U, sig, z, y, status, success, it, qp_iters, t0,
                 res, n_weak, message) -> NMPCSolution:
        qp, N, nx, nu = self.qp, self.horizon, self.nx, self.nu
        v = theta.values
        sig = sig.copy()
        sig[0] = self._min_slack(theta, X[:1])[0]
        yb_u = y[: qp.n_u].reshape(N, nu)
        nu_lb = np.maximum(-yb_u, 0.0)
        nu_ub = np.maximum(yb_u, 0.0)
        zeta = np.zeros(nu)
        if kind == "Q":
            zeta = yb_u[0].copy()
            nu_lb[0] = 0.0
            nu_ub[0] = 0.0
        mu_sigma = np.zeros((N + 1, nx))
        mu_sigma[1:] = np.maximum(-y[qp.n_u : qp.n_b].reshape(N, nx), 0.0)
        chi = -y[qp.r_dyn : qp.r_dyn + N * nx].reshape(N, nx)
        mu_lb = np.zeros((N + 1, nx))
        mu_ub = np.zeros((N + 1, nx))
        mu_lb[1:] = np.maximum(-y[qp.r_lo : qp.r_lo + N * nx].reshape(N, nx), 0.0)
        mu_ub[1:] = np.maximum(y[qp.r_up : qp.r_up + N * nx].reshape(N, nx), 0.0)
        # stage 0 (x0 = s): closed form, μ = w where the bound is violated
        with np.errstate(invalid="ignore"):
            mu_lb[0] = np.where(v["x_l"] > s, self._wk[0], 0.0)
            mu_ub[0] = np.where(s > v["x_u"], self._wk[0], 0.0)
            mu_sigma[0] = np.where((v["x_l"] > s) | (s > v["x_u"]), 0.0, self._wk[0])
            n_weak += int(np.count_nonzero((s == v["x_l"]) | (s == v["x_u"])))
        value = self._objective(s, theta, X, U, sig) if success else float("nan")
        u0 = U[0].copy() if success else np.full(nu, np.nan)
        if success:
            self._last = _Guess(X.copy(), U.copy(), y.copy())
        sol = NMPCSolution(
            kind, s.copy(), None if a is None else a.copy(), theta, value, u0, X, U, sig, chi,
            mu_lb, mu_ub, nu_lb, nu_ub, zeta, mu_sigma, status, success, it, qp_iters,
            time.perf_counter() - t0, res, n_weak, message, y.copy(),
        )
        return sol

    # ------------------------------------------------------------------ sensitivities
    def gradient(
        self, solution: NMPCSolution, *, allow_subgradient: bool = False
    ) -> NMPCTheta:
        """``∇θ Vθ(s)`` or ``∇θ Qθ(s, a)`` as ``∇θℒ`` at the primal-dual solution.

        ``eq:NMPCVgradient`` / ``eq:NMPCQgradient``: the partial derivative of the
        Lagrangian w.r.t. θ at the converged solution, e.g. ``∇_{H_l} = ½ Σ_k γᵏ z_k z_kᵀ``,
        ``∇_{c_f} = Σ_k χ_{k+1}``, ``∇_{x_l} = Σ_k μ_lb,k``, ``∇_{x_u} = −Σ_k μ_ub,k``.

        Returns
        -------
        NMPCTheta
            Same ``learnable`` as the solution's θ; ``.flatten()`` is the learning vector.
            (Its ``x_l``/``x_u`` entries are gradients, so the ``x_l ≤ x_u`` check of a θ
            does not apply; it is skipped.)

        Raises
        ------
        DifferentiationError
            The solve failed, or (unless ``allow_subgradient``) a constraint is weakly
            active, so that the value function is not differentiable.
        """
        _check_differentiable(solution, allow_subgradient)
        N, g = self.horizon, self.gpow
        s, X, U = solution.s, solution.x, solution.u
        Z = np.hstack([X[:N], U])
        gZ = g[:N, None] * Z
        grads = {
            "H_lam": 0.5 * np.outer(s, s), "h_lam": s.copy(), "c_lam": np.ones(()),
            "H_Vf": 0.5 * g[N] * np.outer(X[N], X[N]), "h_Vf": g[N] * X[N],
            "c_Vf": np.asarray(g[N]),
            "H_l": 0.5 * (gZ.T @ Z), "h_l": gZ.sum(axis=0), "c_l": np.asarray(g[:N].sum()),
            "c_f": solution.chi.sum(axis=0),
            "x_l": solution.mu_lb.sum(axis=0), "x_u": -solution.mu_ub.sum(axis=0),
        }
        out = object.__new__(NMPCTheta)
        vals = {k: _readonly(v) for k, v in grads.items()}
        object.__setattr__(out, "nx", self.nx)
        object.__setattr__(out, "nu", self.nu)
        object.__setattr__(out, "values", vals)
        object.__setattr__(out, "learnable", solution.theta.learnable)
        return out

    def policy_sensitivity(
        self, solution: NMPCSolution, *, allow_subgradient: bool = False
    ) -> Array:
        r"""∇θ πθ(s), shape ``(theta.n_learnable, nu)`` (``eq:dpolicy_dtheta``).

        Differentiates the KKT conditions of Vθ(s) on the strongly active set at the
        converged primal-dual solution, ``K [dz; dy] = −[∂θ ∇_z ℒ; ∂θ (A_a z − b_a)]``, with the
        *exact* Lagrangian Hessian (``γᵏ H_l + ∇²(χᵀf)``, not convexified) and returns the rows
        ``∂u0/∂θ`` for the learnable entries (a symmetric entry ``H[i, j]`` is the direction
        ``½(E_ij + E_ji)``, as in :meth:`NMPCTheta.unflatten`).

        Raises
        ------
        DifferentiationError
            Not a converged Vθ solution, a weakly active constraint (unless
            ``allow_subgradient``), or a singular KKT matrix (LICQ or second-order
            sufficient conditions fail).
        """
        _check_differentiable(solution, allow_subgradient)
        if solution.kind != "V":
            raise DifferentiationError("policy_sensitivity needs a Vθ(s) solution (kind 'V')")
        qp, N, nx, nu, g = self.qp, self.horizon, self.nx, self.nu, self.gpow
        th = solution.theta
        v = th.values
        s, X, U = solution.s, solution.x, solution.u
        y = solution._y
        assert y is not None  # set for every converged solution
        d = self._qp_data(s, th, X, U, y, None)
        Hs = g[:N, None, None] * v["H_l"] + np.asarray(
            self.model.hessian_vector(X[:N], U, solution.chi), dtype=float)
        lo, hi = d["lo"], d["hi"]
        ytol = 1e-7 * (1.0 + np.abs(y).max(initial=0.0))
        eq = lo == hi
        rows = np.flatnonzero(eq | (np.abs(y) > ytol))
        K = self._kkt_matrix(d, rows, qp.P_values(Hs, g[N] * v["H_Vf"]))
        # right-hand side: one column per learnable entry of θ
        labels = []
        for name in th.learnable:
            shape = v[name].shape
            labels.extend((name, idx) for idx in (np.ndindex(shape) if shape else [()]))
        n = qp.n
        T = np.zeros((n, len(labels)))
        Db = np.zeros((self.qp.m, len(labels)))
        Z = np.hstack([X[:N], U])

        # zrow[k, c]: the QP variable of component c of z_k = (x_k, u_k); x_0 = s is no variable
        ks = np.arange(N)
        zrow = np.hstack([qp.ixk(ks)[:, None] + np.arange(nx), qp.iu(ks)[:, None] + np.arange(nu)])
        zrow[0, :nx] = -1
        free = zrow >= 0

        def put_stages(col, comp, vals):  # vals[k]: derivative of ∇ of component comp of z_k
            ok = free[:, comp]
            T[zrow[ok, comp], col] += vals[ok]

        lo_rows = qp.r_lo + np.arange(N * nx).reshape(N, nx)
        up_rows = qp.r_up + np.arange(N * nx).reshape(N, nx)
        for col, (name, idx) in enumerate(labels):
            if name == "H_l":
                i, j = idx
                put_stages(col, i, 0.5 * g[:N] * Z[:, j])
                put_stages(col, j, 0.5 * g[:N] * Z[:, i])
            elif name == "h_l":
                put_stages(col, idx[0], g[:N].copy())
            elif name in ("H_Vf", "h_Vf"):
                vec = np.zeros(nx)
                if name == "H_Vf":
                    i, j = idx
                    vec[i] += 0.5 * X[N, j]
                    vec[j] += 0.5 * X[N, i]
                else:
                    vec[idx[0]] = 1.0
                T[qp.ixk(N) : qp.ixk(N) + nx, col] += g[N] * vec
            elif name == "c_f":
                Db[qp.r_dyn + np.arange(N) * nx + idx[0], col] = 1.0
            elif name == "x_l":
                Db[lo_rows[:, idx[0]], col] = 1.0
            elif name == "x_u":
                Db[up_rows[:, idx[0]], col] = 1.0
        # second-order sufficient conditions and LICQ ⇔ inertia (n, n_active, 0) of K
        n_pos, n_neg, n_zero = _inertia(K.toarray())
        if (n_pos, n_neg) != (n, rows.size):
            raise DifferentiationError(
                f"the KKT matrix has inertia ({n_pos}, {n_neg}, {n_zero}), not "
                f"({n}, {rows.size}, 0): LICQ or the second-order sufficient conditions fail, "
                "so ∇θπθ is not defined here"
            )
        rhs = -np.vstack([T, -Db[rows]])
        try:
            sol = spla.splu(K).solve(rhs)
        except RuntimeError as exc:
            raise DifferentiationError(
                "the KKT matrix on the active set is singular (LICQ or second-order "
                "sufficient conditions fail); ∇θπθ is not defined here"
            ) from exc
        if not np.all(np.isfinite(sol)):
            raise DifferentiationError("the KKT solve for ∇θπθ returned non-finite values")
        # verify the solve (a sensitivity is never returned from an unchecked linear solve):
        # the residual is ~1e-17 relative on the evaporator, a failed solve is far above
        resid = float(np.abs(K @ sol - rhs).max(initial=0.0))
        scale = float(abs(K).max()) * float(np.abs(sol).max(initial=0.0))
        if resid > 1e-8 * (scale + float(np.abs(rhs).max(initial=0.0))):
            raise DifferentiationError(
                f"the KKT solve for ∇θπθ is inaccurate (residual {resid:.3g}); ∇θπθ is not "
                "returned"
            )
        return sol[:nu].T.copy()


def _check_differentiable(solution: NMPCSolution, allow_subgradient: bool) -> None:
    if not isinstance(solution, NMPCSolution):
        raise DifferentiationError("expected an NMPCSolution")
    if not solution.success:
        raise DifferentiationError(
            f"cannot differentiate a failed solve (status {solution.status!r}); "
            "its numbers are not an optimum"
        )
    if solution.n_weakly_active and not allow_subgradient:
        raise DifferentiationError(
            f"{solution.n_weakly_active} weakly active constraint(s): the value function "
            "is not differentiable here; pass allow_subgradient=True to accept a subgradient"
        )


# ---------------------------------------------------------------------------- tuning


class TuningResult(NamedTuple):
    """Result of :func:`economic_tuning`.

    Attributes
    ----------
    theta : NMPCTheta
        The initial parameters (``c_f = 0``, nominal bounds).
    x_s, u_s : ndarray
        The steady state the tuning is built around.
    W : ndarray, shape (nz, nz)
        ``½ ∇²(L + νᵀf)`` at the steady state (the economic Lagrangian Hessian, cost form
        ``dzᵀ W dz``).
    q : ndarray, shape (nz,)
        Gradient of the rotated economic cost at the steady state, ``= μ_lb − μ_ub``.
    H : ndarray, shape (nz, nz)
        Positive definite tracking Hessian (``H_l``), ``2 (W + dW(dS) + Σ ρ_i e_i e_iᵀ)``.
    P : ndarray, shape (nx, nx)
        Terminal Hessian ``H_Vf``, twice the DARE solution of the tracking cost.
    K : ndarray, shape (nu, nx)
        The LQR gain of the tracking cost (``du = −K dx``).
    dS : ndarray, shape (nx, nx)
        Quadratic storage of the rotation, ``Λ(x) = pᵀdx + dxᵀ dS dx``.
    p : ndarray, shape (nx,)
        Linear storage ``−ν/γ``.
    rho : ndarray
        Weights on the strongly active bounds (one per active bound, in ``active`` order).
    active : tuple of str
        The active bounds, e.g. ``("lb:x[0]",)``.
    min_eig : float
        Smallest eigenvalue of ``H / 2``.
    status : str
        SDP status.
    """

    theta: NMPCTheta
    x_s: Array
    u_s: Array
    W: Array
    q: Array
    H: Array
    P: Array
    K: Array
    dS: Array
    p: Array
    rho: Array
    active: tuple[str, ...]
    min_eig: float
    status: str


def economic_tuning(
    model: DiscreteModel,
    steady: Any,
    *,
    cost_gradient: ArrayLike,
    cost_hessian: ArrayLike,
    gamma: float,
    x_l: ArrayLike,
    x_u: ArrayLike,
    margin: float = 1e-6,
    bound: float = 1e3,
    solver: str | None = None,
) -> TuningResult:
    r"""Positive definite tracking θ locally equivalent to the economic NMPC (Zanon et al. 2016).

    The economic-based tuning the paper initialises its ENMPC with. Around the (discounted)
    economic optimal steady state ``w_s = (x_s, u_s)`` with multipliers ``ν`` (dynamics) and
    ``μ`` (bounds), rotate the economic cost with the storage
    ``Λ(x) = pᵀ(x − x_s) + (x − x_s)ᵀ dS (x − x_s)``, ``p = −ν/γ``:
    ``L̄ = L + Λ(x) − γ Λ(f(x, u))`` (``eq:PiPreservation`` with ``Λ(s, a) = λ(s)``, as in
    section "Economic Reward and NMPC Parametrization"). Its second-order expansion is

    ``L̄ ≈ L(w_s) + qᵀdw + dwᵀ (W + dW(dS)) dw``,  ``q = ∇L + [f_xᵀ − I/γ; f_uᵀ] ν = μ_lb − μ_ub``,

    ``W = ½∇²(L + νᵀf)`` and ``dW(dS) = −[[γAᵀdSA − dS, γAᵀdSB], [γBᵀdSA, γBᵀdSB]]``
    (:func:`lqmpc.lqr.cost_rotation` with ``dR = 0``). On its own ``W + dW`` cannot be made
    positive definite when the economic optimum sits on a bound (here ``X2 = 25``): the
    curvature there comes from the active constraint. A weight ``ρ_i e_i e_iᵀ`` on every
    strongly active bound direction leaves the locally optimal solution unchanged while the
    bound stays active, so the SDP (cvxpy, Clarabel)

    ``max t  s.t.  W + dW(dS) + Σ ρ_i e_i e_iᵀ ⪰ t I,  ρ ≥ 0,  ‖dS‖_F ≤ bound,  ρ_i ≤ bound``

    gives the tracking Hessian ``H = 2(W + dW + Σρ_i e_i e_iᵀ)``. The a-dependent part ``dR`` of
    :func:`lqmpc.lqr.rotation_lmi` is not used: it would shift Qθ by a term in ``a`` that
    ``λθ(s)`` cannot undo, and it needs an LQR gain that the indefinite economic LQ problem
    does not have. The terminal Hessian is twice the DARE solution of the tracking cost
    (:func:`lqmpc.lqr.dlqr`). The initial θ is then (``dz = z − z_s``, ``dx = x − x_s``)

    * ``lθ = ½ dzᵀ H dz + qᵀ dz + L(w_s)``,
    * ``Vfθ = ½ dxᵀ P dx + q_xᵀ dx + L(w_s)/(1 − γ)`` (constant 0 for ``γ = 1``),
    * ``λθ = −Λ(x) − Σ_{state bounds} ρ_i (x_i − x_{s,i})²`` (so that Vθ approximates the
      *economic* value, ``V̄ = V̂ + Λ``; the ρ-term of ``lθ`` at stage 0 is a constant of
      the problem since ``x_0 = s``),
    * ``c_f = 0`` and the nominal bounds ``x_l, x_u``.

    Parameters
    ----------
    model : DiscreteModel
        The nominal model.
    steady : SteadyState-like
        Needs ``x, u, cost, nu, mu_lb, mu_ub, active_lb, active_ub`` (see
        :func:`lqmpc.evaporator.optimal_steady_state`, which must use the same ``gamma``).
    cost_gradient, cost_hessian : array_like
        ``∇L`` and ``∇²L`` at the steady state.
    gamma : float
        Discount of the ENMPC.
    x_l, x_u : array_like
        Nominal state bounds (θ's initial ``x_l, x_u``).
    margin : float
        Required smallest eigenvalue of ``H/2``.
    bound : float
        Norm bound of the SDP variables.
    solver : str, optional
        cvxpy solver (default Clarabel).

    Returns
    -------
    TuningResult

    Raises
    ------
    InfeasibleError
        The SDP finds no positive definite tracking cost (smallest eigenvalue ≤ margin).
    """
    from . import lqr

    try:
        import cvxpy as cp
    except ImportError as exc:  # pragma: no cover
        raise MissingDependencyError("economic_tuning needs `pip install cvxpy`") from exc
    g = check_gamma(gamma)
    nx, nu = int(model.nx), int(model.nu)
    nz = nx + nu
    xs = as_vector(steady.x, "steady.x", nx)
    us = as_vector(steady.u, "steady.u", nu)
    nu_s = as_vector(steady.nu, "steady.nu", nx)
    mu_lb = as_vector(steady.mu_lb, "steady.mu_lb", nz)
    mu_ub = as_vector(steady.mu_ub, "steady.mu_ub", nz)
    gL = as_vector(cost_gradient, "cost_gradient", nz)
    HL = as_matrix(cost_hessian, "cost_hessian", (nz, nz), symmetric=True)
    _, A, B = model.linearize(xs[None, :], us[None, :])
    A, B = np.asarray(A[0], dtype=float), np.asarray(B[0], dtype=float)
    Hf = np.asarray(model.hessian_vector(xs[None, :], us[None, :], nu_s[None, :])[0])
    W = 0.5 * (HL + Hf)
    W = 0.5 * (W + W.T)
    q = gL + np.concatenate([A.T @ nu_s - nu_s / g, B.T @ nu_s])
    mismatch = float(np.abs(q - (mu_lb - mu_ub)).max())
    if mismatch > 1e-6 * (1.0 + float(np.abs(gL).max())):
        raise ParameterError(
            "steady.nu, steady.mu_lb/mu_ub do not satisfy the stationarity condition of the "
            f"steady state for gamma={g} (mismatch {mismatch:.3g}); compute the steady state "
            "with the same gamma"
        )
    active = []
    E = []
    for side, flags in (("lb", steady.active_lb), ("ub", steady.active_ub)):
        for i in np.flatnonzero(np.asarray(flags, dtype=bool)):
            name = f"x[{i}]" if i < nx else f"u[{i - nx}]"
            active.append(f"{side}:{name}")
            e = np.zeros((nz, nz))
            e[i, i] = 1.0
            E.append(e)
    dS = cp.Variable((nx, nx), symmetric=True)
    t = cp.Variable()
    rho = cp.Variable(len(E), nonneg=True) if E else None
    rot = cp.bmat([
        [dS - g * A.T @ dS @ A, -g * A.T @ dS @ B],
        [-g * B.T @ dS @ A, -g * B.T @ dS @ B],
    ])
    Mexpr = W + rot
    if E:
        Mexpr = Mexpr + sum(rho[i] * E[i] for i in range(len(E)))
    Mexpr = 0.5 * (Mexpr + Mexpr.T)
    cons = [Mexpr - t * np.eye(nz) >> 0, cp.norm(dS, "fro") <= bound]
    if E:
        cons.append(rho <= bound)
    prob = cp.Problem(cp.Maximize(t), cons)
    name = "CLARABEL" if solver is None else str(solver).upper()
    if name not in cp.installed_solvers():
        raise OptionError(f"unknown solver {solver!r}; choose one of {cp.installed_solvers()}")
    try:
        prob.solve(solver=name)
    except cp.error.SolverError as exc:
        raise SolverError(f"{name} failed on the tuning SDP: {exc}") from exc
    if dS.value is None:
        raise InfeasibleError(f"the tuning SDP returned no solution (status {prob.status})")
    dS_v = 0.5 * (dS.value + dS.value.T)
    rho_v = np.maximum(np.asarray(rho.value), 0.0) if E else np.zeros(0)
    Mv = W + lqr.cost_rotation(np.zeros((nu, nx)), dS_v, np.zeros((nu, nu)), A, B, gamma=g)
    for i, e in enumerate(E):
        Mv = Mv + rho_v[i] * e
    Mv = 0.5 * (Mv + Mv.T)
    min_eig = float(np.linalg.eigvalsh(Mv).min())
    if min_eig <= margin:
        raise InfeasibleError(
            f"no positive definite tracking cost found: smallest eigenvalue {min_eig:.3g} ≤ "
            f"margin {margin:g} (SDP status {prob.status})"
        )
    H = 2.0 * Mv
    lq = lqr.dlqr(A, B, Mv[:nx, :nx], Mv[nx:, nx:], Mv[:nx, nx:], gamma=g)
    P = 2.0 * lq.S
    zs = np.concatenate([xs, us])
    Ls = float(steady.cost)
    Vs = Ls / (1.0 - g) if g < 1.0 else 0.0
    p = -nu_s / g
    qx = q[:nx]
    # λθ = −Λ(x) − Σ ρ_i dx_i² over the active *state* bounds: the ρ-term of lθ at stage 0
    # (x0 = s fixed) is a constant of the problem; removing it keeps Vθ ≈ V̂ to second order
    Dl = dS_v.copy()
    for i, e in enumerate(E):
        Dl = Dl + rho_v[i] * e[:nx, :nx]
    theta = NMPCTheta.create(
        nx, nu,
        H_lam=-2.0 * Dl,
        h_lam=-p + 2.0 * Dl @ xs,
        c_lam=p @ xs - xs @ Dl @ xs,
        H_Vf=P,
        h_Vf=qx - P @ xs,
        c_Vf=0.5 * xs @ P @ xs - qx @ xs + Vs,
        H_l=H,
        h_l=q - H @ zs,
        c_l=0.5 * zs @ H @ zs - q @ zs + Ls,
        c_f=np.zeros(nx),
        x_l=as_vector(x_l, "x_l", nx, finite=False),
        x_u=as_vector(x_u, "x_u", nx, finite=False),
    )
    return TuningResult(theta, xs, us, W, q, H, P, lq.K, dS_v, p, rho_v, tuple(active),
                        min_eig, str(prob.status))
