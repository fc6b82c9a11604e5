"""Batched Vθ/Qθ solves of the condensed linear MPC and their derivatives (compiled, GIL-free).

:func:`solve_chunk` solves samples ``i0..i1-1`` of a batch of states (and actions for Qθ)
for one assembled condensed QP (one θ): per sample the QP vectors, a **cold** solve by the
active-set solver of :mod:`lqmpc.kernels.activeset` (every sample starts from the same
working-set guess and the Cholesky factor is recomputed, so a sample's numbers depend on
that sample only — not on the chunking, the order or the number of threads), the KKT
verification of :func:`lqmpc.kernels.kkt.kkt_ranges`, the closed-form stage-0 terms and the
acceptance test of :mod:`lqmpc.mpc.verify` (:func:`lqmpc.kernels.kkt.kkt_relative_nb` and
:func:`lqmpc.kernels.verify.check_point_nb`, the same thresholds). :func:`derivs_chunk` adds
∇θℒ (:func:`lqmpc.kernels.grad.grad_condensed`) and ∂u0/∂θ
(:func:`lqmpc.kernels.dpolicy.dpolicy_point_nb`) of the accepted samples.

Both are compiled with ``nogil=True``: :mod:`lqmpc.mpc.batch` runs chunks on threads. They
are compositions of kernels that each have a numpy twin; without numba the batch is the
per-sample loop over the scheme's own pipeline (:mod:`lqmpc.mpc.batch`).
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit
from .activeset import as_workspace
from .condense import stage0_nb
from .dpolicy import dpolicy_point_nb
from .fused import _solve_mpc, structure_ranges
from .grad import grad_condensed
from .kkt import kkt_relative_nb
from .verify import check_point_nb

__all__ = ["solve_chunk", "derivs_chunk", "HAVE_NUMBA", "B_ACCEPTED", "B_SOLVER",
           "B_REJECTED"]

#: Per-sample outcomes of :func:`solve_chunk`: accepted / the solver or the KKT check failed /
#: the acceptance test rejected the point.
B_ACCEPTED, B_SOLVER, B_REJECTED = 0, 1, 2


@njit
def _cold_guess(S, i, LS_all, lo0, hi0, Nu, ns, n, fx, pos):  # pragma: no cover - compiled
    """Write the cold working-set guess of sample ``i`` (``default_pos``) into ``fx``, ``pos``.

    Every input free, every row where its penalty is flat.
    """
    nx = S.shape[1]
    for j in range(Nu):
        fx[j] = 0
    for r in range(ns):
        sh = 0.0
        for j in range(nx):
            sh += LS_all[n + r, j] * S[i, j]
        rl = lo0[n + r] + sh
        sh = 0.0
        for j in range(nx):
            sh += LS_all[n + ns + r, j] * S[i, j]
        rh = hi0[n + ns + r] + sh
        lf = rl > -np.inf
        hf = rh < np.inf
        pos[r] = 2 if (lf and ((hf and rl < rh) or not hf)) else 0


@njit
def solve_chunk(i0, i1, S, Aq, is_q, P, C, cend, q0, Qs, LS_all, lo0, hi0, eq, c0, cs,
                Css_half, Nu, ns, nu, tol, x0c, lo_x0, hi_x0, w_x0, w2_x0, layout, K0, model,
                cost, stages, accept_f, soft_f, out_z, out_y, out_val, out_code, out_weak,
                out_it, out_mu0):  # pragma: no cover - compiled
    """Solve samples ``i0 ≤ i < i1`` (see the module docstring); results in the ``out_*``.

    ``S`` (and ``Aq`` for Qθ, ``is_q``): states and actions; ``P … Css_half``: the assembled
    QP and its affine maps in ``s`` (the compiled assembly's ``extra``); ``x0c``: whether the
    stage-0 bounds ``[lo_x0, hi_x0]`` (weights ``w_x0``, ``w2_x0``) exist; ``layout, K0,
    model, cost, stages``: the acceptance test's data (:func:`lqmpc.mpc.verify.accept`);
    ``accept_f``, ``soft_f``: its thresholds. ``out_code[i]``: :data:`B_ACCEPTED`,
    :data:`B_SOLVER` or :data:`B_REJECTED`; ``out_mu0[i]``: the stage-0 multipliers
    ``(μ_lb0, μ_ub0)``.
    """
    n = Nu + ns
    ntot = n + 2 * ns
    nx = S.shape[1]
    ws = as_workspace(Nu, ns)
    lfree = ws[18]
    rg = structure_ranges(Nu, ns)
    for r in range(2 * ns):
        rg[3][r] = cend[r % ns]
    q = np.empty(n)
    lo = np.empty(ntot)
    hi = np.empty(ntot)
    stat = np.empty(n + ntot)
    fx = np.empty(Nu, np.int64)
    pos = np.empty(ns, np.int64)
    a = np.empty(nu)
    s = np.empty(nx)
    zero_nx = np.zeros(nx)
    thr = accept_f * tol
    for i in range(i0, i1):
        for j in range(nx):
            s[j] = S[i, j]
        if is_q:
            for j in range(nu):
                a[j] = Aq[i, j]
        else:
            for j in range(nu):
                a[j] = np.nan
        z = out_z[i]
        y = out_y[i]
        it = 0
        # a cold start with the solver's usual repairs; a failed one (a dependent working
        # set, the iteration limit, a point the KKT check refuses) is tried again, cold, with
        # as many repairs as iterations, before the sample goes to the scheme's pipeline
        for n_repair in (4, 3 * n + 10):
            _cold_guess(S, i, LS_all, lo0, hi0, Nu, ns, n, fx, pos)
            lfree[0] = -1  # refactorise: the numbers of this sample only
            ok, val, weak, its = _solve_mpc(P, C, cend, q0, Qs, LS_all, lo0, hi0, eq, c0, cs,
                                            Css_half, s, a, is_q, Nu, ns, nu, fx, pos, tol,
                                            z, y, q, lo, hi, stat, ws, rg, n_repair)
            it += its
            if ok:
                break
        out_it[i] = it
        if not ok:
            out_code[i] = B_SOLVER
            out_val[i] = np.nan
            continue
        if x0c:
            sigma0, ml0, mu0, cost0, w0 = stage0_nb(lo_x0, hi_x0, w_x0, w2_x0, s)
        else:
            sigma0, ml0, mu0, cost0, w0 = zero_nx, zero_nx, zero_nx, 0.0, 0
        value = val + cost0
        for j in range(nx):
            out_mu0[i, 0, j] = ml0[j]
            out_mu0[i, 1, j] = mu0[j]
        out_weak[i] = weak + w0
        out_val[i] = value
        # the acceptance test (lqmpc.mpc.verify.accept, same order and thresholds)
        st, gap = kkt_relative_nb(P, C, q, lo, hi, z, y, n)
        code = B_ACCEPTED
        if not (np.isfinite(value) and np.isfinite(st)):
            code = B_REJECTED
        else:
            J, scale, dyn, inp, soft = check_point_nb(s, z, layout, K0, sigma0, model, cost,
                                                      stages, False, a)
            if not (st <= thr and dyn <= thr and inp <= thr
                    and gap <= thr * (scale + 1e-300)
                    and soft <= soft_f * tol * (scale + 1e-300)
                    and abs(value - J) <= thr * (scale + 1e-300)):
                code = B_REJECTED
        out_code[i] = code


@njit
def derivs_chunk(i0, i1, S, want, out_z, out_y, out_mu0, P, C, LS_all, lo0, hi0, eqV, tol,
                 Phi, Gam, cvec, M, rstage, rstate, ns, H_l, h_l, f, H_Vf, h_Vf, g, df,
                 no_gain, want_grad, want_sens, out_g, out_sens,
                 out_sstat):  # pragma: no cover - compiled
    """∇θℒ and ∂u0/∂θ of the samples ``i0 ≤ i < i1`` with ``want[i]``.

    Into ``out_g[i]`` and ``out_sens[i]`` (status ``out_sstat[i]``), every θ field in
    canonical order (see the module docstring).
    """
    Nu = Gam.shape[1]
    n = out_z.shape[1]
    for i in range(i0, i1):
        if not want[i]:
            continue
        s = S[i]
        z = out_z[i]
        y = out_y[i]
        if want_grad:
            grad_condensed(s, z[:Nu], Phi, Gam, cvec, M, no_gain, y[n:], rstage, rstate, ns,
                           out_mu0[i, 0], out_mu0[i, 1], H_l, h_l, f, H_Vf, h_Vf, g, df,
                           out_g[i])
        if want_sens:
            out_sstat[i] = dpolicy_point_nb(s, z, y, P, C, LS_all, lo0, hi0, eqV, tol, Phi,
                                            Gam, cvec, M, rstage, rstate, ns, H_l, h_l, f,
                                            H_Vf, h_Vf, g, df, out_sens[i])
