"""The ``lqmpc`` command line.

Each subcommand lives in its own module of this package exposing ``COMMAND`` (its name),
``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``; the options they
share are in :mod:`.args`. Modules are imported lazily so that ``lqmpc --help`` stays fast.
An :class:`~lqmpc.exceptions.LqmpcError` (bad input, a diverged run's configuration, a
missing dependency) is printed as one line and the command exits with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["main", "build_parser", "SUBCOMMAND_MODULES"]

#: Modules implementing a subcommand, in the order ``--help`` lists them.
SUBCOMMAND_MODULES: tuple[str, ...] = (
    "lqmpc.cli.lqr_report", "lqmpc.cli.reproduce", "lqmpc.cli.sweep",
    "lqmpc.cli.reproduce_evaporator",
)


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="lqmpc",
        description=(
            "Linear MPC as the function approximator of reinforcement learning "
            "(Gros & Zanon, IEEE TAC 2020)."
        ),
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"lqmpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for modname in SUBCOMMAND_MODULES:
        mod = importlib.import_module(modname)
        p = sub.add_parser(mod.COMMAND, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``lqmpc`` console script."""
    from ..exceptions import LqmpcError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    try:
        return int(args._run(args) or 0)
    except LqmpcError as exc:
        print(f"lqmpc {args.command}: error: {exc}", file=sys.stderr)
        return 2
