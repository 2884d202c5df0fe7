"""Size limits of the core (issue #9 item 4): refused before allocation, allowed on request."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest

import delayshield as ds
from delayshield import limits
from delayshield._tracing import as_nonnegative_int, format_bytes
from delayshield.errors import SizeLimitError
from delayshield.systems import unicycle

OVERRIDE = "delayshield.limits.allow_large()"


@pytest.fixture
def no_casadi_symbols(monkeypatch):
    """Fail if anything creates a CasADi symbol: a refused size must not reach CasADi."""
    _forbid_symbols(monkeypatch)


def integrator(n_x, n_u=1):
    return ds.DiscreteSystem(lambda x, u: x + 0.1 * u[0], n_x=n_x, n_u=n_u)


# --------------------------------------------------------------------------- the helper
def test_as_nonnegative_int_checks_a_named_limit():
    assert as_nonnegative_int(1000, "tau", limit="delay") == 1000
    with pytest.raises(SizeLimitError,
                       match=r"^tau = 1001 exceeds the limit of 1000 \(delay\); to run it"):
        as_nonnegative_int(1001, "tau", limit="delay")
    with limits.allow_large():
        assert as_nonnegative_int(10**9, "tau", limit="delay") == 10**9
    assert as_nonnegative_int(10**9, "tau") == 10**9  # no limit named: none checked


def test_as_nonnegative_int_estimate_is_computed_only_over_the_limit():
    calls = []

    def estimate(value):
        calls.append(value)
        return "a lot"

    as_nonnegative_int(5, "steps", limit="steps", estimate=estimate)
    with limits.allow_large():
        as_nonnegative_int(10**7, "steps", limit="steps", estimate=estimate)
    assert calls == []
    with pytest.raises(SizeLimitError, match="it would take a lot"):
        as_nonnegative_int(10**7, "steps", limit="steps", estimate=estimate)
    assert calls == [10**7]


def test_invalid_values_are_refused_before_the_limit():
    with pytest.raises(ds.InvalidInputError, match="integer") as info:
        as_nonnegative_int(1e9, "tau", limit="delay")
    assert not isinstance(info.value, SizeLimitError)


@pytest.mark.parametrize(("n", "text"), [(512, "512 bytes"), (8e3, "8.0 kB"), (2.5e6, "2.5 MB"),
                                         (8e9, "8.0 GB"), (8e12, "8.0 TB"), (3e16, "30.0 PB")])
def test_format_bytes(n, text):
    assert format_bytes(n) == text


# --------------------------------------------------------------------------- DiscreteSystem
def test_a_million_states_is_refused_before_casadi_allocates(no_casadi_symbols):
    with pytest.raises(SizeLimitError) as info:
        ds.DiscreteSystem(lambda x, u: x, n_x=10**6, n_u=1)
    message = str(info.value)
    assert message.startswith("n_x = 1000000 exceeds the limit of 1000 (state_dim)")
    assert "8.0 TB" in message and OVERRIDE in message  # 10^12 floats of a dense Jacobian


def test_too_many_inputs_are_refused_before_casadi_allocates(no_casadi_symbols):
    with pytest.raises(SizeLimitError, match=r"^n_u = 101 exceeds the limit of 100 \(input_dim\)"):
        ds.DiscreteSystem(lambda x, u: x, n_x=1, n_u=101)


def test_from_continuous_checks_the_dimensions_first(no_casadi_symbols):
    with pytest.raises(SizeLimitError, match="n_x = 5000"):
        ds.DiscreteSystem.from_continuous(lambda x, u: x, n_x=5000, n_u=1, dt=0.1)


def test_dimensions_at_the_limit_and_above_it_inside_allow_large():
    assert integrator(1000).n_x == 1000
    assert ds.DiscreteSystem(lambda x, u: [x[0] + u[99]], n_x=1, n_u=100).n_u == 100
    with limits.allow_large():
        big = integrator(1001)
        wide = ds.DiscreteSystem(lambda x, u: [x[0] + ca.sum1(ca.vertcat(*u))], n_x=1,
                                 n_u=101)
    assert big.step(np.ones(1001), [1.0]) == pytest.approx(np.full(1001, 1.1))
    assert wide.step([0.0], np.ones(101)).tolist() == [101.0]
    with pytest.raises(SizeLimitError):  # the override ends with the block
        integrator(1001)


# --------------------------------------------------------------------------- delays
@pytest.mark.parametrize("build", [ds.augment, ds.Predictor], ids=["augment", "Predictor"])
def test_a_huge_delay_is_refused_with_an_estimate(unicycle_system, build):
    with pytest.raises(SizeLimitError) as info:
        build(unicycle_system, 10**4)
    message = str(info.value)
    assert message.startswith("tau = 10000 exceeds the limit of 1000 (delay)")
    n = unicycle_system.function.n_instructions()
    assert f"{10**4} copies of f (about {10**4 * n:,} instructions" in message
    assert OVERRIDE in message


def _forbid_symbols(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError(f"CasADi allocated symbols {args!r} before the size check")

    monkeypatch.setattr(ca.SX, "sym", forbidden)


def test_augmented_dimension_is_checked_before_it_is_built(monkeypatch):
    base = ds.DiscreteSystem(lambda x, u: [x[0] + x[1], x[1] + u[0], x[2] + u[1]], 3, 2)
    _forbid_symbols(monkeypatch)
    # tau = 499 is within the delay limit, but n_x + tau n_u = 3 + 998 = 1001 is not
    with pytest.raises(SizeLimitError) as info:
        ds.augment(base, 499)
    message = str(info.value)
    assert message.startswith("the augmented dimension n_x + tau * n_u = 1001 exceeds the "
                              "limit of 1000 (state_dim)")
    assert "1001 entries (3 + tau * 2)" in message and "8.0 MB" in message
    with pytest.raises(SizeLimitError, match="augmented dimension"):
        ds.AugmentedSystem(base, 499)  # the class itself checks too


def test_delay_and_augmented_dimension_at_the_limit_and_inside_allow_large():
    scalar = integrator(1)
    assert ds.augment(scalar, 999).n_x == 1000
    assert ds.Predictor(scalar, 1000).tau == 1000
    with limits.allow_large():
        aug = ds.augment(scalar, 1001)
        predictor = ds.Predictor(scalar, 1001)
    assert aug.n_x == 1002 and predictor.tau == 1001
    predictor.reset(np.ones((1001, 1)))
    # x(t + tau) of x(t+1) = x + 0.1 u after 1001 inputs of 1
    assert predictor.predict([0.0])[0] == pytest.approx(100.1)
    with pytest.raises(SizeLimitError):
        ds.augment(scalar, 1001)


def test_safe_controller_delay_is_bounded_through_its_predictor(unicycle_system,
                                                                unicycle_barrier):
    with pytest.raises(SizeLimitError, match="tau = 5000"):
        ds.SafeController(unicycle_system, unicycle_barrier, unicycle.nominal, delay=5000)


# --------------------------------------------------------------------------- simulate
class _Recorder:
    """A controller that records whether simulate called it (and applies u = 0)."""

    def __init__(self, tau):
        self.tau, self.calls = tau, 0

    def reset(self, x0):
        self.calls += 1
        return np.zeros((self.tau, 1))

    def step(self, x):
        from delayshield.controller import ControlStep

        self.calls += 1
        u = np.zeros(1)
        return ControlStep(u=u, u_nominal=u.copy(), modified=False, certified=True,
                           x_predicted=np.asarray(x, dtype=float), psi=0.0)


def test_simulate_refuses_huge_steps_with_a_memory_estimate(unicycle_system):
    ctrl = _Recorder(1)
    with pytest.raises(SizeLimitError) as info:
        ds.simulate(unicycle_system, ctrl, unicycle.X0, steps=10**12, delay=1)
    message = str(info.value)
    assert message.startswith("steps = 1000000000000 exceeds the limit of 1000000 (steps)")
    # 10^12 steps x (2 * 3 + 3 * 1 + 1) floats x 8 bytes + 2 flags = 82 TB
    assert "about 82.0 TB of trajectory arrays" in message and OVERRIDE in message
    assert ctrl.calls == 0  # refused before the controller was reset


def test_simulate_refuses_a_huge_plant_delay(unicycle_system):
    ctrl = _Recorder(1)
    with pytest.raises(SizeLimitError, match=r"delay = 1000000000 .*\(8\.0 GB\)"):
        ds.simulate(unicycle_system, ctrl, unicycle.X0, steps=10, delay=10**9)
    assert ctrl.calls == 0


def test_simulate_above_the_steps_limit_inside_allow_large(unicycle_system, monkeypatch):
    """With the limit lowered to 10 steps, 25 steps run only inside allow_large()."""
    monkeypatch.setitem(limits.LIMITS, "steps", 10)
    monkeypatch.setitem(limits.LIMITS, "delay", 1)
    with pytest.raises(SizeLimitError, match="steps = 25"):
        ds.simulate(unicycle_system, _Recorder(2), unicycle.X0, steps=25, delay=1)
    with pytest.raises(SizeLimitError, match="delay = 2"):
        ds.simulate(unicycle_system, _Recorder(2), unicycle.X0, steps=10, delay=2)
    with limits.allow_large():
        traj = ds.simulate(unicycle_system, _Recorder(2), unicycle.X0, steps=25, delay=2)
    assert traj.steps == 25 and traj.stop_reason == "completed"
    # u = 0: the unicycle drives straight along its heading at V T = 0.05 per step
    expected = np.asarray(unicycle.X0) + np.array([25 * 0.05, 0.0, 0.0])
    assert traj.states[-1] == pytest.approx(expected)
    assert ds.simulate(unicycle_system, _Recorder(1), unicycle.X0, steps=10, delay=1).steps == 10


# ------------------------------------------------- issue 18: sizes that hung or raised raw

def test_runtime_sizes_are_refused_before_anything_runs(unicycle_system, unicycle_barrier):
    """Issue 18: ``nominal_delay=10**6``, ``backup_chain=10**6`` and ``steps=10**8`` hung."""
    from delayshield.runtime import Fixed, Runtime, RuntimeConfig, SimulatedPlant

    base = {"period": 0.05, "executor": "simulated", "nominal_compute_time": Fixed(0.01)}
    for key, name in (("nominal_delay", "delay"), ("shield_delay", "delay"),
                      ("backup_chain", "backup_chain"), ("workers", "workers")):
        with pytest.raises(SizeLimitError, match=rf"^{key} = 1000000 exceeds the limit of "
                                                 rf"\d+ \({name}\)"):
            RuntimeConfig(**base, **{key: 10**6})
    rt = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, RuntimeConfig(**base),
                 backend="python")
    plant = SimulatedPlant(unicycle_system, unicycle.X0)
    with pytest.raises(SizeLimitError, match=r"steps = 100000000 .*GB of telemetry"):
        rt.run(plant, 10**8)
    with limits.allow_large(), pytest.raises(SizeLimitError, match="more memory than"):
        rt.run(plant, 10**14)  # no raw MemoryError
    real = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal,
                   RuntimeConfig(period=1e10, executor="thread"), backend="python")
    with pytest.raises(SizeLimitError, match=r"\(real_time\).*days of wall time"):
        real.run(plant, 3)


def test_simulate_far_above_the_limit_is_not_a_raw_memory_error(unicycle_system):
    with limits.allow_large(), pytest.raises(SizeLimitError, match="more memory than"):
        ds.simulate(unicycle_system, _Recorder(1), unicycle.X0, steps=10**14, delay=1)


def test_signal_predict_grid_points_and_samples_are_bounded(unicycle_system,
                                                            unicycle_barrier):
    """Issue 18: ``ExogenousSignal.predict(steps=10**9)``, ``grid_points=10**6`` and
    ``check --samples 10**9`` hung."""
    from delayshield.validity import check_barrier

    signal = ds.ExogenousSignal.constant_velocity(1, dt=0.1)
    with pytest.raises(SizeLimitError, match=r"steps = 1000000000 .*\(steps\)"):
        signal.predict([0.0, 1.0], steps=10**9)
    assert signal.predict([0.0, 1.0], steps=3).tolist() == pytest.approx([0.3, 1.0])
    with pytest.raises(SizeLimitError, match=r"grid_points = 1000000 .*\(grid_points\)"):
        ds.Shield(unicycle_barrier, solver="scalar", grid_points=10**6)
    region = ([-3.0, -1.0, -1.0], [3.0, 1.0, 1.0])
    for kw, name in (({"samples": 10**9}, "samples"), ({"grid_points": 10**6}, "grid_points")):
        with pytest.raises(SizeLimitError, match=rf"\({name}\)"):
            check_barrier(unicycle_system, unicycle_barrier, region,
                          input_region=(-10.0, 10.0), **kw)


def test_many_barriers_warn_before_compiling_and_are_bounded(unicycle_system, monkeypatch):
    """Issue 18: 1000 barriers compiled for minutes without a word."""

    barrier = unicycle.make_barrier(unicycle_system)
    with pytest.warns(RuntimeWarning, match="building native code for 1000 barriers: about "
                                            "70 s"):
        limits.warn_long_build(1000, "Shield.compile")
    with pytest.raises(SizeLimitError, match=r"1001 exceeds the limit of 1000 \(barriers\)"):
        ds.Shield([barrier] * 1001)


def test_a_long_build_is_announced_on_a_cache_miss_only(unicycle_system, monkeypatch,
                                                         tmp_path):
    """The warning comes just before code is generated: a warm load is silent."""
    monkeypatch.setattr(limits, "COMPILE_WARN_BARRIERS", 1)
    monkeypatch.setenv("DELAYSHIELD_CACHE_DIR", str(tmp_path / "cache"))
    barrier = unicycle.make_barrier(unicycle_system)
    with pytest.warns(RuntimeWarning, match="building native code for 1 barriers"):
        ds.Shield(barrier).compile()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        ds.Shield(barrier).compile()
