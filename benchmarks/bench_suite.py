"""The learning suite: every agent with its library defaults on problems that are not the paper's.

::

    python benchmarks/bench_suite.py [--problems all] [--agents all] [--seeds 1..5]
        [--steps 2000] [--eval-every 500] [--eval-episodes 3] [--test-episodes 10]
        [--jobs 1] [--no-bo] [--merge] [--out benchmarks/results/bench_suite.json]

For each problem of :data:`lqmpc.examples.SUITE` (a mismatched model, noise, an oracle θ
with the true model) and each agent built with the library's **default** settings —

* ``q-learning``: ``QLearning(env, mpc, θ₀)`` (on-policy, the default rule, no exploration),
* ``lstd-q``: ``lstd_q_learning(env, mpc, θ₀)`` (Newton step α = 0.05),
* ``batch-q``: ``QLearning(env, mpc, θ₀, update_strategy=UpdateStrategy(1, "episode"))``
  (θ̃ replaces the behaviour θ at the end of every episode; the default rule),
* ``dpg``: ``DPGActorCritic(env, mpc, θ₀)`` (Gaussian exploration σ = 0.1, the batch LSTD
  critic refitted every 250 steps, one natural-gradient actor step per batch that moves the
  greedy actions by 0.5 σ RMS, within the 5 % trust region) —

and each seed, the agent learns for ``--steps`` plant steps (episodes of the problem's length
from random initial states, plant seeded with the seed) inside
:class:`lqmpc.learning.Evaluate` with its defaults except the schedule: every
``--eval-every`` steps the greedy θ is evaluated on ``--eval-episodes`` *validation*
episodes (seeds ``20000 + 100·seed``), and at the end the agent rolls back to the best θ
evaluated (the start included). The start θ, the final θ, the last θ before rollback and the
oracle are then evaluated on ``--test-episodes`` *test* episodes (seeds from 90000, the same
for every θ: paired comparisons) — discounted closed-loop cost ``Σ γᵏ L_k``. The gap to the
oracle is ``J(θ) − J(θ_oracle)``; "closed" is ``1 − gap_end/gap_start``.

Bayesian optimisation (:func:`lqmpc.learning.bayesian_optimisation`, Optuna's TPE, θ₀ ± 0.5
field scales) gets the same number of plant steps as an agent (learning plus validation
episodes) per seed, one episode per trial, and its best θ is evaluated on the same test
episodes.

Writes ``--out`` (JSON: configuration, per-run records, summary) and the per-run CSV next to
it, and prints the table of ``benchmarks/README.md`` (``make_readme.py`` renders it).
``--merge`` keeps the records of an existing ``--out`` that this run does not redo (same
problem, agent and seed; the settings must be the same) and writes the union: e.g. re-run the
DPG rows alone with ``--agents dpg --no-bo --merge``; the wall time is then the sum.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import time
from pathlib import Path

import numpy as np

from lqmpc.examples import SUITE
from lqmpc.learning import (
    DPGActorCritic,
    Evaluate,
    QLearning,
    UpdateStrategy,
    bayesian_optimisation,
    evaluate_policy,
    lstd_q_learning,
)

HERE = Path(__file__).resolve().parent
AGENTS = ("q-learning", "lstd-q", "batch-q", "dpg")
VALIDATION_SEED = 20_000
TEST_SEED = 90_000


def build(agent: str, env, mpc, theta):
    """The agent with the library's defaults (see the module docstring)."""
    if agent == "q-learning":
        return QLearning(env, mpc, theta)
    if agent == "lstd-q":
        return lstd_q_learning(env, mpc, theta)
    if agent == "batch-q":
        return QLearning(env, mpc, theta, update_strategy=UpdateStrategy(1, "episode"))
    if agent == "dpg":
        return DPGActorCritic(env, mpc, theta)
    raise ValueError(agent)


def _test(problem, theta, episodes: int) -> float:
    return evaluate_policy(problem.scheme(), theta, problem.make_env(), episodes=episodes,
                           seed=TEST_SEED).cost


def run_one(problem_name: str, agent_name: str, seed: int, args) -> dict:
    p = SUITE[problem_name]()
    env = p.make_env()
    t0 = time.perf_counter()
    agent = build(agent_name, env, p.scheme(), p.theta)
    agent.reset(seed=seed)
    ev = Evaluate(agent, every=args.eval_every, episodes=args.eval_episodes,
                  seed=VALIDATION_SEED + 100 * seed)
    err = None
    try:
        ev.run(args.steps)
    except Exception as exc:  # noqa: BLE001 - recorded as a failure of the run
        err = f"{type(exc).__name__}: {exc}"
    last = ev.results[-1].theta if ev.results else agent.theta_vector
    wall = time.perf_counter() - t0
    J = {k: _test(p, th, args.test_episodes) for k, th in
         (("start", p.theta), ("end", agent.theta), ("last", p.theta.unflatten(last)),
          ("oracle", p.oracle))}
    c = agent.counters
    return {
        "problem": problem_name, "agent": agent_name, "seed": seed, "J_start": J["start"],
        "J_end": J["end"], "J_last": J["last"], "J_oracle": J["oracle"],
        "gap_start": J["start"] - J["oracle"], "gap_end": J["end"] - J["oracle"],
        "closed": 1 - (J["end"] - J["oracle"]) / (J["start"] - J["oracle"]),
        "closed_last": 1 - (J["last"] - J["oracle"]) / (J["start"] - J["oracle"]),
        "improved": bool(J["end"] < J["start"]), "diverged": ev.diverged or err,
        "best_step": ev.best.step if ev.best else None,
        "plant_steps": int(c.steps + ev.plant_steps), "learning_steps": int(c.steps),
        "eval_steps": int(ev.plant_steps), "counters": c._asdict(), "wall_s": wall,
    }


def run_bo(problem_name: str, seed: int, budget: int, args) -> dict:
    p = SUITE[problem_name]()
    t0 = time.perf_counter()
    res = bayesian_optimisation(p.scheme(), p.theta, p.make_env(), budget=budget,
                                episodes=1, seed=seed)
    J0, J1, Jo = (_test(p, th, args.test_episodes) for th in (p.theta, res.theta, p.oracle))
    return {"problem": problem_name, "agent": "bo", "seed": seed, "J_start": J0, "J_end": J1,
            "J_oracle": Jo, "gap_start": J0 - Jo, "gap_end": J1 - Jo,
            "closed": 1 - (J1 - Jo) / (J0 - Jo), "improved": bool(J1 < J0), "diverged": None,
            "plant_steps": res.plant_steps, "trials": res.trials,
            "wall_s": time.perf_counter() - t0}


def summarise(records: list[dict]) -> list[dict]:
    out = []
    keys = sorted({(r["problem"], r["agent"]) for r in records},
                  key=lambda k: (list(SUITE).index(k[0]), (*AGENTS, "bo").index(k[1])))
    for prob, agent in keys:
        rs = [r for r in records if r["problem"] == prob and r["agent"] == agent]
        arr = {k: np.array([r[k] for r in rs], float) for k in
               ("gap_start", "gap_end", "closed", "J_start", "J_end", "J_oracle", "plant_steps")}
        out.append({
            "problem": prob, "agent": agent, "seeds": [r["seed"] for r in rs],
            **{f"{k}_mean": float(v.mean()) for k, v in arr.items()},
            **{f"{k}_std": float(v.std()) for k, v in arr.items()},
            "improved": int(sum(r["improved"] for r in rs)), "runs": len(rs),
            "diverged": int(sum(bool(r["diverged"]) for r in rs)),
            "closed_last_mean": float(np.mean([r.get("closed_last", np.nan) for r in rs])),
        })
    return out


def table(summary: list[dict]) -> str:
    head = ("problem", "agent", "gap start", "gap end", "closed", "improved", "diverged")
    lines = [" | ".join(head)]
    for s in summary:
        lines.append(" | ".join([
            s["problem"], s["agent"],
            f"{s['gap_start_mean']:.4g} ± {s['gap_start_std']:.2g}",
            f"{s['gap_end_mean']:.4g} ± {s['gap_end_std']:.2g}",
            f"{100 * s['closed_mean']:.0f} ± {100 * s['closed_std']:.0f} %",
            f"{s['improved']}/{s['runs']}", str(s["diverged"])]))
    return "\n".join(lines)


def _seeds(text: str) -> list[int]:
    if ".." in text:
        a, b = text.split("..")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


SAME = ("steps", "eval_every", "eval_episodes", "test_episodes", "validation_seed", "test_seed")


def _merge(old: dict, records: list[dict], config: dict, wall: float
           ) -> tuple[list[dict], dict, float]:
    """Union of an earlier run's records and this run's (this run's win on the same key)."""
    prev = old["config"]
    diff = [k for k in SAME if prev.get(k) != config.get(k)]
    if diff:
        raise SystemExit(f"--merge: the earlier run used other settings ({', '.join(diff)})")
    new = {(r["problem"], r["agent"], r["seed"]) for r in records}
    kept = [r for r in old["records"] if (r["problem"], r["agent"], r["seed"]) not in new]
    merged = dict(config)
    for k in ("seeds", "problems", "agents"):
        merged[k] = sorted(set(prev.get(k, [])) | set(config[k]))
    merged["merged"] = [*prev.get("merged", [prev]), config]
    print(f"merged {len(kept)} earlier records with {len(records)} new ones")
    order = list(SUITE), (*AGENTS, "bo")
    out = sorted(kept + records, key=lambda r: (order[0].index(r["problem"]),
                                                 order[1].index(r["agent"]), r["seed"]))
    return out, merged, wall + float(old.get("wall_s", 0.0))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", default="all")
    ap.add_argument("--agents", default="all")
    ap.add_argument("--seeds", default="1..5")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--eval-episodes", type=int, default=3)
    ap.add_argument("--test-episodes", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--no-bo", action="store_true")
    ap.add_argument("--merge", action="store_true",
                    help="keep the records of an existing --out that this run does not redo")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "bench_suite.json")
    args = ap.parse_args(argv)
    problems = list(SUITE) if args.problems == "all" else args.problems.split(",")
    agents = list(AGENTS) if args.agents == "all" else args.agents.split(",")
    seeds = _seeds(args.seeds)
    t0 = time.perf_counter()
    jobs = [(pr, ag, sd) for pr in problems for ag in agents for sd in seeds]
    if args.jobs > 1:
        from joblib import Parallel, delayed

        records = Parallel(n_jobs=args.jobs)(delayed(run_one)(pr, ag, sd, args)
                                             for pr, ag, sd in jobs)
    else:
        records = []
        for pr, ag, sd in jobs:
            records.append(run_one(pr, ag, sd, args))
            r = records[-1]
            print(f"{pr:18s} {ag:10s} seed {sd}: gap {r['gap_start']:.4g} -> "
                  f"{r['gap_end']:.4g} ({100 * r['closed']:.0f} % closed, best at step "
                  f"{r['best_step']}), {r['wall_s']:.0f} s", flush=True)
    if not args.no_bo:
        for pr in problems:
            for sd in seeds:
                budget = max(r["plant_steps"] for r in records
                             if r["problem"] == pr and r["seed"] == sd)
                records.append(run_bo(pr, sd, budget, args))
                r = records[-1]
                print(f"{pr:18s} {'bo':10s} seed {sd}: gap {r['gap_start']:.4g} -> "
                      f"{r['gap_end']:.4g} ({r['trials']} trials, {r['plant_steps']} steps)",
                      flush=True)
    wall = time.perf_counter() - t0
    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    config.update(seeds=seeds, problems=problems, agents=agents,
                  validation_seed=VALIDATION_SEED, test_seed=TEST_SEED)
    if args.merge and args.out.exists():
        records, config, wall = _merge(json.loads(args.out.read_text()), records, config, wall)
    summary = summarise(records)
    print(table(summary))
    print(f"wall time {wall:.0f} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"config": config, "records": records, "summary": summary,
                                    "wall_s": wall, "machine": platform.platform()},
                                   indent=1, default=str))
    with open(args.out.with_suffix(".csv"), "w", newline="") as fh:
        cols = [k for k in records[0] if k != "counters"]
        w = csv.DictWriter(fh, fieldnames=sorted({k for r in records for k in r} - {"counters"},
                                                 key=lambda k: cols.index(k) if k in cols
                                                 else len(cols)))
        w.writeheader()
        for r in records:
            w.writerow({k: v for k, v in r.items() if k != "counters"})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
