"""Edge cases found in review: NaN barriers, ties, threads, validation messages."""

import threading

import numpy as np
import pytest

import delayshield as ds
from delayshield import native
from delayshield.systems import unicycle

needs_cc = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")


@pytest.fixture(scope="module")
def nan_setting():
    """Two barriers on x+ = x + u; the second, sqrt(x) - 0.5, is NaN for x < 0."""
    system = ds.DiscreteSystem(lambda x, u: [x[0] + u[0]], n_x=1, n_u=1)
    b1 = ds.HighOrderCBF(system, lambda x: x[0] + 10.0, alphas=[1.0], name="h1")
    b2 = ds.HighOrderCBF(system, lambda x: np.sqrt(x[0]) - 0.5, alphas=[1.0], name="h2",
                         sample_states=[[1.0], [2.0], [3.0]])
    return system, (b1, b2)


@pytest.mark.parametrize("backend", ["python", "compiled"])
def test_nan_in_any_barrier_never_certifies(nan_setting, backend):
    system, barriers = nan_setting
    shield = ds.Shield(list(barriers))
    ctrl = ds.SafeController(system, list(barriers), lambda x: np.array([-2.0]), delay=0,
                             shield=shield, backend=backend)
    if backend == "compiled" and ctrl.backend != "compiled":
        pytest.skip("no C compiler")
    ctrl.reset([1.0])
    step = ctrl.step(np.array([1.0]))
    # u_H = -2 makes sqrt(x + u) NaN: not permissive; the nearest permissive input is the
    # boundary of sqrt(1 + u) >= 0.5, u = -0.75
    assert step.modified and step.certified
    assert step.u[0] == pytest.approx(-0.75, abs=1e-9)
    assert np.isfinite(step.psi) and step.psi >= -1e-9
    assert shield.psi_values([1.0], step.u).min() >= -1e-9


def test_nan_everywhere_but_nowhere_permissive_raises(nan_setting):
    system, (_, b2) = nan_setting
    b3 = ds.HighOrderCBF(system, lambda x: -0.5 - x[0], alphas=[1.0], name="h3")
    shield = ds.Shield([b3, b2], search_radius=5.0)
    with pytest.raises(ds.ShieldInfeasible):
        shield.filter([1.0], [0.0])


@needs_cc
def test_ties_are_broken_the_same_way_in_c_and_python():
    """psi = u^2 - 1 on [-2, 2] from u_H = 0: +-1 are equally near; both pick -1."""
    system = ds.DiscreteSystem(lambda x, u: [x[0] + u[0] ** 2 - 1.0], n_x=1, n_u=1,
                               input_bounds=(-2.0, 2.0))
    cbf = ds.HighOrderCBF(system, lambda x: x[0], alphas=[1.0])
    for grid_points in (4, 5, 1001, 1002):
        shield = ds.Shield(cbf, grid_points=grid_points)
        ctrl = ds.SafeController(system, cbf, lambda x: np.array([0.0]), delay=0,
                                 shield=shield, backend="compiled")
        py = shield.filter([0.0], [0.0])
        status = ctrl.compiled(np.array([0.0]), np.array([0.0]))
        assert status == 1
        assert py.u[0] == pytest.approx(-1.0, abs=1e-12)
        assert ctrl.compiled.view("u")[0] == py.u[0]


@needs_cc
def test_compiled_controllers_in_threads_agree_with_sequential_runs():
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    rng = np.random.default_rng(1)
    states = []
    for _ in range(400):
        r, a = rng.uniform(1.0, 1.6), rng.uniform(-np.pi, np.pi)
        states.append(np.array([r * np.cos(a), r * np.sin(a), a + np.pi + rng.uniform(-1, 1)]))
    inputs = rng.uniform(-30, 30, size=(400, 1))
    reference = ds.Shield(barrier, on_infeasible="best_effort")
    expected = [reference.filter(x, u).u[0] for x, u in zip(states, inputs, strict=True)]
    results: dict[int, list[float]] = {}

    def worker(k: int) -> None:
        ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend="compiled")
        out = []
        for _ in range(3):
            for x, u in zip(states, inputs, strict=True):
                ctrl.compiled(x, u)
                out.append(float(ctrl.compiled.view("u")[0]))
        results[k] = out

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for out in results.values():
        np.testing.assert_array_equal(out, expected * 3)


def test_augmented_mode_keeps_the_users_shield_settings():
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    shield = ds.Shield(barrier, search_radius=5.0, grid_points=11, margin=0.01,
                       on_infeasible="best_effort")
    ctrl = ds.AugmentedController(system, barrier, unicycle.nominal, delay=1,
                             shield=shield)
    aug = ctrl.augmented_shield
    assert aug.solver.grid_points == 11 and aug.solver.search_radius == 5.0
    assert aug.margin == 0.01 and aug.on_infeasible == "best_effort"


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda s, b: ds.DiscreteSystem(lambda x, u: [x[0]], 1, 1, input_bounds=("a", "b")),
         "input_bounds"),
        (lambda s, b: ds.DiscreteSystem(lambda x, u: [x[0]], 1, 2, input_bounds=([0, 1, 2], 3)),
         "input_bounds"),
        (lambda s, b: ds.DiscreteSystem(lambda x, u: [x[0]], 1, 1,
                                        input_bounds=(np.inf, np.inf)), "no input"),
        (lambda s, b: ds.DiscreteSystem.from_continuous(lambda x, u: [u[0]], 1, 1, dt="0.1"),
         "dt"),
        (lambda s, b: ds.HighOrderCBF(s, unicycle.h, alphas=None), "alphas"),
        (lambda s, b: ds.HighOrderCBF(s, unicycle.h, alphas="05"), "alphas"),
        (lambda s, b: ds.relative_degree(s, unicycle.h), "h_expr"),
        (lambda s, b: ds.relative_degree(s, b.h_expr, n_samples=0), "n_samples"),
        (lambda s, b: ds.check_class_k(ds.Linear(0.5), sample_range=-1.0), "sample_range"),
        (lambda s, b: ds.Predictor(s, 1).reset(None), "inputs"),
        (lambda s, b: ds.in_induced_safe_set(b, "abc"), "x_tau"),
        (lambda s, b: ds.in_induced_safe_set(None, [0.0, 0.0, 0.0]), "barrier"),
        (lambda s, b: ds.Shield(b, search_radius="a"), "search_radius"),
        (lambda s, b: ds.Shield(b, search_radius=float("nan")), "search_radius"),
        (lambda s, b: ds.simulate(s, None, unicycle.X0, 5, 1), "controller"),
    ],
)
def test_bad_input_raises_the_packages_own_error(call, match):
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    with pytest.raises(ds.DelayShieldError, match=match):
        call(system, barrier)


def test_tanh_rejects_bool_and_numpy_gains_are_accepted():
    with pytest.raises(ds.NotClassKError):
        ds.Tanh(True)
    system = unicycle.make_system()
    cbf = ds.HighOrderCBF(system, unicycle.h, alphas=[np.float32(0.5), np.float64(0.5)])
    assert cbf.relative_degree == 2
    assert ds.Shield(cbf, grid_points=np.int64(101)).solver.grid_points == 101


def test_unknown_solver_options_are_reported():
    from delayshield.systems import bicycle

    sc = bicycle.make_scenario()
    with pytest.raises(ds.InvalidInputError, match="solver_options"):
        ds.Shield(sc.barriers, solver="sqpmethod", solver_options={"no_such_option": 1})


def test_export_c_onto_a_file_is_refused(tmp_path):
    system = unicycle.make_system()
    ctrl = ds.SafeController(system, unicycle.make_barrier(system), unicycle.nominal, delay=1,
                             backend="python")
    target = tmp_path / "file.c"
    target.write_text("")
    with pytest.raises(ds.InvalidInputError, match="folder"):
        ctrl.export_c(target)


def test_pass_through_results_do_not_alias():
    system = unicycle.make_system()
    shield = ds.Shield(unicycle.make_barrier(system))
    res = shield.filter(unicycle.X0, [0.0])
    assert not res.modified
    res.u[0] = 99.0
    assert res.u_nominal[0] == 0.0
