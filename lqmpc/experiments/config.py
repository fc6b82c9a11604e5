"""Configuration of the linear-example reproduction and the agent it builds.

:class:`LinearConfig` is a frozen, validated record of one run (preset, algorithm, steps,
seed, learning rate, learnable fields, exploration, safeguards); :func:`build_agent` turns it
into a ready (reset) agent. The same config always builds the same agent, so a checkpoint only
stores the config and the agent's state.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..core.validation import check_choice
from ..envs import PaperLinearSystem
from ..examples import PAPER_LEARNABLE, mpcrl_linear_mpc, paper_linear_mpc
from ..exceptions import ParameterError
from ..learning import (
    DPGActorCritic,
    QLearning,
    compiled,
    epsilon_greedy,
    gaussian,
    lstd_q_learning,
    no_exploration,
    rules,
)
from ..mpc import THETA_FIELDS

__all__ = [
    "PRESETS",
    "ALGORITHMS",
    "NO_MODEL_LEARNABLE",
    "DEFAULT_LEARNING_RATES",
    "BACKENDS",
    "COMPILED_ALGORITHMS",
    "LinearConfig",
    "build_agent",
    "env_seed",
]

#: MPC formulations of the linear example.
PRESETS = ("paper", "paper-literal", "mpcrl")
#: Function approximators: the nominal scheme or the scenario tree (section sec:Tree).
SCHEMES = ("nominal", "tree")
#: Learning algorithms.
ALGORITHMS = ("q-learning", "batch-q", "lstd-q", "dpg")
#: θ of the variant without model adaptation (section "Linear MPC": V0, x̲, x̄, f).
NO_MODEL_LEARNABLE = ("V0", "x_lb", "x_ub", "f")
#: Learning rate per algorithm when none is given (paper: α = 1e-6; mpcrl: 5e-2 Newton).
DEFAULT_LEARNING_RATES = {"q-learning": 1e-6, "batch-q": 1e-6, "lstd-q": 5e-2, "dpg": 1e-3}
_EXPLORATIONS = ("none", "epsilon-greedy", "gaussian")
#: Values of ``LinearConfig.backend`` (those of ``QLearning(backend=...)``; default "python").
BACKENDS = compiled.BACKENDS
#: Algorithms that ``backend="compiled"`` runs (on-policy and batch Q-learning: SGD or Newton).
COMPILED_ALGORITHMS = ("q-learning", "lstd-q", "batch-q")


@dataclasses.dataclass(frozen=True)
class LinearConfig:
    """One run of the linear example.

    Parameters
    ----------
    preset : {"paper", "paper-literal", "mpcrl"}
        ``"paper"``: ``eq:MPC:Example1`` with the state bounds on ``x_1..x_N`` (the terminal
        constraint ``h^f(x_N) ≤ σ_N`` of ``eq:Const:Relaxation`` included, the bound on the
        fixed ``x_0 = s`` left out) and the plant cost ``½(‖s‖² + ½a²) + wᵀmax(0, h(s))``.
        ``"paper-literal"``: the bounds on ``x_0..x_{N-1}`` as the sum of
        ``eq:MPC:Example1:Cost`` reads (:func:`lqmpc.examples.paper_linear_mpc` defaults).
        Its stage-0 slack is a constant of the solve, but with the learned offset ``x̲`` it
        puts a cost of the current state into ``Qθ`` that no action can change and the plant
        cost does not have; Q-learning then tightens ``x̲`` until the cost *rises* (measured,
        see the report in ``benchmarks/README.md``). ``"mpcrl"``: mpcrl's formulation
        (:func:`lqmpc.examples.mpcrl_linear_mpc`) with its plant cost (penalty halved) and
        its seed derivation (:func:`env_seed`).
    algorithm : {"q-learning", "batch-q", "lstd-q", "dpg"}
        ``eq:Qlearning:OnPolicy``; ``eq:Qlearning:OffPolicy`` (θ replaced every
        ``policy_update_every`` steps); second-order LSTD-type Q-learning (Newton step);
        DPG actor–critic (``eq:PiGrad``).
    steps, seed : int
        Run length and seed.
    learning_rate : float, optional
        Default per algorithm (:data:`DEFAULT_LEARNING_RATES`).
    learnable : tuple of str
        Learned θ fields (paper: V0, x̲, x̄, b, f, A, B).
    policy_update_every : int
        ``N_upd`` of batch Q-learning.
    exploration : {"none", "epsilon-greedy", "gaussian"}, optional
        Default: none, except Gaussian for DPG.
    epsilon, explore_scale : float
        ε and σ of the exploration.
    critic_learning_rate : float
        DPG critic step.
    clip_step : float, optional
        Clip the norm of every θ step.
    scheme : {"nominal", "tree"}
        The nominal MPC or the scenario tree of :func:`lqmpc.examples.paper_tree_mpc` (noise
        scenarios e ∈ {−0.1, −0.05, 0} of b, learned probabilities).
    tree_weights : tuple of float, optional
        Initial scenario probabilities of the tree (default uniform).
    backend : {"python", "auto", "compiled"}
        How the agent takes its steps (``QLearning(backend=...)``). ``"python"`` (default):
        always :meth:`~lqmpc.learning.QLearning.step` by step (the reference, whose numbers
        the README stores). ``"auto"``: whole blocks of steps in one numba loop
        (:mod:`lqmpc.learning.compiled`) whenever it applies — ``algorithm`` ``"q-learning"``,
        ``"lstd-q"`` or ``"batch-q"`` on the nominal scheme without ``clip_step``, with any
        ``exploration`` — else the Python path, with the reason in the agent's
        ``backend_reason`` and in the run's ``metrics["backend"]``.
        ``"compiled"``: refuse what the loop cannot run. The compiled loop agrees with the
        Python path to rounding (the run is chaotic, so long runs differ in detail, not in
        quality). Part of the configuration: a checkpoint resumes only with the backend it
        was written with (one written before the field existed reads as ``"python"``).
    """

    preset: str = "paper"
    algorithm: str = "q-learning"
    steps: int = 20_000
    seed: int = 1
    learning_rate: float | None = None
    learnable: tuple[str, ...] = PAPER_LEARNABLE
    policy_update_every: int = 1000
    exploration: str | None = None
    epsilon: float = 0.1
    explore_scale: float = 0.1
    critic_learning_rate: float = 1e-2
    clip_step: float | None = None
    scheme: str = "nominal"
    tree_weights: tuple[float, ...] | None = None
    backend: str = "python"

    def __post_init__(self) -> None:
        check_choice(self.preset, "preset", PRESETS)
        check_choice(self.scheme, "scheme", SCHEMES)
        if self.scheme == "tree" and self.preset == "mpcrl":
            raise ParameterError("scheme 'tree' is built on the paper presets, not 'mpcrl'")
        if self.tree_weights is not None and self.scheme != "tree":
            raise ParameterError("tree_weights needs scheme='tree'")
        check_choice(self.algorithm, "algorithm", ALGORITHMS)
        if self.exploration is not None:
            check_choice(self.exploration, "exploration", _EXPLORATIONS)
        if int(self.steps) != self.steps or self.steps < 1:
            raise ParameterError(f"steps must be a positive integer; got {self.steps!r}")
        if self.learning_rate is not None and not (
            np.isfinite(self.learning_rate) and self.learning_rate > 0
        ):
            raise ParameterError(f"learning_rate must be positive; got {self.learning_rate!r}")
        check_choice(self.backend, "backend", BACKENDS)
        self._check_numbers()
        if self.backend == "compiled":
            self._check_compiled()
        object.__setattr__(self, "learnable", tuple(self.learnable))
        object.__setattr__(self, "steps", int(self.steps))
        object.__setattr__(self, "seed", int(self.seed))

    def _check_numbers(self) -> None:
        """Refuse values no run can use (each named in the message)."""
        if isinstance(self.seed, bool) or int(self.seed) != self.seed or self.seed < 0:
            raise ParameterError(f"seed must be an integer ≥ 0; got {self.seed!r}")
        if not (isinstance(self.epsilon, (int, float)) and 0.0 <= self.epsilon <= 1.0):
            raise ParameterError(f"epsilon must be in [0, 1]; got {self.epsilon!r}")
        for name in ("explore_scale", "critic_learning_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ParameterError(f"{name} must be finite and > 0; got {v!r}")
        if self.clip_step is not None and not (
                isinstance(self.clip_step, (int, float)) and np.isfinite(self.clip_step)
                and self.clip_step > 0):
            raise ParameterError(f"clip_step must be finite and > 0 (or None); got "
                                 f"{self.clip_step!r}")
        pue = self.policy_update_every
        if isinstance(pue, bool) or int(pue) != pue or pue < 1:
            raise ParameterError(f"policy_update_every must be an integer ≥ 1; got {pue!r}")
        learn = (self.learnable,) if isinstance(self.learnable, str) else tuple(self.learnable)
        unknown = [k for k in learn if k not in THETA_FIELDS]
        if not learn or unknown:
            raise ParameterError(
                f"learnable must name θ fields of {list(THETA_FIELDS)}; got "
                f"{list(learn)}" + (f" (unknown: {unknown})" if unknown else ""))
        if self.tree_weights is not None:
            w = np.asarray(self.tree_weights, dtype=float)
            if (w.ndim != 1 or w.size != 3 or not np.all(np.isfinite(w)) or np.any(w <= 0)
                    or abs(w.sum() - 1.0) > 1e-9):
                raise ParameterError(
                    "tree_weights must be three positive probabilities summing to 1 (one "
                    f"per noise scenario); got {self.tree_weights!r}")

    def _check_compiled(self) -> None:
        """Refuse the settings that ``backend="compiled"`` cannot run (named in the message)."""
        why = None
        if self.algorithm not in COMPILED_ALGORITHMS:
            why = f"algorithm={self.algorithm!r} (only {', '.join(COMPILED_ALGORITHMS)})"
        elif self.scheme != "nominal":
            why = f"scheme={self.scheme!r} (only the nominal LinearMPC)"
        elif self.clip_step is not None:
            why = "clip_step (only the bare rule chained with skip_nonfinite)"
        if why is not None:
            raise ParameterError(f"backend='compiled' does not support {why}; "
                                 "use backend='python'")

    @property
    def alpha(self) -> float:
        """The learning rate in force."""
        return float(
            DEFAULT_LEARNING_RATES[self.algorithm]
            if self.learning_rate is None else self.learning_rate
        )

    @property
    def exploration_name(self) -> str:
        """The exploration in force."""
        if self.exploration is not None:
            return self.exploration
        return "gaussian" if self.algorithm == "dpg" else "none"

    def replace(self, **changes: Any) -> LinearConfig:
        """Return a copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python representation (JSON)."""
        d = dataclasses.asdict(self)
        d["learnable"] = list(self.learnable)
        d["alpha"] = self.alpha
        d["exploration_in_force"] = self.exploration_name
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LinearConfig:
        """Inverse of :meth:`to_dict`."""
        fields = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in data.items() if k in fields}
        kw["learnable"] = tuple(kw.get("learnable", PAPER_LEARNABLE))
        kw.setdefault("backend", "python")  # written before there was a backend: Python
        return cls(**kw)


def env_seed(config: LinearConfig) -> int:
    """Seed passed to the plant's ``reset``.

    For the mpcrl preset, mpcrl's derivation (``default_rng(seed).integers(2**32)``; seed 69
    gives 228341314, the noise of mpcrl's example); otherwise ``seed`` itself.
    """
    if config.preset == "mpcrl":
        return int(np.random.default_rng(config.seed).integers(2**32))
    return config.seed


def _scheme(config: LinearConfig):
    if config.scheme == "tree":
        from ..examples import paper_tree_mpc

        opts = dict(constrain_x0=False, constrain_terminal=True) if config.preset == "paper" else {}
        return paper_tree_mpc(
            W=config.tree_weights, learnable=(*config.learnable, "logits"), **opts
        )
    if config.preset == "mpcrl":
        return mpcrl_linear_mpc(learnable=config.learnable)
    if config.preset == "paper":
        return paper_linear_mpc(
            learnable=config.learnable, constrain_x0=False, constrain_terminal=True
        )
    return paper_linear_mpc(learnable=config.learnable)


def build_agent(config: LinearConfig, *, reset: bool = True):
    """Build the plant, the MPC and the agent of ``config`` (reset with its seed).

    Every agent gets ``backend=config.backend``; the rule of Q-learning and LSTD-Q is
    ``rules.chain(<sgd or newton>, [clip_by_norm,] skip_nonfinite())``, which the compiled
    backend runs when there is no ``clip_step``.

    Returns
    -------
    agent : QLearning or DPGActorCritic
    """
    mpc, theta = _scheme(config)
    env = PaperLinearSystem(cost="mpcrl" if config.preset == "mpcrl" else "paper")
    name = config.exploration_name
    if name == "none":
        explore = no_exploration()
    elif name == "epsilon-greedy":
        explore = epsilon_greedy(config.epsilon, config.explore_scale)
    else:
        explore = gaussian(config.explore_scale)
    extra = [] if config.clip_step is None else [rules.clip_by_norm(config.clip_step)]
    extra.append(rules.skip_nonfinite())
    alpha = config.alpha
    if config.algorithm == "lstd-q":
        agent = lstd_q_learning(
            env, mpc, theta, learning_rate=alpha, exploration=explore, extra_rules=tuple(extra),
            backend=config.backend,
        )
    elif config.algorithm in ("q-learning", "batch-q"):
        rule = rules.chain(rules.sgd(alpha), *extra)
        if config.algorithm == "batch-q":
            agent = QLearning(
                env, mpc, theta, rule, exploration=explore,
                policy_update_every=config.policy_update_every,
                behaviour_mpc=_scheme(config)[0], backend=config.backend,
            )
        else:
            agent = QLearning(env, mpc, theta, rule, exploration=explore,
                              backend=config.backend)
    else:
        rule = rules.chain(rules.sgd(alpha), *extra)
        agent = DPGActorCritic(
            env, mpc, theta, rule, critic_learning_rate=config.critic_learning_rate,
            exploration=explore, actor_delay=100, backend=config.backend,
        )
    if reset:
        agent.reset(seed=env_seed(config))
    return agent
