"""The parameters θ of the ENMPC: :class:`NMPCTheta` on the package's :class:`ParamSet` base.

``θ = (H_λ, h_λ, c_λ, H_Vf, h_Vf, c_Vf, H_l, h_l, c_l, c_f, x_l, x_u)`` of section
"Evaporation Process": full quadratics ``½ vᵀH v + hᵀv + c`` for the initial cost
``λθ(x₀)``, the terminal cost ``Vfθ(x_N)`` and the stage cost ``lθ(x, u)``
(``eq:param_nmpc:valuefunction``), the model offset ``c_f`` of ``fθ = f + c_f`` and the
relaxed state bounds ``x_l, x_u`` (``eq:Const:Relaxation``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike

from ..core.params import ParamSet, readonly
from ..exceptions import ParameterError

__all__ = ["NMPC_THETA_FIELDS", "nmpc_theta_shapes", "NMPCTheta"]

#: θ of the ENMPC in the order of the paper (section "Evaporation Process").
NMPC_THETA_FIELDS: dict[str, str] = {
    "H_lam": "Hessian of the initial cost λθ(x0) = ½x0ᵀH x0 + hᵀx0 + c",
    "h_lam": "gradient of λθ",
    "c_lam": "constant of λθ",
    "H_Vf": "Hessian of the terminal cost Vfθ(x) = ½xᵀHx + hᵀx + c",
    "h_Vf": "gradient of Vfθ",
    "c_Vf": "constant of Vfθ",
    "H_l": "Hessian of the stage cost lθ(x,u) = ½zᵀHz + hᵀz + c, z = [x; u]",
    "h_l": "gradient of lθ",
    "c_l": "constant of lθ",
    "c_f": "model offset, fθ(x, u) = f(x, u) + c_f",
    "x_l": "state lower bound (relaxed)",
    "x_u": "state upper bound (relaxed)",
}


def nmpc_theta_shapes(nx: int, nu: int) -> dict[str, tuple[int, ...]]:
    """Return the shape of every :class:`NMPCTheta` field for ``nx`` states, ``nu`` inputs."""
    nz = nx + nu
    return {
        "H_lam": (nx, nx), "h_lam": (nx,), "c_lam": (),
        "H_Vf": (nx, nx), "h_Vf": (nx,), "c_Vf": (),
        "H_l": (nz, nz), "h_l": (nz,), "c_l": (),
        "c_f": (nx,), "x_l": (nx,), "x_u": (nx,),
    }


class NMPCTheta(ParamSet):
    """Parameters θ of the ENMPC (frozen, arrays read-only), the paper's list of fields.

    Not :class:`lqmpc.Theta`: that record holds a *linear* model (``A, B, b``) and bound
    *offsets*, whereas the ENMPC's model is ``f + c_f`` with ``f`` fixed and the paper learns
    the bounds ``x_l, x_u`` themselves. Both subclass :class:`~lqmpc.core.params.ParamSet`, so
    the API is the same (``create``, ``replace``, ``flatten``/``unflatten``, ``labels``,
    ``learnable``, ``to_dict``/``from_dict``, ``allclose``) and a learning rule written
    against it works with either.

    Parameters
    ----------
    nx, nu : int
        State and input dimensions.
    values : dict of str to ndarray
        One array per field of :data:`NMPC_THETA_FIELDS` (shapes
        :func:`nmpc_theta_shapes`); the Hessians must be symmetric, every field finite except
        the bounds ``x_l``/``x_u`` (``∓inf`` allowed), and ``x_l ≤ x_u``.
    learnable : iterable of str or mapping, optional
        Entries :meth:`flatten` concatenates (field names, index strings such as
        ``"H_l[0,1]"`` or masks; canonical order, row-major). Default: every field.

    Examples
    --------
    >>> import numpy as np
    >>> th = NMPCTheta.create(2, 2, H_l=np.eye(4), x_l=[25, 40], x_u=[100, 80])
    >>> th.n_learnable
    41
    >>> th.unflatten(th.flatten()).allclose(th)
    True
    >>> bool(np.isneginf(NMPCTheta.create(2, 2).x_l).all())  # missing bounds: ∓inf
    True
    """

    FIELDS: ClassVar[dict[str, str]] = NMPC_THETA_FIELDS
    SYMMETRIC: ClassVar[frozenset[str]] = frozenset({"H_lam", "H_Vf", "H_l"})
    MAY_BE_INFINITE: ClassVar[frozenset[str]] = frozenset({"x_l", "x_u"})
    DEFAULT_LEARNABLE: ClassVar[tuple[str, ...]] = tuple(NMPC_THETA_FIELDS)
    KIND: ClassVar[str] = "θ"

    @classmethod
    def shapes_for(cls, nx: int, nu: int) -> dict[str, tuple[int, ...]]:
        """Shape of every field for ``nx`` states and ``nu`` inputs."""
        return nmpc_theta_shapes(nx, nu)

    @classmethod
    def default_value(cls, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """Zeros, except the bounds: ``x_l = −inf`` and ``x_u = +inf`` (unbounded)."""
        fill = -np.inf if name == "x_l" else np.inf if name == "x_u" else 0.0
        return np.full(shape, fill)

    def check_consistency(self) -> None:
        """Require ``x_l ≤ x_u`` elementwise.

        Raises
        ------
        ParameterError
            Some ``x_l[i] > x_u[i]``.
        """
        if np.any(self.values["x_l"] > self.values["x_u"]):
            raise ParameterError("θ fields x_l and x_u must satisfy x_l ≤ x_u elementwise")

    def min_eigenvalues(self) -> dict[str, float]:
        """Smallest eigenvalues of ``H_l`` and ``H_Vf`` (the paper checks both ``≻ 0``)."""
        return {k: float(np.linalg.eigvalsh(self.values[k]).min()) for k in ("H_l", "H_Vf")}

    def gradient_record(self, values: Mapping[str, ArrayLike]) -> NMPCTheta:
        """Return a θ-shaped record of ``∇θ`` with this θ's learnable entries.

        Its :meth:`flatten` is the learning vector (``eq:NMPCQgradient``).
        ``values`` holds one array per field, already of the right shapes (the scheme's
        gradient); they are not validated, and the ``x_l ≤ x_u`` check of a θ does not apply
        (the ``x_l``/``x_u`` entries are gradients).
        """
        vals = {k: readonly(values[k]) for k in NMPC_THETA_FIELDS}
        return type(self)._trusted(self.nx, self.nu, vals, self.learnable, self.masks,
                                   check=False)
