"""Checkpoints that cannot run code and cannot be silently corrupted; runs that cannot mix.

* a checkpoint is data (JSON + npz, no pickle): a crafted payload runs nothing;
* a flipped bit anywhere (manifest, arrays, a history chunk) is found at resume, and nothing
  is deleted before that check;
* an exclusive lock on the output folder: a second run refuses to start, naming the first;
* SIGKILL at random moments of a checkpointed run, then resume: bitwise the uninterrupted run.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lqmpc.cli import main
from lqmpc.exceptions import CheckpointError
from lqmpc.experiments import LinearConfig, load_checkpoint, run_learning
from lqmpc.experiments.lock import FolderLock
from lqmpc.experiments.serialize import from_data, to_data

FIELDS = ("states", "actions", "costs", "td_errors", "flags", "theta")


def _run(out: Path, steps: int, **kw):
    return run_learning(LinearConfig(steps=steps, seed=5), out, history_chunk=10,
                        checkpoint_every=15, figures=False, **kw)


def _flip(path: Path, at: int) -> None:
    data = bytearray(path.read_bytes())
    data[at % len(data)] ^= 0x01
    path.write_bytes(bytes(data))


def test_checkpoint_is_data_and_a_crafted_payload_runs_nothing(tmp_path):
    _run(tmp_path, 30)
    files = sorted(p.name for p in tmp_path.glob("checkpoint*"))
    assert len(files) == 2 and "checkpoint.json" in files
    assert any(f.startswith("checkpoint.") and f.endswith(".npz") for f in files)
    manifest = json.loads((tmp_path / "checkpoint.json").read_text())
    assert manifest["format"] == 3 and "state" in manifest
    # a pickle bomb dropped where an old checkpoint lived is not read, and runs nothing
    marker = tmp_path / "pwned"
    bomb = tmp_path / "checkpoint.pkl"
    import pickle

    class Bomb:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    bomb.write_bytes(pickle.dumps(Bomb()))
    with pytest.raises(CheckpointError, match="not an lqmpc checkpoint"):
        load_checkpoint(bomb)
    # a manifest naming a type outside the registry (e.g. os.system) is refused
    tree, arrays = to_data({"x": 1})
    with pytest.raises(CheckpointError, match="unknown type"):
        from_data({"__namedtuple__": "os.system", "fields": {}}, arrays)
    with pytest.raises(CheckpointError, match="unknown type"):
        from_data({"__theta__": "subprocess.Popen", "nx": 1, "nu": 1, "values": {},
                   "learnable": [], "masks": {}}, arrays)
    # a forged manifest (consistent hash, but a foreign type in the state) is refused too
    manifest.pop("manifest_sha256")
    manifest["state"]["agent"]["counters"] = {"__namedtuple__": "os.system", "fields": {}}
    import hashlib

    from lqmpc.experiments.checkpoint import _canonical  # the manifest's canonical form

    body = _canonical(manifest)
    forged = {"manifest_sha256": hashlib.sha256(body.encode()).hexdigest(), **manifest}
    (tmp_path / "checkpoint.json").write_text(json.dumps(forged))
    with pytest.raises(CheckpointError, match="unknown type"):
        _run(tmp_path, 60, resume=True)
    assert not marker.exists()


@pytest.mark.parametrize("target", ["manifest", "arrays", "chunk"])
def test_a_flipped_bit_is_found_at_resume_and_nothing_is_deleted(tmp_path, target):
    _run(tmp_path, 30)
    rng = random.Random(hash(target) % 1000)
    if target == "manifest":
        path = tmp_path / "checkpoint.json"
    elif target == "arrays":
        path = next(tmp_path.glob("checkpoint.*.npz"))
    else:
        path = sorted((tmp_path / "history").glob("chunk-*.npz"))[1]
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    for _ in range(3):  # three independent flips, each found
        at = rng.randrange(path.stat().st_size)
        _flip(path, at)
        with pytest.raises(CheckpointError):
            _run(tmp_path, 60, resume=True)
        _flip(path, at)  # undo
    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()
             and p.name != ".lqmpc.lock"}
    assert {p: b for p, b in before.items() if p.name != ".lqmpc.lock"} == after
    # an edited step count cannot delete history either (the manifest's hash refuses it)
    m = json.loads((tmp_path / "checkpoint.json").read_text())
    m["state"]["history"]["n_flushed"] = 10
    (tmp_path / "checkpoint.json").write_text(json.dumps(m))
    with pytest.raises(CheckpointError, match="corrupted or edited"):
        _run(tmp_path, 60, resume=True)
    assert len(list((tmp_path / "history").glob("chunk-*.npz"))) == 3


def test_resume_refuses_fewer_steps_than_the_checkpoint_holds(tmp_path):
    _run(tmp_path, 45)
    with pytest.raises(CheckpointError, match="holds 45 steps"):
        _run(tmp_path, 30, resume=True)
    rc = main(["reproduce", "linear", "--steps", "30", "--seed", "5", "--variants", "full",
               "--out", str(tmp_path / "cli"), "--no-progress", "--no-figures",
               "--checkpoint-every", "15"])
    assert rc == 0
    rc = main(["reproduce", "linear", "--steps", "15", "--seed", "5", "--variants", "full",
               "--out", str(tmp_path / "cli"), "--no-progress", "--no-figures",
               "--checkpoint-every", "15", "--resume"])
    assert rc == 2


def test_a_second_run_on_the_same_folder_refuses_to_start(tmp_path):
    with FolderLock(tmp_path):
        with FolderLock(tmp_path):  # the same process: nested runs share it
            pass
        script = (f"from lqmpc.experiments.lock import FolderLock\n"
                  f"FolderLock({str(tmp_path)!r}).acquire()\n")
        r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode != 0 and "LockError" in r.stderr
        assert f"process {os.getpid()}" in r.stderr
    # released: another process may take it now
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr


def test_two_cli_runs_on_one_folder_do_not_mix(tmp_path):
    args = [sys.executable, "-m", "lqmpc", "reproduce", "linear", "--steps", "3000",
            "--variants", "full", "--out", str(tmp_path), "--no-progress", "--no-figures",
            "--backend", "python"]  # the compiled default would finish before the second starts
    first = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    while not (tmp_path / "full" / "history").exists() and time.time() - t0 < 60:
        time.sleep(0.05)
    second = subprocess.run(args, capture_output=True, text=True, timeout=120)
    first.kill()
    first.wait()
    assert second.returncode == 2
    assert "in use by process" in second.stderr and "Traceback" not in second.stderr


def test_sigkill_at_random_moments_then_resume_is_bitwise_the_uninterrupted_run(tmp_path):
    """≥ 20 kills at random moments of a run with frequent checkpoints; the resumed run's
    history equals the uninterrupted one's bit for bit."""
    steps = 3000
    args = [sys.executable, "-m", "lqmpc", "reproduce", "linear", "--steps", str(steps),
            "--seed", "3", "--variants", "full", "--checkpoint-every", "40", "--no-progress",
            "--no-figures"]
    ref = tmp_path / "ref"
    subprocess.run([*args, "--out", str(ref)], check=True, capture_output=True, timeout=300)
    out = tmp_path / "killed"
    rng = random.Random(7)
    kills = 0
    for _ in range(80):
        resume = ["--resume"] if (out / "full" / "checkpoint.json").exists() else []
        proc = subprocess.Popen([*args, "--out", str(out), *resume],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(rng.uniform(0.5, 4.0))
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            kills += 1
        _, err = proc.communicate()
        if proc.returncode == 0 and kills >= 20:
            break
        assert proc.returncode in (0, -signal.SIGKILL), err.decode()
        if proc.returncode == 0:  # finished before a kill: start over, still need kills
            shutil.rmtree(out)
    assert kills >= 20
    if not (out / "full" / "history.npz").exists():
        subprocess.run([*args, "--out", str(out), "--resume"], check=True,
                       capture_output=True, timeout=300)
    a = np.load(ref / "full" / "history.npz")
    b = np.load(out / "full" / "history.npz")
    for k in FIELDS:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def _agents_with_every_state_type():
    """Agents whose state holds each rule, exploration and buffer state of the package."""
    from lqmpc.envs import PaperLinearSystem
    from lqmpc.examples import paper_linear_mpc
    from lqmpc.learning import (
        DPGActorCritic,
        QLearning,
        ReplayBuffer,
        UpdateStrategy,
        ornstein_uhlenbeck,
        rules,
        stepwise,
    )

    def q(rule, **kw):
        mpc, theta = paper_linear_mpc()
        return QLearning(PaperLinearSystem(), mpc, theta, rule, **kw)

    mpc, theta = paper_linear_mpc()
    return {
        "adam+trust_region+ou": q(rules.chain(rules.adam(1e-4), rules.trust_region(0.05)),
                                  exploration=ornstein_uhlenbeck(0.1)),
        "rmsprop+stepwise": q(rules.rmsprop(1e-5), exploration=stepwise(0.1, hold=3)),
        "prioritized replay (batch)": q(
            rules.sgd(1e-6), update_strategy=UpdateStrategy(10, "step"),
            replay=ReplayBuffer(50, prioritized=True, seed=3), replay_samples=2,
            replay_start=5, exploration=ornstein_uhlenbeck(0.1)),
        "dpg+adam": DPGActorCritic(PaperLinearSystem(), mpc, theta, rules.adam(1e-5),
                                   exploration=ornstein_uhlenbeck(0.05)),
    }


@pytest.mark.parametrize("name", ["adam+trust_region+ou", "rmsprop+stepwise",
                                  "prioritized replay (batch)", "dpg+adam"])
def test_resume_with_adaptive_rules_noise_and_replay_is_bitwise(tmp_path, name):
    """A run stopped at step 25 and resumed from its checkpoint equals the uninterrupted one."""
    from lqmpc.experiments import run_agent

    def fresh():
        agent = _agents_with_every_state_type()[name]
        agent.reset(seed=11)
        return agent

    whole = run_agent(fresh(), 50, tmp_path / "whole", checkpoint_every=25, chunk=5)
    run_agent(fresh(), 25, tmp_path / "split", checkpoint_every=25, chunk=5)
    split = run_agent(fresh(), 50, tmp_path / "split", checkpoint_every=25, chunk=5,
                      resume=True)
    assert split.resumed_from == 25
    for f in ("states", "actions", "costs", "td_errors", "theta"):
        a, b = getattr(whole.history, f), getattr(split.history, f)
        assert np.array_equal(a, b, equal_nan=True), f
