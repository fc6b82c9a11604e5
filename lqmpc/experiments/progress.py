"""Live progress of long runs: one bar over the steps of every run, wherever the runs execute.

A :class:`Progress` in the main process aggregates the steps of several runs (the variants
and seeds of a reproduction, the cells of a sweep) into **one** tqdm bar whose postfix shows
the latest stage cost ``L`` and TD error ``τ`` (chunk means, averaged over the runs), or —
with ``mode="lines"`` (``--no-progress``, or output that is not a terminal) — stays quiet and
prints one line per finished run.

Each run gets a :class:`RunReporter` from :meth:`Progress.add`: a small picklable callable
``reporter(done, total, cost=..., td=...)`` that :func:`~lqmpc.experiments.run_agent` calls
after every chunk of steps. In the process that owns the :class:`Progress` it updates the bar
directly; in a worker (joblib's loky processes, a Dask or Ray worker on the same machine) it
connects once to the owner's :class:`multiprocessing.connection.Listener` on the loopback
interface (authenticated with a random key) and sends its updates there. Updates are sent at
most every ``min_interval`` seconds; the last one (``done == total``) and the finished-run
line are acknowledged by the owner before the worker goes on, so when a run's result comes
back its steps are already counted. A worker that cannot reach the owner (a remote cluster)
runs without reporting.

Examples
--------
>>> from lqmpc.experiments.progress import Progress
>>> with Progress(mode="off") as progress:
...     report = progress.add("run-1", total=100)
...     report(50, 100, cost=0.1, td=0.01)
...     report(100, 100, cost=0.05, td=0.0)
...     report.finish("run-1: 100 steps")
>>> progress.done, progress.total, progress.lines
(100, 100, ['run-1: 100 steps'])
"""

from __future__ import annotations

import math
import os
import secrets
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Client, Connection, Listener
from typing import IO, Any, NamedTuple

__all__ = ["MODES", "StepReporter", "RunReporter", "Progress", "ProgressEvent", "resolve_mode",
           "progress_scope"]

#: Ways of showing progress: a bar on a terminal else lines (``auto``), always a bar, one
#: line per finished run, nothing.
MODES = ("auto", "bar", "lines", "off")

#: Owners alive in this process, by listener address (the direct path of a reporter).
_OWNERS: dict[tuple[str, int], Progress] = {}
#: This process's connection to an owner: ``(address, connection)``; one at a time.
_CONN: list[Any] = [None, None]
_CONN_LOCK = threading.Lock()


def resolve_mode(progress: bool | str | None, stream: IO[str] | None = None) -> str:
    """Return the mode of ``progress``: ``True`` is ``"auto"``, ``False``/None ``"off"``.

    ``"auto"`` becomes ``"bar"`` when ``stream`` (default ``sys.stderr``) is a terminal and
    ``"lines"`` otherwise.

    Raises
    ------
    ValueError
        ``progress`` is a string that is not one of :data:`MODES`.
    """
    if progress is True:
        progress = "auto"
    elif progress is False or progress is None:
        progress = "off"
    if progress not in MODES:
        raise ValueError(f"progress must be a bool or one of {MODES}; got {progress!r}")
    if progress == "auto":
        stream = sys.stderr if stream is None else stream
        isatty = getattr(stream, "isatty", None)
        return "bar" if callable(isatty) and isatty() else "lines"
    return str(progress)


class StepReporter:
    """Base of the progress callbacks that also take the runner's statistics.

    :func:`~lqmpc.experiments.run_agent` calls an instance once before the first step (with
    the steps already recorded, for a resumed run) and after every chunk of steps as
    ``reporter(done, total, cost=mean stage cost, td=mean TD error)`` over the chunk (NaN
    where there was none); a plain callable gets only ``(done, total)``.
    """

    def __call__(self, done: int, total: int, **stats: float) -> None:
        """Report ``done`` of ``total`` steps and the latest statistics."""
        raise NotImplementedError

    def finish(self, line: str) -> None:
        """Report that the run finished, with a one-line summary."""
        del line


class ProgressEvent(NamedTuple):
    """One message received by a :class:`Progress` (kept in ``Progress.events``).

    Attributes
    ----------
    time : float
        ``time.perf_counter()`` of the owner when it was handled.
    pid : int
        Process that sent it.
    kind : str
        ``"update"`` or ``"finish"``.
    run : str
        The run's name.
    done : int
        Steps done (``-1`` for ``"finish"``).
    """

    time: float
    pid: int
    kind: str
    run: str
    done: int


def _connect(address: tuple[str, int], authkey: bytes) -> Connection:
    with _CONN_LOCK:
        if _CONN[0] != address:
            if _CONN[1] is not None:
                try:
                    _CONN[1].close()
                except OSError:  # pragma: no cover - already closed
                    pass
            _CONN[:] = [None, None]
            conn = Client(address, authkey=authkey)
            _CONN[:] = [address, conn]
        return _CONN[1]


class RunReporter(StepReporter):
    """The reporter of one run of a :class:`Progress` (picklable; see the module docstring).

    Parameters
    ----------
    address : tuple of (str, int)
        The owner's listener.
    authkey : bytes
        Its key.
    run : str
        The run's name.
    min_interval : float
        Least seconds between two updates sent (the last one is always sent).
    """

    def __init__(self, address: tuple[str, int], authkey: bytes, run: str,
                 min_interval: float = 0.2) -> None:
        self.address = address
        self.authkey = authkey
        self.run = run
        self.min_interval = float(min_interval)
        self._owner_pid = os.getpid()
        self._last = -math.inf
        self._broken = False

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_last"] = -math.inf
        state["_broken"] = False
        return state

    def _owner(self) -> Progress | None:
        if os.getpid() == self._owner_pid:
            return _OWNERS.get(self.address)
        return None

    def _send(self, msg: tuple, wait: bool) -> None:
        owner = self._owner()
        if owner is not None:
            owner._handle(msg)
            return
        if self._broken:
            return
        try:
            conn = _connect(self.address, self.authkey)
            with _CONN_LOCK:
                conn.send((*msg, wait))
                if wait:
                    conn.recv()
        except (OSError, EOFError, ValueError) as exc:  # the owner is not reachable
            del exc
            self._broken = True
            with _CONN_LOCK:
                _CONN[:] = [None, None]

    def __call__(self, done: int, total: int, **stats: float) -> None:
        """Send ``done``/``total`` and the statistics (throttled; the last one waits)."""
        now = time.monotonic()
        final = done >= total
        if not final and now - self._last < self.min_interval:
            return
        self._last = now
        clean = {k: float(v) for k, v in stats.items()}
        self._send(("update", os.getpid(), self.run, int(done), int(total), clean), final)

    def finish(self, line: str) -> None:
        """Send the run's summary line and wait until the owner has shown it."""
        self._send(("finish", os.getpid(), self.run, str(line)), True)


class Progress:
    """One progress display for the steps of several runs (see the module docstring).

    Parameters
    ----------
    mode : bool or str
        One of :data:`MODES` (``True``: ``"auto"``, ``False``: ``"off"``).
    desc : str
        Label of the bar.
    stream : file, optional
        Where the bar and the lines go (default ``sys.stderr``).
    min_interval : float
        Least seconds between two updates a reporter sends.
    on_event : callable, optional
        ``on_event(progress, event)`` after every message (under the display's lock).

    Attributes
    ----------
    mode : str
        The resolved mode (``"bar"``, ``"lines"`` or ``"off"``).
    events : list of ProgressEvent
        Every message handled, in order.
    lines : list of str
        The summary lines of the finished runs, in the order they finished.
    """

    def __init__(self, *, mode: bool | str = "auto", desc: str = "steps",
                 stream: IO[str] | None = None, min_interval: float = 0.2,
                 on_event: Callable[[Progress, ProgressEvent], None] | None = None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.mode = resolve_mode(mode, self.stream)
        self.desc = desc
        self.min_interval = float(min_interval)
        self.on_event = on_event
        self.events: list[ProgressEvent] = []
        self.lines: list[str] = []
        self._done: dict[str, int] = {}
        self._total: dict[str, int] = {}
        self._stats: dict[str, dict[str, float]] = {}
        self._finished: set[str] = set()
        self._lock = threading.RLock()
        self._bar: Any = None
        self._listener: Listener | None = None
        self._threads: list[threading.Thread] = []
        self._closing = False
        self._authkey = secrets.token_bytes(16)
        self.address: tuple[str, int] | None = None

    # ------------------------------------------------------------------ setup
    def __enter__(self) -> Progress:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> Progress:
        """Open the listener (idempotent) and, in bar mode, the bar."""
        if self._listener is not None:
            return self
        self._listener = Listener(("127.0.0.1", 0), authkey=self._authkey)
        self.address = self._listener.address
        _OWNERS[self.address] = self
        t = threading.Thread(target=self._accept, name="lqmpc-progress", daemon=True)
        t.start()
        self._threads.append(t)
        if self.mode == "bar":
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.total, initial=self.done, desc=self.desc, unit="step",
                             file=self.stream, smoothing=0.1, mininterval=0.5,
                             dynamic_ncols=True)
        return self

    def close(self) -> None:
        """Close the bar and the listener; later messages are ignored."""
        with self._lock:
            if self._closing:
                return
            self._closing = True
            if self._bar is not None:
                self._bar.n = self.done
                self._bar.refresh()
                self._bar.close()
        if self._listener is not None:
            _OWNERS.pop(self.address, None)
            try:  # wake the accept loop
                Client(self.address, authkey=self._authkey).close()
            except OSError:  # pragma: no cover - listener already gone
                pass
            self._threads[0].join(timeout=5)
            self._listener.close()

    def add(self, run: str, total: int, done: int = 0) -> RunReporter:
        """Register a run of ``total`` steps (``done`` already taken) and return its reporter."""
        if self._listener is None:
            self.start()
        with self._lock:
            if run in self._total:
                raise ValueError(f"run {run!r} is registered twice")
            self._total[run] = int(total)
            self._done[run] = min(int(done), int(total))
            if self._bar is not None:
                self._bar.total = self.total
                self._bar.n = self.done
                self._bar.refresh()
        return RunReporter(self.address, self._authkey, run, self.min_interval)

    # ------------------------------------------------------------------ state
    @property
    def done(self) -> int:
        """Steps done over every run."""
        return sum(self._done.values())

    @property
    def total(self) -> int:
        """Steps of every run."""
        return sum(self._total.values())

    def run_done(self, run: str) -> int:
        """Return the steps done by ``run``."""
        return self._done[run]

    def postfix(self) -> str:
        """Return the bar's postfix: the mean of the runs' latest ``L`` and ``τ``, runs finished."""
        parts = []
        for key, label in (("cost", "L"), ("td", "τ")):
            vals = [s[key] for s in self._stats.values() if math.isfinite(s.get(key, math.nan))]
            if vals:
                parts.append(f"{label}={sum(vals) / len(vals):.4g}")
        parts.append(f"runs {len(self._finished)}/{len(self._total)}")
        return " ".join(parts)

    # ------------------------------------------------------------------ messages
    def _accept(self) -> None:
        assert self._listener is not None
        while True:
            try:
                conn = self._listener.accept()
            except (OSError, EOFError):
                return
            except Exception:  # noqa: BLE001 - a bad handshake must not stop the loop
                if self._closing:
                    return
                continue
            if self._closing:
                conn.close()
                return
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True,
                                 name="lqmpc-progress-conn")
            t.start()
            self._threads.append(t)

    def _serve(self, conn: Connection) -> None:
        with conn:
            while True:
                try:
                    msg = conn.recv()
                except (OSError, EOFError):
                    return
                *body, wait = msg
                self._handle(tuple(body))
                if wait:
                    try:
                        conn.send(True)
                    except OSError:
                        return

    def _handle(self, msg: tuple) -> None:
        kind, pid, run = msg[0], msg[1], msg[2]
        with self._lock:
            if self._closing:
                return
            if kind == "update":
                done, total, stats = msg[3], msg[4], msg[5]
                if run not in self._total:
                    self._total[run] = total
                self._done[run] = min(done, self._total[run])
                if stats:
                    self._stats[run] = stats
                event = ProgressEvent(time.perf_counter(), pid, kind, run, done)
            else:
                line = msg[3]
                self._finished.add(run)
                self.lines.append(line)
                event = ProgressEvent(time.perf_counter(), pid, kind, run, -1)
                if self.mode == "bar":
                    self._bar.write(line, file=self.stream)
                elif self.mode == "lines":
                    print(line, file=self.stream, flush=True)
            self.events.append(event)
            if self._bar is not None:
                self._bar.set_postfix_str(self.postfix(), refresh=False)
                delta = self.done - self._bar.n
                if delta:
                    self._bar.update(delta)
                elif kind == "finish":
                    self._bar.refresh()
            if self.on_event is not None:
                self.on_event(self, event)


def progress_scope(progress: bool | str | Progress | None, desc: str = "steps"):
    """Return ``(progress, context)`` for a preset's ``progress`` argument.

    The given :class:`Progress` (the caller closes it), or a new one for ``progress`` (a mode
    of :func:`resolve_mode`) that ``context`` opens and closes.

    The presets use it as ``prog, ctx = progress_scope(progress); with ctx: ...``.
    """
    import contextlib

    if isinstance(progress, Progress):
        return progress, contextlib.nullcontext(progress)
    prog = Progress(mode=progress if progress is not None else "off", desc=desc)
    return prog, prog
