r"""Learning benchmark problems that are not the paper's: a mismatched model, noise and an oracle.

Each problem is a :class:`SuiteProblem`: a linear MPC scheme (``eq:param_nmpc``) whose θ
starts from a *wrong* model, the real plant (:class:`lqmpc.envs.LinearSystemEnv` with the true
model, process noise, random initial states, episodes), and the **oracle** θ — the same scheme
with the true model and the terminal cost of the true model — whose closed-loop cost is the
reference of the optimality gap. The MPC's stage cost is the plant's stage cost exactly
(:class:`lqmpc.envs.QuadraticCost` and ``lθ`` share ``H``, ``h``, ``c``; the ℓ1 weight of the
soft state bounds is the plant's penalty weight), so the only mismatch is the model. The
oracle is not the optimal policy (finite horizon, noise, soft constraints): a learned θ may
beat it, i.e. close more than 100 % of the gap.

* :func:`double_integrator` — a mass pushed by a bounded force; the model's mass is twice
  the real one.
* :func:`spring_chain` — two masses and two springs (4 states, 2 inputs) with the coupling
  constraint ``|p₂ − p₁| ≤ d``. The linear MPC has box input bounds and soft state boxes only
  (general polytopic rows are another issue), so the state is written in the coordinates
  ``z = (p₁, v₁, p₂ − p₁, v₂ − v₁)``, where the coupling row is a soft box on ``z₃``; the plant
  is simulated in the same coordinates. Model: stiffer springs and more damping than the
  real ones.
* :func:`cartpole` — the cart-pole linearised about the upright pole (open-loop unstable,
  spectral radius ≈ 1.26 per step), with a wrong pole length and cart mass.
* :func:`economic_storage` — an economic storage problem with an **indefinite** stage cost:
  the revenue ``(p̄ + price) · production`` is a bilinear term, the price deviation is an AR(1)
  process. The model underestimates the price's persistence and the demand; the condensed
  form accepts the indefinite cost because the reduced Hessian stays positive definite.

:data:`SUITE` maps each name to its builder.

Examples
--------
>>> from lqmpc.examples import SUITE
>>> p = SUITE["double_integrator"]()
>>> p.mpc.nx, p.mpc.nu, p.theta.n_learnable
(2, 1, 16)
>>> bool(p.theta.B[1, 0] == 0.5 * p.oracle.B[1, 0])
True
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike, NDArray

from ..envs import GaussianNoise, LinearSystemEnv, QuadraticCost, UniformState
from ..mpc import LinearMPC, Theta

__all__ = [
    "SuiteProblem",
    "SUITE",
    "SUITE_LEARNABLE",
    "double_integrator",
    "spring_chain",
    "cartpole",
    "economic_storage",
]

Array = NDArray[np.float64]

#: θ fields learned on every suite problem (the paper's set: V0, x̲, x̄, b, f, A, B).
SUITE_LEARNABLE = ("V0", "x_lb", "x_ub", "b", "f", "A", "B")


@dataclass(frozen=True)
class SuiteProblem:
    """A learning benchmark: scheme, initial θ, oracle θ and the plant (see the module docstring).

    Attributes
    ----------
    name, description : str
        Identifier and one line saying what the problem is.
    mpc : LinearMPC
        The scheme learned (and the oracle's: the two differ only in θ).
    theta : Theta
        Initial θ: the wrong model, the plant's cost, the wrong model's terminal cost.
    oracle : Theta
        θ with the true model and its terminal cost (same learnable fields as ``theta``).
    plant : dict
        Keyword arguments of the plant's :class:`~lqmpc.envs.LinearSystemEnv`.
    episode_steps : int
        Length of an episode (learning and evaluation).
    notes : str
        What the problem leaves out or approximates.
    """

    name: str
    description: str
    mpc: LinearMPC
    theta: Theta
    oracle: Theta
    plant: dict[str, Any] = field(repr=False)
    episode_steps: int = 50
    notes: str = ""

    def make_env(self, *, max_episode_steps: int | None | bool = True) -> LinearSystemEnv:
        """Return a new plant (true model, noise, random initial states).

        Parameters
        ----------
        max_episode_steps : int, None or True
            Episode length; True (default) uses :attr:`episode_steps`, None a continuing plant.
        """
        steps = self.episode_steps if max_episode_steps is True else max_episode_steps
        return LinearSystemEnv(**self.plant, max_episode_steps=steps)

    def scheme(self) -> LinearMPC:
        """Return a fresh copy of the scheme (own solver workspaces and warm starts)."""
        return self.mpc.clone()


def _zoh(Ac: ArrayLike, Bc: ArrayLike, dt: float) -> tuple[Array, Array]:
    """Zero-order-hold discretisation ``(e^{Ac dt}, ∫ e^{Ac t} dt Bc)``."""
    Ac, Bc = np.asarray(Ac, float), np.asarray(Bc, float)
    n, m = Bc.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = Ac, Bc
    E = sla.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def _terminal(A: Array, B: Array, H: Array, gamma: float) -> Array:
    """``H_Vf``: the discounted DARE of ``(A, B)`` with the PSD part of the stage Hessian ``H``.

    The terminal cost is ``½ xᵀ H_Vf x``, the LQR value of the model for the stage cost
    ``½ zᵀ H⁺ z`` (``H⁺`` the nearest PSD matrix of ``H``, plus ``10⁻⁶ I`` on the states).
    """
    nx = A.shape[0]
    lam, V = np.linalg.eigh(0.5 * (H + H.T))
    Hp = (V * np.maximum(lam, 0.0)) @ V.T
    g = np.sqrt(gamma)
    Q = Hp[:nx, :nx] + 1e-6 * np.eye(nx)
    R = Hp[nx:, nx:] + 1e-9 * np.eye(B.shape[1])
    P = sla.solve_discrete_are(g * A, g * B, Q, R, s=Hp[:nx, nx:])
    return 0.5 * (P + P.T)


def _problem(
    name: str, description: str, *, A: Array, B: Array, b: Array, A0: Array, B0: Array,
    b0: Array, H: Array, h: Array | None, x_lb: ArrayLike, x_ub: ArrayLike, w: float,
    u_lb: ArrayLike, u_ub: ArrayLike, noise_std: ArrayLike, noise_mean: ArrayLike | None,
    x0_low: ArrayLike, x0_high: ArrayLike, horizon: int, gamma: float, episode_steps: int,
    learnable: tuple[str, ...], notes: str = "",
) -> SuiteProblem:
    nx, nu = B.shape
    nz = nx + nu
    h = np.zeros(nz) if h is None else np.asarray(h, float)
    mpc = LinearMPC(nx, nu, horizon, gamma=gamma, u_lb=u_lb, u_ub=u_ub, x_lb=x_lb, x_ub=x_ub,
                    w=w, constrain_x0=False, constrain_terminal=True, form="condensed")

    def theta(Am: Array, Bm: Array, bm: Array) -> Theta:
        return Theta.create(nx, nu, A=Am, B=Bm, b=bm, H_l=H, h_l=h,
                            H_Vf=_terminal(Am, Bm, H, gamma), learnable=learnable)

    # the plant's noise mean is its constant disturbance; the true model's offset is b + mean
    mean = np.zeros(nx) if noise_mean is None else np.asarray(noise_mean, float)
    plant = dict(A=A, B=B, noise=GaussianNoise(noise_std, b + mean),
                 stage_cost=QuadraticCost(H, h), lb=x_lb, ub=x_ub, constraint_weight=w,
                 u_lb=u_lb, u_ub=u_ub, x0=UniformState(x0_low, x0_high))
    return SuiteProblem(name, description, mpc, theta(A0, B0, b0), theta(A, B, b + mean),
                        plant, episode_steps, notes)


def double_integrator(*, mass: float = 1.0, model_mass: float = 2.0, force: float = -0.4,
                      learnable: tuple[str, ...] = SUITE_LEARNABLE) -> SuiteProblem:
    r"""Build a unit mass pushed by a force ``|u| ≤ 1``; the model's mass is wrong.

    ``x = (p, v)``, ``dt = 0.1``: ``x₊ = [[1, dt], [0, 1]] x + [dt²/2m, dt/m]ᵀ (u + F) + e``,
    with an unmodelled constant force ``F = force`` and ``e ~ N(0, diag(0.005², 0.01²))``;
    cost ``p² + 0.1 v² + 0.1 u²`` plus ``10 · max(0, h)`` for the soft box ``|p| ≤ 1,
    |v| ≤ 1``; ``N = 15``, ``γ = 0.95``, episodes of 60 steps from
    ``x₀ ~ U([−1, −0.5], [1, 0.5])``.
    """
    dt = 0.1
    A = np.array([[1.0, dt], [0.0, 1.0]])

    def B(m):
        return np.array([[dt * dt / (2 * m)], [dt / m]])

    return _problem(
        "double_integrator",
        f"double integrator, model mass {model_mass:g} (real {mass:g}), unmodelled force",
        A=A, B=B(mass), b=np.zeros(2), A0=A, B0=B(model_mass), b0=np.zeros(2),
        H=2 * np.diag([1.0, 0.1, 0.1]), h=None, x_lb=[-1.0, -1.0], x_ub=[1.0, 1.0], w=10.0,
        u_lb=[-1.0], u_ub=[1.0], noise_std=[0.005, 0.01], noise_mean=B(mass)[:, 0] * force,
        x0_low=[-1.0, -0.5], x0_high=[1.0, 0.5], horizon=15, gamma=0.95, episode_steps=60,
        learnable=learnable)


def _chain_matrices(k: float, c: float, dt: float) -> tuple[Array, Array]:
    """Return the two-mass chain in ``z = (p₁, v₁, p₂ − p₁, v₂ − v₁)``, discretised (ZOH)."""
    # x = (p1, v1, p2, v2): p1'' = −k p1 − k (p1 − p2) − c v1 + u1, p2'' = −k (p2 − p1) − c v2 + u2
    Ac = np.array([[0, 1, 0, 0], [-2 * k, -c, k, 0], [0, 0, 0, 1], [k, 0, -k, -c]], float)
    Bc = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], float)
    T = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [-1, 0, 1, 0], [0, -1, 0, 1]], float)
    Ad, Bd = _zoh(Ac, Bc, dt)
    return T @ Ad @ np.linalg.inv(T), T @ Bd


def spring_chain(*, stiffness: float = 1.0, damping: float = 0.1, model_stiffness: float = 1.6,
                 model_damping: float = 0.3, coupling: float = 0.15, force: float = 0.3,
                 learnable: tuple[str, ...] = SUITE_LEARNABLE) -> SuiteProblem:
    r"""Two unit masses, a spring to the wall and one between them; a force on each mass.

    State ``z = (p₁, v₁, d = p₂ − p₁, ḋ)`` (the plant is simulated in these coordinates),
    ``dt = 0.1``, ``|u_i| ≤ 1``. The polytopic coupling constraint ``|p₂ − p₁| ≤ coupling`` is
    the soft box ``|z₃| ≤ coupling`` (weight 50); ``|p₁| ≤ 1`` and the velocities ``≤ 1`` are
    soft too (weight 50). Cost ``p₁² + d² + 0.1 (v₁² + ḋ²) + 0.1 ‖u‖²``, noise
    ``N(0, 0.005² I)`` on the velocities and an unmodelled constant force ``force`` on the
    second mass, ``N = 15``, ``γ = 0.95``, episodes of 60 steps. The model has stiffness
    ``model_stiffness`` and damping ``model_damping`` (real: ``stiffness``, ``damping``).
    """
    dt = 0.1
    A, B = _chain_matrices(stiffness, damping, dt)
    A0, B0 = _chain_matrices(model_stiffness, model_damping, dt)
    bound = np.array([1.0, 1.0, coupling, 1.0])
    return _problem(
        "spring_chain", "two-mass spring chain (4 states, 2 inputs), soft coupling |p2 - p1|",
        A=A, B=B, b=np.zeros(4), A0=A0, B0=B0, b0=np.zeros(4),
        H=2 * np.diag([1.0, 0.1, 1.0, 0.1, 0.1, 0.1]), h=None, x_lb=-bound, x_ub=bound, w=50.0,
        u_lb=[-1.0, -1.0], u_ub=[1.0, 1.0], noise_std=[0.0, 0.005, 0.0, 0.005],
        noise_mean=B[:, 1] * force, x0_low=[-0.5, -0.2, -0.1, -0.1],
        x0_high=[0.5, 0.2, 0.1, 0.1],
        horizon=15, gamma=0.95, episode_steps=60, learnable=learnable,
        notes="coupling |p2 - p1| <= d written as a soft box on the transformed state "
              "z3 = p2 - p1: the same soft row as LinearMPC(C=..., e=...) in the "
              "original coordinates, kept in this form so the suite's numbers stay comparable")


def _cartpole_matrices(cart_mass: float, pole_mass: float, length: float,
                       dt: float) -> tuple[Array, Array]:
    """Cart-pole linearised at the upright pole (point mass at ``length``), ZOH."""
    g = 9.81
    M, m, L = cart_mass, pole_mass, length
    Ac = np.array([[0, 1, 0, 0], [0, 0, -m * g / M, 0], [0, 0, 0, 1],
                   [0, 0, (M + m) * g / (M * L), 0]], float)
    Bc = np.array([[0], [1 / M], [0], [-1 / (M * L)]], float)
    return _zoh(Ac, Bc, dt)


def cartpole(*, cart_mass: float = 1.0, length: float = 0.5, model_cart_mass: float = 1.2,
             model_length: float = 0.6, force: float = 0.5,
             learnable: tuple[str, ...] = SUITE_LEARNABLE) -> SuiteProblem:
    r"""Build the cart-pole linearised about the upright pole: open-loop unstable.

    ``x = (p, ṗ, φ, φ̇)``, pole mass 0.1, ``dt = 0.05``, force ``|u| ≤ 10``; the real plant
    has ``cart_mass``, ``length`` (unstable eigenvalue ``≈ e^{4.6 dt} ≈ 1.26``), the model
    ``model_cart_mass``, ``model_length``. Cost ``p² + 0.1 ṗ² + 10 φ² + 0.1 φ̇² + 0.01 u²``
    plus ``100 · max(0, h)`` for the soft box ``|p| ≤ 1``, ``|φ| ≤ 0.2`` (velocities free);
    an unmodelled constant force ``force`` on the cart, noise
    ``N(0, diag(0, 0.002², 0, 0.005²))``; ``N = 20``, ``γ = 0.95``; episodes of 60
    steps from ``|p| ≤ 0.3``, ``|φ| ≤ 0.05``.
    """
    dt = 0.05
    A, B = _cartpole_matrices(cart_mass, 0.1, length, dt)
    A0, B0 = _cartpole_matrices(model_cart_mass, 0.1, model_length, dt)
    inf = np.inf
    return _problem(
        "cartpole", "linearised cart-pole (unstable), wrong pole length and cart mass",
        A=A, B=B, b=np.zeros(4), A0=A0, B0=B0, b0=np.zeros(4),
        H=2 * np.diag([1.0, 0.1, 10.0, 0.1, 0.01]), h=None, x_lb=[-1.0, -inf, -0.2, -inf],
        x_ub=[1.0, inf, 0.2, inf], w=100.0, u_lb=[-10.0], u_ub=[10.0],
        noise_std=[0.0, 0.002, 0.0, 0.005], noise_mean=B[:, 0] * force,
        x0_low=[-0.3, -0.1, -0.05, -0.05], x0_high=[0.3, 0.1, 0.05, 0.05], horizon=20,
        gamma=0.95, episode_steps=60, learnable=learnable)


def economic_storage(*, persistence: float = 0.9, model_persistence: float = 0.3,
                     demand: float = 0.5, model_demand: float = 0.3,
                     learnable: tuple[str, ...] = SUITE_LEARNABLE) -> SuiteProblem:
    r"""Produce into a store against a fluctuating price: an economic, indefinite stage cost.

    ``x = (stock, price deviation)``, ``u = production ∈ [0, 1]``:
    ``stock₊ = stock + u − demand + e₁``, ``price₊ = persistence · price + e₂``
    (``e ~ N(0, diag(0.02², 0.3²))``). Stage cost
    ``(1 + price) u + ½ u² + 0.1 stock²`` — the bilinear revenue term makes
    ``H = [[0.2, 0, 0], [0, 0, 1], [0, 1, 1]]`` indefinite (eigenvalue ≈ −0.62) — plus
    ``10 · max(0, h)`` for the soft box ``0 ≤ stock ≤ 2``. The model believes the price
    deviation decays with ``model_persistence`` and the demand is ``model_demand``;
    ``N = 10``, ``γ = 0.95``, episodes of 100 steps from ``stock ∈ [0.5, 1.5]``,
    ``price ∈ [−0.5, 0.5]``.
    """
    A = np.array([[1.0, 0.0], [0.0, persistence]])
    A0 = np.array([[1.0, 0.0], [0.0, model_persistence]])
    B = np.array([[1.0], [0.0]])
    inf = np.inf
    return _problem(
        "economic_storage", "economic storage against an AR(1) price (indefinite cost)",
        A=A, B=B, b=np.array([-demand, 0.0]), A0=A0, B0=B, b0=np.array([-model_demand, 0.0]),
        H=np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 1.0]]),
        h=np.array([0.0, 0.0, 1.0]), x_lb=[0.0, -inf], x_ub=[2.0, inf], w=10.0,
        u_lb=[0.0], u_ub=[1.0], noise_std=[0.02, 0.3], noise_mean=None,
        x0_low=[0.5, -0.5], x0_high=[1.5, 0.5], horizon=10, gamma=0.95, episode_steps=100,
        learnable=learnable)


#: The suite: name -> builder (each called with no argument gives the benchmark's problem).
SUITE: dict[str, Callable[..., SuiteProblem]] = {
    "double_integrator": double_integrator,
    "spring_chain": spring_chain,
    "cartpole": cartpole,
    "economic_storage": economic_storage,
}
