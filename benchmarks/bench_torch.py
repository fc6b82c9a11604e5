"""lqmpc.torch: the batched layer against a loop over ``value`` and against cvxpylayers.

::

    python benchmarks/bench_torch.py [--batch 256] [--repeats 7] [--points 20]

1. **Forward overhead**: ``MPCLayer(s)`` on a batch of states (shared θ) against the plain
   loop ``[mpc.value(s_i, θ) for s_i in S]`` on the same scheme (same warm-start sequence),
   medians over ``--repeats``; the ratio is what the layer costs on top of the solves.
2. **Backward**: ``u0.sum().backward()`` through the batch (exact sensitivities, one KKT
   solve per sample), per sample.
3. **cvxpylayers** (if installed): the same QP (the paper's linear example,
   ``eq:MPC:Example1``, θ = (V0, f, A, B, b, x̲, x̄) and ``s`` as parameters) written in
   cvxpy; ``u0`` and ``∂u0/∂(s, θ)`` compared on ``--points`` random (s, θ), and the time of
   a forward and a backward pass of the batch.

Writes ``benchmarks/results/bench_torch.json``. Timings are not asserted anywhere.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
from cvxpy_paper import cvxpy_problem

from lqmpc.examples import paper_linear_mpc
from lqmpc.torch import MPCLayer


def _median(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _states(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-0.3, -1.2], [1.2, 1.2], size=(n, 2))


def bench_overhead(batch, repeats):
    """Median seconds of the layer's forward and of the loop over ``value`` (same scheme)."""
    mpc, theta = paper_linear_mpc()
    layer = MPCLayer(mpc, theta)
    S = _states(batch)
    St = torch.tensor(S)
    layer(St)  # warm: caches, numba
    for s in S:
        mpc.value(s, theta)
    loop = _median(lambda: [mpc.value(s, theta) for s in S], repeats)
    fwd = _median(lambda: layer(St), repeats)
    St.requires_grad_(True)

    def fwd_bwd():
        St.grad = None
        layer(St).u0.sum().backward()

    both = _median(fwd_bwd, max(1, repeats // 2))
    return {"batch": batch, "loop_value_s": loop, "layer_forward_s": fwd,
            "ratio_forward_over_loop": fwd / loop, "layer_forward_backward_s": both,
            "backward_per_sample_us": 1e6 * (both - fwd) / batch}


def _cvx_args(theta_vec, theta, S):
    th = theta.unflatten(theta_vec).values
    return [torch.tensor(S), torch.tensor(th["f"]), torch.tensor(th["A"]),
            torch.tensor(th["B"]), torch.tensor(th["b"]), torch.tensor(th["x_lb"]),
            torch.tensor(th["x_ub"])]


def bench_cvxpylayers(points, batch, repeats):
    """Values and gradients against cvxpylayers on random points; batch timings."""
    try:
        from cvxpylayers.torch import CvxpyLayer
    except ImportError:
        return {"skipped": "cvxpylayers is not installed (pip install cvxpylayers)"}
    mpc, theta = paper_linear_mpc()
    prob, p, u = cvxpy_problem(mpc, theta)
    order = ["s", "f", "A", "B", "b", "x_lb", "x_ub"]
    cvx = CvxpyLayer(prob, parameters=[p[k] for k in order], variables=[u])
    layer = MPCLayer(mpc, theta)
    rng = np.random.default_rng(1)
    du, dg_s, dg_th, fd_l, fd_c = [], [], [], [], []
    for _ in range(points):
        S = _states(1, seed=int(rng.integers(1 << 30)))
        vec = theta.flatten() + 0.05 * rng.standard_normal(theta.n_learnable)
        # lqmpc: u0 and its gradient w.r.t. s and the flat θ
        s_t = torch.tensor(S, requires_grad=True)
        th_t = torch.tensor(vec, requires_grad=True)
        u_l = layer(s_t, th_t).u0
        g_s_l, g_th_l = torch.autograd.grad(u_l.sum(), (s_t, th_t))
        # cvxpylayers on the same θ (its parameters are the fields; map back to the flat θ)
        args = [a.clone().requires_grad_(True) for a in _cvx_args(vec, theta, S[0])]
        (u_c,) = cvx(*args, solver_args={"eps": 1e-10, "max_iters": 100_000})
        grads = torch.autograd.grad(u_c[0, 0], args)
        g_field = dict(zip(order, grads, strict=True))
        g_th_c = np.array([g_field[lab.split("[")[0]].numpy()[
            tuple(int(i) for i in lab[lab.index("[") + 1:-1].split(","))]
            if "[" in lab else 0.0 for lab in theta.labels()])
        # central differences of lqmpc's u0 (exact solves) as the referee
        h = 1e-5
        fd = np.empty(theta.n_learnable)
        for j in range(theta.n_learnable):
            e = np.zeros_like(vec)
            e[j] = h
            up = mpc.value(S[0], theta.unflatten(vec + e)).u0[0]
            dn = mpc.value(S[0], theta.unflatten(vec - e)).u0[0]
            fd[j] = (up - dn) / (2 * h)
        mask = np.array([lab != "V0" for lab in theta.labels()])
        du.append(abs(float(u_l.detach()[0, 0]) - float(u_c.detach()[0, 0])))
        dg_s.append(float(np.abs(g_s_l.numpy()[0] - g_field["s"].numpy()).max()))
        dg_th.append(float(np.abs(g_th_l.numpy()[mask] - g_th_c[mask]).max()))
        fd_l.append(float(np.abs(g_th_l.numpy()[mask] - fd[mask]).max()))
        fd_c.append(float(np.abs(g_th_c[mask] - fd[mask]).max()))
    S = _states(batch)
    args_b = [a.unsqueeze(0).repeat(batch, *([1] * a.dim())) if i else a
              for i, a in enumerate(_cvx_args(theta.flatten(), theta, S))]
    cvx_fwd = _median(lambda: cvx(*args_b), max(1, repeats // 3))
    args_g = [a.clone().requires_grad_(True) for a in args_b]

    def cvx_both():
        (uc,) = cvx(*args_g)
        uc.sum().backward()

    cvx_both_t = _median(cvx_both, max(1, repeats // 3))
    return {"points": points, "max_abs_u0_difference": max(du),
            "max_abs_du0_ds_difference": max(dg_s),
            "max_abs_du0_dtheta_difference": max(dg_th),
            "max_abs_du0_dtheta_error_vs_fd": {"lqmpc": max(fd_l), "cvxpylayers": max(fd_c)},
            "batch": batch, "cvxpylayers_forward_s": cvx_fwd,
            "cvxpylayers_forward_backward_s": cvx_both_t,
            "solver": "cvxpylayers default (diffcp, SCS-based cone program)"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--points", type=int, default=20)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    torch.set_num_threads(1)
    over = bench_overhead(args.batch, args.repeats)
    cvx = bench_cvxpylayers(args.points, args.batch, args.repeats)
    print(f"batch of {over['batch']} states, shared θ (medians of {args.repeats})")
    print("| what | time |\n|---|---|")
    print(f"| loop over LinearMPC.value | {1e3 * over['loop_value_s']:.2f} ms |")
    print(f"| MPCLayer forward | {1e3 * over['layer_forward_s']:.2f} ms "
          f"(ratio {over['ratio_forward_over_loop']:.3f}) |")
    print(f"| MPCLayer forward + backward | {1e3 * over['layer_forward_backward_s']:.2f} ms "
          f"({over['backward_per_sample_us']:.0f} µs per sample backward) |")
    if "skipped" in cvx:
        print(cvx["skipped"])
    else:
        print(f"| cvxpylayers forward | {1e3 * cvx['cvxpylayers_forward_s']:.1f} ms |")
        print(f"| cvxpylayers forward + backward | "
              f"{1e3 * cvx['cvxpylayers_forward_backward_s']:.1f} ms |")
        print(f"\nagreement on {cvx['points']} random (s, θ): max |Δu0| "
              f"{cvx['max_abs_u0_difference']:.2e}, max |Δ∂u0/∂s| "
              f"{cvx['max_abs_du0_ds_difference']:.2e}, max |Δ∂u0/∂θ| "
              f"{cvx['max_abs_du0_dtheta_difference']:.2e}")
        err = cvx["max_abs_du0_dtheta_error_vs_fd"]
        print(f"max |∂u0/∂θ − central differences|: lqmpc {err['lqmpc']:.2e}, cvxpylayers "
              f"{err['cvxpylayers']:.2e}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_torch.json").write_text(json.dumps({
        "machine": platform.platform(), "processor": platform.processor(),
        "torch": torch.__version__, "overhead": over, "cvxpylayers": cvx,
    }, indent=2) + "\n")
    print(f"\nwrote {out / 'bench_torch.json'}")


if __name__ == "__main__":
    main()
