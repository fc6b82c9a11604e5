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

import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.params import ParamSet as Theta
from ..exceptions import DimensionError, ParameterError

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
]

Array = NDArray[np.float64]
#: A learning-rate schedule: step count -> learning rate.
Schedule = Callable[[int], float]


class GradientTransformation(NamedTuple):
    """A learning rule: a pure ``init``/``update`` pair.

    Attributes
    ----------
    init : callable
        ``init(params) -> state``.
    update : callable
        ``update(updates, state, params=None, hessian=None) -> (updates, state)``. ``hessian``
        is the Hessian (or an approximation) of the loss whose gradient the chain received;
        rules that do not need it ignore it.
    spec : dict or None
        What the rule is, for backends that implement it natively (the compiled loop of
        ``QLearning(backend="compiled")``): ``{"name": "sgd", "learning_rate": α}`` from
        :func:`sgd`, ``{"name": "newton", "learning_rate", "beta", "averaging", "growth"}``
        from :func:`newton`, ``{"name": "chain", "transforms": (...)}`` from :func:`chain`,
        ``{"name": "skip_nonfinite"}`` from :func:`skip_nonfinite`; None for other rules. It
        describes ``update``: a rule whose ``update`` is replaced (``_replace(update=...)``)
        must drop it.
    """

    init: Callable[[Array], Any]
    update: Callable[..., tuple[Array, Any]]
    spec: dict[str, Any] | None = None


class EmptyState(NamedTuple):
    """State of a stateless rule."""


class ScaleState(NamedTuple):
    """Number of updates taken (drives schedules)."""

    count: int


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


class ProjectionState(NamedTuple):
    """Number of steps :func:`project_spd` had to project."""

    projections: int


class RmsState(NamedTuple):
    """State of :func:`rms_normalised`: samples seen and the running sum of ``∇Q²``."""

    count: int
    sum_sq: Array


def _lr(learning_rate: float | Schedule, count: int) -> float:
    return float(learning_rate(count) if callable(learning_rate) else learning_rate)


def _check_lr(learning_rate: float | Schedule, name: str = "learning_rate") -> None:
    if callable(learning_rate):
        return
    lr = float(learning_rate)
    if not np.isfinite(lr) or lr <= 0:
        raise ParameterError(f"{name} must be a positive finite number; got {learning_rate!r}")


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


def regularised_cholesky(
    H: Array, *, beta: float = 1e-3, growth: float = 1.05, max_tries: int = 1000
) -> tuple[Array, float]:
    """Cholesky factor of ``H + τI`` with the smallest ``τ`` found by Nocedal & Wright Alg. 3.3.

    ``τ = 0`` is tried first when ``min(diag H) > 0``, otherwise ``τ = −min(diag H) + β``; on
    failure ``τ ← max(growth·τ, β)``.

    Returns
    -------
    L : ndarray
        Lower-triangular factor, ``L Lᵀ = H + τ I`` (Fortran-ordered, upper part zero).
    tau : float
        The shift used.

    Raises
    ------
    ParameterError
        ``H`` is not finite or no shift worked within ``max_tries``.
    """
    H = np.asarray(H, dtype=float)
    if not np.isfinite(H).all():
        raise ParameterError("the Hessian contains NaN or inf")
    dmin = float(H.diagonal().min()) if H.size else 1.0
    tau = 0.0 if dmin > 0 else -dmin + beta
    potrf = _lapack().dpotrf
    step = H.shape[0] + 1
    for _ in range(max_tries):
        M = np.array(H, order="F")
        if tau != 0.0:  # adding 0 changes no entry (the diagonal is then > 0)
            M.T.flat[::step] += tau
        c, info = potrf(M, lower=1, clean=1, overwrite_a=1)
        if info == 0:
            return c, tau
        tau = max(growth * tau, beta)
    raise ParameterError(f"could not make the Hessian positive definite in {max_tries} shifts")


@functools.cache
def _lapack():
    from scipy.linalg import lapack

    return lapack


def _potrs(L: Array, b: Array) -> Array:
    x, info = _lapack().dpotrs(L, b, lower=1)
    if info != 0:  # pragma: no cover - only for invalid arguments
        raise ParameterError(f"LAPACK dpotrs failed (info={info})")
    return x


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


class InverseTime(NamedTuple):
    """The Robbins–Monro schedule ``count -> scale / (1 + count/κ)`` (a callable).

    ``Σ_k 1/(1 + k/κ)`` diverges and ``Σ_k 1/(1 + k/κ)²`` converges, the conditions of a
    stochastic-approximation step size; κ is the length of the initial phase at full step.
    """

    kappa: float
    scale: float = 1.0

    def __call__(self, count: int) -> float:
        """Return the factor at update ``count`` (0-based)."""
        return self.scale / (1.0 + count / self.kappa)


def inverse_time(kappa: float, scale: float = 1.0) -> InverseTime:
    """Return the schedule ``count -> scale / (1 + count/κ)`` (see :class:`InverseTime`).

    Examples
    --------
    >>> inverse_time(1000.0)(3000)
    0.25
    """
    if not (np.isfinite(kappa) and kappa > 0):
        raise ParameterError(f"kappa must be finite and > 0; got {kappa!r}")
    if not (np.isfinite(scale) and scale > 0):
        raise ParameterError(f"scale must be finite and > 0; got {scale!r}")
    return InverseTime(float(kappa), float(scale))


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
