r"""The linear MPC as a differentiable PyTorch layer: ``(s, θ) ↦ (πθ(s), Vθ(s))``, batched.

:class:`MPCLayer` (an :class:`torch.nn.Module`) and :func:`mpc_layer` (the functional form)
solve Vθ(s) (``eq:param_nmpc:valuefunction``) of a :class:`lqmpc.LinearMPC` for every row of
a batch of states ``s`` and parameter vectors ``θ`` (the learnable entries of a template
:class:`~lqmpc.Theta`, in :meth:`~lqmpc.Theta.flatten` order), and return ``u0 = πθ(s)`` and
``Vθ(s)``. The backward pass is exact, from the verified primal-dual solution of each solve:

* ``∂u0/∂θ`` and ``∂u0/∂s`` by one solve of the KKT system on the strongly active set
  (``eq:dpolicy_dtheta``; :func:`lqmpc.mpc.sensitivity.kkt_sensitivity` in the sparse form,
  whose data are affine in θ and in ``s``: ``q = q0 + Q_s s``, bounds ``l0 + L_s s``, so the
  columns for ``s`` are the data Jacobian ``(Q_s, L_s)``);
* ``∂V/∂θ = ∇θℒ`` at the primal-dual solution (``eq:NMPCVgradient``,
  :meth:`lqmpc.LinearMPC.grad_vector`) and ``∂V/∂s`` by the same envelope argument,
  ``Q_sᵀ z + c_s + C_ss s − L_sᵀ y_g + μ̄_0 − μ̲_0`` (the last two: the closed-form
  multipliers of the stage-0 state bounds).

Per-sample status
-----------------
A solve that fails (``success=False``: infeasible, not verified, a θ for which the QP is not
convex) gives ``u0 = NaN`` and ``V = NaN`` in its row, ``success[i] = False`` and a **zero
gradient** for that row, so one bad sample never turns a batch's gradient into NaN — mask
the loss with ``out.success`` (a NaN in the loss still propagates NaN, by design). Weakly
active constraints (``n_weakly_active[i] > 0``), where πθ is not differentiable, get the
derivative on the strongly active set (a one-sided derivative) unless
``allow_subgradient=False``, in which case their gradient is zero too; a singular KKT
matrix (LICQ fails) gives a zero gradient and a :class:`RuntimeWarning`.

The solves run on the CPU in float64 (inputs on another device or in another dtype are
converted, and the outputs converted back); double backward is not supported.

Examples
--------
>>> import torch
>>> from lqmpc.examples import paper_linear_mpc
>>> from lqmpc.torch import MPCLayer
>>> mpc, theta = paper_linear_mpc()
>>> layer = MPCLayer(mpc, theta)
>>> s = torch.tensor([[0.1, 0.2], [0.3, -0.1]], dtype=torch.float64, requires_grad=True)
>>> out = layer(s)
>>> out.u0.shape, bool(out.success.all())
(torch.Size([2, 1]), True)
>>> out.u0.sum().backward()
>>> s.grad.shape
torch.Size([2, 2])
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import numpy as np
import torch
from numpy.typing import NDArray

from ..exceptions import DifferentiationError, LqmpcError, OptionError
from ..mpc import LinearMPC, Theta
from ..mpc.sensitivity import data_offsets, kkt_sensitivity, sensitivity_map, to_sparse_pd
from ..mpc.sparse import SparseBuilder

__all__ = ["MPCLayer", "MPCLayerOutput", "MPCFunction", "mpc_layer", "Sensitivities"]

Array = NDArray[np.float64]


class MPCLayerOutput(NamedTuple):
    """What :class:`MPCLayer` returns for a batch of ``B`` rows.

    Attributes
    ----------
    u0 : torch.Tensor, shape (B, nu)
        ``πθ(s)``, NaN in failed rows.
    value : torch.Tensor, shape (B,)
        ``Vθ(s)``, NaN in failed rows.
    success : torch.Tensor of bool, shape (B,)
        The solve succeeded (a verified KKT point).
    n_weakly_active : torch.Tensor of int64, shape (B,)
        Weakly active constraints of each solve (> 0: not differentiable there).
    status : tuple of str
        Each solve's status (``"optimal"``, ``"infeasible"``, ``"invalid theta"``, ...).
    """

    u0: torch.Tensor
    value: torch.Tensor
    success: torch.Tensor
    n_weakly_active: torch.Tensor
    status: tuple[str, ...]


class Sensitivities:
    """Exact derivatives of ``u0`` and ``V`` of :class:`LinearMPC` solutions w.r.t. θ and s.

    Builds the sparse form of the scheme once (its data are affine in θ: the Jacobian
    :func:`~lqmpc.mpc.sensitivity.sensitivity_map` is built once) and, per θ, the Jacobian
    of the data along ``s``. See the module docstring for the formulas.

    Parameters
    ----------
    mpc : LinearMPC
        The scheme (any form; the derivatives are computed in the sparse form).
    """

    def __init__(self, mpc: LinearMPC) -> None:
        if getattr(mpc, "general", None) is not None:
            raise OptionError(
                "MPCLayer differentiates the default LinearMPC only; this scheme has general "
                "terms (stage rows, terminal sets, rates, per-stage or hard bounds, per-solve "
                "parameters) that its sensitivities would ignore")
        self.mpc = mpc
        self.sb = mpc.builder if mpc.form == "sparse" else SparseBuilder(mpc.spec)
        self._map = sensitivity_map(self.sb, Theta.create(mpc.nx, mpc.nu))
        self._theta: Theta | None = None
        self._data: Any = None
        self._Ds: Array | None = None

    def _per_theta(self, theta: Theta) -> tuple[Any, Array]:
        if self._theta is not theta:
            data = self.sb.assemble(theta)
            offs = data_offsets(data)
            Ds = np.zeros((offs[-1], self.mpc.nx))
            Ds[offs[2]:offs[3]] = data.Qs  # q = q0 + Qs s
            Ds[offs[4]:offs[5]] = data.Ls  # l = l0 + Ls s
            Ds[offs[5]:offs[6]] = data.Ls  # u = u0 + Ls s
            self._theta, self._data, self._Ds = theta, data, Ds
        return self._data, self._Ds  # type: ignore[return-value]

    def policy(self, solution: Any) -> tuple[Array, Array]:
        """``(∂u0/∂θ, ∂u0/∂s)`` of a Vθ(s) solution, shapes ``(n_learnable, nu)``, ``(nx, nu)``.

        Raises
        ------
        DifferentiationError
            The KKT matrix on the active set is singular.
        """
        th, s = solution.theta, solution.s
        data, Ds = self._per_theta(th)
        mp = self._map
        vec = self.sb.vectors(data, s, None)
        z, y = to_sparse_pd(self.sb, solution.primal_dual, False)
        Dl = np.hstack([mp["D"][:, th.flat_index()], Ds])
        J = kkt_sensitivity(self.sb, data, vec, z, y, s, Dl, mp["offs"], self.mpc.tol,
                            P_rc=mp["P_rc"], C_rc=mp["C_rc"])
        nl, nu = th.n_learnable, self.mpc.nu
        return J[:nl, :nu], J[nl:, :nu]

    def value(self, solution: Any, *, allow_subgradient: bool = True) -> tuple[Array, Array]:
        """``(∂V/∂θ, ∂V/∂s)`` of a Vθ(s) solution, shapes ``(n_learnable,)``, ``(nx,)``."""
        th, s = solution.theta, solution.s
        data, _ = self._per_theta(th)
        z, y = to_sparse_pd(self.sb, solution.primal_dual, False)
        pd = solution.primal_dual
        yg = y[self.sb.n_bounded:]
        dVds = (data.Qs.T @ z + data.cs + 0.5 * (data.Css + data.Css.T) @ s - data.Ls.T @ yg
                + pd.mu_ub[0] - pd.mu_lb[0])
        dVdth = self.mpc.grad_vector(solution, allow_subgradient=allow_subgradient)
        return dVdth, dVds


class _Batch:
    """The solves of one forward pass (what the backward pass differentiates)."""

    def __init__(self, layer: Any, allow_subgradient: bool) -> None:
        self.layer = layer
        self.allow_subgradient = allow_subgradient
        self.solutions: list[Any] = []
        self.status: tuple[str, ...] = ()
        self.success: NDArray[np.bool_] | None = None
        self.n_weak: NDArray[np.int64] | None = None


def _thetas(template: Theta, theta_np: Array | None, B: int) -> list[Theta | None]:
    if theta_np is None:
        return [template] * B
    if theta_np.ndim == 1:
        try:
            th = template.unflatten(theta_np)
        except LqmpcError:
            return [None] * B
        return [th] * B
    out: list[Theta | None] = []
    for row in theta_np:
        try:
            out.append(template.unflatten(row))
        except LqmpcError:
            out.append(None)
    return out


class MPCFunction(torch.autograd.Function):
    """``(s, θ) ↦ (u0, V)`` of a :class:`LinearMPC`, batched (use :func:`mpc_layer`)."""

    @staticmethod
    def forward(ctx: Any, s: torch.Tensor, theta: torch.Tensor | None,  # type: ignore[override]
                batch: _Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """Solve Vθ(s) for every row; see the module docstring."""
        layer = batch.layer
        mpc: LinearMPC = layer.mpc
        s_np = np.ascontiguousarray(s.detach().cpu().numpy(), dtype=np.float64)
        th_np = None if theta is None else np.ascontiguousarray(
            theta.detach().cpu().numpy(), dtype=np.float64)
        B = s_np.shape[0]
        thetas = _thetas(layer.theta, th_np, B)
        U = np.full((B, mpc.nu), np.nan)
        V = np.full(B, np.nan)
        ok = np.zeros(B, dtype=bool)
        weak = np.zeros(B, dtype=np.int64)
        status = []
        sols = []
        for i in range(B):
            th = thetas[i]
            if th is None:
                sols.append(None)
                status.append("invalid theta")
                continue
            try:
                sol = mpc.value(s_np[i], th)
            except LqmpcError as exc:  # e.g. a θ whose QP is not convex
                sols.append(None)
                status.append(f"invalid theta: {exc}")
                continue
            sols.append(sol)
            status.append(sol.status)
            weak[i] = sol.n_weakly_active
            if sol.success:
                ok[i] = True
                U[i] = sol.u0
                V[i] = sol.value
        batch.solutions, batch.status, batch.success, batch.n_weak = sols, tuple(status), ok, weak
        ctx.batch = batch
        ctx.shared_theta = theta is not None and theta.dim() == 1
        ctx.s_meta = (s.dtype, s.device)
        ctx.th_meta = None if theta is None else (theta.dtype, theta.device)
        return (torch.from_numpy(U).to(dtype=s.dtype, device=s.device),
                torch.from_numpy(V).to(dtype=s.dtype, device=s.device))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, gu: torch.Tensor, gv: torch.Tensor):  # type: ignore[override]
        """Exact vector-Jacobian products; zero rows for failed or excluded solves."""
        batch: _Batch = ctx.batch
        sens: Sensitivities = batch.layer.sensitivities
        need_s, need_th = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gu_np = np.zeros(0) if gu is None else gu.detach().cpu().double().numpy()
        gv_np = np.zeros(0) if gv is None else gv.detach().cpu().double().numpy()
        sols = batch.solutions
        B = len(sols)
        nx = batch.layer.mpc.nx
        nl = batch.layer.theta.n_learnable
        gs = np.zeros((B, nx))
        gth = np.zeros((B, nl))
        use_u = gu is not None and bool(np.any(gu_np))
        use_v = gv is not None and bool(np.any(gv_np))
        for i, sol in enumerate(sols):
            if sol is None or not batch.success[i]:
                continue
            if batch.n_weak[i] and not batch.allow_subgradient:
                continue
            try:
                if use_u and gu_np[i].any():
                    dth, ds = sens.policy(sol)
                    gs[i] += ds @ gu_np[i]
                    gth[i] += dth @ gu_np[i]
                if use_v and gv_np[i]:
                    dVth, dVs = sens.value(sol, allow_subgradient=True)
                    gs[i] += gv_np[i] * dVs
                    gth[i] += gv_np[i] * dVth
            except DifferentiationError as exc:
                warnings.warn(f"row {i}: {exc}; its gradient is set to zero", RuntimeWarning,
                              stacklevel=2)
                gs[i] = 0.0
                gth[i] = 0.0
        grad_s = grad_th = None
        if need_s:
            dtype, device = ctx.s_meta
            grad_s = torch.from_numpy(gs).to(dtype=dtype, device=device)
        if need_th:
            dtype, device = ctx.th_meta
            g = gth.sum(axis=0) if ctx.shared_theta else gth
            grad_th = torch.from_numpy(np.ascontiguousarray(g)).to(dtype=dtype, device=device)
        return grad_s, grad_th, None


class MPCLayer(torch.nn.Module):
    """A :class:`LinearMPC` as the last layer of a network (see the module docstring).

    Parameters
    ----------
    mpc : LinearMPC
        The scheme.
    theta : Theta
        The template θ: its learnable entries are the θ inputs of :meth:`forward`, its
        other entries stay fixed.
    learn_theta : bool
        Hold θ's learnable entries as an :class:`torch.nn.Parameter` (``self.theta_vector``,
        float64), used when :meth:`forward` gets no θ.
    allow_subgradient : bool
        Differentiate solves with weakly active constraints on their strongly active set
        (default); False: their gradient is zero.

    Attributes
    ----------
    sensitivities : Sensitivities
        The derivative engine of the scheme.
    """

    def __init__(self, mpc: LinearMPC, theta: Theta, *, learn_theta: bool = False,
                 allow_subgradient: bool = True) -> None:
        super().__init__()
        self.mpc = mpc
        self.theta = theta
        self.allow_subgradient = bool(allow_subgradient)
        self.sensitivities = Sensitivities(mpc)
        self.theta_vector: torch.nn.Parameter | None = None
        if learn_theta:
            self.theta_vector = torch.nn.Parameter(
                torch.from_numpy(theta.flatten().copy()).to(torch.float64))

    def forward(self, s: torch.Tensor, theta: torch.Tensor | None = None) -> MPCLayerOutput:
        """Solve Vθ(s) for a batch.

        Parameters
        ----------
        s : torch.Tensor, shape (B, nx) or (nx,)
            States.
        theta : torch.Tensor, shape (B, n_learnable) or (n_learnable,), optional
            The learnable entries of θ per row, or one vector for every row (default: the
            :attr:`theta_vector` parameter, else the template θ, not differentiated).

        Returns
        -------
        MPCLayerOutput
            ``u0`` and ``value`` (differentiable), ``success``, ``n_weakly_active``,
            ``status``; a 1-D ``s`` gives rows of one.
        """
        squeeze = s.dim() == 1
        s2 = s.unsqueeze(0) if squeeze else s
        if s2.dim() != 2 or s2.shape[1] != self.mpc.nx:
            raise ValueError(f"s must have shape (B, {self.mpc.nx}); got {tuple(s.shape)}")
        if theta is None:
            theta = self.theta_vector
        if theta is not None:
            nl = self.theta.n_learnable
            if theta.shape[-1] != nl or theta.dim() not in (1, 2) or (
                    theta.dim() == 2 and theta.shape[0] != s2.shape[0]):
                raise ValueError(f"theta must have shape ({nl},) or ({s2.shape[0]}, {nl}); "
                                 f"got {tuple(theta.shape)}")
        batch = _Batch(self, self.allow_subgradient)
        u0, value = MPCFunction.apply(s2, theta, batch)
        out = MPCLayerOutput(u0, value, torch.from_numpy(batch.success),
                             torch.from_numpy(batch.n_weak), batch.status)
        if squeeze:
            out = out._replace(u0=out.u0[0], value=out.value[0])
        return out


def mpc_layer(mpc: LinearMPC, theta: Theta, s: torch.Tensor,
              theta_vector: torch.Tensor | None = None, *,
              allow_subgradient: bool = True) -> MPCLayerOutput:
    """Functional form of :class:`MPCLayer` (builds the derivative engine on every call).

    Prefer a :class:`MPCLayer` in a training loop: it keeps the sparse form and the data
    Jacobian between calls.
    """
    return MPCLayer(mpc, theta, allow_subgradient=allow_subgradient)(s, theta_vector)
