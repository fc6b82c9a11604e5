r"""The rule an agent learns with when it is given none: :func:`default_rule`.

A plain gradient step ``θ ← θ + α τ ∇θQ`` (``eq:Qlearning:OnPolicy:Update``) has a step size in
the units of ``1/(cost · ∇Q)``: the same α is tiny on one problem and diverges on the next (the
paper's α = 10⁻⁶ moves nothing on a problem whose costs are 100 times smaller; 10⁻⁴ made the
learned A unstable on a user's 4-state system, issue 17). The default is scale-free instead:

.. math::

    Δθ_i = −α_k\, s_i\, \frac{\hat m_i}{\sqrt{\hat v_i} + ε},\qquad
    α_k = \frac{α}{1 + k/κ},\qquad |Δθ_i| ≤ \max(ρ |θ_i|, 10 α s_i)

— Adam (:func:`~lqmpc.learning.rules.adam`) on the loss gradient the agent feeds it, each
entry scaled by the magnitude ``s_i`` of its θ field at the start
(:func:`~lqmpc.learning.safeguards.field_scales`, 1 for a field that starts at zero), a
Robbins–Monro decay (:class:`~lqmpc.learning.schedules.InverseTime`), a trust region and a
NaN guard. An entry thus moves by about ``α s_i`` per update at first, whatever the costs'
and the gradients' units, and the decay lets the noisy TD steps average out.

The defaults ``α = 3·10⁻⁴`` (``3·10⁻⁵`` for a DPG actor taking plain gradient steps, whose
gradient estimate is noisier), ``κ = 1000``, ``ρ = 0.05`` were chosen on the learning suite
(:mod:`lqmpc.examples.suite`) with seeds 100–101 only; ``benchmarks/bench_suite.py`` reports
them on seeds 1–5 (``benchmarks/README.md``).

The default DPG agent takes natural steps instead (:func:`natural_actor_rule`,
:func:`lqmpc.learning.dpg.natural_policy_step`, ``eq:PiGrad``): a step of Fisher length
``β = 0.5`` (the greedy actions move by half an exploration standard deviation, RMS) after
each batch of at least 250 steps, within the trust region ``ρ``. ``β`` and the batch were
the first values tried; they were compared with ``β = 1`` and without the trust region on
seeds 100–104 of the suite only.
"""

from __future__ import annotations

from ..core.params import ParamSet
from . import rules
from .safeguards import field_scales
from .schedules import InverseTime

__all__ = ["default_rule", "natural_actor_rule", "DEFAULT_LEARNING_RATE",
           "DEFAULT_ACTOR_LEARNING_RATE", "DEFAULT_KAPPA", "DEFAULT_TRUST_REGION",
           "DEFAULT_NATURAL_STEP", "DEFAULT_NATURAL_RIDGE", "DEFAULT_DPG_BATCH"]

#: ``α`` of :func:`default_rule`: the first steps move an entry by about 0.03 % of its scale.
DEFAULT_LEARNING_RATE = 3e-4
#: ``α`` of the actor rule of a :class:`~lqmpc.learning.DPGActorCritic` that takes plain
#: gradient steps (``actor_step="gradient"``, e.g. with a :class:`~lqmpc.learning.CompatibleCritic`
#: and no rule; ten times smaller: the critic's estimate of the policy gradient is noisier than
#: the TD semi-gradient, and Adam turns noise into full-size steps).
DEFAULT_ACTOR_LEARNING_RATE = 3e-5
#: ``κ`` of the decay ``α/(1 + k/κ)`` (updates at full step).
DEFAULT_KAPPA = 1000.0
#: Relative trust region of :func:`default_rule` (and of :func:`natural_actor_rule`).
DEFAULT_TRUST_REGION = 0.05
#: Fisher length ``β`` of the default DPG actor's natural step
#: (:func:`lqmpc.learning.dpg.natural_policy_step`): the RMS change of the greedy action,
#: in units of the exploration's standard deviation.
DEFAULT_NATURAL_STEP = 0.5
#: Relative ridge of the natural step's Fisher matrix (``λ · tr(F)/n_θ``).
DEFAULT_NATURAL_RIDGE = 1e-3
#: Shortest batch of the default DPG agent's LSTD critic (at least ten samples per weight).
DEFAULT_DPG_BATCH = 250


def default_rule(theta: ParamSet, *, learning_rate: float = DEFAULT_LEARNING_RATE,
                 kappa: float = DEFAULT_KAPPA,
                 trust_region: float = DEFAULT_TRUST_REGION) -> rules.GradientTransformation:
    """Return the rule of an agent built without one (see the module docstring).

    ``chain(adam(InverseTime(κ, α)), scale(s), trust_region(ρ, 10 α s), skip_nonfinite())``
    with ``s = field_scales(theta)``.

    Parameters
    ----------
    theta : ParamSet
        The initial θ (its layout and field magnitudes).
    learning_rate, kappa, trust_region : float
        ``α``, ``κ`` and ``ρ``.

    Examples
    --------
    >>> from lqmpc.examples import double_integrator
    >>> rule = default_rule(double_integrator().theta)
    >>> [t.spec["name"] for t in rule.spec["transforms"]]
    ['adam', 'scale', 'trust_region', 'skip_nonfinite']
    """
    s = field_scales(theta)
    return rules.chain(
        rules.adam(InverseTime(float(kappa), float(learning_rate))),
        rules.scale(s),
        rules.trust_region(float(trust_region), 10.0 * float(learning_rate) * s),
        rules.skip_nonfinite(),
    )


def natural_actor_rule(theta: ParamSet, *,
                       trust_region: float = DEFAULT_TRUST_REGION) -> rules.GradientTransformation:
    """Return the actor rule of the default :class:`~lqmpc.learning.DPGActorCritic`.

    ``chain(sgd(1), trust_region(ρ, ρ s), skip_nonfinite())`` with ``s = field_scales(theta)``:
    the natural step (:func:`lqmpc.learning.dpg.natural_policy_step`) already has its length,
    so the rule takes it as it is, bounded entry by entry by the trust region
    ``|Δθ_i| ≤ ρ max(|θ_i|, s_i)``.

    Parameters
    ----------
    theta : ParamSet
        The initial θ (its layout and field magnitudes).
    trust_region : float
        ``ρ``.

    Examples
    --------
    >>> from lqmpc.examples import double_integrator
    >>> rule = natural_actor_rule(double_integrator().theta)
    >>> [t.spec["name"] for t in rule.spec["transforms"]]
    ['sgd', 'trust_region', 'skip_nonfinite']
    """
    s = field_scales(theta)
    return rules.chain(rules.sgd(1.0), rules.trust_region(float(trust_region),
                                                          float(trust_region) * s),
                       rules.skip_nonfinite())
