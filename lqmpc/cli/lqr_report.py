"""``lqmpc lqr-report``: the paper's analytical LQR case study, paper values next to ours.

The command line of :mod:`lqmpc.lqr.case_study`: prints :func:`~lqmpc.lqr.format_table`
of :func:`~lqmpc.lqr.lqr_case_study` (the scalar example of section "Analytical Case
Study: The LQR Case" and a 2-state wrong-model example with its rotation LMI) and writes
the study to ``lqr_report.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..lqr.case_study import format_table, lqr_case_study

__all__ = ["COMMAND", "HELP", "add_arguments", "run"]

COMMAND = "lqr-report"
HELP = "Recompute the paper's LQR case study (DARE solutions, L_hat, cost rotation LMI)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``lqmpc lqr-report``.

    Examples
    --------
    >>> import argparse
    >>> from lqmpc.cli.lqr_report import add_arguments
    >>> parser = argparse.ArgumentParser()
    >>> add_arguments(parser)
    >>> parser.parse_args([]).out.as_posix()
    'results/lqr'
    """
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("results/lqr"),
        metavar="DIR",
        help="directory for lqr_report.json (default: results/lqr)",
    )


def run(args: argparse.Namespace) -> int:
    """Print the case-study table and write ``lqr_report.json`` in ``args.out``."""
    study = lqr_case_study()
    print(format_table(study))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "lqr_report.json"
    path.write_text(json.dumps(study, indent=2) + "\n")
    print(f"\nwrote {path}")
    return 0
