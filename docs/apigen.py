"""Write the API reference pages of lqmpc (one page per public module) for Sphinx.

Every public module of the package (no ``_``-prefixed part in its name) gets
``api/<module>.rst``: its docstring, a summary table and the autodoc entries of the names it
defines (its ``__all__`` when it has one, else its public top-level definitions). A name a
module *re-exports* (bound by an import in its source, e.g. ``lqmpc.LinearMPC``) gets a short
alias entry that links to the defining module, so that cross-references through the public
faces (``lqmpc.LinearMPC``, ``lqmpc.experiments.run_agent``) resolve without documenting an
object twice.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
from pathlib import Path
from types import ModuleType

__all__ = ["public_modules", "write_api", "ALIASES", "ALIAS_NAMES"]

#: Alias entry → the documented object it re-exports (filled by :func:`write_api`).
ALIASES: dict[str, str] = {}
#: Every alias entry, data included (whose defining module is not known from the value).
ALIAS_NAMES: set[str] = set()


#: Private modules documented all the same (named by the docstrings as a concept).
DOCUMENTED_PRIVATE = ("lqmpc.kernels._numba",)


def public_modules(package: str = "lqmpc") -> list[str]:
    """Return the names of the package's public modules, the package first, sorted."""
    pkg = importlib.import_module(package)
    names = [package]
    for info in pkgutil.walk_packages(pkg.__path__, prefix=f"{package}."):
        if (any(part.startswith("_") for part in info.name.split("."))
                and info.name not in DOCUMENTED_PRIVATE):
            continue
        names.append(info.name)
    return sorted(names)


def _bindings(mod: ModuleType) -> tuple[set[str], set[str]]:
    """Names a module's source defines at top level, and names it imports."""
    try:
        tree = ast.parse(inspect.getsource(mod))
    except (OSError, TypeError):
        return set(), set()
    defined, imported = set(), set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            defined.add(node.name)
        elif isinstance(node, ast.Assign):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    defined.add(t.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            defined.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            for a in node.names:
                imported.add((a.asname or a.name).split(".")[0])
        elif isinstance(node, ast.Try):  # optional imports
            for sub in ast.walk(node):
                if isinstance(sub, (ast.Import, ast.ImportFrom)):
                    for a in sub.names:
                        imported.add((a.asname or a.name).split(".")[0])
    return defined, imported


def _kind(obj: object) -> str:
    if inspect.isclass(obj):
        return "exception" if issubclass(obj, BaseException) else "class"
    if inspect.isfunction(obj) or inspect.isbuiltin(obj):
        return "function"
    return "data"


def _target(obj: object, fallback: str) -> str:
    mod = getattr(obj, "__module__", None)
    name = getattr(obj, "__qualname__", None)
    if _kind(obj) != "data" and mod and name and "<" not in name:
        return f"{mod}.{name}"
    return fallback


def _page(modname: str) -> str:
    mod = importlib.import_module(modname)
    defined, imported = _bindings(mod)
    names = list(getattr(mod, "__all__", []))
    if not names:
        names = sorted(n for n in defined if not n.startswith("_"))
    own, aliases = [], []
    from sphinx.pycode import ModuleAnalyzer

    try:
        attr_docs = {k[1] for k in ModuleAnalyzer.for_module(modname).find_attr_docs()
                     if k[0] == ""}
    except Exception:  # noqa: BLE001 - no source
        attr_docs = set()
    for n in names:
        if not hasattr(mod, n) or n.startswith("__") or inspect.ismodule(getattr(mod, n)):
            continue
        obj = getattr(mod, n)
        if n in imported and n not in defined:
            aliases.append((n, obj))
        elif _kind(obj) == "data" or getattr(obj, "__module__", modname) == modname:
            own.append((n, obj))
        else:  # defined elsewhere but bound here without an import statement
            aliases.append((n, obj))
    lines = [modname, "=" * len(modname), "", f".. automodule:: {modname}", "   :no-members:",
             ""]
    if own:
        lines += [".. rubric:: Contents", "", ".. autosummary::", "   :nosignatures:", ""]
        lines += [f"   {n}" for n, _ in own] + [""]
    for n, obj in own:
        kind = _kind(obj)
        full = f"{modname}.{n}"
        if kind in ("class", "exception"):
            lines += [f".. auto{kind}:: {full}", "   :members:", ""]
        elif kind == "function":
            lines += [f".. autofunction:: {full}", ""]
        elif n in attr_docs:
            lines += [f".. autodata:: {full}", "   :no-value:", ""]
        else:  # no doc comment: a bare entry (autodata would show the value's type's doc)
            lines += [f".. py:data:: {n}", f"   :module: {modname}", ""]
    if aliases:
        lines += [".. rubric:: Re-exported here", ""]
    for n, obj in aliases:  # link targets for the public faces (lqmpc.LinearMPC, ...)
        kind = _kind(obj)
        directive = {"class": "py:class", "exception": "py:exception",
                     "function": "py:function"}.get(kind, "py:data")
        target = _target(obj, "")
        ALIAS_NAMES.add(f"{modname}.{n}")
        if target:
            ALIASES[f"{modname}.{n}"] = target
        lines += [f".. {directive}:: {n}", f"   :module: {modname}", "   :no-contents-entry:",
                  ""]
        if target and target != f"{modname}.{n}":
            lines += [f"   Re-exported from :py:obj:`{target}`.", ""]
        else:
            lines += ["   Re-exported here.", ""]
    return "\n".join(lines)


def write_api(out: Path, package: str = "lqmpc") -> list[str]:
    """Write ``out/index.rst`` and one page per public module; return the module names."""
    out.mkdir(parents=True, exist_ok=True)
    mods = public_modules(package)
    for m in mods:
        text = _page(m)
        path = out / f"{m}.rst"
        if not path.exists() or path.read_text() != text:  # keep Sphinx's incremental build
            path.write_text(text)
    index = ["API reference", "=============", "",
             "Generated from the numpydoc docstrings: one page per public module. The public",
             "faces re-export the main names (``lqmpc.LinearMPC``, ``lqmpc.experiments.",
             "run_agent``, ...); each is documented once, in the module that defines it.", "",
             ".. autosummary::", "   :nosignatures:", ""]
    index += [f"   {m}" for m in mods] + ["", ".. toctree::", "   :hidden:", ""]
    index += [f"   {m}" for m in mods] + [""]
    text = "\n".join(index)
    if not (out / "index.rst").exists() or (out / "index.rst").read_text() != text:
        (out / "index.rst").write_text(text)
    return mods
