"""Barrier priorities (solvers/priority.py): lexicographic best effort, most important first.

A point robot (planar double integrator, |a_i| <= 2) in a corridor between the top wall of
its workspace box (y <= 1) and a disc obstacle: moving fast to the right, avoiding the disc
needs an upward acceleration the wall forbids, so no input satisfies every barrier.
"""

import numpy as np
import pytest

import delayshield as ds

T = 0.1


def _robot():
    def f(x, u):
        return [x[0] + T * x[2], x[1] + T * x[3], x[2] + T * u[0], x[3] + T * u[1]]

    return ds.DiscreteSystem(f, 4, 2, input_bounds=(-2.0, 2.0), name="point robot")


SYSTEM = _robot()


def _barriers(box_priority):
    box = [ds.HighOrderCBF(SYSTEM, h, [0.3, 0.3], name=name, priority=box_priority)
           for name, h in (("top", lambda x: 1.0 - x[1]), ("bottom", lambda x: 1.0 + x[1]),
                           ("right", lambda x: 2.0 - x[0]), ("left", lambda x: 2.0 + x[0]))]
    disc = ds.HighOrderCBF(SYSTEM, lambda x: x[0] ** 2 + (x[1] - 0.2) ** 2 - 0.25, [0.3, 0.3],
                           name="obstacle")
    return [*box, disc]


def _nominal(s):
    return np.array([2.0 * (3.0 - s[2]), -2.0 * (s[1] - 0.6) - 1.0 * s[3]])


SQUEEZED = np.array([-1.19, 0.82, 2.454, 0.459])


def test_priorities_are_validated_and_recorded():
    bars = _barriers(1)
    assert ds.Shield(bars).priorities == (1, 1, 1, 1, 0)
    assert ds.Shield(bars, priorities=[0, 0, 0, 0, 3]).priorities == (0, 0, 0, 0, 3)
    with pytest.raises(ds.InvalidInputError, match="priorities"):
        ds.Shield(bars, priorities=[1, 2])
    with pytest.raises(ds.InvalidInputError, match="priorities"):
        ds.Shield(bars, priorities=[1.5, 0, 0, 0, 0])
    with pytest.raises(ds.InvalidInputError, match="priority"):
        ds.HighOrderCBF(SYSTEM, lambda x: 1.0 - x[1], [0.3, 0.3], priority=True)


def test_equal_weights_give_way_together_priorities_keep_the_wall():
    equal = ds.Shield(_barriers(0), on_infeasible="best_effort")
    ranked = ds.Shield(_barriers(1), on_infeasible="best_effort")
    r0 = equal.filter(SQUEEZED, [0.0, 0.0])
    r1 = ranked.filter(SQUEEZED, [0.0, 0.0])
    assert not r0.certified and not r1.certified and not r1.feasible
    # equal weights: the smallest psi is maximised, the wall's and the disc's are equal
    assert r0.psi_values[0] < -5e-4 and r0.psi_values[0] == pytest.approx(r0.psi_values[4],
                                                                          abs=1e-9)
    # with the box first, its psi_r stays >= 0 and the disc gets the best the box allows
    assert r1.psi_values[:4].min() >= -1e-9
    assert r1.psi_values[4] < r0.psi_values[4]
    # brute force over the input box: no input keeps the box and does better for the disc
    axis = np.linspace(-2.0, 2.0, 161)
    uu = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    vals = np.asarray(ranked.constraints.map(uu.shape[0])(SQUEEZED, uu.T), dtype=float).T
    keeps = vals[:, :4].min(axis=1) >= 0.0
    assert keeps.any() and vals[keeps, 4].max() <= r1.psi_values[4] + 1e-9
    with pytest.raises(ds.ShieldInfeasible, match="priorities"):
        ds.Shield(_barriers(1)).filter(SQUEEZED, [0.0, 0.0])


def test_closed_loop_stays_in_the_box_only_with_the_box_first():
    x0 = np.array([-1.8, 0.9, 2.87, 0.17])
    top = []
    for prio in (0, 1):
        bars = _barriers(prio)
        shield = ds.Shield(bars, on_infeasible="best_effort")
        ctrl = ds.SafeController(SYSTEM, bars, _nominal, delay=0, shield=shield,
                                 backend="python")
        traj = ds.simulate(SYSTEM, ctrl, x0, 30, 0)
        assert traj.stop_reason == "completed" and not traj.certified.all()
        top.append(float(traj.states[:, 1].max()))
    assert top[0] > 1.0 + 1e-3  # equal weights: the robot leaves the box
    assert top[1] <= 1.0  # the box first: it stays inside


def test_one_input_priorities_on_the_grid():
    """One input: a double integrator on a line between a wall (priority) and a speed cap."""
    lin = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1,
                            input_bounds=(-1.0, 1.0))
    wall = ds.HighOrderCBF(lin, lambda x: 1.0 - x[0], [0.5, 0.5], name="wall", priority=1)
    slow = ds.HighOrderCBF(lin, lambda x: x[1] - 0.9, [0.9], name="keep speed")
    x = np.array([0.65, 0.95])  # heading at the wall: braking breaks "keep speed"
    ranked = ds.Shield([wall, slow], on_infeasible="best_effort")
    res = ranked.filter(x, [0.0])
    assert not res.certified
    assert res.psi_values[0] >= -1e-9 and res.psi_values[1] < 0.0
    grid = np.linspace(-1.0, 1.0, 20001)
    vals = np.array([ranked.psi_values(x, [u]) for u in grid[::50]])
    keeps = vals[:, 0] >= 0.0
    assert vals[keeps, 1].max() <= res.psi_values[1] + 1e-6


def test_priorities_and_structure_survive_pickling():
    import pickle

    shield = ds.Shield(_barriers(1), on_infeasible="best_effort")
    again = pickle.loads(pickle.dumps(shield))
    assert again.priorities == (1, 1, 1, 1, 0)
    assert again.structure == shield.structure
    np.testing.assert_array_equal(again.filter(SQUEEZED, [0.0, 0.0]).u,
                                  shield.filter(SQUEEZED, [0.0, 0.0]).u)
