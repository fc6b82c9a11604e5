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
   ratio of 2 threads is bounded by the cores the process actually gets, and a control
   measured in the same rounds says how many: two SHA-256 (GIL released) on 1 and on 2
   threads (``control_speedup_2_threads_vs_1``).
2. Forward + backward: ``value_batch(S, θ, sensitivity=True)`` (∂u0/∂θ of every sample)
   against the loop of ``value`` + ``policy_sensitivity``.
3. The pipeline in two threads (two clones of the scheme, each solving half of the states
   with ``value``) against one thread: whether DAQP's call releases the GIL.
4. cvxpylayers' batched forward and backward on the same QP (cvxpy, DPP; JAX interface,
   as PyTorch is not installed here), if ``cvxpylayers.jax`` imports (``pip install
   lqmpc[bench]``), timed round robin with ``policy_batch`` and ``value_batch(...,
   sensitivity=True)`` (2 threads) on the same states: (a) lqmpc's condensed QP with the
   state as parameter (:func:`cvxpy_paper.cvxpy_condensed`), forward and forward + backward
   of ``∂u0/∂s``; (b) the paper's sparse QP with θ's fields (f, A, B, b, x_lb, x_ub) and
   ``s`` as parameters, forward and forward + backward of ``∂u0/∂θ``. diffcp with Clarabel
   at tight tolerances (:data:`CLARABEL_TIGHT`) and its dense backward, the accuracy the
   comparison is made at: ``u0`` against lqmpc over the batch (a), ``∂u0/∂s`` against
   central differences of lqmpc's u0 (a), ``u0`` and ``∂u0/∂θ`` against lqmpc and central
   differences on ``--points`` states (b).

Writes ``benchmarks/results/bench_batch.json``. Timings are not asserted anywhere.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import resource
import threading
import time
from pathlib import Path

import numpy as np
from cvxpy_paper import cvxpy_condensed, cvxpy_problem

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


_BLOB = os.urandom(1 << 21)


def _control(threads: int) -> float:
    """Wall time of two SHA-256 of 2 MB on ``threads`` threads (≈ a batch's duration).

    hashlib releases the GIL: the ratio of 1 to 2 threads is the parallelism the machine
    lends the process at that moment, the ceiling of any 2-thread speed-up measured beside.
    """
    def job():
        hashlib.sha256(_BLOB).digest()

    t0 = time.perf_counter()
    if threads == 1:
        job()
        job()
    else:
        other = threading.Thread(target=job)
        other.start()
        job()
        other.join()
    return time.perf_counter() - t0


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
    control = {1: [], 2: []}  # what the machine lends two threads, in the same rounds
    for _ in range(repeats):
        for k, fn in conf.items():
            w, c = _timed(fn)
            wall[k].append(w)
            cpu[k].append(c)
        for t in (1, 2):
            control[t].append(_control(t))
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
        # the spread: the ratio of each round (1 and 2 threads back to back), quartiles
        "speedup_2_threads_vs_1_round_quartiles": [float(x) for x in np.percentile(
            np.divide(wall["batch_1_thread"], wall["batch_2_threads"]), [25, 50, 75])],
        "speedup_2_threads_vs_single_calls": med["single_calls"] / med["batch_2_threads"],
        "control_speedup_2_threads_vs_1": float(np.median(control[1]) / np.median(control[2])),
        "control": "two SHA-256 of 2 MB (GIL released) in 1 thread, then in 2 threads",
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


#: Clarabel's tolerances inside diffcp for the comparison at matched accuracy (its defaults
#: leave |Δu0| ≈ 3e-5 against lqmpc; tighter than these changes nothing, the cone form of
#: the quadratic cost stops at ≈ 4e-6, where cvxpy + Clarabel on the QP itself agrees to
#: 1e-11), and diffcp's dense backward (its default ``lsqr`` leaves ≈ 3e-3 in ∂u0/∂s
#: whatever the tolerances, ≈ 2e-3 in ∂u0/∂θ at the default ones)
CLARABEL_TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12,
                  "tol_ktratio": 1e-14, "max_iter": 400}


def _fd_u0_ds(mpc, th, S, h=1e-6):
    """Central differences of lqmpc's batched u0[0] in ``s``, shape (B, nx) (the referee)."""
    cols = [(mpc.policy_batch(S + h * e, th).u0[:, 0] - mpc.policy_batch(S - h * e, th).u0[:, 0])
            / (2 * h) for e in np.eye(S.shape[1])]
    return np.stack(cols, axis=1)


def bench_cvxpylayers(batch, repeats, points):
    """cvxpylayers (JAX) batched forward/backward on the same QP, and its agreement.

    Two layers: lqmpc's condensed QP with the state as parameter (forward; backward
    ∂u0/∂s), and the paper's sparse QP with θ's fields (f, A, B, b, x_lb, x_ub) and ``s`` as
    parameters (forward; backward ∂u0/∂θ). Timed round robin with lqmpc's
    ``policy_batch`` and ``value_batch(sensitivity=True)`` (2 threads) on the same states.
    """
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
    cprob, cs, cz = cvxpy_condensed(mpc, theta)
    clayer = CvxpyLayer(cprob, parameters=[cs], variables=[cz])
    vals = theta.values
    S = _states(batch)

    def args(Sb):
        B = Sb.shape[0]
        rep = [np.broadcast_to(np.asarray(vals[k], float), (B, *np.shape(vals[k])))
               for k in ORDER[1:]]
        return [jnp.asarray(Sb)] + [jnp.asarray(np.array(r)) for r in rep]

    # Clarabel (interior point) at tight tolerances for an accuracy comparable to lqmpc's
    # exact active-set points; diffcp's thread pools with 2 threads, as lqmpc's batch
    solver_args = {"solve_method": "Clarabel", "n_jobs_forward": 2, **CLARABEL_TIGHT}
    both_args = {**solver_args, "n_jobs_backward": 2, "mode": "dense"}
    a = args(S)
    Sj = jnp.asarray(S)

    def fwd():
        (uc,) = layer(*a, solver_args=solver_args)
        uc.block_until_ready()

    def loss(*xs):
        (uc,) = layer(*xs, solver_args=both_args)
        return uc[:, 0, 0].sum()

    grad = jax.grad(loss, argnums=tuple(range(len(ORDER))))

    def both():
        jax.block_until_ready(grad(*a))

    def cfwd():
        clayer(Sj, solver_args=solver_args)[0].block_until_ready()

    cgrad = jax.grad(lambda x: clayer(x, solver_args=both_args)[0][:, 0].sum())

    def cboth():
        cgrad(Sj).block_until_ready()

    conf = {
        "cvxpylayers_condensed_forward": cfwd,
        "cvxpylayers_condensed_forward_backward_du0_ds": cboth,
        "cvxpylayers_sparse_forward": fwd,
        "cvxpylayers_sparse_forward_backward_du0_dtheta": both,
        "lqmpc_policy_batch_2_threads": lambda: mpc.policy_batch(S, theta, threads=2),
        "lqmpc_value_batch_sensitivity_2_threads": lambda: mpc.value_batch(
            S, theta, sensitivity=True, threads=2),
    }
    wall = {k: [] for k in conf}
    for fn in conf.values():
        fn()  # compile, caches
    rounds = max(1, repeats // 3)
    for _ in range(rounds):
        for k, fn in conf.items():
            t0 = time.perf_counter()
            fn()
            wall[k].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) for k, v in wall.items()}
    us = {k: 1e6 * v / batch for k, v in med.items()}
    lq_f, lq_s = med["lqmpc_policy_batch_2_threads"], med["lqmpc_value_batch_sensitivity_2_threads"]
    # the condensed layer's agreement over every state: u0, and ∂u0/∂s against central
    # differences of lqmpc's exact u0
    r_all = mpc.policy_batch(S, theta, threads=2)
    zc = np.asarray(clayer(Sj, solver_args=solver_args)[0])
    dev = np.abs(zc[:, :mpc.nu] - r_all.u0).max(axis=1)
    g_c = np.asarray(cgrad(Sj))
    fd_s = _fd_u0_ds(mpc, theta, S)
    e_s = np.abs(g_c - fd_s).max(axis=1)
    condensed = {
        "parameters": "s (the state)", "backward": "d u0[0] / d s",
        "forward_s": med["cvxpylayers_condensed_forward"],
        "forward_backward_s": med["cvxpylayers_condensed_forward_backward_du0_ds"],
        "max_abs_u0_difference": float(dev.max()),
        "states_u0_difference_above_1e-6": int((dev > 1e-6).sum()),
        "max_abs_du0_ds_error_vs_lqmpc_fd": float(e_s.max()),
        "median_abs_du0_ds_error_vs_lqmpc_fd": float(np.median(e_s)),
    }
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
    return {"batch": batch, "rounds": rounds,
            "forward_s": med["cvxpylayers_sparse_forward"],
            "forward_backward_s": med["cvxpylayers_sparse_forward_backward_du0_dtheta"],
            "points": points,
            "max_abs_u0_difference": du, "max_abs_du0_dtheta_difference": dsens,
            "max_abs_du0_dtheta_error_vs_fd": {"lqmpc": err_l, "cvxpylayers": err_c},
            "condensed": condensed,
            "per_state_us": us,
            "speedup_lqmpc_policy_batch_vs_condensed_forward": (
                med["cvxpylayers_condensed_forward"] / lq_f),
            "speedup_lqmpc_policy_batch_vs_sparse_forward": (
                med["cvxpylayers_sparse_forward"] / lq_f),
            "speedup_lqmpc_sensitivity_batch_vs_condensed_forward_backward": (
                med["cvxpylayers_condensed_forward_backward_du0_ds"] / lq_s),
            "speedup_lqmpc_sensitivity_batch_vs_sparse_forward_backward": (
                med["cvxpylayers_sparse_forward_backward_du0_dtheta"] / lq_s),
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
    q = res["speedup_2_threads_vs_1_round_quartiles"]
    print(f"2 threads vs 1 per round: quartiles {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f}; the "
          f"machine lent 2 threads {res['control_speedup_2_threads_vs_1']:.2f}× (control: "
          f"{res['control']})")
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
        cd = cvx["condensed"]
        print(f"cvxpylayers, lqmpc's condensed QP with s as parameter: max |Δu0| over "
              f"{a.batch} states {cd['max_abs_u0_difference']:.1e} "
              f"({cd['states_u0_difference_above_1e-6']} above 1e-6); max |∂u0/∂s − lqmpc's "
              f"central differences| {cd['max_abs_du0_ds_error_vs_lqmpc_fd']:.1e} (median "
              f"{cd['median_abs_du0_ds_error_vs_lqmpc_fd']:.1e})")
        print(f"side by side, per state, medians of {cvx['rounds']} rounds:")
        for k, v in cvx["per_state_us"].items():
            print(f"  {k:48s} {v:10.1f} µs")
        print("lqmpc policy_batch (2 threads) faster than cvxpylayers' forward: condensed "
              f"{cvx['speedup_lqmpc_policy_batch_vs_condensed_forward']:.0f}×, sparse "
              f"{cvx['speedup_lqmpc_policy_batch_vs_sparse_forward']:.0f}×; value_batch with "
              "∂u0/∂θ faster than forward+backward: condensed (∂u0/∂s) "
              f"{cvx['speedup_lqmpc_sensitivity_batch_vs_condensed_forward_backward']:.0f}×, "
              "sparse (∂u0/∂θ) "
              f"{cvx['speedup_lqmpc_sensitivity_batch_vs_sparse_forward_backward']:.0f}×")
    out = {"lqmpc": res, "cvxpylayers": cvx, "load_before": load0, "load_after": load1,
           "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine()}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2))
    print(f"load {load0:.1f} → {load1:.1f} on {os.cpu_count()} CPUs; wrote {a.out}")


if __name__ == "__main__":
    main()
