"""The public hot path against the raw solver call it wraps, side by side (issue 16).

On the paper's example (:func:`lqmpc.examples.paper_linear_mpc`), over one sequence of
states (a closed loop of the paper's system with exploration noise, then random states in
the state box, so that the state constraints and the slacks are active on many of them), per
state and in this order:

* **raw DAQP**: ``daqp.Model.update(f, bupper, blower)`` + ``solve()`` on the same condensed
  QP data, warm-started from the previous state like the scheme's own model, the vectors
  computed before the clock starts (the floor);
* **value (step by step)**: the public ``mpc.value`` with the hot path switched off (the
  implementation before it; the same numbers bit for bit);
* **value (default)**: the public ``mpc.value`` on the default path (condensed + DAQP, the
  hot path of :mod:`lqmpc.mpc.hot`), exact multipliers and the full verification;
* **raw activeset**: the compiled active-set solver's warm-started solve
  (:meth:`lqmpc.solvers.activeset_.ActiveSetBackend.update_solve`) on the same QP data;
* **value (activeset)**: ``mpc.value`` of ``LinearMPC(..., solver="activeset")`` (opt-in),
  vectors, solve and verification in one compiled call;
* **grad_theta**: ``mpc.grad_theta`` of the default value's solution (subgradients allowed,
  so that every state counts); its fields are made when first read, so
* **grad_theta + fields**: the same call followed by reading every field of the returned θ
  (``g.values``) and ``g.flatten()``, what a user of the fields pays.

Each is timed per call with ``time.perf_counter`` and the medians over the states are
reported, with the ratios to raw DAQP and grad/value, and the machine's load average
(``os.getloadavg``) before and after: the ratios, measured in one run, are what to compare.

Usage::

    python benchmarks/bench_hotpath.py [--states 3000] [--seed 0] [--out benchmarks/results]

Writes ``bench_hotpath.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import paper_linear_mpc


def states(n: int, seed: int) -> np.ndarray:
    """Half a closed loop of the paper's system (with exploration), half random states."""
    mpc, th = paper_linear_mpc()
    env = PaperLinearSystem()
    s, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n // 2):
        out.append(s.copy())
        a = np.clip(mpc.policy(s, th) + 0.3 * rng.standard_normal(1), -1, 1)
        s, *_ = env.step(a)
    out.extend(rng.uniform([-0.2, -1.2], [1.2, 1.2], size=(n - n // 2, 2)))
    return np.array(out)


def main() -> None:
    """Run the benchmark, print the table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    import daqp

    load0 = os.getloadavg()
    S = states(args.states, args.seed)
    mpc, th = paper_linear_mpc()
    ref, _ = paper_linear_mpc()
    ref.__dict__["_hot"] = None  # the step-by-step path (same numbers)
    try:
        act, _ = paper_linear_mpc(solver="activeset")
    except Exception:  # noqa: BLE001 - the opt-in backend is not there
        act = None
    b = mpc.builder
    data = b.assemble(th)
    vecs = [b.vectors(data, s, None) for s in S]
    model = daqp.Model()
    model.settings = mpc._backend("V").settings
    v0 = vecs[0]
    model.setup(data.P, v0.q, data.C, v0.hi_all, v0.lo_all,
                np.zeros(v0.hi_all.size, dtype=np.int32))
    names = ["raw DAQP", "value (step by step)", "value (default)", "grad_theta",
             "grad_theta + fields"]
    if act is not None:
        from lqmpc.solvers.activeset_ import ActiveSetBackend

        names[3:3] = ["raw activeset", "value (activeset)"]
        asb = ActiveSetBackend(b, {}, False)
        asb.solve(data, v0, False)
    T = {k: np.empty(len(S)) for k in names}
    pc = time.perf_counter
    # warm-up (compilation, caches) on the first states
    for s in S[:50]:
        ref.value(s, th)
        mpc.grad_theta(mpc.value(s, th), allow_subgradient=True)
        if act is not None:
            act.value(s, th)
    ok = 0
    for i, (s, v) in enumerate(zip(S, vecs, strict=True)):
        t0 = pc()
        model.update(f=v.q, bupper=v.hi_all, blower=v.lo_all)
        model.solve()
        t1 = pc()
        ref.value(s, th)
        t2 = pc()
        sol = mpc.value(s, th)
        t3 = pc()
        T["raw DAQP"][i] = t1 - t0
        T["value (step by step)"][i] = t2 - t1
        T["value (default)"][i] = t3 - t2
        if act is not None:
            t4 = pc()
            asb.ready(data, True)
            asb.update_solve(v.q, v.lo_all, v.hi_all)
            t5 = pc()
            act.value(s, th)
            T["raw activeset"][i] = t5 - t4
            T["value (activeset)"][i] = pc() - t5
        if sol.success:
            ok += 1
            t5 = pc()
            mpc.grad_theta(sol, allow_subgradient=True)
            t6 = pc()
            g = mpc.grad_theta(sol, allow_subgradient=True)
            _ = g.values, g.flatten()
            T["grad_theta"][i] = t6 - t5
            T["grad_theta + fields"][i] = pc() - t6
        else:
            T["grad_theta"][i] = T["grad_theta + fields"][i] = np.nan
    load1 = os.getloadavg()
    med = {k: float(np.nanmedian(t)) * 1e6 for k, t in T.items()}
    raw = med["raw DAQP"]
    val = med["value (default)"]
    rows = []
    # the ratio to the raw call each value wraps (DAQP's, or the active-set solver's)
    wraps = {"value (step by step)": raw, "value (default)": raw,
             "value (activeset)": med.get("raw activeset", np.nan)}
    print(f"paper example, {len(S)} states ({ok} solved), load average {load0[0]:.2f} → "
          f"{load1[0]:.2f}, {platform.processor() or platform.machine()}")
    print(f"{'':24s} {'median µs':>10s} {'/ raw DAQP':>11s} {'/ its raw':>10s} "
          f"{'/ value':>8s}")
    for k in names:
        own = med[k] / wraps[k] if k in wraps else np.nan
        rows.append({"name": k, "median_us": med[k], "ratio_raw_daqp": med[k] / raw,
                     "ratio_own_raw": own, "ratio_value": med[k] / val})
        print(f"{k:24s} {med[k]:10.1f} {med[k] / raw:11.2f} {own:10.2f} {med[k] / val:8.2f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"states": len(S), "solved": ok, "seed": args.seed, "loadavg_before": load0,
           "loadavg_after": load1, "rows": rows, "machine": platform.platform(),
           "note": "medians of per-call times, measured side by side per state"}
    (out / "bench_hotpath.json").write_text(json.dumps(res, indent=2))
    print(f"wrote {out / 'bench_hotpath.json'}")


if __name__ == "__main__":
    main()
