"""Economic NMPC (SQP) of the evaporator: time per solve in the learning loop.

Usage::

    python benchmarks/bench_nmpc.py [--steps 200] [--seed 3] [--settings osqp,active-set] [--w 1]

Runs the solves of the paper's learning step on the evaporator (``lqmpc.experiments.
evaporator.build`` with the default configuration, θ fixed at the economic tuning): per time
step the behaviour solve ``Vθ(s)``, an ε-greedy action, the plant step, ``Qθ(s, a)`` and
``Vθ(s⁺)`` (each retried from the Vθ guess and cold on failure, as the experiment does), on

* ``noisy``: the stochastic plant (the paper's run), and
* ``deterministic``: the noise-free plant from the economic steady state, which sits on
  the kink ``X2 = 25`` (the state bound is active at the optimum).

For each QP strategy of :class:`lqmpc.nmpc.NonlinearMPC` (``qp_method="osqp"``: every SQP
subproblem by OSQP at ``eps = 1e-9`` then refined; ``"active-set"``: active-set solves
warm-started from the SQP iterate, OSQP only as the fallback) it reports the median and
90th percentile wall time per solve (the whole public call, retries included), the mean
SQP and QP iterations per solve (QP iterations: OSQP iterations plus equality-constrained
solves), failed solves (before and after the retries), the largest difference of the
values and first inputs to the first strategy along the same closed loop (same seeds), and
of the multipliers (relative to ``1 + max |y|``; they are unique only where LICQ holds: a
Qθ whose ``x_1 = f(s, a) + c_f`` sits on its bound has a one-parameter family of them, and
the strategies may return different members). The JSON also has the mean times per V and
Q solve and per learning step (the three solves) and, per strategy, how the SQP
subproblems were solved (:attr:`lqmpc.nmpc.NonlinearMPC.qp_paths`: from the iterate's
active set, from the loose OSQP solve's, by tight OSQP).
It also times the two derivatives a learning step takes from the converged solutions:
``∇θQ`` (:meth:`~lqmpc.nmpc.NonlinearMPC.grad_theta` of the Qθ solve, Q-learning) and ``∇θπθ``
(:meth:`~lqmpc.nmpc.NonlinearMPC.policy_sensitivity` of the behaviour solve, the policy
gradient), with the number of sensitivities that raised.
Writes ``benchmarks/results/nmpc.json``. Timings are not asserted anywhere.
"""

from __future__ import annotations

import argparse
import inspect
import json
import platform
import time
from pathlib import Path

import numpy as np

from lqmpc.evaporator import U_LB, U_UB, EvaporatorEnv
from lqmpc.exceptions import DifferentiationError
from lqmpc.experiments.evaporator import EvaporatorConfig, build
from lqmpc.nmpc import NonlinearMPC

RESULTS = Path(__file__).parent / "results"
SETTINGS = ("osqp", "active-set")
SCENARIOS = {"noisy": 1.0, "deterministic": 0.0}


def _schemes(parts, setting: str):
    """Three schemes (behaviour, Q, V) like the experiment's, with the QP strategy."""
    mpc = parts["mpc"]
    kw = dict(gamma=mpc.gamma, u_lb=mpc.u_lb, u_ub=mpc.u_ub, w=mpc.w, u_guess=mpc.u_guess)
    if "qp_method" in inspect.signature(NonlinearMPC).parameters:
        kw["qp_method"] = setting
    elif setting != SETTINGS[0]:
        return None  # a version of lqmpc without the option: only the OSQP path exists
    return tuple(NonlinearMPC(parts["model"], mpc.horizon, **kw) for _ in range(3))


def _timed(fn, *args, guess=None):
    """One solve with the experiment's retries; returns (solution, seconds, failed_first)."""
    t0 = time.perf_counter()
    sol = fn(*args)
    first_failed = not sol.success
    if not sol.success and guess is not None:
        sol = fn(*args, guess=guess)
    if not sol.success:
        sol = fn(*args, warm=False)
    return sol, time.perf_counter() - t0, first_failed


def run(setting: str, noise: float, steps: int, seed: int, w: float | None = None
        ) -> dict | None:
    """Closed loop of ``steps`` learning steps; per-solve statistics."""
    cfg = EvaporatorConfig(noise_scale=noise)
    if w is not None:
        cfg = EvaporatorConfig(noise_scale=noise, w=w)
    parts = build(cfg)
    schemes = _schemes(parts, setting)
    if schemes is None:
        return None
    beh, mpc_q, mpc = schemes
    # ∇θQ: grad_theta (``gradient`` in versions of lqmpc before the Scheme protocol)
    grad_fn = getattr(mpc_q, "grad_theta", None) or mpc_q.gradient
    theta = parts["theta0"]
    env = EvaporatorEnv(model=parts["model"], noise_scale=noise, constraint_weight=cfg.w)
    s, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rec = {k: [] for k in ("V_s", "Q_s", "step_s", "sqp", "qp", "values", "u0", "mult",
                           "grad_s", "sens_s")}
    sens_failed = 0
    fails = {"V_first": 0, "Q_first": 0, "V": 0, "Q": 0}
    prev_u = 0.5 * (U_LB + U_UB)
    # warm-up (numba compilation, first OSQP setup), not timed
    beh.value(s, theta)
    beh.reset_warm_start()
    for _ in range(steps):
        vb, t, f1 = _timed(beh.value, s, theta)
        rec["V_s"].append(t)
        fails["V_first"] += f1
        fails["V"] += not vb.success
        u0 = vb.u0 if vb.success else prev_u
        prev_u = u0
        a = u0.copy()
        if rng.random() < cfg.epsilon:
            a = np.clip(u0 + cfg.explore_scale * rng.standard_normal(2), U_LB, U_UB)
        s_next, *_ = env.step(a)
        q, tq, f1 = _timed(mpc_q.action_value, s, a, theta,
                           guess=vb if vb.success else None)
        rec["Q_s"].append(tq)
        fails["Q_first"] += f1
        fails["Q"] += not q.success
        v, tv, f1 = _timed(mpc.value, s_next, theta)
        rec["V_s"].append(tv)
        fails["V_first"] += f1
        fails["V"] += not v.success
        if q.success:
            t0 = time.perf_counter()
            grad_fn(q, allow_subgradient=True)
            rec["grad_s"].append(time.perf_counter() - t0)
        if vb.success:
            t0 = time.perf_counter()
            try:
                beh.policy_sensitivity(vb, allow_subgradient=True)
            except DifferentiationError:
                sens_failed += 1
            rec["sens_s"].append(time.perf_counter() - t0)
        for sol in (vb, q, v):
            rec["sqp"].append(sol.iterations)
            rec["qp"].append(sol.qp_iterations)
        rec["step_s"].append(t + tq + tv)
        rec["values"].append([vb.value, q.value, v.value])
        rec["mult"].append(np.concatenate([_multipliers(sol) for sol in (vb, q, v)]))
        rec["u0"].append(np.concatenate([vb.u0, v.u0]))
        s = s_next
    all_s = np.array(rec["V_s"] + rec["Q_s"])
    paths: dict[str, int] = {}
    for name, sch in zip(("behaviour", "Q", "V"), schemes, strict=True):
        for k, n in getattr(sch, "qp_paths", {}).items():
            paths[f"{name}:{k}"] = n
    return {
        "ms_median": 1e3 * float(np.median(all_s)),
        "ms_p90": 1e3 * float(np.percentile(all_s, 90)),
        "V_ms_median": 1e3 * float(np.median(rec["V_s"])),
        "Q_ms_median": 1e3 * float(np.median(rec["Q_s"])),
        "V_ms_mean": 1e3 * float(np.mean(rec["V_s"])),
        "Q_ms_mean": 1e3 * float(np.mean(rec["Q_s"])),
        "step_ms_median": 1e3 * float(np.median(rec["step_s"])),
        "step_ms_mean": 1e3 * float(np.mean(rec["step_s"])),
        "qp_paths": paths,
        "grad_Q_ms_median": 1e3 * float(np.median(rec["grad_s"])) if rec["grad_s"] else None,
        "sensitivity_ms_median": (1e3 * float(np.median(rec["sens_s"]))
                                  if rec["sens_s"] else None),
        "sensitivity_failures": sens_failed,
        "ms_mean": 1e3 * float(all_s.mean()),
        "sqp_iterations": float(np.mean(rec["sqp"])),
        "qp_iterations": float(np.mean(rec["qp"])),
        "solves": int(all_s.size),
        "failures": fails,
        "_values": np.array(rec["values"]),
        "_u0": np.array(rec["u0"]),
        "_mult": np.array(rec["mult"]),
    }


def _multipliers(sol) -> np.ndarray:
    """All multipliers of a solution, scaled by ``1 + max |y|`` (NaN for a failed one)."""
    y = np.concatenate([np.ravel(getattr(sol, k)) for k in
                        ("chi", "mu_lb", "mu_ub", "nu_lb", "nu_ub", "zeta", "mu_sigma")])
    if not sol.success:
        return np.full(y.size, np.nan)
    return y / (1.0 + np.abs(y).max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--w", type=float, default=None,
                    help="slack weight w of the scheme and the plant (default: the config's)")
    ap.add_argument("--out", default=str(RESULTS / "nmpc.json"))
    args = ap.parse_args()
    settings = [x for x in args.settings.split(",") if x]
    w = EvaporatorConfig().w if args.w is None else args.w
    out = {"steps": args.steps, "seed": args.seed, "w": w, "machine": platform.platform(),
           "processor": platform.processor(), "results": {}}
    header = (f"{'scenario':<14}{'setting':<12}{'median ms':>10}{'p90 ms':>9}{'V ms':>8}"
              f"{'Q ms':>8}{'SQP it':>8}{'QP it':>8}{'fail V/Q (first)':>18}{'max |dV|':>10}"
              f"{'max |du0|':>10}{'max |dy|':>10}{'step ms':>9}")
    print(header)
    for scen, noise in SCENARIOS.items():
        res = {}
        ref = None
        for setting in settings:
            r = run(setting, noise, args.steps, args.seed, args.w)
            if r is None:
                print(f"{scen:<14}{setting:<12}  (not available in this version)")
                continue
            vals, u0, mult = r.pop("_values"), r.pop("_u0"), r.pop("_mult")
            if ref is None:
                ref = (vals, u0, mult)
            with np.errstate(invalid="ignore"):
                dv = np.abs(vals - ref[0])
                du = np.abs(u0 - ref[1])
                dy = np.abs(mult - ref[2])
            r["max_rel_dmult"] = float(np.nanmax(dy)) if np.any(np.isfinite(dy)) else None
            # learning steps whose multipliers (of any of the three solves) differ by > 1e-6
            r["steps_dmult_gt_1e-6"] = int(np.sum(np.nanmax(dy, axis=1) > 1e-6))
            r["max_abs_dvalue"] = float(np.nanmax(dv)) if np.any(np.isfinite(dv)) else None
            r["max_abs_du0"] = float(np.nanmax(du)) if np.any(np.isfinite(du)) else None
            res[setting] = r
            f = r["failures"]
            print(f"{scen:<14}{setting:<12}{r['ms_median']:>10.2f}{r['ms_p90']:>9.2f}"
                  f"{r['V_ms_median']:>8.2f}{r['Q_ms_median']:>8.2f}"
                  f"{r['sqp_iterations']:>8.2f}{r['qp_iterations']:>8.1f}"
                  f"{f['V']:>6}/{f['Q']:<3}({f['V_first']}/{f['Q_first']})".rjust(18)
                  + f"{r['max_abs_dvalue'] or 0.0:>10.1e}{r['max_abs_du0'] or 0.0:>10.1e}"
                  f"{r['max_rel_dmult'] or 0.0:>10.1e}{r['step_ms_mean']:>9.2f}")
            print(f"{'':<26}paths {r['qp_paths']}; V/Q ms mean {r['V_ms_mean']:.2f}/"
                  f"{r['Q_ms_mean']:.2f}, step ms median {r['step_ms_median']:.2f}")
            print(f"{'':<26}∇θQ ms median {r['grad_Q_ms_median'] or float('nan'):.2f}, "
                  f"∇θπθ ms median {r['sensitivity_ms_median'] or float('nan'):.2f} "
                  f"({r['sensitivity_failures']} raised)")
        out["results"][scen] = res
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
