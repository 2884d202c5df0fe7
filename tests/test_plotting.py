"""delayshield.plotting: what the figures say (labels, scales, legends), on small runs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from delayshield import SafeController, simulate
from delayshield.plotting import plot_shield_activity, plot_timeline, plot_xy
from delayshield.runtime import Runtime, RuntimeConfig, SimulatedPlant
from delayshield.runtime.timing import parse_compute_time
from delayshield.systems import unicycle


@pytest.fixture(scope="module")
def traj():
    system = unicycle.make_system()
    ctrl = SafeController(system, unicycle.make_barrier(system), unicycle.nominal, delay=1)
    return simulate(system, ctrl, unicycle.X0, steps=160, delay=1)


def test_fig3_labels_theta_and_explains_sh(traj):
    fig = plot_shield_activity(traj)
    ax, sh_ax = fig.axes
    assert ax.get_ylabel() == "theta (rad)" and sh_ax.get_ylabel() == "SH (shield)"
    assert [t.get_text() for t in sh_ax.get_yticklabels()] == ["-1\nreplaced", "+1\ninjected"]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[1] == "SH: +1 u_H injected, -1 replaced by the shield"


def test_fig4_inset_tick_labels_sit_on_its_top_and_right(traj):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = plot_xy([("run", traj)], zoom=(-2.0, 2.0, -1.6, 1.6))
    FigureCanvasAgg(fig)
    inset = fig.axes[0].child_axes[0]
    fig.canvas.draw()
    ticks = inset.xaxis.get_major_ticks()
    assert all(t.label2.get_visible() and not t.label1.get_visible() for t in ticks)
    # its lower edge lies above the path along y = 0, which its labels used to sit on
    ax = fig.axes[0]
    renderer = fig.canvas.get_renderer()
    path_y = ax.transData.transform((10.0, 0.0))[1]
    assert inset.get_window_extent(renderer).y0 > path_y + 5
    labels = [t.label2.get_window_extent(renderer) for t in ticks if t.label2.get_text()]
    assert all(a.x1 < b.x0 for a, b in itertools.pairwise(labels))  # no overlap


def test_timeline_h_panel_is_symlog_marks_min_h_and_explains_late_under_the_line(tmp_path):
    """A nominal of 46 ms at T = 50 ms, started 6 ms into its instant (after the fast
    stage): late every time with a compute time under the deadline line."""
    system = unicycle.make_system()
    cfg = RuntimeConfig(period=0.05, nominal_delay=1, executor="simulated",
                        nominal_compute_time=parse_compute_time("fixed:0.046"),
                        fast_compute_time=parse_compute_time("fixed:0.006"))
    tel = Runtime(system, unicycle.make_barrier(system), unicycle.nominal, cfg).run(
        SimulatedPlant(system, unicycle.X0), 200)
    import matplotlib.figure

    captured = {}
    original = matplotlib.figure.Figure.savefig

    def keep(self, *args, **kwargs):
        captured["fig"] = self
        return original(self, *args, **kwargs)

    matplotlib.figure.Figure.savefig = keep
    try:
        plot_timeline(tel, tmp_path / "timeline.png")
    finally:
        matplotlib.figure.Figure.savefig = original
    ax_nom, _, _, ax_h = captured["fig"].axes[:4]
    assert ax_h.get_yscale() == "symlog" and ax_h.get_ylabel() == "h (symlog)"
    h_labels = [t.get_text() for t in ax_h.get_legend().get_texts()]
    assert h_labels[1].startswith(f"min h = {np.min(tel.h):.3g}")
    nom = [t.get_text() for t in ax_nom.get_legend().get_texts()]
    assert any(s.startswith("late (after its slot's fast stage)") for s in nom)
    assert any("late under the line: started after k T" in s for s in nom)
    assert (tmp_path / "timeline.png").stat().st_size > 0


def test_rate_curves_that_coincide_stay_visible_and_long_titles_wrap():
    from delayshield.plotting import plot_rate_curves

    rows = [{"mode": m, "tau": t, "success_rate": 1.0 if m != "late" else 0.0, "params": {}}
            for m in ("compensated", "augmented", "late") for t in (0, 1, 2)]
    fig = plot_rate_curves(rows, "tau", "success_rate", title="x " * 60)
    lines = fig.axes[0].get_lines()
    assert len({ln.get_marker() for ln in lines}) == 3                 # one marker each
    assert lines[0].get_markersize() > lines[1].get_markersize()         # nested when equal
    assert "\n" in fig.axes[0].get_title()
    assert all(float(t).is_integer() for t in fig.axes[0].get_xticks())
