"""Sphinx directives of the delayshield guide: lists read from the registries, figures
drawn at build time.

* ``.. delayshield-scenarios::``: the shipped scenarios (``delayshield.systems.SCENARIOS``),
  each with the first line of its module's docstring;
* ``.. delayshield-studies::``: the shipped studies (``experiments.studies.STUDIES``), with
  their first docstring line and whether they take ``--scenario``;
* ``.. delayshield-commands::``: the subcommands of ``delayshield`` (its argparse parser);
* ``.. delayshield-usage:: COMMAND``: a subcommand's usage line, from the same parser;
* ``.. delayshield-figure:: NAME`` (content: the caption): a figure drawn with Matplotlib
  when the page is built, written into the HTML build folder (``_figures/NAME.png``) and
  nowhere else: nothing generated is in the source tree or in git. Names:
  :data:`FIGURES`.

So a new scenario, study or subcommand appears on every page that lists them, and the
figures show what the code of the build does.
"""

from __future__ import annotations

import html
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from docutils import nodes
from docutils.parsers.rst import Directive, directives

# ------------------------------------------------------------------ the lists


def _first_line(text: str | None) -> str:
    return (text or "").strip().splitlines()[0].strip() if (text or "").strip() else ""


def _paragraph(rst_text: str, directive: Directive) -> list[nodes.Node]:
    """Parse ``rst_text`` (inline markup allowed) in the directive's context."""
    from docutils.statemachine import StringList

    container = nodes.container()
    directive.state.nested_parse(StringList(rst_text.splitlines()), directive.content_offset,
                                 container)
    return list(container.children)


class ScenarioList(Directive):
    """A bullet list of ``delayshield.systems.SCENARIOS``."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        import importlib

        from delayshield.systems import SCENARIOS

        lines = []
        for name, factory in SCENARIOS.items():
            module = importlib.import_module(factory.__module__)
            lines.append(f"* ``{name}`` (:mod:`{module.__name__}`): "
                         f"{_first_line(module.__doc__)}")
        lines.append("")
        lines.append(f"({len(SCENARIOS)} scenarios, read from "
                     ":data:`delayshield.systems.SCENARIOS` when this page was built.)")
        return _paragraph("\n".join(lines), self)


class StudyList(Directive):
    """A bullet list of the shipped studies."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        from delayshield.experiments.studies import SCENARIO_REFUSALS, SCENARIO_STUDIES, STUDIES

        lines = []
        for name, study in STUDIES.items():
            where = ("runs on any scenario (``--scenario``)" if name in SCENARIO_STUDIES
                     else f"no ``--scenario``: {SCENARIO_REFUSALS.get(name, 'its own design')}")
            lines.append(f"* ``{name}``: {_first_line(study.__doc__)} ({where})")
        return _paragraph("\n".join(lines), self)


class CommandList(Directive):
    """A bullet list of the subcommands of ``delayshield`` with their help line."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        import argparse

        from delayshield.cli import _build_parser

        parser = _build_parser()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        helps = {c.dest: c.help for c in sub._choices_actions}
        lines = [f"* ``delayshield {name}``: {helps.get(name, '')}" for name in sub.choices]
        lines.append("")
        lines.append(f"({len(sub.choices)} subcommands.)")
        return _paragraph("\n".join(lines), self)


class CommandUsage(Directive):
    """``.. delayshield-usage:: COMMAND``: the usage line argparse prints for a subcommand."""

    required_arguments = 1
    has_content = False

    def run(self) -> list[nodes.Node]:
        import argparse
        import os

        from delayshield.cli import _build_parser

        parser = _build_parser()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        name = self.arguments[0]
        if name not in sub.choices:
            raise self.error(f"no subcommand {name!r}; known: {', '.join(sub.choices)}")
        old = os.environ.get("COLUMNS")
        os.environ["COLUMNS"] = "88"  # the width argparse wraps at (fits the code column)
        try:
            usage = sub.choices[name].format_usage()
        finally:
            if old is None:
                del os.environ["COLUMNS"]
            else:
                os.environ["COLUMNS"] = old
        text = usage.replace("usage: ", "", 1).rstrip()
        block = nodes.literal_block(text, text)
        block["language"] = "text"
        return [block]


# ------------------------------------------------------------------ the figures
_DONE: dict[str, Path] = {}


def _reproduction(folder: Path) -> dict[str, Path]:
    from delayshield.experiments.scenario_run import reproduce, write_reproduction

    with tempfile.TemporaryDirectory() as tmp:
        paths = write_reproduction(reproduce(), tmp)
        out = {}
        for key in ("fig2", "fig3", "fig4"):
            target = folder / f"{key}.png"
            target.write_bytes(Path(paths[key]).read_bytes())
            out[key] = target
    return out


def _timeline(folder: Path) -> dict[str, Path]:
    """The unicycle on the virtual clock with a nominal that takes 0.8 periods and, with
    probability 0.2, overruns by a heavy tail."""
    from delayshield.plotting import plot_timeline
    from delayshield.runtime import (
        Fixed,
        Overrunning,
        Pareto,
        Runtime,
        RuntimeConfig,
        SimulatedPlant,
    )
    from delayshield.systems import unicycle

    system = unicycle.make_system()
    config = RuntimeConfig(period=0.05, nominal_delay=1, workers=2, executor="simulated",
                           nominal_compute_time=Overrunning(Fixed(0.04), 0.2,
                                                            Pareto(0.0, 0.05, 1.5)),
                           fast_compute_time=Fixed(2e-5), seed=1)
    runtime = Runtime(system, unicycle.make_barrier(system), unicycle.nominal, config)
    telemetry = runtime.run(SimulatedPlant(system, unicycle.X0), 300)
    target = folder / "timeline.png"
    plot_timeline(telemetry, target,
                  title="unicycle, virtual clock, nominal overruns with p = 0.2")
    return {"timeline": target}


def _delay_study(folder: Path) -> dict[str, Path]:
    """The delay study, small (6 rollouts per point, tau in 0, 1, 2, 4)."""
    from delayshield.experiments.studies import run_study

    with tempfile.TemporaryDirectory() as tmp:
        res = run_study("delay", tmp, rollouts=6, workers=0, taus=(0, 1, 2, 4))
        target = folder / "delay_study.png"
        target.write_bytes(Path(res.files["success"]).read_bytes())
    return {"delay_study": target}


FIGURES: dict[str, Callable[[Path], dict[str, Path]]] = {
    "fig2": _reproduction, "fig3": _reproduction, "fig4": _reproduction,
    "timeline": _timeline, "delay_study": _delay_study,
}
"""Figure name -> the function that draws it (and its siblings) into a folder."""


class GeneratedFigure(Directive):
    """``.. delayshield-figure:: NAME`` with the caption as content."""

    required_arguments = 1
    has_content = True
    option_spec = {"alt": directives.unchanged, "width": directives.unchanged}  # noqa: RUF012

    def run(self) -> list[nodes.Node]:
        name = self.arguments[0]
        if name not in FIGURES:
            raise self.error(f"unknown figure {name!r}; known: {', '.join(FIGURES)}")
        env = self.state.document.settings.env
        app = env.app
        folder = Path(app.outdir) / "_figures"
        if name not in _DONE:
            folder.mkdir(parents=True, exist_ok=True)
            _DONE.update(FIGURES[name](folder))
        depth = env.docname.count("/")
        src = "../" * depth + f"_figures/{name}.png"
        caption = " ".join(self.content).strip()
        alt = html.escape(self.options.get("alt", caption or name), quote=True)
        width = html.escape(self.options.get("width", "100%"), quote=True)
        markup = (f'<figure class="align-default delayshield-generated">'
                  f'<img src="{src}" alt="{alt}" style="width: {width}; max-width: 100%"/>'
                  + (f"<figcaption><p>{html.escape(caption)}</p></figcaption>" if caption
                     else "") + "</figure>")
        from sphinx import addnodes

        only = addnodes.only(expr="html")
        only += nodes.raw("", markup, format="html")
        return [only]


def setup(app: Any) -> dict[str, Any]:
    app.add_directive("delayshield-scenarios", ScenarioList)
    app.add_directive("delayshield-studies", StudyList)
    app.add_directive("delayshield-commands", CommandList)
    app.add_directive("delayshield-usage", CommandUsage)
    app.add_directive("delayshield-figure", GeneratedFigure)
    return {"parallel_read_safe": False, "parallel_write_safe": True}
