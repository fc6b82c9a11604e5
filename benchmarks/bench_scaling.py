"""Scaling of one Vθ/Qθ evaluation (exact multipliers) and of ``grad_theta`` with N and nx.

Random stabilizable systems (seeded) with input bounds and relaxed state bounds that are
active part of the time; the states come from a noisy closed loop of the scheme itself.
Both forms are timed side by side on the same states; medians are reported. ``sparse`` is
the sparse form with the Riccati interior point (what ``form="auto"`` picks for the sparse
form), ``sparse-osqp`` the sparse form with OSQP (``form="sparse"`` with ``solver="auto"``),
``condensed`` the condensed form with DAQP.

Usage::

    python benchmarks/bench_scaling.py [--quick] [--out benchmarks/results]

Writes ``bench_scaling.json`` and ``bench_scaling.png`` (log-log) and prints a table,
including the sparse path's ``t(N=320)/t(N=10)`` ratio (target ≤ 40: linear growth).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sla

from lqmpc import LinearMPC, Theta

HORIZONS = [10, 20, 40, 80, 160, 320]
STATES = [2, 4, 8, 16, 32]
#: Target of the sparse path: t(N=320)/t(N=10) <= 40 (no faster than linear growth).
TARGET_RATIO = 40.0


#: (row label, LinearMPC form, solver) of the timed configurations
CONFIGS = (("sparse", "sparse", "riccati"), ("sparse-osqp", "sparse", "osqp"),
           ("condensed", "condensed", "daqp"))


def random_problem(nx: int, nu: int, horizon: int, form: str, seed: int,
                   solver: str = "auto"):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((nx, nx))
    A *= 1.02 / max(abs(np.linalg.eigvals(A)))  # slightly unstable open loop
    B = rng.standard_normal((nx, nu))
    Q, R = np.eye(nx), 0.5 * np.eye(nu)
    S = sla.solve_discrete_are(np.sqrt(0.95) * A, np.sqrt(0.95) * B, Q, R)
    mpc = LinearMPC(
        nx, nu, horizon, gamma=0.95, u_lb=-np.ones(nu), u_ub=np.ones(nu),
        x_lb=-np.ones(nx), x_ub=np.ones(nx), w=10.0, form=form, solver=solver,
    )
    H = sla.block_diag(Q, R)
    theta = Theta.create(nx, nu, A=A, B=B, H_l=H, H_Vf=S,
                         learnable=("A", "B", "b", "x_lb", "x_ub", "f"))
    return mpc, theta, A, B, rng


def closed_loop_states(mpc, theta, A, B, rng, n):
    s = rng.uniform(-1.3, 1.3, mpc.nx)
    out = []
    for _ in range(n):
        out.append(s.copy())
        sol = mpc.value(s, theta)
        a = sol.u0 if sol.success else np.zeros(mpc.nu)
        s = A @ s + B @ a + 0.3 * rng.standard_normal(mpc.nx)
    return np.array(out)


def time_eval(mpc, theta, states, rng):
    tv, tq, tg, ok = [], [], [], 0
    for s in states:
        a = rng.uniform(-1, 1, mpc.nu)
        t0 = time.perf_counter()
        v = mpc.value(s, theta)
        t1 = time.perf_counter()
        q = mpc.action_value(s, a, theta)
        t2 = time.perf_counter()
        if q.success:
            mpc.grad_theta(q, allow_subgradient=True).flatten()
            tg.append(time.perf_counter() - t2)
        ok += v.success and q.success
        tv.append(t1 - t0)
        tq.append(t2 - t1)
    return {
        "V_us": float(np.median(tv) * 1e6), "Q_us": float(np.median(tq) * 1e6),
        "grad_us": float(np.median(tg) * 1e6) if tg else float("nan"),
        "success_rate": ok / len(states),
    }


def run(sweep, n_states, seed):
    rows = []
    for nx, horizon in sweep:
        nu = max(1, nx // 2)
        for label, form, solver in CONFIGS:
            if form == "condensed" and horizon * (nu + nx) > 1500:
                continue  # dense QP too large to be sensible
            mpc, th, A, B, rng = random_problem(nx, nu, horizon, form, seed, solver)
            ref, *_ = random_problem(nx, nu, horizon, "sparse", seed, "riccati")
            states = closed_loop_states(ref, th, A, B, rng, n_states)
            mpc.value(states[0], th)  # warm-up (builds, JIT)
            r = time_eval(mpc, th, states, rng)
            r.update(nx=nx, nu=nu, N=horizon, form=label,
                     default_form=LinearMPC(nx, nu, horizon).form)
            rows.append(r)
            print(f"nx={nx:3d} nu={nu:3d} N={horizon:4d} {label:11s} V={r['V_us']:9.1f}µs "
                  f"Q={r['Q_us']:9.1f}µs grad={r['grad_us']:8.1f}µs ok={r['success_rate']:.2f}",
                  flush=True)
    return rows


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for form, style in (("sparse", "o-"), ("sparse-osqp", "^-."), ("condensed", "s--")):
        r = [x for x in rows if x["form"] == form and x["nx"] == 2]
        axes[0].loglog([x["N"] for x in r], [x["V_us"] for x in r], style, label=form)
        r = [x for x in rows if x["form"] == form and x["N"] == 20]
        axes[1].loglog([x["nx"] for x in r], [x["V_us"] for x in r], style, label=form)
    ns = np.array(HORIZONS)
    axes[0].loglog(ns, axes[0].get_lines()[0].get_ydata()[0] * ns / ns[0], "k:", label="linear")
    axes[0].set(xlabel="horizon N (nx = 2)", ylabel="µs per Vθ evaluation")
    axes[1].set(xlabel="states nx (N = 20, nu = nx/2)", ylabel="µs per Vθ evaluation")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="fewer sizes and states")
    p.add_argument("--out", default="benchmarks/results")
    args = p.parse_args()
    horizons = HORIZONS[:4] if args.quick else HORIZONS
    nxs = STATES[:3] if args.quick else STATES
    n_states = 10 if args.quick else args.states
    sweep = [(2, n) for n in horizons] + [(nx, 20) for nx in nxs if nx != 2]
    rows = run(sweep, n_states, args.seed)
    sparse_n = {x["N"]: x["V_us"] for x in rows if x["form"] == "sparse" and x["nx"] == 2}
    ratio = sparse_n[max(sparse_n)] / sparse_n[min(sparse_n)]
    print(f"sparse t(N={max(sparse_n)})/t(N={min(sparse_n)}) = {ratio:.1f} "
          f"(N ratio {max(sparse_n) / min(sparse_n):.0f})")
    target_met = bool(max(sparse_n) != 320 or min(sparse_n) != 10 or ratio <= TARGET_RATIO)
    print(f"target t(320)/t(10) <= {TARGET_RATIO}: "
          + ("n/a (--quick)" if max(sparse_n) != 320 else ("met" if target_met else "NOT met")))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_scaling.json").write_text(json.dumps(
        {"machine": platform.platform(), "rows": rows, "sparse_time_ratio": ratio,
         "ratio_horizons": [min(sparse_n), max(sparse_n)], "target_ratio": TARGET_RATIO,
         "target_met": target_met, "states_per_size": n_states,
         "load_average_at_end": list(os.getloadavg())}, indent=2))
    plot(rows, out / "bench_scaling.png")
    print(f"wrote {out / 'bench_scaling.json'} and {out / 'bench_scaling.png'}")


if __name__ == "__main__":
    main()
