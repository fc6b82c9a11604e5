"""Live progress (lqmpc.experiments.progress): one bar over every worker's steps, or lines."""

from __future__ import annotations

import os
import pickle
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lqmpc.cli import main
from lqmpc.experiments import LinearConfig, build_agent, reproduce_linear, run_agent
from lqmpc.experiments.progress import Progress, RunReporter, StepReporter, resolve_mode

ROOT = Path(__file__).resolve().parents[1]


class _Recorder(StepReporter):
    def __init__(self):
        self.calls = []

    def __call__(self, done, total, **stats):
        self.calls.append((done, total, stats))


def test_runner_reports_chunk_means_of_cost_and_td_error():
    agent = build_agent(LinearConfig(steps=300, seed=3))
    rep = _Recorder()
    res = run_agent(agent, 300, progress=rep, chunk=100)
    assert [c[:2] for c in rep.calls] == [(0, 300), (100, 300), (200, 300), (300, 300)]
    assert rep.calls[0][2] == {}  # the first report comes before any step
    h = res.history
    for k, (_, _, stats) in enumerate(rep.calls[1:]):
        sl = slice(100 * k, 100 * (k + 1))
        assert stats["cost"] == pytest.approx(h.costs[sl].mean(), rel=1e-12)
        assert stats["td"] == pytest.approx(np.nanmean(h.td_errors[sl]), rel=1e-12)


def test_runner_with_a_reporter_records_the_same_history():
    plain = run_agent(build_agent(LinearConfig(steps=200, seed=2)), 200, chunk=50)
    tapped = run_agent(build_agent(LinearConfig(steps=200, seed=2)), 200, chunk=50,
                       progress=_Recorder())
    for k in ("states", "costs", "td_errors", "theta"):
        assert np.array_equal(getattr(plain.history, k), getattr(tapped.history, k),
                              equal_nan=True), k


def test_progress_aggregates_runs_in_process():
    with Progress(mode="off", min_interval=0) as p:
        a = p.add("a", 10)
        b = p.add("b", 20, done=5)
        assert (p.done, p.total) == (5, 30)
        a(4, 10, cost=1.0, td=0.5)
        b(20, 20, cost=3.0, td=float("nan"))
        assert (p.done, p.total) == (24, 30)
        assert p.postfix() == "L=2 τ=0.5 runs 0/2"
        a.finish("a done")
        assert p.lines == ["a done"] and p.postfix().endswith("runs 1/2")
        with pytest.raises(ValueError, match="twice"):
            p.add("a", 3)


def test_resolve_mode():
    class Tty:
        def isatty(self):
            return True

    assert resolve_mode(True, Tty()) == "bar"
    assert resolve_mode("auto", open(os.devnull, "w")) == "lines"  # noqa: SIM115
    assert resolve_mode(False) == "off"
    with pytest.raises(ValueError, match="progress"):
        resolve_mode("loud")


def test_unreachable_owner_is_silent():
    with Progress(mode="off") as p:
        rep = p.add("x", 5)
    clone = pickle.loads(pickle.dumps(rep))  # as a worker gets it
    clone._owner_pid = -1  # pretend to be in another process; the listener is closed
    clone(5, 5, cost=1.0)
    clone.finish("never shown")
    assert clone._broken and p.lines == []


def test_jobs_2_reports_progress_from_the_workers(tmp_path):
    """The acceptance test of the live bar: a --jobs 2 run is counted from its workers."""
    steps = 600
    with Progress(mode="off", min_interval=0) as p:
        reproduce_linear(LinearConfig(steps=steps, seed=1), tmp_path, jobs=2, progress=p,
                         figures=False)
        # the final updates are acknowledged before the workers return their results
        assert (p.done, p.total) == (2 * steps, 2 * steps)
    runs = ["full (seed 1)", "no-model (seed 1)"]
    updates = [e for e in p.events if e.kind == "update"]
    assert updates and all(e.pid != os.getpid() for e in p.events)  # all from the workers
    for run in runs:
        mine = [e for e in updates if e.run == run]
        dones = [e.done for e in mine]
        assert dones == sorted(dones) and dones[-1] == steps
        assert any(0 < d < steps for d in dones)  # reported while the run was going on
        finish = next(i for i, e in enumerate(p.events) if e.kind == "finish" and e.run == run)
        assert max(i for i, e in enumerate(p.events) if e.run == run and e.kind == "update") \
            < finish
    assert sorted(line.split(":")[0] for line in p.lines) == runs


def test_no_progress_prints_one_line_per_finished_run(tmp_path, capsys):
    rc = main(["reproduce", "linear", "--steps", "120", "--jobs", "2", "--no-progress",
               "--no-figures", "--out", str(tmp_path)])
    assert rc == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert sorted(line.split(":")[0] for line in err) == ["full (seed 1)", "no-model (seed 1)"]
    assert all("120 steps" in line and "stage cost" in line for line in err)


def test_sweep_reports_every_cell_and_counts_skipped_ones(tmp_path):
    from lqmpc.experiments.sweep import run_sweep

    kw = {"base": {"steps": 150}, "jobs": 2, "checkpoint_every": 100}
    with Progress(mode="off", min_interval=0) as p:
        run_sweep({"learning_rate": [1e-6, 1e-5]}, [1], tmp_path, progress=p, **kw)
    assert (p.done, p.total) == (300, 300) and len(p.lines) == 2
    assert all(e.pid != os.getpid() for e in p.events)
    with Progress(mode="off") as again:  # everything finished: counted as done, no worker
        run_sweep({"learning_rate": [1e-6, 1e-5]}, [1], tmp_path, progress=again, **kw)
    assert (again.done, again.total) == (300, 300) and again.events == []


@pytest.mark.skipif(sys.platform == "win32", reason="needs a pseudo-terminal")
def test_terminal_shows_one_moving_bar(tmp_path):
    """On a terminal, `lqmpc reproduce linear --jobs 2` draws one bar over both variants."""
    import fcntl
    import struct
    import termios

    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "lqmpc", "reproduce", "linear", "--steps", "600", "--jobs",
         "2", "--no-figures", "--out", str(tmp_path)],
        stdout=subprocess.DEVNULL, stderr=slave, stdin=subprocess.DEVNULL, env=env, cwd=ROOT)
    os.close(slave)
    chunks = []
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        ready, _, _ = select.select([master], [], [], 1.0)
        if ready:
            try:
                data = os.read(master, 4096)
            except OSError:
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    os.close(master)
    assert proc.wait(timeout=60) == 0
    text = b"".join(chunks).decode(errors="replace")
    frames = [f for f in text.replace("\n", "\r").split("\r") if "/1200" in f]
    counts = [int(f.split("/1200")[0].split()[-1]) for f in frames]
    assert counts[-1] == 1200 and any(0 < c < 1200 for c in counts)  # it moved
    assert counts == sorted(counts)
    assert any("L=" in f and "τ=" in f for f in frames)  # the postfix
    assert "full (seed 1): 600 steps" in text and "no-model (seed 1): 600 steps" in text


def test_reporter_is_picklable_without_its_connection():
    rep = RunReporter(("127.0.0.1", 1), b"k", "r")
    rep._broken = True
    clone = pickle.loads(pickle.dumps(rep))
    assert clone.run == "r" and not clone._broken
