"""Parts of :class:`lqmpc.LinearMPC`: θ helpers, the scheme's identity, its fallback forms.

Kept apart from :mod:`lqmpc.mpc.linear` (one module per concept, each under 800 lines); the
methods read the scheme's attributes (``spec``, ``general``, ``builder``, …) only.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from numpy.typing import ArrayLike

from ..core.scheme import SchemeKey, check_theta_kind
from ..exceptions import OptionError
from .condensed import CondensedBuilder
from .general import GeneralSparseBuilder
from .general_condensed import GeneralCondensedBuilder
from .general_diff import check_shapes, p_of
from .sparse import SparseBuilder
from .theta import GeneralTheta, Theta

__all__ = ["LinearParts"]


class LinearParts:
    """θ helpers, identity and fallback builders of :class:`lqmpc.LinearMPC` (a mixin)."""

    def _make_builder(self, spec: Any) -> None:
        """Set ``general``, the builder of the spec's form and, with rows, θ's kind."""
        self.general = spec.general
        if self.general is None:
            self.builder = (CondensedBuilder(spec) if spec.form == "condensed"
                            else SparseBuilder(spec))
            return
        self.builder = (GeneralCondensedBuilder(spec) if spec.form == "condensed"
                        else GeneralSparseBuilder(spec))
        if self.general.nc or self.general.ncf:
            self.theta_type = GeneralTheta
            self._theta_fields = tuple(GeneralTheta.FIELDS)

    def default_theta(self, *, learnable: Any = (), **fields: ArrayLike) -> Theta:
        """Return a θ for this scheme (zeros except the given fields).

        With stage rows or a terminal set it is a :class:`~lqmpc.mpc.theta.GeneralTheta`
        (the offsets ``e``, ``e_f`` sized to the rows).
        """
        if self.theta_type is GeneralTheta:
            return GeneralTheta.create(self.nx, self.nu, nc=self.general.nc,
                                       ncf=self.general.ncf, learnable=learnable, **fields)
        return Theta.create(self.nx, self.nu, learnable=learnable, **fields)

    def _general_default(self, auto: bool, options: Any) -> None:
        """Make the compiled active-set solver the ``"auto"`` backend of a general scheme.

        Where the scheme is general and condensed, given no ``solver_options``, and the
        solver takes its rows (ℓ1-soft, hard and equality rows, no ℓ2 slack weight:
        :func:`lqmpc.solvers.activeset_.takes_general`) with numba; DAQP stays its fallback
        (the ``"condensed"`` form of :meth:`_fallback_labels`) and ``solver="daqp"``.
        """
        from ..solvers import check_options
        from ..solvers.activeset_ import takes_general

        if (auto and not options and self.general is not None
                and self.builder.form == "condensed" and takes_general(self.builder)):
            self.solver = "activeset"
            self.solver_options = check_options("activeset", None)

    def _check_theta(self, theta: Theta) -> Theta:
        check_theta_kind(theta, Theta, "a lqmpc.Theta", self.nx, self.nu)
        if self.general is not None:
            check_shapes(theta, self.spec)
        return theta

    def _p(self, p: Any):
        if p is None:
            return None
        if self.general is None:
            raise OptionError("this scheme takes no per-solve parameters p: build it with "
                              "LinearMPC(..., per_solve=True) (or any general option)")
        return p_of(self, p)

    def _origin(self) -> SchemeKey:
        """Return the identity every solution of this scheme carries (class and structure)."""
        if self._key is None:
            items = {f.name: getattr(self.spec, f.name) for f in dataclasses.fields(self.spec)}
            gen = items.pop("general")
            if gen is not None:  # the default scheme keeps the key it always had
                items.update({f"general.{f.name}": getattr(gen, f.name)
                              for f in dataclasses.fields(gen)})
            self._key = SchemeKey.of(self, items)
        return self._key

    def _fallback_builder(self, base: str):
        """Return the builder of fallback form ``base`` (built once)."""
        b = self._alt_builders.get(base)
        if b is None and self.general is not None:
            if base == "sparse":
                b = self._sparse_reference()
            else:
                b = GeneralCondensedBuilder(self.spec.replace(form="condensed"),
                                            self._sparse_reference())
            self._alt_builders[base] = b
        if b is None:
            if base == "sparse":
                b = self._sparse_reference()
            elif base == "condensed":
                b = CondensedBuilder(self.spec.replace(form="condensed"))
            elif base == "prestabilized":
                b = CondensedBuilder(self.spec.replace(form="condensed", prestabilize="lqr"))
            else:  # pragma: no cover - the labels are the scheme's own
                raise OptionError(f"unknown fallback form {base!r}")
            self._alt_builders[base] = b
        return b
