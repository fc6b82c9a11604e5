"""The named parameter set θ of the linear MPC scheme.

:class:`Theta` is a frozen, validated record of every parameter the scheme of
``eq:param_nmpc:valuefunction`` can learn for a linear model. Which entries are learnable
is part of the record (``learnable``: whole fields, index strings such as ``"A[0,1]"``, or
boolean masks); :meth:`Theta.flatten` and :meth:`Theta.unflatten` are the one explicit,
invertible map between θ and the flat vector a learning rule updates (see
:class:`lqmpc.core.params.ParamSet`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from ..core.params import ParamSet, readonly
from ..exceptions import ParameterError

__all__ = ["Theta", "THETA_FIELDS", "SYMMETRIC_FIELDS", "theta_shapes", "GeneralTheta",
           "GENERAL_FIELDS"]

#: Every field of θ in canonical order, with a one-line meaning.
THETA_FIELDS: dict[str, str] = {
    "V0": "constant cost V0",
    "H_lam": "Hessian of the initial cost λθ(x0) = ½x0ᵀH x0 + hᵀx0 + c",
    "h_lam": "gradient of the initial cost λθ",
    "c_lam": "constant of the initial cost λθ",
    "H_l": "Hessian of the stage cost lθ(x,u) = ½zᵀHz + hᵀz + c, z = [x; u]",
    "h_l": "gradient of the stage cost lθ",
    "c_l": "constant of the stage cost lθ",
    "f": "linear stage term fᵀ[x; u] (undiscounted by default, as in eq:MPC:Example1)",
    "H_Vf": "Hessian of the terminal cost Vfθ(x) = ½xᵀHx + hᵀx + c",
    "h_Vf": "gradient of the terminal cost Vfθ",
    "c_Vf": "constant of the terminal cost Vfθ",
    "A": "model state matrix in x₊ = A x + B u + b",
    "B": "model input matrix",
    "b": "model offset (the paper's c_f)",
    "x_lb": "offset x̲ of the state lower bound (learnable tightening/loosening)",
    "x_ub": "offset x̄ of the state upper bound",
}

#: The symmetric matrix fields (``unflatten`` symmetrises them).
SYMMETRIC_FIELDS = frozenset({"H_lam", "H_l", "H_Vf"})


def theta_shapes(nx: int, nu: int) -> dict[str, tuple[int, ...]]:
    """Return the shape of every θ field for ``nx`` states and ``nu`` inputs."""
    nz = nx + nu
    return {
        "V0": (),
        "H_lam": (nx, nx),
        "h_lam": (nx,),
        "c_lam": (),
        "H_l": (nz, nz),
        "h_l": (nz,),
        "c_l": (),
        "f": (nz,),
        "H_Vf": (nx, nx),
        "h_Vf": (nx,),
        "c_Vf": (),
        "A": (nx, nx),
        "B": (nx, nu),
        "b": (nx,),
        "x_lb": (nx,),
        "x_ub": (nx,),
    }


class Theta(ParamSet):
    """Parameters θ of the linear MPC scheme (frozen; arrays are read-only).

    Build one with :meth:`Theta.create`, which fills unspecified fields with zeros
    (Hessians included) and validates shapes and finiteness. Symmetric fields
    (``H_lam``, ``H_l``, ``H_Vf``) must be symmetric. The raw constructor
    ``Theta(nx, nu, values, learnable)`` validates every field too.

    Parameters
    ----------
    nx, nu : int
        State and input dimensions.
    values : dict of str to ndarray
        One array per field of :data:`THETA_FIELDS`.
    learnable : iterable of str or mapping
        The entries a learning rule updates: field names, index strings (``"A[0,1]"``) or
        ``{field: True | boolean mask}``. :meth:`flatten` concatenates exactly these
        (canonical order, row-major), :meth:`unflatten` is its inverse.

    Examples
    --------
    >>> import numpy as np
    >>> th = Theta.create(2, 1, A=np.eye(2), B=[[0.0], [1.0]], learnable=("V0", "b"))
    >>> th.flatten()
    array([0., 0., 0.])
    >>> th.unflatten([1.0, 0.1, 0.2])["b"]
    array([0.1, 0.2])
    >>> Theta.create(2, 1, A=np.eye(2), learnable=("A[0,1]", "b")).labels()
    ['A[0,1]', 'b[0]', 'b[1]']
    """

    FIELDS: ClassVar[dict[str, str]] = THETA_FIELDS
    SYMMETRIC: ClassVar[frozenset[str]] = SYMMETRIC_FIELDS

    @classmethod
    def shapes_for(cls, nx: int, nu: int) -> dict[str, tuple[int, ...]]:
        """Shape of every field (see :func:`theta_shapes`)."""
        return theta_shapes(nx, nu)


#: The θ fields a scheme with stage rows or a terminal set adds (after :data:`THETA_FIELDS`).
GENERAL_FIELDS: dict[str, str] = {
    "e": "offset of the right-hand side of the stage rows C x + D u ≤ e + θ.e",
    "e_f": "offset of the right-hand side of the terminal rows C_f x_N ≤ e_f + θ.e_f",
}


class GeneralTheta(Theta):
    """θ of a scheme with stage rows or a terminal set: :class:`Theta` plus ``e``, ``e_f``.

    Every :class:`Theta` field plus the learnable offsets ``e`` (one per stage row) and
    ``e_f`` (one per terminal row).

    Build one with :meth:`lqmpc.LinearMPC.default_theta` or :meth:`create` (``nc``, ``ncf``:
    the numbers of rows). The offsets enter like ``x_lb``/``x_ub`` do: the gradient of
    ``e`` is ``−Σ_k μ_c,k`` (the multipliers of its rows).

    Examples
    --------
    >>> th = GeneralTheta.create(2, 1, nc=3, ncf=1, learnable=("e",))
    >>> th.labels()
    ['e[0]', 'e[1]', 'e[2]']
    """

    FIELDS: ClassVar[dict[str, str]] = {**THETA_FIELDS, **GENERAL_FIELDS}

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of every field (the row counts are the lengths of ``e`` and ``e_f``)."""
        v = self.values
        return {**theta_shapes(self.nx, self.nu),
                "e": (int(np.size(v["e"])),), "e_f": (int(np.size(v["e_f"])),)}

    @classmethod
    def create(  # type: ignore[override]
        cls, nx: int, nu: int, *, nc: int = 0, ncf: int = 0, learnable: Any = None,
        **fields: Any,
    ) -> GeneralTheta:
        """Create θ; missing fields are zero, ``e``/``e_f`` have ``nc``/``ncf`` entries.

        Raises
        ------
        DimensionError
            ``e`` or ``e_f`` of another length than ``nc``/``ncf``, or a field of the wrong
            shape.
        """
        e = fields.pop("e", None)
        e_f = fields.pop("e_f", None)
        base = Theta.create(nx, nu, **fields)
        values = dict(base.values)
        for name, val, n in (("e", e, nc), ("e_f", e_f, ncf)):
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
                raise ParameterError(f"n{'c' if name == 'e' else 'cf'} must be an integer ≥ 0;"
                                     f" got {n!r}")
            values[name] = readonly(np.zeros(int(n)) if val is None else
                                    cls.check_value(name, val, (int(n),), nx, nu))
        return cls._trusted(base.nx, base.nu, values, learnable)

    @classmethod
    def from_dict(cls, data: Any) -> GeneralTheta:
        """Inverse of :meth:`to_dict`."""
        vals = dict(data["values"])
        learn: Any = list(data["learnable"])
        if data.get("masks"):
            learn = {**{k: True for k in learn},
                     **{k: np.asarray(m, dtype=bool) for k, m in data["masks"].items()}}
        return cls.create(int(data["nx"]), int(data["nu"]), nc=len(vals.get("e", [])),
                          ncf=len(vals.get("e_f", [])), learnable=learn, **vals)
