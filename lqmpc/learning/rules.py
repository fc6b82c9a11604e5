r"""Small composable learning rules on the flat θ vector (optax-style ``init``/``update`` pairs).

A rule is a :class:`GradientTransformation`: ``init(params) -> state`` and
``update(updates, state, params, hessian=None) -> (updates, state)``. The first rule of a
:func:`chain` receives the *gradient of a loss to minimise* and every rule hands its output
(a step, in the end) to the next; :func:`apply_updates` adds the final step to θ. States are
immutable NamedTuples, so a rule's state can be checkpointed and restored exactly.

For the TD rules of ``eq:Qlearning:OnPolicy`` the loss of one sample is ``½ τ²`` with the target
``L + γ V(s₊)`` held fixed (a semi-gradient), so

.. math::

    g = -τ\, ∇_θ Q_θ(s, a), \qquad
    H = ∇_θ Q_θ ∇_θ Q_θ^\top - τ\, ∇^2_θ Q_θ,

and ``sgd(α)`` turns ``g`` into the paper's ``θ ← θ + α τ ∇θQθ``
(``eq:Qlearning:OnPolicy:Update``), while :func:`newton` takes the regularised second-order
(LSTD-type, the remedy suggested in the paper's conclusions) step ``-α H⁻¹ g``.
:func:`td_gradient` and :func:`td_hessian` build ``g`` and ``H``.

Examples
--------
>>> import numpy as np
>>> from lqmpc.learning import rules
>>> rule = rules.chain(rules.sgd(0.1), rules.clip_by_norm(0.05))
>>> params = np.zeros(2)
>>> state = rule.init(params)
>>> step, state = rule.update(np.array([-1.0, 0.0]), state, params)
>>> rules.apply_updates(params, step)
array([0.05, 0.  ])
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..exceptions import DimensionError, ParameterError
from ._adaptive import (
    AdamState,
    RmsPropState,
    RmsState,
    adam,
    normalised_step,
    rms_normalised,
    rmsprop,
)
from ._guards import (
    Bounds,
    ProjectionState,
    TrustRegionState,
    bound_vectors,
    bounds,
    clip,
    clip_by_norm,
    project_box,
    project_spd,
    scale,
    trust_radius,
    trust_region,
)
from ._linalg import potrs as _potrs
from ._linalg import regularised_cholesky
from ._transform import EmptyState, GradientTransformation, ScaleState
from ._transform import check_lr as _check_lr
from ._transform import lr_at as _lr
from .schedules import InverseTime, Schedule, inverse_time

__all__ = [
    "GradientTransformation",
    "Schedule",
    "ScaleState",
    "NewtonState",
    "SkipState",
    "EmptyState",
    "chain",
    "apply_updates",
    "td_gradient",
    "td_hessian",
    "sgd",
    "newton",
    "clip",
    "clip_by_norm",
    "project_box",
    "project_spd",
    "ProjectionState",
    "skip_nonfinite",
    "regularised_cholesky",
    "scale_by_schedule",
    "inverse_time",
    "InverseTime",
    "rms_normalised",
    "RmsState",
    "normalised_step",
    "adam",
    "AdamState",
    "rmsprop",
    "RmsPropState",
    "scale",
    "trust_region",
    "TrustRegionState",
    "bounds",
    "bound_vectors",
    "trust_radius",
    "Bounds",
]

Array = NDArray[np.float64]


class NewtonState(NamedTuple):
    """State of :func:`newton`.

    Attributes
    ----------
    count : int
        Updates taken.
    hessian : ndarray or None
        Running (exponentially averaged) Hessian, None before the first update.
    shift : float
        Multiple of the identity added by the last regularised factorisation.
    """

    count: int
    hessian: Array | None
    shift: float


class SkipState(NamedTuple):
    """Number of updates :func:`skip_nonfinite` discarded."""

    skipped: int


# ---------------------------------------------------------------------- composition


def chain(*transforms: GradientTransformation) -> GradientTransformation:
    """Compose rules left to right; the state is the tuple of their states.

    Parameters
    ----------
    *transforms : GradientTransformation
        Rules applied in order; each receives the previous one's output.
    """

    def init(params: Array) -> tuple:
        return tuple(t.init(params) for t in transforms)

    def update(updates, state, params=None, hessian=None):
        new_states = []
        for t, s in zip(transforms, state, strict=True):
            updates, s = t.update(updates, s, params, hessian)
            new_states.append(s)
        return updates, tuple(new_states)

    return GradientTransformation(init, update, {"name": "chain", "transforms": transforms})


def apply_updates(params: Array, updates: Array) -> Array:
    """Return ``params + updates`` (a new array)."""
    return np.asarray(params, dtype=float) + updates


# ---------------------------------------------------------------------- TD losses


def td_gradient(td_error: float, grad_q: Array) -> Array:
    """Semi-gradient ``−τ ∇θQθ`` of the TD loss ``½τ²`` (``eq:TDError:OnPolicy``)."""
    return -float(td_error) * grad_q


def td_hessian(td_error: float, grad_q: Array, hess_q: Array | None = None) -> Array:
    """Hessian ``∇Q∇Qᵀ − τ∇²Q`` of the TD loss ``½τ²`` with the target held fixed.

    Parameters
    ----------
    td_error : float
        ``τ = L + γV(s₊) − Q(s, a)``.
    grad_q : ndarray, shape (n,)
        ``∇θQθ(s, a)``.
    hess_q : ndarray, shape (n, n), optional
        ``∇²θQθ(s, a)``; omitted means zero, which is exact for ``∂²ℒ/∂θ²`` of the linear MPC
        (its Lagrangian is affine in θ at fixed primal-dual variables) and is the
        Gauss–Newton approximation of the full Hessian (mpcrl's ``hessian_type="approx"``).
    """
    H = np.outer(grad_q, grad_q)
    if hess_q is not None:
        H -= float(td_error) * np.asarray(hess_q, dtype=float)
    return H


# ---------------------------------------------------------------------- first-order


def sgd(learning_rate: float | Schedule) -> GradientTransformation:
    """Gradient descent: ``updates ← −α · updates``.

    With ``updates = td_gradient(τ, ∇Q)`` this is ``eq:Qlearning:OnPolicy:Update``.

    Parameters
    ----------
    learning_rate : float or callable
        ``α > 0`` or a schedule ``count -> α``.
    """
    _check_lr(learning_rate)

    def init(params):
        del params
        return ScaleState(0)

    def update(updates, state, params=None, hessian=None):
        del params, hessian
        return -_lr(learning_rate, state.count) * updates, ScaleState(state.count + 1)

    return GradientTransformation(init, update, {"name": "sgd", "learning_rate": learning_rate})

# ---------------------------------------------------------------------- second-order


def newton(
    learning_rate: float | Schedule,
    *,
    beta: float = 1e-3,
    averaging: float = 0.0,
    growth: float = 1.05,
) -> GradientTransformation:
    """Regularised Newton step ``−α (H + τI)⁻¹ g`` (second-order / LSTD-type Q-learning).

    ``H`` comes from ``update(..., hessian=H)`` (see :func:`td_hessian`), optionally averaged
    over samples (``H̄ ← averaging·H̄ + (1 − averaging)·H``, bias-corrected by
    ``1 − averagingᵗ`` so that early steps use the mean of the samples so far; the state holds
    the uncorrected ``H̄``). ``τ`` is the smallest shift
    that makes ``H̄ + τI`` positive definite (:func:`regularised_cholesky`). With
    ``H = ∇Q∇Qᵀ`` (rank one) and ``averaging = 0`` the step is
    ``α τ_TD ∇Q / (‖∇Q‖² + τ)``: a normalised TD step, mpcrl's ``NewtonMethod`` on its
    ``LstdQLearningAgent`` with one sample per update.

    Parameters
    ----------
    learning_rate : float or callable
        ``α > 0`` or a schedule.
    beta : float
        Smallest shift of the regularisation.
    averaging : float
        Exponential averaging factor in ``[0, 1)`` of the Hessian (0: this sample only).
    growth : float
        Growth factor of the shift.
    """
    _check_lr(learning_rate)
    if not 0.0 <= averaging < 1.0:
        raise ParameterError(f"averaging must lie in [0, 1); got {averaging!r}")

    def init(params):
        del params
        return NewtonState(0, None, 0.0)

    def update(updates, state, params=None, hessian=None):
        del params
        if hessian is None:
            raise ParameterError("newton needs the loss Hessian: call update(..., hessian=H)")
        H = hessian if type(hessian) is np.ndarray and hessian.dtype == np.float64 else \
            np.asarray(hessian, dtype=float)
        if H.shape != (updates.size, updates.size):
            raise DimensionError(
                f"hessian must have shape ({updates.size}, {updates.size}); got {H.shape}"
            )
        Hbar = H
        if averaging > 0:
            prev = np.zeros_like(H) if state.hessian is None else state.hessian
            Hbar = averaging * prev + (1.0 - averaging) * H
            # bias correction (as in Adam): the average of the samples seen so far
            H = Hbar / (1.0 - averaging ** (state.count + 1))
        L, tau = regularised_cholesky(H, beta=beta, growth=growth)
        d = _potrs(L, updates)  # (L Lᵀ) d = g
        step = -_lr(learning_rate, state.count) * d
        return step, NewtonState(state.count + 1, Hbar if averaging > 0 else None, tau)

    spec = {"name": "newton", "learning_rate": learning_rate, "beta": beta,
            "averaging": averaging, "growth": growth}
    return GradientTransformation(init, update, spec)

def skip_nonfinite() -> GradientTransformation:
    """Replace a step with NaN/inf entries by zero and count it (so θ never becomes NaN)."""

    def init(params):
        del params
        return SkipState(0)

    def update(updates, state, params=None, hessian=None):
        del params, hessian
        if np.all(np.isfinite(updates)):
            return updates, state
        return np.zeros_like(updates), SkipState(state.skipped + 1)

    return GradientTransformation(init, update, {"name": "skip_nonfinite"})


# ---------------------------------------------------------------------- schedules


def scale_by_schedule(schedule: Schedule) -> GradientTransformation:
    """Multiply the step by ``schedule(count)``, ``count`` the updates taken before.

    Chained after a rule it turns a constant step into a schedule, e.g.
    ``chain(sgd(α), scale_by_schedule(inverse_time(1e4)))`` steps ``α/(1 + k/10⁴)``.
    """
    if not callable(schedule):
        raise ParameterError(f"schedule must be callable (count -> factor); got {schedule!r}")

    def init(params):
        del params
        return ScaleState(0)

    def update(updates, state, params=None, hessian=None):
        del params, hessian
        return updates * float(schedule(state.count)), ScaleState(state.count + 1)

    return GradientTransformation(init, update, {"name": "scale_by_schedule",
                                                 "schedule": schedule})

