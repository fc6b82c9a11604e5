r"""Batch deterministic policy gradient for the evaporator's ENMPC (``eq:PiGrad``).

The paper closes its evaporator section by suggesting policy-gradient methods where
Q-learning, a proxy for the policy, falls short (:mod:`lqmpc.experiments.evaporator`
measures that: the Q-learning fixed point keeps the learned bound ``x_l[X2]`` at ≈ 25, where
a back-off is worth several per cent). This module runs the deterministic policy gradient

.. math::

    ∇_θ J(π_θ) = \mathbb{E}\big[∇_θ π_θ(s)\, ∇_a Q_{π_θ}(s, a)|_{a = π_θ(s)}\big]

in batches, like the paper's batch Q-learning (θ replaced every ``N_upd`` steps):

1. The plant runs ``a = sat(π_θ(s) + e)``, ``e ~ N(0, σ² I)`` in a fraction ``ε`` of the steps
   (``config.epsilon``, ``config.explore_scale``; the gradient needs ``e ≠ 0``, so use
   ``ε = 1``). Every step solves ``V_θ(s)`` once and takes ``∇_θ π_θ(s)`` from its KKT system
   (:meth:`lqmpc.nmpc.NonlinearMPC.policy_sensitivity`); no ``Q_θ`` or ``V_θ(s_{k+1})`` solve
   is needed.
2. After each batch, a critic ``Q_w(s, a) = vᵀφ(s) + (a − π_θ(s))ᵀ W φ₁(s)`` is fitted by
   LSTD(0) with ``Q_w(s_{k+1}, π_θ(s_{k+1})) = vᵀφ(s_{k+1})``. ``φ`` holds the quadratic
   monomials of ``d = (s − x_s)/(2, 5)`` (``x_s`` the economic steady state), and
   ``φ₁ = (1, d)``. So ``∇_a Q_w(s) = W φ₁(s)`` is affine in the state. The paper leaves the
   parametrisation of ``Q_w`` open; this is an advantage that is linear in the action.
3. ``g = mean_k ∇_θ π_θ(s_k) W φ₁(s_k)`` estimates ``∇_θ J``. In the normalised coordinates
   ``η = (θ − θ₀)/s`` of :func:`lqmpc.experiments.evaporator.theta_scales`, θ takes a step of
   fixed length ``α_k`` (``α`` times the Robbins–Monro factor of ``config.step_decay``) down
   the estimated gradient, ``Δη = −α_k g_η/‖g_η‖``. ``H_l, H_Vf ≻ 0`` is enforced by the same
   projection as in Q-learning.

This is an experiment next to the paper's method, not a replacement:
``lqmpc reproduce evaporator --algorithm dpg`` runs it with :data:`DPG_DEFAULTS`
(``--epsilon 1 --explore-scale 5 --learning-rate 4e-3 --step-decay 0``) and the same
held-out evaluation as the Q-learning runs.

Measured (w = 1000, 10⁵ steps, ``N_upd = 2000``)
-------------------------------------------------
``lqmpc reproduce evaporator --algorithm dpg --steps 100000 --n-upd 2000 --seeds 1..5
--eval-episodes 4 --jobs 2``, against the nominal (economic) tuning on the same held-out
noise (4 × 500 steps per seed):

========  ==============  ==============  ============  ====================
seed      ``L`` lower by  economic part   ``X2``        learned ``x_l[X2]``
========  ==============  ==============  ============  ====================
1         6.69 %          +1.98 %         +2.22         27.22
2         5.97 %          +2.02 %         +2.03         27.02
3         6.03 %          +2.09 %         +2.16         27.15
4         6.46 %          +1.94 %         +2.18         27.17
5         5.68 %          +2.10 %         +1.87         26.86
mean      6.16 ± 0.41 %   +2.03 ± 0.07 %  +2.09 ± 0.15
========  ==============  ==============  ============  ====================

On fresh seeds 6–10, run with the final code and ``--algorithm dpg`` alone
(:data:`DPG_DEFAULTS`): ``L`` 6.23, 5.98, 6.14, 6.31, 6.19 % lower (6.17 ± 0.12 %),
economic part +1.95 ± 0.29 %, ``X2`` +2.05 ± 0.20, ``x_l[X2]`` 26.7–27.3. The mean
violation of ``X2 ≥ 25`` falls from 0.66 to 0.11 (seeds 1–5) and 0.12 (seeds 6–10).

This is the size of the paper's "about 7 %", and of what a hand-made back-off of the bound
is worth (``x_l = 27``: 6.3 %, see :mod:`lqmpc.experiments.evaporator`). The policy
gradient finds it because it differentiates the closed-loop cost itself; Q-learning's fixed
point keeps ``x_l[X2]`` at ≈ 25 (1.2–1.4 % with the decreasing step, worse than nominal
with the paper's constant α). Almost all of the
change is in ``x_l[X2]``: the normalised gradient points along it (the next entries, cross
terms of ``H_l``, move 5–10× less), and ``c_f`` stays at ≈ −0.003. At 10⁵ steps ``x_l[X2]`` is
still rising, more slowly: +0.6 from 5·10⁴ to 8·10⁴ steps, +0.3 from 8·10⁴ to 10⁵
(seed means). Seed 1 continued to 2·10⁵ steps (resumed from its checkpoint) levels off:
``x_l[X2]`` 27.22, 27.61, 27.73, 27.75, 27.65, 27.84 at 10⁵, 1.2·10⁵, …, 2·10⁵, and ``L``
is then 6.88 % lower than nominal (``X2`` +2.84, mean violation 0.05).

Wall time: one ``V_θ`` solve and one ``∇θπθ`` per step, against three solves per Q-learning
step. Seeds 6–10 took 457–472 s each (4.7 ms per step), 24 min for the five with
``--jobs 2``; seeds 1–5, run in a process pool that did not cap the BLAS threads, took
630–700 s each. No failed solve or sensitivity in 10 × 10⁵ steps.
"""

from __future__ import annotations

import pickle
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import DifferentiationError, ParameterError
from ..learning import rules as _rules
from ..learning.exploration import epsilon_greedy

if TYPE_CHECKING:  # the learning loop imports this module lazily
    from .evaporator import EvaporatorConfig

__all__ = ["DPG_DEFAULTS", "critic_features", "fit_critic", "run_dpg"]

Array = NDArray[np.float64]

#: The settings of the measured runs (``lqmpc reproduce evaporator --algorithm dpg`` uses
#: them for the options it is not given): exploration in every step with σ = 5 (kPa,
#: kg/min), a step of 4e-3 per batch in normalised coordinates, constant.
DPG_DEFAULTS = {"epsilon": 1.0, "explore_scale": 5.0, "learning_rate": 4e-3, "step_decay": 0.0}

#: Scale of the state deviations in the critic's features (X2 in %, P2 in kPa).
FEATURE_SCALE = np.array([2.0, 5.0])


def critic_features(s: Array, centre: Array) -> Array:
    """``φ(s) = (1, d₁, d₂, d₁², d₁d₂, d₂²)`` with ``d = (s − centre)/(2, 5)``; ``φ₁ = φ[:3]``.

    Examples
    --------
    >>> critic_features(np.array([27.0, 55.0]), np.array([25.0, 50.0])).tolist()
    [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    """
    d = (np.asarray(s, dtype=float) - centre) / FEATURE_SCALE
    return np.array([1.0, d[0], d[1], d[0] * d[0], d[0] * d[1], d[1] * d[1]])


def fit_critic(phi: Array, phi_next: Array, psi: Array, cost: Array, gamma: float,
               ridge: float = 1e-9) -> tuple[Array, Array]:
    """LSTD(0) fit of ``Q_w(s, a) = vᵀφ(s) + wᵀψ(s, a)`` with ``Q_w(s', π(s')) = vᵀφ(s')``.

    Solves ``Σ ξ_k (ξ_k − γ ξ'_k)ᵀ [v; w] = Σ ξ_k L_k`` with ``ξ = [φ(s); ψ]`` and
    ``ξ' = [φ(s'); 0]``, plus a ridge of ``ridge`` times the mean diagonal.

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


def _fresh_buffers(n: int, n_theta: int) -> dict[str, Any]:
    return {"fill": 0, "phi": np.zeros((n, 6)), "phi_next": np.zeros((n, 6)),
            "psi": np.zeros((n, 6)), "cost": np.zeros(n), "G": np.zeros((n, n_theta, 2)),
            "g_ok": np.zeros(n, dtype=bool), "v": None, "w": None, "grad_norms": []}


def run_dpg(
    config: EvaporatorConfig,
    *,
    checkpoint: Path | None = None,
    checkpoint_every: int = 500,
    resume: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Batch DPG for ``config.steps`` steps (see the module notes).

    Parameters
    ----------
    config : EvaporatorConfig
        The run; ``algorithm`` must be ``"dpg"``. ``learning_rate`` is the step length per
        batch in normalised coordinates, ``policy_update_every`` the batch length.
    checkpoint, checkpoint_every, resume, progress
        As for :func:`lqmpc.experiments.evaporator.run_learning`.

    Returns
    -------
    dict
        The keys of :func:`~lqmpc.experiments.evaporator.run_learning`'s result.

    Notes
    -----
    ``hist["td"]`` holds the critic's TD error ``L + γ vᵀφ(s') − Q_w(s, a)`` with the critic
    of the previous batch (NaN during the first); ``hist["flags"]`` is 1 at the steps that
    ended a batch with a θ update.
    """
    from .evaporator import (
        _after_step,
        _behave,
        _finish,
        _fresh_state,
        _load_state,
        _open_history,
        _pd_ok,
        _record_step,
        build,
        step_factor,
        theta_scales,
    )

    if config.algorithm != "dpg":
        raise ParameterError(f"run_dpg needs algorithm='dpg'; got {config.algorithm!r}")
    parts = build(config)
    theta0 = parts["theta0"]
    state = _load_state(config, checkpoint, resume)
    if state is None:
        state = _fresh_state(config, parts)
        state["dpg"] = _fresh_buffers(config.policy_update_every, theta0.n_learnable)
        state["counters"].update({"sensitivity_failures": 0, "batches": 0})
    env = pickle.loads(state["env"])
    beh = parts["behaviour"]
    explore = epsilon_greedy(config.epsilon, config.explore_scale)
    proj = _rules.project_spd(theta0, ("H_l", "H_Vf"), min_eigenvalue=config.min_eigenvalue)
    scales = theta_scales(theta0)
    centre = np.asarray(parts["tune"].x_s, dtype=float)
    gamma = config.gamma
    _open_history(state, config, env)
    c, buf = state["counters"], state["dpg"]
    theta = theta0.unflatten(state["vec"])
    s = np.asarray(state["s"], dtype=float)
    t0 = time.perf_counter()
    while state["k"] < config.steps:
        k = state["k"]
        a, u0, vb = _behave(state, beh, explore, s, theta)
        G = None
        if vb.success:
            try:
                G = beh.policy_sensitivity(vb, allow_subgradient=True)
            except DifferentiationError:
                c["sensitivity_failures"] += 1
        s_next, _, _, _, info = env.step(a)
        a_app = np.asarray(info["action"], dtype=float)
        L = float(info["cost"])
        f0, f1 = critic_features(s, centre), critic_features(s_next, centre)
        psi = np.kron(a_app - u0, f0[:3])
        tau = float("nan")
        if buf["v"] is not None:
            tau = L + gamma * buf["v"] @ f1 - buf["v"] @ f0 - buf["w"] @ psi
        if vb.success:
            i = buf["fill"]
            buf["phi"][i], buf["phi_next"][i], buf["psi"][i], buf["cost"][i] = f0, f1, psi, L
            buf["g_ok"][i] = G is not None and bool(np.all(np.isfinite(G)))
            if buf["g_ok"][i]:
                buf["G"][i] = G
            buf["fill"] = i + 1
        flag = 0
        if (k + 1) % config.policy_update_every == 0 and buf["fill"] > 0:
            m = buf["fill"]
            v, w = fit_critic(buf["phi"][:m], buf["phi_next"][:m], buf["psi"][:m],
                              buf["cost"][:m], gamma)
            buf["v"], buf["w"] = v, w
            ok = buf["g_ok"][:m]
            if ok.any():
                W = w.reshape(2, 3)  # ψ = e ⊗ φ₁, so ∇_a Q_w(s) = W φ₁(s)
                dq = buf["phi"][:m][ok][:, :3] @ W.T  # (m_ok, nu)
                grad = np.einsum("kij,kj->i", buf["G"][:m][ok], dq) / int(ok.sum())
                g_eta = grad * scales
                norm = float(np.linalg.norm(g_eta))
                buf["grad_norms"].append(norm)
                if np.isfinite(norm) and norm > 0:
                    alpha = config.learning_rate * step_factor(config, k)
                    new = state["vec"] - alpha * (g_eta / norm) * scales
                    cand = theta0.unflatten(new)
                    if not _pd_ok(cand, config.min_eigenvalue):
                        new = new + proj.update(np.zeros_like(new), proj.init(new), new)[0]
                        cand = theta0.unflatten(new)
                        c["pd_projections"] += 1
                    state["vec"], theta = new, cand
                    c["updates"] += 1
                    c["replacements"] += 1
                    flag = 1
            c["batches"] += 1
            buf["fill"] = 0
        _record_step(state, tau, L, s, a_app, flag)
        s = np.asarray(s_next, dtype=float)
        state["s"] = s
        t0 = _after_step(state, env, config, checkpoint, checkpoint_every, progress, t0)
    return _finish(state, env, config, checkpoint, theta0, t0)
