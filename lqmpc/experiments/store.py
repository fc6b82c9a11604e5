"""A learning run's history on disk, in chunks: constant memory however long the run.

:class:`ChunkedHistory` is a drop-in recorder for the agents' ``run`` (the same ``n``,
``reserve`` and ``record`` as :class:`lqmpc.learning.History`) that keeps only one chunk of
steps in memory and writes every full chunk to its own file; :class:`HistoryReader` reads
the chunks back (windows, single columns, subsampled arrays for figures) and streams them
into one ``history.npz``. Layout of a history folder::

    history/
      meta.json                 labels, nx, nu, chunk size and θ_0 (JSON floats: exact)
      chunk-0000000000.npz      steps [0, 1000): states, actions, costs, td_errors, flags
      chunk-0000001000.npz      and theta (the θ *after* each step)
      ...

A chunk is written to a temporary file, synced and renamed, so a killed run leaves only
complete chunks. A checkpoint stores :meth:`ChunkedHistory.state` — the number of steps in
the chunk files plus the unwritten tail (at most one chunk) — and
:meth:`ChunkedHistory.restore` removes the chunks written after it, so a resumed run
continues bit for bit. Chunks may be shorter than the chunk size (the last one of a run, or
one cut by a resume); readers use the steps each file holds.

Examples
--------
>>> import tempfile
>>> from lqmpc.experiments import LinearConfig, build_agent
>>> from lqmpc.experiments.store import ChunkedHistory
>>> agent = build_agent(LinearConfig(steps=30))
>>> folder = tempfile.mkdtemp()
>>> hist = ChunkedHistory(folder, agent.mpc.nx, agent.mpc.nu, agent.theta, chunk=8)
>>> _ = agent.run(30, history=hist)
>>> reader = hist.close()
>>> reader.n, reader.n_chunks, reader.costs.shape, reader.theta.shape
(30, 4, (30,), (31, 16))
"""

from __future__ import annotations

import json
import math
import os
import re
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..core.params import ParamSet as Theta
from ..exceptions import CheckpointError, ParameterError
from ..learning import History, StepRecord
from .io import ZLIB_LEVEL, atomic_savez, atomic_write_text, sha256_file

__all__ = ["ChunkedHistory", "HistoryReader", "FIELDS", "DEFAULT_CHUNK"]

#: Per-step arrays of a history (``theta`` has one row more: θ before step 0).
FIELDS = ("states", "actions", "costs", "td_errors", "flags", "theta")
#: Steps per chunk file by default (≈ 180 kB per chunk on the paper example).
DEFAULT_CHUNK = 1000
_CHUNK_RE = re.compile(r"^chunk-(\d{10})\.npz$")
META = "meta.json"

Array = NDArray[np.float64]


def _chunk_name(start: int) -> str:
    return f"chunk-{start:010d}.npz"


def _list_chunks(folder: Path) -> list[int]:
    starts = []
    for p in folder.iterdir() if folder.is_dir() else ():
        m = _CHUNK_RE.match(p.name)
        if m:
            starts.append(int(m.group(1)))
    return sorted(starts)


class ChunkedHistory:
    """Record a run into ``folder`` in chunks of ``chunk`` steps (see the module docstring).

    Parameters
    ----------
    folder : path
        History folder; created, and emptied of earlier chunks (a fresh run).
    nx, nu : int
        State and input dimensions.
    theta : Theta
        The initial θ: its learnable labels and flat values (``theta[0]``).
    chunk : int
        Steps per chunk file; also the most steps held in memory.

    Attributes
    ----------
    n : int
        Steps recorded (on disk and in the buffer).
    n_flushed : int
        Steps in chunk files.
    """

    def __init__(self, folder: Path | str, nx: int, nu: int, theta: Theta, *,
                 chunk: int = DEFAULT_CHUNK) -> None:
        self._setup(Path(folder), nx, nu, tuple(theta.labels()), theta.flatten(), chunk)
        self.folder.mkdir(parents=True, exist_ok=True)
        for start in _list_chunks(self.folder):
            (self.folder / _chunk_name(start)).unlink()
        atomic_write_text(self.folder / META, json.dumps(self._meta(), indent=1) + "\n")

    def _setup(self, folder: Path, nx: int, nu: int, labels: tuple[str, ...],
               theta0: Array, chunk: int) -> None:
        if int(chunk) != chunk or chunk < 1:
            raise ParameterError(f"chunk must be a positive integer; got {chunk!r}")
        self.folder = folder
        self.nx, self.nu, self.chunk = int(nx), int(nu), int(chunk)
        self.labels = labels
        self.theta0 = np.array(theta0, dtype=float)
        c, nt = self.chunk, self.theta0.size
        self._states = np.full((c, self.nx), np.nan)
        self._actions = np.full((c, self.nu), np.nan)
        self._costs = np.full(c, np.nan)
        self._td = np.full(c, np.nan)
        self._flags = np.zeros(c, dtype=np.uint8)
        self._theta = np.full((c, nt), np.nan)
        self._fill = 0
        self.n_flushed = 0
        self._last_theta = self.theta0.copy()
        #: SHA-256 of every chunk file written, by its first step
        self.chunk_sha256: dict[int, str] = {}

    def _meta(self) -> dict[str, Any]:
        return {"format": 1, "labels": list(self.labels), "nx": self.nx, "nu": self.nu,
                "chunk": self.chunk, "theta0": self.theta0.tolist()}

    # ------------------------------------------------------------------ recording
    @property
    def n(self) -> int:
        """Steps recorded."""
        return self.n_flushed + self._fill

    def reserve(self, steps: int) -> None:
        """Nothing to do: full chunks go to disk (the agents' ``run`` calls it)."""
        del steps

    def record(self, rec: StepRecord, theta_after: Array) -> None:
        """Store one step and the θ after it; write the chunk when it is full."""
        k = self._fill
        self._states[k] = rec.state
        self._actions[k] = rec.action
        self._costs[k] = rec.cost
        self._td[k] = rec.td_error
        self._flags[k] = rec.flags
        self._theta[k] = theta_after
        self._fill = k + 1
        if self._fill == self.chunk:
            self.flush()

    def _tail(self) -> dict[str, np.ndarray]:
        f = self._fill
        return {"states": self._states[:f].copy(), "actions": self._actions[:f].copy(),
                "costs": self._costs[:f].copy(), "td_errors": self._td[:f].copy(),
                "flags": self._flags[:f].copy(), "theta": self._theta[:f].copy()}

    def flush(self) -> None:
        """Write the buffered steps (if any) as one chunk file."""
        if self._fill == 0:
            return
        path = self.folder / _chunk_name(self.n_flushed)
        atomic_savez(path, self._tail())
        self.chunk_sha256[self.n_flushed] = sha256_file(path)
        self._last_theta = self._theta[self._fill - 1].copy()
        self.n_flushed += self._fill
        self._fill = 0

    def extend(self, states: Array, actions: Array, costs: Array, td_errors: Array,
               flags: NDArray[np.uint8], theta_after: Array) -> None:
        """Store a block of steps at once (row ``i`` of each array is one step).

        Same signature and result as :meth:`lqmpc.learning.History.extend` (and as
        :meth:`record` called for every row): block copies into the buffer, a chunk file
        whenever it fills. The compiled backend records its blocks this way.
        """
        m = int(np.asarray(costs).shape[0])
        i = 0
        while i < m:
            k = self._fill
            j = min(m, i + self.chunk - k)  # rows i..j fill the buffer from row k
            e = k + j - i
            self._states[k:e] = states[i:j]
            self._actions[k:e] = actions[i:j]
            self._costs[k:e] = costs[i:j]
            self._td[k:e] = td_errors[i:j]
            self._flags[k:e] = flags[i:j]
            self._theta[k:e] = theta_after[i:j]
            self._fill = e
            i = j
            if self._fill == self.chunk:
                self.flush()

    def extend_arrays(self, arrays: Mapping[str, np.ndarray]) -> None:
        """:meth:`extend` from a mapping with the keys of :data:`FIELDS`.

        ``theta`` holds the θ after each step (one row per step).
        """
        self.extend(*(np.asarray(arrays[k]) for k in FIELDS))

    @property
    def current_theta(self) -> Array:
        """The last recorded θ (``theta[n]``)."""
        return self._theta[self._fill - 1].copy() if self._fill else self._last_theta.copy()

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, Any]:
        """Return what a checkpoint needs: steps on disk, the unwritten tail, the layout."""
        return {"kind": "chunked", "n": self.n, "n_flushed": self.n_flushed,
                "tail": self._tail(), "last_theta": self._last_theta.copy(),
                "chunk_sha256": {str(k): v for k, v in sorted(self.chunk_sha256.items())},
                **self._meta()}

    @classmethod
    def restore(cls, folder: Path | str, state: Mapping[str, Any]) -> ChunkedHistory:
        """Continue a history from :meth:`state`; chunks written after it are removed.

        Every chunk the state counts is checked against its SHA-256 first; a missing,
        extra or altered chunk raises :class:`~lqmpc.exceptions.CheckpointError` before any
        file is removed.
        """
        self = cls.__new__(cls)
        self._setup(Path(folder), state["nx"], state["nu"], tuple(state["labels"]),
                    np.asarray(state["theta0"], dtype=float), state["chunk"])
        n_flushed = int(state["n_flushed"])
        hashes = {int(k): str(v) for k, v in dict(state.get("chunk_sha256", {})).items()}
        starts = _list_chunks(self.folder)
        kept = [s for s in starts if s < n_flushed]
        if sorted(hashes) != kept:
            raise CheckpointError(
                f"{self.folder} holds the chunks {kept} before step {n_flushed}; the "
                f"checkpoint recorded {sorted(hashes)} (the history folder was changed)")
        for start in kept:
            if sha256_file(self.folder / _chunk_name(start)) != hashes[start]:
                raise CheckpointError(
                    f"{self.folder / _chunk_name(start)} was corrupted (its SHA-256 does "
                    "not match the checkpoint)")
        for start in starts:
            if start >= n_flushed:
                (self.folder / _chunk_name(start)).unlink()
        self.chunk_sha256 = hashes
        reader = HistoryReader(self.folder, n=n_flushed)
        if reader.n != n_flushed:
            raise ParameterError(
                f"{self.folder} holds {reader.n} steps in chunks; the checkpoint expects "
                f"{n_flushed}"
            )
        self.n_flushed = n_flushed
        self._last_theta = np.array(state["last_theta"], dtype=float)
        self.extend_arrays(state["tail"])
        if self.n != int(state["n"]):  # pragma: no cover - defensive
            raise ParameterError("checkpoint tail does not match its step count")
        return self

    def close(self) -> HistoryReader:
        """Flush the buffer and return a reader of the whole history."""
        self.flush()
        return HistoryReader(self.folder, n=self.n)

    def reader(self, *, tail: bool = True) -> HistoryReader:
        """Return a reader of the steps so far (the unwritten tail included unless False)."""
        return HistoryReader(self.folder, n=self.n_flushed,
                             tail=self.state()["tail"] if tail and self._fill else None)


class HistoryReader:
    """Read a chunked history folder (constant memory unless whole columns are asked for).

    The properties ``states``, ``actions``, ``costs``, ``td_errors``, ``flags`` and
    ``theta`` load one whole column each (``theta[k]``: θ before step ``k``), like the
    attributes of :class:`lqmpc.learning.History`; :meth:`read` loads a window,
    :meth:`to_arrays` everything or a subsample, :meth:`export_npz` streams the chunks into
    one ``.npz`` without holding it in memory.

    Parameters
    ----------
    folder : path
        History folder written by :class:`ChunkedHistory`.
    n : int, optional
        Read only the first ``n`` steps (default: all chunk files, which must be contiguous).
    tail : dict of arrays, optional
        Steps after the chunk files that are not on disk yet (a checkpoint's tail).
    """

    def __init__(self, folder: Path | str, *, n: int | None = None,
                 tail: Mapping[str, np.ndarray] | None = None) -> None:
        self.folder = Path(folder)
        meta_path = self.folder / META
        if not meta_path.exists():
            raise ParameterError(f"{self.folder} is not a chunked history (no {META})")
        meta = json.loads(meta_path.read_text())
        self.labels: tuple[str, ...] = tuple(meta["labels"])
        self.nx, self.nu, self.chunk = int(meta["nx"]), int(meta["nu"]), int(meta["chunk"])
        self.theta0 = np.asarray(meta["theta0"], dtype=float)
        self._chunks: list[tuple[int, int]] = []  # (start, stop)
        pos = 0
        for start in _list_chunks(self.folder):
            if n is not None and start >= n:
                break
            if start != pos:
                raise ParameterError(
                    f"{self.folder}: chunk {_chunk_name(start)} follows step {pos}; the "
                    "history is not contiguous"
                )
            with np.load(self.folder / _chunk_name(start)) as z:
                length = int(z["costs"].shape[0])
            self._chunks.append((start, start + length))
            pos = start + length
        if n is not None and pos < n:
            raise ParameterError(f"{self.folder} holds {pos} steps; {n} were expected")
        if n is not None and pos > n:
            raise ParameterError(f"{self.folder}: a chunk straddles step {n}")
        self._tail = None
        if tail is not None and np.asarray(tail["costs"]).size:
            self._tail = {k: np.asarray(v) for k, v in tail.items()}
            self._chunks.append((pos, pos + self._tail["costs"].size))
            pos += self._tail["costs"].size
        self.n = pos

    # ------------------------------------------------------------------ access
    @property
    def n_chunks(self) -> int:
        """Number of chunk files read (the tail not counted)."""
        return len(self._chunks) - (self._tail is not None)

    def _load(self, i: int, fields: tuple[str, ...] = FIELDS) -> dict[str, np.ndarray]:
        if self._tail is not None and i == len(self._chunks) - 1:
            return self._tail
        with np.load(self.folder / _chunk_name(self._chunks[i][0])) as z:
            return {k: z[k] for k in fields}  # only these members are decompressed

    def iter_chunks(self, fields: tuple[str, ...] = FIELDS,
                    ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """Yield ``(start, arrays)`` per chunk (``theta``: the θ after each step)."""
        for i, (start, _) in enumerate(self._chunks):
            data = self._load(i, fields)
            yield start, {k: data[k] for k in fields}

    def read(self, start: int = 0, stop: int | None = None,
             fields: tuple[str, ...] = FIELDS) -> dict[str, np.ndarray]:
        """Read steps ``[start, stop)`` of ``fields``.

        ``theta`` gets rows ``start..stop``: the θ before each step and the θ after the last.
        """
        stop = self.n if stop is None else int(stop)
        if not 0 <= start <= stop <= self.n:
            raise ParameterError(f"window [{start}, {stop}) outside the {self.n} steps")
        parts: dict[str, list[np.ndarray]] = {k: [] for k in fields}
        want_theta = "theta" in fields
        if want_theta and start == 0:
            parts["theta"].append(self.theta0[None])
        # row j of a chunk starting at a is step a + j; its θ row is θ after it (theta[a+j+1])
        t_lo = max(start - 1, 0)
        for i, (a, b) in enumerate(self._chunks):
            lo = min(start, t_lo) if want_theta else start
            if max(a, lo) >= min(b, stop):
                continue
            data = self._load(i, fields)
            for k in fields:
                lo_k = t_lo if k == "theta" else start
                i0, i1 = max(a, lo_k), min(b, stop)
                if i0 < i1:
                    parts[k].append(data[k][i0 - a : i1 - a])
        return {k: np.concatenate(parts[k]) if parts[k] else self._empty(k) for k in fields}

    def _empty(self, k: str) -> np.ndarray:
        shape = {"states": (0, self.nx), "actions": (0, self.nu), "theta": (0, self.theta0.size)}
        return np.zeros(shape.get(k, (0,)), dtype=np.uint8 if k == "flags" else float)

    def window(self, start: int, stop: int) -> History:
        """Return steps ``[start, stop)`` as an in-memory :class:`~lqmpc.learning.History`.

        Its row 0 is step ``start``.
        """
        d = self.read(start, stop)
        return History(d["states"], d["actions"], d["costs"], d["td_errors"], d["flags"],
                       d["theta"], self.labels, stop - start)

    def theta_at(self, k: int) -> Array:
        """θ before step ``k`` (``k = n``: the final θ)."""
        if k == 0:
            return self.theta0.copy()
        return self.read(k - 1, k, ("theta",))["theta"][-1].copy()

    def cost_sum(self) -> float:
        """Sum of the stage costs, exactly rounded (``math.fsum``; independent of chunking)."""
        return math.fsum(x for _, d in self.iter_chunks(("costs",)) for x in d["costs"].tolist())

    states = property(lambda self: self.read(fields=("states",))["states"],
                      doc="All states (loads the column).")
    actions = property(lambda self: self.read(fields=("actions",))["actions"],
                       doc="All applied actions (loads the column).")
    costs = property(lambda self: self.read(fields=("costs",))["costs"],
                     doc="All stage costs (loads the column).")
    td_errors = property(lambda self: self.read(fields=("td_errors",))["td_errors"],
                         doc="All TD errors (loads the column).")
    flags = property(lambda self: self.read(fields=("flags",))["flags"],
                     doc="All step flags (loads the column).")
    theta = property(lambda self: self.read(fields=("theta",))["theta"],
                     doc="θ trajectory, ``n + 1`` rows (loads the column).")

    def trimmed(self) -> History:
        """Return the whole history in memory."""
        return self.window(0, self.n)

    def to_arrays(self, *, max_points: int | None = None) -> dict[str, np.ndarray]:
        """Arrays as :meth:`lqmpc.learning.History.to_arrays`, or every ``s``-th step.

        With ``max_points`` and more steps than that, steps ``0, s, 2s, …`` are kept
        (``s = ceil(n / max_points)``) and the result also holds ``steps`` (their indices)
        and ``theta_steps`` (the rows of ``theta``, the final θ included), for figures.
        """
        if max_points is None or self.n <= max_points:
            d = self.read()
            d["labels"] = np.array(self.labels)
            return d
        s = math.ceil(self.n / max_points)
        parts: dict[str, list[np.ndarray]] = {k: [] for k in FIELDS}
        for start, data in self.iter_chunks():
            off = (-start) % s
            for k in FIELDS:
                parts[k].append(data[k][off::s])
        steps = np.arange(0, self.n, s)
        out = {k: np.concatenate(v) for k, v in parts.items() if k != "theta"}
        # theta rows of the chunks are θ after step k, i.e. row k + 1; keep rows 0, s, 2s, …
        theta_rows = [self.theta0[None]]
        for start, data in self.iter_chunks(("theta",)):
            off = (s - 1 - start) % s  # step index j with (j + 1) % s == 0
            theta_rows.append(data["theta"][off::s])
        theta = np.concatenate(theta_rows)
        theta_steps = np.arange(0, theta.shape[0]) * s
        if theta_steps[-1] != self.n:
            theta = np.concatenate([theta, self.theta_at(self.n)[None]])
            theta_steps = np.append(theta_steps, self.n)
        out.update(theta=theta, steps=steps, theta_steps=theta_steps,
                   labels=np.array(self.labels))
        return out

    def export_npz(self, path: Path | str) -> Path:
        """Write ``history.npz`` with the keys of :meth:`lqmpc.learning.History.to_arrays`.

        Streamed chunk by chunk (constant memory), to a temporary file that is then renamed.
        """
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        rows = {k: self.n for k in FIELDS}
        rows["theta"] = self.n + 1
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED,
                             compresslevel=ZLIB_LEVEL, allowZip64=True) as zf:
            for k in FIELDS:
                sample = self._empty(k)
                shape = (rows[k], *sample.shape[1:])
                header = {"descr": np.lib.format.dtype_to_descr(sample.dtype),
                          "fortran_order": False, "shape": shape}
                with zf.open(k + ".npy", "w", force_zip64=True) as fh:
                    np.lib.format.write_array_header_2_0(fh, header)
                    if k == "theta":
                        fh.write(np.ascontiguousarray(self.theta0[None]).tobytes())
                    for _, data in self.iter_chunks((k,)):
                        fh.write(np.ascontiguousarray(data[k], dtype=sample.dtype).tobytes())
            labels = np.array(self.labels)
            with zf.open("labels.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, labels, allow_pickle=False)
        os.replace(tmp, path)
        return path
