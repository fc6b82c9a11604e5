"""Peak memory of a long learning run: the resident set size (RSS) after warm-up vs at the end.

The paper preset, on-policy Q-learning, no figures, checkpoints every 1000 steps, history in
chunk files (``lqmpc.experiments.run_learning`` with an output folder). RSS is read from
``/proc/self/status`` (``VmRSS``; the peak is ``VmHWM``) after every ``--sample-every``
steps, and once more after the run has written its metrics, ``history.npz`` and its last
checkpoint.

Attribution: a second, shorter run of the same configuration is traced with
``tracemalloc`` and the Python allocations still alive at its end are summed per source
file. scipy 1.17's ``scipy.linalg.solve`` keeps a few dozen bytes per call that raises
``LinAlgError`` (a singular matrix: lqmpc solves the KKT system of a guessed active set in
``lqmpc.mpc.kkt.refine``, which may be singular); ``growth_excess_mb`` is the growth after
warm-up that those allocations do not explain, i.e. lqmpc's own share.

Usage::

    python benchmarks/bench_memory.py [--steps 100000] [--out benchmarks/results]

Writes ``bench_memory.json`` (``--json`` elsewhere) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy


def rss_kb(field: str = "VmRSS") -> int:
    """Return ``field`` of ``/proc/self/status`` in kB (VmRSS: resident, VmHWM: peak)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def traced_growth(config, warmup: int, steps: int) -> dict[str, float]:
    """Python allocations kept per step (tracemalloc), total and from ``scipy.linalg.solve``.

    A separate agent of the same ``config`` runs ``warmup`` untraced steps, then ``steps``
    traced ones; the allocations alive at the end and not at the start are attributed to
    the line that made them (``scipy/linalg/_basic.py``: the batched LAPACK call of
    ``solve``).
    """
    import gc
    import tracemalloc

    from lqmpc.experiments import build_agent

    agent = build_agent(config)
    agent.run(warmup)
    gc.collect()
    tracemalloc.start(1)
    before = tracemalloc.take_snapshot()
    agent.run(steps)
    gc.collect()
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    diff = after.compare_to(before, "filename")
    total = sum(d.size_diff for d in diff)
    scipy_solve = sum(d.size_diff for d in diff
                      if d.traceback[0].filename.replace("\\", "/").endswith("linalg/_basic.py"))
    return {"steps": steps, "bytes_per_step": total / steps,
            "scipy_solve_bytes_per_step": scipy_solve / steps}


def folder_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--warmup", type=int, default=5000, help="steps before the baseline RSS")
    p.add_argument("--sample-every", type=int, default=1000)
    p.add_argument("--chunk", type=int, default=1000, help="steps per history chunk file")
    p.add_argument("--checkpoint-every", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--traced-steps", type=int, default=3000,
                   help="steps of the tracemalloc attribution run")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="output folder of the run (default: a temporary folder, removed)")
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument("--json", type=Path, default=None, help="write the JSON here instead")
    args = p.parse_args(argv)
    if args.warmup % args.sample_every:
        p.error("--warmup must be a multiple of --sample-every")

    from lqmpc.experiments import LinearConfig, run_learning

    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="bench-memory-"))
    config = LinearConfig(preset="paper", algorithm="q-learning", steps=args.steps,
                          seed=args.seed)
    samples: list[tuple[int, int]] = []
    rss0 = rss_kb()

    def sample(done: int, total: int) -> None:
        samples.append((done, rss_kb()))

    t0 = time.perf_counter()
    res = run_learning(config, run_dir, checkpoint_every=args.checkpoint_every,
                       progress=sample, chunk=args.sample_every, figures=False,
                       history_chunk=args.chunk)
    wall = time.perf_counter() - t0
    rss_end = rss_kb()
    peak = rss_kb("VmHWM")
    hist_dir = run_dir / "history"
    n_chunks = len(list(hist_dir.glob("chunk-*.npz")))
    disk = folder_mb(hist_dir)
    npz = (run_dir / "history.npz").stat().st_size / 2**20
    steps_arr = np.array([s for s, _ in samples])
    rss_arr = np.array([r for _, r in samples]) / 1024
    warm = int(np.flatnonzero(steps_arr >= args.warmup)[0])
    rss_warm = float(rss_arr[warm])
    after = slice(warm, None)
    slope = (float(np.polyfit(steps_arr[after], rss_arr[after] * 2**20, 1)[0])
             if steps_arr[after].size > 2 else float("nan"))
    traced = traced_growth(config, min(args.warmup, 1000), args.traced_steps)
    explained = traced["scipy_solve_bytes_per_step"] * (args.steps - args.warmup) / 2**20
    growth = rss_end / 1024 - rss_warm
    growth_loop = float(rss_arr[-1]) - rss_warm
    out = {
        "machine": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "cpus": os.cpu_count(),
        "load_average_at_end": list(os.getloadavg()),
        "config": config.to_dict(),
        "steps": res.metrics["steps"],
        "warmup_steps": args.warmup,
        "history_chunk": args.chunk,
        "checkpoint_every": args.checkpoint_every,
        "wall_s": wall,
        "steps_per_s": res.metrics["steps"] / wall,
        "rss_before_run_mb": rss0 / 1024,
        "rss_warmup_mb": rss_warm,
        "rss_end_of_loop_mb": float(rss_arr[-1]),
        "rss_end_mb": rss_end / 1024,
        "peak_rss_mb": peak / 1024,
        "max_sample_after_warmup_mb": float(rss_arr[after].max()),
        "growth_after_warmup_mb": growth,
        "growth_loop_mb": growth_loop,
        "slope_bytes_per_step": slope,
        "history_chunks": n_chunks,
        "history_disk_mb": disk,
        "history_npz_mb": npz,
        "history_rows_in_memory": args.chunk,
        "history_rows_if_in_memory_mb": res.metrics["steps"] * (2 + 1 + 1 + 1 + 16) * 8 / 2**20,
        "traced": traced,
        "growth_explained_by_scipy_leak_mb": explained,
        "growth_excess_mb": growth_loop - explained,
        "samples": [[int(s), float(r)] for s, r in zip(steps_arr, rss_arr, strict=True)],
    }
    if args.run_dir is None:
        shutil.rmtree(run_dir, ignore_errors=True)
    path = args.json or Path(args.out) / "bench_memory.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    rows = [
        ("steps (paper preset, q-learning)", f"{out['steps']}"),
        ("steps / s", f"{out['steps_per_s']:.0f}"),
        ("RSS before the run", f"{out['rss_before_run_mb']:.1f} MB"),
        (f"RSS after warm-up ({args.warmup} steps)", f"{rss_warm:.1f} MB"),
        ("RSS at the end (metrics, history.npz, checkpoint written)",
         f"{out['rss_end_mb']:.1f} MB"),
        ("peak RSS (VmHWM)", f"{out['peak_rss_mb']:.1f} MB"),
        ("RSS at the last step", f"{out['rss_end_of_loop_mb']:.1f} MB"),
        ("growth after warm-up: to the last step / to the end",
         f"{growth_loop:+.2f} MB / {growth:+.2f} MB"),
        ("traced Python allocations kept per step",
         f"{traced['bytes_per_step']:.0f} B, of which scipy.linalg.solve "
         f"{traced['scipy_solve_bytes_per_step']:.0f} B"),
        ("… growth explained by scipy.linalg.solve", f"{explained:.2f} MB"),
        ("… growth to the last step not explained by it", f"{growth_loop - explained:+.2f} MB"),
        ("history on disk", f"{n_chunks} chunks, {disk:.1f} MB (history.npz {npz:.1f} MB)"),
    ]
    w = max(len(a) for a, _ in rows)
    for a, b in rows:
        print(f"{a:<{w}}  {b}")
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
