"""The three figures of a learning run, for any scheme and plant (matplotlib, Agg backend).

* ``trajectories.png`` — every state and input with its bounds (the paper's
  ``fig:Altogether_Traj``);
* ``parameters.png`` — θ trajectories by field, reference values dashed (for the linear
  example the real A, B: ``fig:Altogether_Param``);
* ``cost_td.png`` — stage cost and TD error (``fig:Altogether_CostDelta``).

The ``*_band`` variants draw the mean ± one standard deviation across seeds. Bounds and
reference values are arguments (:class:`Bounds`); the paper's preset passes its own.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["plot_run", "plot_seeds", "running_mean", "Bounds"]


class Bounds(NamedTuple):
    """What the figures draw besides the recorded data.

    Attributes
    ----------
    x_lb, x_ub, u_lb, u_ub : array_like or None
        State and input bounds (``±inf`` or None: not drawn).
    reference : mapping of str to float
        Reference values of θ entries by label (e.g. ``{"A[0,1]": 0.25}``), drawn dashed.
    state_names, input_names : sequence of str, optional
        Axis labels (default ``x_1, …`` and ``u_1, …``).
    """

    x_lb: Sequence[float] | None = None
    x_ub: Sequence[float] | None = None
    u_lb: Sequence[float] | None = None
    u_ub: Sequence[float] | None = None
    reference: Mapping[str, float] = {}
    state_names: Sequence[str] | None = None
    input_names: Sequence[str] | None = None


def _bound(b, i):
    if b is None:
        return None
    v = float(np.asarray(b, dtype=float).ravel()[i])
    return v if np.isfinite(v) else None


def _names(given, prefix, n):
    if given is not None and len(given) == n:
        return list(given)
    return [f"${prefix}_{{{i + 1}}}$" for i in range(n)]


def _traj_axes(plt, nx: int, nu: int):
    fig, ax = plt.subplots(nx + nu, 1, figsize=(7, 1.6 * (nx + nu) + 1.2), sharex=True)
    return fig, np.atleast_1d(ax)


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def running_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` samples (NaNs ignored), same length as ``x``."""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    c = np.concatenate([[0.0], np.cumsum(np.where(ok, x, 0.0))])
    n = np.concatenate([[0], np.cumsum(ok)])
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(0, idx - window)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (c[idx] - c[lo]) / (n[idx] - n[lo])


def _groups(labels):
    groups: dict[str, list[int]] = {}
    for i, lab in enumerate(labels):
        groups.setdefault(lab.split("[")[0], []).append(i)
    return groups


def _draw_bounds(ax, lo, hi):
    for v in (lo, hi):
        if v is not None:
            ax.axhline(v, color="k", ls="--", lw=0.8)


def plot_run(arrays: dict[str, np.ndarray], out: Path, *, title: str = "",
             bounds: Bounds | None = None) -> list[Path]:
    """Write the three figures of one run into ``out``; return their paths.

    ``arrays`` holds the keys of :meth:`lqmpc.learning.History.to_arrays`; a subsample
    (:meth:`lqmpc.experiments.HistoryReader.to_arrays` with ``max_points``) adds ``steps``
    and ``theta_steps``, the time steps of its rows (the running means are then over
    subsampled points). Every state and input is drawn, whatever ``nx`` and ``nu``.
    """
    bounds = Bounds() if bounds is None else bounds
    plt = _plt()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    states, actions = arrays["states"], arrays["actions"]
    costs, td, theta = arrays["costs"], arrays["td_errors"], arrays["theta"]
    labels = [str(s) for s in arrays["labels"]]
    k = np.asarray(arrays["steps"]) if "steps" in arrays else np.arange(costs.size)
    paths = []

    nx, nu = states.shape[1], actions.shape[1]
    fig, ax = _traj_axes(plt, nx, nu)
    xn = _names(bounds.state_names, "x", nx)
    un = _names(bounds.input_names, "u", nu)
    for i in range(nx):
        ax[i].plot(k, states[:, i], lw=0.5)
        _draw_bounds(ax[i], _bound(bounds.x_lb, i), _bound(bounds.x_ub, i))
        ax[i].set_ylabel(xn[i])
    for j in range(nu):
        ax[nx + j].plot(k, actions[:, j], lw=0.5, color="C2")
        _draw_bounds(ax[nx + j], _bound(bounds.u_lb, j), _bound(bounds.u_ub, j))
        ax[nx + j].set_ylabel(un[j])
    ax[-1].set_xlabel("time step")
    ax[0].set_title(title or "State and input trajectories")
    fig.tight_layout()
    paths.append(out / "trajectories.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    groups = _groups(labels)
    fig, axes = plt.subplots(len(groups), 1, figsize=(7, 1.6 * len(groups) + 1), sharex=True)
    axes = np.atleast_1d(axes)
    kt = (np.asarray(arrays["theta_steps"]) if "theta_steps" in arrays
          else np.arange(theta.shape[0]))
    for ax, (name, idx) in zip(axes, groups.items(), strict=True):
        for j, i in enumerate(idx):
            ax.plot(kt, theta[:, i], lw=1.0, color=f"C{j % 10}", label=labels[i])
            real = bounds.reference.get(labels[i])
            if real is not None:
                ax.axhline(real, color=f"C{j % 10}", ls="--", lw=0.8)
        ax.set_ylabel(name)
        ax.legend(fontsize=6, loc="upper left", ncol=4)
    axes[-1].set_xlabel("time step")
    note = " (reference values dashed)" if bounds.reference else ""
    axes[0].set_title((title + ": " if title else "") + "parameters θ" + note)
    fig.tight_layout()
    paths.append(out / "parameters.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    win = max(10, costs.size // 100)
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].semilogy(k, np.maximum(costs, 1e-6), lw=0.4, alpha=0.6, label="L(s, a)")
    ax[0].semilogy(k, running_mean(costs, win), lw=1.2, color="k", label=f"mean over {win}")
    ax[0].set_ylabel("stage cost")
    ax[0].legend(fontsize=7)
    ax[1].plot(k, td, lw=0.4, alpha=0.6, label="τ")
    ax[1].plot(k, running_mean(td, win), lw=1.2, color="k", label=f"mean over {win}")
    ax[1].axhline(0.0, color="grey", lw=0.8)
    ax[1].set_ylabel("TD error")
    ax[1].set_xlabel("time step")
    ax[1].legend(fontsize=7)
    ax[0].set_title(title or "Stage cost and TD error")
    fig.tight_layout()
    paths.append(out / "cost_td.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def _band(ax, k, data, color, label):
    m, s = np.nanmean(data, axis=0), np.nanstd(data, axis=0)
    ax.plot(k, m, color=color, lw=1.2, label=label)
    ax.fill_between(k, m - s, m + s, color=color, alpha=0.25, lw=0)


def plot_seeds(per_seed: list[dict[str, np.ndarray]], out: Path, *, title: str = "",
               bounds: Bounds | None = None) -> list[Path]:
    """Mean ± std across seeds of the three figures' quantities; return the paths."""
    bounds = Bounds() if bounds is None else bounds
    plt = _plt()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = min(a["costs"].size for a in per_seed)
    k = np.arange(n)
    win = max(10, n // 100)
    labels = [str(s) for s in per_seed[0]["labels"]]
    paths = []

    nx, nu = per_seed[0]["states"].shape[1], per_seed[0]["actions"].shape[1]
    fig, ax = _traj_axes(plt, nx, nu)
    xn = _names(bounds.state_names, "x", nx)
    un = _names(bounds.input_names, "u", nu)
    for i in range(nx):
        _band(ax[i], k, np.array([a["states"][:n, i] for a in per_seed]), "C0", "mean ± std")
        _draw_bounds(ax[i], _bound(bounds.x_lb, i), _bound(bounds.x_ub, i))
        ax[i].set_ylabel(xn[i])
    for j in range(nu):
        _band(ax[nx + j], k, np.array([a["actions"][:n, j] for a in per_seed]), "C2",
              "mean ± std")
        _draw_bounds(ax[nx + j], _bound(bounds.u_lb, j), _bound(bounds.u_ub, j))
        ax[nx + j].set_ylabel(un[j])
    ax[-1].set_xlabel("time step")
    ax[0].set_title(title or f"State and input ({len(per_seed)} seeds)")
    fig.tight_layout()
    paths.append(out / "trajectories_band.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    groups = _groups(labels)
    fig, axes = plt.subplots(len(groups), 1, figsize=(7, 1.6 * len(groups) + 1), sharex=True)
    axes = np.atleast_1d(axes)
    kt = np.arange(n + 1)
    for ax, (name, idx) in zip(axes, groups.items(), strict=True):
        for j, i in enumerate(idx):
            _band(ax, kt, np.array([a["theta"][: n + 1, i] for a in per_seed]), f"C{j % 10}",
                  labels[i])
            real = bounds.reference.get(labels[i])
            if real is not None:
                ax.axhline(real, color=f"C{j % 10}", ls="--", lw=0.8)
        ax.set_ylabel(name)
        ax.legend(fontsize=6, loc="upper left", ncol=4)
    axes[-1].set_xlabel("time step")
    axes[0].set_title(title or f"Parameters θ ({len(per_seed)} seeds)")
    fig.tight_layout()
    paths.append(out / "parameters_band.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    _band(ax[0], k, np.array([running_mean(a["costs"][:n], win) for a in per_seed]), "C0",
          f"stage cost, mean over {win}")
    ax[0].set_yscale("log")
    ax[0].legend(fontsize=7)
    _band(ax[1], k, np.array([running_mean(a["td_errors"][:n], win) for a in per_seed]), "C1",
          f"TD error, mean over {win}")
    ax[1].axhline(0.0, color="grey", lw=0.8)
    ax[1].legend(fontsize=7)
    ax[1].set_xlabel("time step")
    ax[0].set_title(title or f"Stage cost and TD error ({len(per_seed)} seeds)")
    fig.tight_layout()
    paths.append(out / "cost_td_band.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
