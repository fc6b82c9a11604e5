"""θ of the scenario-tree scheme: the nominal fields plus the scenario logits and model offsets.

Parametrisation of the probabilities: **softmax of logits**, ``W = softmax(θ.logits)`` (see
:mod:`lqmpc.tree`). Scenario models are offsets of the shared model of θ: ``A_i = A + dA_i``,
``B_i = B + dB_i``, ``b_i = b + db_i``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.params import readonly
from ..core.validation import reject_complex
from ..exceptions import DimensionError, ParameterError
from ..mpc.spec import positive_int
from ..mpc.theta import THETA_FIELDS, Theta, theta_shapes

__all__ = ["TREE_FIELDS", "softmax", "tree_shapes", "TreeTheta"]

Array = NDArray[np.float64]

#: θ fields of the scenario tree, in canonical order (after :data:`lqmpc.THETA_FIELDS`).
TREE_FIELDS: dict[str, str] = {
    "logits": "scenario logits; the probabilities are W = softmax(logits)",
    "dA": "per-scenario offset of A: A_i = A + dA[i]",
    "dB": "per-scenario offset of B: B_i = B + dB[i]",
    "db": "per-scenario offset of b: b_i = b + db[i]",
}
_ALL_FIELDS: dict[str, str] = {**THETA_FIELDS, **TREE_FIELDS}


def softmax(logits: ArrayLike) -> Array:
    """Return ``W = exp(l − max l) / Σ exp(l − max l)`` (the probabilities of the scenarios)."""
    lg = np.asarray(logits, dtype=float)
    e = np.exp(lg - lg.max())
    return e / e.sum()


def tree_shapes(nx: int, nu: int, n_scenarios: int) -> dict[str, tuple[int, ...]]:
    """Return the shape of every tree field for ``n_scenarios`` scenarios."""
    ns = n_scenarios
    return {"logits": (ns,), "dA": (ns, nx, nx), "dB": (ns, nx, nu), "db": (ns, nx)}


def _as_float(value: ArrayLike, name: str) -> Array:
    """``value`` as a float array; complex or non-numeric input raises naming ``name``."""
    reject_complex(value, name)
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name} must be numeric; got {value!r}") from exc


def _check_W(W: ArrayLike, ns: int | None) -> Array:
    """Validate probabilities (shape, sign, sum, strict positivity) and return them."""
    arr = np.atleast_1d(_as_float(W, "W"))
    if arr.ndim != 1:
        raise DimensionError(f"W must be a vector of probabilities; got shape {arr.shape}")
    if ns is not None and arr.shape[0] != ns:
        raise DimensionError(
            f"W must have length {ns} (one probability per scenario); got {arr.shape[0]}"
        )
    if not np.all(np.isfinite(arr)):
        raise ParameterError("W must be finite; it contains NaN or inf")
    neg = np.flatnonzero(arr < 0)
    if neg.size:
        raise ParameterError(f"W must be ≥ 0; got W[{neg[0]}] = {arr[neg[0]]:g}")
    total = float(arr.sum())
    if abs(total - 1.0) > 1e-9:
        raise ParameterError(f"W must sum to 1; got sum {total:.12g}")
    zero = np.flatnonzero(arr == 0)
    if zero.size:
        raise ParameterError(
            f"W[{zero[0]}] = 0: the softmax parametrisation of W covers the open simplex "
            "(W > 0) only; remove that scenario instead"
        )
    return arr / total


def _check_tree_field(name: str, value: ArrayLike, shape: tuple[int, ...]) -> Array:
    arr = _as_float(value, f"θ field {name}")
    if arr.shape != shape:
        meaning = {"logits": "(n_scenarios,)", "dA": "(n_scenarios, nx, nx)",
                   "dB": "(n_scenarios, nx, nu)", "db": "(n_scenarios, nx)"}[name]
        raise DimensionError(f"{name} must have shape {shape} {meaning}; got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"θ field {name} must be finite; it contains NaN or inf")
    return readonly(arr)


def _infer_ns(n_scenarios: int | None, given: Mapping[str, Any]) -> int:
    """Return the number of scenarios: ``n_scenarios`` or the given fields' first axis."""
    found: dict[str, int] = {}
    for name, val in given.items():
        if val is None:
            continue
        arr = _as_float(val, name)
        if arr.ndim == 0:
            raise DimensionError(f"{name} must have a leading scenario axis; got a scalar")
        found[name] = int(arr.shape[0])
    if n_scenarios is not None:
        ns = positive_int(n_scenarios, "n_scenarios")
    elif found:
        ns = next(iter(found.values()))
    else:
        raise ParameterError("give n_scenarios, or one of W, logits, dA, dB, db")
    for name, k in found.items():
        if k != ns and name in ("W", "logits") and n_scenarios is not None:
            raise DimensionError(
                f"{name} must have length {ns} (one entry per scenario); got {k}"
            )
        if k != ns:
            what = "n_scenarios" if n_scenarios is not None else next(iter(found))
            raise DimensionError(
                f"{name} has {k} scenario(s) along its first axis; {what} says {ns}"
            )
    return ns


class TreeTheta(Theta):
    """θ of the scenario-tree scheme: every :class:`~lqmpc.Theta` field plus :data:`TREE_FIELDS`.

    A drop-in :class:`~lqmpc.Theta` (the learning agents only use ``flatten``/``unflatten``,
    ``labels``, ``n_learnable``): the learnable fields may include ``logits`` (the scenario
    probabilities ``W = softmax(logits)``) and the per-scenario model offsets ``dA``, ``dB``,
    ``db``. :meth:`flatten` concatenates the learnable fields in the canonical order of
    :data:`lqmpc.THETA_FIELDS` followed by :data:`TREE_FIELDS`.

    Examples
    --------
    >>> import numpy as np
    >>> th = TreeTheta.create(2, 1, W=[0.5, 0.5], db=[[-0.1, 0.0], [0.0, 0.0]],
    ...                       A=np.eye(2), learnable=("b", "logits"))
    >>> th.n_scenarios, th.W
    (2, array([0.5, 0.5]))
    >>> th.unflatten([0.0, 0.0, np.log(3.0), 0.0]).W
    array([0.75, 0.25])
    """

    FIELDS: ClassVar[dict[str, str]] = _ALL_FIELDS

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of every field (the scenario count is the length of ``logits``)."""
        ns = int(np.shape(self.values["logits"])[0]) if np.ndim(self.values["logits"]) else 0
        return {**theta_shapes(self.nx, self.nu), **tree_shapes(self.nx, self.nu, ns)}

    @classmethod
    def check_value(cls, name: str, value: ArrayLike, shape: tuple[int, ...], nx: int,
                    nu: int) -> Array:
        """Validate one field (tree fields: shape and finiteness)."""
        if name in TREE_FIELDS:
            return _check_tree_field(name, value, shape)
        return super().check_value(name, value, shape, nx, nu)

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(  # type: ignore[override]
        cls,
        nx: int,
        nu: int,
        *,
        n_scenarios: int | None = None,
        W: ArrayLike | None = None,
        logits: ArrayLike | None = None,
        dA: ArrayLike | None = None,
        dB: ArrayLike | None = None,
        db: ArrayLike | None = None,
        learnable: Any = (),
        **fields: ArrayLike,
    ) -> TreeTheta:
        """Create a tree θ; missing fields are zero, the default ``W`` is uniform.

        Parameters
        ----------
        nx, nu : int
            State and input dimensions.
        n_scenarios : int, optional
            ``N_s``; inferred from ``W``/``logits``/``dA``/``dB``/``db`` when omitted.
        W : array_like, optional
            Probabilities, shape ``(N_s,)``, ``W_i > 0``, ``Σ W_i = 1`` (stored as
            ``logits = log W``). Exclusive with ``logits``.
        logits : array_like, optional
            Logits, shape ``(N_s,)``.
        dA, dB, db : array_like, optional
            Scenario offsets, shapes ``(N_s, nx, nx)``, ``(N_s, nx, nu)``, ``(N_s, nx)``.
        learnable : iterable of str or mapping
            Learnable entries (from :data:`lqmpc.THETA_FIELDS` and :data:`TREE_FIELDS`).
        **fields
            The :class:`~lqmpc.Theta` fields (``A``, ``B``, ``H_l``, …).

        Raises
        ------
        DimensionError
            A field of the wrong shape, or scenario counts that disagree.
        ParameterError
            ``W`` negative, zero, not summing to 1, or given together with ``logits``.
        """
        base = Theta.create(nx, nu, **fields)
        return cls.from_theta(base, n_scenarios=n_scenarios, W=W, logits=logits, dA=dA,
                              dB=dB, db=db, learnable=learnable)

    @classmethod
    def from_theta(
        cls,
        theta: Theta,
        *,
        n_scenarios: int | None = None,
        W: ArrayLike | None = None,
        logits: ArrayLike | None = None,
        dA: ArrayLike | None = None,
        dB: ArrayLike | None = None,
        db: ArrayLike | None = None,
        learnable: Any = None,
    ) -> TreeTheta:
        """Extend a nominal θ with scenarios (see :meth:`create` for the arguments).

        ``learnable`` defaults to ``theta.learnable`` (add ``"logits"`` to learn ``W``).
        """
        if not isinstance(theta, Theta):
            raise ParameterError(f"theta must be a lqmpc.Theta; got {type(theta).__name__}")
        if W is not None and logits is not None:
            raise ParameterError("give W or logits, not both")
        nx, nu = theta.nx, theta.nu
        ns = _infer_ns(n_scenarios, {"W": W, "logits": logits, "dA": dA, "dB": dB, "db": db})
        shapes = tree_shapes(nx, nu, ns)
        if logits is not None:
            lg = _check_tree_field("logits", np.atleast_1d(_as_float(logits, "logits")),
                                   shapes["logits"])
        else:
            Wv = np.full(ns, 1.0 / ns) if W is None else _check_W(W, ns)
            lg = readonly(np.log(Wv))
        values = {k: theta.values[k] for k in THETA_FIELDS}
        values["logits"] = lg
        for name, val in (("dA", dA), ("dB", dB), ("db", db)):
            values[name] = (readonly(np.zeros(shapes[name])) if val is None
                            else _check_tree_field(name, val, shapes[name]))
        if learnable is None:
            return cls._trusted(nx, nu, values, theta.learnable, theta.masks)
        return cls._trusted(nx, nu, values, learnable)

    # ------------------------------------------------------------------ access
    @property
    def n_scenarios(self) -> int:
        """Number of scenarios ``N_s``."""
        return int(self.values["logits"].shape[0])

    @property
    def W(self) -> Array:  # noqa: N802 - the paper's symbol
        """Scenario probabilities ``softmax(logits)``."""
        return softmax(self.values["logits"])

    @property
    def base(self) -> Theta:
        """The nominal :class:`~lqmpc.Theta` (shared model, costs, bounds; its learnable part)."""
        vals = {k: self.values[k] for k in THETA_FIELDS}
        learn = tuple(k for k in self.learnable if k in THETA_FIELDS)
        masks = {k: m for k, m in self.masks.items() if k in THETA_FIELDS}
        return Theta._trusted(self.nx, self.nu, vals, learn, masks, check=False)

    def scenario_model(self, i: int) -> tuple[Array, Array, Array]:
        """``(A_i, B_i, b_i)`` of scenario ``i``."""
        v = self.values
        return v["A"] + v["dA"][i], v["B"] + v["dB"][i], v["b"] + v["db"][i]

    def scenario_theta(self, i: int) -> Theta:
        """Nominal θ of scenario ``i`` (the shared fields with the model ``(A_i, B_i, b_i)``)."""
        vals = {k: self.values[k] for k in THETA_FIELDS}
        vals["A"], vals["B"], vals["b"] = self.scenario_model(i)
        return Theta._trusted(self.nx, self.nu, vals, (), {}, check=False)

    def __repr__(self) -> str:
        learn = ", ".join(
            f"{k}={np.array2string(self.values[k], precision=4)}" for k in self.learnable
        )
        w = np.array2string(self.W, precision=4)
        return (f"TreeTheta(nx={self.nx}, nu={self.nu}, n_scenarios={self.n_scenarios}, "
                f"W={w}, learnable: {learn})")

    def replace(  # type: ignore[override]
        self, *, learnable: Any = None, W: ArrayLike | None = None, **fields: ArrayLike,
    ) -> TreeTheta:
        """Return a copy with some fields (tree fields, ``W``, ``learnable``) replaced."""
        if W is not None:
            if "logits" in fields:
                raise ParameterError("give W or logits, not both")
            fields["logits"] = np.log(_check_W(W, self.n_scenarios))
        return super().replace(learnable=learnable, **fields)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python representation (lists), e.g. for JSON."""
        d = super().to_dict()
        d["n_scenarios"] = self.n_scenarios
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TreeTheta:
        """Inverse of :meth:`to_dict`."""
        vals = dict(data["values"])
        tree = {k: vals.pop(k) for k in TREE_FIELDS}
        learn: Any = list(data["learnable"])
        if data.get("masks"):
            learn = {**{k: True for k in learn},
                     **{k: np.asarray(m, dtype=bool) for k, m in data["masks"].items()}}
        return cls.create(int(data["nx"]), int(data["nu"]), learnable=learn, **tree, **vals)
