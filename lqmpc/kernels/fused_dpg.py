r"""The compiled DPG loop (``DPGActorCritic(backend="compiled")``) between actor steps.

One call takes the steps of a block in which θ does not change (an actor step ends it):
θ's condensed QP once (:func:`lqmpc.kernels.fused._theta_qp`, the kernel of
:class:`lqmpc.mpc.CondensedBuilder`), then per step the plant step of
:class:`lqmpc.envs.LinearSystemEnv` with the planned action, and the plan of the next one:
``πθ(s_{k+1})`` by the warm-started active-set solver verified with the KKT check of
:class:`lqmpc.LinearMPC` (:func:`lqmpc.kernels.fused._solve_mpc`), ``J = ∇θπθ(s_{k+1})``
(``eq:dpolicy_dtheta``) from the condensed KKT system on its active set
(:func:`lqmpc.kernels.dpolicy.dpolicy_point_nb`, the kernel of
:meth:`LinearMPC.policy_sensitivity`) and the exploration
``e₊ = κ e + σ ξ_k``, ``a = sat(u0⋆ + e₊)`` (Ornstein–Uhlenbeck with ``κ = 1 − θ_OU``;
``κ = 0`` is the Gaussian strategy) with ``ξ_k`` drawn by the driver.

The loop stops after the plant step of a step at which the actor is due (the critic's fit
and the actor's step are the driver's, :mod:`lqmpc.learning.compiled_dpg`), and before
anything it cannot take exactly: an unverified solve or a singular KKT matrix leaves the
plan of that step to the Python path. The driver records the critic's samples from the
block's outputs.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit
from .activeset import as_workspace
from .condense import cond_workspace
from .dpolicy import DP_OK, dpolicy_point_nb
from .fused import _solve_mpc, _theta_qp, plant_cost_nb, plant_next_nb, structure_ranges

__all__ = ["HAVE_NUMBA", "DPG_DONE", "DPG_DUE", "DPG_PLAN_PYTHON", "DPG_STEP_PYTHON", "fused_dpg",
           "explore_numpy", "explore_nb", "plant_numpy", "plant_nb"]

#: Exit codes: every step taken and the next action planned / the actor is due after the
#: last step taken (its plan follows the actor step) / the plan after the last step taken
#: (or, with no step taken, the pending plan) must be made by the Python path / the Python
#: path takes the whole next step (θ's QP cannot be condensed here).
DPG_DONE, DPG_DUE, DPG_PLAN_PYTHON, DPG_STEP_PYTHON = 0, 1, 2, 3


def explore_numpy(u0, e, xi, scale, keep, kind, u_lb, u_ub, act):
    """Next action of the exploration ``kind`` (numpy twin of :func:`explore_nb`).

    ``kind`` 0: ``a = sat(u0)``; 1: ``e ← κ e + σ ξ``, ``a = sat(u0 + e)`` (``e`` updated in
    place; ``κ = keep``). Writes ``act``.
    """
    if kind:
        e[:] = keep * e + scale * xi
        act[:] = np.minimum(np.maximum(u0 + e, u_lb), u_ub)
    else:
        act[:] = np.minimum(np.maximum(u0, u_lb), u_ub)


@njit
def explore_nb(u0, e, xi, scale, keep, kind, u_lb, u_ub, act):  # pragma: no cover - compiled
    """Compiled :func:`explore_numpy` (the operations of ``ornstein_uhlenbeck``'s ``sample``)."""
    for i in range(act.size):
        v = u0[i]
        if kind:
            e[i] = keep * e[i] + scale[i] * xi[i]
            v = u0[i] + e[i]
        act[i] = min(max(v, u_lb[i]), u_ub[i])


def plant_numpy(A, B, Q, R, lb, ub, w, ulb, uub, act, noise, s, a, s_next):
    """Plant step of :class:`~lqmpc.envs.LinearSystemEnv`: ``L(s, a)`` (numpy twin).

    ``a = sat(act)`` to the plant's input bounds, ``s_next = A s + B a + noise``; the cost is
    ``sᵀQs + aᵀRa + wᵀ[max(0, lb − s); max(0, s − ub)]``.
    """
    a[:] = np.minimum(np.maximum(act, ulb), uub)
    n = s.size
    pen = float(w[:n] @ np.maximum(0.0, lb - s) + w[n:] @ np.maximum(0.0, s - ub))
    s_next[:] = A @ s + B @ a + noise
    return float(s @ Q @ s + a @ R @ a) + pen


@njit
def plant_nb(A, B, Q, R, lb, ub, w, ulb, uub, act, noise, s, a,
             s_next):  # pragma: no cover - compiled
    """Compiled :func:`plant_numpy` (the summation order of ``LinearSystemEnv.step``)."""
    nu = a.size
    for i in range(nu):
        a[i] = min(max(act[i], ulb[i]), uub[i])
    L = plant_cost_nb(s, a, Q, R, w, lb, ub)
    plant_next_nb(A, B, s, a, noise, s_next)
    return L


@njit
def _plan(s, qp, sv, dp, tol, Nu, ns, nu, gidx, J, pi, plan, counts
          ):  # pragma: no cover - compiled
    """πθ(s) and ``J = ∇θπθ(s)`` into ``pi``, ``J``, ``plan``: False if the solve or J fails."""
    P, C, cend, q0, Qs, LS_all, lo0, hi0, eqV, c0, cs, Css_half = qp
    fv, pv, zv, yv, qw, low, hiw, statw, wsV, rg, a_dummy = sv
    Phi, Gam, cvec, M, rstage, rstate, H_l, h_l, f, H_Vf, h_Vf, gpow, disc_f, dout = dp
    ok, _, _, it = _solve_mpc(P, C, cend, q0, Qs, LS_all, lo0, hi0, eqV, c0, cs, Css_half, s,
                              a_dummy, False, Nu, ns, nu, fv, pv, tol, zv, yv, qw, low, hiw,
                              statw, wsV, rg)
    counts[3] += it
    if not ok:
        return False
    st = dpolicy_point_nb(s, zv, yv, P, C, LS_all, lo0, hi0, eqV, tol, Phi, Gam, cvec, M,
                          rstage, rstate, ns, H_l, h_l, f, H_Vf, h_Vf, gpow, disc_f, dout)
    if st != DP_OK:
        return False
    for i in range(gidx.size):
        for j in range(nu):
            J[i, j] = dout[j, gidx[i]]
            if not np.isfinite(J[i, j]):
                return False
    for i in range(nu):
        pi[i] = zv[i]
    for i in range(Nu):
        plan[i] = zv[i]
    return True


@njit
def _fused_dpg(K, plan_first, iconf, fconf, s, act, e_ou, pi, J, vec, plan, fxV, posV,
               counts, envA, envB, envQ, envR, envlb, envub, envw, envulb, envuub, noise, xi,
               xscale, gpow, disc_f, x_lb_nom, x_ub_nom, rows_x, row_state, row_stage, w_lin,
               w_quad, lb_t, ub_t, consts_t, u_lb, u_ub, fixed_full, src1, src2, offs, gidx,
               out_s, out_a, out_L, out_pi, out_J, out_flags):  # pragma: no cover - compiled
    """Take up to ``K`` steps with the fixed θ ``vec``: ``(steps taken, exit code)``.

    ``iconf = (nx, nu, Nu, ns, steps before the block, frequency, skip_first, exploration
    kind, flags of the action the first step applies)``; ``fconf = (tol, κ)``. With
    ``plan_first`` the block first plans the action of ``s`` (the step before ended with an
    actor step). In and out: ``s``, ``act``, ``e_ou``, ``pi``, ``J``, ``plan`` (the state
    after the last complete step) and the working set ``fxV``, ``posV``. ``counts``: steps,
    explored moves, plans (draws of ``xi`` used), active-set iterations, fallback actions,
    -, condensings. The outputs of step ``k``: ``out_s[k]`` (its state), ``out_a[k]``,
    ``out_L[k]``, ``out_pi[k]``, ``out_J[k]`` (πθ and J at that state), ``out_flags[k]``.
    """
    nx, nu, Nu, ns = iconf[0], iconf[1], iconf[2], iconf[3]
    steps0, freq, skip, xkind, applied = iconf[4], iconf[5], iconf[6], iconf[7], iconf[8]
    tol, keep = fconf[0], fconf[1]
    n = Nu + ns
    ntot = n + 2 * ns
    nz = nx + nu
    N = gpow.size - 1
    full = fixed_full.copy()
    consts = consts_t.copy()
    cws = cond_workspace(nx, nu, N, ns)
    wsV = as_workspace(Nu, ns)
    lfQ = np.empty(Nu + 1, np.int64)
    rg = structure_ranges(Nu, ns)
    H_l = np.empty((nz, nz))
    h_l = np.empty(nz)
    f = np.empty(nz)
    H_Vf = np.empty((nx, nx))
    h_Vf = np.empty(nx)
    fld = (np.empty((nx, nx)), np.empty(nx), H_l, h_l, f, H_Vf, h_Vf, np.empty((nx, nx)),
           np.empty((nx, nu)), np.empty(nx), np.empty(nx), np.empty(nx))
    mpct = (gpow, disc_f, x_lb_nom, x_ub_nom, rows_x, row_state, w_lin, w_quad, lb_t, ub_t)
    c0, ok = _theta_qp(vec, full, src1, src2, offs, nx, nu, Nu, ns, fld, consts, mpct, cws,
                       wsV[10], wsV[18], lfQ, rg, np.empty(nx), np.empty(nx), counts)
    if not ok:
        return 0, DPG_PLAN_PYTHON if plan_first else DPG_STEP_PYTHON
    qp = (cws[17], cws[20], cws[21], cws[19], cws[18], cws[22], cws[23], cws[24], cws[25], c0,
          cws[27], cws[28])
    sv = (fxV, posV, np.zeros(n), np.zeros(ntot), np.empty(n), np.empty(ntot),
          np.empty(ntot), np.empty(n + ntot), wsV, rg, np.zeros(nu))
    dp = (cws[4], cws[3], cws[5], cws[2], row_stage, row_state, H_l, h_l, f, H_Vf, h_Vf, gpow,
          disc_f, np.empty((nu, offs[16])))
    s_next = np.empty(nx)
    a = np.empty(nu)
    if plan_first:
        if not _plan(s, qp, sv, dp, tol, Nu, ns, nu, gidx, J, pi, plan, counts):
            return 0, DPG_PLAN_PYTHON
        explore_nb(pi, e_ou, xi[counts[2]], xscale, keep, xkind, u_lb, u_ub, act)
        counts[2] += 1
        applied = 32 if xkind else 0
    for k in range(K):
        # ---- the plant step with the planned action (LinearSystemEnv.step)
        L = plant_nb(envA, envB, envQ, envR, envlb, envub, envw, envulb, envuub, act, noise[k],
                     s, a, s_next)
        for i in range(nx):
            out_s[k, i] = s[i]
            s[i] = s_next[i]
        for i in range(nu):
            out_a[k, i] = a[i]
            out_pi[k, i] = pi[i]
        for i in range(gidx.size):
            for j in range(nu):
                out_J[k, i, j] = J[i, j]
        out_L[k] = L
        out_flags[k] = applied
        if applied & 32:  # FLAG_EXPLORED
            counts[1] += 1
        if applied & 16:  # FLAG_FALLBACK
            counts[4] += 1
        st = steps0 + counts[0] + 1
        counts[0] += 1
        if st > skip and (st - skip) % freq == 0:
            return k + 1, DPG_DUE  # the driver steps the actor, the next block plans
        # ---- πθ(s_{k+1}), J_{k+1} and the next action
        if not _plan(s, qp, sv, dp, tol, Nu, ns, nu, gidx, J, pi, plan, counts):
            return k + 1, DPG_PLAN_PYTHON
        explore_nb(pi, e_ou, xi[counts[2]], xscale, keep, xkind, u_lb, u_ub, act)
        counts[2] += 1
        applied = 32 if xkind else 0
    iconf[8] = applied
    return K, DPG_DONE


fused_dpg = _fused_dpg if HAVE_NUMBA else None
