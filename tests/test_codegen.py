"""The compiled backend (native/, runtime.c) matches the Python path."""

import subprocess
import warnings

import numpy as np
import pytest

import delayshield as ds
from delayshield import native
from delayshield.systems import bicycle, unicycle

needs_cc = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")


@pytest.fixture(scope="module")
def uni():
    system = unicycle.make_system()
    return system, unicycle.make_barrier(system)


def _pair(system, barriers, nominal, tau, mode="compensated", **kw):
    py = ds.SafeController(system, barriers, nominal, delay=tau, mode=mode, backend="python",
                           **kw)
    nat = ds.SafeController(system, barriers, nominal, delay=tau, mode=mode, backend="compiled",
                            **kw)
    return py, nat


@needs_cc
@pytest.mark.parametrize("tau", [1, 2, 3])
@pytest.mark.parametrize("mode", ["compensated", "uncompensated"])
@pytest.mark.parametrize("trace_nominal", [True, False])
def test_compiled_closed_loop_equals_python(uni, tau, mode, trace_nominal):
    system, barrier = uni
    py, nat = _pair(system, barrier, unicycle.nominal, tau, mode, trace_nominal=trace_nominal)
    assert nat.backend == "compiled" and py.backend == "python"
    t_py = ds.simulate(system, py, unicycle.X0, 600, tau)
    t_nat = ds.simulate(system, nat, unicycle.X0, 600, tau)
    assert t_nat.stop_reason == t_py.stop_reason and t_nat.steps == t_py.steps
    np.testing.assert_allclose(t_nat.states, t_py.states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t_nat.inputs, t_py.inputs, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(t_nat.shield_active, t_py.shield_active)
    np.testing.assert_allclose(nat.predictor.buffer, py.predictor.buffer, atol=1e-12)


@needs_cc
def test_native_filter_equals_python_shield_on_random_states(uni):
    """Pass-through, modified and infeasible (best input) answers agree to 1e-12."""
    system, barrier = uni
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend="compiled")
    call = ctrl.compiled
    shield = ds.Shield(barrier, on_infeasible="best_effort")
    rng = np.random.default_rng(0)
    seen = {0: 0, 1: 0, 3: 0}
    for _ in range(1500):
        r, a = rng.uniform(0.8, 1.6), rng.uniform(-np.pi, np.pi)
        x = np.array([r * np.cos(a), r * np.sin(a), a + np.pi + rng.uniform(-1.5, 1.5)])
        u_h = np.array([rng.uniform(-40.0, 40.0)])
        expected = shield.filter(x, u_h)
        status = call(x, u_h)
        seen[status] += 1
        assert abs(call.view("u")[0] - expected.u[0]) <= 1e-12
        assert status == (0 if not expected.modified else 1 if expected.certified else 3)
        np.testing.assert_allclose(call.view("psi"), expected.psi_values, atol=1e-12)
        assert call.view("psi_min")[0] == expected.psi
    assert min(seen.values()) >= 20  # every branch was exercised


@needs_cc
def test_compiled_bicycle_equals_python(tmp_path):
    """Several inputs: native pass-through, Python NLP when the shield acts; same run."""
    sc = bicycle.make_scenario()
    py, nat = _pair(sc.system, sc.barriers, sc.nominal, 2, trace_nominal=True)
    t_py = ds.simulate(sc.system, py, sc.x0, sc.steps, 2)
    t_nat = ds.simulate(sc.system, nat, sc.x0, sc.steps, 2)
    assert t_nat.shield_active.sum() > 10
    np.testing.assert_allclose(t_nat.states, t_py.states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t_nat.inputs, t_py.inputs, rtol=0, atol=1e-12)


@needs_cc
def test_exported_c_compiles_and_runs_standalone(uni, tmp_path):
    """export_c writes sources that build with the system compiler and give the same answer."""
    system, barrier = uni
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1, trace_nominal=True)
    paths = ctrl.export_c(tmp_path)
    names = sorted(p.name for p in paths)
    assert names == ["ds_closed.c", "ds_closed.h", "ds_config.h", "ds_core.c", "ds_core.h",
                     "ds_filter.c", "ds_functions.c", "ds_functions.h", "ds_model.c",
                     "ds_model.h", "ds_parts.h", "ds_scalar.c", "ds_scalar.h", "ds_shield.h",
                     "ds_signature.c", "ds_status.h", "ds_step.c"]
    main = tmp_path / "main.c"
    main.write_text(
        '#include <stdio.h>\n#include "ds_shield.h"\n'
        "static ds_capsule shield; /* static memory: no malloc */\n"
        "int main(void) {\n"
        "  double x[3] = {-1.2, 0.0, 0.0}, buf[1] = {0.0}, out[7];\n"
        "  if (ds_init(&shield) != DS_OK) return 1;\n"
        "  int status = ds_step(&shield, x, buf, out);\n"
        '  printf("%d %.17g %.17g %.17g\\n", status, out[0], out[1], buf[0]);\n'
        "  ds_deinit(&shield);\n"
        "  return 0;\n}\n"
    )
    cc = native.find_compiler()
    exe = tmp_path / "demo"
    c_files = sorted(p.name for p in paths if p.suffix == ".c")
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Werror", "-DDS_NO_MALLOC", "-o", str(exe),
                    "main.c", *c_files, "-lm"],
                   cwd=tmp_path, check=True, capture_output=True)
    status, u, u_h, pushed = subprocess.run([str(exe)], capture_output=True, text=True,
                                            check=True).stdout.split()
    ref = ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend="python")
    ref.reset(unicycle.X0)
    ref.predictor.reset([[0.0]])
    step = ref.step(np.array([-1.2, 0.0, 0.0]))
    assert int(status) == (1 if step.modified else 0)
    assert float(u) == pytest.approx(step.u[0], abs=1e-12)
    assert float(u_h) == pytest.approx(step.u_nominal[0], abs=1e-12)
    assert float(pushed) == float(u)


@needs_cc
def test_library_is_cached_by_hash(uni):
    system, barrier = uni
    a = ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend="compiled")
    b = ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend="compiled")
    c = ds.SafeController(system, barrier, unicycle.nominal, delay=2, backend="compiled")
    assert a.compiled.library is b.compiled.library  # one loaded library per process
    assert a.compiled.library.path != c.compiled.library.path
    assert a.compiled.library.path.parent == native.cache_dir()


def test_without_compiler_compiled_warns_and_auto_falls_back(uni, monkeypatch):
    system, barrier = uni
    monkeypatch.setattr(native.cache, "find_compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend="compiled")
    assert ctrl.backend == "python"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        auto = ds.SafeController(system, barrier, unicycle.nominal, delay=1)
    assert auto.backend == "python"
    traj = ds.simulate(system, auto, unicycle.X0, 200, 1)
    assert traj.is_safe
    with pytest.raises(ds.CompilerNotFoundError):
        native.StepCall(ctrl.step_spec())


def test_backend_and_trace_errors(uni):
    system, barrier = uni
    with pytest.raises(ds.InvalidInputError, match="backend"):
        ds.SafeController(system, barrier, unicycle.nominal, delay=1, backend="gpu")
    calls = {"n": 0}

    def impure(x):
        calls["n"] += 1
        return np.array([float(calls["n"])])

    ctrl = ds.SafeController(system, barrier, impure, delay=1, trace_nominal=True)
    with pytest.raises(ds.TracingError, match="not a pure function"):
        ctrl.reset(unicycle.X0)


@needs_cc
def test_controller_filter_compiled_equals_python():
    """SafeController.filter (Step 5 alone, for external candidates) on both backends."""
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    compiled = ds.SafeController(system, barrier, unicycle.nominal, delay=0,
                                 backend="compiled")
    python = ds.SafeController(system, barrier, unicycle.nominal, delay=0, backend="python")
    assert compiled.backend == "compiled"
    rng = np.random.default_rng(11)
    modified = 0
    for _ in range(300):
        r, a = rng.uniform(1.02, 2.0), rng.uniform(-np.pi, np.pi)
        x = np.array([r * np.cos(a), r * np.sin(a), a + np.pi + rng.uniform(-1.5, 1.5)])
        u_h = rng.uniform(-30, 30, size=1)
        try:
            ref = python.filter(x, u_h)
        except ds.ShieldInfeasible:
            with pytest.raises(ds.ShieldInfeasible):
                compiled.filter(x, u_h)
            continue
        got = compiled.filter(x, u_h)
        assert got.certified and got.psi >= 0 and got.modified == ref.modified
        np.testing.assert_allclose(got.u, ref.u, rtol=0, atol=1e-12)
        modified += ref.modified
    assert modified > 20  # 31 of the 300 samples need the projection
    with pytest.raises(ds.InvalidInputError):
        compiled.filter([np.nan, 0.0, 0.0], [0.0])


@needs_cc
@pytest.mark.parametrize("tau", [1, 3])
def test_compiled_augmented_baseline_equals_python(uni, tau):
    """The existing method now has a compiled step (shield state [x, buffer]); same run."""
    system, barrier = uni
    py = ds.AugmentedController(system, barrier, unicycle.nominal, delay=tau, backend="python")
    nat = ds.AugmentedController(system, barrier, unicycle.nominal, delay=tau,
                                 backend="compiled")
    assert nat.backend == "compiled" and nat.compiled.spec.shield_state == "augmented"
    t_py = ds.simulate(system, py, unicycle.X0, 600, tau)
    t_nat = ds.simulate(system, nat, unicycle.X0, 600, tau)
    assert nat.nominal_mode == "fused"
    assert t_nat.stop_reason == t_py.stop_reason == "completed"
    assert t_nat.shield_active.sum() == t_py.shield_active.sum() > 0
    np.testing.assert_allclose(t_nat.states, t_py.states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t_nat.inputs, t_py.inputs, rtol=0, atol=1e-12)


@needs_cc
def test_python_nominal_runs_between_two_native_calls(uni):
    """A nominal that cannot be traced: predict natively, H in Python, filter natively."""
    system, barrier = uni

    def untraceable(x):
        return np.array([-25.0 * float(x[1]) - 10.0 * float(x[2])])  # float() breaks tracing

    ctrl = ds.SafeController(system, barrier, untraceable, delay=2)
    ref = ds.SafeController(system, barrier, unicycle.nominal, delay=2, backend="python")
    assert ctrl.backend == "compiled" and ctrl.nominal_function is None
    t = ds.simulate(system, ctrl, unicycle.X0, 600, 2)
    t_ref = ds.simulate(system, ref, unicycle.X0, 600, 2)
    assert ctrl.nominal_mode == "python"
    np.testing.assert_allclose(t.states, t_ref.states, rtol=0, atol=1e-12)
    assert t.shield_active.sum() == 56


@needs_cc
def test_shield_compile_is_the_same_filter(uni):
    _, barrier = uni
    shield = ds.Shield(barrier)
    fast = shield.compile()
    assert shield.compile() is fast
    rng = np.random.default_rng(3)
    for _ in range(200):
        r, a = rng.uniform(1.02, 2.0), rng.uniform(-np.pi, np.pi)
        x = np.array([r * np.cos(a), r * np.sin(a), a + np.pi + rng.uniform(-1.5, 1.5)])
        u_h = rng.uniform(-30, 30, size=1)
        try:
            ref = shield.filter(x, u_h)
        except ds.ShieldInfeasible:
            with pytest.raises(ds.ShieldInfeasible):
                fast.filter(x, u_h)
            continue
        got = fast.filter(x, u_h)
        assert (got.modified, got.certified, got.feasible) == (ref.modified, True, True)
        assert got.u[0] == ref.u[0] and got.psi == ref.psi
        np.testing.assert_array_equal(got.psi_values, ref.psi_values)
    with pytest.raises(ds.InvalidInputError):
        fast.filter([0.0, np.inf, 0.0], [0.0])
    with pytest.raises(ds.InvalidInputError):
        fast.filter([2.0, 0.0, 0.0], [np.nan])


def test_results_are_read_only(uni):
    system, barrier = uni
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1)
    ctrl.reset(unicycle.X0)
    step = ctrl.step(unicycle.X0)
    with pytest.raises(AttributeError):
        step.certified = False
    result = ds.Shield(barrier).filter([-1.2, 0.0, 0.0], [0.0])
    with pytest.raises(AttributeError):
        result.certified = False
    assert "certified=True" in repr(result) and "certified=True" in repr(step)


@pytest.mark.parametrize(("returned", "error", "match"), [
    (None, ds.InvalidInputError, "returned None"),
    ("1.0", ds.InvalidInputError, r"\(str\)"),
    ([np.nan], ds.NonFiniteError, "finite"),
    ([1.0, 2.0], ds.InvalidInputError, "shape"),
])
@pytest.mark.parametrize("backend", ["python", "auto"])
def test_bad_nominal_outputs_are_refused_by_the_controller(uni, returned, error, match,
                                                           backend):
    system, barrier = uni
    ctrl = ds.SafeController(system, barrier, lambda x: returned, delay=1, backend=backend,
                             trace_nominal=False)
    with pytest.raises(error, match=match):
        ctrl.reset(unicycle.X0)


def test_auto_does_not_compile_a_nominal_that_ignores_the_state(uni):
    """A random policy traces to constants; "auto" keeps it in Python (no library per
    instance), while a real state feedback is traced."""
    system, barrier = uni
    rng = np.random.default_rng(0)
    random_policy = ds.SafeController(system, barrier, lambda x: rng.uniform(-1, 1, 1),
                                      delay=1)
    assert random_policy.nominal_function is None
    random_policy.reset(unicycle.X0)
    assert random_policy.nominal_mode == "python"
    feedback = ds.SafeController(system, barrier, unicycle.nominal, delay=1)
    assert feedback.nominal_function is not None


@needs_cc
def test_exported_capsules_check_their_memory_slots(tmp_path):
    """Standalone C, two inputs (the build contains nlpsol, whose memory is CasADi's static
    slots): a second capsule gets DS_NO_SLOT with the default one slot, never mem[-1]; with
    -DCASADI_MAX_NUM_THREADS=2 both work and answer alike; ds_call refuses a bad index."""
    from delayshield.systems import double_integrator as di

    sc = di.make_scenario()
    paths = native.export_c(ds.Shield(sc.barriers).filter_spec(), tmp_path)
    (tmp_path / "main.c").write_text(
        '#include <stdio.h>\n#include "ds_shield.h"\n'
        "int main(void) {\n"
        "  ds_capsule *a = 0, *b = 0;\n"
        "  double s[4] = {0.0, 0.0, 0.0, 0.0}, uh[2] = {0.0, 0.0}, oa[8], ob[8];\n"
        "  int sa = ds_create(&a), sb = ds_create(&b);\n"
        "  int fa = ds_filter(a, s, uh, oa), fb = b ? ds_filter(b, s, uh, ob) : -1;\n"
        "  int bad = ds_call(a, ds_function_count(), 0, 0);\n"
        '  printf("%d %d %d %d %d %d\\n", sa, sb, b == 0, fa, fb, bad);\n'
        "  ds_free(a);\n  ds_free(b);\n"
        "  /* the life cycle: ds_init twice takes one slot, ds_deinit twice gives it back once,\n"
        "     a byte copy of a live capsule is no capsule */\n"
        "  static ds_capsule p, q, r;\n"
        "  int i1 = ds_init(&p), i2 = ds_init(&p);\n"
        "  ds_deinit(&p);\n  ds_deinit(&p);\n"
        "  int i3 = ds_init(&q);\n  r = q;\n"
        "  int fr = ds_filter(&r, s, uh, ob), fq = ds_filter(&q, s, uh, oa);\n"
        '  printf("%d %d %d %d %d\\n", i1, i2, i3, fr, fq == fa);\n'
        "  ds_deinit(&q);\n  return 0;\n}\n")
    c_files = sorted(p.name for p in paths if p.suffix == ".c")
    cc = native.find_compiler()
    results = {}
    for slots in (1, 2):
        exe = tmp_path / f"demo{slots}"
        subprocess.run([cc, "-std=c99", "-O0", "-Wall", "-Werror",  # -O0: a quick build
                        f"-DCASADI_MAX_NUM_THREADS={slots}", "-o", str(exe), "main.c", *c_files,
                        "-lm"], cwd=tmp_path, check=True, capture_output=True)
        results[slots] = subprocess.run([str(exe)], capture_output=True, text=True,
                                        check=True).stdout.split()
    ok, no_slot, bad = (str(int(native.Status.PASS)), str(int(native.Status.NO_SLOT)),
                        str(int(native.Status.BAD_ARGUMENT)))
    answer = results[1][3]  # the filter's status at that state (the same for both capsules)
    assert int(answer) in (native.STATUS_PASS, native.STATUS_MODIFIED, native.STATUS_FALLBACK,
                           native.STATUS_INFEASIBLE)  # s = 0 is inside the obstacle
    assert results[1] == [ok, no_slot, "1", answer, "-1", bad, ok, ok, ok, bad, "1"]
    assert results[2] == [ok, ok, "0", answer, answer, bad, ok, ok, ok, bad, "1"]


def _function_body(model_c, name):
    """The C body CasADi generated for the exported function ``name``."""
    import re

    inner = re.search(rf"int {name}\(const casadi_real\*\* arg.*?return (casadi_f\d+)\(",
                      model_c, re.S).group(1)
    start = model_c.index(f"static int {inner}(")
    return model_c[start:model_c.index("\n}\n", start)]


def test_barriers_share_the_predicted_state_in_generated_code():
    """CSE on every generated function: ten disc barriers of one unicycle compute
    cos(theta) and cos(theta + T u) once, not once per barrier (11 times without CSE)."""
    system = unicycle.make_system()
    barriers = [ds.HighOrderCBF(system, _disc(c), [0.5, 0.5]) for c in np.linspace(-5, 5, 10)]
    model_c = native.generate_sources(ds.Shield(barriers).filter_spec())["ds_model.c"]
    for name in ("ds_psi", "ds_psi_min"):
        assert _function_body(model_c, name).count("cos(") == 2


def _disc(cx):
    return lambda s: (s[0] - cx) ** 2 + (s[1] - 1.0) ** 2 - 0.25


def test_generated_c_of_a_chain_of_integrators_stays_small():
    """Eight integrators (r = 8): 95.8 kB of CasADi-generated C before subexpressions were
    shared (psi_r alone 1544 instructions), about 40 kB now."""
    n, period = 8, 0.1
    system = ds.DiscreteSystem(lambda x, u: [x[i] + period * x[i + 1] for i in range(n - 1)]
                               + [x[n - 1] + period * u[0]], n, 1, input_bounds=([-1], [1]))
    cbf = ds.HighOrderCBF(system, lambda x: 10.0 - x[0], [0.5] * n)
    ctrl = ds.SafeController(system, cbf, _one, delay=1, backend="python", trace_nominal=True)
    assert len(native.generate_sources(ctrl.step_spec())["ds_model.c"]) < 60_000


def _one(x):
    return [1.0]
