"""Tests of lqmpc.sweep: parallel grid × seeds, completion markers, resume, bad keys."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from lqmpc.cli import main
from lqmpc.exceptions import ParameterError
from lqmpc.experiments import LinearConfig, run_learning
from lqmpc.experiments.sweep import DONE, expand_grid, parse_setting, run_sweep, sweep_cells

GRID = {"learning_rate": [1e-6, 1e-5]}


def test_tiny_sweep_two_jobs_then_rerun_skips(tmp_path):
    res = run_sweep(GRID, [1, 2], tmp_path, base={"steps": 120}, jobs=2, backend="loky")
    assert res.status == {"ran": 4, "resumed": 0, "skipped": 0, "failed": 0}
    cells = sweep_cells(GRID, [1, 2], tmp_path, base={"steps": 120})
    stamps = {}
    for c in cells:
        done = json.loads((c.folder / DONE).read_text())
        assert done["config"]["learning_rate"] == c.setting["learning_rate"]
        assert done["config"]["seed"] == c.seed and done["steps"] == 120
        stamps[c.folder] = ((c.folder / DONE).stat().st_mtime_ns,
                            (c.folder / "metrics.json").stat().st_mtime_ns)
    rows = list(csv.DictReader(res.csv.open()))
    assert len(rows) == 4 and {r["seed"] for r in rows} == {"1", "2"}
    assert "mean ± std" in (tmp_path / "summary.md").read_text()
    # the two learning rates give different runs, the same seed the same noise
    a = np.load(cells[0].folder / "history.npz")
    b = np.load(cells[2].folder / "history.npz")
    assert not np.array_equal(a["theta"], b["theta"])

    again = run_sweep(GRID, [1, 2], tmp_path, base={"steps": 120}, jobs=2, backend="loky")
    assert again.status == {"ran": 0, "resumed": 0, "skipped": 4, "failed": 0}
    for c in cells:  # nothing was rewritten
        assert stamps[c.folder] == ((c.folder / DONE).stat().st_mtime_ns,
                                    (c.folder / "metrics.json").stat().st_mtime_ns)
    assert [r["stage_cost_late"] for r in again.rows] == [r["stage_cost_late"] for r in res.rows]


def test_unfinished_cell_resumes_from_its_checkpoint(tmp_path):
    grid = {"algorithm": ["q-learning"]}
    ref = run_sweep(grid, [3], tmp_path / "ref", base={"steps": 90}, checkpoint_every=30)
    (cell,) = sweep_cells(grid, [3], tmp_path / "cut", base={"steps": 90})
    # an interrupted cell: a checkpoint at step 60, no completion marker
    run_learning(cell.config.replace(steps=60), cell.folder, checkpoint_every=30,
                 figures=False)
    res = run_sweep(grid, [3], tmp_path / "cut", base={"steps": 90}, checkpoint_every=30)
    assert res.status["resumed"] == 1
    a = np.load(ref.rows[0]["folder"] + "/history.npz")
    b = np.load(cell.folder / "history.npz")
    np.testing.assert_array_equal(a["theta"], b["theta"])
    # raising the steps continues the finished cells
    more = run_sweep(grid, [3], tmp_path / "cut", base={"steps": 120}, checkpoint_every=30)
    assert more.status["resumed"] == 1 and more.rows[0]["steps"] == 120


def test_bad_grid_keys_are_named(tmp_path):
    with pytest.raises(ValueError, match="'learning_rte'.*did you mean 'learning_rate'"):
        run_sweep({"learning_rte": [1e-6]}, [1], tmp_path)
    with pytest.raises(ValueError, match="'seed'"):
        run_sweep({"seed": [1, 2]}, [1], tmp_path)
    with pytest.raises(ValueError, match="'nope'"):
        run_sweep(GRID, [1], tmp_path, base={"nope": 3})
    with pytest.raises(ValueError, match="algorithm"):
        run_sweep({"algorithm": ["sarsa"]}, [1], tmp_path)
    with pytest.raises(ValueError, match="no values"):
        expand_grid({"steps": []})
    assert not (tmp_path / "cells").exists()  # validated before anything ran


def test_grid_forms_and_parsing():
    assert expand_grid({"steps": [10, 20], "preset": "mpcrl"}) == [
        {"steps": 10, "preset": "mpcrl"}, {"steps": 20, "preset": "mpcrl"}]
    assert expand_grid([{"steps": 10}, {"algorithm": "dpg"}]) == [
        {"steps": 10}, {"algorithm": "dpg"}]
    assert parse_setting("learning-rate=1e-6,none") == ("learning_rate", [1e-6, None])
    assert parse_setting("learnable=V0+f,x_lb") == ("learnable", [("V0", "f"), ("x_lb",)])
    assert parse_setting("steps=5") == ("steps", [5])
    with pytest.raises(ValueError, match="number"):
        parse_setting("steps=many")
    assert parse_setting("backend=python,compiled") == ("backend", ["python", "compiled"])


def test_learning_backend_is_a_cell_setting_and_old_markers_still_skip(tmp_path):
    """--set backend=compiled reaches the cells; a marker written before the field skips."""
    rc = main(["sweep", "--grid", "learning_rate=1e-6", "--set", "steps=30", "--set",
               "backend=compiled", "--seeds", "1", "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    (marker,) = (tmp_path / "cells").rglob(DONE)
    done = json.loads(marker.read_text())
    assert done["config"]["backend"] == "compiled"
    base = {"steps": 30, "backend": "python"}  # a marker without the field: a Python run
    res = run_sweep(GRID, [1], tmp_path / "old", base=base)
    assert res.status["ran"] == 2
    for c in sweep_cells(GRID, [1], tmp_path / "old", base=base):  # as an older lqmpc wrote it
        done = json.loads((c.folder / DONE).read_text())
        del done["config"]["backend"]
        (c.folder / DONE).write_text(json.dumps(done))
    assert run_sweep(GRID, [1], tmp_path / "old", base=base).status["skipped"] == 2


def test_cli(tmp_path, capsys):
    rc = main(["sweep", "--grid", "learning_rate=1e-6,2e-6", "--set", "steps=40",
               "--seeds", "1", "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "2 ran, 0 resumed, 0 skipped" in text and "| learning_rate |" in text
    assert (tmp_path / "summary.csv").exists()
    cfg = json.loads((tmp_path / "sweep.json").read_text())
    assert cfg["base"]["steps"] == 40 and cfg["seeds"] == [1]
    assert LinearConfig.from_dict(json.loads(
        next((tmp_path / "cells").rglob(DONE)).read_text())["config"]).steps == 40


def test_a_failing_cell_is_recorded_and_the_others_finish(tmp_path, monkeypatch):
    import lqmpc.experiments.linear as linear

    real = linear.run_learning

    def flaky(config, out, **kw):
        if config.seed == 2:
            raise RuntimeError("injected failure")
        return real(config, out, **kw)

    monkeypatch.setattr(linear, "run_learning", flaky)
    res = run_sweep({"learning_rate": [1e-6]}, [1, 2, 3], tmp_path, base={"steps": 40},
                    jobs=1)
    assert res.status == {"ran": 2, "resumed": 0, "skipped": 0, "failed": 1}
    failed = [r for r in res.rows if r["status"] == "failed"]
    assert len(failed) == 1 and failed[0]["seed"] == 2
    assert "RuntimeError: injected failure" in failed[0]["error"]
    md = (tmp_path / "summary.md").read_text()
    assert "## Failed cells" in md and "injected failure" in md
    # the rerun retries the failed cell only
    monkeypatch.setattr(linear, "run_learning", real)
    again = run_sweep({"learning_rate": [1e-6]}, [1, 2, 3], tmp_path, base={"steps": 40},
                      jobs=1)
    assert again.status == {"ran": 1, "resumed": 0, "skipped": 2, "failed": 0}


def test_bad_configs_are_refused_before_anything_runs(tmp_path):
    for base in ({"epsilon": 2.0}, {"explore_scale": -1.0}, {"clip_step": 0.0},
                 {"learnable": ("V0", "bogus")}, {"tree_weights": (0.5, 0.5)}):
        with pytest.raises(ParameterError):
            run_sweep({"learning_rate": [1e-6]}, [1], tmp_path, base=base, jobs=1)
    assert not (tmp_path / "cells").exists()
