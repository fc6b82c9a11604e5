"""The one parameter-set base: named, frozen, validated fields and their flat vector.

:class:`ParamSet` is the base of every θ of the package (:class:`lqmpc.Theta`,
:class:`lqmpc.tree.TreeTheta`, :class:`lqmpc.nmpc.NMPCTheta`). A subclass declares its fields
(:attr:`ParamSet.FIELDS`, canonical order with a one-line meaning each), which of them are
symmetric matrices (:attr:`ParamSet.SYMMETRIC`) and their shapes (:meth:`ParamSet.shapes_for`);
the base gives every θ the same API:

* construction with validation of every field by name (``create``, ``replace`` and the raw
  constructor alike);
* ``learnable``: the entries a learning rule updates, given as field names, index strings
  such as ``"A[0,1]"`` or a mapping ``{field: True | boolean mask of the field's shape}``;
* :meth:`~ParamSet.flatten` / :meth:`~ParamSet.unflatten`, the one explicit, invertible map
  between θ and the flat vector of the learnable entries (canonical field order, row-major
  within a field, masked entries only), with :meth:`~ParamSet.labels` naming every entry;
* :meth:`~ParamSet.to_dict` / :meth:`~ParamSet.from_dict` and :meth:`~ParamSet.allclose`.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import DimensionError, ParameterError
from .validation import as_matrix, as_vector, reject_complex

__all__ = ["ParamSet", "readonly", "parse_learnable"]

Array = NDArray[np.float64]
P = TypeVar("P", bound="ParamSet")

_INDEX_RE = re.compile(r"^\s*([A-Za-z_]\w*)\s*\[\s*(\d+(?:\s*,\s*\d+)*)\s*\]\s*$")


def readonly(a: ArrayLike) -> Array:
    """Return a read-only float64 copy of ``a``."""
    arr = np.array(a, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


def _frozen_mask(m: NDArray[np.bool_]) -> NDArray[np.bool_]:
    m = np.array(m, dtype=bool, copy=True)
    m.setflags(write=False)
    return m


def parse_learnable(
    learnable: Iterable[str] | Mapping[str, Any] | str | None,
    fields: Mapping[str, str],
    shapes: Mapping[str, tuple[int, ...]],
    symmetric: Iterable[str] = (),
    *,
    owner: str = "θ",
) -> tuple[tuple[str, ...], dict[str, NDArray[np.bool_]]]:
    """Normalise ``learnable`` to ``(names, masks)``.

    Parameters
    ----------
    learnable : iterable of str, mapping, str or None
        Field names and index strings (``"A[0,1]"``), or a mapping from a field name to
        ``True``/``False`` or a boolean mask of the field's shape.
    fields : mapping
        The known fields in canonical order.
    shapes : mapping
        Every field's shape.
    symmetric : iterable of str
        Symmetric matrix fields: an index string marks the transposed entry too, and a mask
        must be symmetric.
    owner : str
        Name used in messages.

    Returns
    -------
    names : tuple of str
        Fields with at least one learnable entry, in canonical order.
    masks : dict of str to ndarray of bool
        Masks of the fields that are only partly learnable (absent: the whole field).

    Raises
    ------
    ParameterError
        An unknown field, an index out of range, a non-boolean or asymmetric mask.
    DimensionError
        A mask of the wrong shape (the message names the field and both shapes).
    """
    sym = set(symmetric)
    if learnable is None:
        return (), {}
    known = list(fields)
    partial: dict[str, NDArray[np.bool_]] = {}
    whole: set[str] = set()

    def unknown(name: str) -> ParameterError:
        return ParameterError(
            f"learnable names unknown {owner} field {name!r}; known: {known}"
        )

    if isinstance(learnable, Mapping):
        items: list[tuple[str, Any]] = list(learnable.items())
    else:
        if isinstance(learnable, str):
            learnable = (learnable,)
        items = [(entry, True) for entry in learnable]
    for key, spec in items:
        if not isinstance(key, str):
            raise ParameterError(f"learnable entries must be strings; got {key!r}")
        m = _INDEX_RE.match(key)
        if m is not None and m.group(1) in fields:
            name = m.group(1)
            idx = tuple(int(i) for i in m.group(2).split(","))
            shape = shapes[name]
            if len(idx) != len(shape) or any(i >= n for i, n in zip(idx, shape, strict=False)):
                raise ParameterError(
                    f"learnable entry {key!r} is out of range for {owner} field {name} of "
                    f"shape {shape}"
                )
            if spec is not True:
                raise ParameterError(f"learnable entry {key!r} must map to True; got {spec!r}")
            mask = partial.get(name)
            if mask is None:
                mask = np.zeros(shape, dtype=bool)
                partial[name] = mask
            mask[idx] = True
            if name in sym:
                mask[idx[::-1]] = True
            continue
        if key not in fields:
            raise unknown(key)
        shape = shapes[key]
        if spec is True or spec is False or isinstance(spec, (bool, np.bool_)):
            if bool(spec):
                whole.add(key)
            continue
        arr = np.asarray(spec)
        if arr.dtype != bool:
            raise ParameterError(
                f"the learnable mask of {owner} field {key} must be boolean (or True/False); "
                f"got dtype {arr.dtype}"
            )
        if arr.shape != tuple(shape):
            raise DimensionError(
                f"the learnable mask of {owner} field {key} must have the field's shape "
                f"{tuple(shape)}; got {arr.shape}"
            )
        if key in sym and not np.array_equal(arr, arr.T):
            raise ParameterError(
                f"the learnable mask of the symmetric {owner} field {key} must be symmetric"
            )
        prev = partial.get(key)
        partial[key] = arr.copy() if prev is None else (prev | arr)
    masks: dict[str, NDArray[np.bool_]] = {}
    names = []
    for name in fields:
        if name in whole:
            names.append(name)
        elif name in partial:
            mask = partial[name]
            if mask.all():
                names.append(name)
            elif mask.any():
                names.append(name)
                masks[name] = _frozen_mask(mask)
    return tuple(names), masks


@functools.cache
def _layout(
    names: tuple[str, ...],
    shapes: tuple[tuple[int, ...], ...],
    symmetric: frozenset[str],
    mask_key: tuple[tuple[str, bytes], ...],
) -> tuple[int, tuple[tuple[str, int, int, tuple[int, ...], bool, Any], ...]]:
    """``(n, ((name, start, stop, shape, symmetric, mask or None), ...))`` of a flat vector."""
    masks = {k: np.frombuffer(b, dtype=bool).reshape(dict(zip(names, shapes, strict=True))[k])
             for k, b in mask_key}
    out = []
    i = 0
    for k, shape in zip(names, shapes, strict=True):
        mask = masks.get(k)
        n = int(mask.sum()) if mask is not None else (int(np.prod(shape)) if shape else 1)
        out.append((k, i, i + n, shape, k in symmetric, mask))
        i += n
    return i, tuple(out)


@dataclasses.dataclass(frozen=True, eq=False)
class ParamSet:
    """Base of the package's parameter sets θ (frozen; arrays are read-only).

    Parameters
    ----------
    nx, nu : int
        State and input dimensions.
    values : mapping of str to ndarray
        One array per field of :attr:`FIELDS`; validated (shapes, finiteness, symmetry).
    learnable : iterable of str or mapping, optional
        The learnable entries (see :func:`parse_learnable`); default
        :attr:`DEFAULT_LEARNABLE`. Stored as the tuple of fields with a learnable entry;
        partly learnable fields keep their mask in :attr:`masks`.

    Notes
    -----
    A subclass sets the class attributes :attr:`FIELDS`, :attr:`SYMMETRIC`,
    :attr:`MAY_BE_INFINITE` and :attr:`DEFAULT_LEARNABLE`, implements :meth:`shapes_for`,
    and may override :meth:`default_value`, :meth:`check_value` (one field),
    :meth:`check_consistency` (across fields) and :meth:`shapes` (shapes that depend on the
    values, e.g. the number of scenarios of a tree).
    """

    #: Every field in canonical order, with a one-line meaning.
    FIELDS: ClassVar[Mapping[str, str]] = {}
    #: Symmetric matrix fields (``unflatten`` symmetrises them).
    SYMMETRIC: ClassVar[frozenset[str]] = frozenset()
    #: Fields whose entries may be ``±inf`` (e.g. bounds); all others must be finite.
    MAY_BE_INFINITE: ClassVar[frozenset[str]] = frozenset()
    #: ``learnable`` when none is given.
    DEFAULT_LEARNABLE: ClassVar[tuple[str, ...]] = ()
    #: Name used in messages.
    KIND: ClassVar[str] = "θ"

    nx: int
    nu: int
    values: Mapping[str, Array]
    learnable: Any = None
    masks: Mapping[str, NDArray[np.bool_]] = dataclasses.field(default_factory=dict)

    # ------------------------------------------------------------------ subclass hooks
    @classmethod
    def shapes_for(cls, nx: int, nu: int) -> dict[str, tuple[int, ...]]:
        """Shape of every field for ``nx`` states and ``nu`` inputs."""
        raise NotImplementedError

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of every field of this θ."""
        return self.shapes_for(self.nx, self.nu)

    @classmethod
    def default_value(cls, name: str, shape: tuple[int, ...]) -> Array:
        """Value of a field that :meth:`create` was not given (zeros)."""
        del name
        return np.zeros(shape)

    @classmethod
    def check_value(
        cls, name: str, value: ArrayLike, shape: tuple[int, ...], nx: int, nu: int
    ) -> Array:
        """Validate one field and return it as a read-only float array."""
        ctx = f"for nx={nx}, nu={nu}"
        finite = name not in cls.MAY_BE_INFINITE
        label = f"{cls.KIND} field {name}"
        reject_complex(value, label)
        if len(shape) == 0:
            try:
                arr = np.asarray(value, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ParameterError(f"{label} must be numeric; got {value!r}") from exc
            if arr.size != 1:
                raise DimensionError(f"{label} must be a scalar; got shape {arr.shape}")
            arr = arr.reshape(())
            if not np.isfinite(arr):
                raise ParameterError(f"{label} must be finite; got {float(arr)}")
        elif len(shape) == 1:
            arr = as_vector(value, label, shape[0], context=ctx, finite=finite)
            if not finite and np.any(np.isnan(arr)):
                raise ParameterError(f"{label} must not contain NaN")
        elif len(shape) == 2:
            arr = as_matrix(value, label, shape, context=ctx, symmetric=name in cls.SYMMETRIC,
                            finite=finite)
        else:
            try:
                arr = np.asarray(value, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ParameterError(f"{label} must be numeric; got {value!r}") from exc
            if arr.shape != tuple(shape):
                raise DimensionError(f"{label} must have shape {shape}; got {arr.shape}")
            if finite and not np.all(np.isfinite(arr)):
                raise ParameterError(f"{label} must be finite; it contains NaN or inf")
        return readonly(arr)

    def check_consistency(self) -> None:
        """Check across fields (none by default); raise :class:`ParameterError`."""

    # ------------------------------------------------------------------ construction
    def __post_init__(self) -> None:
        cls = type(self)
        for name in ("nx", "nu"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 1:
                raise ParameterError(f"{name} must be a positive integer; got {val!r}")
            object.__setattr__(self, name, int(val))
        if not isinstance(self.values, Mapping):
            raise ParameterError(
                f"{cls.__name__}.values must be a mapping of field name to array; got "
                f"{type(self.values).__name__}"
            )
        missing = [k for k in cls.FIELDS if k not in self.values]
        extra = [k for k in self.values if k not in cls.FIELDS]
        if missing or extra:
            raise ParameterError(
                f"{cls.__name__}.values must hold exactly the fields {list(cls.FIELDS)}; "
                f"missing {missing}, unknown {extra}"
            )
        shapes = self.shapes()
        values = {k: cls.check_value(k, self.values[k], shapes[k], self.nx, self.nu)
                  for k in cls.FIELDS}
        object.__setattr__(self, "values", values)
        self._set_learnable(self.learnable, self.masks)
        self.check_consistency()

    def _set_learnable(self, learnable: Any, masks: Mapping[str, Any] | None) -> None:
        if learnable is None:
            learnable = type(self).DEFAULT_LEARNABLE
        if masks:  # (names, masks) as stored: merge the masks back in
            spec: dict[str, Any] = {k: True for k in learnable}
            spec.update({k: np.asarray(m, dtype=bool) for k, m in masks.items()})
            learnable = spec
        names, mk = parse_learnable(learnable, type(self).FIELDS, self.shapes(),
                                    type(self).SYMMETRIC, owner=type(self).KIND)
        object.__setattr__(self, "learnable", names)
        object.__setattr__(self, "masks", mk)

    @classmethod
    def create(
        cls: type[P], nx: int, nu: int, *, learnable: Any = None, **fields: ArrayLike
    ) -> P:
        """Create θ from keyword fields; missing fields take :meth:`default_value`.

        Raises
        ------
        ParameterError
            Unknown field name, NaN/inf, a non-symmetric Hessian, a bad ``learnable``.
        DimensionError
            A field (or a learnable mask) of the wrong shape.
        """
        for name, val in (("nx", nx), ("nu", nu)):
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 1:
                raise ParameterError(f"{name} must be a positive integer; got {val!r}")
        unknown = set(fields) - set(cls.FIELDS)
        if unknown:
            raise ParameterError(
                f"unknown {cls.KIND} field(s) {sorted(unknown)}; known fields: "
                f"{list(cls.FIELDS)}"
            )
        shapes = cls.shapes_for(int(nx), int(nu))
        values = {}
        for name, shape in shapes.items():
            if name in fields:
                values[name] = cls.check_value(name, fields[name], shape, int(nx), int(nu))
            else:
                values[name] = readonly(cls.default_value(name, shape))
        return cls._trusted(int(nx), int(nu), values, learnable)

    @classmethod
    def _trusted(cls: type[P], nx: int, nu: int, values: dict[str, Array], learnable: Any,
                 masks: Mapping[str, Any] | None = None, *, check: bool = True) -> P:
        """Build from fields already validated (the package's fast constructor).

        ``learnable`` is parsed unless ``check`` is False; then it must be the stored
        ``(names, masks)`` pair of an existing θ.
        """
        th = object.__new__(cls)
        object.__setattr__(th, "nx", nx)
        object.__setattr__(th, "nu", nu)
        object.__setattr__(th, "values", values)
        if check:
            th._set_learnable(learnable, masks)
            th.check_consistency()
        else:
            object.__setattr__(th, "learnable", learnable)
            object.__setattr__(th, "masks", masks if masks is not None else {})
        return th

    @classmethod
    def _trusted_flat(cls: type[P], nx: int, nu: int, flat: Array, views: tuple,
                      learnable: Any, masks: Mapping[str, Any]) -> P:
        """Build from the read-only flat vector of every field; ``values`` made on first use.

        ``views``: ``(name, slice, shape)`` of every field in ``flat`` (shape None: the
        slice as it is, 1-D). The fields are views of ``flat`` with those shapes, the same
        arrays :meth:`_trusted` would be given; :meth:`flatten` reads ``flat`` directly
        until they exist (the fast constructor of the gradients).
        """
        th = object.__new__(cls)
        d = th.__dict__
        d.update(nx=nx, nu=nu, learnable=learnable, masks=masks if masks is not None else {},
                 _flat=flat, _views=views)
        return th

    def replace(self: P, *, learnable: Any = None, **fields: ArrayLike) -> P:
        """Return a copy with some fields (and optionally ``learnable``) replaced."""
        cls = type(self)
        unknown = set(fields) - set(cls.FIELDS)
        if unknown:
            raise ParameterError(f"unknown {cls.KIND} field(s) {sorted(unknown)}")
        shapes = self.shapes()
        values = dict(self.values)
        for name, val in fields.items():
            values[name] = cls.check_value(name, val, shapes[name], self.nx, self.nu)
        if learnable is None:
            return cls._trusted(self.nx, self.nu, values, self.learnable, self.masks)
        return cls._trusted(self.nx, self.nu, values, learnable)

    # ------------------------------------------------------------------ access
    def __getitem__(self, name: str) -> Array:
        """Return the array of field ``name``."""
        try:
            return self.values[name]
        except KeyError:
            raise KeyError(
                f"unknown {type(self).KIND} field {name!r}; known: {list(type(self).FIELDS)}"
            ) from None

    def __getattr__(self, name: str) -> Any:
        """Give attribute access to fields, e.g. ``theta.A`` (and make lazy ``values``)."""
        d = self.__dict__
        values = d.get("values")
        if values is None:
            if "_flat" not in d:
                raise AttributeError(name)
            values = d["values"] = _views_of(d["_flat"], d["_views"])
        if name == "values":
            return values
        if name in values:
            return values[name]
        raise AttributeError(name)

    def __repr__(self) -> str:
        learn = ", ".join(
            f"{k}={np.array2string(self.values[k], precision=4)}" for k in self.learnable
        )
        return f"{type(self).__name__}(nx={self.nx}, nu={self.nu}, learnable: {learn})"

    def __getstate__(self) -> dict[str, Any]:
        return {"nx": self.nx, "nu": self.nu, "values": dict(self.values),
                "learnable": self.learnable, "masks": dict(self.masks)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        for key in ("nx", "nu", "values", "learnable"):
            object.__setattr__(self, key, state[key])
        object.__setattr__(self, "masks", state.get("masks", {}))

    # ------------------------------------------------------------------ flattening
    def layout(self) -> tuple[int, tuple[tuple[str, int, int, tuple[int, ...], bool, Any], ...]]:
        """``(n_learnable, ((field, start, stop, shape, symmetric, mask or None), ...))``."""
        vals = self.values
        key = tuple((k, m.tobytes()) for k, m in self.masks.items())
        return _layout(self.learnable, tuple(vals[k].shape for k in self.learnable),
                       type(self).SYMMETRIC, key)

    @property
    def n_learnable(self) -> int:
        """Length of :meth:`flatten`'s vector."""
        return self.layout()[0]

    def labels(self) -> list[str]:
        """Names of the entries of :meth:`flatten`, e.g. ``["V0", "A[0,0]", ...]``."""
        out: list[str] = []
        for k, _, _, shape, _, mask in self.layout()[1]:
            if not shape:
                out.append(k)
                continue
            for idx in np.ndindex(shape):
                if mask is None or mask[idx]:
                    out.append(f"{k}[{','.join(map(str, idx))}]")
        return out

    def flatten(self) -> Array:
        """Concatenate the learnable entries (canonical order, row-major) into one vector."""
        if not self.learnable:
            return np.zeros(0)
        flat = self.__dict__.get("_flat")
        if flat is not None:  # lazy values (:meth:`_trusted_flat`): the same entries
            return flat[_flat_index(self)]
        vals = self.values
        if not self.masks:
            return np.concatenate([vals[k].ravel() for k in self.learnable])
        return np.concatenate([
            vals[k][self.masks[k]] if k in self.masks else vals[k].ravel()
            for k in self.learnable
        ])

    def flat_index(self) -> NDArray[np.intp]:
        """Positions of :meth:`flatten`'s entries in the flat vector of *every* field.

        The full vector concatenates all of :attr:`FIELDS` (canonical order, row-major):
        ``full[theta.flat_index()]`` is ``theta.flatten()`` when ``full`` holds every
        field, e.g. a gradient computed for all fields at once.
        """
        return _flat_index(self)

    def unflatten(self: P, vector: ArrayLike) -> P:
        """Inverse of :meth:`flatten`: a new θ whose learnable entries come from ``vector``.

        Symmetric fields are symmetrised (½(M + Mᵀ)) so that a gradient step, which is
        symmetric up to rounding, keeps them exactly symmetric.

        Raises
        ------
        DimensionError
            ``vector`` has the wrong length.
        ParameterError
            NaN, or an infinite entry in a field that must be finite.
        """
        n, layout = self.layout()
        if type(vector) is not np.ndarray or vector.dtype != np.float64:
            reject_complex(vector, "vector")
            try:
                vec = np.array(vector, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ParameterError(f"vector must be numeric; got {vector!r}") from exc
        else:
            vec = np.array(vector, dtype=float)  # one copy; the fields are read-only views
        if vec.shape != (n,) or not np.isfinite(vec).all():
            reject_complex(vector, "vector")
            vec = as_vector(vec, "vector", n, context=f"({type(self).__name__}.n_learnable)",
                            finite=False).copy()
            if np.isnan(vec).any():
                raise ParameterError("vector must be finite; it contains NaN")
            inf_ok = type(self).MAY_BE_INFINITE
            for k, i, j, _, _, _ in layout:
                if k not in inf_ok and not np.isfinite(vec[i:j]).all():
                    raise ParameterError(
                        f"vector must be finite in {type(self).KIND} field {k}; it contains inf"
                    )
        vec.setflags(write=False)
        values = dict(self.values)
        for k, i, j, shape, sym, mask in layout:
            if mask is None:
                arr = vec[i:j].reshape(shape)
            else:
                arr = np.array(values[k], dtype=float)
                arr[mask] = vec[i:j]
            if sym:
                arr = readonly(0.5 * (arr + arr.T))
            elif mask is not None:
                arr.setflags(write=False)
            values[k] = arr
        out = type(self)._trusted(self.nx, self.nu, values, self.learnable, self.masks,
                                  check=False)
        out.check_consistency()
        return out

    # ------------------------------------------------------------------ conversion
    def to_dict(self) -> dict[str, Any]:
        """Plain-Python representation (lists; infinite entries as ``±inf`` floats)."""
        d: dict[str, Any] = {
            "nx": self.nx,
            "nu": self.nu,
            "learnable": list(self.learnable),
            "values": {k: np.asarray(v).tolist() for k, v in self.values.items()},
        }
        if self.masks:
            d["masks"] = {k: m.tolist() for k, m in self.masks.items()}
        return d

    @classmethod
    def from_dict(cls: type[P], data: Mapping[str, Any]) -> P:
        """Inverse of :meth:`to_dict`."""
        learn: Any = list(data["learnable"])
        if data.get("masks"):
            spec: dict[str, Any] = {k: True for k in learn}
            spec.update({k: np.asarray(m, dtype=bool) for k, m in data["masks"].items()})
            learn = spec
        return cls.create(int(data["nx"]), int(data["nu"]), learnable=learn, **data["values"])

    def allclose(self, other: ParamSet, *, rtol: float = 1e-12, atol: float = 0.0) -> bool:
        """Whether ``other`` is a θ of the same kind whose every field is close to this one's."""
        if type(other) is not type(self) or other.shapes() != self.shapes():
            return False
        return all(
            np.allclose(self.values[k], other.values[k], rtol=rtol, atol=atol)
            for k in type(self).FIELDS
        )


def _views_of(flat: Array, views: tuple) -> dict[str, Array]:
    """Return the fields of :meth:`ParamSet._trusted_flat`: views of ``flat`` (read-only)."""
    values = {}
    for name, sl, shape in views:
        v = flat[sl]
        if shape is not None:
            v.shape = shape
        values[name] = v
    return values


def _flat_index(theta: ParamSet) -> NDArray[np.intp]:
    shapes = theta.shapes()
    key = (type(theta), tuple(shapes.items()), theta.learnable,
           tuple((k, m.tobytes()) for k, m in theta.masks.items()))
    hit = _INDEX_CACHE.get(key)
    if hit is not None:
        return hit
    offs = {}
    start = 0
    for name, shape in shapes.items():
        n = int(np.prod(shape)) if shape else 1
        offs[name] = (start, n)
        start += n
    parts = []
    for k in theta.learnable:
        i, n = offs[k]
        idx = np.arange(i, i + n)
        mask = theta.masks.get(k)
        parts.append(idx if mask is None else idx[mask.ravel()])
    out = np.concatenate(parts) if parts else np.zeros(0, dtype=np.intp)
    out.setflags(write=False)
    if len(_INDEX_CACHE) > 256:
        _INDEX_CACHE.clear()
    _INDEX_CACHE[key] = out
    return out


_INDEX_CACHE: dict[Any, NDArray[np.intp]] = {}
