"""Long horizons with the defaults (issue 16): reliability, growth with N, Riccati vs OSQP.

1. The paper's example, ``paper_linear_mpc(horizon=N)`` with the defaults, N ∈ {10, 40, 80,
   160}, over seeded states (40; the first is s = [0.03242225, −0.06808291], which failed
   with the old defaults at N = 40 and 160): failed solves, median solve time, and the
   largest difference of the value from the scheme's definition solved by cvxpy + Clarabel
   (tests/reference_qp.py) and of the value and input from the sparse form with OSQP (where
   that succeeds). Side by side in the same loop: the sparse form with the Riccati backend,
   the sparse form with OSQP and the old defaults (condensed + DAQP up to N·nx = 320), the
   last two on fewer states (each ≈ 3 s per solve at N = 160).
2. ``t(N = 160) / t(N = 10)`` of the defaults (target ≤ 20), and of the Riccati backend alone.
3. A random problem (nx = 10, nu = 4, N = 30, as bench_scaling.py's): the raw Riccati
   interior point against OSQP's sparse solve, at matched accuracy (the distance of ``z`` from
   the exact verified point: OSQP polished, i.e. exact, and OSQP unpolished at ε = 1e-10),
   and the public ``value`` of both (exact multipliers), medians over the same states.

Usage::

    python benchmarks/bench_long_horizon.py [--quick] [--out benchmarks/results]

Writes ``bench_long_horizon.json`` and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

from bench_scaling import closed_loop_states, random_problem  # noqa: E402
from reference_qp import problem_of, reference  # noqa: E402

from lqmpc import LinearMPC  # noqa: E402
from lqmpc.examples import paper_linear_mpc  # noqa: E402
from lqmpc.solvers import make_backend  # noqa: E402

HORIZONS = [10, 40, 80, 160]
#: Targets of issue 16.
TARGET_RATIO = 20.0
TARGET_SPEEDUP = 3.0
MATCH = 1e-6


def paper_states(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    S = np.column_stack([rng.uniform(-0.2, 1.2, n), rng.uniform(-1.0, 1.0, n)])
    S[0] = [0.03242225, -0.06808291]
    return S


def _timed(mpc, s, th):
    t0 = time.perf_counter()
    sol = mpc.value(s, th)
    return sol, time.perf_counter() - t0


def paper_rows(n_states: int, n_old: int, n_osqp: int) -> list[dict]:
    rows = []
    S = paper_states(n_states)
    for N in HORIZONS:
        dflt, th = paper_linear_mpc(horizon=N)
        osqp, _ = paper_linear_mpc(horizon=N, form="sparse")
        old, _ = paper_linear_mpc(horizon=N, form="condensed")  # the old rule's pick
        ric10 = paper_linear_mpc(horizon=N, form="sparse", solver="riccati")[0]
        P = problem_of(dflt, th)
        for m in (dflt, osqp, old, ric10):  # warm-up (compilation, workspaces)
            m.value(S[1], th)
        t_d, t_o, t_old, t_r = [], [], [], []
        fail_d = fail_o = fail_old = 0
        dv_ref, dv_o, du_o = [], [], []
        for i, s in enumerate(S):
            sd, td = _timed(dflt, s, th)
            _, tr = _timed(ric10, s, th)
            t_d.append(td)
            t_r.append(tr)
            fail_d += not sd.success
            so = None
            if i < n_osqp:
                so, to = _timed(osqp, s, th)
                t_o.append(to)
                fail_o += not so.success
            if i < n_old:
                sold, told = _timed(old, s, th)
                t_old.append(told)
                fail_old += not sold.success
            status, value, _u0, _ = reference(P, s)
            if sd.success and status == "optimal":
                dv_ref.append(abs(sd.value - value))
            if sd.success and so is not None and so.success:
                dv_o.append(abs(sd.value - so.value))
                du_o.append(float(np.abs(sd.u0 - so.u0).max()))
        rows.append({
            "N": N, "form": dflt.form, "solver": dflt.solver, "states": len(S),
            "fail_default": fail_d, "osqp_states": min(n_osqp, len(S)),
            "fail_sparse_osqp": fail_o,
            "old_states": min(n_old, len(S)), "fail_old_default": fail_old,
            "default_ms": 1e3 * float(np.median(t_d)),
            "sparse_osqp_ms": 1e3 * float(np.median(t_o)),
            "riccati_ms": 1e3 * float(np.median(t_r)),
            "old_default_ms": 1e3 * float(np.median(t_old)) if t_old else float("nan"),
            "max_dV_clarabel": float(max(dv_ref)) if dv_ref else float("nan"),
            "n_clarabel": len(dv_ref),
            "max_dV_osqp": float(max(dv_o)) if dv_o else float("nan"),
            "max_du0_osqp": float(max(du_o)) if du_o else float("nan"),
            "n_osqp": len(dv_o),
        })
        r = rows[-1]
        print(f"N={N:4d} {r['form']}+{r['solver']}: fails {fail_d}/{len(S)} "
              f"({r['default_ms']:.3g} ms) | sparse+osqp fails {fail_o}/{r['osqp_states']} "
              f"({r['sparse_osqp_ms']:.3g} ms) | old default fails {fail_old}/{r['old_states']} "
              f"({r['old_default_ms']:.4g} ms) | max|ΔV| Clarabel {r['max_dV_clarabel']:.1e}, "
              f"OSQP {r['max_dV_osqp']:.1e}, max|Δu0| OSQP {r['max_du0_osqp']:.1e}", flush=True)
    return rows


def random_rows(n_states: int) -> dict:
    nx, nu, N = 10, 4, 30
    m0, th, A, B, rng = random_problem(nx, nu, N, "condensed", 0)
    S = closed_loop_states(m0, th, A, B, rng, n_states)

    def scheme(solver):
        return LinearMPC(nx, nu, N, gamma=0.95, u_lb=-np.ones(nu), u_ub=np.ones(nu),
                         x_lb=-np.ones(nx), x_ub=np.ones(nx), w=10.0, form="sparse",
                         solver=solver)

    ric, osq = scheme("riccati"), scheme("osqp")
    b = ric.builder
    data = ric._data(th)
    exact = []
    for s in S:
        sol = ric.value(s, th)
        ref = osq.value(s, th)
        assert sol.success and ref.success
        exact.append(sol._z)
    raws = {
        "riccati": make_backend("riccati", b, {}, False),
        "osqp_polished": make_backend("osqp", b, {}, False),
        "osqp_eps1e-10": make_backend("osqp", b, {"eps_abs": 1e-10, "eps_rel": 1e-10,
                                                  "polishing": False, "max_iter": 100000},
                                      False),
    }
    t = {k: [] for k in raws}
    err = {k: [] for k in raws}
    tv = {"riccati": [], "osqp": []}
    for be in raws.values():  # warm-up
        be.solve(data, b.vectors(data, S[0], None))
    for s, zs in zip(S, exact, strict=True):
        vec = b.vectors(data, s, None)
        for k, be in raws.items():
            t0 = time.perf_counter()
            raw = be.solve(data, vec)
            t[k].append(time.perf_counter() - t0)
            err[k].append(float(np.abs(raw.z - zs).max()))
        for k, m in (("riccati", ric), ("osqp", osq)):
            _, dt = _timed(m, s, th)
            tv[k].append(dt)
    out = {"nx": nx, "nu": nu, "N": N, "states": len(S)}
    for k in raws:
        out[f"raw_{k}_ms"] = 1e3 * float(np.median(t[k]))
        out[f"raw_{k}_err_median"] = float(np.median(err[k]))
        out[f"raw_{k}_err_max"] = float(np.max(err[k]))
    for k in tv:
        out[f"value_{k}_ms"] = 1e3 * float(np.median(tv[k]))
    out["speedup_vs_polished"] = out["raw_osqp_polished_ms"] / out["raw_riccati_ms"]
    out["speedup_vs_eps1e-10"] = out["raw_osqp_eps1e-10_ms"] / out["raw_riccati_ms"]
    out["speedup_value"] = out["value_osqp_ms"] / out["value_riccati_ms"]
    print(f"random nx={nx}, nu={nu}, N={N} ({len(S)} states), medians:")
    for k in raws:
        print(f"  raw {k:14s} {out[f'raw_{k}_ms']:8.3f} ms   |z − z*| median "
              f"{out[f'raw_{k}_err_median']:.1e}, max {out[f'raw_{k}_err_max']:.1e}")
    print(f"  value riccati {out['value_riccati_ms']:.3f} ms, value osqp "
          f"{out['value_osqp_ms']:.3f} ms (exact multipliers, verified)")
    print(f"  raw speed-up vs OSQP: {out['speedup_vs_polished']:.1f}× (polished, exact), "
          f"{out['speedup_vs_eps1e-10']:.1f}× (ε = 1e-10); value: {out['speedup_value']:.2f}× "
          f"(target ≥ {TARGET_SPEEDUP:g}×)")
    return out


def closed_loop_rows(steps: int, seed: int = 3) -> dict[int, dict]:
    """Warm ``value`` along a closed loop of the plant with the defaults, per N.

    The seeded-state timings above follow a cvxpy + Clarabel solve each (cold caches, no
    warm start between states); here each N runs ``steps`` steps of
    :class:`lqmpc.envs.PaperLinearSystem` (``a = sat(u0 + 0.1 e)``), the first 20 not timed,
    so that N = 10 takes its warm hot path. Medians in ms and the number of failed solves.
    """
    from lqmpc.envs import PaperLinearSystem

    out = {}
    for N in HORIZONS:
        mpc, th = paper_linear_mpc(horizon=N)
        env = PaperLinearSystem()
        s, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        ts, fails = [], 0
        for _ in range(steps):
            t0 = time.perf_counter()
            sol = mpc.value(s, th)
            ts.append(time.perf_counter() - t0)
            fails += not sol.success
            u = sol.u0 if sol.success else np.zeros(1)
            s, *_ = env.step(np.clip(u + 0.1 * rng.standard_normal(1), -1.0, 1.0))
        out[N] = {"ms": 1e3 * float(np.median(ts[20:])), "failed": fails, "steps": steps}
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 states, N ≤ 80")
    ap.add_argument("--states", type=int, default=40)
    ap.add_argument("--old-states", type=int, default=10,
                    help="states for the old defaults (≈ 3 s per solve at N = 160)")
    ap.add_argument("--osqp-states", type=int, default=20,
                    help="states for the sparse form with OSQP (≈ 3 s per solve at N = 160)")
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args(argv)
    global HORIZONS
    n, n_old, n_osqp = args.states, args.old_states, args.osqp_states
    if args.quick:
        HORIZONS = [10, 40, 80]
        n, n_old, n_osqp = 10, 3, 5
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average {load:.2f}; {platform.processor() or platform.machine()}")
    rows = paper_rows(n, n_old, n_osqp)
    by = {r["N"]: r for r in rows}
    hi = max(by)
    ratio = by[hi]["default_ms"] / by[10]["default_ms"]
    ratio_r = by[hi]["riccati_ms"] / by[10]["riccati_ms"]
    total = sum(r["fail_default"] for r in rows)
    match = all(r["max_dV_clarabel"] <= MATCH and (r["n_osqp"] == 0 or (
        r["max_dV_osqp"] <= MATCH and r["max_du0_osqp"] <= MATCH)) for r in rows)
    print(f"defaults: {total} failed of {sum(r['states'] for r in rows)}; matches to "
          f"{MATCH:g}: {match}; t(N={hi})/t(N=10) = {ratio:.0f} (target ≤ {TARGET_RATIO:g}); "
          f"Riccati backend alone: {ratio_r:.1f}")
    loop = closed_loop_rows(100 if args.quick else 300)
    ratio_loop = loop[hi]["ms"] / loop[10]["ms"]
    print("closed loop (warm), medians: " + ", ".join(
        f"N={N} {r['ms']:.3f} ms ({r['failed']} failed)" for N, r in loop.items())
        + f"; t(N={hi})/t(N=10) = {ratio_loop:.0f}")
    rand = random_rows(10 if args.quick else 20)
    out = {"load": load, "machine": platform.platform(), "quick": args.quick,
           "paper": rows, "failed_default": total, "match": match, "ratio_default": ratio,
           "ratio_riccati": ratio_r, "ratio_N": hi, "target_ratio": TARGET_RATIO,
           "closed_loop": {str(N): r for N, r in loop.items()},
           "ratio_closed_loop": ratio_loop,
           "random": rand, "target_speedup": TARGET_SPEEDUP}
    path = Path(args.out)
    path.mkdir(parents=True, exist_ok=True)
    (path / "bench_long_horizon.json").write_text(json.dumps(out, indent=2))
    print(f"wrote {path / 'bench_long_horizon.json'}")


if __name__ == "__main__":
    main()
