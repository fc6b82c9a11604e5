"""Constant memory of long runs: chunked history on disk, exact readback, flat RSS."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lqmpc.experiments import LinearConfig, load_checkpoint, run_learning, save_checkpoint
from lqmpc.experiments.checkpoint import read_checkpoint
from lqmpc.experiments.store import ChunkedHistory, HistoryReader

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("states", "actions", "costs", "td_errors", "flags", "theta")


def _strip_timing(m):
    if isinstance(m, dict):
        return {k: _strip_timing(v) for k, v in m.items() if k != "timing"}
    return m


@pytest.fixture(scope="module")
def reference():
    """An in-memory run (no output folder) of 137 steps: the ground truth."""
    cfg = LinearConfig(steps=137, seed=2)
    return cfg, run_learning(cfg, None)


def test_chunked_run_matches_in_memory_run(tmp_path, reference):
    cfg, ref = reference
    res = run_learning(cfg, tmp_path, history_chunk=10, checkpoint_every=25, figures=False)
    assert isinstance(res.history, HistoryReader)
    chunks = sorted(p.name for p in (tmp_path / "history").glob("chunk-*.npz"))
    assert len(chunks) == 14 and chunks[-1] == "chunk-0000000130.npz"
    npz = np.load(tmp_path / "history.npz")
    for k in FIELDS:
        np.testing.assert_array_equal(getattr(res.history, k), getattr(ref.history, k))
        np.testing.assert_array_equal(npz[k], getattr(ref.history, k))
    assert list(npz["labels"]) == list(ref.history.labels)
    # metrics (first/last 10 % windows, whole-run mean) are exactly those of the in-memory run
    assert _strip_timing(res.metrics) == _strip_timing(ref.metrics)
    # the checkpoint holds the tail only, not the history
    data = read_checkpoint(tmp_path / "checkpoint.json")
    assert data["format"] == 3 and data["history"]["kind"] == "chunked"
    assert data["history"]["tail"]["costs"].size == 0


def test_reader_windows_and_subsample(tmp_path, reference):
    cfg, ref = reference
    reader = run_learning(cfg, tmp_path, history_chunk=10, figures=False).history
    full = ref.history
    for a, b in [(0, 0), (0, 1), (5, 17), (9, 10), (10, 11), (130, 137), (0, 137)]:
        w = reader.read(a, b)
        np.testing.assert_array_equal(w["states"], full.states[a:b])
        np.testing.assert_array_equal(w["flags"], full.flags[a:b])
        np.testing.assert_array_equal(w["theta"], full.theta[a : b + 1])
    sub = reader.to_arrays(max_points=20)
    assert sub["costs"].size <= 20
    np.testing.assert_array_equal(sub["costs"], full.costs[sub["steps"]])
    np.testing.assert_array_equal(sub["theta"], full.theta[sub["theta_steps"]])
    assert sub["theta_steps"][-1] == 137


def test_resume_discards_chunks_written_after_the_checkpoint(tmp_path, reference):
    """Kill between a checkpoint and the next: the newer chunks are rewritten identically."""
    cfg, ref = reference
    out = tmp_path / "run"
    run_learning(cfg.replace(steps=45), out, history_chunk=10, checkpoint_every=15,
                 figures=False)
    saved = tmp_path / "at45"
    saved.mkdir()
    for p in out.glob("checkpoint.*"):  # the manifest and its array file
        shutil.copy(p, saved / p.name)
    run_learning(cfg.replace(steps=90), out, history_chunk=10, checkpoint_every=15,
                 resume=True, figures=False)
    later = [p for p in (out / "history").glob("chunk-*.npz") if int(p.stem[6:]) >= 45]
    assert later  # chunks written after the checkpoint at step 45
    for p in saved.iterdir():  # as if killed after step 45
        shutil.copy(p, out / p.name)
    res = run_learning(cfg, out, history_chunk=10, checkpoint_every=15, resume=True,
                       figures=False)
    for k in FIELDS:
        np.testing.assert_array_equal(getattr(res.history, k), getattr(ref.history, k))
    assert _strip_timing(res.metrics) == _strip_timing(ref.metrics)


def test_checkpoint_with_tail_and_old_format(tmp_path, reference):
    cfg, ref = reference
    out = tmp_path / "tail"
    run_learning(cfg.replace(steps=25), out, history_chunk=10, checkpoint_every=25,
                 figures=False)
    data = load_checkpoint(out / "checkpoint.json")
    np.testing.assert_array_equal(data["history"]["theta"], ref.history.theta[:26])
    # a checkpoint of an in-memory history (whole history inside) resumes, into chunks
    old = tmp_path / "old"
    part = run_learning(cfg.replace(steps=30), None)
    from lqmpc.experiments import build_agent

    agent = build_agent(cfg)
    agent.run(30)
    old.mkdir()
    save_checkpoint(old / "checkpoint.json", cfg.replace(steps=30), agent, part.history, 1.0)
    assert read_checkpoint(old / "checkpoint.json")["history"]["kind"] == "memory"
    res = run_learning(cfg, old, resume=True, history_chunk=16, figures=False)
    np.testing.assert_array_equal(res.history.theta, ref.history.theta)


def test_chunked_history_bounds_memory(tmp_path):
    from lqmpc.experiments import build_agent

    agent = build_agent(LinearConfig(steps=50))
    hist = ChunkedHistory(tmp_path, agent.mpc.nx, agent.mpc.nu, agent.theta, chunk=8)
    agent.run(50, history=hist)
    assert hist.n == 50 and hist.n_flushed == 48 and hist._costs.shape == (8,)
    with pytest.raises(ValueError, match="chunk"):
        ChunkedHistory(tmp_path / "x", 2, 1, agent.theta, chunk=0)


def test_block_extend_writes_the_same_chunks_as_record(tmp_path, reference):
    """``extend`` (the compiled backend's block copy) equals ``record`` step by step."""
    from lqmpc.experiments import build_agent
    from lqmpc.learning import StepRecord

    cfg, ref = reference
    h, theta0 = ref.history, build_agent(cfg).theta
    arrays = {k: getattr(h, k) for k in FIELDS}
    theta_after = arrays["theta"][1:]
    one = ChunkedHistory(tmp_path / "one", h.states.shape[1], h.actions.shape[1],
                         theta0, chunk=10)
    for k in range(h.n):
        one.record(StepRecord(arrays["states"][k], arrays["actions"][k], arrays["costs"][k],
                              arrays["td_errors"][k], int(arrays["flags"][k])),
                   theta_after[k])
    blocks = ChunkedHistory(tmp_path / "blocks", h.states.shape[1], h.actions.shape[1],
                            theta0, chunk=10)
    for a, b in ((0, 3), (3, 27), (27, 30), (30, 101), (101, h.n)):  # across chunk ends
        blocks.extend(arrays["states"][a:b], arrays["actions"][a:b], arrays["costs"][a:b],
                      arrays["td_errors"][a:b], arrays["flags"][a:b], theta_after[a:b])
    assert blocks.n == one.n == h.n and blocks.n_flushed == one.n_flushed
    r1, r2 = one.close(), blocks.close()
    for k in FIELDS:
        np.testing.assert_array_equal(getattr(r2, k), getattr(r1, k))
        np.testing.assert_array_equal(getattr(r2, k), arrays[k])
    assert r2.read(0, 5, ("costs",)).keys() == {"costs"}


def test_rss_flat_after_warmup(tmp_path):
    """The reduced memory benchmark (4000 steps) in a fresh process.

    Budget: 30 B per step after warm-up (3 MB per 10⁵ steps, the issue's "a few MB"), plus
    0.5 MB for allocator and page granularity (measured: 0.1–0.3 MB over a few thousand
    steps here). Keeping the history in memory costs 176 B per step (21 float64), Python
    lists several times that. The growth is checked twice: as measured, and without the
    part that tracemalloc attributes to scipy.linalg.solve (scipy 1.17 keeps ≈ 50 B per
    step of singular-KKT solves in lqmpc.mpc; not lqmpc's history) — the second is the
    history code's own budget.
    """
    steps, warmup = 4000, 1000
    out = tmp_path / "bench.json"
    run_dir = tmp_path / "run"
    subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_memory.py"), "--steps", str(steps),
         "--warmup", str(warmup), "--sample-every", "250", "--chunk", "500",
         "--traced-steps", "300", "--run-dir", str(run_dir), "--json", str(out)],
        check=True, capture_output=True, cwd=tmp_path, timeout=120,
    )
    r = json.loads(out.read_text())
    # the history is on disk, in chunks; the checkpoint does not carry it
    assert r["history_chunks"] == steps // 500
    assert len(list((run_dir / "history").glob("chunk-*.npz"))) == steps // 500
    assert (run_dir / "history.npz").stat().st_size > 0
    ckpt = list(run_dir.glob("checkpoint.*"))
    assert len(ckpt) == 2 and sum(p.stat().st_size for p in ckpt) < 64 * 1024
    budget = 3.0 * (steps - warmup) / 1e5 + 0.5
    assert r["growth_loop_mb"] <= budget, r
    assert r["growth_excess_mb"] <= budget, r
