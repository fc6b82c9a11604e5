"""The named parameter set θ of the linear MPC scheme.

:class:`Theta` is a frozen, validated record of every parameter the scheme of
``eq:param_nmpc:valuefunction`` can learn for a linear model. Which entries are learnable
is part of the record (``learnable``); :meth:`Theta.flatten` and :meth:`Theta.unflatten`
are the one explicit, invertible map between θ and the flat vector a learning rule updates.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .core.validation import as_matrix, as_vector
from .exceptions import DimensionError, ParameterError

__all__ = ["Theta", "THETA_FIELDS", "theta_shapes"]

#: Every field of θ in canonical order, with a one-line meaning.
THETA_FIELDS: dict[str, str] = {
    "V0": "constant cost V0",
    "H_lam": "Hessian of the initial cost λθ(x0) = ½x0ᵀH x0 + hᵀx0 + c",
    "h_lam": "gradient of the initial cost λθ",
    "c_lam": "constant of the initial cost λθ",
    "H_l": "Hessian of the stage cost lθ(x,u) = ½zᵀHz + hᵀz + c, z = [x; u]",
    "h_l": "gradient of the stage cost lθ",
    "c_l": "constant of the stage cost lθ",
    "f": "linear stage term fᵀ[x; u] (undiscounted by default, as in eq:MPC:Example1)",
    "H_Vf": "Hessian of the terminal cost Vfθ(x) = ½xᵀHx + hᵀx + c",
    "h_Vf": "gradient of the terminal cost Vfθ",
    "c_Vf": "constant of the terminal cost Vfθ",
    "A": "model state matrix in x₊ = A x + B u + b",
    "B": "model input matrix",
    "b": "model offset (the paper's c_f)",
    "x_lb": "offset x̲ of the state lower bound (learnable tightening/loosening)",
    "x_ub": "offset x̄ of the state upper bound",
}

_SYMMETRIC = ("H_lam", "H_l", "H_Vf")


def theta_shapes(nx: int, nu: int) -> dict[str, tuple[int, ...]]:
    """Return the shape of every θ field for ``nx`` states and ``nu`` inputs."""
    nz = nx + nu
    return {
        "V0": (),
        "H_lam": (nx, nx),
        "h_lam": (nx,),
        "c_lam": (),
        "H_l": (nz, nz),
        "h_l": (nz,),
        "c_l": (),
        "f": (nz,),
        "H_Vf": (nx, nx),
        "h_Vf": (nx,),
        "c_Vf": (),
        "A": (nx, nx),
        "B": (nx, nu),
        "b": (nx,),
        "x_lb": (nx,),
        "x_ub": (nx,),
    }


def _readonly(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class Theta:
    """Parameters θ of the linear MPC scheme (frozen; arrays are read-only).

    Build one with :meth:`Theta.create`, which fills unspecified fields with zeros
    (Hessians included) and validates shapes and finiteness. Symmetric fields
    (``H_lam``, ``H_l``, ``H_Vf``) must be symmetric.

    Parameters
    ----------
    nx, nu : int
        State and input dimensions.
    values : dict of str to ndarray
        One array per field of :data:`THETA_FIELDS`.
    learnable : tuple of str
        Fields a learning rule updates, in canonical order. :meth:`flatten` concatenates
        exactly these (row-major), :meth:`unflatten` is its inverse.

    Examples
    --------
    >>> import numpy as np
    >>> th = Theta.create(2, 1, A=np.eye(2), B=[[0.0], [1.0]], learnable=("V0", "b"))
    >>> th.flatten()
    array([0., 0., 0.])
    >>> th.unflatten([1.0, 0.1, 0.2])["b"]
    array([0.1, 0.2])
    """

    nx: int
    nu: int
    values: Mapping[str, NDArray[np.float64]]
    learnable: tuple[str, ...] = ()

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls, nx: int, nu: int, *, learnable: Iterable[str] = (), **fields: ArrayLike
    ) -> Theta:
        """Create θ from keyword fields; missing fields are zero.

        Raises
        ------
        ParameterError
            Unknown field name, NaN/inf, non-symmetric Hessian.
        DimensionError
            A field of the wrong shape.
        """
        unknown = set(fields) - set(THETA_FIELDS)
        if unknown:
            raise ParameterError(
                f"unknown θ field(s) {sorted(unknown)}; known fields: {list(THETA_FIELDS)}"
            )
        shapes = theta_shapes(nx, nu)
        values = {}
        for name, shape in shapes.items():
            if name in fields:
                values[name] = _check_field(name, fields[name], shape, nx, nu)
            else:
                values[name] = _readonly(np.zeros(shape))
        return cls(nx, nu, values, _check_learnable(learnable))

    def __post_init__(self) -> None:
        if set(self.values) != set(THETA_FIELDS):
            raise ParameterError("Theta.values must hold every field of THETA_FIELDS")
        object.__setattr__(self, "learnable", _check_learnable(self.learnable))

    # ------------------------------------------------------------------ access
    def __getitem__(self, name: str) -> NDArray[np.float64]:
        """Return the array of field ``name``."""
        try:
            return self.values[name]
        except KeyError:
            raise KeyError(f"unknown θ field {name!r}; known: {list(THETA_FIELDS)}") from None

    def __getattr__(self, name: str) -> Any:
        """Give attribute access to fields, e.g. ``theta.A``."""
        values = object.__getattribute__(self, "values")
        if name in values:
            return values[name]
        raise AttributeError(name)

    def __repr__(self) -> str:
        learn = ", ".join(
            f"{k}={np.array2string(self.values[k], precision=4)}" for k in self.learnable
        )
        return f"Theta(nx={self.nx}, nu={self.nu}, learnable: {learn})"

    def replace(self, *, learnable: Iterable[str] | None = None, **fields: ArrayLike) -> Theta:
        """Return a copy with some fields (and optionally ``learnable``) replaced."""
        unknown = set(fields) - set(THETA_FIELDS)
        if unknown:
            raise ParameterError(f"unknown θ field(s) {sorted(unknown)}")
        shapes = theta_shapes(self.nx, self.nu)
        values = dict(self.values)
        for name, val in fields.items():
            values[name] = _check_field(name, val, shapes[name], self.nx, self.nu)
        learn = self.learnable if learnable is None else _check_learnable(learnable)
        return Theta(self.nx, self.nu, values, learn)

    # ------------------------------------------------------------------ flattening
    @property
    def n_learnable(self) -> int:
        """Length of :meth:`flatten`'s vector."""
        return int(sum(self.values[k].size for k in self.learnable))

    def labels(self) -> list[str]:
        """Names of the entries of :meth:`flatten`, e.g. ``["V0", "A[0,0]", ...]``."""
        out: list[str] = []
        for k in self.learnable:
            arr = self.values[k]
            if arr.ndim == 0:
                out.append(k)
            else:
                out.extend(f"{k}[{','.join(map(str, idx))}]" for idx in np.ndindex(arr.shape))
        return out

    def flatten(self) -> NDArray[np.float64]:
        """Concatenate the learnable fields (canonical order, row-major) into one vector."""
        if not self.learnable:
            return np.zeros(0)
        return np.concatenate([self.values[k].ravel() for k in self.learnable])

    def unflatten(self, vector: ArrayLike) -> Theta:
        """Inverse of :meth:`flatten`: a new θ whose learnable fields come from ``vector``.

        Symmetric fields are symmetrised (½(M + Mᵀ)) so that a gradient step, which is
        symmetric up to rounding, keeps them exactly symmetric.
        """
        vec = np.array(vector, dtype=float)  # one copy; the fields are read-only views of it
        vals = self.values
        layout = _layout(self.learnable, tuple(vals[k].shape for k in self.learnable))
        if vec.shape != (layout[0],) or not np.isfinite(vec).all():
            vec = as_vector(vec, "vector", self.n_learnable, context="(Theta.n_learnable)")
            vec = vec.copy()
        vec.setflags(write=False)
        values = dict(vals)
        for k, i, j, shape, sym in layout[1]:
            arr = vec[i:j].reshape(shape)
            if sym:
                arr = _readonly(0.5 * (arr + arr.T))
            values[k] = arr
        if type(self) is Theta:  # the fields are valid by construction: skip __post_init__
            return _trusted(self.nx, self.nu, values, self.learnable)
        return Theta(self.nx, self.nu, values, self.learnable)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python representation (lists), e.g. for JSON."""
        return {
            "nx": self.nx,
            "nu": self.nu,
            "learnable": list(self.learnable),
            "values": {k: np.asarray(v).tolist() for k, v in self.values.items()},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Theta:
        """Inverse of :meth:`to_dict`."""
        return cls.create(
            int(data["nx"]), int(data["nu"]), learnable=data["learnable"], **data["values"]
        )

    def allclose(self, other: Theta, *, rtol: float = 1e-12, atol: float = 0.0) -> bool:
        """Whether every field of ``other`` is close to this one's."""
        return all(
            np.allclose(self.values[k], other.values[k], rtol=rtol, atol=atol)
            for k in THETA_FIELDS
        )


@functools.cache
def _layout(
    learnable: tuple[str, ...], shapes: tuple[tuple[int, ...], ...]
) -> tuple[int, tuple]:
    """``(n_learnable, ((name, start, stop, shape, symmetric), ...))`` of :meth:`Theta.flatten`."""
    out = []
    i = 0
    for k, shape in zip(learnable, shapes, strict=True):
        n = int(np.prod(shape)) if shape else 1
        out.append((k, i, i + n, shape, k in _SYMMETRIC))
        i += n
    return i, tuple(out)


def _trusted(
    nx: int, nu: int, values: dict[str, NDArray[np.float64]], learnable: tuple[str, ...]
) -> Theta:
    """Build a :class:`Theta` from fields already validated (``learnable`` canonical)."""
    th = object.__new__(Theta)
    object.__setattr__(th, "nx", nx)
    object.__setattr__(th, "nu", nu)
    object.__setattr__(th, "values", values)
    object.__setattr__(th, "learnable", learnable)
    return th


def _check_learnable(learnable: Iterable[str]) -> tuple[str, ...]:
    names = tuple(learnable)
    unknown = set(names) - set(THETA_FIELDS)
    if unknown:
        raise ParameterError(
            f"learnable names unknown θ field(s) {sorted(unknown)}; known: {list(THETA_FIELDS)}"
        )
    return tuple(k for k in THETA_FIELDS if k in names)


def _check_field(
    name: str, value: ArrayLike, shape: tuple[int, ...], nx: int, nu: int
) -> NDArray[np.float64]:
    ctx = f"for nx={nx}, nu={nu}"
    if len(shape) == 0:
        arr = np.asarray(value, dtype=float)
        if arr.size != 1:
            raise DimensionError(f"θ field {name} must be a scalar; got shape {arr.shape}")
        arr = arr.reshape(())
        if not np.isfinite(arr):
            raise ParameterError(f"θ field {name} must be finite; got {float(arr)}")
    elif len(shape) == 1:
        arr = as_vector(value, f"θ field {name}", shape[0], context=ctx)
    else:
        arr = as_matrix(value, f"θ field {name}", shape, context=ctx, symmetric=name in _SYMMETRIC)
    return _readonly(arr)
