"""Adaptive first-order rules: Adam, RMSprop, the RMS-normalised and the normalised step."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import DimensionError, ParameterError
from ._transform import GradientTransformation, ScaleState
from ._transform import check_lr as _check_lr
from ._transform import lr_at as _lr
from .schedules import Schedule

__all__ = [
    "adam", "AdamState", "rmsprop", "RmsPropState", "rms_normalised", "RmsState",
    "normalised_step",
]

Array = NDArray[np.float64]


class RmsState(NamedTuple):
    """State of :func:`rms_normalised`: samples seen and the running sum of ``∇Q²``."""

    __module__ = "lqmpc.learning.rules"  # its public home (pickles, checkpoints)

    count: int
    sum_sq: Array


class AdamState(NamedTuple):
    """State of :func:`adam`: updates taken, first and second moment estimates."""

    __module__ = "lqmpc.learning.rules"  # its public home (pickles, checkpoints)

    count: int
    mu: Array
    nu: Array


class RmsPropState(NamedTuple):
    """State of :func:`rmsprop`: updates taken and the running mean of ``g²``."""

    __module__ = "lqmpc.learning.rules"  # its public home (pickles, checkpoints)

    count: int
    nu: Array


def adam(learning_rate: float | Schedule, *, b1: float = 0.9, b2: float = 0.999,
         eps: float = 1e-8) -> GradientTransformation:
    r"""Adam (Kingma & Ba): ``Δθ = −α m̂ / (√v̂ + ε)`` with bias-corrected moments of ``g``.

    ``m ← b₁ m + (1 − b₁) g``, ``v ← b₂ v + (1 − b₂) g²``, ``m̂ = m/(1 − b₁ᵗ)``,
    ``v̂ = v/(1 − b₂ᵗ)`` (optax's ``scale_by_adam`` followed by ``−α``). Each entry moves by
    about ``α`` per update whatever the scale of its gradient, which makes the step size
    independent of the cost's and the gradient's units; chain :func:`scale` to give each
    entry its own size.

    Parameters
    ----------
    learning_rate : float or callable
        ``α`` or a schedule (:mod:`lqmpc.learning.schedules`).
    b1, b2 : float
        Decay rates of the moments, in ``[0, 1)``.
    eps : float
        Added to ``√v̂``.

    Examples
    --------
    >>> import numpy as np
    >>> rule = adam(0.1)
    >>> step, state = rule.update(np.array([-3.0, 1e-2]), rule.init(np.zeros(2)))
    >>> np.round(step, 4)
    array([ 0.1, -0.1])
    """
    _check_lr(learning_rate)
    for name, b in (("b1", b1), ("b2", b2)):
        if not 0.0 <= b < 1.0:
            raise ParameterError(f"{name} must lie in [0, 1); got {b!r}")

    def init(params):
        z = np.zeros(np.shape(params))
        return AdamState(0, z, z.copy())

    def update(updates, state, params=None, hessian=None):
        del params, hessian
        g = np.asarray(updates, dtype=float)
        t = state.count + 1
        mu = b1 * state.mu + (1.0 - b1) * g
        nu = b2 * state.nu + (1.0 - b2) * g * g
        m_hat = mu / (1.0 - b1**t)
        v_hat = nu / (1.0 - b2**t)
        step = -_lr(learning_rate, state.count) * m_hat / (np.sqrt(v_hat) + eps)
        return step, AdamState(t, mu, nu)

    return GradientTransformation(init, update, {"name": "adam", "learning_rate": learning_rate,
                                                 "b1": b1, "b2": b2, "eps": eps})


def rmsprop(learning_rate: float | Schedule, *, decay: float = 0.9,
            eps: float = 1e-8) -> GradientTransformation:
    r"""RMSprop: ``Δθ = −α g / (√v + ε)``, ``v ← decay·v + (1 − decay) g²`` (``v₀ = 0``).

    As optax's ``rmsprop`` (no bias correction, so the first steps are larger than ``α``:
    ``1/√(1 − decay)`` times at the first).

    Parameters
    ----------
    learning_rate : float or callable
        ``α`` or a schedule.
    decay : float
        Decay of the running mean, in ``[0, 1)``.
    eps : float
        Added to ``√v``.
    """
    _check_lr(learning_rate)
    if not 0.0 <= decay < 1.0:
        raise ParameterError(f"decay must lie in [0, 1); got {decay!r}")

    def init(params):
        return RmsPropState(0, np.zeros(np.shape(params)))

    def update(updates, state, params=None, hessian=None):
        del params, hessian
        g = np.asarray(updates, dtype=float)
        nu = decay * state.nu + (1.0 - decay) * g * g
        step = -_lr(learning_rate, state.count) * g / (np.sqrt(nu) + eps)
        return step, RmsPropState(state.count + 1, nu)

    return GradientTransformation(init, update, {"name": "rmsprop",
                                                 "learning_rate": learning_rate,
                                                 "decay": decay, "eps": eps})


# ---------------------------------------------------------------------- scaled rules


def rms_normalised(learning_rate: float | Schedule, scales: ArrayLike,
                   td_scale: float = 1.0) -> GradientTransformation:
    r"""Step by a fixed relative size per entry: ``Δθ_i = α (τ/τ_s) (g_i / rms_i) s_i``.

    For the TD loss: ``updates = −τ g`` (:func:`td_gradient`, ``g = ∇θQ``) and the TD Hessian
    ``H = ∇Q∇Qᵀ`` (``second_order=True``), whose diagonal ``g_i²`` gives the running
    root-mean-square ``rms_i = √(mean g_i²)`` (a diagonal Gauss–Newton preconditioner, like
    RMSprop's). ``s_i`` is the magnitude of entry ``i``, ``τ_s`` a fixed cost scale, so a
    step moves an entry by at most about ``α |τ|/τ_s`` of its own size. The evaporator's
    batch Q-learning (:mod:`lqmpc.experiments.evaporator`) uses it with the paper's
    ``α = 10⁻⁴``.

    Parameters
    ----------
    learning_rate : float or callable
        ``α`` or a schedule ``count -> α``.
    scales : array_like
        ``s_i`` (positive), one per learnable entry.
    td_scale : float
        ``τ_s > 0``.
    """
    _check_lr(learning_rate)
    sc = np.asarray(scales, dtype=float)
    if sc.ndim != 1 or not np.all(np.isfinite(sc)) or np.any(sc <= 0):
        raise ParameterError("scales must be a vector of positive finite numbers")
    if not (np.isfinite(td_scale) and td_scale > 0):
        raise ParameterError(f"td_scale must be finite and > 0; got {td_scale!r}")

    def init(params):
        if np.asarray(params).shape != sc.shape:
            raise DimensionError(f"params must have shape {sc.shape} to match scales")
        return RmsState(0, np.zeros_like(sc))

    def update(updates, state, params=None, hessian=None):
        del params
        if hessian is None:
            raise ParameterError("rms_normalised needs the TD Hessian: use second_order=True")
        H = np.asarray(hessian, dtype=float)
        if H.shape != (sc.size, sc.size):
            raise DimensionError(f"hessian must have shape ({sc.size}, {sc.size}); got {H.shape}")
        sq = state.sum_sq + np.diag(H)
        count = state.count + 1
        rms = np.sqrt(sq / count)
        with np.errstate(invalid="ignore", divide="ignore"):
            direction = np.where(rms > 0, -np.asarray(updates) / rms, 0.0)
        lr = _lr(learning_rate, state.count)
        return lr * direction * sc / td_scale, RmsState(count, sq)

    return GradientTransformation(init, update, {"name": "rms_normalised"})


def normalised_step(learning_rate: float | Schedule, scales: ArrayLike
                    ) -> GradientTransformation:
    r"""Step by a fixed length in normalised coordinates: ``Δθ = −α (ĝ/‖ĝ‖) ∘ s``, ``ĝ = g ∘ s``.

    ``η = θ / s`` moves by exactly ``α`` (Euclidean) along ``−∂J/∂η``: the step of the
    evaporator's batch deterministic policy gradient. A zero or non-finite gradient gives a
    zero step.

    Parameters
    ----------
    learning_rate : float or callable
        ``α`` or a schedule.
    scales : array_like
        ``s_i > 0``.
    """
    _check_lr(learning_rate)
    sc = np.asarray(scales, dtype=float)
    if sc.ndim != 1 or not np.all(np.isfinite(sc)) or np.any(sc <= 0):
        raise ParameterError("scales must be a vector of positive finite numbers")

    def init(params):
        del params
        return ScaleState(0)

    def update(updates, state, params=None, hessian=None):
        del params, hessian
        g_eta = np.asarray(updates, dtype=float) * sc
        norm = float(np.linalg.norm(g_eta))
        if not (np.isfinite(norm) and norm > 0):
            return np.zeros_like(g_eta), ScaleState(state.count + 1)
        alpha = _lr(learning_rate, state.count)
        return -(alpha * (g_eta / norm) * sc), ScaleState(state.count + 1)

    return GradientTransformation(init, update, {"name": "normalised_step"})
