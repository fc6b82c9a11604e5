"""∇θπθ (``policy_sensitivity``) against one ``value`` call, side by side in one process.

::

    python benchmarks/bench_sensitivity.py [--states 40] [--repeat 15]

Problems: the paper's example (``paper_linear_mpc()``, its 16 learnable entries) and a
4-state, 2-input, ``N = 10`` problem (the suite's spring chain at ``N = 10``) with **every**
θ field learnable (128 entries), the same problem with one learnable entry, and the paper's
scenario tree (``paper_tree_mpc()``: three noise scenarios, condensed, its 19 learnable
entries with the logits). For every
state (a fixed random sample) the calls are timed in turn (round robin, ``--repeat`` times,
the median kept; the garbage collector off, as ``timeit`` does), then the median over the
states is reported:

* ``value``: one public ``mpc.value(s, θ)`` call (warm-started, as in a learning step);
* ``sens``: ``policy_sensitivity(s, θ, solution=sol)`` — the condensed KKT system on the
  active set (:mod:`lqmpc.kernels.dpolicy`; for the tree :mod:`lqmpc.kernels.dpolicy_tree`);
* ``sens+value``: ``policy_sensitivity(s, θ)`` (solves Vθ(s) first): what a DPG step pays;
* ``reference``: the previous implementation (sparse form, data Jacobian, sparse LU),
  ``_policy_sensitivity_reference(s, θ, solution=sol)`` (for the tree: the sparse tree QP).

Writes ``benchmarks/results/bench_sensitivity.json``. Timings are not asserted anywhere.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from lqmpc import LinearMPC, Theta
from lqmpc.examples import paper_linear_mpc, paper_tree_mpc
from lqmpc.examples.suite import spring_chain
from lqmpc.mpc.theta import THETA_FIELDS

HERE = Path(__file__).resolve().parent


def four_state(learnable=tuple(THETA_FIELDS)):
    """The spring chain (4 states, 2 inputs) at ``N = 10`` with the given learnable fields."""
    p = spring_chain()
    m = p.mpc
    mpc = LinearMPC(4, 2, 10, gamma=0.95, u_lb=m.u_lb, u_ub=m.u_ub, x_lb=m.x_lb, x_ub=m.x_ub,
                    w=50.0, constrain_x0=False, constrain_terminal=True, form="condensed")
    th = Theta.create(4, 2, **{k: p.theta.values[k] for k in THETA_FIELDS},
                      learnable=learnable)
    rng = np.random.default_rng(0)
    S = rng.uniform([-0.9, -0.5, -0.2, -0.3], [0.9, 0.5, 0.2, 0.3], size=(200, 4))
    return mpc, th, S


def paper():
    mpc, th = paper_linear_mpc()
    rng = np.random.default_rng(0)
    return mpc, th, rng.uniform([-0.2, -0.8], [1.2, 0.8], size=(200, 2))


def paper_tree():
    mpc, th = paper_tree_mpc()
    rng = np.random.default_rng(0)
    return mpc, th, rng.uniform([-0.2, -0.8], [1.2, 0.8], size=(200, 2))


def _t(fn, out):
    t0 = time.perf_counter()
    fn()
    out.append(time.perf_counter() - t0)


def bench(mpc, th, S, states, repeat):
    """Median seconds per call of each operation (round robin per state)."""
    pts = []
    for s in S:
        sol = mpc.value(s, th)
        if sol.success and not sol.n_weakly_active:
            pts.append(s)
        if len(pts) == states:
            break
    per = {k: [] for k in ("value", "sens", "sens+value", "reference")}
    err = 0.0
    for s in pts:
        sol = mpc.value(s, th)
        new = mpc.policy_sensitivity(s, th, solution=sol)
        ref = mpc._policy_sensitivity_reference(s, th, solution=sol)
        err = max(err, float(np.max(np.abs(new - ref)) / max(1.0, np.max(np.abs(ref)))))
        t = {k: [] for k in per}
        gc.disable()  # as timeit: no collection inside a timed call
        for _ in range(repeat):
            _t(lambda s=s, sol=sol: mpc._policy_sensitivity_reference(s, th, solution=sol),
               t["reference"])
            mpc.value(s, th)  # untimed: the timed calls below follow a light call
            _t(lambda s=s: mpc.value(s, th), t["value"])
            _t(lambda s=s, sol=sol: mpc.policy_sensitivity(s, th, solution=sol), t["sens"])
            _t(lambda s=s: mpc.policy_sensitivity(s, th), t["sens+value"])
        gc.enable()
        for k in per:
            per[k].append(float(np.median(t[k])))
    med = {k: float(np.median(v)) for k, v in per.items()}
    return {
        "n_learnable": int(th.n_learnable), "states": len(pts),
        **{f"{k}_us": 1e6 * v for k, v in med.items()},
        "sens_over_value": med["sens"] / med["value"],
        "sens_plus_value_over_value": med["sens+value"] / med["value"],
        "reference_over_value": med["reference"] / med["value"],
        "speedup_vs_reference": med["reference"] / med["sens"],
        "max_rel_diff_vs_reference": err,
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=40)
    p.add_argument("--repeat", type=int, default=15)
    p.add_argument("--only", default=None,
                   help="run only the problems whose name contains this text")
    p.add_argument("--out", type=Path, default=HERE / "results" / "bench_sensitivity.json")
    a = p.parse_args(argv)
    problems = {
        "paper example (16 learnable)": paper(),
        "4 states, 2 inputs, N=10, every field learnable": four_state(),
        "4 states, 2 inputs, N=10, one learnable entry": four_state(("V0",)),
        "paper tree (3 scenarios, 19 learnable)": paper_tree(),
    }
    if a.only:
        problems = {k: v for k, v in problems.items() if a.only in k}
    load0 = os.getloadavg()[0]
    res = {}
    for name, (mpc, th, S) in problems.items():
        mpc.policy_sensitivity(S[0], th)  # compile, caches
        mpc._policy_sensitivity_reference(S[0], th)
        r = res[name] = bench(mpc, th, S, a.states, a.repeat)
        print(f"{name}: value {r['value_us']:.0f} µs | sens {r['sens_us']:.0f} µs "
              f"({r['sens_over_value']:.2f}×) | sens+value {r['sens+value_us']:.0f} µs "
              f"({r['sens_plus_value_over_value']:.2f}×) | reference {r['reference_us']:.0f} "
              f"µs ({r['reference_over_value']:.1f}×) | speed-up {r['speedup_vs_reference']:.0f}× "
              f"| max rel. diff {r['max_rel_diff_vs_reference']:.1e}")
    out = {"results": res, "repeat": a.repeat, "load_before": load0,
           "load_after": os.getloadavg()[0], "machine": platform.processor() or platform.machine(),
           "cpus": os.cpu_count()}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2))
    print(f"load {load0:.1f} → {out['load_after']:.1f}; wrote {a.out}")


if __name__ == "__main__":
    main()
