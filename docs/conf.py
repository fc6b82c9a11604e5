"""Sphinx configuration of the lqmpc documentation.

Build: ``python -m sphinx -W --keep-going -b html docs docs/_build/html`` (from the repository
root, after ``pip install -e ".[docs]"``). No network is needed.

The notebooks of ``notebooks/`` and the benchmark tables of ``benchmarks/README.md`` are
copied into the source tree at the start of a build (``notebooks/``, ``_generated/``; both
ignored by git). The notebooks are executed by myst-nb at build time, with a cache in
``_build/.jupyter_cache`` so that a rebuild re-executes only a notebook that changed. The
test suite sets ``LQMPC_DOCS_NOTEBOOKS`` to a folder of notebooks it has just executed:
those are rendered as they are, not executed a second time. ``LQMPC_DOCS_ROOT`` names the
repository when the docs are built from a copy of ``docs/``.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = Path(os.environ.get("LQMPC_DOCS_ROOT", HERE.parent)).resolve()
sys.path.insert(0, str(ROOT))

import lqmpc  # noqa: E402

project = "lqmpc"
author = "lqmpc developers"
copyright = "lqmpc developers"  # noqa: A001
release = lqmpc.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "numpydoc",
    "myst_nb",
]

# ---------------------------------------------------------------- sources copied in
try:
    HAVE_TORCH = importlib.util.find_spec("torch") is not None
except (ImportError, ValueError):  # a blocked or broken installation
    HAVE_TORCH = False


def _copy_sources() -> list[str]:
    """Copy the notebooks and the benchmark tables in; return the patterns to exclude."""
    excluded = []
    gen = HERE / "_generated"
    gen.mkdir(exist_ok=True)
    text = (ROOT / "benchmarks" / "README.md").read_text()
    (gen / "benchmarks.md").write_text(text)
    dest = HERE / "notebooks"
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir()
    executed = os.environ.get("LQMPC_DOCS_NOTEBOOKS")
    src = Path(executed) if executed else ROOT / "notebooks"
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        path = src / nb.name
        if not path.exists():  # not executed by the caller (e.g. it needs torch)
            excluded.append(f"notebooks/{nb.name}")
            continue
        if not executed and "torch" in nb.stem and not HAVE_TORCH:
            excluded.append(f"notebooks/{nb.name}")
            continue
        shutil.copy(path, dest / nb.name)
    return excluded


exclude_patterns = ["_build", "**.ipynb_checkpoints", "apigen.py", *_copy_sources()]

sys.path.insert(0, str(HERE))
from apigen import ALIAS_NAMES, ALIASES, write_api  # noqa: E402

if HAVE_TORCH:
    write_api(HERE / "api")
else:  # lqmpc.torch is documented with torch mocked, as autodoc will import it
    from sphinx.ext.autodoc.mock import mock

    with mock(["torch"]):
        write_api(HERE / "api")


def _obj(fullname: str):
    """Return the Python object of a dotted name (None if it does not import)."""
    parts = fullname.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for p in parts[i:]:
                obj = getattr(obj, p)
        except AttributeError:
            return None
        return obj
    return None


def _path(obj) -> str | None:
    """Return the documented (defining) path of a class, function or module."""
    if inspect.ismodule(obj):
        return obj.__name__
    mod, qual = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    return f"{mod}.{qual}" if mod and qual and "<" not in qual else None


def _candidates(target: str, here: str, objects) -> list[str]:
    """Return the full names ``target`` may mean.

    Through an alias, through the referring module's namespace (as Python reads the name
    there), or the one lqmpc object whose name ends with it.
    """
    out = []
    for alias, canon in ALIASES.items():
        if target == alias or target.startswith(alias + "."):
            out.append(canon + target[len(alias):])
    if target.startswith("lqmpc."):
        return out
    head, _, rest = target.partition(".")
    mod = _obj(here) if here else None
    if mod is not None and hasattr(mod, head):
        path = _path(getattr(mod, head))
        if path:
            out.append(path + ("." + rest if rest else ""))
    cands = sorted(n for n in objects if n.startswith("lqmpc.") and n.endswith("." + target)
                   and n not in ALIAS_NAMES)
    near = here
    while len(cands) > 1 and near:  # prefer the nearest package
        close = [n for n in cands if n.startswith(near + ".")]
        if close:
            cands = close
        if len(cands) == 1:
            break
        near = near.rpartition(".")[0]
    if len(cands) == 1:
        out.append(cands[0])
    return out


def _resolve(app, env, node, contnode):
    """Resolve what the Python domain does not find (see :func:`_candidates`).

    A member inherited from a base class resolves to the base's entry, a field to its class.
    Anything else stays a warning (``nitpicky``).
    """
    if node.get("refdomain") != "py":
        return None
    domain = env.get_domain("py")
    target = node["reftarget"].lstrip(".~")

    def ref(name):
        return domain.resolve_xref(env, node["refdoc"], app.builder, node["reftype"], name,
                                   node, contnode)

    here, cls_ctx = node.get("py:module") or "", node.get("py:class")
    cands = _candidates(target, here, domain.objects)
    if cls_ctx and "." not in target:  # a member named inside its class's docstring
        cands.insert(0, f"{here}.{cls_ctx}.{target}")
    for cand in cands:
        found = ref(cand)
        if found is not None:
            return found
        owner, _, member = cand.rpartition(".")
        cls = _obj(owner) if owner else None
        if inspect.isclass(cls):
            for base in cls.__mro__[1:]:
                if member in vars(base) and _path(base):
                    found = ref(f"{_path(base)}.{member}")
                    if found is not None:
                        return found
            fields = set(getattr(cls, "_fields", ()))
            for base in cls.__mro__:
                fields |= set(getattr(base, "__annotations__", {}))
            if node["reftype"] == "attr" and member in fields:  # a field: link to the class
                return domain.resolve_xref(env, node["refdoc"], app.builder, "class",
                                           _path(cls) or owner, node, contnode)
    return None


def setup(app):
    """Connect the fallback resolver; install numpydoc's renderer with a cached template.

    numpydoc's own ``setup``, which runs before this one, binds its default renderer.
    """
    app.connect("missing-reference", _resolve)
    _nn.get_doc_object = _get_doc_object
templates_path = ["_templates"]

# ---------------------------------------------------------------- notebooks (myst-nb)
nb_execution_mode = "off" if os.environ.get("LQMPC_DOCS_NOTEBOOKS") else "cache"
nb_execution_cache_path = str(HERE / "_build" / ".jupyter_cache")
nb_execution_raise_on_error = True
nb_execution_timeout = 600
nb_execution_show_tb = True
nb_merge_streams = True
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence"]
myst_heading_anchors = 3
os.environ.setdefault("MPLBACKEND", "Agg")

# ---------------------------------------------------------------- API reference
autosummary_generate = True
autosummary_imported_members = False
autodoc_typehints = "none"  # the numpydoc sections state the types
autodoc_member_order = "bysource"
autodoc_default_options = {"show-inheritance": True}
autodoc_mock_imports = [] if HAVE_TORCH else ["torch"]
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_validation_checks: set[str] = set()

# cross-references inside lqmpc must resolve; names of other packages are not checked
# (no intersphinx: the build needs no network)
nitpicky = True
nitpick_ignore_regex = [
    ("py:.*", r"(numpy|np|scipy|sp|torch|gymnasium|joblib|dask|ray|tqdm|matplotlib|cvxpy|"
              r"multiprocessing|argparse|pathlib|typing|collections|dataclasses|threading|"
              r"os|sys|io)(\..*)?"),
    ("py:.*", r"(daqp|osqp|qpsolvers|clarabel|casadi|mpcrl|cvxpylayers|control|numba)(\..*)?"),
    ("py:.*", r"lqmpc(\.\w+)*\._(?!numba)\w+(\..*)?"),  # private names (a private base class)
    ("py:.*", r"(ndarray|NDArray|ArrayLike|Array|Path|Callable|Mapping|Sequence|Any|IO|"
              r"NamedTuple|Enum|Protocol|TypeVar|Generator|Iterator|Iterable|Figure|Axes|"
              r"Tensor|Module|Function|Env|Space|Box|Generic|P)"),
]

# numpydoc compiles its Jinja template anew for every docstring (a third of this build's time
# with ~1900 docstrings): compile it once per builder and hand it to numpydoc's own renderer.
import numpydoc.docscrape_sphinx as _nds  # noqa: E402
import numpydoc.numpydoc as _nn  # noqa: E402

_TEMPLATES: dict[int, object] = {}


def _get_doc_object(obj, what=None, doc=None, config=None, builder=None):
    config = {} if config is None else config
    key = id(builder)
    if key not in _TEMPLATES:
        from jinja2 import FileSystemLoader
        from jinja2.sandbox import SandboxedEnvironment
        from sphinx.jinja2glue import BuiltinTemplateLoader

        dirs = [os.path.join(os.path.dirname(_nds.__file__), "templates")]
        if builder is None:  # numpydoc's signature hook renders without a builder
            loader = FileSystemLoader(dirs)
        else:
            loader = BuiltinTemplateLoader()
            loader.init(builder, dirs=dirs)
        env = SandboxedEnvironment(loader=loader)
        _TEMPLATES[key] = env.get_template("numpydoc_docstring.rst")
    config["template"] = _TEMPLATES[key]
    return _nds.get_doc_object_orig(obj, what=what, doc=doc, config=config,
                                    class_doc=_nds.SphinxClassDoc,
                                    func_doc=_nds.SphinxFunctionDoc,
                                    obj_doc=_nds.SphinxObjDoc)


# ---------------------------------------------------------------- HTML
html_theme = "pydata_sphinx_theme"
html_title = f"lqmpc {release}"
html_theme_options = {
    "navigation_with_keys": False,
    "show_toc_level": 2,
    "secondary_sidebar_items": ["page-toc"],
}
html_static_path: list[str] = []
html_show_sourcelink = False
