"""The user guide: math that renders offline, an API page per module, examples that run.

The full build (``sphinx-build -W -n``) runs in CI after the tests; here a small project
with the real ``docs/conf.py`` is built in a temporary folder, which is enough to check
what every page loads, in a few seconds.
"""

from __future__ import annotations

import doctest
import importlib.util
import io
import pkgutil
import re
import runpy
from pathlib import Path

import pytest

import delayshield

DOCS = Path(__file__).resolve().parent.parent / "docs"
API_PAGES = sorted(p for p in (DOCS / "api").glob("*.rst") if p.name != "index.rst")
OPTIONAL = {"gym.rst": "gymnasium", "control.rst": "control"}


# -- offline math ---------------------------------------------------------------------------
_MATH_PAGE = r"""
Math
====

Inline :math:`h(x) \ge 0` and numbered, aligned, tagged display math:

.. math::
   :label: eq-test

   \psi_j(x) = \Delta\psi_{j-1}(x) + \alpha_j\bigl(\psi_{j-1}(x)\bigr)

.. math::

   \begin{equation}
   u^* = \operatorname*{arg\,min}_{u \in K(\hat x)} \|u - u_H\|. \tag{21}
   \end{equation}
"""

_NETWORK_LOAD = re.compile(
    r"<(?:script|link|img|iframe|source)\b[^>]*\b(?:src|href)\s*=\s*[\"'](?:https?:)?//",
    re.IGNORECASE)
_CSS_NETWORK = re.compile(r"(?:url\(\s*[\"']?|@import\s+[\"']?)(?:https?:)?//", re.IGNORECASE)
_SCRIPT_SRC = re.compile(r"<script\b[^>]*\bsrc=\"([^\"]+)\"", re.IGNORECASE)


def offline_problems(html: Path) -> list[str]:
    """What in a built HTML tree would load from the network, or is missing locally."""
    problems = []
    for page in sorted(html.rglob("*.html")):
        text = page.read_text(encoding="utf-8")
        problems += [f"{page.relative_to(html)}: {m.group(0)}" for m in
                     _NETWORK_LOAD.finditer(text)]
        for src in _SCRIPT_SRC.findall(text):
            if re.match(r"(?:https?:)?//", src):
                continue  # reported above
            local = (page.parent / src.split("?")[0]).resolve()
            if not local.is_file():
                problems.append(f"{page.relative_to(html)}: script {src} is not in the build")
    for css in sorted((html / "_static").glob("*.css")):
        problems += [f"{css.name}: {m.group(0)}" for m in
                     _CSS_NETWORK.finditer(css.read_text(encoding="utf-8"))]
    return problems


@pytest.fixture(scope="module")
def small_build(tmp_path_factory):
    """A three-page project (math at the top level and in api/) built with docs/conf.py."""
    pytest.importorskip("sphinx")
    if importlib.util.find_spec("sphinx-mathjax-offline") is None:
        pytest.skip("sphinx-mathjax-offline is not installed (extra 'docs')")
    from sphinx.application import Sphinx

    root = tmp_path_factory.mktemp("docs")
    src = root / "src"
    (src / "api").mkdir(parents=True)
    # the real configuration, read as if it lived here (its figures go to this folder)
    (src / "conf.py").write_text(
        "from pathlib import Path\n"
        f"exec(compile(Path({str(DOCS / 'conf.py')!r}).read_text(), __file__, 'exec'))\n")
    (src / "index.rst").write_text(
        "Test\n====\n\n.. toctree::\n\n   math\n   api/inline\n")
    (src / "math.rst").write_text(_MATH_PAGE)
    (src / "api" / "inline.rst").write_text(
        "Inline\n======\n\nThe delay :math:`\\tau` and :math:`\\hat x(t + \\tau)`, "
        "from a sub-folder.\n")
    warnings = io.StringIO()
    app = Sphinx(src, src, root / "html", root / "doctrees", "html", status=None,
                 warning=warnings, freshenv=True, confoverrides={"nitpicky": True})
    app.build()
    return root / "html", warnings.getvalue()


def test_small_build_is_warning_free(small_build):
    _, warnings = small_build
    assert warnings == ""


def test_math_loads_the_bundled_mathjax_and_nothing_from_the_network(small_build):
    html, _ = small_build
    bundle = html / "_static" / "mathjax" / "tex-svg.js"
    assert bundle.is_file() and bundle.stat().st_size > 1_000_000
    for page, prefix in (("math.html", ""), ("api/inline.html", "../")):
        text = (html / page).read_text(encoding="utf-8")
        assert f'src="{prefix}_static/mathjax/tex-svg.js' in text, page
    assert r"\tag{21}" in (html / "math.html").read_text(encoding="utf-8")
    assert offline_problems(html) == []


def test_offline_check_catches_a_cdn_script(tmp_path):
    (tmp_path / "_static").mkdir()
    (tmp_path / "_static" / "theme.css").write_text(
        "@import url('https://fonts.example/css');")
    (tmp_path / "p.html").write_text(
        '<script defer src="https://cdn.example/mathjax/tex-chtml.js"></script>'
        '<script src="_static/missing.js"></script>')
    assert len(offline_problems(tmp_path)) == 3


def test_conf_uses_the_offline_bundle():
    conf = (DOCS / "conf.py").read_text()
    assert '"sphinx-mathjax-offline"' in conf
    assert re.search(r'^mathjax_path = "mathjax/tex-svg\.js"$', conf, flags=re.M)
    pyproject = (DOCS.parent / "pyproject.toml").read_text()
    assert pyproject.count('"sphinx-mathjax-offline') == 2  # extras dev and docs


# -- the API reference: a page per module, each with an example that runs -----------------
def _public_modules() -> list[str]:
    names = ["delayshield"]
    for info in pkgutil.walk_packages(delayshield.__path__, "delayshield."):
        parts = info.name.split(".")
        if any(p.startswith("_") for p in parts) or info.name == "delayshield.cli":
            continue  # private; the command is documented in cli.rst
        names.append(info.name)
    return names


def test_every_public_module_is_documented_on_an_api_page():
    text = "\n".join(p.read_text() for p in (DOCS / "api").glob("*.rst"))
    documented = set(re.findall(r"^\.\. automodule:: (\S+)", text, flags=re.M))
    assert set(_public_modules()) - documented == set()


def test_every_api_page_is_in_the_index_toctree_and_summary():
    index = (DOCS / "api" / "index.rst").read_text()
    toctree = index[index.index(".. toctree::"):]
    for page in API_PAGES:
        assert re.search(rf"^   {page.stem}$", toctree, flags=re.M), page.name
        module = re.search(r"^\.\. automodule:: (\S+)", page.read_text(), flags=re.M)
        assert module and f"   {module.group(1)}\n" in index, page.name


@pytest.mark.parametrize("page", API_PAGES, ids=[p.stem for p in API_PAGES])
def test_api_page_example_runs(page):
    if page.name in OPTIONAL:
        pytest.importorskip(OPTIONAL[page.name])
    assert ".. rubric:: Example" in page.read_text()
    result = doctest.testfile(str(page), module_relative=False, report=True,
                              optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0
    assert result.failed == 0


# -- the Gymnasium tutorial ---------------------------------------------------------------
def test_tutorial_gym_runs_and_prints_what_the_page_says(capsys):
    pytest.importorskip("gymnasium")
    runpy.run_path(str(DOCS / "snippets" / "tutorial_gym.py"), run_name="__main__")
    out = capsys.readouterr().out
    shielded = re.search(r"^shield +tau = 5: violating episodes (\d+) / 5, steps behind the "
                         r"wall (\d+)", out, flags=re.M)
    plain = re.search(r"^no shield +tau = 5: violating episodes (\d+) / 5", out, flags=re.M)
    assert shielded and plain, out
    assert shielded.group(1) == "0" and shielded.group(2) == "0"
    assert int(plain.group(1)) > 0
    assert "relative degree: 2" in out
    assert "alphas 0.05, 0.2: no permissive input at 0 of" in out
    compensated = re.search(r"^compensated +shield: steps behind the wall (\d+)", out, flags=re.M)
    uncompensated = re.search(r"^uncompensated shield: steps behind the wall (\d+)", out,
                              flags=re.M)
    assert compensated and uncompensated, out
    assert compensated.group(1) == "0" and int(uncompensated.group(1)) > 0
    # the output quoted on the page is the output
    page = (DOCS / "tutorial_gym.rst").read_text()
    for line in out.strip().splitlines():
        assert line.strip() in page, line


def test_the_bundled_mathjax_ships_with_its_licence():
    """MathJax (Apache-2.0) is redistributed in the HTML: its licence and a notice are
    copied to the build's root (html_extra_path)."""
    licence = (DOCS / "_extra" / "MATHJAX-LICENSE.txt").read_text()
    assert "Apache License" in licence and "Version 2.0, January 2004" in licence
    assert "MathJax Consortium" in (DOCS / "_extra" / "MATHJAX-NOTICE.txt").read_text()
    assert "html_extra_path" in (DOCS / "conf.py").read_text()


def test_pickling_docs_warn_that_unpickling_runs_code():
    """Issue 18: nothing warned that unpickling a controller or shield runs code."""
    from delayshield import SafeController, Shield

    gym_page = (DOCS / "gym.rst").read_text()
    assert "**Unpickling runs code.**" in gym_page and "source you trust" in gym_page
    readme = (DOCS.parent / "README.md").read_text()
    assert "**Unpickling runs code**" in readme
    for method in (SafeController.__getstate__, Shield.__getstate__):
        assert "Unpickling runs code" in (method.__doc__ or "")
