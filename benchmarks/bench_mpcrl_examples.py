"""lqmpc's compiled learning loop against mpcrl's own example scripts, run as published.

mpcrl's ``examples/gradient-based-onpolicy/q_learning.py`` (second-order LSTD Q-learning,
FATROP, no exploration) and ``dpg.py`` (LSTD DPG, rollouts of 100 steps, Ornstein–Uhlenbeck
exploration σ = 0.05) are copied *unmodified* from a checkout of mpcrl's repository
(``--mpcrl-repo``) into a temporary folder and run there in a subprocess (``MPLBACKEND=Agg``:
the closing ``plt.show()`` draws nothing). A small runner around ``runpy.run_path`` times
``LearningAgent.train`` (the training alone; the script's wall time is reported too), passes
the benchmark's seed to it in place of the script's 69, records the plant seed the script's
environment is reset with and reads the stage costs back from the script's
``MonitorEpisodes`` wrapper. Nothing of mpcrl is copied into lqmpc.

lqmpc runs the same problem (mpcrl's formulation, :func:`lqmpc.examples.mpcrl_linear_mpc`,
plant cost ``cost="mpcrl"``) on the same plant noise (the seed the script's environment got):

* ``lqmpc-q``: :func:`lqmpc.learning.lstd_q_learning` (Newton, α = 5·10⁻², no exploration,
  mpcrl's ``q_learning.py``), ``backend="auto"`` (the compiled loop);
* ``lqmpc-q-eps``, ``lqmpc-q-gauss``: the same with ε-greedy (ε = 0.05, σ = 0.05) and
  Gaussian (σ = 0.02) exploration, compiled — the Q-learning-with-exploration configurations
  (the Newton step with more exploration, ε-greedy 0.1/0.1 or Gaussian 0.05, falls into a bad
  attractor on some seeds: last-1000 cost ≈ 20 against ≈ 0.06);
* ``lqmpc-dpg``: :class:`lqmpc.learning.DPGActorCritic` with an :class:`~lqmpc.learning.LSTDCritic`
  on batches of 100 steps, OU exploration (σ = 0.05, θ = 0.15) and the script's gradient
  descent step, as in mpcrl's ``dpg.py``, ``backend="auto"`` (the compiled DPG loop,
  :mod:`lqmpc.learning.compiled_dpg`). mpcrl's ``LstdDpgAgent`` steps along the *sum* over
  the rollout of ``∇θπ ∇θπᵀ w`` (``_estimate_gradient_update`` in ``lstd_dpg.py``), lqmpc's
  critic returns the batch *mean* of ``J W φ₁``: the script's α = 10⁻⁶ is α = 10⁻⁶ · 100 =
  10⁻⁴ here (:data:`DPG_RATE`). With α = 10⁻⁶ taken literally the step is 100× smaller and
  nothing is learnt in 5000 steps (last-1000 cost 0.87 against the start's ≈ 0.9);
  10⁻⁵ gives 0.46. (The critics also differ: mpcrl's advantage has the compatible features
  ``∇θπ (a − π)``, lqmpc's ``W φ₁(s)``.)
* ``lqmpc-dpg-default``: :class:`~lqmpc.learning.DPGActorCritic` with lqmpc's defaults (a
  batch LSTD critic and one natural-gradient actor step per batch, issue 17; chosen on the
  learning suite, not on this problem) and the script's OU exploration (σ = 0.05, θ = 0.15);
* ``lqmpc-dpg-python``, ``lqmpc-dpg-default-python``: the same two agents with
  ``backend="python"`` (the reference path), on the same seeds: the compiled rows must give
  their learning quality (the runs are chaotic: the two paths agree to rounding over the
  first hundred steps or so, then differ in detail, not in quality).

Steps per second of lqmpc are the median of ``--repeats`` runs after a warm-up (the JIT
compile/load excluded); mpcrl's are its training steps over ``train`` seconds (one run per
seed). Learning quality: the mean stage cost over the last 1000 steps per seed. It writes
``bench_mpcrl_examples.json`` and ``bench_mpcrl_examples_curves.csv`` (the stage cost of every
step of every run, side by side) to ``--out``.

Usage::

    python benchmarks/bench_mpcrl_examples.py --mpcrl-repo /path/to/mpc-reinforcement-learning
    python benchmarks/bench_mpcrl_examples.py --mpcrl-repo ... --q-steps 2000 --dpg-steps 500
    python benchmarks/bench_mpcrl_examples.py --no-mpcrl       # lqmpc only
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import mpcrl_linear_mpc
from lqmpc.learning import (
    DPGActorCritic,
    LSTDCritic,
    UpdateStrategy,
    exploration,
    lstd_q_learning,
    rules,
)

HERE = Path(__file__).resolve().parent
SCRIPTS = {"q": "examples/gradient-based-onpolicy/q_learning.py",
           "dpg": "examples/gradient-based-onpolicy/dpg.py"}
STEPS = 5000  # the scripts' TimeLimit

#: Runs the unmodified script; instruments only mpcrl's ``LearningAgent.train`` (timing, seed),
#: ``gymnasium.Env.reset`` (records the plant seed) and, with a step cap, ``TimeLimit``.
RUNNER = r'''
import json, runpy, sys, time
import gymnasium as gym
from gymnasium.wrappers import TimeLimit
from mpcrl.agents.common.learning_agent import LearningAgent

script, seed, cap, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
rec = {"env_seeds": [], "seed": seed}
_train = LearningAgent.train

def train(self, env, episodes, seed=None, *args, **kwargs):
    t0 = time.perf_counter()
    try:
        return _train(self, env, episodes, rec["seed"], *args, **kwargs)
    finally:
        rec["train_s"] = time.perf_counter() - t0

LearningAgent.train = train
_reset = gym.Env.reset

def reset(self, *, seed=None, options=None):
    rec["env_seeds"].append(seed)
    return _reset(self, seed=seed, options=options)

gym.Env.reset = reset
if cap > 0:
    _init = TimeLimit.__init__

    def init(self, env, max_episode_steps=None, **kw):
        _init(self, env, max_episode_steps=min(cap, max_episode_steps), **kw)

    TimeLimit.__init__ = init
t0 = time.perf_counter()
g = runpy.run_path(script, run_name="__main__")
rec["script_s"] = time.perf_counter() - t0
rec["costs"] = [float(x) for x in g["env"].get_wrapper_attr("rewards")[0]]
with open(out, "w") as fh:
    json.dump(rec, fh)
'''


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover - platform
        return None


# ---------------------------------------------------------------------- mpcrl


def run_mpcrl_script(repo: Path, which: str, seed: int, cap: int, tmp: Path,
                     cache: Path | None = None) -> dict:
    """Run mpcrl's example ``which`` (copied unmodified into ``tmp``) for ``seed``.

    With ``cache``, a run recorded there for the same script, seed and step cap is reused
    (marked ``"cached"``, with the time it was measured) and a new run is recorded there.
    """
    name = f"{which}-{seed}-cap{cap}.json"
    if cache is not None and (cache / name).exists():
        rec = json.loads((cache / name).read_text())
        n = len(rec["costs"])
        return {"seed": seed, "env_seed": rec["env_seeds"][0], "steps": n,
                "train_s": rec["train_s"], "script_s": rec["script_s"], "process_s": None,
                "steps_per_s": n / rec["train_s"], "costs": rec["costs"], "cached": True,
                "measured_at": rec.get("measured_at")}
    src = repo / SCRIPTS[which]
    script = tmp / src.name
    shutil.copyfile(src, script)
    runner = tmp / "_runner.py"
    runner.write_text(RUNNER)
    out = tmp / f"{which}-{seed}.json"
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONWARNINGS="ignore")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(runner), str(script), str(seed), str(cap),
                           str(out)], cwd=tmp, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"mpcrl's {src.name} failed (seed {seed}):\n{proc.stderr[-3000:]}")
    rec = json.loads(out.read_text())
    rec["measured_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        (cache / name).write_text(json.dumps(rec))
    n = len(rec["costs"])
    return {"seed": seed, "env_seed": rec["env_seeds"][0], "steps": n,
            "train_s": rec["train_s"], "script_s": rec["script_s"], "process_s": wall,
            "steps_per_s": n / rec["train_s"], "costs": rec["costs"]}


def mpcrl_versions() -> dict[str, str]:
    """Versions of mpcrl, csnlp and casadi (the scripts need casadi 3.7.x)."""
    import casadi
    import csnlp
    import mpcrl

    return {"mpcrl": mpcrl.__version__, "csnlp": csnlp.__version__,
            "casadi": casadi.__version__}


# ---------------------------------------------------------------------- lqmpc


#: mpcrl's rollout length in ``dpg.py`` and lqmpc's equivalent of its α = 10⁻⁶ (see above)
ROLLOUT = 100
DPG_RATE = 1e-6 * ROLLOUT


def _lqmpc_agent(kind: str):
    mpc, theta = mpcrl_linear_mpc()
    env = PaperLinearSystem(cost="mpcrl")
    backend = "python" if kind.endswith("-python") else "auto"
    kind = kind.removesuffix("-python")
    if kind == "lqmpc-dpg":
        return DPGActorCritic(env, mpc, theta, rules.sgd(DPG_RATE), critic=LSTDCritic(),
                              update_strategy=UpdateStrategy(ROLLOUT),
                              exploration=exploration.ornstein_uhlenbeck(0.05, theta=0.15),
                              backend=backend)
    if kind == "lqmpc-dpg-default":  # lqmpc's defaults: batch LSTD critic, natural step
        return DPGActorCritic(env, mpc, theta,
                              exploration=exploration.ornstein_uhlenbeck(0.05, theta=0.15),
                              backend=backend)
    ex = {"lqmpc-q": None, "lqmpc-q-eps": exploration.epsilon_greedy(0.05, 0.05),
          "lqmpc-q-gauss": exploration.gaussian(0.02)}[kind]
    return lstd_q_learning(env, mpc, theta, learning_rate=5e-2, exploration=ex,
                           backend="auto")


LQMPC_RUNS = ("lqmpc-q", "lqmpc-q-eps", "lqmpc-q-gauss", "lqmpc-dpg", "lqmpc-dpg-default",
              "lqmpc-dpg-python", "lqmpc-dpg-default-python")


def run_lqmpc(kind: str, env_seed: int, steps: int, repeats: int) -> dict:
    """``repeats`` identical runs of ``kind`` on plant seed ``env_seed``: median steps/s."""
    times, hist, agent = [], None, None
    for _ in range(repeats):
        agent = _lqmpc_agent(kind)
        agent.reset(seed=env_seed)
        t0 = time.perf_counter()
        h = agent.run(steps)
        times.append(time.perf_counter() - t0)
        if hist is not None:  # the same seed gives the same run
            assert np.array_equal(h.costs, hist.costs)
        hist = h
    t = float(np.median(times))
    return {"env_seed": env_seed, "steps": steps, "run_s": t, "run_s_all": times,
            "steps_per_s": steps / t, "backend": agent.backend_in_use,
            "backend_reason": agent.backend_reason,
            "compiled_steps": int(getattr(agent, "_fused_stats", {}).get("compiled_steps", 0)),
            "explored": int(agent.counters.explored), "costs": hist.costs.tolist()}


def _warmup() -> float:
    t0 = time.perf_counter()
    for kind in LQMPC_RUNS[:5]:  # the compiled loops
        a = _lqmpc_agent(kind)
        a.reset(seed=0)
        a.run(20)
    return time.perf_counter() - t0


# ---------------------------------------------------------------------- report


def last_mean(costs: list[float], n: int = 1000) -> float:
    """Mean stage cost over the last ``n`` steps."""
    return float(np.mean(np.asarray(costs)[-n:]))


def _summary(runs: list[dict]) -> dict:
    last = [last_mean(r["costs"]) for r in runs]
    sps = [r["steps_per_s"] for r in runs]
    return {"last1000_mean": float(np.mean(last)), "last1000_std": float(np.std(last)),
            "last1000": last, "steps_per_s_median": float(np.median(sps)),
            "seeds": [r["seed"] for r in runs]}


def plot_curves(curves: dict[str, list[float]], path: Path, window: int = 100) -> None:
    """Draw the learning curves side by side: Q-learning left, DPG right.

    ``curves`` maps ``"<run>@<seed>"`` to the stage cost of every step; each run is drawn
    as the mean over its seeds of the ``window``-step moving average, with the seeds' range
    shaded (log scale).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs: dict[str, list[np.ndarray]] = {}
    for name, c in curves.items():
        c = np.asarray(c, dtype=float)
        if c.size >= window:
            ma = np.convolve(c, np.ones(window) / window, mode="valid")
            runs.setdefault(name.split("@")[0], []).append(ma)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True, constrained_layout=True)
    for ax, fam in zip(axes, ("q", "dpg"), strict=True):
        for run, mas in sorted(runs.items()):
            if ("dpg" in run) != (fam == "dpg"):
                continue
            n = min(m.size for m in mas)
            M = np.array([m[:n] for m in mas])
            x = np.arange(window, window + n)
            line, = ax.plot(x, M.mean(0), label=f"{run} ({len(mas)} seeds)",
                            ls="--" if run.startswith("mpcrl") else "-")
            ax.fill_between(x, M.min(0), M.max(0), color=line.get_color(), alpha=0.15)
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_title({"q": "Q-learning (q_learning.py)", "dpg": "DPG (dpg.py)"}[fam])
        ax.legend(fontsize=8)
    axes[0].set_ylabel(f"stage cost, {window}-step moving average")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def read_curves(path: Path) -> dict[str, list[float]]:
    """Read the curves CSV written by :func:`main` back (``"<run>@<seed>"`` → costs)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    names = rows[0][1:]
    return {n: [float(r[i + 1]) for r in rows[1:] if r[i + 1] != ""]
            for i, n in enumerate(names)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mpcrl-repo", type=Path, default=None,
                   help="checkout of github.com/FilippoAiraldi/mpc-reinforcement-learning")
    p.add_argument("--no-mpcrl", action="store_true", help="lqmpc only")
    p.add_argument("--seeds", default="69,1,2,3,4",
                   help="seeds given to the scripts' agent.train (default 69,1,2,3,4)")
    p.add_argument("--q-steps", type=int, default=STEPS,
                   help="steps of the Q-learning runs, mpcrl's capped (default 5000: as "
                   "published)")
    p.add_argument("--dpg-steps", type=int, default=STEPS, help="the same for DPG")
    p.add_argument("--mpcrl-seeds", type=int, default=None,
                   help="run mpcrl's scripts on the first N seeds only (default all)")
    p.add_argument("--mpcrl-cache", type=Path, default=None,
                   help="reuse (and record) mpcrl's runs in this folder: a slow machine can "
                   "gather them over several invocations")
    p.add_argument("--repeats", type=int, default=3, help="lqmpc runs per Q-learning timing")
    p.add_argument("--dpg-repeats", type=int, default=1, help="lqmpc runs per DPG timing")
    p.add_argument("--only", choices=["q", "dpg"], default=None)
    p.add_argument("--out", type=Path, default=HERE / "results")
    p.add_argument("--replot", action="store_true",
                   help="only redraw the curves figure from --out's curves CSV")
    args = p.parse_args(argv)
    if args.replot:
        plot_curves(read_curves(args.out / "bench_mpcrl_examples_curves.csv"),
                    args.out / "bench_mpcrl_examples_curves.png")
        return
    seeds = [int(s) for s in args.seeds.split(",")]
    which = [args.only] if args.only else ["q", "dpg"]
    steps = {"q": args.q_steps, "dpg": args.dpg_steps}
    use_mpcrl = not args.no_mpcrl
    if use_mpcrl and args.mpcrl_repo is None:
        p.error("--mpcrl-repo is needed (or --no-mpcrl)")
    res: dict = {"python": platform.python_version(), "cpus": os.cpu_count(),
                 "load_average_at_start": _loadavg(), "seeds": seeds,
                 "steps": {w: steps[w] for w in which}, "repeats": args.repeats,
                 "dpg_repeats": args.dpg_repeats, "runs": {}}
    env_seeds = {w: {s: int(np.random.default_rng(s).integers(2**32)) for s in seeds}
                 for w in which}
    if use_mpcrl:
        res["versions"] = mpcrl_versions()
        n_m = len(seeds) if args.mpcrl_seeds is None else args.mpcrl_seeds
        with tempfile.TemporaryDirectory(prefix="mpcrl-examples-") as tmp:
            for w in which:
                runs = []
                cap = steps[w] if steps[w] < STEPS else 0
                for s in seeds[:n_m]:
                    r = run_mpcrl_script(args.mpcrl_repo, w, s, cap, Path(tmp),
                                         args.mpcrl_cache)
                    print(f"mpcrl {SCRIPTS[w]} seed {s}: {r['steps']} steps, "
                          f"{r['steps_per_s']:.1f} steps/s, last-1000 cost "
                          f"{last_mean(r['costs']):.4f}", flush=True)
                    runs.append(r)
                    env_seeds[w][s] = r["env_seed"]  # the noise the script's plant got
                res["runs"][f"mpcrl-{w}"] = runs
    res["jit_warmup_s"] = _warmup()
    for kind in LQMPC_RUNS:
        w = "dpg" if "dpg" in kind else "q"
        if w not in which:
            continue
        runs = []
        for s in seeds:
            r = run_lqmpc(kind, env_seeds[w][s], steps[w],
                          args.dpg_repeats if w == "dpg" else args.repeats)
            r["seed"] = s
            runs.append(r)
        print(f"{kind}: {np.median([r['steps_per_s'] for r in runs]):,.0f} steps/s "
              f"({runs[0]['backend']}), last-1000 cost "
              f"{np.mean([last_mean(r['costs']) for r in runs]):.4f}", flush=True)
        res["runs"][kind] = runs
    res["summary"] = {k: _summary(v) for k, v in res["runs"].items()}
    for k, sm in res["summary"].items():
        w = "dpg" if "dpg" in k else "q"
        m = res["summary"].get(f"mpcrl-{w}")
        sm["family"] = w
        if m is not None and not k.startswith("mpcrl"):
            sm["speedup_vs_mpcrl"] = sm["steps_per_s_median"] / m["steps_per_s_median"]
            common = [i for i, s in enumerate(sm["seeds"]) if s in m["seeds"]]
            sm["paired_seeds"] = [sm["seeds"][i] for i in common]
            sm["paired_last1000_diff"] = [
                sm["last1000"][i] - m["last1000"][m["seeds"].index(sm["seeds"][i])]
                for i in common]
    res["load_average_at_end"] = _loadavg()
    args.out.mkdir(parents=True, exist_ok=True)
    curves = {f"{k}@{r['seed']}": r["costs"] for k, v in res["runs"].items() for r in v}
    with open(args.out / "bench_mpcrl_examples_curves.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        names = list(curves)
        wr.writerow(["step", *names])
        for i in range(max(len(c) for c in curves.values())):
            wr.writerow([i] + [f"{curves[n][i]:.6g}" if i < len(curves[n]) else ""
                               for n in names])
    plot_curves(curves, args.out / "bench_mpcrl_examples_curves.png")
    for v in res["runs"].values():
        for r in v:
            r.pop("costs")
    (args.out / "bench_mpcrl_examples.json").write_text(json.dumps(res, indent=1))
    print()
    print("| run | steps | seeds | steps/s (median) | × mpcrl | last-1000 cost (mean ± std) |")
    print("|---|---:|---:|---:|---:|---|")
    for k, sm in res["summary"].items():
        sp = sm.get("speedup_vs_mpcrl")
        print(f"| {k} | {steps[sm['family']]} | {len(sm['seeds'])} | "
              f"{sm['steps_per_s_median']:,.1f} | {'—' if sp is None else f'{sp:,.0f}×'} | "
              f"{sm['last1000_mean']:.4f} ± {sm['last1000_std']:.4f} |")
    print(f"\nwrote {args.out / 'bench_mpcrl_examples.json'}")


if __name__ == "__main__":
    main()
