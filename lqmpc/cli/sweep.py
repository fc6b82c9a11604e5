"""``lqmpc sweep``: a grid of settings × seeds (:mod:`lqmpc.experiments.sweep`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..exceptions import ParameterError
from ..experiments.sweep import cluster_context, parse_setting, run_sweep
from .args import NO_PROGRESS_HELP, non_negative_int, parse_seeds, progress_mode

__all__ = ["COMMAND", "HELP", "add_arguments", "run"]

COMMAND = "sweep"
HELP = "Run a grid of settings × seeds of the linear example in parallel (resumable)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the options of ``lqmpc sweep``."""
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                        help="a swept LinearConfig field and its values (repeat for a product)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a field shared by every cell, e.g. steps=20000 (repeatable)")
    parser.add_argument("--seeds", type=parse_seeds, default=[1], metavar="A..B",
                        help="seeds of every setting (default 1)")
    parser.add_argument("--out", type=Path, default=Path("sweep"),
                        help="output folder (default ./sweep)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="parallel jobs (joblib n_jobs; -1: all cores)")
    parser.add_argument("--backend", default="loky",
                        choices=["loky", "multiprocessing", "threading", "dask", "ray"],
                        help="joblib backend (default loky processes); the learning "
                        "backend is a cell setting: --set backend=compiled")
    parser.add_argument("--address", default=None,
                        help="dask scheduler or ray cluster address (with --backend dask/ray)")
    parser.add_argument("--checkpoint-every", type=non_negative_int, default=1000,
                        help="steps between a cell's checkpoints")
    parser.add_argument("--figures", action="store_true", help="write each cell's figures")
    parser.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)


def run(args: argparse.Namespace) -> int:
    """Run the sweep; print the summary table. Returns 0, or 2 if a cell diverged."""
    grid: dict[str, list[Any]] = {}
    for text in args.grid:
        k, v = parse_setting(text)
        if k in grid:
            raise ParameterError(f"--grid {k} given twice")
        grid[k] = v
    base: dict[str, Any] = {}
    for text in args.set:
        k, v = parse_setting(text)
        if len(v) != 1:
            raise ParameterError(f"--set {k} takes one value; got {v} (use --grid)")
        base[k] = v[0]
    with cluster_context(args.backend, args.address):
        res = run_sweep(grid, args.seeds, args.out, base=base, jobs=args.jobs,
                        checkpoint_every=args.checkpoint_every, figures=args.figures,
                        progress=progress_mode(args))
    print(res.markdown)
    print(f"cells: {res.status['ran']} ran, {res.status['resumed']} resumed, "
          f"{res.status['skipped']} skipped, {res.status['failed']} failed; summary in "
          f"{res.csv} and {res.out / 'summary.md'}")
    return 2 if any(r["diverged"] or r["status"] == "failed" for r in res.rows) else 0
