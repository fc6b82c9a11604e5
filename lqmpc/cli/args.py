"""The arguments every ``lqmpc`` subcommand shares, and their types.

A type here raises :class:`argparse.ArgumentTypeError` with a message that names what it
expected, so argparse prints ``lqmpc reproduce linear: error: argument --seeds: ...`` and
exits 2 before anything runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = [
    "parse_seeds",
    "positive_int",
    "non_negative_int",
    "positive_float",
    "add_run_arguments",
    "progress_mode",
]


def parse_seeds(text: str) -> list[int]:
    """Parse ``"A..B"`` (inclusive), ``"A,B,C"`` or ``"A"`` into a list of distinct seeds.

    Examples
    --------
    >>> parse_seeds("1..3"), parse_seeds("4,2")
    ([1, 2, 3], [4, 2])
    """
    text = text.strip()
    try:
        if ".." in text:
            a, b = text.split("..", 1)
            lo, hi = int(a), int(b)
            if hi < lo:
                raise ValueError
            seeds = list(range(lo, hi + 1))
        else:
            seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"seeds must look like 'A..B' or 'A,B,C'; got {text!r}"
        ) from None
    if not seeds:
        raise argparse.ArgumentTypeError(f"seeds must name at least one seed; got {text!r}")
    if any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"seeds must be ≥ 0; got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(
            f"seeds must be distinct (a repeated seed would be averaged twice); got {text!r}")
    return seeds


def _int(text: str, lo: int, what: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}; got {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"expected {what}; got {v}")
    return v


def positive_int(text: str) -> int:
    """Parse an integer ≥ 1."""
    return _int(text, 1, "an integer ≥ 1")


def non_negative_int(text: str) -> int:
    """Parse an integer ≥ 0."""
    return _int(text, 0, "an integer ≥ 0")


def positive_float(text: str) -> float:
    """Parse a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0; got {text!r}") from None
    if not (v > 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0; got {text!r}")
    return v


def jobs(text: str) -> int:
    """Parse a joblib ``n_jobs``: an integer ≥ 1, or -1 for every core."""
    v = _int(text, -1, "an integer ≥ 1 (or -1: all cores)")
    if v == 0:
        raise argparse.ArgumentTypeError("expected an integer ≥ 1 (or -1: all cores); got 0")
    return v


#: Help of ``--no-progress``, shared by the subcommands that have it.
NO_PROGRESS_HELP = ("no live bar: one line per finished run (also what a non-terminal "
                    "output gets)")


def progress_mode(args: argparse.Namespace) -> str:
    """Return the progress mode of parsed options: ``"lines"`` with ``--no-progress``.

    Otherwise ``"auto"``: one live bar over every run's steps on a terminal, one line per
    finished run when the output is not a terminal (:mod:`lqmpc.experiments.progress`).
    """
    return "lines" if getattr(args, "no_progress", False) else "auto"


def add_run_arguments(parser: argparse.ArgumentParser, *, out: str, steps: int,
                      checkpoint_every: int, seeds: list[int] | None = None) -> None:
    """Add the options of a learning run: steps, seeds, jobs, output, checkpoints, progress.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The subcommand's parser.
    out : str
        Default output folder.
    steps : int
        Default number of learning steps.
    checkpoint_every : int
        Default steps between checkpoints.
    seeds : list of int, optional
        Default of ``--seeds`` (None: no default, the subcommand has ``--seed``).
    """
    parser.add_argument("--steps", type=positive_int, default=steps,
                        help=f"learning steps (default {steps})")
    parser.add_argument("--seeds", type=parse_seeds, default=seeds, metavar="A..B",
                        help="seeds, 'A..B' or 'A,B,C'" + (
                            f" (default {','.join(map(str, seeds))})" if seeds else
                            "; several run in parallel with --jobs"))
    parser.add_argument("--jobs", type=jobs, default=1,
                        help="parallel processes (joblib; default 1)")
    parser.add_argument("--out", type=Path, default=Path(out),
                        help=f"output folder (default ./{out})")
    parser.add_argument("--checkpoint-every", type=non_negative_int, default=checkpoint_every,
                        help=f"steps between checkpoints (0: only at the end; default "
                        f"{checkpoint_every})")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the checkpoints in --out")
    parser.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
