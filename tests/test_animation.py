"""Animated GIFs of closed-loop runs (plotting.animate_trajectories, --animate)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from PIL import Image

from delayshield.cli import main
from delayshield.errors import InvalidInputError
from delayshield.plotting import animate_trajectories
from delayshield.simulate import Trajectory

SHIELD_ORANGE = np.array([255, 127, 14])  # tab:orange, the robot's fill while the shield acts


def _trajectory(states, active=None, stop_reason="completed", stop_step=None):
    """A Trajectory with the given states (k+1, n_x) and shield flags (k,)."""
    states = np.asarray(states, dtype=float)
    k = states.shape[0] - 1
    active = np.zeros(k, dtype=bool) if active is None else np.asarray(active, dtype=bool)
    with np.errstate(invalid="ignore"):
        # distance to the disc (0, 2, 1) of the tests (states with one component: any h)
        p_y = states[:, 1] if states.shape[1] > 1 else np.zeros(k + 1)
        h = states[:, 0] ** 2 + (p_y - 2.0) ** 2 - 1.0
    return Trajectory(states=states, inputs=np.zeros((k, 1)), applied_inputs=np.zeros((k, 1)),
                      nominal_inputs=np.zeros((k, 1)), predicted_states=states[:-1].copy(),
                      shield_active=active, certified=np.ones(k, dtype=bool), h=h,
                      initial_inputs=np.zeros((1, 1)), delay=1, stop_reason=stop_reason,
                      stop_step=stop_step)


def _line(n, y=0.0, x0=-5.0, x1=5.0):
    """``n`` steps along ``y``, heading 0."""
    x = np.linspace(x0, x1, n + 1)
    return np.column_stack([x, np.full(n + 1, y), np.zeros(n + 1)])


def _frames(path):
    """All frames of a GIF as (H, W, 3) uint8 arrays."""
    with Image.open(path) as im:
        assert im.format == "GIF"
        out = []
        for k in range(im.n_frames):
            im.seek(k)
            out.append(np.asarray(im.convert("RGB")))
    return out


def _plane_band(frame):
    """Rows of the x-y plane below the time label and above the legend and the timeline."""
    h = frame.shape[0]
    return frame[int(0.15 * h) : int(0.55 * h)]


def _orange_pixels(frame, tol=30):
    region = frame[: int(0.6 * frame.shape[0])].astype(int)  # the plane, not the timeline
    return int(np.sum(np.all(np.abs(region - SHIELD_ORANGE) <= tol, axis=-1)))


def test_gif_is_valid_with_the_subsampled_frame_count(tmp_path):
    runs = {"compensated": _trajectory(_line(300)),
            "uncompensated": _trajectory(_line(120, y=1.0), stop_reason="no_permissive_input",
                                         stop_step=120)}
    path = animate_trajectories(runs, tmp_path / "sub" / "two.gif", unsafe_discs=[(0, 2, 1)],
                                heading_index=2, dt=0.05, fps=10, max_frames=25)
    assert path == tmp_path / "sub" / "two.gif" and path.stat().st_size > 0
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.n_frames == 25  # 301 times subsampled to max_frames
        assert im.size == (640, 480)
        assert im.info["duration"] == 100  # 10 fps
        assert im.info["loop"] == 0


def test_every_time_is_a_frame_when_the_run_is_short(tmp_path):
    path = animate_trajectories(_trajectory(_line(12)), tmp_path / "one.gif", max_frames=150,
                                dpi=40)
    with Image.open(path) as im:
        assert im.n_frames == 13  # x(0) .. x(12)
        assert im.size == (320, 240)
    # a single frame shows the end of the run
    single = animate_trajectories([("a", _trajectory(_line(12)))], tmp_path / "single.gif",
                                  max_frames=1)
    with Image.open(single) as im:
        assert im.n_frames == 1


def test_robot_moves_and_a_stationary_robot_does_not(tmp_path):
    moving = _frames(animate_trajectories({"a": _trajectory(_line(40))},
                                          tmp_path / "moving.gif", unsafe_discs=[(0, 2, 1)],
                                          heading_index=2, max_frames=41))
    assert all(not np.array_equal(a, b) for a, b in itertools.pairwise(moving))
    changed = np.any(_plane_band(moving[0]) != _plane_band(moving[-1]), axis=(0, 2))
    cols = np.flatnonzero(changed)
    # the path from x = -5 to x = 5 spans most of the plane's width
    assert cols.size and cols[-1] - cols[0] > 0.5 * moving[0].shape[1]

    still = np.tile([1.0, 0.0, 0.0], (41, 1))
    frozen = _frames(animate_trajectories({"a": _trajectory(still)}, tmp_path / "still.gif",
                                          unsafe_discs=[(0, 2, 1)], heading_index=2,
                                          max_frames=41))
    assert len(frozen) == 41
    assert np.array_equal(_plane_band(frozen[0]), _plane_band(frozen[-1]))
    assert not np.array_equal(frozen[0], frozen[-1])  # the time label and the cursor move


def test_robot_is_coloured_while_the_shield_is_active(tmp_path):
    active = np.zeros(40, dtype=bool)
    active[25:32] = True
    frames = _frames(animate_trajectories({"a": _trajectory(_line(40), active)},
                                          tmp_path / "shield.gif", unsafe_discs=[(0, 2, 1)],
                                          heading_index=2, max_frames=41))
    assert _orange_pixels(frames[20]) == 0  # before the shield acts
    assert _orange_pixels(frames[28]) > 20  # the robot's fill while it acts
    assert _orange_pixels(frames[40]) == 0  # after the window (the path keeps a light halo)
    # frame t shows x(t) and the flag of the input computed at t: exactly the window 25..31
    coloured = [t for t in range(41) if _orange_pixels(frames[t]) > 20]
    assert coloured == list(range(25, 32))


def test_run_that_stops_early_freezes_at_its_last_state(tmp_path):
    still = np.tile([1.0, -1.0, 0.0], (41, 1))
    runs = {"long": _trajectory(still),
            "short": _trajectory(_line(10, y=0.5, x0=-4.0, x1=4.0),
                                 stop_reason="no_permissive_input", stop_step=10)}
    frames = _frames(animate_trajectories(runs, tmp_path / "stop.gif", heading_index=2,
                                          unsafe_discs=[(0, 2, 1)], max_frames=100))
    assert len(frames) == 41  # the longest run sets the length
    band = [_plane_band(f) for f in frames]
    assert not np.array_equal(band[5], band[9])  # still moving
    assert not np.array_equal(band[9], band[10])  # the last state, drawn as a cross
    assert np.array_equal(band[10], band[40])  # frozen from the stop on


def test_a_single_run_that_stops_is_drawn_stopped(tmp_path):
    """The stopped run is the longest one: its last frame still shows the cross."""
    states = _line(10)
    states[10] = states[9]  # no motion in the last step: only the marker can change
    stopped = _trajectory(states, stop_reason="no_permissive_input", stop_step=10)
    completed = _trajectory(states)
    a = _frames(animate_trajectories({"a": stopped}, tmp_path / "a.gif", heading_index=2,
                                     max_frames=11))
    b = _frames(animate_trajectories({"a": completed}, tmp_path / "b.gif", heading_index=2,
                                     max_frames=11))
    assert np.array_equal(_plane_band(b[9]), _plane_band(b[10]))
    assert not np.array_equal(_plane_band(a[9]), _plane_band(a[10]))


def test_no_file_is_left_behind_when_drawing_fails(tmp_path, monkeypatch):
    from delayshield import plotting

    original = plotting._BlittingPillowWriter.grab_frame
    calls = {"n": 0}

    def failing(self, **kwargs):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        original(self, **kwargs)

    monkeypatch.setattr(plotting._BlittingPillowWriter, "grab_frame", failing)
    target = tmp_path / "run.gif"
    with pytest.raises(KeyboardInterrupt):
        animate_trajectories(_trajectory(_line(40)), target, max_frames=41)
    assert list(tmp_path.iterdir()) == []


def test_diverged_run_and_double_integrator_states(tmp_path):
    states = np.column_stack([_line(20)[:, :2], np.ones((21, 2))])  # (p_x, p_y, v_x, v_y)
    states[-1] = np.nan
    traj = _trajectory(states, stop_reason="diverged", stop_step=20)
    path = animate_trajectories({"di": traj}, tmp_path / "di.gif", max_frames=8)
    with Image.open(path) as im:
        assert im.n_frames == 8


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"fps": 0}, "fps"), ({"fps": 51}, "fps"), ({"fps": 2.5}, "fps"), ({"fps": True}, "fps"),
    ({"max_frames": 0}, "max_frames"), ({"max_frames": 1.5}, "max_frames"),
    ({"max_frames": None}, "max_frames"), ({"dpi": 0}, "dpi"), ({"dt": 0.0}, "dt"),
    ({"dt": float("nan")}, "dt"), ({"heading_index": 3}, "heading_index"),
    ({"unsafe_discs": [(0.0, 1.0)]}, "unsafe disc"),
    ({"unsafe_discs": [(0.0, 0.0, -1.0)]}, "unsafe disc"),
    ({"zoom": (1.0, -1.0, 0.0, 1.0)}, "zoom"),
])
def test_bad_arguments_raise_invalid_input(tmp_path, kwargs, match):
    target = tmp_path / "bad.gif"
    with pytest.raises(InvalidInputError, match=match):
        animate_trajectories({"a": _trajectory(_line(5))}, target, **kwargs)
    assert not target.exists()


@pytest.mark.parametrize("trajectories", [{}, [], {"a": "not a run"}, [("a",)], 42,
                                          {"a": _trajectory(np.zeros((3, 1)))}])
def test_bad_trajectories_raise_invalid_input(tmp_path, trajectories):
    with pytest.raises(InvalidInputError):
        animate_trajectories(trajectories, tmp_path / "bad.gif")


def test_path_must_be_a_gif(tmp_path):
    with pytest.raises(InvalidInputError, match=r"\.gif"):
        animate_trajectories(_trajectory(_line(5)), tmp_path / "movie.png")
    assert not (tmp_path / "movie.png").exists()


def test_cli_run_animate_writes_the_gif(tmp_path, capsys):
    out = tmp_path / "di"
    code = main(["run", "double_integrator", "--tau", "2", "--steps", "60", "--out", str(out),
                 "--animate", "--animate-frames", "12"])
    assert code == 0
    text = capsys.readouterr().out
    gif = out / "trajectory.gif"
    assert str(gif) in text  # listed with the other written files
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 12
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"compensated", "uncompensated"}
    assert summary["compensated"]["steps"] == 60


def test_cli_reproduce_animate_json_keeps_the_summary(tmp_path, capsys):
    code = main(["reproduce", "--out", str(tmp_path), "--steps", "120", "--animate",
                 "--animate-frames", "10", "--json"])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary) == {"compensated", "uncompensated"}
    assert json.loads(capsys.readouterr().out) == summary  # --json output unchanged
    with Image.open(tmp_path / "reproduction.gif") as im:
        assert im.format == "GIF" and im.n_frames == 10


def test_cli_without_animate_writes_no_gif(tmp_path, capsys):
    assert main(["run", "double_integrator", "--steps", "5", "--out", str(tmp_path)]) == 0
    assert not list(tmp_path.glob("*.gif"))


def test_cli_animate_frames_needs_animate_and_a_positive_count(capsys):
    for args in (["reproduce", "--out", "x", "--animate-frames", "10"],
                 ["run", "bicycle", "--out", "x", "--animate", "--animate-frames", "0"]):
        with pytest.raises(SystemExit) as info:
            main(args)
        assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--animate-frames needs --animate" in err and "positive integer" in err
