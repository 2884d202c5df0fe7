"""The native solver parts (native/c/ds_closed.c, ds_qp.c, ds_projection.c, ds_ldp.c,
ds_multistart.c, ds_lexicographic.c) give the Python solvers' answers bit for bit, per
class; the C certification rule is Shield.certify's; export_c builds a standalone
multi-input filter."""

import subprocess

import casadi as ca
import numpy as np
import pytest

import delayshield as ds
from delayshield import native
from delayshield.systems import bicycle, unicycle

needs_cc = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")


def _same(shield, compiled, states, inputs):
    """Every answer of the compiled filter equals the Python shield's, bit for bit (with
    ``on_infeasible="raise"`` the best input the exception carries)."""
    seen = {0: 0, 1: 0, 3: 0}
    call = compiled.call
    for x, u_h in zip(states, inputs, strict=True):
        try:
            ref = shield.filter(x, u_h)
            expected = 0 if not ref.modified else 1 if ref.certified else 3
            u, values = ref.u, ref.psi_values
        except ds.ShieldInfeasible as exc:
            expected, u, values = 3, exc.best_input, exc.psi_values
        status = call(x, u_h)
        seen[status] += 1
        assert status == expected
        np.testing.assert_array_equal(call.view("u"), u)
        np.testing.assert_array_equal(call.view("psi"), values)
    return seen


def _unicycle_states(rng, n):
    out = []
    for _ in range(n):
        r, a = rng.uniform(0.8, 1.6), rng.uniform(-np.pi, np.pi)
        out.append(np.array([r * np.cos(a), r * np.sin(a), a + np.pi + rng.uniform(-1.5, 1.5)]))
    return out


@needs_cc
def test_closed_form_native_is_bit_for_bit():
    system = unicycle.make_system()
    # the library of test_codegen's unicycle controller (built once per test session)
    ctrl = ds.SafeController(system, unicycle.make_barrier(system), unicycle.nominal, delay=1,
                             backend="compiled")
    shield = ctrl.shield
    assert shield.filter_spec().solver.kind == "closed_form"
    rng = np.random.default_rng(0)
    states = _unicycle_states(rng, 600)
    inputs = [np.array([rng.uniform(-40.0, 40.0)]) for _ in states]
    seen = _same(shield, ctrl.compiled_filter, states, inputs)
    assert min(seen.values()) >= 10  # pass-through, closed form, infeasible (grid best)


@needs_cc
def test_closed_form_with_bounds_and_mixed_classes_is_bit_for_bit():
    T = 0.1
    lin = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1,
                            input_bounds=(-3.0, 3.0))
    barriers = [ds.HighOrderCBF(lin, lambda x: 2.0 - x[0], [0.5, 0.5]),
                ds.HighOrderCBF(lin, lambda x: (x[0] + 1.0) ** 2 - 0.04, [0.6, 0.6]),
                ds.HighOrderCBF(lin, lambda x: 4.0 - x[1] ** 2, [0.5])]
    shield = ds.Shield(barriers, on_infeasible="best_effort")
    rng = np.random.default_rng(8)
    states = [np.array([rng.uniform(-3.0, 1.9), rng.uniform(-1.9, 1.9)]) for _ in range(400)]
    inputs = [np.array([rng.uniform(-4.0, 4.0)]) for _ in states]
    seen = _same(shield, shield.compile(), states, inputs)
    assert seen[1] >= 30


@needs_cc
@pytest.mark.parametrize("solver", ["closed-form", "scalar"])
def test_one_input_priorities_native_is_bit_for_bit(solver):
    """One input with priorities: the lexicographic best effort (grid, golden-section
    refinement, the better of it and the solver's own best input) runs in the same native
    call (ds_priority.c) and gives the Python shield's answers; bounded (best effort) and
    unbounded (raise: the exception's best input)."""
    T = 0.1
    lin = ds.DiscreteSystem(lambda x, u: [x[0] + T * x[1], x[1] + T * u[0]], 2, 1,
                            input_bounds=(-1.0, 1.0))
    bounded = ds.Shield([ds.HighOrderCBF(lin, lambda x: 1.0 - x[0], [0.5, 0.5], priority=1),
                         ds.HighOrderCBF(lin, lambda x: x[1] - 0.9, [0.9]),
                         ds.HighOrderCBF(lin, lambda x: 1.5 - x[1], [0.5], priority=1)],
                        solver=solver, on_infeasible="best_effort")
    system = unicycle.make_system()
    discs = [ds.HighOrderCBF(system, lambda s, c=c: (s[0] - c) ** 2 + s[1] ** 2 - 1.0,
                             [0.5, 0.5], priority=p) for c, p in ((0.0, 1), (1.2, 0))]
    free = ds.Shield(discs, solver=solver)
    assert free.filter_spec().scalar.priority_groups == ((0,), (1,))
    rng = np.random.default_rng(3)
    states = [np.array([rng.uniform(0.3, 0.95), rng.uniform(0.7, 1.4)]) for _ in range(250)]
    inputs = [np.array([rng.uniform(-1.5, 1.5)]) for _ in states]
    seen = _same(bounded, bounded.compile(), states, inputs)
    assert seen[1] >= 20 and seen[3] >= 20
    # the priorities shape the answer: the wall and the cap kept, "keep speed" given up
    kept = [r for r in (bounded.filter(x, u) for x, u in zip(states, inputs, strict=True))
            if not r.certified and min(r.psi_values[0], r.psi_values[2]) >= -1e-9]
    assert len(kept) >= 20 and all(r.psi_values[1] < 0.0 for r in kept)
    states = _unicycle_states(rng, 150)
    inputs = [np.array([rng.uniform(-40.0, 40.0)]) for _ in states]
    seen = _same(free, free.compile(), states, inputs)
    assert seen[3] >= 10


def _four_input_shield():
    T = 0.1

    def f(x, u):
        return [x[0] + T * x[1], x[1] + T * u[0], x[2] + T * x[3], x[3] + T * u[1],
                x[4] + T * u[2], x[5] + T * u[3]]

    system = ds.DiscreteSystem(f, 6, 4, input_bounds=(-2.0, 2.0), name="4-input")
    barriers = [ds.HighOrderCBF(system, lambda x: 1.0 - x[0] - 0.5 * x[2], [0.3, 0.3]),
                ds.HighOrderCBF(system, lambda x: 1.0 + x[2], [0.3, 0.3]),
                ds.HighOrderCBF(system, lambda x: 2.0 - x[4] - x[5], [0.5])]
    return ds.Shield(barriers, on_infeasible="best_effort")


@needs_cc
def test_exact_qp_native_is_bit_for_bit_including_the_best_effort():
    shield = _four_input_shield()
    assert shield.filter_spec().solver.kind == "qp"
    rng = np.random.default_rng(1)
    states = [rng.normal(size=6) * [0.5, 1, 0.5, 1, 0.5, 1] for _ in range(400)]
    inputs = [rng.uniform(-3.0, 3.0, size=4) for _ in states]
    seen = _same(shield, shield.compile(), states, inputs)
    assert min(seen.values()) >= 20


@needs_cc
def test_sequential_projection_native_is_bit_for_bit_including_the_best_effort():
    sc = bicycle.make_scenario()
    # the library of test_codegen's compiled bicycle (built once per test session)
    ctrl = ds.SafeController(sc.system, sc.barriers, sc.nominal, delay=2, backend="compiled",
                             trace_nominal=True)
    shield = ctrl.shield
    assert shield.filter_spec().solver.kind == "projection"
    rng = np.random.default_rng(11)
    lb, ub = sc.system.lower_bounds, sc.system.upper_bounds
    states = [np.array([rng.uniform(-4.0, 5.0), rng.uniform(-2.5, 2.5),
                        rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 2.0)]) for _ in range(60)]
    inputs = [rng.uniform(lb - 1.0, ub + 1.0) for _ in states]
    seen = _same(shield, ctrl.compiled_filter, states, inputs)
    assert seen[1] >= 10 and seen[3] >= 2


@needs_cc
def test_native_lexicographic_best_effort_keeps_the_priorities():
    """The point robot of test_priority (quadratic, as the double integrator: the sequential
    projection): the native best effort keeps the box, bit for bit."""
    from test_priority import SQUEEZED, _barriers

    shield = ds.Shield(_barriers(1), on_infeasible="best_effort")
    compiled = shield.compile()
    assert shield.filter_spec().solver.kind == "projection"
    ref = shield.filter(SQUEEZED, [0.0, 0.0])
    res = compiled.filter(SQUEEZED, [0.0, 0.0])
    np.testing.assert_array_equal(res.u, ref.u)
    assert not res.certified and res.psi_values[:4].min() >= -1e-9
    rng = np.random.default_rng(5)
    states = [SQUEEZED + rng.normal(scale=[0.3, 0.1, 0.5, 0.3]) for _ in range(40)]
    inputs = [rng.uniform(-2.5, 2.5, size=2) for _ in states]
    seen = _same(shield, compiled, states, inputs)
    assert seen[1] >= 5 and seen[3] >= 5


@needs_cc
def test_native_pass_through_decision_is_shield_certify():
    """ds_filter passes u_H through exactly when Shield.certify(refined=False) certifies it."""
    system = unicycle.make_system(max_turn_rate=20.0)
    shield = ds.Shield(unicycle.make_barrier(system), margin=0.01)
    call = shield.compile().call
    rng = np.random.default_rng(4)
    agree = {True: 0, False: 0}
    for x in _unicycle_states(rng, 500):
        u_h = np.array([rng.uniform(-25.0, 25.0)])
        cert = shield.certify(x, u_h, refined=False)
        status = call(x, u_h)
        assert (status == 0) == cert.certified
        if status in (0, 1):  # a native answer satisfies the refined rule
            assert shield.certify(x, call.view("u").copy()).certified
        agree[cert.certified] += 1
    assert min(agree.values()) >= 50  # inside and outside K(x), and outside the bounds


@needs_cc
def test_exported_bicycle_filter_is_standalone_and_bit_identical_on_a_recorded_run(tmp_path):
    """export_c on the bicycle (two inputs, multi-start, best effort): static memory, no
    malloc, -Wall -Werror; on a recorded run every step equals the Python path's."""
    sc = bicycle.make_scenario()
    tau = 2
    # the traced nominal (a casadi.Function) on both paths: the same libm calls
    nominal = ds.SafeController(sc.system, sc.barriers, sc.nominal, delay=tau,
                                backend="python", trace_nominal=True).nominal_function
    assert isinstance(nominal, ca.Function)
    ref = ds.SafeController(sc.system, sc.barriers, nominal, delay=tau, backend="python")
    traj = ds.simulate(sc.system, ref, sc.x0, 120, tau)
    assert traj.shield_active.sum() >= 10
    ctrl = ds.SafeController(sc.system, sc.barriers, nominal, delay=tau, backend="python")
    paths = ctrl.export_c(tmp_path)
    c_files = sorted(p.name for p in paths if p.suffix == ".c")
    assert "ds_projection.c" in c_files and "ds_lexicographic.c" in c_files
    assert "daqp.c" in c_files and (tmp_path / "DAQP_LICENSE").exists()
    n = traj.steps
    (tmp_path / "main.c").write_text(
        '#include <stdio.h>\n#include "ds_shield.h"\n'
        "static ds_capsule shield; /* static memory: no malloc */\n"
        "int main(void) {\n"
        "  double x[4], buf[4], out[2 * 2 + 4 + 3 + 1];\n"
        "  int t, k;\n"
        "  if (ds_init(&shield) != DS_OK) return 1;\n"
        "  for (k = 0; k < 4; ++k) if (scanf(\"%lf\", &buf[k]) != 1) return 2;\n"
        f"  for (t = 0; t < {n}; ++t) {{\n"
        "    for (k = 0; k < 4; ++k) if (scanf(\"%lf\", &x[k]) != 1) return 2;\n"
        "    int status = ds_step(&shield, x, buf, out);\n"
        '    printf("%d %.17g %.17g\\n", status, out[0], out[1]);\n'
        "  }\n  ds_deinit(&shield);\n  return 0;\n}\n")
    cc = native.find_compiler()
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Werror", "-DDS_NO_MALLOC", "-o", "demo",
                    "main.c", *c_files, "-lm"], cwd=tmp_path, check=True, capture_output=True)
    symbols = subprocess.run(["nm", "demo"], cwd=tmp_path, capture_output=True, text=True)
    assert "malloc" not in symbols.stdout
    feed = " ".join(repr(float(v)) for v in traj.initial_inputs.ravel(order="C")) + "\n"
    feed += "\n".join(" ".join(repr(float(v)) for v in s) for s in traj.states[:n])
    out = subprocess.run(["./demo"], cwd=tmp_path, input=feed, capture_output=True, text=True,
                         check=True).stdout.split("\n")
    rows = [line.split() for line in out if line]
    assert len(rows) == n
    statuses = np.array([int(r[0]) for r in rows])
    inputs = np.array([[float(r[1]), float(r[2])] for r in rows])
    np.testing.assert_array_equal(statuses == 1, traj.shield_active)
    assert set(statuses.tolist()) <= {0, 1}
    np.testing.assert_array_equal(inputs, traj.inputs[:n])


@needs_cc
def test_multistart_sqpmethod_native_is_bit_for_bit():
    """solver="multistart": CasADi's sqpmethod from deterministic starts, driven in C."""
    from test_priority import SQUEEZED, _barriers

    shield = ds.Shield(_barriers(0), solver="multistart", on_infeasible="best_effort")
    assert shield.filter_spec().solver.kind == "multistart"
    rng = np.random.default_rng(6)
    states = [SQUEEZED + rng.normal(scale=[0.3, 0.1, 0.5, 0.3]) for _ in range(25)]
    inputs = [rng.uniform(-2.5, 2.5, size=2) for _ in states]
    seen = _same(shield, shield.compile(), states, inputs)
    assert seen[1] >= 3


@needs_cc
def test_grid_search_with_points_from_their_index_is_bit_for_bit():
    """solver="scalar" (the general one-input case): the native grid, computed from the
    index instead of a rebuilt array, gives the Python grid search's answers bit for bit."""
    system = unicycle.make_system(max_turn_rate=30.0)
    shield = ds.Shield(unicycle.make_barrier(system), solver="scalar",
                       on_infeasible="best_effort")
    assert shield.filter_spec().solver is None and shield.filter_spec().scalar is not None
    rng = np.random.default_rng(9)
    states = _unicycle_states(rng, 150)
    inputs = [np.array([rng.uniform(-40.0, 40.0)]) for _ in states]
    seen = _same(shield, shield.compile(), states, inputs)
    assert min(seen.values()) >= 5
