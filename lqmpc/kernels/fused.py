"""The compiled on-policy Q-learning loop (``QLearning(backend="compiled")``).

One call takes a block of learning steps: the per-θ condensing
(:func:`lqmpc.kernels.condense.condense_into`), the Qθ and Vθ solves by the warm-started
active-set solver (:mod:`lqmpc.kernels.activeset`) verified with the shared KKT test
(:func:`lqmpc.kernels.kkt.kkt_ranges` on the condensed structure), ∇θQ
(:func:`lqmpc.kernels.grad.grad_condensed`), the TD error, the rule, the plant step and the
next action ``sat(πθ(s) + d_k)`` with the exploration ``d_k`` drawn by the driver (``xflag[k]``
says whether step ``k`` explores; ``aflag`` carries the fallback/exploration flags of the
action the next step applies, in and out).
The loop allocates its arrays once per block; each of the Qθ and Vθ solves has its own
active-set workspace, whose Cholesky factor of the free block of ``P_uu`` is reused while the
free set stays the same (the Vθ one starts from the factor of the condition check). The
driver is :mod:`lqmpc.learning.compiled`.
"""

from __future__ import annotations

import numpy as np

from ._numba import HAVE_NUMBA, njit
from .activeset import AS_OPTIMAL, _bwd, _chol, _fwd, as_solve_ws, as_workspace
from .condense import cond_workspace, condense_into, stage0_nb
from .grad import grad_condensed
from .kkt import kkt_ranges

__all__ = ["HAVE_NUMBA", "RUN_DONE", "RUN_PYTHON_STEP", "fused_q_learning", "structure_ranges"]

#: Fused-loop exit codes: all steps taken / the next step must be taken by the Python path.
RUN_DONE, RUN_PYTHON_STEP = 0, 1


@njit
def structure_ranges(Nu, ns):  # pragma: no cover - compiled
    """Column ranges of the condensed QP (no prestabilisation) for :func:`kkt_ranges`.

    ``P`` is zero outside its input block and its slack diagonal; row ``r`` of ``C`` holds
    inputs (the end ``c_hi1[r]`` is set from ``cend`` after each condensing) and the slack
    column ``Nu + r mod ns``.
    """
    n = Nu + ns
    m = 2 * ns
    p_lo = np.zeros(n, np.int64)
    p_hi = np.empty(n, np.int64)
    for i in range(n):
        if i < Nu:
            p_hi[i] = Nu
        else:
            p_lo[i] = i
            p_hi[i] = i + 1
    c_lo1 = np.zeros(m, np.int64)
    c_hi1 = np.full(m, Nu, np.int64)
    c_lo2 = np.empty(m, np.int64)
    c_hi2 = np.empty(m, np.int64)
    for r in range(m):
        c_lo2[r] = Nu + r % ns
        c_hi2[r] = Nu + r % ns + 1
    return p_lo, p_hi, c_lo1, c_hi1, c_lo2, c_hi2


@njit
def _fields_into(full, offs, nx, nu, H_lam, h_lam, H_l, h_l, f, H_Vf, h_Vf, A, B, b, x_lb,
                 x_ub):  # pragma: no cover - compiled
    """Copy the θ fields of the canonical full flat vector into the given arrays."""
    nz = nx + nu
    for i in range(nx):
        h_lam[i] = full[offs[2] + i]
        h_Vf[i] = full[offs[9] + i]
        b[i] = full[offs[13] + i]
        x_lb[i] = full[offs[14] + i]
        x_ub[i] = full[offs[15] + i]
        for j in range(nx):
            H_lam[i, j] = full[offs[1] + i * nx + j]
            H_Vf[i, j] = full[offs[8] + i * nx + j]
            A[i, j] = full[offs[11] + i * nx + j]
        for j in range(nu):
            B[i, j] = full[offs[12] + i * nu + j]
    for i in range(nz):
        h_l[i] = full[offs[5] + i]
        f[i] = full[offs[7] + i]
        for j in range(nz):
            H_l[i, j] = full[offs[4] + i * nz + j]

# ------------------------------------------------------------------ the fused loop

@njit
def _solve_mpc(P, C, cend, q0, Qs, LS_all, lo0, hi0, eq, c0, cs, Css_half, s, a, is_q, Nu, ns,
               nu, fx, pos, tol, z, y, q, lo, hi, stat, ws, rg, n_repair=4
               ):  # pragma: no cover - compiled
    """Vθ(s) or Qθ(s, a) of the assembled QP: ``(ok, quad + const, n_weak, iterations)``.

    ``q``, ``lo``, ``hi``, ``stat``: work vectors (``stat`` of length ``2n + 2 ns``, see
    :func:`~lqmpc.kernels.kkt.kkt_ranges`); ``ws``: :func:`~lqmpc.kernels.activeset.as_workspace`;
    ``rg``: the column ranges of the condensed structure (see :func:`structure_ranges`);
    ``n_repair``: the active-set solver's repairs of the guessed working set.
    """
    n = Nu + ns
    ntot = n + 2 * ns
    nx = s.size
    for i in range(n):
        acc = q0[i]
        for j in range(nx):
            acc += Qs[i, j] * s[j]
        q[i] = acc
    for i in range(ntot):
        sh = 0.0
        for j in range(nx):
            sh += LS_all[i, j] * s[j]
        lo[i] = lo0[i] + sh
        hi[i] = hi0[i] + sh
    if is_q:
        for i in range(nu):
            lo[i] = a[i]
            hi[i] = a[i]
    const = c0
    for i in range(nx):
        acc = cs[i]
        for j in range(nx):
            acc += Css_half[i, j] * s[j]
        const += s[i] * acc
    st, it = as_solve_ws(P, C, cend, q, lo, hi, Nu, ns, fx, pos, 3 * n + 10, z, y, n_repair, ws)
    if st != AS_OPTIMAL:
        return False, np.nan, 0, it
    res, nweak, quad = kkt_ranges(P, C, q, lo, hi, eq, z, y, n, tol, rg[0], rg[1], rg[2], rg[3],
                                  rg[4], rg[5], stat)
    if not res <= 100.0 * tol:
        return False, np.nan, 0, it
    return True, quad + const, nweak, it

@njit
def _reg_chol(H, beta, growth, L):  # pragma: no cover - compiled
    """:func:`lqmpc.learning.rules.regularised_cholesky` (same shift sequence).

    Only the lower triangle of ``L`` is written (and read by :func:`_fwd`/:func:`_bwd`).
    """
    n = H.shape[0]
    idx = np.arange(n)
    dmin = np.inf
    for i in range(n):
        dmin = min(dmin, H[i, i])
    tau = 0.0 if dmin > 0 else -dmin + beta
    for _ in range(1000):
        if _chol(H, idx, n, L, tau):
            return True, tau
        tau = max(growth * tau, beta)
    return False, tau

@njit
def _theta_qp(vec, full, src1, src2, offs, nx, nu, Nu, ns, fld, consts, mpct, cws, LV, lfV,
              lfQ, rg, lo_x0, hi_x0, counts):  # pragma: no cover - compiled
    """θ's fields and its condensed QP into ``cws``: ``(c0, ok)`` (ok: ``Puu`` well conditioned).

    ``Puu``'s Cholesky factor (the condition check) becomes the V solve's factor while all
    inputs are free: the same numbers as ``_chol`` would compute.
    """
    H_lam, h_lam, H_l, h_l, f, H_Vf, h_Vf, A, B, b, x_lb, x_ub = fld
    gpow, disc_f, x_lb_nom, x_ub_nom, rows_x, row_state, w_lin, w_quad, lb_t, ub_t = mpct
    for i in range(full.size):
        if src1[i] >= 0:
            full[i] = 0.5 * (vec[src1[i]] + vec[src2[i]])
    _fields_into(full, offs, nx, nu, H_lam, h_lam, H_l, h_l, f, H_Vf, h_Vf, A, B,
                 b, x_lb, x_ub)
    consts[0] = full[offs[0]]
    consts[1] = full[offs[3]]
    consts[2] = full[offs[6]]
    consts[3] = full[offs[10]]
    lfV[0] = -1
    lfQ[0] = -1
    c0, cond = condense_into(
        A, B, b, H_l, h_l, f, H_Vf, h_Vf, gpow, disc_f, x_lb_nom, x_lb,
        x_ub_nom, x_ub, rows_x, row_state, w_lin, w_quad, lb_t, ub_t, h_lam,
        H_lam, consts, cws, LV)
    counts[6] += 1
    cend = cws[21]
    for r in range(2 * ns):
        rg[3][r] = cend[r % ns]
    if not cond < 1e15:
        return c0, False
    lfV[0] = Nu
    for i in range(Nu):
        lfV[1 + i] = i
    for i in range(nx):
        lo_x0[i] = x_lb_nom[i] + x_lb[i]
        hi_x0[i] = x_ub_nom[i] + x_ub[i]
    return c0, True

@njit
def _snapshot(cws, qb):  # pragma: no cover - compiled
    """Copy the V solve's data of the condensed QP in ``cws`` into ``qb`` (the behaviour QP)."""
    P, C, cend, q0, Qs, LS_all, lo0, hi0, eqV, cs, Css_half = qb
    P[:] = cws[17]
    Qs[:] = cws[18]
    q0[:] = cws[19]
    C[:] = cws[20]
    cend[:] = cws[21]
    LS_all[:] = cws[22]
    lo0[:] = cws[23]
    hi0[:] = cws[24]
    eqV[:] = cws[25]
    cs[:] = cws[27]
    Css_half[:] = cws[28]

@njit
def plant_cost_nb(s, a, Q, R, w, lb, ub):  # pragma: no cover - compiled
    """Return the plant's stage cost ``sᵀQs + aᵀRa + wᵀ[max(0, lb − s); max(0, s − ub)]``.

    In the summation order of :meth:`lqmpc.envs.LinearSystemEnv.step`; shared by the
    compiled learning loops.
    """
    nx = s.size
    nu = a.size
    L = 0.0
    for j in range(nx):
        acc = 0.0
        for i in range(nx):
            acc += s[i] * Q[i, j]
        L += acc * s[j]
    for j in range(nu):
        acc = 0.0
        for i in range(nu):
            acc += a[i] * R[i, j]
        L += acc * a[j]
    pen = 0.0
    for i in range(nx):
        pen += w[i] * max(0.0, lb[i] - s[i])
    for i in range(nx):
        pen += w[nx + i] * max(0.0, s[i] - ub[i])
    return L + pen


@njit
def plant_next_nb(A, B, s, a, noise, s_next):  # pragma: no cover - compiled
    """``s_next = (A s + B a) + noise`` in the summation order of ``LinearSystemEnv.step``."""
    nx = s.size
    nu = a.size
    for i in range(nx):
        acc = 0.0
        for j in range(nx):
            acc += A[i, j] * s[j]
        acc2 = 0.0
        for j in range(nu):
            acc2 += B[i, j] * a[j]
        s_next[i] = (acc + acc2) + noise[i]


@njit
def _fused(K, iconf, fconf, s, act, vec, plan, rule_count, rule_shift, Hbar, fxV, posV,
           fxQ, posQ, counts, envA, envB, envQ, envR, envlb, envub, envw, envulb, envuub,
           noise, xflag, xdelta, aflag, bconf, bvec, bprev, gpow, disc_f, x_lb_nom, x_ub_nom,
           rows_x, row_state,
           row_stage, w_lin, w_quad, lb_t, ub_t, consts_t, u_lb, u_ub, w_x0, w2_x0, fixed_full,
           src1, src2, offs, gidx, out_s, out_a, out_L, out_td, out_flags,
           out_theta):  # pragma: no cover - compiled
    nx, nu, Nu, ns, nl = iconf[0], iconf[1], iconf[3], iconf[4], iconf[5]
    constrain_x0, rule_kind, allow_sub = iconf[6], iconf[7], iconf[8]
    gamma, tol, lr, beta, averaging, growth, max_abs = (
        fconf[0], fconf[1], fconf[2], fconf[3], fconf[4], fconf[5], fconf[6])
    n = Nu + ns
    ntot = n + 2 * ns
    full = fixed_full.copy()
    consts = consts_t.copy()
    N = gpow.size - 1
    nz = nx + nu
    # work arrays, allocated once per block
    cws = cond_workspace(nx, nu, N, ns)
    (_, _, M, Gam, Phi, cvec, _, _, _, _, _, _, _, _, _, _, _, P, Qs, q0, C, cend, LS_all,
     lo0, hi0, eqV, eqQ, cs, Css_half) = cws
    wsQ = as_workspace(Nu, ns)
    wsV = as_workspace(Nu, ns)
    LV = wsV[10]
    lfV = wsV[18]
    lfQ = wsQ[18]
    qw = np.empty(n)
    low = np.empty(ntot)
    hiw = np.empty(ntot)
    statw = np.empty(n + ntot)  # kkt_ranges' work vector
    rg = structure_ranges(Nu, ns)
    H_lam = np.empty((nx, nx))
    h_lam = np.empty(nx)
    H_l = np.empty((nz, nz))
    h_l = np.empty(nz)
    f = np.empty(nz)
    H_Vf = np.empty((nx, nx))
    h_Vf = np.empty(nx)
    A = np.empty((nx, nx))
    B = np.empty((nx, nu))
    b = np.empty(nx)
    x_lb = np.empty(nx)
    x_ub = np.empty(nx)
    lo_x0 = np.empty(nx)
    hi_x0 = np.empty(nx)
    upd = np.empty(nl)
    H = np.empty((nl, nl))
    new_vec = np.empty(nl)
    c0 = 0.0
    zq = np.zeros(n)
    yq = np.zeros(ntot)
    zv = np.zeros(n)
    yv = np.zeros(ntot)
    gfull = np.empty(offs[16])
    g = np.empty(nl)
    a = np.empty(nu)
    s_next = np.empty(nx)
    Lr = np.zeros((nl, nl))
    Hb_new = np.zeros((nl, nl))
    shift = 0.0
    no_gain = np.zeros((0, nx))
    zeros_nx = np.zeros(nx)
    fq = fxQ.copy()
    pq = posQ.copy()
    fv = fxV.copy()
    pv = posV.copy()
    fld = (H_lam, h_lam, H_l, h_l, f, H_Vf, h_Vf, A, B, b, x_lb, x_ub)
    mpct = (gpow, disc_f, x_lb_nom, x_ub_nom, rows_x, row_state, w_lin, w_quad, lb_t, ub_t)
    # batch mode (bconf = (frequency, skip_first, steps before the block); frequency 0:
    # on-policy): the behaviour θ_b's QP, its V solve's work arrays and warm start
    freq, skip, steps0 = bconf[0], bconf[1], bconf[2]
    batch = freq > 0
    qb = (np.empty_like(P), np.empty_like(C), np.empty_like(cend), np.empty_like(q0),
          np.empty_like(Qs), np.empty_like(LS_all), np.empty_like(lo0), np.empty_like(hi0),
          np.empty_like(eqV), np.empty_like(cs), np.empty_like(Css_half))
    wsB = as_workspace(Nu, ns)
    rgB = structure_ranges(Nu, ns)
    zb = np.zeros(n)
    yb = np.zeros(ntot)
    fb = fxV.copy()
    pb = posV.copy()
    c0b = 0.0
    if batch:
        c0b, ok = _theta_qp(bvec, full, src1, src2, offs, nx, nu, Nu, ns, fld, consts, mpct,
                            cws, LV, lfV, lfQ, rgB, lo_x0, hi_x0, counts)
        if not ok:
            return 0, RUN_PYTHON_STEP
        _snapshot(cws, qb)
    zp = zb if batch else zv  # the solve the next action is planned from
    dirty = True
    applied = aflag[0]  # FLAG_FALLBACK/FLAG_EXPLORED of the action the next step applies
    for k in range(K):
        # ---- θ_k: fields and the condensed QP (once per θ)
        if dirty:
            c0, ok = _theta_qp(vec, full, src1, src2, offs, nx, nu, Nu, ns, fld, consts,
                               mpct, cws, LV, lfV, lfQ, rg, lo_x0, hi_x0, counts)
            if not ok:
                return k, RUN_PYTHON_STEP  # Python raises DivergenceError
            dirty = False
        # ---- plant step (LinearSystemEnv.step with a quadratic stage cost)
        for i in range(nu):
            a[i] = min(max(act[i], envulb[i]), envuub[i])
            if a[i] < u_lb[i] or a[i] > u_ub[i]:
                return k, RUN_PYTHON_STEP  # Qθ infeasible: the Python path reports it
        L = plant_cost_nb(s, a, envQ, envR, envw, envlb, envub)
        plant_next_nb(envA, envB, s, a, noise[k], s_next)
        # ---- Qθ(s_k, a_k) warm-started from the last Vθ's working set, then Vθ(s_{k+1})
        for i in range(Nu):
            fq[i] = fv[i]
        for r in range(ns):
            pq[r] = pv[r]
        ok_q, quad_q, weak_q, it_q = _solve_mpc(
            P, C, cend, q0, Qs, LS_all, lo0, hi0, eqQ, c0, cs, Css_half, s, a, True, Nu,
            ns, nu, fq, pq, tol, zq, yq, qw, low, hiw, statw, wsQ, rg)
        counts[4] += it_q
        if not ok_q:
            return k, RUN_PYTHON_STEP
        ok_v, quad_v, weak_v, it_v = _solve_mpc(
            P, C, cend, q0, Qs, LS_all, lo0, hi0, eqV, c0, cs, Css_half, s_next, a, False,
            Nu, ns, nu, fv, pv, tol, zv, yv, qw, low, hiw, statw, wsV, rg)
        counts[5] += it_v
        if not ok_v:
            return k, RUN_PYTHON_STEP
        if constrain_x0:
            _, mlq, muq, cost0q, w0q = stage0_nb(lo_x0, hi_x0, w_x0, w2_x0, s)
            _, _, _, cost0v, _ = stage0_nb(lo_x0, hi_x0, w_x0, w2_x0, s_next)
        else:
            mlq, muq, cost0q, w0q, cost0v = zeros_nx, zeros_nx, 0.0, 0, 0.0
        Qval = quad_q + cost0q
        Vval = quad_v + cost0v
        weak_q += w0q
        if not (np.isfinite(Qval) and np.isfinite(Vval)):
            return k, RUN_PYTHON_STEP
        # ---- TD error, ∇θQ and the rule
        flags = applied
        tau = L + gamma * Vval - Qval
        updated = False
        have_g = True
        if weak_q > 0 and not allow_sub:
            have_g = False
            flags |= 8  # FLAG_SKIPPED
        elif weak_q > 0:
            flags |= 4  # FLAG_SUBGRADIENT
        if have_g:
            grad_condensed(s, zq[:Nu], Phi, Gam, cvec, M, no_gain, yq[n:], row_stage,
                           row_state, ns, mlq, muq, H_l, h_l, f, H_Vf, h_Vf, gpow,
                           disc_f, gfull)
            finite = np.isfinite(tau)
            for i in range(nl):
                g[i] = gfull[gidx[i]]
                if not np.isfinite(g[i]):
                    finite = False
            if finite:
                for i in range(nl):
                    upd[i] = -tau * g[i]
                gg = 0.0
                if rule_kind == 1 and averaging == 0.0 and beta > 0.0 and nl >= 2:
                    for i in range(nl):
                        gg += g[i] * g[i]
                if rule_kind == 1 and gg > 0.0 and gg <= 1e8 * beta:
                    # H = ggᵀ, rank one with n ≥ 2: regularised_cholesky tries τ = 0 only
                    # if every g_i ≠ 0, and H is then singular, so its shift is β; H + βI
                    # is well conditioned here (‖g‖²/β ≤ 1e8: its Cholesky cannot fail),
                    # and the step is (ggᵀ + βI)⁻¹u = u / (‖g‖² + β) for u ∥ g
                    # (Sherman–Morrison; the formula of rules.newton's docstring)
                    shift = beta
                    den = gg + beta
                    for i in range(nl):
                        upd[i] = upd[i] / den
                elif rule_kind == 1:  # newton, general Hessian
                    for i in range(nl):
                        for j in range(nl):
                            H[i, j] = g[i] * g[j]
                    if averaging > 0.0:
                        cnt = rule_count[0]
                        for i in range(nl):
                            for j in range(nl):
                                hb = averaging * (Hbar[i, j] if cnt > 0 else 0.0) + (
                                    1.0 - averaging) * H[i, j]
                                Hb_new[i, j] = hb
                                H[i, j] = hb / (1.0 - averaging ** (cnt + 1))
                    for i in range(nl):
                        for j in range(nl):
                            if not np.isfinite(H[i, j]):
                                return k, RUN_PYTHON_STEP
                    okc, shift = _reg_chol(H, beta, growth, Lr)
                    if not okc:
                        return k, RUN_PYTHON_STEP
                    _fwd(Lr, nl, upd)
                    _bwd(Lr, nl, upd)
                big = 0.0
                for i in range(nl):
                    new_vec[i] = vec[i] + (-lr * upd[i])
                    if not np.isfinite(new_vec[i]):
                        return k, RUN_PYTHON_STEP  # the Python path raises
                    big = max(big, abs(new_vec[i]))
                if big > max_abs:
                    return k, RUN_PYTHON_STEP
                updated = True  # committed below, once the step cannot fail
                flags |= 1  # FLAG_UPDATED
            else:
                flags |= 8
        # ---- batch mode: θ_b ← θ̃ when due (eq:Qlearning:OffPolicy), then πθ_b(s_{k+1})
        replaced = False
        src = vec
        if batch:
            st = steps0 + counts[3] + 1
            if st > skip and (st - skip) % freq == 0:
                src = new_vec if updated else vec
                # θ̃_{k+1} = θ_b: its QP, condensed now, is the next step's θ̃ QP too
                c0, ok = _theta_qp(src, full, src1, src2, offs, nx, nu, Nu, ns, fld, consts,
                                   mpct, cws, LV, lfV, lfQ, rg, lo_x0, hi_x0, counts)
                if not ok:
                    return k, RUN_PYTHON_STEP
                _snapshot(cws, qb)
                for r in range(2 * ns):
                    rgB[3][r] = rg[3][r]
                c0b = c0
                wsB[18][0] = -1
                replaced = True
            for i in range(Nu):
                fb[i] = fv[i]
            for r in range(ns):
                pb[r] = pv[r]
            ok_b, quad_b, _, it_b = _solve_mpc(
                qb[0], qb[1], qb[2], qb[3], qb[4], qb[5], qb[6], qb[7], qb[8], c0b, qb[9],
                qb[10], s_next, a, False, Nu, ns, nu, fb, pb, tol, zb, yb, qw, low, hiw, statw,
                wsB, rgB)
            counts[5] += it_b
            if not (ok_b and np.isfinite(quad_b)):
                return k, RUN_PYTHON_STEP
        # ---- nothing can fail from here on: commit the rule state and θ_b
        if updated:
            rule_count[0] += 1
            if rule_kind == 1:
                rule_shift[0] = shift
                if averaging > 0.0:
                    for i in range(nl):
                        for j in range(nl):
                            Hbar[i, j] = Hb_new[i, j]
            counts[0] += 1
            if flags & 4:
                counts[2] += 1
        if replaced:
            flags |= 64  # FLAG_REPLACED
            counts[9] += 1
            for i in range(nl):
                bprev[i] = bvec[i]
                bvec[i] = src[i]
        if not updated:
            flags |= 8
            counts[1] += 1
        counts[3] += 1
        if applied & 32:  # FLAG_EXPLORED: counters.explored
            counts[7] += 1
        if applied & 16:  # FLAG_FALLBACK: counters.fallback_actions
            counts[8] += 1
        # ---- record, next action a_{k+1} = sat(πθ(s_{k+1}) + e_k) (e_k drawn by the driver)
        for i in range(nx):
            out_s[k, i] = s[i]
            s[i] = s_next[i]
        for i in range(nu):
            out_a[k, i] = a[i]
            if xflag[k]:
                act[i] = min(max(zp[i] + xdelta[k, i], u_lb[i]), u_ub[i])
            else:
                act[i] = min(max(zp[i], u_lb[i]), u_ub[i])
        applied = 32 if xflag[k] else 0
        aflag[0] = applied
        for i in range(Nu):
            plan[i] = zp[i]
        out_L[k] = L
        out_td[k] = tau
        out_flags[k] = flags
        if updated:
            for i in range(nl):
                vec[i] = new_vec[i]
            dirty = not replaced  # a replacement condensed θ̃_{k+1} already
        for i in range(nl):
            out_theta[k, i] = vec[i]
        for i in range(Nu):
            fxQ[i] = fq[i]
            fxV[i] = fv[i]
        for r in range(ns):
            posQ[r] = pq[r]
            posV[r] = pv[r]
    return K, RUN_DONE


fused_q_learning = _fused if HAVE_NUMBA else None
