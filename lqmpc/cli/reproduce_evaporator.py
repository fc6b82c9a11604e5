"""``lqmpc reproduce-evaporator``: batch Q-learning of the evaporator's ENMPC.

Runs :func:`lqmpc.experiments.evaporator.reproduce_evaporator` (learning with checkpoints,
held-out closed-loop comparison of the RL-tuned and the nominally tuned ENMPC, figures and
``metrics.json`` per seed and across seeds). ``--experiment deterministic`` is the side
experiment plant = model without noise; ``--experiment naive`` starts from the naive guess
(``H_l = I``, nominal bounds, rest 0). The defaults are a *reduced* run (4000 steps,
``N_upd = 1000``; the paper: 1e5 steps, ``N_upd = 2000``); ``metrics.json`` reports the
measured time per step and the wall-time estimate of the full run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from .args import add_run_arguments, non_negative_int, positive_float, positive_int, progress_mode

__all__ = ["COMMAND", "HELP", "add_arguments", "config_from_args", "run"]

COMMAND = "reproduce-evaporator"
HELP = "Reproduce the paper's evaporation-process example (batch Q-learning of an ENMPC)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options."""
    from ..experiments.evaporator import ALGORITHMS, DPG_DEFAULTS, RULES, EvaporatorConfig

    d = EvaporatorConfig()
    add_run_arguments(parser, out="reproduce-evaporator", steps=d.steps, checkpoint_every=500,
                      seeds=[0])
    parser.add_argument("--experiment", choices=["main", "deterministic", "naive"],
                        default="main", help="main (default), plant = model, naive guess")
    parser.add_argument("--n-upd", type=positive_int, default=None,
                        help=f"N_upd (default {d.policy_update_every}; paper 2000, naive 20000)")
    parser.add_argument("--w", type=positive_float, default=d.w,
                        help=f"ℓ1 weight of the state bounds, plant and ENMPC (default {d.w:g}; "
                        "the paper's 1 makes violating X2 ≥ 25 cheaper than meeting it, see "
                        "lqmpc.experiments.evaporator)")
    q, g = (f"batch-q {d.learning_rate:g}", f"dpg {DPG_DEFAULTS['learning_rate']:g}")
    parser.add_argument("--learning-rate", type=positive_float, default=None,
                        help=f"α (default: {q}; {g}, the step length per batch in "
                        "normalised coordinates)")
    parser.add_argument("--step-decay", type=float, default=None, metavar="KAPPA",
                        help=f"Robbins–Monro step size α_k = α/(1 + k/KAPPA) (default: batch-q "
                        f"{d.step_decay:g}; 0, the paper's constant α, drifts back to the "
                        "nominal tuning's cost by 1e5 steps, see lqmpc.experiments.evaporator;"
                        f" dpg {DPG_DEFAULTS['step_decay']:g})")
    parser.add_argument("--explore-scale", type=float, default=None,
                        help=f"standard deviation of the exploration e, physical units "
                        f"(kPa, kg/min; default: batch-q {d.explore_scale:g}, the paper's "
                        f"N(0, 1); dpg {DPG_DEFAULTS['explore_scale']:g})")
    parser.add_argument("--rule", choices=RULES, default=d.rule)
    parser.add_argument("--algorithm", choices=ALGORITHMS, default=d.algorithm,
                        help="batch-q (the paper's, default) or dpg (batch deterministic "
                        "policy gradient, an experiment: lqmpc.experiments.evaporator.agents)")
    parser.add_argument("--epsilon", type=float, default=None,
                        help=f"fraction of explored steps (default: batch-q {d.epsilon:g}, "
                        f"dpg {DPG_DEFAULTS['epsilon']:g})")
    parser.add_argument("--horizon", type=positive_int, default=d.horizon)
    parser.add_argument("--eval-steps", type=non_negative_int, default=d.eval_steps)
    parser.add_argument("--eval-episodes", type=positive_int, default=d.eval_episodes)


def config_from_args(args: argparse.Namespace):
    """Build the :class:`~lqmpc.experiments.evaporator.EvaporatorConfig` of parsed options.

    Options left unset take the algorithm's defaults (batch-q: the config's;
    dpg: :data:`~lqmpc.experiments.evaporator.DPG_DEFAULTS`).
    """
    from ..experiments.evaporator import DPG_DEFAULTS, EvaporatorConfig

    base = EvaporatorConfig()
    given = {k: getattr(args, k) for k in DPG_DEFAULTS}
    for k, v in given.items():
        if v is None:
            given[k] = DPG_DEFAULTS[k] if args.algorithm == "dpg" else getattr(base, k)
    cfg = EvaporatorConfig(
        steps=args.steps, rule=args.rule, w=args.w, horizon=args.horizon,
        eval_steps=args.eval_steps, eval_episodes=args.eval_episodes,
        algorithm=args.algorithm, **given,
    )
    if args.experiment == "deterministic":
        cfg = dataclasses.replace(cfg, noise_scale=0.0)
    elif args.experiment == "naive":
        cfg = dataclasses.replace(cfg, init="naive")
    if args.n_upd is not None:
        cfg = dataclasses.replace(cfg, policy_update_every=args.n_upd)
    return cfg


def run(args: argparse.Namespace) -> int:
    """Run; print the summary. Returns 0, or 2 if a seed diverged."""
    from ..experiments.evaporator import reproduce_evaporator

    cfg = config_from_args(args)
    summary = reproduce_evaporator(
        cfg, args.seeds, args.out, jobs=args.jobs, checkpoint_every=args.checkpoint_every,
        resume=args.resume, figures=not args.no_figures, progress=progress_mode(args),
    )
    brief = {k: v for k, v in summary.items() if k != "per_seed"}
    print(json.dumps(brief, indent=2, default=float))
    print(f"results in {args.out}/")
    return 2 if summary["diverged"] else 0
