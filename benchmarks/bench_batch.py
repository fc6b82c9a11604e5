"""Batched evaluation (``LinearMPC.policy_batch`` & co.) against single calls and cvxpylayers.

::

    python benchmarks/bench_batch.py [--batch 256] [--repeats 15] [--points 10]

On the paper's example (``paper_linear_mpc()``, shared θ), in one process, side by side
(round robin over the configurations, ``--repeats`` rounds, medians):

1. ``policy_batch(S, θ, threads=1)`` and ``threads=2`` on ``--batch`` states, against the
   loop of single ``policy(s, θ)`` calls over the same states (warm-started, the usual use);
   per-state times and the ratios (1 thread / 2 threads, single calls / 2 threads), of the
   medians and of the best rounds (what the two threads give when the machine lends the
   process two cores). The CPU
   time of each batch (``getrusage``) is recorded too: on a loaded machine the wall-clock
   ratio of 2 threads is bounded by the cores the process actually gets.
2. Forward + backward: ``value_batch(S, θ, sensitivity=True)`` (∂u0/∂θ of every sample)
   against the loop of ``value`` + ``policy_sensitivity``.
3. The pipeline in two threads (two clones of the scheme, each solving half of the states
   with ``value``) against one thread: whether DAQP's call releases the GIL.
4. cvxpylayers' batched forward and backward on the same QP (cvxpy, DPP; JAX interface,
   as PyTorch is not installed here), if ``cvxpylayers.jax`` imports: time of a forward and
   of a forward + backward of the batch, and the agreement of ``u0`` and ``∂u0/∂θ`` with
   lqmpc on ``--points`` states (the accuracy the comparison is made at).

Writes ``benchmarks/results/bench_batch.json``. Timings are not asserted anywhere.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import threading
import time
from pathlib import Path

import numpy as np
from cvxpy_paper import cvxpy_problem

from lqmpc.examples import paper_linear_mpc
from lqmpc.kernels import batch as KB

HERE = Path(__file__).resolve().parent
ORDER = ["s", "f", "A", "B", "b", "x_lb", "x_ub"]


def _states(n, seed=0):
    return np.random.default_rng(seed).uniform([-0.3, -1.2], [1.2, 1.2], size=(n, 2))


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _timed(fn):
    c0, t0 = _cpu(), time.perf_counter()
    fn()
    return time.perf_counter() - t0, _cpu() - c0


def _pipeline_threads(mpc, th, S, threads):
    """``value`` over ``S`` split among ``threads`` clones, one thread each."""
    clones = [mpc.clone() for _ in range(threads)]
    parts = np.array_split(S, threads)
    for c, part in zip(clones, parts, strict=True):
        c.value(part[0], th)  # caches

    def run():
        ts = [threading.Thread(target=lambda c=c, p=p: [c.value(s, th) for s in p])
              for c, p in zip(clones, parts, strict=True)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()

    return run


def bench_lqmpc(batch, repeats):
    mpc, th = paper_linear_mpc()
    S = _states(batch)
    mpc.value_batch(S, th, sensitivity=True)  # compile, caches
    for s in S:
        # a weakly active sample is flagged by the batch, not refused: the same work here
        mpc.policy_sensitivity(s, th, allow_subgradient=True)
    single = mpc.clone()
    conf = {
        "batch_1_thread": lambda: mpc.policy_batch(S, th, threads=1),
        "batch_2_threads": lambda: mpc.policy_batch(S, th, threads=2),
        "single_calls": lambda: [single.policy(s, th) for s in S],
        "batch_sens_1_thread": lambda: mpc.value_batch(S, th, sensitivity=True, threads=1),
        "batch_sens_2_threads": lambda: mpc.value_batch(S, th, sensitivity=True, threads=2),
        "single_value_and_sens": lambda: [
            single.policy_sensitivity(s, th, allow_subgradient=True) for s in S],
        "pipeline_1_thread": _pipeline_threads(mpc, th, S, 1),
        "pipeline_2_threads": _pipeline_threads(mpc, th, S, 2),
    }
    wall = {k: [] for k in conf}
    cpu = {k: [] for k in conf}
    for _ in range(repeats):
        for k, fn in conf.items():
            w, c = _timed(fn)
            wall[k].append(w)
            cpu[k].append(c)
    med = {k: float(np.median(v)) / batch for k, v in wall.items()}
    best = {k: float(np.min(v)) / batch for k, v in wall.items()}
    medc = {k: float(np.median(v)) / batch for k, v in cpu.items()}
    r = mpc.policy_batch(S, th, threads=2)
    loop = np.array([single.policy(s, th) for s in S])
    return {
        "batch": batch, "repeats": repeats,
        "per_state_us": {k: 1e6 * v for k, v in med.items()},
        "best_per_state_us": {k: 1e6 * v for k, v in best.items()},
        "best_speedup_2_threads_vs_1": best["batch_1_thread"] / best["batch_2_threads"],
        "best_speedup_2_threads_vs_single_calls": (best["single_calls"]
                                                   / best["batch_2_threads"]),
        "cpu_per_state_us": {k: 1e6 * v for k, v in medc.items()},
        "speedup_2_threads_vs_1": med["batch_1_thread"] / med["batch_2_threads"],
        "speedup_2_threads_vs_single_calls": med["single_calls"] / med["batch_2_threads"],
        "speedup_1_thread_vs_single_calls": med["single_calls"] / med["batch_1_thread"],
        "sens_speedup_2_threads_vs_single": (med["single_value_and_sens"]
                                             / med["batch_sens_2_threads"]),
        "sens_speedup_2_threads_vs_1": (med["batch_sens_1_thread"]
                                        / med["batch_sens_2_threads"]),
        "pipeline_speedup_2_threads_vs_1": (med["pipeline_1_thread"]
                                            / med["pipeline_2_threads"]),
        "max_abs_u0_difference_vs_single_calls": float(np.max(np.abs(r.u0 - loop))),
        "all_success": bool(r.success.all()),
        "kernels_nogil": bool(KB.solve_chunk.targetoptions.get("nogil")
                              and KB.derivs_chunk.targetoptions.get("nogil")),
        "compiled_samples": int(sum(p == "compiled" for p in r.path)),
    }


def bench_cvxpylayers(batch, repeats, points):
    """cvxpylayers (JAX) batched forward/backward on the same QP, and its agreement."""
    try:
        import jax
        import jax.numpy as jnp
        from cvxpylayers.jax import CvxpyLayer
    except ImportError as exc:
        return {"skipped": f"cvxpylayers.jax is not importable ({exc}); PyTorch is not "
                           "installed either (pip install cvxpylayers torch, or jax)"}
    jax.config.update("jax_enable_x64", True)
    mpc, theta = paper_linear_mpc()
    prob, p, u = cvxpy_problem(mpc, theta)
    layer = CvxpyLayer(prob, parameters=[p[k] for k in ORDER], variables=[u])
    vals = theta.values
    S = _states(batch)

    def args(Sb):
        B = Sb.shape[0]
        rep = [np.broadcast_to(np.asarray(vals[k], float), (B, *np.shape(vals[k])))
               for k in ORDER[1:]]
        return [jnp.asarray(Sb)] + [jnp.asarray(np.array(r)) for r in rep]

    # Clarabel (interior point) for an accuracy comparable to lqmpc's exact active-set
    # points; diffcp's thread pools with 2 threads, as lqmpc's batch
    solver_args = {"solve_method": "Clarabel", "n_jobs_forward": 2}
    both_args = {**solver_args, "n_jobs_backward": 2}
    a = args(S)

    def fwd():
        (uc,) = layer(*a, solver_args=solver_args)
        uc.block_until_ready()

    def loss(*xs):
        (uc,) = layer(*xs, solver_args=both_args)
        return uc[:, 0, 0].sum()

    grad = jax.grad(loss, argnums=tuple(range(len(ORDER))))

    def both():
        jax.block_until_ready(grad(*a))

    fwd()
    both()
    tf, tb = [], []
    for _ in range(max(1, repeats // 3)):
        t0 = time.perf_counter()
        fwd()
        tf.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        both()
        tb.append(time.perf_counter() - t0)
    # agreement on a few states: u0 and ∂u0/∂θ (the learnable fields f, A, B, b, x_lb, x_ub)
    Sp = S[:points]
    r = mpc.value_batch(Sp, theta, sensitivity=True, threads=1)
    (uc,) = layer(*args(Sp), solver_args=solver_args)
    du = float(np.max(np.abs(np.asarray(uc)[:, 0, 0] - r.u0[:, 0])))
    labels = theta.labels()
    dsens = 0.0
    err_l = err_c = 0.0  # against central differences of lqmpc's exact u0 (the referee)
    vec = theta.flatten()
    for i in range(points):
        fd = np.empty(vec.size)
        for j in range(vec.size):
            e = np.zeros_like(vec)
            e[j] = 1e-6
            fd[j] = (mpc.policy(Sp[i], theta.unflatten(vec + e))[0]
                     - mpc.policy(Sp[i], theta.unflatten(vec - e))[0]) / 2e-6
        gi = jax.grad(lambda *xs: layer(*xs, solver_args=both_args)[0][0, 0, 0],
                      argnums=tuple(range(len(ORDER))))(*args(Sp[i:i + 1]))
        field = dict(zip(ORDER, gi, strict=True))
        for j, lab in enumerate(labels):
            if lab == "V0":
                continue
            name = lab.split("[")[0]
            idx = tuple(int(t) for t in lab[lab.index("[") + 1:-1].split(","))
            c = float(np.asarray(field[name])[(0, *idx)])
            dsens = max(dsens, abs(c - r.sensitivity[i, j, 0]))
            err_c = max(err_c, abs(c - fd[j]))
            err_l = max(err_l, abs(r.sensitivity[i, j, 0] - fd[j]))
    return {"batch": batch, "forward_s": float(np.median(tf)),
            "forward_backward_s": float(np.median(tb)), "points": points,
            "max_abs_u0_difference": du, "max_abs_du0_dtheta_difference": dsens,
            "max_abs_du0_dtheta_error_vs_fd": {"lqmpc": err_l, "cvxpylayers": err_c},
            "solver": f"cvxpylayers with diffcp, {both_args}",
            "interface": "jax"}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--points", type=int, default=10)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "bench_batch.json")
    a = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    res = bench_lqmpc(a.batch, a.repeats)
    cvx = bench_cvxpylayers(a.batch, a.repeats, a.points)
    load1 = os.getloadavg()[0]
    pu = res["per_state_us"]
    cu = res["cpu_per_state_us"]
    print(f"paper example, {a.batch} states, shared θ; per state, medians of {a.repeats}")
    for k in pu:
        print(f"  {k:24s} {pu[k]:8.1f} µs wall  {cu[k]:8.1f} µs CPU")
    print(f"best of {a.repeats}: 2 threads vs 1 {res['best_speedup_2_threads_vs_1']:.2f}×, vs "
          f"single calls {res['best_speedup_2_threads_vs_single_calls']:.1f}×")
    print(f"policy_batch 2 threads vs 1: {res['speedup_2_threads_vs_1']:.2f}×; vs single "
          f"calls: {res['speedup_2_threads_vs_single_calls']:.1f}× (1 thread: "
          f"{res['speedup_1_thread_vs_single_calls']:.1f}×); with ∂u0/∂θ vs single: "
          f"{res['sens_speedup_2_threads_vs_single']:.1f}×; pipeline 2 threads vs 1: "
          f"{res['pipeline_speedup_2_threads_vs_1']:.2f}×")
    if "skipped" in cvx:
        print(cvx["skipped"])
    else:
        print(f"cvxpylayers ({cvx['interface']}): forward {1e6 * cvx['forward_s'] / a.batch:.0f} "
              f"µs/state, forward+backward {1e6 * cvx['forward_backward_s'] / a.batch:.0f} "
              f"µs/state; max |Δu0| {cvx['max_abs_u0_difference']:.1e}, max |Δ∂u0/∂θ| "
              f"{cvx['max_abs_du0_dtheta_difference']:.1e}; vs central differences: lqmpc "
              f"{cvx['max_abs_du0_dtheta_error_vs_fd']['lqmpc']:.1e}, cvxpylayers "
              f"{cvx['max_abs_du0_dtheta_error_vs_fd']['cvxpylayers']:.1e}")
    out = {"lqmpc": res, "cvxpylayers": cvx, "load_before": load0, "load_after": load1,
           "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine()}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2))
    print(f"load {load0:.1f} → {load1:.1f} on {os.cpu_count()} CPUs; wrote {a.out}")


if __name__ == "__main__":
    main()
