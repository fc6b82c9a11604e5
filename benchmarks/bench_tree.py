"""Scenario-tree MPC: time per evaluation vs N_s, and the learning comparison.

Timing (default)::

    python benchmarks/bench_tree.py [--repeats 300]

For N_s ∈ {1, 2, 3, 5, 8} scenarios of the paper's example (``b_i = b + [e_i, 0]``, ``e``
spread over [−0.1, 0]) and both QP forms (condensed/DAQP, sparse/OSQP), times on states of
a closed-loop trajectory: ``V`` (solve of Vθ(s), exact multipliers: active-set refinement
and the structured primal-dual recovery), ``Q`` (Qθ(s, a), likewise), ``grad`` (∇θQ from a
solution) and ``assemble`` (a new θ: the QP's numbers). Medians in µs; writes
``benchmarks/results/bench_tree.json``.

Learning comparison::

    python benchmarks/bench_tree.py --learning [--steps 5000] [--seeds 1,2,3] [--jobs 2]
        [--epsilon 0.2 --explore-scale 0.3] [--out PATH]

On-policy Q-learning (``eq:Qlearning:OnPolicy``; no exploration, or ε-greedy with
``--epsilon``: ``a = sat(πθ(s) + e)``, ``e ~ N(0, σ²)``, in a fraction ε of the steps) of
the nominal preset (:func:`lqmpc.examples.paper_linear_mpc`) and of the tree preset
(:func:`lqmpc.examples.paper_tree_mpc`) on :class:`lqmpc.envs.PaperLinearSystem`, for every step
size of ``--alphas``; the frozen start and learned policies are then run on the same
evaluation noise (``--eval-steps`` greedy steps, plant seed ``1000 + seed``): mean stage cost
and number of steps with ``x₁ < 0``. Writes ``benchmarks/results/bench_tree_learning.json``
(or ``--out``). Measured results: :mod:`lqmpc.tree`, section "Learning the tree".
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import paper_linear_mpc, paper_tree_mpc
from lqmpc.exceptions import DivergenceError
from lqmpc.learning import QLearning, rules
from lqmpc.learning.exploration import epsilon_greedy, no_exploration

RESULTS = Path(__file__).parent / "results"
N_SCENARIOS = (1, 2, 3, 5, 8)
FORMS = ("condensed", "sparse")
OPTS = dict(constrain_x0=False, constrain_terminal=True)
#: Schemes of the learning comparison: the nominal preset, the tree with uniform W on
#: e ∈ {−0.1, −0.05, 0}, and the same tree with W overweighting e = 0 (underestimates noise).
SCHEMES = ("nominal", "tree", "tree-misweighted")
MISWEIGHTED = (0.02, 0.08, 0.9)


def _states(n: int) -> np.ndarray:
    """States of a closed loop of the nominal scheme on the plant (seed 0)."""
    mpc, th = paper_linear_mpc(**OPTS)
    env = PaperLinearSystem(x0=lambda rng: rng.uniform([-0.2, -0.5], [0.8, 0.5]))
    s, _ = env.reset(seed=0)
    out = []
    for k in range(n):
        out.append(s)
        s, *_ = env.step(mpc.policy(s, th))
        if k % 50 == 49:
            s, _ = env.reset()
    return np.array(out)


def _median_us(times: list[float]) -> float:
    return float(np.median(times) * 1e6)


def time_one(ns: int, form: str, states: np.ndarray) -> dict:
    """Median times of one configuration."""
    noise = [-0.05] if ns == 1 else list(np.linspace(-0.1, 0.0, ns))
    mpc, th = paper_tree_mpc(noise=noise, form=form, **OPTS)
    rng = np.random.default_rng(1)
    acts = rng.uniform(-1, 1, (len(states), 1))
    for s in states[:20]:  # warm up (compilation, workspaces)
        mpc.value(s, th).primal_dual  # noqa: B018
    tv, tq, tg, ok = [], [], [], 0
    for s, a in zip(states, acts, strict=True):
        t0 = time.perf_counter()
        v = mpc.value(s, th)
        v.primal_dual  # noqa: B018 - the exact multipliers
        t1 = time.perf_counter()
        q = mpc.action_value(s, a, th)
        q.primal_dual  # noqa: B018
        t2 = time.perf_counter()
        mpc.grad_theta(q, allow_subgradient=True)
        t3 = time.perf_counter()
        tv.append(t1 - t0)
        tq.append(t2 - t1)
        tg.append(t3 - t2)
        ok += v.success and q.success
    ta = []
    vec = th.flatten()
    for k in range(50):
        th_k = th.unflatten(vec + 1e-6 * (k + 1))
        t0 = time.perf_counter()
        mpc._data(th_k)
        ta.append(time.perf_counter() - t0)
    return {
        "n_scenarios": ns, "form": form, "solver": mpc.solver, "n_vars": mpc.builder.n,
        "n_rows": mpc.builder.n_bounded + mpc.builder.m, "V_us": _median_us(tv),
        "Q_us": _median_us(tq), "grad_us": _median_us(tg), "assemble_us": _median_us(ta),
        "success_rate": ok / len(states),
    }


def run_timing(repeats: int) -> dict:
    """Time every configuration, print the table and return the results."""
    states = _states(repeats)
    rows = [time_one(ns, form, states) for ns in N_SCENARIOS for form in FORMS]
    head = (f"{'N_s':>4} {'form':>10} {'solver':>6} {'vars':>5} {'rows':>5} {'V µs':>8} "
            f"{'Q µs':>8} {'∇Q µs':>8} {'assemble µs':>12} {'ok':>5}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['n_scenarios']:>4} {r['form']:>10} {r['solver']:>6} {r['n_vars']:>5} "
              f"{r['n_rows']:>5} {r['V_us']:>8.0f} {r['Q_us']:>8.0f} {r['grad_us']:>8.0f} "
              f"{r['assemble_us']:>12.0f} {r['success_rate']:>5.2f}")
    return {"states": repeats, "rows": rows}


# ---------------------------------------------------------------------- learning


def _rollout(mpc, theta, seed: int, steps: int) -> tuple[float, int]:
    env = PaperLinearSystem()
    s, _ = env.reset(seed=seed)
    cost, viol = 0.0, 0
    u_prev = np.zeros(1)
    for _ in range(steps):
        sol = mpc.value(s, theta)
        u = sol.u0 if sol.success else u_prev
        u_prev = u
        s, _, _, _, info = env.step(u)
        cost += info["cost"]
        viol += bool(s[0] < 0)
    return cost / steps, viol


def learn_one(scheme: str, alpha: float, seed: int, steps: int, eval_steps: int,
              epsilon: float = 0.0, explore_scale: float = 0.3) -> dict:
    """Learn one scheme with one step size and seed; evaluate the start and learned θ.

    ``epsilon > 0``: ε-greedy exploration while learning (``a = sat(π(s) + e)``,
    ``e ~ N(0, explore_scale²)`` in a fraction ``epsilon`` of the steps); the evaluation
    rollouts are always greedy.
    """
    if scheme == "tree":
        mpc, th = paper_tree_mpc(**OPTS)
    elif scheme == "tree-misweighted":
        mpc, th = paper_tree_mpc(W=MISWEIGHTED, **OPTS)
    elif scheme == "nominal":
        mpc, th = paper_linear_mpc(**OPTS)
    else:
        raise ValueError(f"unknown scheme {scheme!r}; choose from {SCHEMES}")
    explore = epsilon_greedy(epsilon, explore_scale) if epsilon > 0 else no_exploration()
    agent = QLearning(PaperLinearSystem(), mpc, th,
                      rules.chain(rules.sgd(alpha), rules.skip_nonfinite()), exploration=explore)
    agent.reset(seed=seed)
    t0 = time.perf_counter()
    out = {"scheme": scheme, "alpha": alpha, "seed": seed, "steps": steps,
           "epsilon": epsilon, "explore_scale": explore_scale}
    try:
        hist = agent.run(steps)
    except DivergenceError as exc:
        out["diverged"] = str(exc)
        return out
    out["learn_s"] = time.perf_counter() - t0
    n = max(1, steps // 10)
    out["learn_cost_first"] = float(hist.costs[:n].mean())
    out["learn_cost_last"] = float(hist.costs[-n:].mean())
    out["learn_viol_first"] = int((hist.states[:n, 0] < 0).sum())
    out["learn_viol_last"] = int((hist.states[-n:, 0] < 0).sum())
    out["learn_viol_total"] = int((hist.states[:, 0] < 0).sum())
    out["eval_start"] = _rollout(mpc, th, 1000 + seed, eval_steps)
    out["eval_learned"] = _rollout(mpc, agent.theta, 1000 + seed, eval_steps)
    out["theta"] = dict(zip(agent.theta.labels(), agent.theta.flatten().tolist(),
                            strict=True))
    if scheme.startswith("tree"):
        out["W"] = agent.theta.W.tolist()
    return out


def run_learning(steps: int, seeds: list[int], alphas: list[float], eval_steps: int,
                 jobs: int, schemes: tuple[str, ...] = SCHEMES, epsilon: float = 0.0,
                 explore_scale: float = 0.3) -> dict:
    """Run the grid (schemes × step sizes × seeds), print the summary and return it."""
    tasks = [(sc, a, sd) for sc in schemes for a in alphas for sd in seeds]
    with ProcessPoolExecutor(max_workers=jobs) as ex:
        futs = [ex.submit(learn_one, sc, a, sd, steps, eval_steps, epsilon, explore_scale)
                for sc, a, sd in tasks]
        runs = [f.result() for f in futs]
    explored = (f"ε-greedy exploration (ε = {epsilon:g}, σ = {explore_scale:g})" if epsilon > 0
                else "no exploration")
    print(f"{steps} learning steps, {explored}, evaluation {eval_steps} greedy steps; "
          "cost = mean stage cost, viol = steps with x1 < 0")
    head = (f"{'scheme':>16} {'alpha':>7} {'seed':>4} {'start cost':>10} {'viol':>5} "
            f"{'learned cost':>12} {'viol':>5} {'viol while learning':>20}")
    print(head)
    print("-" * len(head))
    for r in runs:
        if "diverged" in r:
            print(f"{r['scheme']:>16} {r['alpha']:>7.0e} {r['seed']:>4}  diverged")
            continue
        (c0, v0), (c1, v1) = r["eval_start"], r["eval_learned"]
        print(f"{r['scheme']:>16} {r['alpha']:>7.0e} {r['seed']:>4} {c0:>10.4f} {v0:>5d} "
              f"{c1:>12.4f} {v1:>5d} {r['learn_viol_total']:>20d}")
    summary = {}
    for sc in schemes:
        for a in alphas:
            rs = [r for r in runs if r["scheme"] == sc and r["alpha"] == a]
            bad = [r["seed"] for r in rs if "diverged" in r]
            rs = [r for r in rs if "diverged" not in r]
            if not rs:
                summary[f"{sc}@{a:g}"] = "diverged"
                continue
            summary[f"{sc}@{a:g}"] = {
                "diverged_seeds": bad,
                "learned_viol_per_seed": [r["eval_learned"][1] for r in rs],
                "start_cost": float(np.mean([r["eval_start"][0] for r in rs])),
                "learned_cost": float(np.mean([r["eval_learned"][0] for r in rs])),
                "learned_cost_per_seed": [r["eval_learned"][0] for r in rs],
                "start_viol": float(np.mean([r["eval_start"][1] for r in rs])),
                "learned_viol": float(np.mean([r["eval_learned"][1] for r in rs])),
                "learning_viol": float(np.mean([r["learn_viol_total"] for r in rs])),
            }
    print("\nmean over seeds")
    for k, v in summary.items():
        if isinstance(v, str):
            print(f"{k:>24}: {v}")
        else:
            print(f"{k:>24}: start {v['start_cost']:.4f} ({v['start_viol']:.0f} viol)  "
                  f"learned {v['learned_cost']:.4f} ({v['learned_viol']:.1f} viol)  "
                  f"violations while learning {v['learning_viol']:.0f}"
                  + (f"  diverged: seeds {v['diverged_seeds']}" if v["diverged_seeds"] else ""))
    return {"steps": steps, "seeds": seeds, "alphas": alphas, "schemes": list(schemes),
            "eval_steps": eval_steps, "epsilon": epsilon, "explore_scale": explore_scale,
            "runs": runs, "summary": summary}


def main() -> None:
    """Command line."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=300, help="states timed per configuration")
    p.add_argument("--learning", action="store_true", help="run the learning comparison")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--alphas", default="1e-5,1e-4,1e-3")
    p.add_argument("--eval-steps", type=int, default=1000)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--epsilon", type=float, default=0.0,
                   help="ε-greedy exploration while learning (0: none, the default)")
    p.add_argument("--explore-scale", type=float, default=0.3,
                   help="standard deviation of the exploration perturbation")
    p.add_argument("--out", type=Path, default=None, help="JSON path (default: results/)")
    p.add_argument("--schemes", default=",".join(SCHEMES),
                   help=f"comma-separated subset of {', '.join(SCHEMES)}")
    args = p.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    meta = {"python": platform.python_version(), "machine": platform.machine(),
            "processor": platform.processor()}
    if args.learning:
        res = run_learning(args.steps, [int(s) for s in args.seeds.split(",")],
                           [float(a) for a in args.alphas.split(",")], args.eval_steps,
                           args.jobs, tuple(args.schemes.split(",")), args.epsilon,
                           args.explore_scale)
        path = args.out or RESULTS / "bench_tree_learning.json"
    else:
        res = run_timing(args.repeats)
        path = args.out or RESULTS / "bench_tree.json"
    res["meta"] = meta
    path.write_text(json.dumps(res, indent=1))
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
