"""Atomic files and JSON: the one place the experiments write to disk.

Every file is written to a temporary name in the same folder, flushed to disk and renamed,
so a killed run leaves either the old or the new file, never half of one.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_savez", "write_json",
           "json_default", "json_ready", "sha256_file"]

#: zlib level of the chunk files and of ``history.npz``: float data compresses by ≈ 0.71 at
#: level 1 and 0.707 at level 6, which takes 1.7× longer.
ZLIB_LEVEL = 1


def _commit(tmp: Path, path: Path) -> None:
    os.replace(tmp, path)


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    _commit(tmp, path)


def atomic_write_text(path: Path | str, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_savez(path: Path | str, arrays: Mapping[str, np.ndarray]) -> None:
    """Write a compressed ``.npz`` (``np.load`` reads it; no pickles) atomically.

    At zlib level ``ZLIB_LEVEL``: the ratio of level 6 (a 1000-step chunk of the paper
    preset: 170 → 116 kB) at about half the time.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED,
                             compresslevel=ZLIB_LEVEL) as zf:
            for k, v in arrays.items():
                with zf.open(k + ".npy", "w") as member:
                    np.lib.format.write_array(member, np.asanyarray(v), allow_pickle=False)
        fh.flush()
        os.fsync(fh.fileno())
    _commit(tmp, path)


def sha256_file(path: Path | str) -> str:
    """Return the SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def json_ready(o: Any) -> Any:
    """Return ``o`` with numpy arrays and scalars (in dicts, lists, tuples) as Python values."""
    if isinstance(o, dict):
        return {k: json_ready(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_ready(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return o


def write_json(path: Path | str, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, default=json_default) + "\n")
