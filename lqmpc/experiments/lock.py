"""An exclusive lock on an output folder, so that two runs never write into one.

:class:`FolderLock` holds an advisory ``flock`` on ``<folder>/.lqmpc.lock`` for the life of a
run and writes who holds it (process id, host, start time, command line) into the file; a
second run on the same folder refuses to start with :class:`~lqmpc.exceptions.LockError`
naming that process. The kernel releases the lock when the process ends, however it ends
(``SIGKILL`` included), so a killed run leaves no stale lock.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path
from types import TracebackType

from ..exceptions import LockError

__all__ = ["FolderLock", "LOCK_NAME"]

LOCK_NAME = ".lqmpc.lock"

try:  # pragma: no cover - the branch depends on the platform
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]


class FolderLock:
    """Exclusive lock on ``folder`` (a context manager; re-entrant in one process).

    Parameters
    ----------
    folder : path
        The output folder (created if missing).
    """

    _held: dict[str, int] = {}

    def __init__(self, folder: Path | str) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        """Take the lock, or raise :class:`LockError` naming the process that holds it."""
        key = os.path.realpath(self.path)
        if key in FolderLock._held:  # this process holds it already (a nested run)
            FolderLock._held[key] += 1
            self._key = key
            return self
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.read(fd, 4096).decode("utf-8", "replace").strip()
                os.close(fd)
                try:
                    who = json.loads(holder)
                    desc = (f"process {who.get('pid')} on {who.get('host')} (since "
                            f"{who.get('since')}: {who.get('command')})")
                except ValueError:
                    desc = "another process"
                raise LockError(
                    f"{self.folder} is in use by {desc}; wait for it to finish or choose "
                    "another --out"
                ) from None
        os.ftruncate(fd, 0)
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "since": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "command": " ".join(sys.argv)[:500]}
        os.write(fd, json.dumps(info).encode())
        os.fsync(fd)
        self._fd = fd
        self._key = key
        FolderLock._held[key] = 1
        return self

    def release(self) -> None:
        """Release the lock (the last release of a nested hold closes it)."""
        key = getattr(self, "_key", None)
        if key is None or key not in FolderLock._held:
            return
        FolderLock._held[key] -= 1
        if FolderLock._held[key] > 0:
            return
        del FolderLock._held[key]
        if self._fd is not None:
            if fcntl is not None:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()
