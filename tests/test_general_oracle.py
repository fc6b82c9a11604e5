r"""The general linear MPC against an independent oracle (issue 15's acceptance).

Random problems (nx 1–6, nu 1–3, N 1–20) with polytopic stage rows (hard and soft), terminal
rows (hard and soft), terminal equalities, input-rate penalties and bounds, per-stage and hard
state bounds, references, a disturbance preview and ``u_{−1}``: lqmpc's ``V``, ``Q`` and ``π``
agree with a cvxpy + Clarabel solve of the scheme written from its definition
(:mod:`reference_general`) to ``1e-7`` (relative to ``1 + |V|`` and ``1 + |u|``), and
``∇θV``, ``∇θQ``, ``∇θπ`` agree with central finite differences of lqmpc's own values to
``1e-5`` relative (to the largest entry of the gradient, norm-wise) at the points lqmpc
reports as differentiable (no weakly active constraint,
LICQ); the other points are counted as degenerate and their gradients not compared.

Each problem is built feasible: the hard right-hand sides are set from a random feasible
trajectory plus a positive margin. Forms and backends rotate: condensed + DAQP, condensed +
OSQP, sparse + OSQP, condensed and sparse + qpsolvers (Clarabel).

Finite differences: step ``h = 1e-5`` on a random subset of θ's entries (six per problem);
lqmpc's active-set values are exact to rounding, so the central difference of a piecewise
quadratic is exact up to ``~1e-16 |V| / h`` unless the active set changes within ``±h`` (then
the point is flagged degenerate by lqmpc at the perturbed solves: such entries are skipped).
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from reference_general import reference_general

from lqmpc import LinearMPC

#: problems of the default suite (≈35 s on two cores: the cvxpy compilation of the reference
#: dominates); the ``slow`` test runs the acceptance's 200
N_PROBLEMS = int(os.environ.get("LQMPC_GENERAL_PROBLEMS", "60"))
COMBOS = (("condensed", "daqp"), ("condensed", "osqp"), ("sparse", "osqp"),
          ("condensed", "qpsolvers"), ("sparse", "qpsolvers"))
H = 1e-5


def _spd(rng, n, lo=0.2):
    M = rng.standard_normal((n, n))
    return M @ M.T / n + lo * np.eye(n)


def random_case(rng, i):
    """``(kwargs of LinearMPC, reference problem P, θ values, s, p)``, feasible by design."""
    small = i % 8 != 0  # most problems small, every eighth one up to the full ranges
    nx = int(rng.integers(1, 4 if small else 7))
    nu = int(rng.integers(1, 3 if small else 4))
    N = int(rng.integers(1, 6 if small else 21))
    gamma = float(rng.choice([1.0, 0.95]))
    A = rng.standard_normal((nx, nx))
    A *= rng.uniform(0.5, 1.05) / max(1e-9, np.abs(np.linalg.eigvals(A)).max())
    B = rng.standard_normal((nx, nu))
    b = 0.1 * rng.standard_normal(nx)
    s = rng.standard_normal(nx)
    d = 0.05 * rng.standard_normal((N, nx))
    up = 0.3 * rng.standard_normal(nu)
    # a feasible trajectory
    uf = np.clip(0.5 * rng.standard_normal((N, nu)), -0.9, 0.9)
    xf = np.empty((N + 1, nx))
    xf[0] = s
    for k in range(N):
        xf[k + 1] = A @ xf[k] + B @ uf[k] + b + d[k]
    m = rng.uniform(0.05, 0.5)
    nc = int(rng.integers(0, 4))
    Cc = rng.standard_normal((nc, nx))
    Dc = rng.standard_normal((nc, nu))
    Dc[rng.random(nc) < 0.2] = 0.0  # some rows on the state alone
    soft_c = rng.random(nc) < 0.5
    ek = np.array([Cc @ xf[k] + Dc @ uf[k] for k in range(N)]).reshape(N, nc)
    per_stage = rng.random() < 0.5
    e = (ek + m) if per_stage else (ek.max(axis=0, initial=-np.inf) + m)
    e = np.where(soft_c[None, :], ek.mean(axis=0) - 0.1, e) if per_stage else \
        np.where(soft_c, ek.mean(axis=0) - 0.1 if N else 0.0, e)
    w_c = np.where(soft_c, rng.uniform(1, 20, nc), 0.0)
    w2_c = np.where(soft_c & (rng.random(nc) < 0.5), rng.uniform(0.5, 5, nc), 0.0)
    ncf = int(rng.integers(0, 3))
    Cf = rng.standard_normal((ncf, nx))
    soft_f = rng.random(ncf) < 0.5
    ef = np.where(soft_f, Cf @ xf[N] - 0.1, Cf @ xf[N] + m)
    w_cf = np.where(soft_f, rng.uniform(1, 20, ncf), 0.0)
    w2_cf = np.zeros(ncf)
    neq = int(rng.integers(0, 2)) if nx > 1 and nu > 1 else 0
    Ceq = rng.standard_normal((neq, nx))
    eeq = Ceq @ xf[N]
    rate = rng.random() < 0.7
    R_du = _spd(rng, nu, 0.05) if rate else None
    dus = np.diff(np.vstack([up, uf]), axis=0)
    du_lb = (dus.min(axis=0) - m) if rate and rng.random() < 0.5 else None
    du_ub = (dus.max(axis=0) + m) if du_lb is not None else None
    u_lb = np.tile(-np.ones(nu), (N, 1))
    u_ub = np.tile(np.ones(nu), (N, 1))
    if rng.random() < 0.5:  # per-stage input bounds
        u_lb = np.minimum(u_lb * rng.uniform(0.9, 1.5, (N, nu)), uf - 0.05)
    x_hard = rng.random(nx) < 0.3
    x_lb = np.tile(-np.inf * np.ones(nx), (N + 1, 1))
    x_ub = np.tile(np.inf * np.ones(nx), (N + 1, 1))
    bnd = rng.random(nx) < 0.6
    lo = xf.min(axis=0) - m
    hi = xf.max(axis=0) + m
    for j in np.flatnonzero(bnd):
        if x_hard[j]:
            x_lb[:, j], x_ub[:, j] = lo[j], hi[j]
        else:  # soft bounds that bite
            mid = 0.5 * (lo[j] + hi[j])
            x_lb[:, j] = mid - 0.3 * (hi[j] - lo[j])
            x_ub[:, j] = mid + 0.3 * (hi[j] - lo[j])
    w = rng.uniform(1, 20, nx)
    w2 = np.where(rng.random(nx) < 0.3, rng.uniform(0.5, 5, nx), 0.0)
    kw = dict(gamma=gamma, u_lb=u_lb, u_ub=u_ub, x_lb=x_lb, x_ub=x_ub, w=w, w2=w2,
              x_hard=x_hard, per_solve=True)
    if nc:
        kw.update(C=Cc, D=Dc, e=e, w_c=w_c, w2_c=w2_c)
    if ncf:
        kw.update(C_f=Cf, e_f=ef, w_cf=w_cf, w2_cf=w2_cf)
    if neq:
        kw.update(C_eq=Ceq, e_eq=eeq)
    if rate:
        kw.update(R_du=R_du)
        if du_lb is not None:
            kw.update(du_lb=du_lb, du_ub=du_ub)
    P = {"nx": nx, "nu": nu, "N": N, "gamma": gamma, "u_lb": u_lb, "u_ub": u_ub,
         "x_lb": x_lb, "x_ub": x_ub, "x_hard": x_hard, "w": w, "w_f": w, "w2": w, "w2_f": w2,
         "constrain_x0": True, "constrain_stages": True, "constrain_terminal": True,
         "C": Cc, "D": Dc, "e": e if per_stage else np.tile(e, (N, 1)), "w_c": w_c,
         "w2_c": w2_c, "C_f": Cf, "e_f": ef, "w_cf": w_cf, "w2_cf": w2_cf, "C_eq": Ceq,
         "e_eq": eeq, "R_du": np.zeros((nu, nu)) if R_du is None else R_du,
         "du_lb": np.full(nu, -np.inf) if du_lb is None else du_lb,
         "du_ub": np.full(nu, np.inf) if du_ub is None else du_ub}
    P["w2"] = w2
    nz = nx + nu
    th = {"V0": rng.standard_normal(), "H_lam": 0.1 * _spd(rng, nx), "h_lam":
          0.1 * rng.standard_normal(nx), "c_lam": 0.1, "H_l": _spd(rng, nz),
          "h_l": 0.1 * rng.standard_normal(nz), "c_l": 0.05, "f": 0.1 * rng.standard_normal(nz),
          "H_Vf": _spd(rng, nx), "h_Vf": 0.1 * rng.standard_normal(nx), "c_Vf": 0.2, "A": A,
          "B": B, "b": b, "x_lb": np.zeros(nx), "x_ub": 0.01 * rng.random(nx),
          "e": 0.01 * rng.random(nc), "e_f": 0.01 * rng.random(ncf)}
    p = {"x_ref": 0.3 * rng.standard_normal((N + 1, nx)),
         "u_ref": 0.2 * rng.standard_normal((N, nu)), "d": d, "u_prev": up}
    return kw, P, th, s, p


def _theta(mpc, th, rng):
    names = [k for k in ("A", "B", "b", "h_l", "f", "H_l", "h_Vf", "H_Vf", "x_lb", "x_ub",
                         "e", "e_f", "V0", "h_lam") if np.size(th[k])]
    th = {k: v for k, v in th.items() if k not in ("e", "e_f") or np.size(v)}
    full = mpc.default_theta(**th)
    labels = mpc.default_theta(**th, learnable=tuple(names)).labels()
    pick = rng.choice(len(labels), size=min(6, len(labels)), replace=False)
    learn = [labels[j] if "[" in labels[j] else labels[j] for j in sorted(pick)]
    return full.replace(learnable=tuple(learn))


def _fd_all(mpc, theta, s, p, a, h=H):
    """Central differences of V, π and Q along every learnable entry (None: degenerate)."""
    v0 = theta.flatten()
    out = {"V": [], "pi": [], "Q": []}
    for j in range(v0.size):
        e = np.zeros_like(v0)
        e[j] = h
        res = []
        for th in (theta.unflatten(v0 + e), theta.unflatten(v0 - e)):
            sv = mpc.value(s, th, p=p)
            sq = mpc.action_value(s, a, th, p=p)
            okv = sv.success and not sv.n_weakly_active and sv.licq
            okq = sq.success and not sq.n_weakly_active and sq.licq
            res.append((sv.value if okv else None, sv.u0 if okv else None,
                        sq.value if okq else None))
        for key, t in (("V", 0), ("pi", 1), ("Q", 2)):
            fp, fm = res[0][t], res[1][t]
            out[key].append(None if fp is None or fm is None
                            else (np.asarray(fp) - np.asarray(fm)) / (2 * h))
    return out


def _close(g, fd, rtol, scale):
    """Agreement relative to the gradient's magnitude ``scale`` (its largest entry, ≥ 1e-3)."""
    return bool(np.all(np.abs(np.asarray(g) - np.asarray(fd)) <= rtol * scale))


def run_cases(n, seed=0):
    rng = np.random.default_rng(seed)
    stats = {"problems": 0, "compared": 0, "degenerate": 0, "grad_checked": 0,
             "grad_skipped": 0, "mismatch": []}
    for i in range(n):
        kw, P, th, s, p = random_case(rng, i)
        form, solver = COMBOS[i % len(COMBOS)]
        mpc = LinearMPC(P["nx"], P["nu"], P["N"], form=form, solver=solver, **kw)
        theta = _theta(mpc, th, rng)
        stats["problems"] += 1
        st, Vref, uref = reference_general(P, th, s, p)
        sol = mpc.value(s, theta, p=p)
        if st != "optimal":
            stats["mismatch"].append((i, "reference", st))
            continue
        if not sol.success:
            stats["mismatch"].append((i, "lqmpc failed", sol.status, sol.message[:200]))
            continue
        if abs(sol.value - Vref) > 1e-7 * (1 + abs(Vref)) or \
                np.abs(sol.u0 - uref).max() > 1e-7 * (1 + np.abs(uref).max()):
            stats["mismatch"].append((i, "V/π", sol.value - Vref, np.abs(sol.u0 - uref).max()))
            continue
        a = np.clip(sol.u0 + 0.05 * rng.standard_normal(P["nu"]), P["u_lb"][0], P["u_ub"][0])
        stq, Qref, _ = reference_general(P, th, s, p, a)
        solq = mpc.action_value(s, a, theta, p=p)
        if stq == "optimal":
            if not solq.success or abs(solq.value - Qref) > 1e-7 * (1 + abs(Qref)):
                stats["mismatch"].append((i, "Q", solq.status, solq.value - Qref))
                continue
        elif solq.success:  # lqmpc found a point where the reference says infeasible
            stats["mismatch"].append((i, "Q reference", stq))
            continue
        stats["compared"] += 1
        R = mpc._sparse_reference().rows
        act = np.abs(sol.primal_dual.rows) > 1e-9
        for name, sel in (("active_hard_rows", ~R.soft & (np.array(R.kind) != "eq")),
                          ("active_soft_rows", R.soft)):
            stats[name] = stats.get(name, 0) + int(np.any(act & sel))
        degenerate = sol.n_weakly_active or not sol.licq
        if degenerate:
            stats["degenerate"] += 1
            continue
        fd = _fd_all(mpc, theta, s, p, a)
        checks = [(mpc.grad_vector(sol), fd["V"])]
        checks.append((mpc.policy_sensitivity(s, theta, solution=sol, p=p), fd["pi"]))
        if solq.success and not (solq.n_weakly_active or not solq.licq):
            checks.append((mpc.grad_vector(solq), fd["Q"]))
        for g, fd in checks:
            scale = max(1e-3, float(np.abs(g).max(initial=0.0)),
                        max((float(np.abs(f).max()) for f in fd if f is not None),
                            default=0.0))
            for j, fdj in enumerate(fd):
                if fdj is None:
                    stats["grad_skipped"] += 1
                    continue
                stats["grad_checked"] += 1
                if not _close(g[j], fdj, 1e-5, scale):
                    stats["mismatch"].append((i, "gradient", theta.labels()[j], g[j], fdj))
    return stats


def _check(n, seed):
    stats = run_cases(n, seed)
    print({k: v for k, v in stats.items() if k != "mismatch"})
    assert not stats["mismatch"], stats["mismatch"][:5]
    assert stats["compared"] >= 0.95 * n
    assert stats["grad_checked"] > 10 * (stats["compared"] - stats["degenerate"])
    # the random problems exercise the constraints: hard and soft rows active in many
    assert stats["active_hard_rows"] > 0.1 * n and stats["active_soft_rows"] > 0.1 * n


def test_general_against_oracle():
    _check(N_PROBLEMS, 0)


@pytest.mark.slow
def test_general_against_oracle_200():
    _check(200, 1)


@pytest.mark.parametrize("seed", [1])
def test_general_degenerate_points_are_flagged(seed):
    """A stage row through the unconstrained optimum is weakly active: flagged, refused."""
    from lqmpc.exceptions import DifferentiationError

    mpc = LinearMPC(1, 1, 2, C=[[0.0]], D=[[1.0]], e=[0.0], per_solve=True)
    th = mpc.default_theta(A=[[1.0]], B=[[1.0]], H_l=np.eye(2), H_Vf=[[1.0]],
                           learnable=("e",))
    sol = mpc.value([0.0], th)  # u = 0 is optimal and on the row u ≤ 0
    assert sol.success and sol.n_weakly_active >= 1
    with pytest.raises(DifferentiationError):
        mpc.grad_vector(sol)
