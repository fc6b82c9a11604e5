"""A sweep on real distributed engines (Dask LocalCluster, Ray) equals the loky run bitwise."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from lqmpc.cli import main
from lqmpc.experiments.progress import Progress
from lqmpc.experiments.sweep import cluster_context, run_sweep

GRID = ["--grid", "learning_rate=1e-6,1e-5", "--seeds", "1,2", "--set", "steps=120",
        "--checkpoint-every", "60"]
GRID_API = ({"learning_rate": [1e-6, 1e-5]}, [1, 2])
BASE = {"steps": 120}


def _loky(out: Path) -> None:
    assert main(["sweep", *GRID, "--jobs", "2", "--backend", "loky", "--out", str(out),
                 "--no-progress"]) == 0


def _assert_same(a: Path, b: Path) -> None:
    """Every cell's history and metrics (timings aside) are bitwise equal."""
    ra = list(csv.DictReader((a / "summary.csv").open()))
    rb = list(csv.DictReader((b / "summary.csv").open()))
    skip = {"wall_time_s", "steps_per_s", "folder"}
    assert [{k: v for k, v in r.items() if k not in skip} for r in ra] == \
        [{k: v for k, v in r.items() if k not in skip} for r in rb]
    cells = sorted(p.relative_to(a) for p in a.glob("cells/*/seed-*"))
    assert len(cells) == 4
    for c in cells:
        ha, hb = np.load(a / c / "history.npz"), np.load(b / c / "history.npz")
        assert sorted(ha.files) == sorted(hb.files)
        for k in ha.files:
            x, y = ha[k], hb[k]
            nan = x.dtype.kind == "f"
            assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=nan), (c, k)
        ma = json.loads((a / c / "metrics.json").read_text())
        mb = json.loads((b / c / "metrics.json").read_text())
        ma.pop("timing", None)
        mb.pop("timing", None)
        assert ma == mb, c


def test_sweep_on_a_dask_local_cluster_equals_loky(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            worker_pids = set(client.run(os.getpid).values())
        assert len(worker_pids) == 2 and os.getpid() not in worker_pids
        with Progress(mode="off", min_interval=0) as progress:
            with cluster_context("dask", cluster.scheduler_address):
                res = run_sweep(*GRID_API, tmp_path / "dask", base=BASE, jobs=2,
                                checkpoint_every=60, progress=progress)
    assert res.status == {"ran": 4, "resumed": 0, "skipped": 0, "failed": 0}
    # the cells ran on the cluster's worker processes, which reported their steps
    assert {e.pid for e in progress.events} <= worker_pids
    assert progress.done == progress.total == 4 * 120 and len(progress.lines) == 4
    _loky(tmp_path / "loky")
    _assert_same(tmp_path / "dask", tmp_path / "loky")


def test_sweep_on_ray_equals_loky(tmp_path):
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.util.joblib")
    # a light local instance (cluster_context uses a ray.init made before it)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        with cluster_context("ray", None):
            res = run_sweep(*GRID_API, tmp_path / "ray", base=BASE, jobs=2,
                            checkpoint_every=60)
    finally:
        ray.shutdown()
    assert res.status["ran"] == 4
    _loky(tmp_path / "loky")
    _assert_same(tmp_path / "ray", tmp_path / "loky")
