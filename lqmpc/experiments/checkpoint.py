"""Checkpoints of a learning run: data only, verified when read.

A checkpoint is two files in the run's folder:

* ``checkpoint.json`` — the manifest: the format version, the run's configuration (a
  resumed run must be the same run), the learning time, the agent's and the history's state
  as a JSON tree (:mod:`.serialize`; arrays are references), the name and SHA-256 of the
  array file, the SHA-256 of every history chunk the run has written
  (:class:`~.store.ChunkedHistory`), and the SHA-256 of the manifest itself;
* ``checkpoint.<hash>.npz`` — the arrays (``numpy.load(..., allow_pickle=False)``), named by
  its content, so that the manifest, written last and atomically, always names a complete
  array file: a run killed at any moment leaves the previous checkpoint or the new one.

Nothing in a checkpoint is executed or unpickled: the agent's state is rebuilt from plain
data and the registered state types only. A checkpoint that was corrupted or edited (a
flipped bit anywhere, in the manifest, the arrays or a history chunk) is refused with
:class:`~lqmpc.exceptions.CheckpointError` before anything is changed or deleted.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import CheckpointError
from ..learning import History
from .io import atomic_write_bytes, atomic_write_text, sha256_file
from .serialize import from_data, to_data
from .store import FIELDS, ChunkedHistory, HistoryReader

__all__ = ["FORMAT", "save_checkpoint", "load_checkpoint", "read_checkpoint",
           "restore_history", "history_from_arrays"]

#: Version of the checkpoint format (3: JSON manifest + npz, verified by SHA-256).
FORMAT = 3


def _canonical(manifest: Mapping[str, Any]) -> str:
    return json.dumps(manifest, sort_keys=True, separators=(",", ":"), allow_nan=True)


def save_checkpoint(path: Path | str, config: Mapping[str, Any], agent: Any,
                    history: History | ChunkedHistory, wall_time: float) -> None:
    """Write the run's configuration, the agent's state and the history to ``path``.

    Parameters
    ----------
    path : Path
        The manifest (``checkpoint.json``); the array file goes next to it.
    config : mapping
        The run's configuration (JSON-ready; an object with ``to_dict()`` is accepted).
    agent : Agent
        Its :meth:`~lqmpc.learning.Agent.state_dict` is stored (its plant must have a
        ``state_dict()``: the plants of :mod:`lqmpc.envs` and :mod:`lqmpc.evaporator` do).
    history : History or ChunkedHistory
        The recorder: a chunked one by its layout, tail and chunk hashes (the chunk files
        hold the rest), an in-memory one whole.
    wall_time : float
        Seconds of learning so far.

    Raises
    ------
    CheckpointError
        The state holds something that is not data (e.g. a plant without ``state_dict``).
    """
    path = Path(path)
    if hasattr(config, "to_dict"):
        config = config.to_dict()
    state = agent.state_dict()
    if "env_object" in state:
        raise CheckpointError(
            f"the environment {type(agent.env).__name__} has no state_dict()/"
            "load_state_dict(): a checkpoint stores the plant's state as data (never a "
            "pickle), so a resumable run needs a plant that provides both (see "
            "lqmpc.envs.PlantState)")
    if isinstance(history, ChunkedHistory):
        hstate = history.state()
        folder = Path(history.folder)
        try:
            hstate["folder"] = str(folder.resolve().relative_to(path.parent.resolve()))
        except ValueError:
            hstate["folder"] = str(folder.resolve())
        hist: dict[str, Any] = {"kind": "chunked", **hstate}
    else:
        hist = {"kind": "memory", "arrays": history.to_arrays()}
    tree, arrays = to_data({"agent": state, "history": hist})
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    npz = path.with_name(f"{path.stem}.{digest[:16]}.npz")
    if not npz.exists() or sha256_file(npz) != digest:
        atomic_write_bytes(npz, data)
    manifest = {"format": FORMAT, "config": dict(config), "wall_time": float(wall_time),
                "arrays": npz.name, "arrays_sha256": digest, "state": tree}
    body = _canonical(manifest)
    atomic_write_text(path, json.dumps(
        {"manifest_sha256": hashlib.sha256(body.encode()).hexdigest(), **manifest}))
    for old in path.parent.glob(f"{path.stem}.*.npz"):  # earlier checkpoints' arrays
        if old.name != npz.name:
            old.unlink(missing_ok=True)


def read_checkpoint(path: Path | str) -> dict[str, Any]:
    """Read and verify a checkpoint; return ``config``, ``wall_time``, ``agent``, ``history``.

    Raises
    ------
    CheckpointError
        Not an lqmpc checkpoint, another format, a failed hash (corrupted or edited), a
        missing array file, a state that does not decode.
    """
    path = Path(path)
    if path.suffix == ".pkl" or not path.suffix == ".json":
        raise CheckpointError(
            f"{path} is not an lqmpc checkpoint (checkpoint.json); pickled checkpoints of "
            "earlier versions are no longer read, because unpickling can run code")
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CheckpointError(f"{path} is not a readable lqmpc checkpoint ({exc})") from None
    if not isinstance(raw, dict) or "manifest_sha256" not in raw:
        raise CheckpointError(f"{path} is not an lqmpc checkpoint")
    claimed = raw.pop("manifest_sha256")
    if hashlib.sha256(_canonical(raw).encode()).hexdigest() != claimed:
        raise CheckpointError(f"{path} was corrupted or edited (its SHA-256 does not match)")
    if raw.get("format") != FORMAT:
        raise CheckpointError(f"{path} has format {raw.get('format')!r}; this lqmpc reads "
                              f"format {FORMAT}")
    npz = path.with_name(str(raw["arrays"]))
    if Path(raw["arrays"]).name != raw["arrays"] or not npz.exists():
        raise CheckpointError(f"{path} refers to a missing array file {raw['arrays']!r}")
    data = npz.read_bytes()
    if hashlib.sha256(data).hexdigest() != raw["arrays_sha256"]:
        raise CheckpointError(f"{npz} was corrupted (its SHA-256 does not match the manifest)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError) as exc:
        raise CheckpointError(f"{npz} cannot be read ({exc})") from None
    state = from_data(raw["state"], arrays)
    return {"format": FORMAT, "config": raw["config"], "wall_time": float(raw["wall_time"]),
            "agent": state["agent"], "history": state["history"]}


class _CheckpointHistory(Mapping):
    """The ``history`` arrays of a chunked checkpoint, read from its chunks on access."""

    def __init__(self, folder: Path, state: dict[str, Any]) -> None:
        self.state = state
        self._reader = HistoryReader(folder, n=int(state["n_flushed"]), tail=state["tail"])

    def __getitem__(self, key: str) -> np.ndarray:
        if key == "labels":
            return np.array(self._reader.labels)
        return self._reader.read(fields=(key,))[key]

    def __iter__(self):
        return iter((*FIELDS, "labels"))

    def __len__(self) -> int:
        return len(FIELDS) + 1


def _history_folder(path: Path, state: dict[str, Any]) -> Path:
    folder = Path(state["folder"])
    return folder if folder.is_absolute() else Path(path).parent / folder


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (verified, see :func:`read_checkpoint`).

    ``data["history"]`` maps the names of :meth:`~lqmpc.learning.History.to_arrays` to the
    recorded arrays; for a chunked history they are read from its chunk files on access.
    """
    data = read_checkpoint(path)
    hist = data["history"]
    if hist["kind"] == "chunked":
        data["history"] = _CheckpointHistory(_history_folder(Path(path), hist), hist)
    else:
        data["history"] = hist["arrays"]
    return data


def history_from_arrays(arr: Mapping[str, np.ndarray], capacity: int) -> History:
    """Rebuild an in-memory :class:`~lqmpc.learning.History` from ``History.to_arrays()``."""
    n = int(arr["costs"].size)
    labels = tuple(str(s) for s in arr["labels"])
    h = History(
        np.full((capacity, arr["states"].shape[1]), np.nan),
        np.full((capacity, arr["actions"].shape[1]), np.nan),
        np.full(capacity, np.nan), np.full(capacity, np.nan),
        np.zeros(capacity, dtype=np.uint8),
        np.full((capacity + 1, arr["theta"].shape[1]), np.nan), labels, n,
    )
    h.states[:n], h.actions[:n], h.costs[:n] = arr["states"], arr["actions"], arr["costs"]
    h.td_errors[:n], h.flags[:n] = arr["td_errors"], arr["flags"]
    h.theta[: n + 1] = arr["theta"]
    return h


def restore_history(path: Path | str, data: dict[str, Any], agent: Any,
                    folder: Path | None, chunk: int, capacity: int
                    ) -> History | ChunkedHistory:
    """Return the recorder of a checkpoint's run, ready to continue (chunked into ``folder``).

    A chunked history's chunks are verified against the checkpoint's hashes before any file
    is touched (:meth:`~.store.ChunkedHistory.restore`).
    """
    hist = data["history"]
    if hist["kind"] == "chunked":
        return ChunkedHistory.restore(_history_folder(Path(path), hist), hist)
    arr = hist["arrays"]  # a whole in-memory history: carry it over into chunks
    if folder is None:
        return history_from_arrays(arr, max(capacity, arr["costs"].size))
    history = ChunkedHistory(folder, agent.mpc.nx, agent.mpc.nu,
                             agent.theta.unflatten(arr["theta"][0]), chunk=chunk)
    history.extend_arrays({**arr, "theta": arr["theta"][1:]})
    return history
