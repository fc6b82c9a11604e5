"""The ``lqmpc`` command line.

Each subcommand lives in its own module exposing ``COMMAND`` (its name), ``HELP``
(one line), ``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported
lazily so that ``lqmpc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: Modules implementing a subcommand, in the order ``--help`` lists them.
SUBCOMMAND_MODULES: tuple[str, ...] = (
    "lqmpc.lqr_report", "lqmpc.reproduce", "lqmpc.sweep", "lqmpc.reproduce_evaporator",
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
    from . import __version__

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
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    return int(args._run(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
