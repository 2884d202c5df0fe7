"""Sphinx configuration of the delayshield user guide.

Build (warnings are errors, nitpicky cross-references):

    sphinx-build -W --keep-going -n -b html docs docs/_build/html
"""

from __future__ import annotations

import importlib
import sys
import importlib.util
from pathlib import Path
from typing import Any

from sphinx.util.nodes import make_refnode

import delayshield

# -- project -----------------------------------------------------------------------------
project = "delayshield"
author = "delayshield developers"
copyright = "delayshield developers"
version = release = delayshield.__version__

# The guide's own directives (lists from the registries, figures drawn at build time):
# docs/_ext, found next to this file or, for a copy of this file, next to the package.
_EXT = Path(__file__).resolve().parent / "_ext"
if not _EXT.is_dir():
    _EXT = Path(delayshield.__file__).resolve().parents[2] / "docs" / "_ext"
sys.path.insert(0, str(_EXT))

# -- general -----------------------------------------------------------------------------
# Sphinx built-ins plus one bundle of MathJax: no intersphinx (CI has no network), no MyST.
extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # PyPI sphinx-mathjax-offline (docs extra): MathJax 3.2.2
    "sphinx.ext.viewcode",
    "delayshield_docs",  # docs/_ext: the registries' lists, figures drawn at build time
]
exclude_patterns = ["_build"]
nitpicky = True
pygments_style = "sphinx"

# Names outside the package that cannot resolve without intersphinx (third-party only).
nitpick_ignore = [
    ("py:class", "matplotlib.figure.Figure"),
    ("py:exc", "gymnasium.error.ResetNeeded"),
    ("py:class", "gymnasium.vector.VectorEnv"),
]

# The ROS 2 nodes import rclpy (extra ros2); without it their pages are built from mocks.
if importlib.util.find_spec("rclpy") is None:
    autodoc_mock_imports = ["rclpy", "rcl_interfaces", "std_msgs", "geometry_msgs",
                            "nav_msgs", "diagnostic_msgs"]

# -- autodoc / napoleon ------------------------------------------------------------------
# The numpydoc docstrings carry the types in prose ("(n_x,) array_like", "callable",
# "casadi.Function"), which is what a reader needs; the annotations (NDArray[np.float64],
# Any) add noise. So signatures are shown without annotations and the docstring types are
# rendered as text (napoleon_use_param/use_rtype = False, Attributes in the same style),
# which keeps free-form types from being turned into cross-references.
autodoc_typehints = "none"
autodoc_member_order = "bysource"
napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_param = False
napoleon_use_rtype = False
napoleon_use_admonition_for_examples = False
napoleon_custom_sections = [("Attributes", "params_style")]

# -- HTML ----------------------------------------------------------------------------------
# Furo (docs extra): a maintained theme whose code blocks scroll sideways instead of being
# cut, with the page's width following the window, and previous/next links on every page.
html_theme = "furo"
html_title = f"delayshield {release}"
html_theme_options: dict[str, Any] = {
    "navigation_with_keys": True,
}
_STATIC = _EXT.parent / "_static"  # next to this file (or the package's docs, for a copy)
html_static_path: list[str] = [str(_STATIC)] if _STATIC.is_dir() else []
html_css_files = ["delayshield.css"]  # program output wraps; code fits (tests/test_docs.py)
# MathJax's licence and notice, copied to the root of the HTML build (the bundled MathJax
# is redistributed with the pages; the wheel of sphinx-mathjax-offline carries no licence).
_EXTRA = Path(__file__).resolve().parent / "_extra"
html_extra_path: list[str] = [str(_EXTRA)] if _EXTRA.is_dir() else []

# -- math, offline -------------------------------------------------------------------------
# The pages must render their math without a network (a laptop on a train, an air-gapped
# lab): nothing may be loaded from a CDN. sphinx-mathjax-offline copies MathJax 3.2.2
# (Apache-2.0) into _static/mathjax/ after a successful build; the pages load it by a
# relative path. The SVG output is used, not its default CommonHTML: SVG carries the glyphs
# in the script, whereas CommonHTML loads web fonts, which browsers may refuse to load from
# file:// pages (and from a parent folder, as the pages in api/ would).
# (The extension sets mathjax_path to its tex-chtml.js when it is loaded, after this file is
# read; setup() below sets it back.)
mathjax_path = "mathjax/tex-svg.js"


# -- cross-references to re-exported names -------------------------------------------------
def _canonical_name(target: str) -> str | None:
    """``delayshield.SafeController`` -> ``delayshield.controller.SafeController``.

    The package re-exports its public objects at the top level (and in subpackages); the
    API reference documents each one once, in its defining module. A reference written
    with the short public path is resolved to that canonical entry.
    """
    if not target.startswith("delayshield."):
        return None
    module_name, _, attr = target.rpartition(".")
    try:
        owner: Any = importlib.import_module(module_name)
    except ImportError:
        return None
    obj = getattr(owner, attr, None)
    real_module = getattr(obj, "__module__", None)
    qualname = getattr(obj, "__qualname__", None)
    if not (isinstance(real_module, str) and isinstance(qualname, str)):
        return None
    canonical = f"{real_module}.{qualname}"
    return canonical if canonical != target else None


def _unique_package_object(env: Any, name: str, objtypes: list[str]) -> str | None:
    """The one documented ``delayshield`` object whose dotted name ends with ``.name``."""
    domain = env.domains["py"]
    suffix = "." + name
    matches = [
        full
        for full, entry in domain.objects.items()
        if full.startswith("delayshield.") and full.endswith(suffix)
        and entry.objtype in objtypes and not entry.aliased
    ]
    return matches[0] if len(matches) == 1 else None


def _resolve_missing(app: Any, env: Any, node: Any, contnode: Any) -> Any:
    """Resolve package references that Sphinx's exact lookup missed.

    1. Re-exported public paths (``delayshield.Shield``) go to the defining module.
    2. A short name used in a docstring (``:class:`HighOrderCBF``` in another module than
       the one defining it) goes to the single package object of that name; ambiguous or
       unknown names are left alone, so Sphinx still reports them.
    """
    if node.get("refdomain") != "py":
        return None
    domain = env.domains["py"]
    target = node["reftarget"]
    objtypes = domain.objtypes_for_role(node["reftype"]) or []
    candidates = [_canonical_name(target)]
    if not target.startswith("delayshield."):
        candidates.append(_unique_package_object(env, target, objtypes))
    for candidate in candidates:
        if candidate is None or candidate not in domain.objects:
            continue
        entry = domain.objects[candidate]
        if entry.objtype not in objtypes:
            continue
        return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id,
                            contnode, candidate)
    return None


def setup(app: Any) -> None:
    app.config.mathjax_path = mathjax_path
    app.connect("missing-reference", _resolve_missing)
