r"""Deterministic policy gradient actor–critic on an MPC scheme (``eq:PiGrad``).

The actor is the scheme's policy ``πθ``; its sensitivity ``J = ∇θπθ(s)`` (shape
``(n_θ, nu)``, ``eq:dpolicy_dtheta``) comes from the scheme's
:meth:`~lqmpc.core.scheme.Scheme.policy_sensitivity`. The critic estimates ``∇aQ(s, πθ(s))``;
the actor steps along ``−∇θJ ≈ −E[J ∇aQ_w]`` (``L`` is a *cost*; the paper's "+" is the
reward convention of Silver et al.). Two critics:

* :class:`CompatibleCritic` — the online TD actor–critic after ``eq:PiGrad``: compatible
  features ``ψ = J (a − πθ(s))``, ``Q_w(s, a) = ψᵀw + vᵀφ(s)``, TD(0) steps on ``w, v`` every
  step, and the actor step ``J Jᵀ w``.
* :class:`LSTDCritic` — the batch form (the remedy the paper's last paragraph suggests for
  its evaporator): ``Q_w(s, a) = vᵀφ(s) + (a − πθ(s))ᵀ W φ₁(s)`` fitted by LSTD(0) on a batch
  of samples, an advantage linear in the action so that ``∇aQ_w(s) = W φ₁(s)``; the actor
  takes one step per batch along the batch mean of ``J_k W φ₁(s_k)``.

Two actor steps: the plain gradient estimate fed to a rule (``actor_step="gradient"``), or the
natural step of :func:`natural_policy_step` (``"natural"``, an :class:`LSTDCritic`): the
gradient preconditioned by the Fisher information of the exploring policy, of a fixed length
in action space (the greedy actions move by ``β`` exploration standard deviations, RMS). The
default agent ``DPGActorCritic(env, mpc, θ)`` is the LSTD critic with the natural step (see
:class:`DPGActorCritic`).

When the actor steps is the agent's :class:`~lqmpc.learning.update.UpdateStrategy` (every step
after ``actor_delay`` for the compatible critic; every batch for the LSTD critic). The next
action is planned with the θ in force after the step's update.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from ..core.params import ParamSet
from ..core.scheme import Scheme, is_usable
from ..exceptions import DifferentiationError, DivergenceError, ParameterError
from . import compiled as _compiled
from . import compiled_dpg as _compiled_dpg
from . import rules as _rules
from .base import Agent
from .defaults import (
    DEFAULT_ACTOR_LEARNING_RATE,
    DEFAULT_DPG_BATCH,
    DEFAULT_NATURAL_RIDGE,
    DEFAULT_NATURAL_STEP,
    default_rule,
    natural_actor_rule,
)
from .evaluate import LineSearch
from .exploration import Exploration, gaussian
from .history import FLAG_FAILED_SOLVE, FLAG_SAFEGUARD, FLAG_SKIPPED, FLAG_UPDATED, StepRecord
from .safeguards import Safeguards, field_scales
from .update import UpdateStrategy, as_strategy

__all__ = [
    "DPGActorCritic",
    "CompatibleCritic",
    "LSTDCritic",
    "quadratic_features",
    "affine_features",
    "fit_lstd_critic",
    "natural_policy_step",
]

Array = NDArray[np.float64]
Features = Callable[[Array], Array]


@functools.cache
def _upper(n: int) -> tuple[Array, Array]:
    """Return the row and column indices of ``i ≤ j`` for ``n`` (``np.triu_indices``, cached)."""
    return np.triu_indices(n)


def quadratic_features(s: Array) -> Array:
    """``φ(s) = [1, s, s_i s_j (i ≤ j)]``: features of the critic's baseline ``V_v(s) = vᵀφ(s)``."""
    s = np.asarray(s, dtype=float)
    i, j = _upper(s.size)
    out = np.empty(1 + s.size + i.size)
    out[0] = 1.0
    out[1:1 + s.size] = s
    np.multiply(s[i], s[j], out=out[1 + s.size:])
    return out


def affine_features(s: Array) -> Array:
    """``φ₁(s) = [1, s]``: the advantage features of :class:`LSTDCritic` by default."""
    return np.concatenate([[1.0], np.asarray(s, dtype=float)])


def fit_lstd_critic(phi: Array, phi_next: Array, psi: Array, cost: Array, gamma: float,
                    ridge: float = 1e-9) -> tuple[Array, Array]:
    """LSTD(0) fit of ``Q_w(s, a) = vᵀφ(s) + wᵀψ(s, a)`` with ``Q_w(s', π(s')) = vᵀφ(s')``.

    Solves ``Σ ξ_k (ξ_k − γ ξ'_k)ᵀ [v; w] = Σ ξ_k L_k`` with ``ξ = [φ(s); ψ]`` and
    ``ξ' = [φ(s'); 0]`` (``φ(s') = 0`` after a terminal step), plus a ridge of ``ridge``
    times the mean diagonal.

    Parameters
    ----------
    phi, phi_next : ndarray, shape (m, p)
        Baseline features of ``s_k`` and ``s_{k+1}``.
    psi : ndarray, shape (m, q)
        Advantage features ``ψ(s_k, a_k)``.
    cost : ndarray, shape (m,)
        Stage costs ``L(s_k, a_k)``.
    gamma : float
        Discount.
    ridge : float
        Relative Tikhonov term.

    Returns
    -------
    v, w : ndarray
        Baseline and advantage weights.
    """
    xi = np.hstack([phi, psi])
    nxt = np.hstack([phi_next, np.zeros_like(psi)])
    A = xi.T @ (xi - gamma * nxt)
    A = A + ridge * float(np.abs(np.diag(A)).mean()) * np.eye(A.shape[0])
    sol = np.linalg.solve(A, xi.T @ cost)
    return sol[: phi.shape[1]], sol[phi.shape[1]:]


def natural_policy_step(G: Array, dq: Array, noise: Array, scales: Array, *,
                        step: float = DEFAULT_NATURAL_STEP,
                        ridge: float = DEFAULT_NATURAL_RIDGE) -> Array | None:
    r"""Natural-gradient actor step of a batch: ``Δθ = −β S d / √(dᵀ F d)``.

    The policy gradient ``eq:PiGrad``, ``∇θJ = E[∇θπθ ∇aQ]``, estimated on the batch
    ``g = (1/m) Σ J_k ∇aQ_w(s_k)``, is preconditioned by the Fisher information of the
    behaviour policy ``a ~ N(πθ(s), Σ̂²)`` (Kakade's natural gradient; for a deterministic
    policy with Gaussian exploration ``F = E[J Σ̂⁻² Jᵀ]``), written in the scaled coordinates
    ``θ = S z`` (``S = diag(scales)``, the field magnitudes) so that its ridge is scale-free:

    .. math::

        F = \frac1m \sum_k S J_k Σ̂^{-2} J_k^T S,\qquad
        d = (F + λ\,\mathrm{tr}(F)/n_θ\, I)^{-1} S g,\qquad
        Δθ = -β\, S d / \sqrt{d^T F d}.

    ``√(dᵀ F d)`` is the RMS over the batch of ``‖Σ̂⁻¹ J_kᵀ S d‖``, the change of the greedy
    action in units of the exploration's standard deviation: the step moves the actions by
    ``β`` standard deviations (RMS), the region where the critic's advantage, fitted from
    actions ``a = πθ(s) + e``, is informed (a trust region in the policy's KL divergence,
    ``KL ≈ β²/2``). The step is invariant to the units of the cost (the gradient's length
    cancels), of the actions (``Σ̂``) and, up to the ridge, to a reparametrisation of θ.
    ``L`` is a cost: the step goes down the gradient.

    Parameters
    ----------
    G : ndarray, shape (m, n_θ, nu)
        Policy sensitivities ``J_k = ∇θπθ(s_k)`` (``eq:dpolicy_dtheta``).
    dq : ndarray, shape (m, nu)
        The critic's ``∇aQ_w(s_k, πθ(s_k))``.
    noise : ndarray, shape (m', nu)
        Exploration ``e = a − πθ(s)`` of the batch; ``Σ̂ = diag(rms(e))`` per input (an
        input that was not explored is left out of the step).
    scales : ndarray, shape (n_θ,)
        ``S`` (:func:`~lqmpc.learning.safeguards.field_scales`).
    step : float
        ``β`` (default :data:`~lqmpc.learning.defaults.DEFAULT_NATURAL_STEP` = 0.5).
    ridge : float
        ``λ`` (default :data:`~lqmpc.learning.defaults.DEFAULT_NATURAL_RIDGE` = 10⁻³).

    Returns
    -------
    ndarray or None
        ``Δθ`` (shape ``(n_θ,)``), None when nothing was explored or the gradient is zero.

    Examples
    --------
    >>> import numpy as np
    >>> G = np.ones((4, 1, 1)); dq = np.full((4, 1), 3.0); e = np.full((4, 1), 0.1)
    >>> natural_policy_step(G, dq, e, np.ones(1))  # the action moves by 0.5 σ = 0.05, downhill
    array([-0.05])
    """
    for name, v in (("step", step), ("ridge", ridge)):
        if not (np.isfinite(v) and v > 0):
            raise ParameterError(f"{name} must be finite and > 0; got {v!r}")
    noise = np.asarray(noise, dtype=float)
    if noise.size == 0:
        return None
    sig = np.sqrt(np.mean(noise ** 2, axis=0))
    on = np.isfinite(sig) & (sig > 0)
    if not np.any(on):
        return None
    sc = np.asarray(scales, dtype=float)
    Gs = np.asarray(G, dtype=float)[:, :, on] * sc[None, :, None]  # S J_k, explored inputs
    m, n = Gs.shape[0], Gs.shape[1]
    Gn = Gs / sig[on][None, None, :]
    F = np.einsum("kij,klj->il", Gn, Gn) / m
    g = np.einsum("kij,kj->i", Gs, np.asarray(dq, dtype=float)[:, on]) / m
    tr = float(np.trace(F))
    if not (np.isfinite(tr) and tr > 0 and np.all(np.isfinite(g))):
        return None
    d = np.linalg.solve(F + (ridge * tr / n) * np.eye(n), g)
    length = float(np.sqrt(max(float(d @ F @ d), 0.0)))
    if not (np.isfinite(length) and length > 0):
        return None
    return -(float(step) / length) * (sc * d)


class CompatibleCritic:
    """Online compatible critic ``Q_w(s, a) = (a − πθ(s))ᵀJᵀw + vᵀφ(s)`` (TD(0) steps).

    Parameters
    ----------
    learning_rate : float
        ``α_w``.
    baseline_learning_rate : float, optional
        ``α_v`` (default ``α_w``).
    features : callable
        ``φ(s)``; default :func:`quadratic_features`.
    normalise : bool
        Normalised TD(0): divide the steps by ``‖ψ‖² + ‖φ‖²`` (scale-free in the features and
        the costs; the default critic of an agent built without a rule).
    """

    batch = False

    def __init__(self, learning_rate: float = 1e-2, baseline_learning_rate: float | None = None,
                 features: Features = quadratic_features, *, normalise: bool = False) -> None:
        for name, lr in (("critic_learning_rate", learning_rate),
                         ("baseline_learning_rate", baseline_learning_rate)):
            if lr is not None and not (np.isfinite(lr) and lr > 0):
                raise ParameterError(f"{name} must be positive; got {lr!r}")
        self.alpha_w = float(learning_rate)
        self.alpha_v = float(learning_rate if baseline_learning_rate is None
                             else baseline_learning_rate)
        self.features = features
        self.normalise = bool(normalise)
        self.w = np.zeros(0)
        self.v = np.zeros(0)
        self._ready = False

    def reset(self, n_theta: int, nx: int, nu: int) -> None:
        """Zero the weights for ``n_theta`` learnable entries and ``nx`` states."""
        del nu
        self.w = np.zeros(n_theta)
        self.v = np.zeros(np.asarray(self.features(np.zeros(nx))).size)
        self._ready = False

    def observe(self, s: Array, a: Array, pi: Array | None, J: Array | None, L: float,
                s_next: Array, terminal: bool, gamma: float) -> float:
        """TD error of the step and the critic's TD(0) update (NaN: nothing to learn from)."""
        self._ready = False
        if J is None or pi is None:
            return float("nan")
        psi = J @ (a - pi)
        phi = np.asarray(self.features(s), dtype=float)
        phi_next = np.asarray(self.features(s_next), dtype=float)
        target = 0.0 if terminal else gamma * (self.v @ phi_next)
        tau = L + target - (psi @ self.w + self.v @ phi)
        if np.isfinite(tau):
            # normalised TD(0): the step moves the prediction Q_w(s, a) by α·τ whatever the
            # features' scale (‖φ‖ ≥ 1: φ holds the constant 1)
            n = float(psi @ psi + phi @ phi) if self.normalise else 1.0
            self.w = self.w + (self.alpha_w / n) * tau * psi
            self.v = self.v + (self.alpha_v / n) * tau * phi
            self._ready = True
        if not (np.all(np.isfinite(self.w)) and np.all(np.isfinite(self.v))):
            raise DivergenceError("the critic diverged (non-finite weights)")
        return float(tau)

    def actor_gradient(self, J: Array | None) -> Array | None:
        """``J Jᵀ w = ∇θπθ ∇aQ_w`` at the last observed step (None if it had no TD error)."""
        if not self._ready or J is None:
            return None
        return J @ (J.T @ self.w)

    def state(self) -> dict[str, Any]:
        """Return the critic's weights (for checkpoints)."""
        return {"w": self.w.copy(), "v": self.v.copy(), "ready": self._ready}

    def load(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state`."""
        self.w = np.array(state["w"])
        self.v = np.array(state["v"])
        self._ready = bool(state.get("ready", False))


class LSTDCritic:
    r"""Batch LSTD critic with an advantage linear in the action.

    ``Q_w(s, a) = vᵀφ(s) + (a − πθ(s))ᵀ W φ₁(s)``, i.e. ``ψ = (a − πθ(s)) ⊗ φ₁(s)``, fitted by
    :func:`fit_lstd_critic` on the samples since the last actor step; ``∇aQ_w(s) = W φ₁(s)``
    is affine in ``φ₁``. The TD error of a step is that of the critic fitted on the previous
    batch (NaN during the first).

    Parameters
    ----------
    features : callable
        ``φ(s)`` of the baseline; default :func:`quadratic_features`.
    advantage_features : callable, optional
        ``φ₁(s)``; default :func:`affine_features`.
    ridge : float
        Relative ridge of the fit.
    """

    batch = True

    def __init__(self, features: Features = quadratic_features,
                 advantage_features: Features | None = None, *, ridge: float = 1e-9) -> None:
        if not (np.isfinite(ridge) and ridge >= 0):
            raise ParameterError(f"ridge must be finite and ≥ 0; got {ridge!r}")
        self.features = features
        self.advantage_features = affine_features if advantage_features is None \
            else advantage_features
        self.ridge = float(ridge)
        self.v: Array | None = None
        self.w: Array | None = None
        self._rows: list[tuple] = []
        self._nu = 0
        self._gamma = 1.0

    def reset(self, n_theta: int, nx: int, nu: int) -> None:
        """Forget the fit and the batch."""
        del n_theta, nx
        self.v = self.w = None
        self._rows = []
        self._nu = nu

    def observe(self, s: Array, a: Array, pi: Array | None, J: Array | None, L: float,
                s_next: Array, terminal: bool, gamma: float) -> float:
        """Store the step (when ``πθ(s)`` is known) and return the last fit's TD error."""
        self._gamma = gamma
        if pi is None:
            return float("nan")
        phi = np.asarray(self.features(s), dtype=float)
        phi_next = (np.zeros_like(phi) if terminal
                    else np.asarray(self.features(s_next), dtype=float))
        phi1 = np.asarray(self.advantage_features(s), dtype=float)
        psi = np.outer(a - pi, phi1).ravel()  # ψ = (a − π) ⊗ φ₁
        tau = float("nan")
        if self.v is not None:
            tau = float(L + gamma * self.v @ phi_next - self.v @ phi - self.w @ psi)
        ok = J is not None and bool(np.all(np.isfinite(J)))
        self._rows.append((phi, phi_next, psi, float(L), J if ok else None, phi1,
                           np.asarray(a - pi, dtype=float)))
        return tau

    def fit_batch(self) -> tuple[Array, Array, Array] | None:
        """Fit on the batch and start a new one: ``(G, dq, noise)`` of the samples with a ``J``.

        ``G`` (shape ``(m, n_θ, nu)``) stacks the sensitivities ``J_k``, ``dq`` (``(m, nu)``)
        the fitted ``∇aQ_w(s_k) = W φ₁(s_k)``, ``noise`` (``(m', nu)``) the batch's
        exploration ``a_k − πθ(s_k)``. None when the batch is empty or no sample has a
        sensitivity.
        """
        rows, self._rows = self._rows, []
        if not rows:
            return None
        phi, phi_next, psi, cost, Js, phi1, noise = zip(*rows, strict=True)
        v, w = fit_lstd_critic(np.array(phi), np.array(phi_next), np.array(psi),
                               np.array(cost), self._gamma, self.ridge)
        self.v, self.w = v, w
        ok = [i for i, Jk in enumerate(Js) if Jk is not None]
        if not ok:
            return None
        W = w.reshape(self._nu, -1)  # ψ = e ⊗ φ₁, so ∇_a Q_w(s) = W φ₁(s)
        dq = np.array(phi1)[ok] @ W.T  # (m_ok, nu)
        G = np.array([Js[i] for i in ok])
        E = np.array([e for e in noise if e is not None]).reshape(-1, self._nu)
        return G, dq, E

    def actor_gradient(self, J: Array | None) -> Array | None:
        """Fit on the batch, return the batch mean of ``J_k W φ₁(s_k)`` and start a new batch.

        ``J`` (the last step's) is not used: every sample carries its own. None when the
        batch is empty or no sample has a sensitivity.
        """
        del J
        fit = self.fit_batch()
        if fit is None:
            return None
        G, dq, _ = fit
        return np.einsum("kij,kj->i", G, dq) / G.shape[0]

    def n_weights(self, nx: int) -> int:
        """Weights ``v, W`` fitted per batch for ``nx`` states (``dim φ + nu · dim φ₁``)."""
        z = np.zeros(nx)
        return int(np.asarray(self.features(z)).size
                   + self._nu * np.asarray(self.advantage_features(z)).size)

    def state(self) -> dict[str, Any]:
        """Return the fit and the pending batch (for checkpoints)."""
        return {"v": None if self.v is None else self.v.copy(),
                "w": None if self.w is None else self.w.copy(), "rows": list(self._rows),
                "nu": self._nu, "gamma": self._gamma}

    def load(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state`."""
        self.v = None if state["v"] is None else np.array(state["v"])
        self.w = None if state["w"] is None else np.array(state["w"])
        # a checkpoint before the exploration was kept holds 6-tuples (no noise: None)
        self._rows = [r if len(r) == 7 else (*r, None) for r in state["rows"]]
        self._nu = int(state["nu"])
        self._gamma = float(state.get("gamma", 1.0))


class DPGActorCritic(Agent):
    r"""Deterministic policy gradient actor–critic (``eq:PiGrad``; see the module docstring).

    Each step: the plant applies ``a_k = πθ(s_k) + e_k``; the critic observes
    ``(s_k, a_k, πθ(s_k), J_k, L_k, s_{k+1})``; when the update strategy says so the actor
    steps, ``θ ← θ + rule(g)`` with ``g`` the critic's estimate of ``∇θ J(πθ)`` (``sgd``:
    ``θ ← θ − α g``); then ``Vθ(s_{k+1})`` and ``J_{k+1}`` are solved with the θ now in force
    and the next action is planned.

    **The default agent** ``DPGActorCritic(env, mpc, θ)`` (no rule, critic, update strategy,
    critic step sizes or actor delay given) is the batch natural actor–critic: an
    :class:`LSTDCritic` (``Q_w(s, a) = vᵀφ(s) + (a − πθ(s))ᵀ W φ₁(s)``, the paper's remedy of
    its last paragraph) fitted on batches of
    ``max(DEFAULT_DPG_BATCH, 10 · n_w)`` = max(250, 10 × its number of weights) steps, and
    after each batch one *natural* actor step (:func:`natural_policy_step`): ``eq:PiGrad``'s
    gradient preconditioned by the Fisher information of the exploring policy, of a fixed
    length — the greedy actions move by ``natural_step`` = 0.5 exploration standard
    deviations (RMS over the batch) — through :func:`~lqmpc.learning.defaults.natural_actor_rule`
    (the 5 % trust region per entry) and the safeguards. Every factor of the step is
    scale-free: the critic is refitted from scratch on each batch (no critic step size, no
    warm-up), the step's length does not depend on the units of the cost or of θ.
    This default changed: before, it was the online normalised :class:`CompatibleCritic`
    with an Adam actor step every step (α = 3·10⁻⁵), which made θ worse on the learning
    suite (:mod:`lqmpc.examples.suite`; issue 17): the critic's ``w`` is TD(0)'s running,
    unconverged estimate, and Adam turns its noise into full-size steps. Giving a ``rule``,
    ``critic_learning_rate``, ``baseline_learning_rate`` or ``actor_delay`` keeps the
    compatible critic and the plain gradient step of before, bitwise.

    Parameters
    ----------
    env, mpc, theta
        As for :class:`~lqmpc.learning.QLearning` (any :class:`~lqmpc.core.scheme.Scheme`).
    rule : GradientTransformation, optional
        Actor rule. With ``actor_step="gradient"`` it is fed the critic's ``g`` (default
        :func:`~lqmpc.learning.defaults.default_rule` with
        ``learning_rate=DEFAULT_ACTOR_LEARNING_RATE`` = 3·10⁻⁵); with ``"natural"`` it is fed
        ``−Δθ`` of :func:`natural_policy_step` (default
        :func:`~lqmpc.learning.defaults.natural_actor_rule`: ``sgd(1)`` takes the step as it
        is, within a 5 % trust region).
    critic : CompatibleCritic or LSTDCritic, optional
        Default: an ``LSTDCritic(features)`` for the default agent (see above); otherwise
        ``CompatibleCritic(critic_learning_rate, baseline_learning_rate, features)``,
        normalised (``normalise=True``) when no ``rule`` is given.
    critic_learning_rate, baseline_learning_rate : float, optional
        ``α_w`` (default 10⁻² when a compatible critic is built) and ``α_v`` (default
        ``α_w``) of the default compatible critic; giving either builds it.
    features : callable
        ``φ(s)`` of the default critic's baseline (:func:`quadratic_features`).
    update_strategy : UpdateStrategy or int, optional
        When the actor steps. Default ``UpdateStrategy(1, skip_first=actor_delay)`` for a
        compatible critic; ``UpdateStrategy(max(250, 10 · n_w))`` for the default LSTD
        critic; a user's LSTD critic needs the batch length (e.g. ``UpdateStrategy(2000)``
        or ``2000``).
    exploration : Exploration, optional
        Default :func:`~.exploration.gaussian` with σ = 0.1 (the critic needs ``a ≠ πθ(s)``).
    actor_delay : int
        Steps before the first actor update (with the default strategy of a compatible
        critic; giving it > 0 builds one).
    actor_step : {"natural", "gradient"}, optional
        What the rule is fed: the natural step of :func:`natural_policy_step` (needs an
        :class:`LSTDCritic`) or the plain gradient estimate. Default ``"natural"`` when the
        critic is an :class:`LSTDCritic` and no rule is given, else ``"gradient"``.
    natural_step : float
        ``β`` of :func:`natural_policy_step` (default
        :data:`~lqmpc.learning.defaults.DEFAULT_NATURAL_STEP` = 0.5).
    allow_subgradient, max_abs_theta, safeguards
        As for :class:`~lqmpc.learning.QLearning`.
    line_search : LineSearch, optional
        Backtracking line search on each batch actor step (an :class:`LSTDCritic`; off by
        default, see :class:`~lqmpc.learning.evaluate.LineSearch`).
    backend : {"python", "compiled", "auto"}
        How :meth:`run` takes its steps. ``"python"``: :meth:`step` by step (the
        reference). ``"compiled"``: the steps between actor steps in one numba loop
        (:mod:`lqmpc.learning.compiled_dpg`: an :class:`LSTDCritic` with the default
        features, Gaussian, Ornstein–Uhlenbeck or no exploration, an unwrapped
        :class:`~lqmpc.envs.LinearSystemEnv`, a condensed :class:`~lqmpc.LinearMPC`; the
        actor's step, rule and safeguards stay the Python path's), the same results up to
        the solvers' rounding; a configuration it does not cover raises
        :class:`~lqmpc.exceptions.ParameterError` naming the argument. ``"auto"``: the
        compiled loop whenever it applies, else the Python path, with the reason in
        ``backend_reason`` (as :class:`~lqmpc.learning.QLearning` does).

    Examples
    --------
    >>> from lqmpc.examples import double_integrator
    >>> p = double_integrator()
    >>> agent = DPGActorCritic(p.make_env(), p.scheme(), p.theta)
    >>> type(agent.critic).__name__, agent.actor_step, agent.update_strategy.frequency
    ('LSTDCritic', 'natural', 250)
    """

    def __init__(
        self,
        env: gym.Env,
        mpc: Scheme,
        theta: ParamSet,
        rule: _rules.GradientTransformation | None = None,
        *,
        critic: CompatibleCritic | LSTDCritic | None = None,
        critic_learning_rate: float | None = None,
        baseline_learning_rate: float | None = None,
        features: Features = quadratic_features,
        update_strategy: UpdateStrategy | int | None = None,
        gamma: float | None = None,
        exploration: Exploration | None = None,
        actor_delay: int = 0,
        actor_step: str | None = None,
        natural_step: float = DEFAULT_NATURAL_STEP,
        allow_subgradient: bool = True,
        max_abs_theta: float = 1e6,
        safeguards: Safeguards | None = None,
        line_search: LineSearch | None = None,
        backend: str = "python",
    ) -> None:
        super().__init__(
            env, mpc, theta, gamma=gamma,
            exploration=gaussian(0.1) if exploration is None else exploration,
            allow_subgradient=allow_subgradient, max_abs_theta=max_abs_theta,
            safeguards=safeguards,
        )
        if isinstance(actor_delay, bool) or int(actor_delay) != actor_delay or actor_delay < 0:
            raise ParameterError(f"actor_delay must be an integer ≥ 0; got {actor_delay!r}")
        if not (np.isfinite(natural_step) and natural_step > 0):
            raise ParameterError(f"natural_step must be finite and > 0; got {natural_step!r}")
        default_agent = (critic is None and rule is None and update_strategy is None
                         and critic_learning_rate is None and baseline_learning_rate is None
                         and actor_delay == 0 and actor_step in (None, "natural"))
        if critic is None and default_agent:
            critic = LSTDCritic(features)
        elif critic is None:  # an agent given no rule gets the scale-free (normalised) critic
            critic = CompatibleCritic(1e-2 if critic_learning_rate is None
                                      else critic_learning_rate, baseline_learning_rate,
                                      features, normalise=rule is None)
        if not isinstance(critic, (CompatibleCritic, LSTDCritic)):
            raise ParameterError(
                f"critic must be a CompatibleCritic or an LSTDCritic; got {type(critic).__name__}")
        if actor_step is None:
            actor_step = "natural" if critic.batch and rule is None else "gradient"
        if actor_step not in ("natural", "gradient"):
            raise ParameterError(
                f"actor_step must be 'natural' or 'gradient'; got {actor_step!r}")
        if actor_step == "natural" and not critic.batch:
            raise ParameterError(
                "actor_step='natural' needs an LSTDCritic (the step is computed from a batch)")
        critic.reset(theta.n_learnable, mpc.nx, mpc.nu)
        if update_strategy is None:
            if critic.batch and not default_agent:
                raise ParameterError(
                    "an LSTDCritic learns from batches: give update_strategy=N (the batch "
                    "length), e.g. UpdateStrategy(2000)")
            update_strategy = (UpdateStrategy(max(DEFAULT_DPG_BATCH, 10 * critic.n_weights(
                mpc.nx))) if critic.batch else UpdateStrategy(1, skip_first=int(actor_delay)))
        if rule is None:
            rule = (natural_actor_rule(theta) if actor_step == "natural"
                    else default_rule(theta, learning_rate=DEFAULT_ACTOR_LEARNING_RATE))
        if not isinstance(rule, _rules.GradientTransformation):
            raise ParameterError(
                f"rule must be an lqmpc.learning.rules.GradientTransformation; got "
                f"{type(rule).__name__}")
        self.rule = rule
        #: what the rule is fed: "natural" (:func:`natural_policy_step`) or "gradient"
        self.actor_step = actor_step
        self.natural_step = float(natural_step)
        self._scales = field_scales(theta)
        self.line_search = line_search
        #: plant steps spent by the line search's evaluations (copies of the plant)
        self.line_search_steps = 0
        self.critic = critic
        self.update_strategy = as_strategy(update_strategy, "update_strategy")
        self.actor_delay = int(actor_delay)
        self._rule_state: Any = None
        self._episodes = 0
        self._pi: Array | None = None
        self._J: Array | None = None
        #: the backend asked for; why :meth:`run` takes the Python path (None: compiled)
        self.backend = _compiled.check_backend(backend)
        self.backend_reason: str | None = _compiled.PYTHON_ASKED
        self._fused_warm: _compiled.FusedWarmStart | None = None
        self._fused_stats = _compiled.fused_stats()
        self._fused_python_steps = 0
        if backend == "compiled":
            _compiled_dpg.check_compiled(self)
        _compiled.use_compiled(self, _compiled_dpg.check_compiled)

    def _run_block(self, steps: int, history: Any, callback: Any) -> bool:
        if not _compiled.use_compiled(self, _compiled_dpg.check_compiled):
            return False
        _compiled_dpg.run_compiled(self, steps, history, callback)
        return True

    def _actor_gradient(self) -> Array | None:
        """Return what the rule is fed at a due actor step (None: nothing to step on)."""
        if self.actor_step == "gradient":
            return self.critic.actor_gradient(self._J)
        fit = self.critic.fit_batch()
        if fit is None:
            return None
        step = natural_policy_step(*fit, self._scales, step=self.natural_step,
                                   ridge=DEFAULT_NATURAL_RIDGE)
        return None if step is None else -step

    @property
    def w(self) -> Array | None:
        """The critic's advantage weights."""
        return self.critic.w

    @property
    def v(self) -> Array | None:
        """The critic's baseline weights."""
        return self.critic.v

    def _policy(self, s: Array) -> tuple[Any, Array | None]:
        sol = self._solve("mpc", s, None, self._theta)
        if not is_usable(sol):
            self._count(failed_solves=1)
            return sol, None
        try:
            J = self.mpc.policy_sensitivity(
                s, self._theta, solution=sol, allow_subgradient=self.allow_subgradient,
                **self._p_kw(s),
            )
        except DifferentiationError:
            self._count(sensitivity_failures=1)
            return sol, None
        return sol, J

    def _start(self, s: Array) -> None:
        sol, self._J = self._policy(s)
        self._pi = sol.u0.copy() if is_usable(sol) else None
        self._action, _ = self._plan_action(sol)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Array:
        """Reset plant, critic, rule and exploration; plan ``a_0``."""
        s = self._reset_run(seed, options)
        self._fused_warm = None
        self._fused_stats = _compiled.fused_stats()
        self._fused_python_steps = 0
        self.critic.reset(self._theta.n_learnable, self.mpc.nx, self.mpc.nu)
        self._start(s)
        return s

    def step(self) -> StepRecord:
        """One plant step, the critic's observation, the actor's step when due, the next plan."""
        if self._action is None:
            raise ParameterError("call reset(seed=...) before step()")
        s = self._s
        flags = self._applied_flags()
        s_next, a, L, terminated, truncated = self._env_step(self._action)
        self._s = s_next
        try:
            tau = self.critic.observe(s, a, self._pi, self._J, L, s_next, terminated,
                                      self.gamma)
        except DivergenceError as exc:
            raise DivergenceError(f"step {self.counters.steps}: {exc}") from exc
        ended = terminated or truncated
        flags = self._actor_update(flags, ended)
        flags = self._plan_next(s_next, flags, ended)
        return StepRecord(s, a, L, tau, flags)

    def _actor_update(self, flags: int, ended: bool) -> int:
        """Take the actor's step when due after the critic observed a step; count the step.

        Returns ``flags`` with the update's flags added (the second part of :meth:`step`,
        shared with the compiled loop, :mod:`lqmpc.learning.compiled_dpg`).
        """
        counts = self._counts
        episodes = self._episodes + int(ended)
        due = self.update_strategy.due(steps=counts["steps"] + 1, episode_ended=ended,
                                       episodes=episodes)
        if due:
            grad = self._actor_gradient()
            if grad is not None and np.all(np.isfinite(grad)):
                step, rule_state = self.rule.update(grad, self._rule_state, self._vec)
                self._rule_state = rule_state
                accepted = self._accept_step(step)
                if accepted is not None and self.line_search is not None and self.critic.batch:
                    accepted = self._searched(accepted)
                if accepted is None:
                    flags |= FLAG_SAFEGUARD
                else:
                    self._adopt(accepted[0], accepted[1])
                    flags |= FLAG_UPDATED | accepted[2]
                    counts["updates"] += 1
                    if self.critic.batch:
                        counts["replacements"] += 1
        if due and not flags & FLAG_UPDATED:  # an actor step was due and not taken
            flags |= FLAG_SKIPPED
            counts["skipped_updates"] += 1
        counts["steps"] += 1
        self._episodes = episodes
        return flags

    def _plan_next(self, s_next: Array, flags: int, ended: bool) -> int:
        """πθ(s_{k+1}), its sensitivity and the next action (the last part of :meth:`step`).

        Returns ``flags`` with :data:`~lqmpc.learning.history.FLAG_FAILED_SOLVE` added when
        the solve failed; restarts the plant when the step ended an episode.
        """
        counts = self._counts
        failed = counts["failed_solves"]
        sol, self._J = self._policy(s_next)
        if counts["failed_solves"] > failed:
            flags |= FLAG_FAILED_SOLVE
        self._pi = sol.u0.copy() if is_usable(sol) else None
        self._action, _ = self._plan_action(sol)
        if ended:
            self._s = self._env_reset()
            self._start(self._s)
        return flags

    def _searched(self, accepted: tuple[Array, ParamSet, int]) -> tuple | None:
        """Pass a batch actor step through the line search (None: refused)."""
        vec, t, used = self.line_search.search(self, self._vec, accepted[0])
        self.line_search_steps += used
        if vec is None:
            self._count(rejected_updates=1)
            self._event("line_search", "", float("nan"), float("nan"), "skipped",
                        "the line search refused the actor step (no fraction of it lowered "
                        "the objective)")
            return None
        if t == 1.0:
            return accepted
        return vec, self._theta.unflatten(vec), accepted[2] | FLAG_SAFEGUARD

    def _extra_state(self) -> dict[str, Any]:
        return {
            "rule_state": self._rule_state, "critic": self.critic.state(),
            "pi": None if self._pi is None else self._pi.copy(),
            "J": None if self._J is None else self._J.copy(), "episodes": self._episodes,
            "fused_warm": None if self._fused_warm is None else self._fused_warm.copy(),
        }

    def _load_extra_state(self, extra: dict[str, Any]) -> None:
        self._rule_state = extra["rule_state"]
        if "critic" in extra:
            self.critic.load(extra["critic"])
        else:  # a checkpoint of the online agent before the critic objects
            self.critic.load({"w": extra["w"], "v": extra["v"], "ready": False})
        self._pi = None if extra["pi"] is None else np.array(extra["pi"])
        self._J = None if extra["J"] is None else np.array(extra["J"])
        self._episodes = int(extra.get("episodes", 0))
        warm = extra.get("fused_warm")
        self._fused_warm = None if warm is None else warm.copy()
