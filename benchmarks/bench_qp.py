"""Per-evaluation time of Vθ and Qθ on the paper example's closed loop, per form and backend.

Each evaluation is the full public call (``mpc.value`` / ``mpc.action_value``): QP vector
update, warm-started solve, exact multipliers (verified KKT point, refined on the active
set when needed) and the structured primal-dual solution. ``grad_theta`` is timed
separately. Every configuration runs on the same state sequence in the same process, and
medians are reported (the machine is shared and noisy).

Usage::

    python benchmarks/bench_qp.py [--states 300] [--repeat 3] [--out benchmarks/results]

Writes ``bench_qp.json`` and prints a table with ratios to the default backend.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import paper_linear_mpc

CONFIGS = [
    ("default (condensed+daqp)", dict()),
    ("condensed+osqp", dict(form="condensed", solver="osqp")),
    ("sparse+osqp", dict(form="sparse", solver="osqp")),
    ("sparse+qpsolvers:clarabel", dict(form="sparse", solver="qpsolvers:clarabel")),
    ("condensed+qpsolvers:daqp", dict(form="condensed", solver="qpsolvers:daqp")),
    ("condensed+qpsolvers:highs", dict(form="condensed", solver="qpsolvers:highs")),
]


def closed_loop(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    mpc, th = paper_linear_mpc()
    env = PaperLinearSystem()
    s, _ = env.reset(seed=seed)
    states, actions = [], []
    rng = np.random.default_rng(seed)
    for _ in range(n):
        states.append(s.copy())
        a = mpc.policy(s, th)
        actions.append(np.clip(a + 0.1 * rng.standard_normal(1), -1, 1))
        s, *_ = env.step(a)
    return np.array(states), np.array(actions)


def raw_daqp(states, mpc, theta) -> list[float]:
    """The floor: DAQP's own persistent model on our condensed QP, no lqmpc post-processing."""
    import daqp

    b = mpc.builder
    data = b.assemble(theta)
    m = daqp.Model()
    v = b.vectors(data, states[0], None)
    bu = np.clip(np.concatenate([v.ub, v.u]), -1e30, 1e30)
    bl = np.clip(np.concatenate([v.lb, v.l]), -1e30, 1e30)
    m.settings = {"eps_prox": -1.0}
    m.setup(data.P, v.q, data.C, bu, bl, np.zeros(bu.size, dtype=np.int32))
    times = []
    for s in states:
        t0 = time.perf_counter()
        v = b.vectors(data, s, None)
        bu = np.clip(np.concatenate([v.ub, v.u]), -1e30, 1e30)
        bl = np.clip(np.concatenate([v.lb, v.l]), -1e30, 1e30)
        m.update(f=v.q, bupper=bu, blower=bl)
        m.solve()
        times.append(time.perf_counter() - t0)
    return times


def time_config(opts, states, actions, repeat, warm=True):
    mpc, th = paper_linear_mpc(**opts)
    tv, tq, tg, its, solve_t = [], [], [], [], []
    failed = 0
    for _ in range(repeat):
        for s, a in zip(states, actions, strict=True):
            t0 = time.perf_counter()
            v = mpc.value(s, th, warm=warm)
            t1 = time.perf_counter()
            q = mpc.action_value(s, a, th, warm=warm)
            t2 = time.perf_counter()
            if q.success and not q.n_weakly_active:
                mpc.grad_theta(q)
                tg.append(time.perf_counter() - t2)
            tv.append(t1 - t0)
            tq.append(t2 - t1)
            its.append(v.iterations)
            solve_t.append(v.solve_time)
            failed += (not v.success) + (not q.success)
    return {
        "V_us": float(np.median(tv) * 1e6),
        "Q_us": float(np.median(tq) * 1e6),
        "grad_us": float(np.median(tg) * 1e6),
        "backend_us": float(np.median(solve_t) * 1e6),
        "iterations": float(np.median(its)),
        "V_p90_us": float(np.percentile(tv, 90) * 1e6),
        "failed_solves": failed,
        "solves": 2 * len(tv),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=300)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument("--quick", action="store_true", help="skip the slow stateless backends")
    args = p.parse_args()
    states, actions = closed_loop(args.states, args.seed)
    rows = {}
    for name, opts in CONFIGS:
        if args.quick and "qpsolvers" in name:
            continue
        rep = 1 if "qpsolvers" in name else args.repeat
        rows[name] = time_config(opts, states, actions, rep)
        if "osqp" in name:
            rows[name + " cold"] = time_config(opts, states, actions, 1, warm=False)
    mpc, th = paper_linear_mpc()
    floor = raw_daqp(states, mpc, th)
    ref = rows["default (condensed+daqp)"]["V_us"]
    print(f"{'configuration':34s} {'V µs':>8s} {'Q µs':>8s} {'grad µs':>8s} "
          f"{'backend µs':>10s} {'iters':>6s} {'V/default':>9s} {'failed':>7s}")
    for name, r in rows.items():
        print(f"{name:34s} {r['V_us']:8.1f} {r['Q_us']:8.1f} {r['grad_us']:8.1f} "
              f"{r['backend_us']:10.1f} {r['iterations']:6.0f} {r['V_us'] / ref:9.2f} "
              f"{r['failed_solves']:7d}")
    print(f"{'raw daqp.Model floor':34s} {np.median(floor) * 1e6:8.1f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "machine": platform.platform(),
        "python": platform.python_version(),
        "states": args.states,
        "repeat": args.repeat,
        "results": rows,
        "raw_daqp_floor_us": float(np.median(floor) * 1e6),
        "grad_fraction_of_Q": rows["default (condensed+daqp)"]["grad_us"]
        / rows["default (condensed+daqp)"]["Q_us"],
    }
    (out / "bench_qp.json").write_text(json.dumps(result, indent=2))
    print(f"wrote {out / 'bench_qp.json'}")


if __name__ == "__main__":
    main()
