r"""Grids of settings × seeds of the linear example, in parallel, resumable (``lqmpc sweep``).

Every cell (one setting, one seed) is a :func:`lqmpc.experiments.run_learning` run in its
own folder; cells run in parallel with joblib (processes, ``loky``, by default). A cell is
finished when its completion marker ``DONE.json`` exists (written atomically after its
metrics); a rerun skips finished cells and resumes unfinished ones from their checkpoint,
so a killed sweep is continued by running the same command again. Raising ``steps``
continues finished cells from their last checkpoint too. Layout::

    out/
      sweep.json            the grid, the seeds and the base configuration
      summary.csv           one row per cell: setting, seed, status, metrics, timing
      summary.md            the same as a table, and mean ± std across seeds per setting
      cells/
        learning_rate-1e-06/seed-1/   metrics.json  history.npz  history/  checkpoint.json
                                      DONE.json (config, outcome)
        ...

Python API
----------
>>> from lqmpc.experiments.sweep import run_sweep
>>> res = run_sweep({"learning_rate": [1e-6, 1e-5], "algorithm": ["q-learning", "batch-q"]},
...                 seeds=[1, 2, 3], out="sweep-out", base={"steps": 20_000},
...                 jobs=4)                                      # doctest: +SKIP
>>> print(res.markdown)                                          # doctest: +SKIP

``grid`` is a mapping from :class:`~lqmpc.experiments.LinearConfig` field names to lists
of values (their Cartesian product), or a list of settings (dicts) for an explicit set;
``base`` holds the fields every cell shares. Command line::

    lqmpc sweep --grid learning_rate=1e-6,1e-5 --grid algorithm=q-learning,batch-q \
        --set steps=20000 --seeds 1..3 --jobs 4 --out sweep-out

More than one machine
---------------------
The cells are plain joblib tasks, so any joblib backend runs them. With ``backend=None``
(the default) the backend in force is used: ``loky`` processes, unless a
:func:`joblib.parallel_config` context selects another. Dask and Ray are not dependencies
of lqmpc; install them where you use them. The output folder must be on a file system
that every worker sees (NFS, a shared volume).

Dask (``pip install "dask[distributed]"``)::

    import joblib
    from dask.distributed import Client
    from lqmpc.experiments.sweep import run_sweep

    client = Client("tcp://scheduler:8786")   # or Client() for a local cluster
    with joblib.parallel_config(backend="dask"):
        run_sweep(grid, seeds, "/shared/sweep-out", jobs=-1)

Ray (``pip install ray``)::

    import joblib, ray
    from ray.util.joblib import register_ray

    ray.init(address="auto")
    register_ray()
    with joblib.parallel_config(backend="ray"):
        run_sweep(grid, seeds, "/shared/sweep-out", jobs=-1)

``lqmpc sweep --backend dask --address tcp://scheduler:8786`` and
``--backend ray --address auto`` do the same from the command line.
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import hashlib
import io
import itertools
import json
import re
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..exceptions import MissingDependencyError, ParameterError
from .io import write_json
from .lock import FolderLock
from .progress import Progress, StepReporter, progress_scope

__all__ = [
    "SWEEPABLE",
    "DONE",
    "Cell",
    "SweepResult",
    "expand_grid",
    "sweep_cells",
    "run_sweep",
    "parse_setting",
    "cluster_context",
]

#: Completion marker of a cell (written atomically when the cell is finished).
DONE = "DONE.json"
#: Metric columns of the summary: (column, getter on a run's metrics).
_METRICS = (
    ("stage_cost_early", lambda m: m["windows"]["early"]["stage_cost"]["mean"]),
    ("stage_cost_late", lambda m: m["windows"]["late"]["stage_cost"]["mean"]),
    ("td_error_early", lambda m: m["windows"]["early"]["td_error"]["mean"]),
    ("td_error_late", lambda m: m["windows"]["late"]["td_error"]["mean"]),
    ("violations_early", lambda m: m["windows"]["early"]["violations_x1_ge_0"]),
    ("violations_late", lambda m: m["windows"]["late"]["violations_x1_ge_0"]),
    ("stage_cost_mean", lambda m: m["stage_cost_total_mean"]),
    ("wall_time_s", lambda m: m.get("timing", {}).get("wall_time_s")),
    ("steps_per_s", lambda m: m.get("timing", {}).get("steps_per_second")),
)


def _config_fields() -> dict[str, dataclasses.Field]:
    from .config import LinearConfig

    return {f.name: f for f in dataclasses.fields(LinearConfig)}


#: Settings a sweep may vary or fix (every :class:`~lqmpc.experiments.LinearConfig` field
#: but ``seed``, which the seeds give).
SWEEPABLE: tuple[str, ...] = tuple(k for k in _config_fields() if k != "seed")


class Cell(NamedTuple):
    """One run of a sweep: its setting (the varied fields), seed, full config and folder."""

    setting: dict[str, Any]
    seed: int
    config: Any  # LinearConfig
    folder: Path


class SweepResult(NamedTuple):
    """Outcome of :func:`run_sweep`.

    ``rows`` has one dict per cell (the summary's columns); ``status`` counts the cells
    that ran from scratch (``"ran"``), continued from a checkpoint (``"resumed"``) or were
    finished already (``"skipped"``).
    """

    rows: list[dict[str, Any]]
    out: Path
    csv: Path
    markdown: str
    status: dict[str, int]


# ---------------------------------------------------------------------- grid


def _check_key(key: str, where: str) -> None:
    if key == "seed":
        raise ParameterError(
            f"{where} key 'seed' is not allowed: give the seeds separately (seeds=[...] or "
            "--seeds A..B)"
        )
    if key not in SWEEPABLE:
        near = difflib.get_close_matches(key, SWEEPABLE, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise ParameterError(
            f"unknown {where} key {key!r}{hint}; valid keys are the LinearConfig fields: "
            + ", ".join(SWEEPABLE)
        )


def _grid_values(key: str, v: Any) -> list[Any]:
    if isinstance(v, (str, bytes)) or not isinstance(v, (Sequence, np.ndarray)):
        return [v]
    v = list(v)
    if not v:
        raise ParameterError(f"grid key {key!r} has no values")
    if key == "learnable" and all(isinstance(x, str) for x in v):
        raise ParameterError(
            "grid key 'learnable' takes a list of field tuples, e.g. "
            f"[('V0', 'x_lb', 'f'), ('V0', 'f')]; got {v!r}"
        )
    return v


def expand_grid(grid: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Return the settings of ``grid``: the product of a mapping of lists, or a list of dicts.

    Raises
    ------
    ParameterError
        A key is not a :class:`~lqmpc.experiments.LinearConfig` field (the message names
        it), is ``seed``, has no values, or a setting repeats.
    """
    if isinstance(grid, Mapping):
        keys = list(grid)
        values = []
        for k in keys:
            _check_key(k, "grid")
            values.append(_grid_values(k, grid[k]))
        settings = [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*values)]
    else:
        settings = []
        for s in grid:
            if not isinstance(s, Mapping):
                raise ParameterError(f"a list grid must hold dicts; got {type(s).__name__}")
            for k in s:
                _check_key(k, "grid")
            settings.append(dict(s))
    seen = set()
    for s in settings:
        if "learnable" in s:
            s["learnable"] = tuple(s["learnable"])
        key = json.dumps(s, sort_keys=True, default=str)
        if key in seen:
            raise ParameterError(f"the grid repeats the setting {s}")
        seen.add(key)
    return settings or [{}]


def _slug_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "+".join(_slug_value(x) for x in v)
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _cell_dirname(setting: Mapping[str, Any]) -> str:
    if not setting:
        return "base"
    text = "__".join(f"{k}-{_slug_value(v)}" for k, v in setting.items())
    text = re.sub(r"[^A-Za-z0-9.+_=-]", "_", text)
    if len(text) > 96:
        digest = hashlib.sha1(text.encode()).hexdigest()[:10]
        text = f"{text[:80]}-{digest}"
    return text


def sweep_cells(grid, seeds: Sequence[int], out: Path | str, *,
                base: Mapping[str, Any] | Any = None) -> list[Cell]:
    """Return the cells of a sweep (validated configs and folders), without running them."""
    from .config import LinearConfig

    if isinstance(base, LinearConfig):
        base_cfg = base
    else:
        base = dict(base or {})
        for k in base:
            _check_key(k, "base")
        base_cfg = LinearConfig(**base)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ParameterError("seeds must hold at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ParameterError(f"seeds repeat: {seeds}")
    out = Path(out)
    cells = []
    for setting in expand_grid(grid):
        for seed in seeds:
            try:
                cfg = base_cfg.replace(**setting, seed=seed)
            except (TypeError, ValueError) as exc:
                raise ParameterError(f"setting {setting}: {exc}") from exc
            cells.append(Cell(setting, seed, cfg,
                              out / "cells" / _cell_dirname(setting) / f"seed-{seed}"))
    return cells


# ---------------------------------------------------------------------- cells


def _read_done(folder: Path, config_dict: dict[str, Any]) -> dict[str, Any] | None:
    path = folder / DONE
    if not path.exists():
        return None
    try:
        done = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    from .config import LinearConfig

    saved = done.get("config")
    try:  # a config written before a field existed reads as that field's default
        same = saved == config_dict or (
            isinstance(saved, dict) and LinearConfig.from_dict(saved).to_dict() == config_dict)
    except (TypeError, ValueError):
        same = False
    return done if same else None


def _run_cell(config_dict: dict[str, Any], folder: str, checkpoint_every: int,
              figures: bool, progress: StepReporter | None = None,
              label: str = "") -> dict[str, Any]:
    """Run (or resume, or skip) one cell; return its outcome (metrics and status)."""
    from .config import LinearConfig
    from .linear import run_learning, summary_line
    from .runner import CHECKPOINT

    config = LinearConfig.from_dict(config_dict)
    folder_p = Path(folder)
    done = _read_done(folder_p, config.to_dict())
    if done is not None:
        metrics = json.loads((folder_p / "metrics.json").read_text())
        if progress is not None:
            progress(config.steps, config.steps)
            progress.finish(f"{label or folder}: skipped (finished before)")
        return {"status": "skipped", "metrics": metrics, "diverged": done.get("diverged")}
    (folder_p / DONE).unlink(missing_ok=True)
    status = "resumed" if (folder_p / CHECKPOINT).exists() else "ran"
    try:
        res = run_learning(config, folder_p, checkpoint_every=checkpoint_every, resume=True,
                           figures=figures, progress=False if progress is None else progress)
    except Exception as exc:  # noqa: BLE001 - a failing cell must not abort the sweep
        return {"status": "failed", "metrics": None, "diverged": None,
                "error": f"{type(exc).__name__}: {exc}"}
    write_json(folder_p / DONE, {
        "config": config.to_dict(), "steps": res.metrics["steps"], "diverged": res.diverged,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
    })
    if progress is not None:
        progress.finish(f"{summary_line(label or folder, res.metrics)} [{status}]")
    return {"status": status, "metrics": res.metrics, "diverged": res.diverged}


def _row(cell: Cell, outcome: dict[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    m = outcome["metrics"] or {}
    row: dict[str, Any] = {k: _slug_value(cell.setting[k]) if k == "learnable"
                           else cell.setting.get(k) for k in keys}
    row.update(seed=cell.seed, status=outcome["status"], steps=m.get("steps"))
    for name, get in _METRICS:
        try:
            row[name] = get(m)
        except (KeyError, TypeError):
            row[name] = None
    row["diverged"] = bool(outcome.get("diverged"))
    row["error"] = outcome.get("error") or ""
    row["folder"] = str(cell.folder)
    return row


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def _markdown(rows: list[dict[str, Any]], keys: Sequence[str], title: str) -> str:
    cols = [*keys, "seed", "status", "steps", *(n for n, _ in _METRICS), "diverged"]
    lines = [f"# {title}", "", "## Cells", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in rows]
    failed = [r for r in rows if r["status"] == "failed"]
    if failed:
        lines += ["", "## Failed cells", ""]
        lines += [f"- `{r['folder']}` (seed {r['seed']}): {r['error']}" for r in failed]
    agg_cols = ("stage_cost_late", "violations_late", "td_error_late", "steps_per_s")
    lines += ["", "## Per setting (mean ± std across seeds)", "",
              "| " + " | ".join([*keys, "seeds", *agg_cols]) + " |",
              "|" + "---|" * (len(keys) + 1 + len(agg_cols))]
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(_fmt(r[k]) for k in keys), []).append(r)
    for gkey, rs in groups.items():
        cells = list(gkey) + [str(len(rs))]
        for c in agg_cols:
            v = np.array([np.nan if r[c] is None else float(r[c]) for r in rs])
            cells.append(f"{np.nanmean(v):.4g} ± {np.nanstd(v):.2g}"
                         if np.isfinite(v).any() else "")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_sweep(
    grid: Mapping[str, Any] | Sequence[Mapping[str, Any]],
    seeds: Sequence[int],
    out: Path | str,
    *,
    base: Mapping[str, Any] | Any = None,
    jobs: int | None = None,
    backend: str | None = None,
    checkpoint_every: int = 1000,
    figures: bool = False,
    progress: bool | str | Progress = False,
) -> SweepResult:
    """Run every setting of ``grid`` for every seed, in parallel; write the summary.

    Parameters
    ----------
    grid : mapping or sequence of mappings
        ``{field: [values, ...]}`` (Cartesian product) or ``[{field: value, ...}, ...]``,
        fields of :class:`~lqmpc.experiments.LinearConfig` (``algorithm``,
        ``learning_rate``, ``preset``, ``steps``, ``learnable``, ...; not ``seed``).
    seeds : sequence of int
        The seeds of every setting.
    out : path
        Output folder (see the module docstring for its layout).
    base : mapping or LinearConfig, optional
        Fields shared by every cell (default: :class:`~lqmpc.experiments.LinearConfig`'s).
    jobs : int, optional
        joblib ``n_jobs`` (None: the ``parallel_config`` in force, else 1; -1: all cores).
    backend : str, optional
        joblib backend (None: the one in force, ``loky`` processes by default; see the
        module docstring for Dask and Ray).
    checkpoint_every : int
        Steps between a cell's checkpoints (what a killed cell loses at most).
    figures : bool
        Write each cell's three figures.
    progress : bool, str or Progress
        One bar over the steps of every cell, fed by the workers (whatever the joblib
        backend, when they run on this machine), with one line per finished cell; a mode of
        :func:`~lqmpc.experiments.progress.resolve_mode` (True: ``"auto"``, a bar on a
        terminal and only the lines otherwise; ``"lines"``; False: nothing) or a
        :class:`~lqmpc.experiments.progress.Progress` to report to.

    Returns
    -------
    SweepResult
        The summary rows (also in ``out/summary.csv`` and ``out/summary.md``) and how many
        cells ran, resumed or were skipped.

    Raises
    ------
    ParameterError
        A bad grid or base key (named in the message) or value, before anything runs.
    """
    cells = sweep_cells(grid, seeds, out, base=base)  # validates every config first
    out = Path(out)
    with FolderLock(out):
        return _run_cells(cells, grid, seeds, out, jobs, backend, checkpoint_every, figures,
                          progress)


def _run_cells(cells: list[Cell], grid: Any, seeds: Sequence[int], out: Path,
               jobs: int | None, backend: str | None, checkpoint_every: int, figures: bool,
               progress: bool) -> SweepResult:
    from joblib import Parallel, delayed

    keys = list(dict.fromkeys(k for c in cells for k in c.setting))
    write_json(out / "sweep.json", {
        "grid": grid if isinstance(grid, Mapping) else list(grid),
        "seeds": [int(s) for s in seeds],
        "base": {k: v for k, v in cells[0].config.to_dict().items()
                 if k not in keys and k != "seed"},
        "cells": [str(c.folder.relative_to(out)) for c in cells],
    })
    outcomes: dict[int, dict[str, Any]] = {}
    todo = []
    for i, c in enumerate(cells):
        done = _read_done(c.folder, c.config.to_dict())
        if done is not None and (c.folder / "metrics.json").exists():
            metrics = json.loads((c.folder / "metrics.json").read_text())
            outcomes[i] = {"status": "skipped", "metrics": metrics,
                           "diverged": done.get("diverged")}
        else:
            todo.append(i)
    prog, scope = progress_scope(progress, desc=f"sweep, {len(cells)} cells")
    with scope:
        labels = [str(c.folder.relative_to(out / "cells")) for c in cells]
        reps = {}
        for i, c in enumerate(cells):
            done_steps = c.config.steps if i in outcomes else 0
            reps[i] = prog.add(labels[i], c.config.steps, done=done_steps)
        if todo:
            try:
                par = Parallel(n_jobs=jobs, backend=backend, return_as="generator")
            except ValueError:  # Ray's and multiprocessing's backends return a list only
                par = Parallel(n_jobs=jobs, backend=backend)
            gen = par(
                delayed(_run_cell)(cells[i].config.to_dict(), str(cells[i].folder),
                                   checkpoint_every, figures, reps[i], labels[i])
                for i in todo
            )
            for i, outcome in zip(todo, gen, strict=True):
                outcomes[i] = outcome
    rows = [_row(c, outcomes[i], keys) for i, c in enumerate(cells)]
    csv_path = out / "summary.csv"
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    csv_path.write_text(buf.getvalue())
    b = cells[0].config
    title = (f"Sweep: {len(cells) // len(seeds)} setting(s) × {len(seeds)} seed(s), "
             f"{b.steps if 'steps' not in keys else 'various'} steps")
    md = _markdown(rows, keys, title)
    (out / "summary.md").write_text(md)
    status = {s: sum(r["status"] == s for r in rows)
              for s in ("ran", "resumed", "skipped", "failed")}
    return SweepResult(rows, out, csv_path, md, status)


# ---------------------------------------------------------------------- settings as text


def _coerce(key: str, text: str) -> Any:
    field = _config_fields()[key]
    t = str(field.type)
    text = text.strip()
    if key == "learnable":
        return tuple(s for s in text.split("+") if s)
    if text.lower() == "none" and "None" in t:
        return None
    try:
        if t.startswith("int"):
            return int(text)
        if t.startswith("float"):
            return float(text)
    except ValueError:
        raise ParameterError(f"{key} takes a number; got {text!r}") from None
    return text


def parse_setting(text: str) -> tuple[str, list[Any]]:
    """Parse ``"key=v1,v2"`` into ``(key, [v1, v2])``, typed like the LinearConfig field.

    ``learnable`` values join their fields with ``+`` (``learnable=V0+x_lb+f,V0+f``);
    ``none`` is None where the field allows it.
    """
    if "=" not in text:
        raise ParameterError(f"a setting looks like KEY=V1,V2; got {text!r}")
    key, values = text.split("=", 1)
    key = key.strip().replace("-", "_")
    _check_key(key, "grid")
    vals = [_coerce(key, v) for v in values.split(",") if v.strip()]
    if not vals:
        raise ParameterError(f"setting {key!r} has no values")
    return key, vals


def cluster_context(backend: str, address: str | None):
    """Return a context in which joblib runs on ``backend`` (dask/ray connect to ``address``).

    Dask: a :class:`dask.distributed.Client` of ``address`` (None: a new local cluster),
    closed on exit. Ray: ``ray.init(address=address)`` unless Ray is initialised already
    (then the caller's instance is used, and left running), shut down on exit.
    """
    import contextlib

    import joblib

    if backend == "dask":
        try:
            from dask.distributed import Client
        except ImportError as exc:
            raise MissingDependencyError(
                'the dask backend needs dask.distributed: pip install "dask[distributed]"'
            ) from exc
        client = Client(address) if address else Client()
        stack = contextlib.ExitStack()
        stack.callback(client.close)
        stack.enter_context(joblib.parallel_config(backend="dask"))
        return stack
    if backend == "ray":
        try:
            import ray
            from ray.util.joblib import register_ray
        except ImportError as exc:
            raise MissingDependencyError("the ray backend needs ray: pip install ray") from exc
        stack = contextlib.ExitStack()
        if not ray.is_initialized():  # else: the caller's ray.init(...) is used
            ray.init(address=address)
            stack.callback(ray.shutdown)
        register_ray()
        stack.enter_context(joblib.parallel_config(backend="ray"))
        return stack
    return joblib.parallel_config(backend=backend)
