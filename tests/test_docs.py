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


# -- code that fits the theme's code column --------------------------------------------------
CODE_COLUMNS = 90
"""Characters of a code line that Furo shows without scrolling: its code blocks are 708 px
wide inside their padding at the default font size (13 px Liberation Mono, 7.80 px per
character; 779 px and 14.3 px on a 1920 px window, the same 90), measured with headless
Chromium on the built pages."""

_DIRECTIVE = re.compile(r"^(\s*)\.\. (code-block|code|literalinclude|doctest|delayshield-usage)"
                        r"::\s*(.*)$")


def _block(lines: list[str], start: int, indent: int) -> tuple[list[str], dict[str, str], int]:
    """The options and the body of the directive or literal block opening at ``start``."""
    options: dict[str, str] = {}
    body: list[str] = []
    k = start + 1
    while k < len(lines) and re.match(rf"^{' ' * (indent + 3)}:([\w-]+):\s*(.*)$", lines[k]):
        name, value = re.match(r"^\s*:([\w-]+):\s*(.*)$", lines[k]).groups()
        options[name] = value
        k += 1
    while k < len(lines) and (not lines[k].strip() or
                              len(lines[k]) - len(lines[k].lstrip()) > indent):
        body.append(lines[k])
        k += 1
    while body and not body[-1].strip():
        body.pop()
    content = [line for line in body if line.strip()]
    margin = min((len(line) - len(line.lstrip()) for line in content), default=0)
    return [line[margin:] for line in body], options, k


def _included(page: Path, target: str, options: dict[str, str]) -> list[str]:
    text = (page.parent / target).read_text().splitlines()
    if "start-after" in options:
        text = text[next(i for i, t in enumerate(text) if options["start-after"] in t) + 1:]
    if "start-at" in options:
        text = text[next(i for i, t in enumerate(text) if options["start-at"] in t):]
    if "end-before" in options:
        text = text[:next(i for i, t in enumerate(text) if options["end-before"] in t)]
    if "lines" in options:
        first, _, last = options["lines"].partition("-")
        text = text[int(first) - 1:int(last) if last else None]
    return text


_OUTPUT = ("text", "console", "none")  # program output: wraps (docs/_static/delayshield.css)


def _code_lines(text: list[str], where: str, base: Path | None) -> list[tuple[str, str]]:
    """(where, line) for every line of reStructuredText ``text`` shown as code.

    Program output (``text``/``console`` blocks, but a console's ``$`` command lines) wraps
    in the browser instead of scrolling; everything else (Python, shell commands, TOML,
    included files, doctests, diagrams in literal blocks) must fit.
    """
    lines = text
    out: list[tuple[str, str]] = []
    k = 0
    while k < len(lines):
        line = lines[k]
        m = _DIRECTIVE.match(line)
        literal = line.rstrip().endswith("::") and not line.lstrip().startswith("..")
        if m:
            indent = len(m.group(1))
            body, options, end = _block(lines, k, indent)
            kind = m.group(2)
            if kind == "literalinclude" and base is not None:
                body = _included(base, m.group(3).strip(), options)
            elif kind == "delayshield-usage":
                body = []  # argparse wraps it at 88 columns
            elif kind in ("code-block", "code") and m.group(3).strip() in _OUTPUT:
                body = [b for b in body if b.startswith("$ ")]
            out += [(f"{where}:{k + 1}", b) for b in body]
            k = max(end, k + 1)
        elif literal:
            indent = len(line) - len(line.lstrip())
            body, _, end = _block(lines, k, indent)
            out += [(f"{where}:{k + 1}", b) for b in body]
            k = max(end, k + 1)
        elif line.lstrip().startswith(">>> "):
            while k < len(lines) and lines[k].strip():
                out.append((f"{where}:{k + 1}", lines[k].strip()))
                k += 1
        else:
            k += 1
    return out


def _rst_code_lines(page: Path) -> list[tuple[str, str]]:
    return _code_lines(page.read_text().splitlines(), page.name, page)


def _docstring_code_lines() -> list[tuple[str, str]]:
    """(where, line) for the code of the documented modules' docstrings (doctests and
    literal blocks), as the API pages show it."""
    import inspect

    out: list[tuple[str, str]] = []
    for name in _public_modules():
        try:
            module = importlib.import_module(name)
        except ImportError:  # an integration whose extra is not installed
            continue
        objects = [module]
        for attr in getattr(module, "__all__", []):
            try:
                obj = getattr(module, attr, None)
            except ImportError:  # a lazily imported name whose extra is not installed
                continue
            if getattr(obj, "__module__", None) != name:
                continue
            objects.append(obj)
            if inspect.isclass(obj):
                objects += [v for v in vars(obj).values()
                            if callable(v) or isinstance(v, property)]
        for obj in objects:
            doc = inspect.getdoc(obj)
            if doc:
                label = f"{name}.{getattr(obj, '__qualname__', '')}".rstrip(".")
                out += _code_lines(doc.splitlines(), label, None)
    return out


def test_no_code_line_is_wider_than_the_theme_shows():
    """Issue 22: about 180 code lines were cut off at the right edge of the old fixed-width
    theme. Furo scrolls a wide block instead of cutting it, but a reader should not have to
    scroll: every line of code (code blocks, included files, commands, docstring examples)
    fits CODE_COLUMNS characters; program output wraps instead (its CSS is checked)."""
    pytest.importorskip("gymnasium")
    lines = [item for page in sorted(DOCS.glob("*.rst")) + API_PAGES
             for item in _rst_code_lines(page)] + _docstring_code_lines()
    assert len(lines) > 1500  # the checker sees the code blocks
    wide = [f"{where}: ({len(line.rstrip())}) {line.rstrip()}" for where, line in lines
            if len(line.rstrip()) > CODE_COLUMNS]
    assert wide == [], f"{len(wide)} code lines wider than {CODE_COLUMNS}:\n" + "\n".join(wide)
    css = (DOCS / "_static" / "delayshield.css").read_text()
    assert "white-space: pre-wrap" in css and '"delayshield.css"' in (DOCS / "conf.py").read_text()


def test_pickling_docs_warn_that_unpickling_runs_code():
    """Issue 18: nothing warned that unpickling a controller or shield runs code."""
    from delayshield import SafeController, Shield

    gym_page = (DOCS / "gym.rst").read_text()
    assert "**Unpickling runs code.**" in gym_page and "source you trust" in gym_page
    readme = (DOCS.parent / "README.md").read_text()
    assert "**Unpickling runs code**" in readme
    for method in (SafeController.__getstate__, Shield.__getstate__):
        assert "Unpickling runs code" in (method.__doc__ or "")
