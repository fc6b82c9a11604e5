"""Agent and plant states as plain data: JSON for the structure, arrays for the numbers.

A checkpoint must not be able to run code when it is read, so nothing is pickled:
:func:`to_data` turns a state (nested dicts, lists, tuples, numbers, strings, numpy arrays,
random generators, and the named tuples, dataclasses and parameter sets of
:data:`STATE_TYPES`) into a JSON-ready tree whose arrays are replaced by references into a
separate mapping of arrays (saved with ``numpy.savez``, read with ``allow_pickle=False``);
:func:`from_data` rebuilds it, constructing only the registered types. A state holding any
other object is refused with a message naming its type (:func:`register_state_type` adds
one, e.g. the state of a user's own learning rule).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..core.params import ParamSet
from ..exceptions import CheckpointError

__all__ = ["to_data", "from_data", "register_state_type", "STATE_TYPES"]

#: Classes a checkpoint may construct, by ``module.qualname`` (imported only when a
#: checkpoint that holds one is read): the package's rule, exploration and counter states
#: and its parameter sets.
STATE_TYPES: dict[str, type | None] = dict.fromkeys((
    "lqmpc.learning.rules.EmptyState",
    "lqmpc.learning.rules.ScaleState",
    "lqmpc.learning.rules.NewtonState",
    "lqmpc.learning.rules.SkipState",
    "lqmpc.learning.rules.ProjectionState",
    "lqmpc.learning.rules.RmsState",
    "lqmpc.learning.rules.AdamState",
    "lqmpc.learning.rules.RmsPropState",
    "lqmpc.learning.rules.TrustRegionState",
    "lqmpc.learning.exploration.ExplorationState",
    "lqmpc.learning.exploration.NoiseState",
    "lqmpc.learning.history.Counters",
    "lqmpc.learning.compiled.FusedWarmStart",
    "lqmpc.mpc.theta.Theta",
    "lqmpc.mpc.theta.GeneralTheta",
    "lqmpc.tree.theta.TreeTheta",
    "lqmpc.nmpc.theta.NMPCTheta",
))


def register_state_type(cls: type) -> type:
    """Allow instances of ``cls`` (a NamedTuple, dataclass or ParamSet) in checkpoints."""
    STATE_TYPES[f"{cls.__module__}.{cls.__qualname__}"] = cls
    return cls


def _resolve(name: str) -> type:
    cls = STATE_TYPES[name]
    if cls is None:  # a registered name: import it now
        module, _, attr = name.rpartition(".")
        cls = getattr(importlib.import_module(module), attr)
        STATE_TYPES[name] = cls
    return cls


def _name(obj: Any) -> str:
    cls = type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def to_data(obj: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """Return ``(tree, arrays)``: ``obj`` as JSON-ready data and the arrays it refers to.

    Raises
    ------
    CheckpointError
        ``obj`` holds an object that is not plain data or a registered type.
    """
    arrays: dict[str, np.ndarray] = {}

    def array(a: np.ndarray) -> dict[str, str]:
        if a.dtype == object:
            raise CheckpointError("an object array cannot be stored in a checkpoint")
        key = f"a{len(arrays)}"
        arrays[key] = np.ascontiguousarray(a)
        return {"__array__": key}

    def enc(o: Any, where: str) -> Any:
        if o is None or isinstance(o, (bool, str)):
            return o
        if isinstance(o, (int, np.integer)) and not isinstance(o, bool):
            return int(o)
        if isinstance(o, (float, np.floating)):
            return {"__float__": repr(float(o))}
        if isinstance(o, np.bool_):
            return bool(o)
        if isinstance(o, np.ndarray):
            return array(o)
        if isinstance(o, np.random.Generator):
            bg = o.bit_generator
            return {"__generator__": type(bg).__name__, "state": enc(bg.state, where)}
        if isinstance(o, ParamSet):
            name = _name(o)
            if name not in STATE_TYPES:
                raise CheckpointError(f"{where}: parameter set type {name} is not registered")
            return {"__theta__": name, "nx": o.nx, "nu": o.nu,
                    "values": {k: array(np.asarray(v)) for k, v in o.values.items()},
                    "learnable": list(o.learnable),
                    "masks": {k: array(m) for k, m in o.masks.items()}}
        if isinstance(o, tuple) and hasattr(o, "_fields"):
            name = _name(o)
            if name not in STATE_TYPES:
                raise CheckpointError(
                    f"{where}: {name} is not a registered state type (a checkpoint stores "
                    "data only; register it with lqmpc.experiments.serialize."
                    "register_state_type)")
            return {"__namedtuple__": name,
                    "fields": {f: enc(getattr(o, f), f"{where}.{f}") for f in o._fields}}
        if dataclasses.is_dataclass(o) and not isinstance(o, type):
            name = _name(o)
            if name not in STATE_TYPES:
                raise CheckpointError(f"{where}: {name} is not a registered state type")
            return {"__dataclass__": name,
                    "fields": {f.name: enc(getattr(o, f.name), f"{where}.{f.name}")
                               for f in dataclasses.fields(o)}}
        if isinstance(o, tuple):
            return {"__tuple__": [enc(v, f"{where}[{i}]") for i, v in enumerate(o)]}
        if isinstance(o, list):
            return [enc(v, f"{where}[{i}]") for i, v in enumerate(o)]
        if isinstance(o, Mapping):
            out = {}
            for k, v in o.items():
                if not isinstance(k, str) or k.startswith("__"):
                    raise CheckpointError(f"{where}: dictionary key {k!r} is not storable")
                out[k] = enc(v, f"{where}.{k}")
            return out
        raise CheckpointError(
            f"{where}: a {type(o).__name__} cannot be stored in a checkpoint (only data: "
            "numbers, strings, arrays, random generators and registered state types)")

    return enc(obj, "state"), arrays


def from_data(tree: Any, arrays: Mapping[str, np.ndarray]) -> Any:
    """Inverse of :func:`to_data` (constructs only :data:`STATE_TYPES`).

    Raises
    ------
    CheckpointError
        An unknown type, a missing array or a malformed tree.
    """
    def cls_of(name: str) -> type:
        if name not in STATE_TYPES:
            raise CheckpointError(f"the checkpoint names the unknown type {name!r}")
        return _resolve(name)

    def arr(ref: Any) -> np.ndarray:
        if not isinstance(ref, dict) or set(ref) != {"__array__"} or ref["__array__"] not in arrays:
            raise CheckpointError(f"the checkpoint refers to a missing array {ref!r}")
        return np.array(arrays[ref["__array__"]])

    def dec(o: Any) -> Any:
        if o is None or isinstance(o, (bool, int, str)):
            return o
        if isinstance(o, list):
            return [dec(v) for v in o]
        if not isinstance(o, dict):
            raise CheckpointError(f"malformed checkpoint entry {o!r}")
        if "__array__" in o:
            return arr(o)
        if "__float__" in o:
            return float(o["__float__"])
        if "__tuple__" in o:
            return tuple(dec(v) for v in o["__tuple__"])
        if "__generator__" in o:
            bg_cls = getattr(np.random, str(o["__generator__"]), None)
            if bg_cls is None or not isinstance(bg_cls, type) or \
                    not issubclass(bg_cls, np.random.BitGenerator):
                raise CheckpointError(f"unknown bit generator {o['__generator__']!r}")
            bg = bg_cls()
            bg.state = dec(o["state"])
            return np.random.Generator(bg)
        if "__namedtuple__" in o:
            cls = cls_of(o["__namedtuple__"])
            return cls(**{k: dec(v) for k, v in o["fields"].items()})
        if "__dataclass__" in o:
            cls = cls_of(o["__dataclass__"])
            return cls(**{k: dec(v) for k, v in o["fields"].items()})
        if "__theta__" in o:
            cls = cls_of(o["__theta__"])
            values = {k: arr(v) for k, v in o["values"].items()}
            masks = {k: arr(v).astype(bool) for k, v in o["masks"].items()}
            learn: Any = list(o["learnable"])
            if masks:
                learn = {**{k: True for k in learn}, **masks}
            return cls(int(o["nx"]), int(o["nu"]), values, learn)
        return {k: dec(v) for k, v in o.items()}

    try:
        return dec(tree)
    except CheckpointError:
        raise
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"malformed checkpoint: {exc}") from exc
