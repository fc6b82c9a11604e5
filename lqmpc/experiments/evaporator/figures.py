"""The evaporator's figures: ``fig:nmpc_learn`` (θ increments, TD error) and ``fig:nmpc_cl``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..figures import running_mean

__all__ = ["plot_learning", "plot_closed_loop"]

Array = NDArray[np.float64]


def plot_learning(result: dict[str, Any], out: Path, scales: Array) -> Path:
    """Figure ``fig:nmpc_learn``: increments θ − θ₀ (relative to s_i) and τ averaged (1000)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    th = result["hist"]["theta"]
    inc = (th - th[0]) / scales
    steps = np.arange(th.shape[0])
    labels = list(result.get("labels", []))
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    # the entries that carry the policy change (see the module notes) in colour, with
    # their physical increments; the cost entries in grey
    named = {"x_l[0]": "x_l[X2]", "c_f[0]": "c_f[X2]", "c_f[1]": "c_f[P2]"}
    keep = [i for i, lab in enumerate(labels) if lab not in named]
    ax[0].plot(steps, inc[:, keep] if labels else inc, lw=0.6, color="0.7")
    for lab, name in named.items():
        if lab in labels:
            i = labels.index(lab)
            ax[0].plot(steps, inc[:, i], lw=1.2,
                       label=f"{name}: {th[0, i]:+.3g} → {th[-1, i]:+.3g}")
    if any(lab in labels for lab in named):
        ax[0].plot([], [], lw=0.6, color="0.7", label="cost entries (λθ, Vfθ, lθ), x_u")
        ax[0].legend(loc="best", fontsize=8)
    ax[0].set_ylabel("(θ − θ₀) / s")
    ax[0].set_title("parameter increments (relative to each entry's scale)")
    td = result["hist"]["td"]
    k = np.arange(1, td.size + 1)
    ax[1].plot(k, running_mean(td, 1000), label="mean τ")
    ax[1].plot(k, running_mean(np.abs(td), 1000), label="mean |τ|", alpha=0.7)
    ax[1].axhline(0, color="k", lw=0.5)
    ax[1].set_ylabel("TD error (preceding 1000)")
    ax[1].set_xlabel("step")
    ax[1].legend(loc="upper right")
    fig.tight_layout()
    path = out / "learning.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_closed_loop(ev: dict[str, Any], out: Path) -> Path:
    """Figure ``fig:nmpc_cl``: RL − nominal in X2, in ``L`` and in its economic part.

    First held-out episode, with the running mean of the cost differences (dashed).
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    ep = ev["episodes"][0]
    fig, ax = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    ax[0].plot(ep["rl"]["x"][:, 0] - ep["nominal"]["x"][:, 0])
    ax[0].set_ylabel("ΔX2 (RL − nominal)")
    for a, key, label in ((ax[1], "cost", "Δ L (with penalty)"),
                          (ax[2], "economic_cost", "Δ economic cost")):
        d = ep["rl"][key] - ep["nominal"][key]
        a.plot(d, lw=0.8)
        a.plot(np.cumsum(d) / np.arange(1, d.size + 1), "k--", lw=1.0, label="running mean")
        a.set_ylabel(label)
        a.legend(loc="upper right")
    for a in ax:
        a.axhline(0, color="k", lw=0.5)
    ax[2].set_xlabel("step")
    fig.tight_layout()
    path = out / "closed_loop.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
