"""Safeguarding rules on the step: clipping, trust region, bounds, projections."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.params import ParamSet as Theta
from ..exceptions import DimensionError, ParameterError
from ._transform import EmptyState, GradientTransformation

__all__ = [
    "clip", "clip_by_norm", "project_box", "project_spd", "ProjectionState", "trust_region",
    "TrustRegionState", "trust_radius", "scale", "bounds", "bound_vectors", "Bounds",
]

Array = NDArray[np.float64]


class ProjectionState(NamedTuple):
    """Number of steps :func:`project_spd` had to project."""

    __module__ = "lqmpc.learning.rules"  # its public home (pickles, checkpoints)

    projections: int


# ---------------------------------------------------------------------- safeguards


def clip(max_delta: float) -> GradientTransformation:
    """Clip every entry of the step to ``[−max_delta, max_delta]``."""
    if not float(max_delta) > 0:
        raise ParameterError(f"max_delta must be positive; got {max_delta!r}")

    def init(params):
        del params
        return EmptyState()

    def update(updates, state, params=None, hessian=None):
        del params, hessian
        return np.clip(updates, -max_delta, max_delta), state

    return GradientTransformation(init, update)


def clip_by_norm(max_norm: float) -> GradientTransformation:
    """Scale the step down so that its Euclidean norm is at most ``max_norm``."""
    if not float(max_norm) > 0:
        raise ParameterError(f"max_norm must be positive; got {max_norm!r}")

    def init(params):
        del params
        return EmptyState()

    def update(updates, state, params=None, hessian=None):
        del params, hessian
        n = float(np.linalg.norm(updates))
        if n > max_norm:
            updates = updates * (max_norm / n)
        return updates, state

    return GradientTransformation(init, update)


def project_box(lower: ArrayLike, upper: ArrayLike) -> GradientTransformation:
    """Change the step so that ``params + step`` lies in ``[lower, upper]`` (parameter bounds).

    Parameters
    ----------
    lower, upper : array_like
        Bounds on the flat θ (``±inf`` for none); scalars broadcast.
    """
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
        raise ParameterError("project_box needs lower ≤ upper without NaN")

    def init(params):
        p = np.asarray(params, dtype=float)
        for name, b in (("lower", lo), ("upper", hi)):
            if b.ndim and b.shape != p.shape:
                raise DimensionError(f"{name} must have shape {p.shape}; got {b.shape}")
        return EmptyState()

    def update(updates, state, params=None, hessian=None):
        del hessian
        if params is None:
            raise ParameterError("project_box needs params in update()")
        return np.clip(params + updates, lo, hi) - params, state

    return GradientTransformation(init, update)


def project_spd(
    theta: Theta, fields: Sequence[str] = ("H_lam", "H_l", "H_Vf"), *, min_eigenvalue: float = 1e-6
) -> GradientTransformation:
    """Keep designated symmetric θ fields positive definite by eigenvalue projection.

    After the step, every learnable field of ``fields`` (a square block of the flat θ) whose
    symmetric part has an eigenvalue below ``min_eigenvalue`` is replaced by the nearest
    matrix in Frobenius norm with that spectrum bound, and the step is changed accordingly; a
    step that keeps every block positive definite passes unchanged. The state counts the
    projected steps (:class:`ProjectionState`). The paper checks ``H_l, H_Vf ≻ 0`` at every
    step of its evaporation example.

    Parameters
    ----------
    theta : Theta
        Template giving the layout of the flat vector (its ``learnable``).
    fields : sequence of str
        Symmetric fields to keep positive definite (those not learnable are ignored).
    min_eigenvalue : float
        Lower bound on the eigenvalues.
    """
    blocks = []
    i = 0
    for k in theta.learnable:
        arr = theta[k]
        if k in fields:
            if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
                raise ParameterError(f"project_spd: θ field {k} is not a square matrix")
            blocks.append((i, arr.shape[0]))
        i += arr.size
    n_total = theta.n_learnable

    def init(params):
        if np.asarray(params).shape != (n_total,):
            raise DimensionError(f"params must have shape ({n_total},) to match theta")
        return ProjectionState(0)

    def update(updates, state, params=None, hessian=None):
        del hessian
        if params is None:
            raise ParameterError("project_spd needs params in update()")
        if not blocks:
            return updates, state
        new = params + updates
        projected = False
        for start, m in blocks:
            M = new[start : start + m * m].reshape(m, m)
            M = 0.5 * (M + M.T)
            lam, V = np.linalg.eigh(M)
            if lam.min() < min_eigenvalue:
                M = (V * np.maximum(lam, min_eigenvalue)) @ V.T
                new[start : start + m * m] = (0.5 * (M + M.T)).ravel()
                projected = True
        if not projected:
            return updates, state
        count = getattr(state, "projections", 0)
        return new - params, ProjectionState(count + 1)

    return GradientTransformation(init, update, {"name": "project_spd"})


class TrustRegionState(NamedTuple):
    """Number of steps :func:`trust_region` (or :func:`bounds`) had to change."""

    __module__ = "lqmpc.learning.rules"  # its public home (pickles, checkpoints)

    clipped: int


def trust_radius(params: Array, relative: float | None, absolute: ArrayLike) -> Array:
    """Return the radius ``r_i = max(relative·|θ_i|, absolute_i)`` of :func:`trust_region`."""
    r = np.broadcast_to(np.asarray(absolute, dtype=float), np.shape(params))
    if relative is not None:
        r = np.maximum(relative * np.abs(params), r)
    return r


def trust_region(relative: float | None = 0.1, absolute: ArrayLike = 0.0
                 ) -> GradientTransformation:
    r"""Bound every entry of the step: ``|Δθ_i| ≤ max(relative·|θ_i|, absolute_i)``.

    The relative part is mpcrl's ``max_percentage_update``; the absolute part lets an entry
    that is zero (or small) move at all. A step inside the region passes unchanged; a step
    outside is clipped entry by entry (its direction changes only in the clipped entries)
    and counted (:class:`TrustRegionState`).

    Parameters
    ----------
    relative : float or None
        Largest relative change per update (None: absolute bound only).
    absolute : float or array_like
        Smallest radius per entry (``≥ 0``; scalar or one per learnable entry).

    Examples
    --------
    >>> import numpy as np
    >>> rule = trust_region(0.1, 0.01)
    >>> params = np.array([2.0, 0.0])
    >>> step, state = rule.update(np.array([1.0, -1.0]), rule.init(params), params)
    >>> step, state.clipped
    (array([ 0.2 , -0.01]), 1)
    """
    if relative is not None and not (np.isfinite(relative) and relative > 0):
        raise ParameterError(f"relative must be finite and > 0 (or None); got {relative!r}")
    ab = np.asarray(absolute, dtype=float)
    if np.any(~np.isfinite(ab)) or np.any(ab < 0):
        raise ParameterError(f"absolute must be finite and ≥ 0; got {absolute!r}")
    if relative is None and not np.any(ab > 0):
        raise ParameterError("trust_region needs relative > 0 or absolute > 0")

    def init(params):
        if ab.ndim and ab.shape != np.shape(params):
            raise DimensionError(f"absolute must have shape {np.shape(params)}; got {ab.shape}")
        return TrustRegionState(0)

    def update(updates, state, params=None, hessian=None):
        del hessian
        if params is None:
            raise ParameterError("trust_region needs params in update()")
        r = trust_radius(params, relative, ab)
        out = np.clip(updates, -r, r)
        if np.array_equal(out, updates):
            return updates, state
        return out, TrustRegionState(state.clipped + 1)

    return GradientTransformation(init, update, {"name": "trust_region", "relative": relative,
                                                 "absolute": ab})


def scale(factors: ArrayLike) -> GradientTransformation:
    """Multiply the step by fixed per-entry ``factors`` (e.g. the magnitudes of θ's entries).

    Chained after :func:`adam` or :func:`rmsprop`, whose steps are about ``α`` per entry, it
    makes the step of entry ``i`` about ``α · factors_i``.
    """
    f = np.asarray(factors, dtype=float)
    if np.any(~np.isfinite(f)) or np.any(f <= 0):
        raise ParameterError("factors must be finite and > 0")

    def init(params):
        if f.ndim and f.shape != np.shape(params):
            raise DimensionError(f"factors must have shape {np.shape(params)}; got {f.shape}")
        return EmptyState()

    def update(updates, state, params=None, hessian=None):
        del params, hessian
        return updates * f, state

    return GradientTransformation(init, update, {"name": "scale"})


Bounds = Mapping[str, tuple[float | None, float | None]]


def bound_vectors(theta: Theta, spec: Bounds) -> tuple[Array, Array]:
    """Lower and upper bounds on the flat θ from bounds by field or entry label.

    Parameters
    ----------
    theta : ParamSet
        Layout of the flat vector.
    spec : mapping
        ``{name: (lower, upper)}`` where ``name`` is a learnable field (``"A"``: every learnable
        entry of it) or an entry label (``"A[0,1]"``, see ``theta.labels()``); None means
        unbounded. An entry label overrides its field's bounds.

    Raises
    ------
    ParameterError
        A name that is not a learnable field or label, or ``lower > upper``.
    """
    labels = theta.labels()
    lo = np.full(len(labels), -np.inf)
    hi = np.full(len(labels), np.inf)
    fields = [lab.split("[")[0] for lab in labels]
    # fields first, then single entries, so that an entry's bounds override its field's
    for name in sorted(spec, key=lambda k: "[" in k):
        pair = spec[name]
        if name in labels:
            idx = [labels.index(name)]
        else:
            idx = [i for i, f in enumerate(fields) if f == name]
        if not idx:
            raise ParameterError(
                f"bounds name {name!r} is not a learnable θ field or entry; learnable: "
                f"{sorted(set(fields))} (entries like {labels[0]!r})")
        low = -np.inf if pair[0] is None else float(pair[0])
        high = np.inf if pair[1] is None else float(pair[1])
        if np.isnan(low) or np.isnan(high) or low > high:
            raise ParameterError(f"bounds of {name!r} must satisfy lower ≤ upper; got {pair!r}")
        lo[idx], hi[idx] = low, high
    return lo, hi


def bounds(theta: Theta, spec: Bounds) -> GradientTransformation:
    """Keep ``θ + step`` inside per-entry bounds by field or label (see :func:`bound_vectors`).

    The projected steps are counted (:class:`TrustRegionState`).

    Examples
    --------
    >>> import numpy as np
    >>> from lqmpc import Theta
    >>> th = Theta.create(1, 1, A=[[0.9]], learnable=("A", "b"))
    >>> rule = bounds(th, {"A": (None, 0.95)})
    >>> rule.update(np.array([0.2, 0.2]), rule.init(th.flatten()), th.flatten())[0]
    array([0.05, 0.2 ])
    """
    lo, hi = bound_vectors(theta, spec)

    def init(params):
        if np.shape(params) != lo.shape:
            raise DimensionError(f"params must have shape {lo.shape} to match theta")
        return TrustRegionState(0)

    def update(updates, state, params=None, hessian=None):
        del hessian
        if params is None:
            raise ParameterError("bounds needs params in update()")
        new = np.clip(params + updates, lo, hi)
        if np.array_equal(new, params + updates):
            return updates, state
        return new - params, TrustRegionState(state.clipped + 1)

    return GradientTransformation(init, update, {"name": "bounds", "lower": lo, "upper": hi})

