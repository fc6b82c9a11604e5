"""Write ``benchmarks/README.md`` from the benchmarks' JSON results.

Reads ``benchmarks/results/`` (``bench_qp.json``, ``bench_scaling.json``, ``bench_torch.json``,
``bench_learning.json``, ``bench_tree.json``, ``bench_memory.json``, ``nmpc.json``,
``bench_sensitivity.json``, ``bench_batch.json``; a
missing file leaves its section saying how to produce it) and writes the tables with the
explanations.

Usage::

    python benchmarks/make_readme.py [--results benchmarks/results] [--out benchmarks/README.md]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _load(results: Path, name: str):
    path = results / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _table(header, rows, align=None) -> str:
    align = align or ["---"] + ["---:"] * (len(header) - 1)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _us(x) -> str:
    if x is None or x != x:
        return "—"
    return f"{x:,.0f}" if x >= 100 else f"{x:.1f}"


def _missing(script: str) -> str:
    return f"*No results yet: run `python benchmarks/{script}`.*\n"


# ---------------------------------------------------------------------- sections

INTRO = """# Benchmarks

Scripts that print a table and write their results under `benchmarks/results/` (ignored by
git). Timings are never asserted in tests. **This file is generated** by
`python benchmarks/make_readme.py` from those results; edit the generator, not this file.

The machine is a 2-core CPU container shared with other jobs: every timing is a median
over many evaluations, but absolute numbers move by tens of percent with the load (quoted
per section where the script records it). Compare numbers within a table, not across runs.
"""


def section_qp(d) -> str:
    out = ["## Per-evaluation time: `bench_qp.py`", "",
           "Vθ and Qθ of the paper example on a closed-loop state sequence, per form and "
           "backend: the full public call (QP vector update, warm-started solve, exact "
           "multipliers, structured primal-dual solution); `grad_theta` separately. Medians "
           "in µs.", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_qp.py")
    res = d["results"]
    base = next(iter(res.values()))["V_us"]
    rows = [(name, _us(r["V_us"]), _us(r["Q_us"]), _us(r["grad_us"]),
             _us(r.get("backend_us")), f"{r.get('iterations', float('nan')):.0f}",
             _us(r.get("V_p90_us")), f"{r['V_us'] / base:.1f}×")
            for name, r in res.items()]
    out.append(_table(["configuration", "V", "Q", "grad", "backend", "iterations", "V p90",
                       "V vs default"], rows))
    out += ["", f"{d.get('states', '?')} states, best of {d.get('repeat', '?')} repeats. "
            f"Raw DAQP on the same condensed QP (no lqmpc post-processing): "
            f"{_us(d.get('raw_daqp_floor_us'))} µs; `grad_theta` costs "
            f"{100 * d.get('grad_fraction_of_Q', float('nan')):.0f} % of a Q evaluation.", ""]
    return "\n".join(out)


def _crossover(rows):
    """Where sparse beats condensed (V time), per sweep."""
    by = {}
    for r in rows:
        by.setdefault((r["nx"], r["nu"], r["N"]), {})[r["form"]] = r
    lines = []
    for (nx, nu, n), forms in sorted(by.items()):
        if "sparse" in forms and "condensed" in forms:
            s, c = forms["sparse"]["V_us"], forms["condensed"]["V_us"]
            lines.append((nx, nu, n, s, c, "sparse" if s < c else "condensed",
                          forms["sparse"].get("default_form", "?")))
        elif "sparse" in forms:
            lines.append((nx, nu, n, forms["sparse"]["V_us"], float("nan"), "sparse (only)",
                          forms["sparse"].get("default_form", "?")))
    return lines


def section_scaling(d) -> str:
    out = ["## Scaling with N and nx: `bench_scaling.py`", "",
           "```", "python benchmarks/bench_scaling.py            # full sweep (minutes)",
           "python benchmarks/bench_scaling.py --quick    # N ≤ 80, nx ≤ 8", "```", "",
           "Random stabilizable systems (seeded) with input bounds and relaxed state bounds "
           "that are active part of the time; states from a noisy closed loop of the scheme; "
           "both forms timed on the same states. nu = max(1, nx/2). Medians in µs; the dense "
           "QP is skipped when N·(nx + nu) > 1500. `sparse`: the sparse form with the Riccati "
           "interior point (what `form=\"auto\"` picks for it); `sparse OSQP`: "
           "`form=\"sparse\"` with `solver=\"auto\"`; condensed: DAQP. Plot: "
           "`results/bench_scaling.png`.", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_scaling.py")
    rows = d["rows"]
    load = d.get("load_average_at_end")
    lines = _crossover(rows)
    osqp = {(r["nx"], r["N"]): r["V_us"] for r in rows if r["form"] == "sparse-osqp"}
    tab = [(nx, nu, n, _us(s), _us(osqp.get((nx, n))), _us(c),
            f"{c / s:.2f}" if c == c else "—", best, dflt)
           for nx, nu, n, s, c, best, dflt in lines]
    out.append(_table(["nx", "nu", "N", "sparse V", "sparse OSQP V", "condensed V",
                       "condensed/sparse", "faster", "default form"], tab))
    out += ["", "Q and ∇θ (µs):", ""]
    by = {}
    for r in rows:
        by.setdefault((r["nx"], r["nu"], r["N"]), {})[r["form"]] = r
    tab = []
    for key, forms in sorted(by.items()):
        s, c = forms.get("sparse", {}), forms.get("condensed", {})
        tab.append((*key, _us(s.get("Q_us")), _us(c.get("Q_us")), _us(s.get("grad_us")),
                    _us(c.get("grad_us"))))
    out.append(_table(["nx", "nu", "N", "sparse Q", "condensed Q", "sparse ∇θ",
                       "condensed ∇θ"], tab))
    sp = {r["N"]: r["V_us"] for r in rows if r["form"] == "sparse" and r["nx"] == 2}
    ratio = d.get("sparse_time_ratio", sp[max(sp)] / sp[min(sp)] if sp else float("nan"))
    target = d.get("target_ratio", 40.0)
    met = ratio <= target if max(sp, default=0) == 320 and min(sp, default=0) == 10 else None
    verdict = {True: "**met**", False: "**not met**", None: "n/a (not the full sweep)"}[met]
    out += ["", f"Sparse path, nx = 2: t(N={max(sp)})/t(N={min(sp)}) = **{ratio:.1f}** "
            f"(N ratio {max(sp) // min(sp)}; target ≤ {target:.0f}, i.e. no worse than "
            f"linear): {verdict}."]
    cross = [(nx, nu, n) for nx, nu, n, s, c, best, _ in lines if best == "sparse"]
    if cross:
        out += ["", "Sparse beats condensed at (nx, nu, N) = "
                + ", ".join(f"({a}, {b}, {c})" for a, b, c in cross) + "."]
    else:
        out += ["", "Condensed is faster (or as fast) at every measured size."]
    if load:
        out += ["", f"Load average at the end of the run: {load[0]:.1f} (2 cores)."]
    out.append("")
    return "\n".join(out)


def section_tree(d) -> str:
    out = ["## Scenario-tree MPC: `bench_tree.py`", "",
           "Time per evaluation vs the number of scenarios N_s (paper example, "
           "`b_i = b + [e_i, 0]`), both forms: `V`, `Q`, `grad` and `assemble` (the QP's "
           "numbers for a new θ). Medians in µs.", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_tree.py")
    rows = [(r["n_scenarios"], f"{r['form']}/{r['solver']}", r.get("n_vars", "?"),
             r.get("n_rows", "?"), _us(r["V_us"]), _us(r["Q_us"]), _us(r["grad_us"]),
             _us(r.get("assemble_us"))) for r in d["rows"]]
    out.append(_table(["N_s", "form/solver", "vars", "rows", "V", "Q", "grad", "assemble"],
                      rows))
    out += ["", f"{d.get('states', '?')} states per configuration.", ""]
    return "\n".join(out)


def section_tree_learning(d, explore: bool = False) -> str:
    seeds = ",".join(str(x) for x in d["seeds"]) if d and "seeds" in d else "1,2,3,4,5"
    steps = d["steps"] if d and "steps" in d else 20000
    cmd = (f"python benchmarks/bench_tree.py --learning --steps {steps} --seeds {seeds} "
           "--alphas 1e-5")
    if explore:
        cmd += (" --epsilon 0.2 --explore-scale 0.3 "
                "--out benchmarks/results/bench_tree_learning_explore.json")
    how = ("ε-greedy exploration while learning (`a = sat(πθ(s) + e)` in 20 % of the steps, "
           "`e ~ N(0, 0.3²)`)" if explore else "no exploration")
    out = ["## Scenario-tree learning" + (" with exploration" if explore else "")
           + ": `bench_tree.py --learning`", "", "```", cmd, "```", "",
           f"On-policy Q-learning (`eq:Qlearning:OnPolicy`, {how}) of the nominal "
           "scheme, of the tree with uniform W on e ∈ {−0.1, −0.05, 0} and of the same tree "
           "with W = (0.02, 0.08, 0.9) (overweights e = 0, underestimates the noise). Start and "
           "learned θ run greedily on the same evaluation noise (plant seed 1000 + seed): mean "
           "stage cost and number of steps with x₁ < 0.", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_tree.py --learning")
    rows = []
    for key, v in d["summary"].items():
        if isinstance(v, str):
            rows.append((key, "diverged", "", "", "", ""))
            continue
        per = ", ".join(f"{c:.4f}" for c in v["learned_cost_per_seed"])
        viol = ", ".join(str(int(x)) for x in v.get("learned_viol_per_seed", []))
        rows.append((key, f"{v['start_cost']:.4f}", f"{v['start_viol']:.1f}",
                     f"{v['learned_cost']:.4f}", f"{v['learned_viol']:.1f}",
                     f"{per} / {viol}"))
    out.append(_table(["scheme@α", "start cost", "start viol", "learned cost", "learned viol",
                       "learned cost / viol per seed"], rows))
    out += ["", f"{d['steps']} learning steps, seeds {d['seeds']}, {d['eval_steps']} "
            "evaluation steps (means over seeds).", ""]
    return "\n".join(out)


def section_learning(d) -> str:
    out = ["## Learning: `bench_learning.py`", "", "```",
           "pip install -e .[bench]          # mpcrl and casadi 3.7.x (mpcrl's FATROP fails "
           "on most solves with 3.8)",
           "python benchmarks/bench_learning.py            # 5000 steps, lqmpc + mpcrl "
           "(FATROP, qpOASES)",
           "python benchmarks/bench_learning.py --no-mpcrl --steps 1000", "```", "",
           """The problem is mpcrl's linear example
(`examples/gradient-based-onpolicy/q_learning.py`): `lqmpc.examples.mpcrl_linear_mpc()`
on `PaperLinearSystem(cost="mpcrl")`, second-order LSTD Q-learning with a regularised Newton
step (α = 5·10⁻², one sample per update, `H = ∇Q∇Qᵀ`), no exploration, 5000 steps from
x0 = [0, 0.15], the noise of mpcrl's seed 69 (env seed 228341314). mpcrl's side is built
with csnlp/mpcrl's public API from the facts of its example (read, not copied: same
formulation, `LstdQLearningAgent`, `NewtonMethod(5e-2)`, `hessian_type="approx"`,
`remove_bounds_on_initial_action=True`), once with FATROP (mpcrl's default) and once with
qpOASES (its fastest option). Outputs: `bench_learning.json` (timings, ratios, breakdown,
final θ of mpcrl), `bench_learning.csv`, `bench_learning_curves.csv` (stage cost and TD
error per step of every run).

lqmpc runs twice: the Python path (`backend="python"`) and the compiled path
(`lstd_q_learning(..., backend="compiled")`: condensing, both QPs with a warm-started
active-set solver, ∇θQ, the Newton step and the plant step in one numba loop). Each is the
median of `--repeat` (3) alternating runs; the compiled loop's JIT compile/load time is
reported apart, not in the per-step time. A profiled run of the Python path wraps the MPC
calls, the plant and the rule with timers to show where its time goes.""", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_learning.py")
    runs = {r["name"]: r for r in d["runs"]}
    names = {"lqmpc": "lqmpc (DAQP, condensed)",
             "lqmpc compiled": "lqmpc, backend=\"compiled\"", "mpcrl (fatrop)": "mpcrl, FATROP",
             "mpcrl (qpoases)": "mpcrl, qpOASES"}
    last = min(r["steps"] for r in d["runs"])
    rows = [(names.get(n, n), _us(r["us_per_step"]), f"{r['steps_per_s']:.0f}",
             f"{r['mean_stage_cost_last_1000']:.4f}", r["failed_solves"])
            for n, r in runs.items() if n != "lqmpc (profiled)"]
    out += ["### Results", "",
            _table(["run", "µs / step", "steps / s",
                    f"mean stage cost, last 1000 of {last}", "failed solves"], rows), ""]
    sp = d.get("speedup_vs_mpcrl", {})
    if "lqmpc" in runs and sp:
        lq = runs["lqmpc"]["mean_stage_cost_last_1000"]
        parts = [f"{v:.1f}× faster than {names.get(k, k)}" for k, v in sp.items()]
        others = " / ".join(f"{runs[k]['mean_stage_cost_last_1000']:.4f}" for k in sp
                            if k in runs)
        out += [f"lqmpc is {' and '.join(parts)}, and on the same run its mean stage cost "
                f"over the last 1000 steps is {lq:.4f} (mpcrl: {others}). Its first five "
                "steps reproduce mpcrl's stored regression data to 5 digits "
                "(`tests/test_examples.py`).", ""]
    cs = d.get("compiled_speedups")
    if cs and "lqmpc compiled" in runs:
        c = runs["lqmpc compiled"]
        parts = [f"{v:.0f}× faster than {names.get(k, k)}" for k, v in cs.items()]
        out += [f"The compiled path is {', '.join(parts)}; JIT compile/load "
                f"{c.get('jit_compile_or_load_s', float('nan')):.2f} s (once per process), "
                f"{c.get('python_path_steps', 0)} step(s) handed to the Python path.", ""]
    cb = d.get("compiled_breakdown")
    if cb:
        out += [f"Inside the compiled path: {cb['kernel_us_per_step']:.1f} µs per step in the "
                f"numba loop and {cb['outside_kernel_us_per_step']:.1f} µs outside it (block "
                "set-up, noise draws, history); the active-set solver takes "
                f"{cb['q_iterations_per_solve']:.2f} iterations per Qθ solve and "
                f"{cb['v_iterations_per_solve']:.2f} per Vθ solve (warm-started from the last "
                f"Vθ working set); {cb['condensings_per_step']:.2f} condensings (new θ) per "
                "step. Its pieces, each timed alone in a numba loop at the state after 300 "
                "steps (a repeated input is kinder to the branch predictor than the run, so "
                "they add up to less than a step; the Newton step of the rank-one `H` is the "
                "closed form `α τ_TD ∇Q / (‖∇Q‖² + β)`, its plant step a few flops):", ""]
        comp = d.get("compiled_components_us") or {}
        if comp:
            out += [_table(["piece", "µs / call"],
                           [(k.strip(), f"{v:.2f}") for k, v in comp.items()]), ""]
    load = d.get("load_average")
    if load:
        out += [f"Load average when the timings were written: {load[0]:.1f} / {load[1]:.1f} / "
                f"{load[2]:.1f} (1 / 5 / 15 min) on 2 cores.", ""]
    bd = d.get("lqmpc_breakdown_us_per_step")
    if bd:
        label = {
            "mpc.action_value": "`mpc.action_value` (Q solve, includes re-assembling the QP "
                                "for the new θ)",
            "mpc.value": "`mpc.value` (V solve; gives a_{k+1} and V(s_{k+1}))",
            "mpc.grad_theta": "`mpc.grad_theta` (∇θQ from the primal-dual solution)",
            "env.step": "plant `env.step`",
            "rule.update": "learning rule (regularised Cholesky + solve, LAPACK)",
        }
        rows = [(label.get(k, k.strip()), _us(v)) for k, v in bd.items()]
        total = runs.get("lqmpc (profiled)", {}).get("us_per_step")
        out += ["Where lqmpc's time goes (µs per step, profiled run"
                + (f", {_us(total)} µs per step in all" if total else "") + "):", "",
                _table(["part", "µs / step"], rows), ""]
        if total:
            mpc = sum(v for k, v in bd.items()  # the timers' labels start with the call
                      if k.startswith(("mpc.value", "mpc.action_value", "mpc gradient",
                                       "mpc.grad_theta")))
            out += [f"The MPC layer (V, Q, ∇θ) takes {100 * mpc / total:.0f} % of a step, "
                    f"the plant {100 * bd.get('env.step', 0) / total:.0f} % and the learning "
                    f"loop (rule + overhead) the rest.", ""]
    return "\n".join(out)


def section_learning_quality(d) -> str:
    out = ["### Learning quality over several noise realisations", "", "```",
           "python benchmarks/bench_learning.py --quality-seeds 69,1,2,3,4", "```", "",
           "The same run on the plant noise of several mpcrl seeds (`agent.train(seed=s)`; "
           "lqmpc on the same noise): the run is sensitive to 1e-8 differences in the "
           "solutions, so one seed says little. Mean stage cost over the last 1000 steps.", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_learning.py --quality-seeds ...")
    st = d["stats"]
    names = list(st)
    rows = [(f"{s}", *(f"{st[n]['per_seed'][i]:.4f}" for n in names))
            for i, s in enumerate(d["seeds"])]
    rows.append(("mean ± std", *(f"{st[n]['mean']:.4f} ± {st[n]['std']:.4f}" for n in names)))
    out.append(_table(["mpcrl seed", *names], rows))
    for n, diff in d.get("lqmpc_minus", {}).items():
        lower = sum(1 for v in diff if v < 0)
        lhs = "lqmpc compiled" if n.startswith("compiled vs ") else "lqmpc"
        out.append(f"\n{lhs} − {n.removeprefix('compiled vs ')}: mean "
                   f"{sum(diff) / len(diff):+.4f}; {lhs} lower on {lower} of {len(diff)} seeds.")
    out.append("")
    return "\n".join(out)


def section_memory(d) -> str:
    out = ["## Memory of a long run: `bench_memory.py`", "", "```",
           "python benchmarks/bench_memory.py             # 10⁵ steps (several minutes)",
           "python benchmarks/bench_memory.py --steps 20000 --warmup 2000", "```", "",
           "The paper preset, on-policy Q-learning, no figures, a checkpoint every 1000 "
           "steps; the history goes to `history/` in chunk files of 1000 steps "
           "(`lqmpc.experiments.ChunkedHistory`): one chunk in memory, checkpoints carry only "
           "the unwritten tail, the metrics read back just the first and last 10 %, "
           "`history.npz` is streamed from the chunks. RSS is `VmRSS` of `/proc/self/status` "
           "(peak: `VmHWM`).", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_memory.py")
    t = d.get("traced", {})
    rows = [
        ("steps", f"{d['steps']:,}"),
        ("steps / s (machine shared)", f"{d['steps_per_s']:.0f}"),
        ("RSS before the run (imports)", f"{d['rss_before_run_mb']:.1f} MB"),
        (f"RSS after warm-up ({d['warmup_steps']:,} steps)", f"{d['rss_warmup_mb']:.1f} MB"),
        ("RSS at the last step", f"{d['rss_end_of_loop_mb']:.1f} MB"),
        ("RSS at the end (metrics, `history.npz`, checkpoint written)",
         f"{d['rss_end_mb']:.1f} MB"),
        ("peak RSS (VmHWM)", f"{d['peak_rss_mb']:.1f} MB"),
        ("growth after warm-up, to the last step", f"{d['growth_loop_mb']:+.2f} MB"),
        ("… of which kept by `scipy.linalg.solve` (tracemalloc, extrapolated)",
         f"{d['growth_explained_by_scipy_leak_mb']:.2f} MB "
         f"({t.get('scipy_solve_bytes_per_step', float('nan')):.0f} B / step)"),
        ("… the rest", f"{d['growth_excess_mb']:+.2f} MB"),
        ("history in memory / if kept whole",
         f"{d['history_rows_in_memory']} rows / {d['history_rows_if_in_memory_mb']:.1f} MB"),
        ("history on disk", f"{d['history_chunks']} chunks, {d['history_disk_mb']:.1f} MB "
         f"(`history.npz` {d['history_npz_mb']:.1f} MB)"),
    ]
    out += [_table(["", ""], rows, ["---", "---:"]), ""]
    per_step = d["growth_loop_mb"] * 2**20 / max(1, d["steps"] - d["warmup_steps"])
    out += [f"The run grows by {per_step:.0f} B per step after warm-up, not in the "
            "history. Diagnostic runs (2·10⁴ steps, RSS slope fitted after 2000 steps; not "
            "regenerated): with the history on disk 62.0 B/step, with it preallocated in memory "
            "(no per-step allocation at all) 62.1 B/step — the same; with `scipy.linalg.solve` "
            "replaced by `numpy.linalg.solve` for the run 1.2 B/step. tracemalloc puts the "
            "kept Python allocations in `scipy.linalg.solve` (scipy "
            f"{d.get('scipy', '?')}), which leaks on calls that raise `LinAlgError`; lqmpc "
            "calls it on the KKT system of a guessed active set in `lqmpc.mpc.kkt.refine`, which "
            "may be singular. The rest is outside Python's tracing (C heap) in the same "
            "path. Fixing that call in `lqmpc/mpc.py` makes the run flat.", ""]
    load = d.get("load_average_at_end")
    if load:
        out += [f"Load average at the end: {load[0]:.1f} on {d.get('cpus', '?')} cores.", ""]
    return "\n".join(out)


def section_mpcrl_examples(d) -> str:
    """``bench_mpcrl_examples.py``: the compiled loop against mpcrl's own example scripts."""
    out = ["## Against mpcrl's own example scripts: `bench_mpcrl_examples.py`", "", "```",
           "pip install -e .[bench]   # mpcrl, casadi 3.7.x",
           "python benchmarks/bench_mpcrl_examples.py --mpcrl-repo PATH/TO/mpc-reinforcement-"
           "learning", "```", "",
           "mpcrl's `examples/gradient-based-onpolicy/q_learning.py` (LSTD Q-learning, FATROP, "
           "no exploration) and `dpg.py` (LSTD DPG, rollouts of 100, OU exploration) run "
           "unmodified from a temporary copy; only `LearningAgent.train` is timed and given "
           "the seed, and the stage costs are read from the script's `MonitorEpisodes`. lqmpc "
           "runs mpcrl's formulation on the same plant noise: LSTD Q-learning (`backend=\"auto\"`"
           ": compiled) greedy as in the script, with ε-greedy (ε = 0.05, σ = 0.05) and with "
           "Gaussian (σ = 0.02) exploration (with more exploration, ε-greedy 0.1/0.1 or "
           "Gaussian 0.05, the Newton step falls into a bad attractor on some seeds), and DPG "
           "with an LSTD critic on batches of 100 "
           "(OU σ = 0.05) as in the script (`lqmpc-dpg`: the script's gradient step, α = "
           "10⁻⁶ on mpcrl's rollout *sum*, i.e. α = 10⁻⁴ on lqmpc's batch *mean*; α = 10⁻⁶ "
           "taken literally learns nothing in 5000 steps) and with lqmpc's DPG "
           "defaults (`lqmpc-dpg-default`: batch LSTD critic, one natural-gradient actor "
           "step per batch; chosen on the learning suite, not on this problem). "
           "Steps/s: lqmpc the median of repeated runs (JIT excluded), mpcrl "
           "the training steps over the training time. Last-1000 cost: mean stage cost over "
           "the last 1000 steps of each seed's run (of all its steps when shorter).", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_mpcrl_examples.py")
    steps = d["steps"]
    rows = []
    for k, s in d["summary"].items():
        sp = s.get("speedup_vs_mpcrl")
        rows.append((f"`{k}`", steps[s["family"]], ", ".join(map(str, s["seeds"])),
                     f"{s['steps_per_s_median']:,.1f}", "—" if sp is None else f"{sp:,.0f}×",
                     f"{s['last1000_mean']:.4f} ± {s['last1000_std']:.4f}",
                     ", ".join(f"{v:.4f}" for v in s["last1000"])))
    out += [_table(["run", "steps", "seeds", "steps/s", "× mpcrl", "last-1000 cost",
                    "per seed"], rows, ["---", "---:", "---", "---:", "---:", "---", "---"]),
            ""]
    dpg = d["runs"].get("lqmpc-dpg")
    if dpg:
        out += [f"lqmpc's DPG runs on the `{dpg[0]['backend']}` path: "
                f"{dpg[0]['backend_reason'] or 'compiled'}.", ""]
    cached = [r.get("measured_at") for k, runs in d["runs"].items() if k.startswith("mpcrl")
              for r in runs if r.get("cached")]
    if cached:
        out += [f"{len(cached)} of mpcrl's runs were measured by an earlier invocation "
                f"(`--mpcrl-cache`, {min(cached)} to {max(cached)}), on the same loaded "
                "machine; the ratios are therefore not from one side-by-side run.", ""]
    v = d.get("versions", {})
    ver = ", ".join(f"{k} {x}" for k, x in v.items())
    dl = d.get("load_average_dpg")
    dpg_load = f" (the DPG runs: {dl[0]} → {dl[1]}, a later invocation)" if dl else ""
    out += [f"{ver + '; ' if ver else ''}load average {d.get('load_average_at_start')} → "
            f"{d.get('load_average_at_end')}{dpg_load} on {d.get('cpus')} cores; learning "
            "curves per "
            "step in `bench_mpcrl_examples_curves.csv`, drawn side by side (100-step moving "
            "average, mean over the seeds, their range shaded) in "
            "`results/bench_mpcrl_examples_curves.png`.", ""]
    return "\n".join(out)


REPRODUCTION = """## Reproduction of the paper's linear example: `lqmpc reproduce linear`

*Not regenerated by `make_readme.py`: numbers of `lqmpc reproduce linear` runs (see the
command's `comparison.md`); rerun it to check them.*

`lqmpc reproduce linear` (defaults: preset `paper`, on-policy Q-learning `eq:Qlearning:OnPolicy`,
α = 10⁻⁶, no exploration, 5·10⁵ steps, seed 1; both variants in parallel with `--jobs 2`,
about 3.5 min on an idle 2-core machine on the Python path). First vs last 10 % (50 000 steps
each):

| | full θ (V0, x̲, x̄, b, f, A, B) | no model adaptation (V0, x̲, x̄, f) |
|---|---:|---:|
| stage cost, first 10 % | 0.140 | 0.235 |
| stage cost, last 10 % | **0.0319** | 0.205 |
| x₁ < 0, first 10 % | 3438 | 5070 |
| x₁ < 0, last 10 % | **1** | 4462 |
| TD error mean, first 10 % | 0.119 | 0.206 |
| TD error mean, last 10 % | **0.0046** (median 0.0031, std 0.023) | 0.156 |

The table is the Python path's (the default, `--backend python`, measured 2026-12-13).
`--backend auto` runs the job in the compiled loop: 2 min 27 s for both variants with
`--jobs 2` at a load average of 10–12 on the shared 2-core machine (55 s of CPU time in
all). Its numbers, seeds 1–5 (mean ± std, first → last 10 %; 2026-12-22):

| | full θ | no model adaptation |
|---|---:|---:|
| stage cost | 0.1217 ± 0.0011 → 0.0331 ± 0.0002 | 0.2028 ± 0.0029 → 0.1896 ± 0.0014 |
| x₁ < 0 | 2802 ± 44 → 0 (every seed) | 4282 ± 96 → 4069 ± 54 |
| TD error mean | 0.1021 ± 0.0010 → 0.00529 ± 0.00009 | 0.173 ± 0.003 → 0.143 ± 0.001 |

They are outside the seed spread of the Python path's: the two paths choose different
multipliers at weakly active slack bounds (both valid subgradients; seed 1, step 112: DAQP's
verified point has −45 on a slack bound at a KKT residual of 2·10⁻⁸, the compiled solver's
exact point 0), so the runs part at the first such step and learn differently: the first
5·10⁴ steps of seed 1 cost 0.136 with 3284 violations on the Python path (current code),
0.121 with 2761 in the compiled loop; over the first 5000 steps, seeds 1–3: 0.393, 0.377,
0.362 (Python) against 0.370, 0.352, 0.365 (compiled).

Full θ: b changes by (−0.0552, +0.0198) (mostly its first entry, the noisy state); A goes
from [[1, 0.25], [0, 1]] to [[1.0008, 0.2381], [0.0010, 1.0036]] and B from [0.0312, 0.25] to
[0.0332, 0.2478]: the distance to the real A goes 0.173 → 0.179 and to the real B
0.071 → 0.068 (no system identification).

Why the run is this long: the TD error's mean is carried by the ℓ1-penalty spikes of the
violations (its median is ≈ 0.008 throughout), and those die out slowly at α = 10⁻⁶. Mean TD
error per 50 000 steps, seed 1: 0.119, 0.049, 0.029, 0.018, 0.013, 0.010, 0.008, 0.006, 0.005,
0.0046; a 10⁶-step run goes on to 0.0018. At 10⁵ steps the late mean is still 0.039.

Preset `paper-literal` (the bounds on x_0..x_{N-1}, as the sum of eq:MPC:Example1:Cost reads):
with the learned offset x̲ in the bound of the fixed x_0 = s, Qθ(s, a) carries a cost of the
current state that no action changes and L does not have; Q-learning then tightens x̲ and
the run gets *worse*: stage cost 0.630 → 1.157 and violations 506 → 918 (first vs last 10 %,
seed 1, 20 000 steps). Hence the default `paper` preset bounds x_1..x_N (the terminal
constraint of eq:Const:Relaxation included), as mpcrl does.

Known limitation: `--algorithm lstd-q` (Newton, α = 5·10⁻²) is robust on `--preset mpcrl`
but on `--preset paper` (ℓ1 penalty 100 in L vs 50 in the MPC) seed 1 falls into a bad
attractor after ≈ 2500 steps (B₂ collapses to 0.016, x₁ stays near −0.9, stage cost ≈ 90);
smaller steps or step clipping do not prevent it.
"""

SWEEPS = """## Sweeps: `lqmpc sweep`

A grid of settings × seeds of the linear example, one folder per cell, in parallel with
joblib (`loky` processes); finished cells (marker `DONE.json`) are skipped on a rerun and
unfinished ones resume from their checkpoints; `summary.csv` and `summary.md` tabulate every
cell and the mean ± std across seeds per setting:

```
lqmpc sweep --grid learning_rate=1e-6,1e-5 --grid algorithm=q-learning,batch-q \\
    --set steps=20000 --seeds 1..4 --jobs 2 --out sweep-out
```

From Python, `lqmpc.experiments.sweep.run_sweep(grid, seeds, out, base=..., jobs=..., backend=...)`.
To use a cluster, select a joblib backend around the call (Dask and Ray are not lqmpc
dependencies; the output folder must be shared by the workers):

```python
import joblib
from dask.distributed import Client          # pip install "dask[distributed]"
client = Client("tcp://scheduler:8786")
with joblib.parallel_config(backend="dask"):
    run_sweep(grid, seeds, "/shared/sweep-out", jobs=-1)

import ray                                     # pip install ray
from ray.util.joblib import register_ray
ray.init(address="auto"); register_ray()
with joblib.parallel_config(backend="ray"):
    run_sweep(grid, seeds, "/shared/sweep-out", jobs=-1)
```

(`lqmpc sweep --backend dask --address tcp://scheduler:8786` / `--backend ray --address auto`
from the command line.)
"""


def _ms(x) -> str:
    return "–" if x is None else f"{x:.2f}"


def section_nmpc(d) -> str:
    out = ["## Economic NMPC of the evaporator: `bench_nmpc.py`", "",
           "The solves of one learning step of the evaporator example (behaviour Vθ(s), "
           "Qθ(s, a) at the ε-greedy action, Vθ(s⁺); θ fixed at the economic tuning, "
           "N = 20) along a closed loop, per QP strategy of `NonlinearMPC`: `osqp` (every "
           "SQP subproblem by OSQP at eps = 1e-9, then refined on its active set) and "
           "`active-set` (the default: equality-constrained solves on the active set of the "
           "SQP iterate, OSQP only as the fallback). Wall time per solve (the whole public "
           "call, the experiment's retries included), mean SQP and QP iterations per solve "
           "(QP iterations: OSQP iterations plus equality-constrained solves), failed solves "
           "after the retries (in brackets: first attempts) and the largest difference of "
           "the values and first inputs to the first strategy on the same loop; then the "
           "median time of the two derivatives a learning step takes from the converged "
           "solutions, ∇θQ (Q-learning) and ∇θπθ (the policy gradient; before the inertia "
           "check used a Bunch–Kaufman factorisation it took ≈ 200 ms here).", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_nmpc.py")
    rows = []
    for scen, res in d["results"].items():
        for name, r in res.items():
            f = r["failures"]
            rows.append((scen, name, f"{r['ms_median']:.2f}", f"{r['ms_p90']:.2f}",
                         f"{r['sqp_iterations']:.2f}", f"{r['qp_iterations']:.1f}",
                         f"{f['V']}/{f['Q']} ({f['V_first']}/{f['Q_first']})",
                         f"{r['max_abs_dvalue'] or 0.0:.1e}", f"{r['max_abs_du0'] or 0.0:.1e}",
                         _ms(r.get("grad_Q_ms_median")), _ms(r.get("sensitivity_ms_median"))))
    out.append(_table(["plant", "QP strategy", "median ms", "p90 ms", "SQP it", "QP it",
                       "failed V/Q (first)", "max abs dV", "max abs du0", "∇θQ ms",
                       "∇θπθ ms"], rows, ["---", "---"] + ["---:"] * 9))
    out += ["", f"{d.get('steps', '?')} learning steps (3 solves each), seed "
            f"{d.get('seed', '?')}, slack weight w = {d.get('w', '?')}.", ""]
    return "\n".join(out)


def section_torch(d) -> str:
    out = ["## PyTorch layer: `bench_torch.py`", "",
           "`lqmpc.torch.MPCLayer` on the paper's linear example (default form, condensed "
           "with DAQP): the forward pass of a batch of states with a shared θ against the "
           "plain loop over `LinearMPC.value` on the same scheme (the layer's overhead), the "
           "backward pass (exact ∂u0/∂(s, θ), one KKT solve per sample), and cvxpylayers on "
           "the same QP written in cvxpy (θ = f, A, B, b, x̲, x̄ and s as parameters): "
           "values and gradients on random (s, θ), with central differences of lqmpc's "
           "exact solves as the referee, and the time of its batched passes. Medians; "
           "one thread.", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_torch.py")
    o, c = d["overhead"], d["cvxpylayers"]
    rows = [("loop over `LinearMPC.value`", f"{1e3 * o['loop_value_s']:.1f}"),
            ("`MPCLayer` forward", f"{1e3 * o['layer_forward_s']:.1f}"),
            ("`MPCLayer` forward + backward", f"{1e3 * o['layer_forward_backward_s']:.0f}")]
    if "skipped" not in c:
        rows += [("cvxpylayers forward", f"{1e3 * c['cvxpylayers_forward_s']:.0f}"),
                 ("cvxpylayers forward + backward",
                  f"{1e3 * c['cvxpylayers_forward_backward_s']:.0f}")]
    out.append(_table([f"batch of {o['batch']} states", "ms"], rows, ["---", "---:"]))
    out += ["", f"Forward of the layer / loop over `value`: **{o['ratio_forward_over_loop']:.2f}"
            f"×**; backward ≈ {o['backward_per_sample_us'] / 1e3:.1f} ms per sample (the "
            "sparse KKT system of `lqmpc.mpc.sensitivity.kkt_sensitivity`).", ""]
    if "skipped" in c:
        out.append(c["skipped"])
    else:
        err = c["max_abs_du0_dtheta_error_vs_fd"]
        out.append(f"On {c['points']} random (s, θ): max |Δu0| = {c['max_abs_u0_difference']:.1e}"
                   f" between the two; max |∂u0/∂θ − central differences| = "
                   f"{err['lqmpc']:.1e} (lqmpc) and {err['cvxpylayers']:.1e} (cvxpylayers, "
                   f"whose derivative of the cone program is approximate); max |Δ∂u0/∂s| = "
                   f"{c['max_abs_du0_ds_difference']:.1e}.")
    return "\n".join(out) + "\n"


SUITE_AGENTS = {
    "q-learning": "`QLearning(env, mpc, θ₀)`",
    "lstd-q": "`lstd_q_learning(env, mpc, θ₀)`",
    "batch-q": "`QLearning(..., update_strategy=UpdateStrategy(1, \"episode\"))`",
    "dpg": "`DPGActorCritic(env, mpc, θ₀)`",
    "bo": "Bayesian optimisation (Optuna TPE), same plant steps",
}


def section_suite(d, fresh=None) -> str:
    out = ["## Learning beyond the paper's examples: `bench_suite.py`", "",
           "Every agent with the library's **default** settings (no rule, step size or "
           "exploration chosen per problem) on the problems of `lqmpc.examples.SUITE`, each "
           "with a mismatched model, process noise, an unmodelled constant disturbance and an "
           "oracle θ (the same MPC with the true model): a double integrator whose model has "
           "twice the mass, a two-mass spring chain (4 states, 2 inputs) with the coupling "
           "constraint |p₂ − p₁| ≤ 0.15 written as a soft box on the transformed state "
           "z₃ = p₂ − p₁ (the soft row `C x ≤ e` of the original coordinates; the suite keeps "
           "this form so that its numbers stay comparable), the cart-pole "
           "linearised upright (unstable) with a wrong pole length and cart mass, and an "
           "economic storage problem with an indefinite stage cost (the revenue "
           "price × production). The agent learns inside `Evaluate` (held-out validation "
           "episodes every `eval_every` steps, rollback to the best θ at the end); start, "
           "final and oracle θ are then run on test episodes that neither the learning nor "
           "the validation saw. Gap = J(θ) − J(θ_oracle) of the discounted closed-loop cost; "
           "closed = 1 − gap_end/gap_start (100 %: the oracle's cost; more: better than the "
           "oracle, which is not the optimal policy). Mean ± std over the seeds; \"improved\" "
           "counts the seeds whose test cost after the run is below the start's. The defaults "
           "were chosen on seeds 100–101 only (DPG's, a batch LSTD critic and a natural-"
           "gradient actor step, on seeds 100–104); the seeds below chose nothing. "
           "\"closed, last θ\" is the mean gap closed by the θ at the end of learning, before the "
           "rollback (what the agent alone achieves). Bayesian optimisation (Optuna's TPE over "
           "θ₀ ± 0.5 field scales) gets the agents' plant steps (learning plus validation "
           "episodes), one episode per trial, and its best trial's θ is run on the same test "
           "episodes. "
           "\"diverged\" counts runs that stopped on a DivergenceError (then rolled back). "
           "The test episodes are the same for every seed (paired comparisons), so the "
           "start's gap has no spread; the seeds vary the learning plant and the validation "
           "episodes.", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_suite.py")
    cfg = d["config"]
    rows = []
    for s in d["summary"]:
        rows.append((s["problem"], SUITE_AGENTS.get(s["agent"], s["agent"]),
                     f"{s['gap_start_mean']:.4g} ± {s['gap_start_std']:.2g}",
                     f"{s['gap_end_mean']:.4g} ± {s['gap_end_std']:.2g}",
                     f"{100 * s['closed_mean']:.0f} ± {100 * s['closed_std']:.0f} %",
                     "—" if s["agent"] == "bo" else f"{100 * s['closed_last_mean']:.0f} %",
                     f"{s['improved']}/{s['runs']}", str(s["diverged"]),
                     f"{s['plant_steps_mean']:.0f}"))
    out.append(_table(["problem", "agent", "gap start", "gap end", "closed",
                       "closed, last θ", "improved", "diverged", "plant steps"], rows,
                      ["---", "---", "---:", "---:", "---:", "---:", "---:", "---:", "---:"]))
    seeds = cfg.get("seeds")
    out += ["", f"Seeds {seeds}; {cfg['steps']} learning steps per run, validation every "
            f"{cfg['eval_every']} steps on {cfg['eval_episodes']} episodes, "
            f"{cfg['test_episodes']} test episodes; wall time {d['wall_s']:.0f} s on a "
            "shared 2-core machine. Command: `python benchmarks/bench_suite.py "
            f"--seeds {seeds[0]}..{seeds[-1]} --steps {cfg['steps']} --eval-every "
            f"{cfg['eval_every']} --eval-episodes {cfg['eval_episodes']} --test-episodes "
            f"{cfg['test_episodes']}`.", ""]
    if fresh is not None:
        fs = fresh["config"]["seeds"]
        out += [f"Fresh seeds {fs[0]}–{fs[-1]} (the same command with `--seeds "
                f"{fs[0]}..{fs[-1]}` and `--agents {','.join(fresh['config']['agents'])} "
                "--no-bo`):", ""]
        out.append(_table(["problem", "agent", "gap end", "closed", "closed, last θ",
                           "improved", "diverged"],
                          [(s["problem"], SUITE_AGENTS.get(s["agent"], s["agent"]),
                            f"{s['gap_end_mean']:.4g} ± {s['gap_end_std']:.2g}",
                            f"{100 * s['closed_mean']:.0f} ± {100 * s['closed_std']:.0f} %",
                            f"{100 * s['closed_last_mean']:.0f} %",
                            f"{s['improved']}/{s['runs']}", str(s["diverged"]))
                           for s in fresh["summary"]],
                          ["---", "---", "---:", "---:", "---:", "---:", "---:"]))
        out.append("")
    bad = [s for s in d["summary"] if s["agent"] != "bo" and (s["improved"] < s["runs"]
                                                             or s["diverged"])]
    worse = [s for s in d["summary"] if s["agent"] != "bo" and s["closed_last_mean"] < 0]
    if worse:
        out += ["Without the rollback the θ at the end of learning is worse than the start "
                "on average for: " + ", ".join(f"{s['problem']}/{s['agent']}" for s in worse)
                + " — the held-out validation, not the learning alone, keeps those runs from "
                "ending worse than they started.", ""]
    if bad:
        out += ["Pairs that miss the acceptance (improvement on every seed, no divergence): "
                + ", ".join(f"{s['problem']}/{s['agent']} ({s['improved']}/{s['runs']} "
                            f"improved, {s['diverged']} diverged)" for s in bad) + ".", ""]
    return "\n".join(out)


def section_general(d) -> str:
    out = ["## General scheme with a new reference: `bench_general.py`", "",
           "Issue 15's target: one Vθ evaluation of a 4-state, 2-input, N = 10 scheme with 4 "
           "polytopic rows and an input-rate penalty, with a new reference `p` each call, "
           "against the box-only evaluation of the same problem (the default scheme), side "
           "by side on the same closed-loop states. Medians in µs (best of the repeats).", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_general.py")
    r = d["results"]
    dflt = d.get("default_solver", "daqp")
    rows = [("box-only V (default scheme)", _us(r["box_us"]), "1.0×"),
            (f"general V, new reference each call (default: `{dflt}`)",
             _us(r["general_new_p_us"]), f"{r['ratio']:.2f}×"),
            ("general V, same p", _us(r["general_same_p_us"]),
             f"{r['general_same_p_us'] / r['box_us']:.2f}×"),
            ("vector update of a new p alone", _us(r["vectors_us"]), "")]
    if "general_activeset_us" in r:
        rows += [("general V, new reference, `solver=\"activeset\"`",
                  _us(r["general_activeset_us"]), f"{r['ratio_activeset']:.2f}×"),
                 *([("general V, new reference, `solver=\"daqp\"`",
                     _us(r["general_daqp_us"]), f"{r['general_daqp_us'] / r['box_us']:.2f}×")]
                   if "general_daqp_us" in r else []),
                 ("raw DAQP update + solve (general QP)", _us(r["raw_daqp_us"]), ""),
                 ("raw active-set solve (general QP)", _us(r["raw_activeset_us"]), "")]
    out.append(_table(["evaluation", "median µs", "vs box-only"], rows))
    load = d.get("loadavg", [float("nan")])[0]
    out += ["", f"{d.get('states', '?')} states, {d.get('repeat', '?')} repeats, load average "
            f"{load:.1f} during the run; targets: ≤ {d['targets']['ratio']}× and ≤ "
            f"{d['targets']['general_us']:.0f} µs."]
    if "general_activeset_us" in r:
        kind = "the default here" if dflt == "activeset" else "opt-in"
        out += [f"The active-set solver ({kind}) took {r['iterations_activeset']:.2f} "
                f"iterations per solve, {r['fallback_share_activeset']:.1%} of its solves "
                f"needed the DAQP fallback, {r['failed_activeset']} failed. Every general row "
                "takes the general hot path (`lqmpc.mpc.hot_general`; with the active-set "
                "solver the vectors, the solve and the checks are one compiled call). The "
                "`vector update` row is the step-by-step `builder.vectors`, not the hot "
                "path's compiled one."]
    out.append("")
    return "\n".join(out)


def section_long_horizon(d) -> str:
    """Long horizons with the defaults (issue 16): ``bench_long_horizon.py``."""
    out = ["## Long horizons with the defaults: `bench_long_horizon.py`", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_long_horizon.py")
    out += [
        "The paper's example, `paper_linear_mpc(horizon=N)` with the defaults, on seeded "
        "states (the first one failed with the old defaults); side by side the sparse form "
        "with the Riccati backend, the sparse form "
        "with OSQP and the old defaults (condensed + DAQP up to N·nx = 320), the last two on "
        "fewer states. "
        "Medians in ms; |ΔV| against the definition solved by cvxpy + Clarabel, |ΔV| and "
        f"|Δu0| against the sparse form with OSQP where it succeeds. Load {d['load']:.1f}.", "",
        _table(["N", "default", "fails", "ms", "sparse+Riccati ms", "sparse+OSQP fails", "ms",
                "old default fails", "ms", "max abs ΔV Clarabel", "max abs ΔV / Δu0 OSQP"],
               [[r["N"], f"{r['form']}+{r['solver']}", f"{r['fail_default']}/{r['states']}",
                 f"{r['default_ms']:.3g}", f"{r['riccati_ms']:.3g}",
                 f"{r['fail_sparse_osqp']}/{r['osqp_states']}",
                 f"{r['sparse_osqp_ms']:.3g}",
                 f"{r['fail_old_default']}/{r['old_states']}", f"{r['old_default_ms']:.4g}",
                 f"{r['max_dV_clarabel']:.1e}",
                 f"{r['max_dV_osqp']:.1e} / {r['max_du0_osqp']:.1e}"] for r in d["paper"]]),
        "",
        f"{d['failed_default']} failed solves with the defaults; agreement to 1e-6: "
        f"{'yes' if d['match'] else 'no'}. t(N = {d['ratio_N']})/t(N = 10) = "
        f"{d['ratio_default']:.0f} with the defaults (target ≤ {d['target_ratio']:g}; N = 10 "
        f"stays condensed + DAQP, unchanged), {d['ratio_riccati']:.1f} for "
        "the Riccati backend alone.", ""]
    loop = d.get("closed_loop")
    if loop:
        out += [
            "Each of these solves follows a cvxpy + Clarabel solve (cold caches, no warm start "
            "between the seeded states). Warm, along a closed loop of the plant (a = sat(u0 + "
            "0.1 e), the first 20 of " + str(next(iter(loop.values()))["steps"]) + " steps not "
            "timed), N = 10 takes its hot path and the ratio is larger: " + ", ".join(
                f"N = {N} {r['ms']:.3g} ms ({r['failed']} failed)" for N, r in loop.items())
            + f"; t(N = {d['ratio_N']})/t(N = 10) = {d['ratio_closed_loop']:.0f}.", ""]
    r = d["random"]
    out += [
        f"Random problem nx = {r['nx']}, nu = {r['nu']}, N = {r['N']} ({r['states']} states), "
        "medians; |z − z*| is the distance from the exact verified point:", "",
        _table(["solve", "ms", "median abs(z − z*)", "max abs(z − z*)"],
               [[k, f"{r[f'raw_{k}_ms']:.3g}", f"{r[f'raw_{k}_err_median']:.1e}",
                 f"{r[f'raw_{k}_err_max']:.1e}"]
                for k in ("riccati", "osqp_polished", "osqp_eps1e-10")]),
        "",
        f"Raw solve: the Riccati interior point is {r['speedup_vs_polished']:.1f}× faster than "
        f"OSQP polished and {r['speedup_vs_eps1e-10']:.1f}× faster than OSQP at ε = 1e-10 "
        f"(target ≥ {d['target_speedup']:g}× at matched accuracy). The public `value` (exact "
        f"multipliers after the active-set refinement and the verification): "
        f"{r['value_riccati_ms']:.3g} ms against {r['value_osqp_ms']:.3g} ms "
        f"({r['speedup_value']:.2f}×).", ""]
    return "\n".join(out)


def section_sensitivity(d) -> str:
    out = ["## ∇θπθ against one value call: `bench_sensitivity.py`", "",
           "`policy_sensitivity` (the condensed KKT system on the active set, "
           "`lqmpc.kernels.dpolicy`; for the scenario tree `lqmpc.kernels.dpolicy_tree`, the "
           "chain rule through every scenario's condensing) next to one public `value` call "
           "and to the previous sparse-form implementation, side by side per state (round "
           "robin), medians in µs; ratios to `value`. `sens`: with the solution given; "
           "`sens+value`: `policy_sensitivity(s, θ)`, which solves Vθ(s) first.", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_sensitivity.py")
    rows = [(name, r["n_learnable"], _us(r["value_us"]), _us(r["sens_us"]),
             f"{r['sens_over_value']:.2f}×", f"{r['sens_plus_value_over_value']:.2f}×",
             _us(r["reference_us"]), f"{r['reference_over_value']:.1f}×",
             f"{r['speedup_vs_reference']:.0f}×", f"{r['max_rel_diff_vs_reference']:.0e}")
            for name, r in d["results"].items()]
    out.append(_table(["problem", "learnable", "value", "sens", "sens/value",
                       "(sens+value)/value", "reference", "reference/value", "speed-up",
                       "max rel. diff"], rows))
    out += ["", f"Load average {d.get('load_before', float('nan')):.1f} → "
            f"{d.get('load_after', float('nan')):.1f} on {d.get('cpus', '?')} CPUs; "
            f"{d.get('repeat', '?')} repeats per state.", ""]
    return "\n".join(out)


def section_hotpath(d) -> str:
    out = ["## The public hot path against the raw solver: `bench_hotpath.py`", "",
           "The paper's example: per state (a closed loop with exploration noise, then random "
           "states in the state box, so that bounds and slacks are active on many), medians in "
           "µs of the raw DAQP update+solve on the same condensed QP data (the floor), the "
           "public `value` with the hot path off (the step-by-step implementation; the same "
           "numbers bit for bit), `value` on the default path (`lqmpc.mpc.hot`: vectors, "
           "stage 0 and every number of the verification in compiled calls around DAQP's), "
           "the opt-in `solver=\"activeset\"` (the compiled loop's active-set solver; "
           "vectors, solve and verification in one compiled call) raw and through `value`, "
           "and `grad_theta` (its fields are built when first read: with and without reading "
           "them).", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_hotpath.py")

    def ratio(x: float) -> str:
        return "—" if x != x else f"{x:.2f}×"

    rows = [(r["name"], _us(r["median_us"]), ratio(r["ratio_raw_daqp"]),
             ratio(r["ratio_own_raw"]), ratio(r["ratio_value"])) for r in d["rows"]]
    out.append(_table(["call", "median µs", "/ raw DAQP", "/ its own raw solver",
                       "/ value (default)"], rows))
    lb, la = d.get("loadavg_before", [float("nan")]), d.get("loadavg_after", [float("nan")])
    out += ["", f"{d['states']} states ({d['solved']} solved), seed {d['seed']}; load "
            f"average {lb[0]:.1f} → {la[0]:.1f}.", ""]
    return "\n".join(out)


def section_batch(d) -> str:
    out = ["## Batched evaluation: `bench_batch.py`", "",
           "`policy_batch` over a batch of states of the paper example (shared θ) on 1 and 2 "
           "threads, next to the loop of single `policy` calls, per state, medians in µs "
           "(wall and CPU time: on a loaded machine 2 threads gain only what a free core "
           "gives); `+sens`: with ∂u0/∂θ of every sample against `policy_sensitivity(s, θ)` "
           "per state; `pipeline`: `value` on two scheme clones in two threads (whether "
           "DAQP's call runs beside Python). cvxpylayers: its batched forward and forward + "
           "backward of the same QP (JAX interface), with the errors of ∂u0/∂θ against "
           "central differences.", ""]
    if d is None:
        return "\n".join(out) + "\n" + _missing("bench_batch.py")
    r = d["lqmpc"]
    pu, cu = r["per_state_us"], r["cpu_per_state_us"]
    out.append(_table(["configuration", "wall µs/state", "CPU µs/state"],
                      [(k.replace("_", " "), _us(pu[k]), _us(cu[k])) for k in pu]))
    out += ["", f"Batch of {r['batch']}, {r['repeats']} rounds: 2 threads vs 1 "
            f"**{r['speedup_2_threads_vs_1']:.2f}×**, vs single calls "
            f"**{r['speedup_2_threads_vs_single_calls']:.1f}×** (1 thread "
            f"{r['speedup_1_thread_vs_single_calls']:.1f}×); best rounds: 2 threads vs 1 "
            f"{r.get('best_speedup_2_threads_vs_1', float('nan')):.2f}×, vs single calls "
            f"{r.get('best_speedup_2_threads_vs_single_calls', float('nan')):.1f}×; with "
            f"∂u0/∂θ vs single calls "
            f"{r['sens_speedup_2_threads_vs_single']:.1f}×; the pipeline on 2 threads vs 1 "
            f"{r['pipeline_speedup_2_threads_vs_1']:.2f}×. Max |Δu0| against the single "
            f"calls {r['max_abs_u0_difference_vs_single_calls']:.0e}."
            + (f" 2 threads vs 1 per round, quartiles "
               f"{' / '.join(f'{x:.2f}' for x in r['speedup_2_threads_vs_1_round_quartiles'])}"
               f"; in the same rounds the machine lent two threads of a GIL-free control "
               f"({r.get('control', 'SHA-256')}) {r['control_speedup_2_threads_vs_1']:.2f}×, "
               "the most any 2-thread ratio beside it can show."
               if "control_speedup_2_threads_vs_1" in r else "")
            + " Load average "
            f"{d.get('load_before', float('nan')):.1f} → {d.get('load_after', float('nan')):.1f}"
            f" on {d.get('cpus', '?')} CPUs.", ""]
    c = d.get("cvxpylayers", {})
    if "skipped" in c:
        out += [f"cvxpylayers: skipped ({c['skipped']}).", ""]
    elif c:
        e = c["max_abs_du0_dtheta_error_vs_fd"]
        out += [f"cvxpylayers ({c['interface']}, {c['solver']}): forward "
                f"{_us(1e6 * c['forward_s'] / c['batch'])} µs/state, forward + backward "
                f"{_us(1e6 * c['forward_backward_s'] / c['batch'])} µs/state; max |Δu0| "
                f"{c['max_abs_u0_difference']:.0e}; max |∂u0/∂θ − central differences| "
                f"over {c['points']} states: lqmpc {e['lqmpc']:.0e}, cvxpylayers "
                f"{e['cvxpylayers']:.0e}.", ""]
        cd = c.get("condensed")
        if cd:
            out += [f"cvxpylayers on lqmpc's condensed QP with {cd['parameters']} as "
                    f"parameter: max |Δu0| over {c['batch']} states "
                    f"{cd['max_abs_u0_difference']:.0e} "
                    f"({cd['states_u0_difference_above_1e-6']} above 1e-6; tighter Clarabel "
                    "tolerances change nothing: diffcp's cone form), ∂u0/∂s against lqmpc's "
                    f"central differences max {cd['max_abs_du0_ds_error_vs_lqmpc_fd']:.0e}, "
                    f"median {cd['median_abs_du0_ds_error_vs_lqmpc_fd']:.0e}.", ""]
        pc = c.get("per_state_us")
        if pc:
            out += ["Side by side (per state, medians of "
                    f"{c.get('rounds', '?')} rounds):", "",
                    _table(["run", "µs/state"],
                           [(f"`{k}`", _us(v)) for k, v in pc.items()]), "",
                    "lqmpc faster: `policy_batch` than cvxpylayers' forward "
                    f"{c['speedup_lqmpc_policy_batch_vs_condensed_forward']:.0f}× (condensed) "
                    f"/ {c['speedup_lqmpc_policy_batch_vs_sparse_forward']:.0f}× (sparse); "
                    "`value_batch(sensitivity=True)` than forward + backward "
                    f"{c['speedup_lqmpc_sensitivity_batch_vs_condensed_forward_backward']:.0f}×"
                    " (condensed, ∂u0/∂s) / "
                    f"{c['speedup_lqmpc_sensitivity_batch_vs_sparse_forward_backward']:.0f}× "
                    "(sparse, ∂u0/∂θ: the same derivative on both sides).", ""]
    return "\n".join(out)


def sections(results: Path) -> dict[str, str]:
    """Return every section of the README, keyed by the name ``--only`` takes."""
    return {
        "intro": INTRO,
        # one key: the quality is a subsection (###) of the learning section
        "learning": section_learning(_load(results, "bench_learning")).rstrip("\n") + "\n\n"
        + section_learning_quality(_load(results, "bench_learning_quality")),
        "mpcrl_examples": section_mpcrl_examples(_load(results, "bench_mpcrl_examples")),
        "qp": section_qp(_load(results, "bench_qp")),
        "hotpath": section_hotpath(_load(results, "bench_hotpath")),
        "general": section_general(_load(results, "bench_general")),
        "scaling": section_scaling(_load(results, "bench_scaling")),
        "long_horizon": section_long_horizon(_load(results, "bench_long_horizon")),
        "tree": section_tree(_load(results, "bench_tree")),
        "tree_learning": section_tree_learning(_load(results, "bench_tree_learning")),
        "tree_learning_explore": section_tree_learning(
            _load(results, "bench_tree_learning_explore"), explore=True),
        "memory": section_memory(_load(results, "bench_memory")),
        "nmpc": section_nmpc(_load(results, "nmpc")),
        "torch": section_torch(_load(results, "bench_torch")),
        "sensitivity": section_sensitivity(_load(results, "bench_sensitivity")),
        "batch": section_batch(_load(results, "bench_batch")),
        "suite": section_suite(_load(results, "bench_suite"),
                               _load(results, "bench_suite_fresh")),
        "sweeps": SWEEPS,
        "reproduction": REPRODUCTION,
    }


def render(results: Path) -> str:
    return "\n".join(p.rstrip("\n") + "\n" for p in sections(results).values())


def splice(readme: str, section: str) -> str:
    """Put ``section`` in place of the section with the same heading (before Sweeps if new)."""
    head = section.splitlines()[0]
    lines = readme.splitlines()
    if head in lines:
        i = lines.index(head)
        j = next((k for k in range(i + 1, len(lines)) if lines[k].startswith("## ")),
                 len(lines))
        lines[i:j] = section.rstrip("\n").splitlines() + [""]
    else:
        j = next((k for k, ln in enumerate(lines) if ln.startswith("## Sweeps")), len(lines))
        lines[j:j] = section.rstrip("\n").splitlines() + [""]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=HERE / "results")
    p.add_argument("--out", type=Path, default=HERE / "README.md")
    p.add_argument("--only", default=None,
                   help="comma-separated sections to replace in the existing README (the other "
                        "sections' results need not be present); the names are the keys of "
                        "sections(): learning (with its quality subsection), qp, scaling, "
                        "long_horizon, suite, ...")
    args = p.parse_args(argv)
    if args.only:
        parts = sections(args.results)
        names = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = [n for n in names if n not in parts or n == "intro"]
        if unknown:
            p.error(f"--only: unknown section(s) {unknown}")
        text = args.out.read_text()
        for n in names:
            text = splice(text, parts[n])
        args.out.write_text(text)
        print(f"updated the section(s) {', '.join(names)} of {args.out}")
        return
    text = render(args.results)
    args.out.write_text(text)
    print(f"wrote {args.out} ({len(text.splitlines())} lines)")


if __name__ == "__main__":
    main()
