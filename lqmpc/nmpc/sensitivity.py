r"""Exact sensitivities of the ENMPC: ``∇θVθ``/``∇θQθ``, ``∇θπθ``, LICQ and the KKT inertia.

Signs follow :mod:`lqmpc.nmpc.solution`: ``chi[k]`` multiplies ``f(x_k, u_k) + c_f − x_{k+1}``
(the paper's χ_{k+1}), ``mu_lb, mu_ub ≥ 0`` the rows ``x_l − σ − x ≤ 0`` and
``x − σ − x_u ≤ 0`` (stage 0, where ``x_0 = s``, in closed form), ``nu_lb, nu_ub ≥ 0`` the
input bounds and ``zeta`` the embedding ``u_0 − a = 0``.

* :meth:`SensitivityMixin.grad_theta` is ``∇θℒ`` at the converged primal-dual solution
  (``eq:NMPCQgradient``, ``eq:NMPCVgradient``), e.g. ``∇_{c_f} = Σ_k χ_{k+1}``,
  ``∇_{x_l} = Σ_k μ_lb,k``, ``∇_{H_l} = ½ Σ_k γᵏ z_k z_kᵀ``;
* :meth:`SensitivityMixin.policy_sensitivity` is ``∇θπθ`` (``eq:dpolicy_dtheta``) from the
  KKT system on the strongly active set with the exact (unconvexified) Lagrangian Hessian;
* :func:`licq_holds` decides LICQ at a solution (every converged solve records it in
  :attr:`NMPCSolution.licq`); :func:`inertia` checks the KKT matrix's inertia, which
  certifies LICQ and the second-order sufficient conditions on the strongly active set.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla
from numpy.typing import ArrayLike, NDArray

from ..core.scheme import check_differentiable
from ..core.validation import as_vector
from ..exceptions import DifferentiationError, ParameterError
from .layout import SparseNLPQP
from .solution import NMPCSolution
from .theta import NMPCTheta

__all__ = ["SensitivityMixin", "inertia", "licq_holds"]

Array = NDArray[np.float64]


def inertia(K: Array, rtol: float = 1e-10) -> tuple[int, int, int]:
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


def licq_holds(qp: SparseNLPQP, Az: Array, lo: Array, hi: Array, A: Array, B: Array,
               s: Array, x_l: Array, x_u: Array, rtol: float = 1e-7) -> bool:
    r"""Whether the active constraints of the NLP are linearly independent (LICQ).

    The NLP's variables are ``(u, σ₀..σ_N, x₁..x_N)`` (``x₀ = s``); its constraints are the
    dynamics, the embedding ``u₀ = a`` of Qθ (an equality row), the input bounds and, per
    slack component, ``σ ≥ 0``, ``x + σ ≥ x_l`` and ``x − σ ≤ x_u``. A row is active when
    it is an equality or ``A z`` lies within ``rtol (1 + |A z|)`` of a bound (strongly
    *or* weakly active).

    The test is exact and cheap. The dynamics rows have the invertible block ``I`` in
    ``x_{k+1}``, so LICQ holds iff the active inequalities are independent on their null
    space, ``x = x(u)`` with ``∂x_k/∂u = G_k``. There, a slack component's rows are
    ``e_σ``, ``G_{k,i} + e_σ`` and ``G_{k,i} − e_σ``: one active row is independent of all
    others (``σ`` is in no other row), two span ``{e_σ, G_{k,i}}``, three are dependent.
    LICQ therefore holds iff no slack component has three active rows and the rows
    ``G_{k,i}`` of the components with two, restricted to the inputs that are *not* at an
    active bound, are linearly independent (``G₀ = 0``: ``x₀ = s`` is fixed, so ``s``
    exactly on a bound fails LICQ). The rank test runs only when some state sits at a
    bound with a zero slack.

    Parameters
    ----------
    qp : SparseNLPQP
        The layout.
    Az, lo, hi : ndarray
        Row values ``A z`` and bounds of the QP at the solution.
    A, B : ndarray, shape (N, nx, nx) and (N, nx, nu)
        Jacobians of the model at the solution.
    s, x_l, x_u : ndarray
        The initial state and θ's bounds (for the closed-form stage 0).
    rtol : float
        Relative distance to a bound below which a row counts as active.

    Returns
    -------
    bool
    """
    with np.errstate(invalid="ignore"):
        if np.any((s == x_l) | (s == x_u)):  # σ₀ ≥ 0 and a bound row, both with gradient e_σ₀
            return False
        sc = 1.0 + np.abs(Az)
        act = (np.abs(Az - lo) <= rtol * sc) | (np.abs(Az - hi) <= rtol * sc) | (lo == hi)
    sr, lr, ur = qp.slack_rows
    n_act = act[sr].astype(int) + act[lr] + act[ur]  # slack (k, i) at position (k−1)·nx + i
    if np.any(n_act >= 3):
        return False
    pairs = np.flatnonzero(n_act == 2)
    if pairs.size == 0:
        return True
    free = ~act[: qp.n_u]
    if not free.any():
        return False
    N, nx, nu = qp.N, qp.nx, qp.nu
    stage, comp = pairs // nx + 1, pairs % nx
    G = np.zeros((nx, N * nu))  # ∂x_k/∂u, from ∂x_0/∂u = 0
    rows = []
    for k in range(int(stage.max())):
        G = A[k] @ G if k else np.zeros((nx, N * nu))
        G[:, k * nu : (k + 1) * nu] += B[k]
        rows.extend(G[i, free] for i in comp[stage == k + 1])
    J = np.array(rows)
    return bool(np.linalg.matrix_rank(J) == J.shape[0])


class SensitivityMixin:
    """∇θ and ∇θπθ of :class:`~lqmpc.nmpc.scheme.NonlinearMPC` (see the module notes).

    Uses the scheme's ``qp``, ``model``, ``horizon``, ``nx``, ``nu``, ``gpow``, ``value`` and
    the QP methods of :class:`~lqmpc.nmpc.qp.QPSubproblemMixin`.
    """

    def grad_theta(
        self, solution: NMPCSolution, *, allow_subgradient: bool = False
    ) -> NMPCTheta:
        """``∇θ Vθ(s)`` or ``∇θ Qθ(s, a)`` as ``∇θℒ`` at the primal-dual solution.

        ``eq:NMPCVgradient`` / ``eq:NMPCQgradient``: the partial derivative of the
        Lagrangian w.r.t. θ at the converged solution, e.g. ``∇_{H_l} = ½ Σ_k γᵏ z_k z_kᵀ``,
        ``∇_{c_f} = Σ_k χ_{k+1}``, ``∇_{x_l} = Σ_k μ_lb,k``, ``∇_{x_u} = −Σ_k μ_ub,k``.

        Parameters
        ----------
        solution : NMPCSolution
            A converged solve of this scheme.
        allow_subgradient : bool
            Accept weakly active constraints or a failure of LICQ (the result is then a
            subgradient).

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
            active or LICQ fails, so that the value function is not differentiable.
        """
        check_differentiable(solution, allow_subgradient, expected=NMPCSolution)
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
        return solution.theta.gradient_record(grads)

    def gradient(
        self, solution: NMPCSolution, *, allow_subgradient: bool = False
    ) -> NMPCTheta:
        """Return :meth:`grad_theta` (deprecated alias; emits :class:`DeprecationWarning`)."""
        warnings.warn("NonlinearMPC.gradient is deprecated; use grad_theta (same result)",
                      DeprecationWarning, stacklevel=2)
        return self.grad_theta(solution, allow_subgradient=allow_subgradient)

    def _sensitivity_solution(self, s: ArrayLike | NMPCSolution, theta: NMPCTheta | None,
                              solution: NMPCSolution | None) -> NMPCSolution:
        """Return the Vθ(s) solution to differentiate (solved if not given)."""
        if isinstance(s, NMPCSolution):  # the call policy_sensitivity(solution, ...)
            if solution is not None:
                raise ParameterError("pass the solution once: as the first argument or as "
                                     "solution=, not both")
            if theta is not None and theta is not s.theta:
                raise ParameterError("theta must be omitted (or be the solution's θ) when a "
                                     "solution is the first argument")
            return s
        if theta is None:
            raise ParameterError("policy_sensitivity needs theta (or a solution)")
        if solution is None:
            return self.value(s, theta)
        s_arr = as_vector(s, "s", self.nx, context=f"(nx={self.nx})")
        if not isinstance(solution, NMPCSolution) or not np.array_equal(s_arr, solution.s) or (
                theta is not solution.theta
                and not theta.allclose(solution.theta, rtol=0.0, atol=0.0)):
            raise ParameterError("solution must be a Vθ(s) solution of this s and theta")
        return solution

    def policy_sensitivity(
        self, s: ArrayLike | NMPCSolution, theta: NMPCTheta | None = None, *,
        solution: NMPCSolution | None = None, allow_subgradient: bool = False,
    ) -> Array:
        r"""∇θ πθ(s), shape ``(theta.n_learnable, nu)`` (``eq:dpolicy_dtheta``).

        Differentiates the KKT conditions of Vθ(s) on the strongly active set at the
        converged primal-dual solution, ``K [dz; dy] = −[∂θ ∇_z ℒ; ∂θ (A_a z − b_a)]``, with the
        *exact* Lagrangian Hessian (``γᵏ H_l + ∇²(χᵀf)``, not convexified) and returns the rows
        ``∂u0/∂θ`` for the learnable entries (a symmetric entry ``H[i, j]`` is the direction
        ``½(E_ij + E_ji)``, as in :meth:`NMPCTheta.unflatten`).

        Parameters
        ----------
        s : array_like or NMPCSolution
            State; or, as in ``policy_sensitivity(solution)``, the Vθ(s) solution itself.
        theta : NMPCTheta, optional
            Parameters (needed with a state, omitted with a solution).
        solution : NMPCSolution, optional
            A Vθ(s) solution to reuse (for the same ``s`` and ``theta``); solved if omitted.
        allow_subgradient : bool
            Accept weakly active constraints or a failure of LICQ at the solution (the KKT
            matrix on the strongly active set must still be nonsingular with the right
            inertia).

        Raises
        ------
        DifferentiationError
            Not a converged Vθ solution, a weakly active constraint or LICQ failure (unless
            ``allow_subgradient``), a singular KKT matrix or one of the wrong inertia (LICQ
            or second-order sufficient conditions fail on the strongly active set), or an
            inaccurate linear solve.
        ParameterError
            Inconsistent arguments (a solution given twice, or not of this ``s``/``theta``).
        """
        solution = self._sensitivity_solution(s, theta, solution)
        if isinstance(solution, NMPCSolution) and solution.kind != "V":
            raise DifferentiationError("policy_sensitivity needs a Vθ(s) solution (kind 'V')")
        check_differentiable(solution, allow_subgradient, expected=NMPCSolution)
        return self._policy_sensitivity(solution)

    def _policy_sensitivity(self, solution: NMPCSolution) -> Array:
        """∇θπθ of a verified Vθ solution (see :meth:`policy_sensitivity`)."""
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
        labels = _entries(th)  # one right-hand-side column per learnable entry of θ
        n = qp.n
        T = np.zeros((n, len(labels)))
        Db = np.zeros((qp.m, len(labels)))
        Z = np.hstack([X[:N], U])

        # zrow[k, c]: the QP variable of component c of z_k = (x_k, u_k); x_0 = s is no variable
        ks = np.arange(N)
        zrow = np.hstack([qp.ixk(ks)[:, None] + np.arange(nx), qp.iu(ks)[:, None] + np.arange(nu)])
        zrow[0, :nx] = -1
        free = zrow >= 0

        def put_stages(col: int, comp: int, vals: Array) -> None:
            ok = free[:, comp]  # vals[k]: derivative of ∇ of component comp of z_k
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
        n_pos, n_neg, n_zero = inertia(K.toarray())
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


def _entries(theta: NMPCTheta) -> list[tuple[str, tuple[int, ...]]]:
    """``(field, index)`` of every entry of ``theta.flatten()``, in its order."""
    out: list[tuple[str, tuple[int, ...]]] = []
    for name in theta.learnable:
        shape = theta.values[name].shape
        mask = theta.masks.get(name)
        for idx in (np.ndindex(shape) if shape else [()]):
            if mask is None or mask[idx]:
                out.append((name, idx))
    return out
