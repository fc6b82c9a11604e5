"""``lqmpc reproduce linear``: the paper's linear MPC example, learned end to end.

Runs Q-learning (or batch Q-learning, LSTD-type second-order Q-learning, DPG) on the MPC of
``eq:MPC:Example1`` against the "real" plant, with and without model adaptation, and writes
figures, ``metrics.json``, the θ trajectory and a comparison table to ``--out``. See
:mod:`lqmpc.experiments`.
"""

from __future__ import annotations

import argparse
import sys

from .args import add_run_arguments, non_negative_int, positive_float, positive_int, progress_mode

__all__ = ["COMMAND", "HELP", "add_arguments", "run", "DEFAULT_STEPS"]

COMMAND = "reproduce"
HELP = "Reproduce the paper's examples: 'linear' (the main job) or 'evaporator'."

#: Default run length: long enough for the paper's "TD error averaging to zero". Seed 1,
#: mean TD error per 50 000 steps: 0.119 (first), 0.029 (at 10⁵), 0.013 (2·10⁵), 0.005
#: (4·10⁵), 0.0046 (last), while x₁ < 0 violations go from ≈ 690 per 10⁴ steps to none. At
#: 10⁵ steps the late mean is still 0.039: it is carried by the violations' penalty spikes
#: (median τ 0.008), which die out only slowly at α = 1e-6.
DEFAULT_STEPS = 500_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the examples of ``lqmpc reproduce``: ``linear`` and ``evaporator``."""
    from . import reproduce_evaporator

    examples = parser.add_subparsers(dest="example", metavar="EXAMPLE", required=True)
    linear = examples.add_parser(
        "linear", help="the linear MPC example (section 'Linear MPC', eq:MPC:Example1)",
        description="The paper's linear MPC example, learned on the real plant.",
    )
    _add_linear_arguments(linear)
    evap = examples.add_parser(
        "evaporator", help=reproduce_evaporator.HELP, description=reproduce_evaporator.HELP
    )
    reproduce_evaporator.add_arguments(evap)


def _add_linear_arguments(parser: argparse.ArgumentParser) -> None:
    from ..experiments import ALGORITHMS, PRESETS
    from ..experiments.config import BACKENDS

    add_run_arguments(parser, out="reproduce-linear", steps=DEFAULT_STEPS,
                      checkpoint_every=1000)
    parser.add_argument("--seed", type=non_negative_int, default=1,
                        help="seed (default 1); --seeds runs several and overrides it")
    parser.add_argument("--algorithm", choices=ALGORITHMS, default="q-learning",
                        help="learning algorithm (default q-learning, the paper's)")
    parser.add_argument("--preset", choices=PRESETS, default="paper",
                        help="MPC formulation (default paper; mpcrl = mpcrl's example)")
    parser.add_argument("--scheme", choices=["nominal", "tree"], default="nominal",
                        help="nominal MPC or the scenario tree (lqmpc.examples.paper_tree_mpc)")
    parser.add_argument("--tree-weights", type=lambda t: tuple(float(x) for x in t.split(",")),
                        default=None, metavar="W1,W2,W3",
                        help="initial scenario probabilities of the tree (default uniform)")
    parser.add_argument("--learning-rate", type=positive_float, default=None,
                        help="step size (default 1e-6; lstd-q 5e-2; dpg 1e-3)")
    parser.add_argument("--policy-update-every", type=positive_int, default=1000,
                        help="N_upd of batch-q (default 1000)")
    parser.add_argument("--exploration", choices=["none", "epsilon-greedy", "gaussian"],
                        default=None, help="default none (dpg: gaussian)")
    parser.add_argument("--epsilon", type=float, default=0.1)
    parser.add_argument("--explore-scale", type=float, default=0.1)
    parser.add_argument("--clip-step", type=positive_float, default=None,
                        help="clip the norm of every θ step")
    parser.add_argument("--backend", choices=list(BACKENDS), default="python",
                        help="how the agent takes its steps: python (default: the reference "
                        "path, whose numbers the README stores), auto (the compiled numba "
                        "loop whenever it applies, else python, the reason in metrics.json) "
                        "or compiled (refuse what the loop cannot run); the two agree to "
                        "rounding over the first steps, not over a whole chaotic run")
    parser.add_argument("--variants", choices=["both", "full", "no-model"], default="both",
                        help="learn the full θ, θ without the model, or both (default)")
    parser.add_argument("--eval-steps", type=non_negative_int, default=0,
                        help="after learning, run the start and learned θ greedily for this "
                        "many steps on the same held-out noise (plant seed 1000 + seed); "
                        "0: none (default)")


def run(args: argparse.Namespace) -> int:
    """Run the reproduction; print the comparison table. Returns 0, or 2 on divergence."""
    if args.example == "evaporator":
        from . import reproduce_evaporator

        return reproduce_evaporator.run(args)
    from ..experiments import VARIANTS, LinearConfig, reproduce_linear, reproduce_seeds

    config = LinearConfig(
        preset=args.preset, algorithm=args.algorithm, steps=args.steps, seed=args.seed,
        learning_rate=args.learning_rate, policy_update_every=args.policy_update_every,
        exploration=args.exploration, epsilon=args.epsilon, explore_scale=args.explore_scale,
        clip_step=args.clip_step, scheme=args.scheme, tree_weights=args.tree_weights,
        backend=args.backend,
    )
    variants = VARIANTS if args.variants == "both" else (args.variants,)
    if args.seeds:
        summary = reproduce_seeds(
            config, args.seeds, args.out, variants=variants,
            checkpoint_every=args.checkpoint_every, resume=args.resume, jobs=args.jobs,
            progress=progress_mode(args), seed_figures=not args.no_figures,
        )
        print((args.out / "comparison.md").read_text())
        return 0
    summary = reproduce_linear(
        config, args.out, variants=variants, checkpoint_every=args.checkpoint_every,
        resume=args.resume, progress=progress_mode(args), jobs=args.jobs,
        figures=not args.no_figures, eval_steps=args.eval_steps,
    )
    print((args.out / "comparison.md").read_text())
    rc = 0
    for v, m in summary["variants"].items():
        if "diverged" in m:
            print(f"{v}: {m['diverged']}", file=sys.stderr)
            rc = 2
    print(f"results in {args.out}/")
    return rc
