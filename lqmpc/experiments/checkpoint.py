"""Checkpoints of a learning run: the agent's state, the history's layout, the run's config.

A checkpoint holds the configuration of the run (a JSON-ready dict: a resumed run must be
the same run), :meth:`lqmpc.learning.Agent.state_dict` (plant and random streams included,
so the continued run matches an uninterrupted one bit for bit) and the recorded history: a
:class:`~.store.ChunkedHistory` only by its layout and unwritten tail (format 2; the chunk
files hold the rest, so a checkpoint costs the same at step 10⁵ as at step 10³), an
in-memory :class:`~lqmpc.learning.History` whole (format 1). Files are written atomically.
"""

from __future__ import annotations

import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import ParameterError
from ..learning import History
from .io import atomic_write_bytes
from .store import FIELDS, ChunkedHistory, HistoryReader

__all__ = ["save_checkpoint", "load_checkpoint", "read_checkpoint", "restore_history",
           "history_from_arrays"]


def save_checkpoint(path: Path | str, config: Mapping[str, Any], agent: Any,
                    history: History | ChunkedHistory, wall_time: float) -> None:
    """Write ``config``, the agent's state and the recorded history to ``path`` atomically.

    Parameters
    ----------
    path : Path
        The checkpoint file.
    config : mapping
        The run's configuration (JSON-ready); :func:`read_checkpoint` hands it back for the
        check that a resumed run is the same run. A config object with ``to_dict()`` is
        accepted too.
    agent : Agent
        Its :meth:`~lqmpc.learning.Agent.state_dict` is stored.
    history : History or ChunkedHistory
        The recorder of the run.
    wall_time : float
        Seconds of learning so far.
    """
    path = Path(path)
    if hasattr(config, "to_dict"):
        config = config.to_dict()
    if isinstance(history, ChunkedHistory):
        hstate = history.state()
        folder = Path(history.folder)
        try:
            hstate["folder"] = str(folder.resolve().relative_to(path.parent.resolve()))
        except ValueError:
            hstate["folder"] = str(folder.resolve())
        fmt, hist = 2, hstate
    else:
        fmt, hist = 1, history.to_arrays()
    blob = pickle.dumps({
        "format": fmt,
        "config": dict(config),
        "agent": agent.state_dict(),
        "history": hist,
        "wall_time": float(wall_time),
    })
    atomic_write_bytes(path, blob)


class _CheckpointHistory(Mapping):
    """The ``history`` arrays of a format-2 checkpoint, read from its chunks on access."""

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


def read_checkpoint(path: Path | str) -> dict[str, Any]:
    """Read the raw content of a checkpoint (see :func:`save_checkpoint`)."""
    with open(path, "rb") as fh:
        data = pickle.load(fh)
    if not isinstance(data, dict) or data.get("format") not in (1, 2):
        raise ParameterError(f"{path} is not an lqmpc checkpoint")
    return data


def _history_folder(path: Path, state: dict[str, Any]) -> Path:
    folder = Path(state["folder"])
    return folder if folder.is_absolute() else Path(path).parent / folder


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    ``data["history"]`` maps the names of :meth:`~lqmpc.learning.History.to_arrays` to the
    recorded arrays; for a chunked history they are read from its chunk files on access.
    """
    data = read_checkpoint(path)
    if data["format"] == 2:
        state = data["history"]
        data["history"] = _CheckpointHistory(_history_folder(Path(path), state), state)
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
    """Return the recorder of a checkpoint's run, ready to continue (chunked into ``folder``)."""
    if data["format"] == 2:
        state = data["history"]
        return ChunkedHistory.restore(_history_folder(Path(path), state), state)
    arr = data["history"]  # a whole in-memory history: carry it over into chunks
    if folder is None:
        return history_from_arrays(arr, max(capacity, arr["costs"].size))
    history = ChunkedHistory(folder, agent.mpc.nx, agent.mpc.nu,
                             agent.theta.unflatten(arr["theta"][0]), chunk=chunk)
    history.extend_arrays({**arr, "theta": arr["theta"][1:]})
    return history
