"""The paper's analytical LQR case study, paper values next to ours.

Section "Analytical Case Study: The LQR Case" of Gros & Zanon (IEEE TAC 2020) gives a
scalar example (``A = B = 1``, ``T = 1``, ``R = 2``, ``N = 0``, ``gamma = 1``, model
``A_hat = 2``, ``B_hat = 1``) with closed-form numbers. :func:`lqr_case_study` recomputes
them with :mod:`lqmpc.lqr` and adds a 2-state wrong-model example whose modified cost
``L_hat`` (eq:hatL:Detail) is indefinite and is made positive definite by the
policy-preserving rotation LMI (section "Economic LQR and Cost Modification").
The command ``lqmpc lqr-report`` prints :func:`format_table` of it and writes it as JSON.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .dissipativity import is_strictly_dissipative, rotation_lmi
from .qfunction import modified_stage_cost
from .riccati import dare_solutions, dlqr, riccati_recursion

__all__ = [
    "LMI_BOUND",
    "WrongModelExample",
    "scalar_example",
    "two_state_example",
    "lqr_case_study",
    "format_table",
]

#: Frobenius-norm bound on dS and dR in the report's rotation LMI. The LMI maximises the
#: smallest eigenvalue of the rotated cost, which grows with the bound; a small bound
#: keeps the printed rotation readable.
LMI_BOUND = 3.0


class WrongModelExample(NamedTuple):
    """True system ``(A, B)``, stage cost ``(Q, R, N)`` and a wrong model ``(A_hat, B_hat)``."""

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    Q: NDArray[np.float64]
    R: NDArray[np.float64]
    N: NDArray[np.float64]
    A_hat: NDArray[np.float64]
    B_hat: NDArray[np.float64]
    gamma: float = 1.0


def scalar_example() -> WrongModelExample:
    """Return the scalar example of section "Assumption (eq:StabilityAssumption) in the LQR case".

    Examples
    --------
    >>> from lqmpc.lqr import scalar_example
    >>> float(scalar_example().A_hat[0, 0])
    2.0
    """
    one = np.ones((1, 1))
    return WrongModelExample(
        A=one, B=one, Q=one, R=2 * one, N=0 * one, A_hat=2 * one, B_hat=one, gamma=1.0
    )


def two_state_example() -> WrongModelExample:
    """Return a 2-state, 1-input system with a wrong model (not from the paper).

    The true system is a sampled double integrator with ``Q = I``, ``R = 0.5``; the
    model has wrong coupling, an unstable second mode and a wrong input gain. Its
    ``L_hat`` is indefinite, while ``K_star`` stabilizes the model.

    Examples
    --------
    >>> from lqmpc.lqr import two_state_example
    >>> two_state_example().A_hat.shape
    (2, 2)
    """
    return WrongModelExample(
        A=np.array([[1.0, 0.25], [0.0, 1.0]]),
        B=np.array([[0.03], [0.25]]),
        Q=np.eye(2),
        R=np.array([[0.5]]),
        N=np.zeros((2, 1)),
        A_hat=np.array([[0.9, 0.35], [0.0, 1.1]]),
        B_hat=np.array([[0.05], [0.2]]),
        gamma=1.0,
    )


def _row(quantity: str, paper: float | None, computed: float) -> dict[str, Any]:
    err = None if paper is None else abs(computed - paper)
    return {"quantity": quantity, "paper": paper, "computed": computed, "abs_error": err}


def _scalar_rows() -> list[dict[str, Any]]:
    ex = scalar_example()
    true = dlqr(ex.A, ex.B, ex.Q, ex.R, ex.N, gamma=ex.gamma)
    cost = modified_stage_cost(ex.A, ex.B, ex.Q, ex.R, ex.N, ex.A_hat, ex.B_hat, gamma=ex.gamma)
    sols = dare_solutions(ex.A_hat, ex.B_hat, cost.T, cost.R, cost.N, gamma=ex.gamma)
    stab = next(s for s in sols if s.stabilizing)
    non = next(s for s in sols if not s.stabilizing)
    k_star = float(true.K[0, 0])
    return [
        _row("S (true system)", 2.0, float(true.S[0, 0])),
        _row("K_star", 0.5, k_star),
        _row("T_hat", -5.0, float(cost.T[0, 0])),
        _row("N_hat", -2.0, float(cost.N[0, 0])),
        _row("R_hat", 2.0, float(cost.R[0, 0])),
        _row("model DARE: non-stabilizing S_hat", 2.0, float(non.S[0, 0])),
        _row("  its gain (= K_star)", 0.5, float(non.K[0, 0])),
        _row("  A_hat - B_hat K_star", 1.5, float(non.closed_loop_eigvals[0].real)),
        _row("model DARE: stabilizing S_hat", 7.0, float(stab.S[0, 0])),
        _row("  K_hat", 4.0 / 3.0, float(stab.K[0, 0])),
        _row("  A_hat - B_hat K_hat", 2.0 / 3.0, float(stab.closed_loop_eigvals[0].real)),
        _row("number of real DARE solutions", 2.0, float(len(sols))),
    ]


def _two_state() -> dict[str, Any]:
    ex = two_state_example()
    g = ex.gamma
    true = dlqr(ex.A, ex.B, ex.Q, ex.R, ex.N, gamma=g)
    cost = modified_stage_cost(ex.A, ex.B, ex.Q, ex.R, ex.N, ex.A_hat, ex.B_hat, gamma=g)
    sols = dare_solutions(ex.A_hat, ex.B_hat, cost.T, cost.R, cost.N, gamma=g)
    k_star = true.K
    acl_model = ex.A_hat - ex.B_hat @ k_star
    rec = riccati_recursion(ex.A_hat, ex.B_hat, cost.T, cost.R, cost.N, true.S, 20, gamma=g)
    lmi = rotation_lmi(cost.W, k_star, ex.A_hat, ex.B_hat, gamma=g, bound=LMI_BOUND)
    diss = is_strictly_dissipative(ex.A_hat, ex.B_hat, cost.W, gamma=g)
    match = [bool(np.allclose(s.S, true.S, atol=1e-8)) for s in sols]
    return {
        "S": true.S.tolist(),
        "K_star": k_star.tolist(),
        "W_hat": cost.W.tolist(),
        "W_hat_eigvals": np.linalg.eigvalsh(cost.W).tolist(),
        "rho(A_hat - B_hat K_star)": float(np.abs(np.linalg.eigvals(acl_model)).max()),
        "model DARE solutions": len(sols),
        "stabilizing model DARE solution is S": bool(match[0]) if sols else False,
        "max |K_N - K_star| over N = 1..20": float(np.abs(rec.K - k_star).max()),
        "lmi_bound": LMI_BOUND,
        "lmi_feasible": lmi.feasible,
        "lmi_status": lmi.status,
        "lmi_message": lmi.message,
        "dS": lmi.dS.tolist(),
        "dR": lmi.dR.tolist(),
        "rotated": lmi.rotated.tolist(),
        "rotated_eigvals": np.linalg.eigvalsh(lmi.rotated).tolist(),
        "rotated_terminal S + dS": (true.S + lmi.dS).tolist(),
        "strictly_dissipative (dR = 0)": diss.dissipative,
        "dissipativity_min_eig": diss.min_eig,
    }


def lqr_case_study() -> dict[str, Any]:
    """Compute the paper's LQR case study and a 2-state wrong-model example.

    Returns
    -------
    dict
        ``"scalar"``: a list of rows ``{"quantity", "paper", "computed", "abs_error"}``
        for the scalar example (S, K_star, T_hat, N_hat, R_hat, both model DARE
        solutions, their gains and closed loops); ``"two_state"``: the 2-state example
        of :func:`two_state_example` (indefinite ``L_hat``, model DARE solutions, the
        rotation LMI and a dissipativity check). Everything is JSON-serialisable.

    Examples
    --------
    >>> from lqmpc.lqr import lqr_case_study
    >>> rows = lqr_case_study()["scalar"]
    >>> max(r["abs_error"] for r in rows) < 1e-9
    True
    """
    return {"scalar": _scalar_rows(), "two_state": _two_state()}


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, float | int):
        return f"{x:.10g}"
    arr = np.asarray(x, dtype=float)
    return np.array2string(arr, precision=5, suppress_small=True, separator=", ").replace("\n", "")


def format_table(study: dict[str, Any]) -> str:
    """Return the case study as aligned text tables.

    Parameters
    ----------
    study : dict
        Output of :func:`lqr_case_study`.

    Returns
    -------
    str
    """
    rows = study["scalar"]
    head = ("quantity", "paper", "computed", "|error|")
    body = [
        (r["quantity"], _fmt(r["paper"]), _fmt(r["computed"]), _fmt(r["abs_error"])) for r in rows
    ]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]

    def line(cells: tuple[str, ...]) -> str:
        first = cells[0].ljust(widths[0])
        rest = "  ".join(c.rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True))
        return f"{first}  {rest}"

    out = ["Scalar example (A = B = 1, T = 1, R = 2, N = 0, gamma = 1; A_hat = 2, B_hat = 1)"]
    out.append(line(head))
    out.append("-" * len(out[-1]))
    out.extend(line(b) for b in body)
    out.append("")
    out.append("Two-state wrong-model example (lqmpc.lqr.two_state_example)")
    two = study["two_state"]
    kw = max(len(k) for k in two)
    out.extend(f"{k.ljust(kw)}  {_fmt(v) if not isinstance(v, str) else v}" for k, v in two.items())
    return "\n".join(out)
