"""Learning benchmark on mpcrl's linear example: steps per second and learning quality.

Runs, on the same problem (mpcrl's formulation, ``lqmpc.examples.mpcrl_linear_mpc``), the same
algorithm (second-order LSTD Q-learning, Newton step, α = 5e-2, one sample per update, no
exploration), the same plant noise (seed 69 → env seed 228341314) and the same length (5000
steps from x0 = [0, 0.15]):

* lqmpc (``lqmpc.learning.lstd_q_learning``), with a breakdown of where the time goes
  (QP solves vs gradient, learning rule, plant and bookkeeping);
* lqmpc with ``backend="compiled"`` (the whole learning step in one numba loop; its JIT
  compile/load time is reported apart and excluded from the per-step time);
* mpcrl (optional ``bench`` extra: ``pip install mpcrl "casadi>=3.7,<3.8"``) with its default
  solver (FATROP) and with qpOASES (its fastest option), the MPC built with csnlp from the facts
  of mpcrl's own example (read for facts; no mpcrl code copied).

It prints a table and writes ``bench_learning.json``, ``bench_learning.csv`` (timings) and
``bench_learning_curves.csv`` (stage cost and TD error of each run) to ``--out``.

Usage::

    python benchmarks/bench_learning.py                # 5000 steps, all configurations
    python benchmarks/bench_learning.py --steps 500 --mpcrl-steps 200 --no-mpcrl
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import time
from pathlib import Path

import numpy as np

from lqmpc.envs import PaperLinearSystem
from lqmpc.examples import PAPER_A0, PAPER_B0, mpcrl_linear_mpc
from lqmpc.learning import lstd_q_learning

ENV_SEED = 228341314  # mpcrl: default_rng(69).integers(2**32)


# ---------------------------------------------------------------------- lqmpc


class _Timed:
    """Wrap a callable and accumulate its wall time."""

    def __init__(self, fn):
        self.fn, self.t, self.n, self.backend = fn, 0.0, 0, 0.0

    def __call__(self, *a, **k):
        t0 = time.perf_counter()
        try:
            out = self.fn(*a, **k)
        finally:
            self.t += time.perf_counter() - t0
            self.n += 1
        self.backend += float(getattr(out, "solve_time", 0.0) or 0.0)
        return out


def env_seed(mpcrl_seed: int) -> int:
    """The plant seed mpcrl's ``agent.train(seed=...)`` gives the environment's reset."""
    return int(np.random.default_rng(mpcrl_seed).integers(2**32))


def jit_warmup() -> float:
    """Seconds to compile (or load from numba's cache) the compiled loop: a 2-step run."""
    t0 = time.perf_counter()
    mpc, theta = mpcrl_linear_mpc()
    agent = lstd_q_learning(PaperLinearSystem(cost="mpcrl"), mpc, theta, backend="compiled")
    agent.reset(seed=0)
    agent.run(2)
    return time.perf_counter() - t0


def run_lqmpc(steps: int, *, profile: bool, seed: int = ENV_SEED,
              backend: str = "python") -> dict:
    mpc, theta = mpcrl_linear_mpc()
    env = PaperLinearSystem(cost="mpcrl")
    agent = lstd_q_learning(env, mpc, theta, learning_rate=5e-2, backend=backend)
    timers = {}
    if profile:
        # the agent's gradient is mpc.grad_vector (grad_theta(...).flatten() without the Theta)
        for name in ("value", "action_value", "grad_vector", "_data"):
            timers[name] = _Timed(getattr(mpc, name))
            setattr(mpc, name, timers[name])
        timers["env.step"] = _Timed(env.step)
        env.step = timers["env.step"]
        timers["rule.update"] = _Timed(agent.rule.update)
        agent.rule = agent.rule._replace(update=timers["rule.update"])
    agent.reset(seed=seed)
    t0 = time.perf_counter()
    hist = agent.run(steps)
    wall = time.perf_counter() - t0
    out = {
        "name": "lqmpc" + (" compiled" if backend == "compiled" else "")
        + (" (profiled)" if profile else ""),
        "python_path_steps": int(getattr(agent, "_fused_python_steps", 0)),
        "steps": steps, "wall_s": wall, "us_per_step": 1e6 * wall / steps,
        "steps_per_s": steps / wall, "costs": hist.costs, "td": hist.td_errors,
        "failed_solves": agent.counters.failed_solves,
    }
    fs = getattr(agent, "_fused_stats", None)
    if backend == "compiled" and fs and fs["compiled_steps"]:
        nc = fs["compiled_steps"]
        out["compiled_breakdown"] = {
            "kernel_us_per_step": 1e6 * fs["kernel_s"] / nc,
            "outside_kernel_us_per_step": out["us_per_step"] - 1e6 * fs["kernel_s"] / steps,
            "q_iterations_per_solve": fs["q_iterations"] / nc,
            "v_iterations_per_solve": fs["v_iterations"] / nc,
            "condensings_per_step": fs["condensings"] / nc,
        }
    if profile:
        names = {"value": "mpc.value (Vθ solve)", "action_value": "mpc.action_value (Qθ solve)",
                 "grad_vector": "mpc gradient ∇θQ (flat)"}
        parts = {names.get(k, k): 1e6 * v.t / steps for k, v in timers.items() if k != "_data"}
        backend = 1e6 * (timers["value"].backend + timers["action_value"].backend) / steps
        parts["  of which QP backend (DAQP update + solve) in the solves"] = backend
        parts["  of which per-θ QP assembly (condensing) in the solves"] = (
            1e6 * timers["_data"].t / steps)
        parts["learning overhead (TD, unflatten, checks, history, exploration)"] = (
            out["us_per_step"] - sum(v for k, v in parts.items() if not k.startswith("  "))
        )
        out["breakdown_us_per_step"] = parts
    return out


def _loadavg() -> list[float] | None:
    try:
        import os

        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):  # pragma: no cover - not on every platform
        return None


def component_times(n: int = 20000) -> dict[str, float]:
    """µs per call of the compiled loop's pieces, each repeated ``n`` times in a numba loop.

    The state is the one after 300 compiled steps (seed 228341314); the solves restart from
    the working set the loop would use (the last Vθ solve's). Repeating one input is kinder
    to the branch predictor than the loop is, so the pieces add up to less than a step.
    """
    import numba

    from lqmpc.kernels import activeset, condense, fused
    from lqmpc.kernels.grad import grad_condensed
    from lqmpc.kernels.kkt import kkt_ranges
    from lqmpc.learning import compiled as _fused

    mpc, theta = mpcrl_linear_mpc()
    agent = lstd_q_learning(PaperLinearSystem(cost="mpcrl"), mpc, theta, learning_rate=5e-2,
                            backend="compiled")
    agent.reset(seed=ENV_SEED)
    agent.run(300)
    st = _fused._static(agent)
    full, src1, src2, offs, _ = st["theta"]
    (gpow, disc_f, x_lb_nom, x_ub_nom, rows_x, row_state, row_stage, w_lin, w_quad, lb_t,
     ub_t, consts, *_) = st["mpc"]
    full = full.copy()
    vec = agent._vec
    sel = src1 >= 0
    full[sel] = 0.5 * (vec[src1[sel]] + vec[src2[sel]])
    nx, nu, N = mpc.nx, mpc.nu, mpc.horizon
    Nu, ns = mpc.builder.n_u, mpc.builder.n_sigma
    nz = nx + nu
    fields = [np.empty(sh) for sh in ((nx, nx), nx, (nz, nz), nz, nz, (nx, nx), nx, (nx, nx),
                                      (nx, nu), nx, nx, nx)]
    fused._fields_into(full, offs, nx, nu, *fields)
    H_lam, h_lam, H_l, h_l, f, H_Vf, h_Vf, A, B, b, x_lb, x_ub = fields
    cws = condense.cond_workspace(nx, nu, N, ns)
    cargs = (A, B, b, H_l, h_l, f, H_Vf, h_Vf, gpow, disc_f, x_lb_nom, x_lb, x_ub_nom, x_ub,
             rows_x, row_state, w_lin, w_quad, lb_t, ub_t, h_lam, H_lam, consts.copy(), cws,
             np.zeros((Nu, Nu)))
    tol = mpc.tol

    @numba.njit
    def loop_condense(k, cargs):  # pragma: no cover - compiled
        for _ in range(k):
            out = condense.condense_into(*cargs)
        return out

    @numba.njit
    def loop_solve(k, qp, s, a, is_q, fx0, pos0, tol):  # pragma: no cover - compiled
        P, C, cend, q0, Qs, LS_all, lo0, hi0, eq, c0, cs, Css_half = qp
        Nu, ns = fx0.size, pos0.size
        n = Nu + ns
        z, y = np.zeros(n), np.zeros(n + 2 * ns)
        q, lo, hi, stat = (np.empty(n), np.empty(n + 2 * ns), np.empty(n + 2 * ns),
                          np.empty(2 * n + 2 * ns))
        ws = activeset.as_workspace(Nu, ns)
        rg = fused.structure_ranges(Nu, ns)
        for r in range(2 * ns):
            rg[3][r] = cend[r % ns]
        fx, pos = fx0.copy(), pos0.copy()
        for _ in range(k):
            fx[:] = fx0
            pos[:] = pos0
            ws[18][0] = -1
            out = fused._solve_mpc(P, C, cend, q0, Qs, LS_all, lo0, hi0, eq, c0, cs, Css_half,
                                   s, a, is_q, Nu, ns, a.size, fx, pos, tol, z, y, q, lo, hi,
                                   stat, ws, rg)
        return out, z, y, q, lo, hi

    @numba.njit
    def loop_kkt(k, P, C, cend, q, lo, hi, eq, z, y, tol):  # pragma: no cover - compiled
        Nu, ns = C.shape[1] - cend.size, cend.size
        stat = np.empty(2 * (Nu + ns) + 2 * ns)
        rg = fused.structure_ranges(Nu, ns)
        for r in range(2 * ns):
            rg[3][r] = cend[r % ns]
        for _ in range(k):
            out = kkt_ranges(P, C, q, lo, hi, eq, z, y, Nu + ns, tol, rg[0], rg[1], rg[2],
                             rg[3], rg[4], rg[5], stat)
        return out

    @numba.njit
    def loop_grad(k, s, U, Phi, Gam, cvec, M, yg, row_stage, row_state, ns, H_l, h_l, f, H_Vf,
                  h_Vf, gpow, disc_f, out):  # pragma: no cover - compiled
        no_gain, z2 = np.zeros((0, s.size)), np.zeros(s.size)
        for _ in range(k):
            grad_condensed(s, U, Phi, Gam, cvec, M, no_gain, yg, row_stage, row_state, ns, z2,
                           z2, H_l, h_l, f, H_Vf, h_Vf, gpow, disc_f, out)

    def timed(fn, *args):
        fn(1, *args)
        ts = []
        for _ in range(5):
            t0 = time.perf_counter()
            out = fn(n, *args)
            ts.append(1e6 * (time.perf_counter() - t0) / n)
        return float(np.median(ts)), out

    parts = {}
    parts["condensing (new θ: QP, condition check)"], _ = timed(loop_condense, cargs)
    (_, _, M, Gam, Phi, cvec, *_r, P, Qs, q0, C, cend, LS_all, lo0, hi0, eqV, eqQ, cs,
     Css_half) = cws
    c0 = float(condense.condense_into(*cargs)[0])
    s = np.array(agent._s, float)
    a = np.array(agent._action, float)
    w = agent._fused_warm
    s_next = s + np.array([-0.05, 0.01])  # a nearby state: the Vθ solve's warm start
    zq = yq = None
    for name, ss, is_q, eq in (("Qθ", s, True, eqQ), ("Vθ", s_next, False, eqV)):
        qp = (P, C, cend, q0, Qs, LS_all, lo0, hi0, eq, c0, cs, Css_half)
        t, (res, z, y, q, lo, hi) = timed(loop_solve, qp, ss, a, is_q, w.fx_v, w.pos_v, tol)
        parts[f"{name} solve ({int(res[3])} active-set iteration(s), KKT check incl.)"] = t
        parts[f"  of which the KKT check ({name})"], _ = timed(loop_kkt, P, C, cend, q, lo, hi,
                                                               eq, z, y, tol)
        if is_q:
            zq, yq = z, y
    gout = np.empty(int(offs[-1]))
    parts["∇θQ (grad_condensed)"], _ = timed(
        loop_grad, s, zq[:Nu].copy(), Phi, Gam, cvec, M, yq[Nu + ns:].copy(), row_stage,
        row_state, ns, H_l, h_l, f, H_Vf, h_Vf, gpow, disc_f, gout)
    return parts


# ---------------------------------------------------------------------- mpcrl


def _mpcrl_available() -> str | None:
    try:
        import casadi
        import mpcrl  # noqa: F401
    except ImportError as exc:
        return f"mpcrl not installed ({exc}); pip install mpcrl 'casadi>=3.7,<3.8'"
    if not casadi.__version__.startswith("3.7"):
        return f"casadi {casadi.__version__}: mpcrl's FATROP fails with 3.8; pin casadi 3.7.x"
    return None


def _build_mpcrl_mpc(solver: str):
    """mpcrl's linear-example MPC, written with csnlp from the facts of the notes."""
    import casadi as cs
    from csnlp import Nlp
    from csnlp.wrappers import Mpc

    N, gamma = 10, 0.9
    w = np.array([[1e2], [1e2]])
    x_lb_nom, x_ub_nom = np.array([[0.0], [-1.0]]), np.array([[1.0], [1.0]])
    nlp = Nlp[cs.SX](sym_type="SX")
    mpc = Mpc[cs.SX](nlp, prediction_horizon=N, shooting="multi")
    # learnable parameters, in mpcrl's creation order
    V0 = mpc.parameter("V0")
    x_lb = mpc.parameter("x_lb", (2,))
    x_ub = mpc.parameter("x_ub", (2,))
    b = mpc.parameter("b", (2, 1))
    f = mpc.parameter("f", (3, 1))
    A = mpc.parameter("A", (2, 2))
    B = mpc.parameter("B", (2, 1))
    x, _ = mpc.state("x", 2, bound_initial=False)
    u, _ = mpc.action("u", 1, lb=-1.0, ub=1.0)
    sigma, _, _ = mpc.variable("s", (2, N), lb=0)
    mpc.constraint("dyn", x[:, 1:], "==", A @ x[:, :-1] + B @ u + b)
    mpc.constraint("x_lb", x_lb_nom + x_lb - sigma, "<=", x[:, 1:])
    mpc.constraint("x_ub", x[:, 1:], "<=", x_ub_nom + x_ub + sigma)
    S = _solve_dare(PAPER_A0, PAPER_B0, 0.5 * np.eye(2), 0.25 * np.eye(1))
    gp = (gamma ** np.arange(N)).reshape(1, N)
    J = V0 + cs.bilin(S, x[:, -1], x[:, -1])
    J += cs.sum2(f.T @ cs.vertcat(x[:, :-1], u))
    J += 0.5 * cs.sum2(gp * (cs.sum1(x[:, :-1] ** 2) + 0.5 * cs.sum1(u**2) + w.T @ sigma))
    mpc.minimize(J)
    if solver == "fatrop":
        opts = {"expand": True, "print_time": False, "bound_consistency": True,
                "calc_lam_x": True, "calc_lam_p": False,
                "fatrop": {"max_iter": 500, "print_level": 0}}
        mpc.init_solver(opts, solver="fatrop", type="nlp")
    else:
        opts = {"print_time": False, "printLevel": "none", "error_on_fail": False}
        mpc.init_solver(opts, solver="qpoases", type="conic")
    return mpc


def _solve_dare(A, B, Q, R):
    import scipy.linalg as sla

    return sla.solve_discrete_are(A, B, Q, R)


def run_mpcrl(steps: int, solver: str, seed: int = 69) -> dict:
    import gymnasium as gym
    from mpcrl import LearnableParameter, LearnableParametersDict, LstdQLearningAgent
    from mpcrl.optim import NewtonMethod
    from mpcrl.wrappers.envs import MonitorEpisodes

    class CostAsReward(gym.Wrapper):
        """mpcrl minimises the 'reward': hand it the stage cost L(s, a)."""

        def step(self, action):
            s, _, term, trunc, info = self.env.step(np.asarray(action, float).reshape(-1))
            return s, info["cost"], term, trunc, info

    mpc = _build_mpcrl_mpc(solver)
    init = {"V0": 0.0, "x_lb": [0.0, 0.0], "x_ub": [1.0, 0.0], "b": [0.0, 0.0],
            "f": [0.0, 0.0, 0.0], "A": PAPER_A0, "B": PAPER_B0}
    pars = LearnableParametersDict(
        LearnableParameter(name, mpc.parameters[name].shape,
                           np.asarray(val, float).reshape(mpc.parameters[name].shape))
        for name, val in init.items()
    )
    agent = LstdQLearningAgent(
        mpc=mpc, learnable_parameters=pars, discount_factor=0.9, update_strategy=1,
        optimizer=NewtonMethod(learning_rate=5e-2), hessian_type="approx",
        record_td_errors=True, remove_bounds_on_initial_action=True,
    )
    env = MonitorEpisodes(gym.wrappers.TimeLimit(
        CostAsReward(PaperLinearSystem(cost="mpcrl")), max_episode_steps=steps))
    t0 = time.perf_counter()
    agent.train(env=env, episodes=1, seed=seed, raises=False)
    wall = time.perf_counter() - t0
    costs = np.asarray(env.rewards[0], float) if env.rewards else np.array([])
    td = np.asarray(agent.td_errors, float).ravel()
    return {
        "name": f"mpcrl ({solver})", "steps": steps, "wall_s": wall,
        "us_per_step": 1e6 * wall / steps, "steps_per_s": steps / wall, "costs": costs,
        "td": td,
        "failed_solves": int(np.count_nonzero(~np.isfinite(td))),
        "final_theta": {k: np.asarray(v.value).ravel().tolist() for k, v in pars.items()},
    }


# ---------------------------------------------------------------------- main


def _last_mean(costs, n=1000):
    c = np.asarray(costs, float)
    return float(c[-n:].mean()) if c.size else float("nan")


def quality(a: argparse.Namespace, seeds: list[int]) -> int:
    """Learning quality over several noise realisations (the run is chaotic: one seed is noise).

    Each seed ``s`` is mpcrl's ``agent.train(seed=s)``; lqmpc runs on the same plant noise
    (:func:`env_seed`). Writes ``bench_learning_quality.json``.
    """
    note = None if a.no_mpcrl else _mpcrl_available()
    names = ["lqmpc", "lqmpc compiled"] + (
        [f"mpcrl ({v.strip()})" for v in a.mpcrl_solvers.split(",")]
        if note is None and not a.no_mpcrl else [])
    if note:
        print("skipping mpcrl:", note)
    table = {n: [] for n in names}
    for sd in seeds:
        table["lqmpc"].append(_last_mean(run_lqmpc(a.steps, profile=False,
                                                   seed=env_seed(sd))["costs"]))
        table["lqmpc compiled"].append(_last_mean(run_lqmpc(
            a.steps, profile=False, seed=env_seed(sd), backend="compiled")["costs"]))
        for v in a.mpcrl_solvers.split(",") if len(names) > 2 else []:
            table[f"mpcrl ({v.strip()})"].append(
                _last_mean(run_mpcrl(a.mpcrl_steps or a.steps, v.strip(), seed=sd)["costs"]))
        print(f"seed {sd}: " + ", ".join(f"{n} {table[n][-1]:.4f}" for n in names), flush=True)
    stats = {n: {"per_seed": v, "mean": float(np.mean(v)), "std": float(np.std(v, ddof=1))
                 if len(v) > 1 else 0.0, "median": float(np.median(v))}
             for n, v in table.items()}
    print(f"\nmean stage cost over the last 1000 of {a.steps} steps, seeds {seeds}")
    for n, st in stats.items():
        print(f"  {n:20s} mean {st['mean']:.4f} ± {st['std']:.4f}  median {st['median']:.4f}")
    diffs = {n: (np.asarray(table["lqmpc"]) - np.asarray(v)).tolist()
             for n, v in table.items() if n != "lqmpc"}
    diffs.update({f"compiled vs {n}": (np.asarray(table["lqmpc compiled"])
                                       - np.asarray(v)).tolist()
                  for n, v in table.items() if n.startswith("mpcrl")})
    for n, d in diffs.items():
        lhs = "lqmpc compiled" if n.startswith("compiled vs ") else "lqmpc"
        rhs = n.removeprefix("compiled vs ")
        print(f"  {lhs} − {rhs}: mean {np.mean(d):+.4f}, {lhs} lower on "
              f"{int(np.sum(np.asarray(d) < 0))}/{len(d)} seeds")
    out = {"steps": a.steps, "seeds": seeds, "env_seeds": [env_seed(s) for s in seeds],
           "stats": stats, "lqmpc_minus": diffs, "mpcrl_note": note}
    (a.out / "bench_learning_quality.json").write_text(json.dumps(out, indent=2))
    print(f"wrote {a.out}/bench_learning_quality.json")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=5000, help="lqmpc steps (default 5000)")
    p.add_argument("--mpcrl-steps", type=int, default=None,
                   help="mpcrl steps (default: same as --steps)")
    p.add_argument("--no-mpcrl", action="store_true", help="skip mpcrl")
    p.add_argument("--repeat", type=int, default=3, help="timed lqmpc repeats (best kept)")
    p.add_argument("--mpcrl-solvers", default="fatrop,qpoases")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--quality-seeds", default=None, metavar="S1,S2,...",
                   help="instead of the timing run: learning quality (mean stage cost over the "
                   "last 1000 steps) of lqmpc and mpcrl on the noise of each mpcrl seed")
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.quality_seeds:
        return quality(a, [int(v) for v in a.quality_seeds.split(",")])
    msteps = a.mpcrl_steps or a.steps
    # timing: best of --repeat runs (the machine may be shared); the runs are deterministic
    # the Python and compiled paths alternate, so that machine load hits both alike
    jit_s = jit_warmup()
    reps = {"python": [], "compiled": []}
    for _ in range(max(1, a.repeat)):
        for backend in reps:
            reps[backend].append(run_lqmpc(a.steps, profile=False, backend=backend))
    picked = {}
    for backend, rr in reps.items():
        times = [r["us_per_step"] for r in rr]
        med = sorted(rr, key=lambda r: r["us_per_step"])[len(rr) // 2]  # the median run
        med["repeats_us_per_step"] = times
        med["median_us_per_step"] = float(np.median(times))
        med["best_us_per_step"] = float(min(times))
        picked[backend] = med
    picked["compiled"]["jit_compile_or_load_s"] = jit_s
    runs = [picked["python"], picked["compiled"], run_lqmpc(a.steps, profile=True)]
    note = None
    if not a.no_mpcrl:
        note = _mpcrl_available()
        if note is None:
            for solver in a.mpcrl_solvers.split(","):
                runs.append(run_mpcrl(msteps, solver.strip()))
        else:
            print("skipping mpcrl:", note)
    ours = runs[0]
    comp = runs[1]
    fastest_mpcrl = min((r for r in runs if r["name"].startswith("mpcrl")),
                        key=lambda r: r["us_per_step"], default=None)
    print(f"\n{'run':24s} {'steps':>6s} {'µs/step':>10s} {'steps/s':>9s} "
          f"{'mean L last 1000':>17s} {'failed':>7s}")
    for r in runs:
        print(f"{r['name']:24s} {r['steps']:6d} {r['us_per_step']:10.1f} "
              f"{r['steps_per_s']:9.1f} {_last_mean(r['costs']):17.4f} {r['failed_solves']:7d}")
    ratios = {}
    ratios_compiled = {"lqmpc (python path)": ours["us_per_step"] / comp["us_per_step"]}
    for r in runs:
        if r["name"].startswith("mpcrl"):
            ratios[r["name"]] = r["us_per_step"] / ours["us_per_step"]
            ratios_compiled[r["name"]] = r["us_per_step"] / comp["us_per_step"]
    print(f"\nmedian of {max(1, a.repeat)} runs for lqmpc (python path "
          f"{ours['repeats_us_per_step']}, compiled {comp['repeats_us_per_step']} µs/step); "
          f"compiled loop: JIT compile/load {comp['jit_compile_or_load_s']:.2f} s (excluded), "
          f"{comp['python_path_steps']} step(s) handed to the Python path")
    if ratios:
        print("speed-up of lqmpc (µs/step of mpcrl / ours):",
              ", ".join(f"{k}: {v:.0f}x" for k, v in ratios.items()))
    print("speed-up of lqmpc compiled (µs/step of the other / compiled):",
          ", ".join(f"{k}: {v:.0f}x" for k, v in ratios_compiled.items()))
    cb = comp.get("compiled_breakdown")
    if cb:
        print(f"\ncompiled loop (median run): {cb['kernel_us_per_step']:.1f} µs/step in the numba "
              f"loop, {cb['outside_kernel_us_per_step']:.1f} µs/step outside it (block set-up, "
              f"noise draws, history); active-set iterations per solve: Qθ "
              f"{cb['q_iterations_per_solve']:.2f}, Vθ {cb['v_iterations_per_solve']:.2f}; "
              f"{cb['condensings_per_step']:.2f} condensings (new θ) per step")
        parts = component_times()
        comp["compiled_components_us"] = parts
        print("compiled loop pieces (µs per call, micro-benchmark at the state after 300 steps):")
        for k, v in parts.items():
            print(f"  {k:55s} {v:8.2f}")
    bd = runs[2].get("breakdown_us_per_step", {})
    if bd:
        print("\nwhere lqmpc's time goes (µs per step, profiled run):")
        for k, v in bd.items():
            print(f"  {k:55s} {v:8.1f}")
    summary = {
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "processor": platform.processor()},
        "problem": "mpcrl linear example (lqmpc.examples.mpcrl_linear_mpc), LSTD Q-learning, "
                   "Newton lr 5e-2, env seed 228341314, x0 = [0, 0.15]",
        "mpcrl_note": note,
        "runs": [{k: v for k, v in r.items() if k not in ("costs", "td")}
                 | {"mean_stage_cost_last_1000": _last_mean(r["costs"]),
                    "mean_stage_cost_all": float(np.mean(r["costs"])) if len(r["costs"])
                    else None}
                 for r in runs],
        "speedup_vs_mpcrl": ratios,
        "speedup_vs_fastest_mpcrl": (fastest_mpcrl["us_per_step"] / ours["us_per_step"]
                                     if fastest_mpcrl else None),
        "compiled_speedups": ratios_compiled,
        "compiled_speedup_vs_fastest_mpcrl": (
            fastest_mpcrl["us_per_step"] / comp["us_per_step"] if fastest_mpcrl else None),
        "lqmpc_breakdown_us_per_step": bd,
        "compiled_breakdown": cb,
        "compiled_components_us": comp.get("compiled_components_us"),
        "load_average": _loadavg(),
    }
    (a.out / "bench_learning.json").write_text(json.dumps(summary, indent=2, default=float))
    with open(a.out / "bench_learning.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["run", "steps", "wall_s", "us_per_step", "steps_per_s",
                     "mean_stage_cost_last_1000", "failed_solves"])
        for r in runs:
            wr.writerow([r["name"], r["steps"], f"{r['wall_s']:.4f}", f"{r['us_per_step']:.2f}",
                         f"{r['steps_per_s']:.2f}", f"{_last_mean(r['costs']):.6f}",
                         r["failed_solves"]])
    n = max(len(r["costs"]) for r in runs)
    with open(a.out / "bench_learning_curves.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["step"] + [f"{r['name']} {q}" for r in runs for q in ("cost", "td")])
        for k in range(n):
            row = [k]
            for r in runs:
                for q in ("costs", "td"):
                    row.append(f"{r[q][k]:.6g}" if k < len(r[q]) else "")
            wr.writerow(row)
    print(f"\nwrote {a.out}/bench_learning.json, .csv, _curves.csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
