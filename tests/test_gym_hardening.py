"""Gymnasium wrappers, issue #9: out-of-space actions, step before reset, best-effort reset."""

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
from gymnasium import spaces  # noqa: E402
from gymnasium.error import ResetNeeded  # noqa: E402

import delayshield as ds  # noqa: E402
import delayshield.gym as dsg  # noqa: E402

# the env's turn rate itself in float64 (the default is a normalised float32 Box)
PHYSICAL = {"action_space": "physical", "dtype": np.float64}

LIMIT = np.pi / 0.05  # the unicycle env's Box(-62.83, 62.83)


class _ForwardOnlyWall(gym.Env):
    """``x(t+1) = x(t) + 0.1 u`` with ``u in [0.5, 1]`` (it can only move on), wall at x = 1.

    ``psi_1(x, u) = 0.3 (1 - x) - 0.1 u``, so ``K(x) = {u <= 3 (1 - x)}`` meets the input
    box ``[0.5, 1]`` only while ``x <= 5/6``.
    """

    def __init__(self):
        self.system = ds.DiscreteSystem(lambda x, u: [x[0] + 0.1 * u[0]], 1, 1,
                                        input_bounds=(0.5, 1.0))
        self.barrier = ds.HighOrderCBF(self.system, lambda x: 1.0 - x[0], alphas=[0.3])
        self.action_space = spaces.Box(0.5, 1.0, shape=(1,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float64)
        self.x = np.zeros(1)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([(options or {}).get("x0", 0.0)])
        return self.x.copy(), {}

    def step(self, action):
        self.x = self.system.step(self.x, np.asarray(action, dtype=float))
        return self.x.copy(), 0.0, False, False, {}


# --------------------------------------------------------------------------- DelayedActionWrapper
@pytest.mark.parametrize("tau", [0, 1, 3])
@pytest.mark.parametrize("bad", [np.array([1e6]), np.array([-1e6]), [LIMIT * (1 + 1e-12)], 1e6],
                         ids=["1e6", "-1e6", "just-above", "scalar"])
def test_delayed_action_wrapper_refuses_an_action_outside_the_box(tau, bad):
    env = dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), tau)
    env.reset(seed=0)
    state = env.unwrapped.state.copy()
    with pytest.raises(ds.InvalidInputError, match=r"not in the action space Box\(-62\.83") as info:
        env.step(bad)
    message = str(info.value)
    assert repr(bad) in message  # the action received ...
    assert "in [low, high]" in message and ("outside the bounds" in message
                                            or "got shape ()" in message)  # ... and why
    # nothing was queued or applied
    assert len(env.pending_actions) == tau
    np.testing.assert_array_equal(env.unwrapped.state, state)


def test_delayed_action_wrapper_forwards_nothing_out_of_the_box_over_an_episode():
    """The hole of issue #9: 1e6 queued at t reached the env at t + tau."""
    tau = 2
    env = dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), tau)
    env.reset(seed=0)
    applied = []
    for a in (0.0, 1e6, 5.0, -1e6, 62.0, LIMIT, -LIMIT):
        try:
            applied.append(env.step(np.array([a]))[4]["applied_action"])
        except ds.InvalidInputError:
            pass
    assert all(env.action_space.contains(a) for a in applied)
    assert [float(a[0]) for a in applied] == [0.0, 0.0, 0.0, 5.0, 62.0]
    assert [float(a[0]) for a in env.pending_actions] == [LIMIT, -LIMIT]


@pytest.mark.parametrize("bad", [["1.0"], np.array(["1.0"]), [True], np.array([True]),
                                 [1 + 0j], [None]],
                         ids=["str-list", "str-array", "bool-list", "bool-array", "complex",
                              "none"])
def test_delayed_action_wrapper_refuses_non_numeric_box_actions(bad):
    env = dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), 1)
    env.reset(seed=0)
    with pytest.raises(ds.InvalidInputError, match="action"):
        env.step(bad)


def test_delayed_action_wrapper_box_bounds_and_dtypes_that_are_accepted():
    env = dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), 1)
    env.reset(seed=0)
    for ok in ([LIMIT], np.array([-LIMIT]), np.array([3], dtype=np.int64),
               np.array([1.0], dtype=np.float32), [0.0]):
        env.step(ok)
    raw = _ForwardOnlyWall()
    raw.action_space = spaces.Box(0.5, 1.0, shape=(1,), dtype=np.float32)
    wide = dsg.DelayedActionWrapper(raw, 1, initial_action=np.array([0.5], dtype=np.float32))
    wide.reset(seed=0)
    wide.step(np.array([0.75]))  # a float64 agent on a float32 space: the values decide
    with pytest.raises(ds.InvalidInputError, match="not in the action space"):
        wide.step(np.array([0.25]))


def test_delayed_action_wrapper_step_before_reset_needs_reset():
    for tau in (0, 2):
        env = dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), tau)
        with pytest.raises(ResetNeeded, match="reset"):
            env.step(np.array([0.0]))
        env.reset(seed=0)
        env.step(np.array([0.0]))


# --------------------------------------------------------------------------- ShieldWrapper
@pytest.mark.parametrize("tau", [0, 2])
def test_shield_wrapper_step_before_reset_raises_reset_needed(tau):
    inner = dsg.UnicycleObstacleEnv(**PHYSICAL)
    env = dsg.ShieldWrapper(dsg.DelayedActionWrapper(inner, tau) if tau else inner, delay=tau)
    with pytest.raises(ResetNeeded, match=r"ShieldWrapper\.step.*reset\(\)"):
        env.step(np.array([0.0]))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.0]))
    assert info["certified"]


def test_shield_wrapper_needs_a_new_reset_after_a_failed_one():
    env = dsg.ShieldWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL))
    env.reset(seed=0)
    with pytest.raises(ds.UnsafeInitialStateError):
        env.reset(options={"x0": [0.2, 0.0, 0.0]})
    with pytest.raises(ResetNeeded):
        env.step(np.array([0.0]))


def _forward_only(tau, on_infeasible):
    return dsg.ShieldWrapper(dsg.DelayedActionWrapper(_ForwardOnlyWall(), tau), delay=tau,
                             on_infeasible=on_infeasible)


def test_reset_raises_without_permissive_initial_inputs_by_default():
    env = _forward_only(2, "raise")
    # u(-2) = 0.5 is permissive at 0.8 (<= 0.6), at 0.85 nothing in [0.5, 1] is (<= 0.45)
    with pytest.raises(ds.ShieldInfeasible, match=r"Step 2: initial input u\(-1\)") as info:
        env.reset(options={"x0": 0.8})
    np.testing.assert_allclose(info.value.state, [0.85], rtol=0, atol=1e-15)
    with pytest.raises(ResetNeeded):
        env.step(np.array([0.5]))


def test_reset_under_best_effort_returns_flagged_initial_inputs():
    env = _forward_only(2, "best_effort")
    obs, info = env.reset(options={"x0": 0.8})
    assert info["initial_inputs_certified"] is False and info["certified"] is False
    # the best effort is the input with the largest psi_1 = 0.3 (1 - x) - 0.1 u: u = 0.5
    np.testing.assert_array_equal(info["initial_inputs"], [[0.5], [0.5]])
    np.testing.assert_array_equal(info["initial_inputs_certified_each"], [True, False])
    assert [a.tolist() for a in env.env.pending_actions] == [[0.5], [0.5]]
    np.testing.assert_allclose(obs, [0.9], rtol=0, atol=1e-15)  # x_hat(tau) = 0.8 + 0.1
    np.testing.assert_allclose(info["x_predicted"], [0.9], rtol=0, atol=1e-15)
    # the episode goes on; the shield keeps flagging what it cannot certify
    _, _, _, _, step_info = env.step(np.array([1.0]))
    assert step_info["certified"] is False and step_info["u"].tolist() == [0.5]


@pytest.mark.parametrize("on_infeasible", ["raise", "best_effort"])
def test_reset_with_permissive_initial_inputs_is_certified(on_infeasible):
    env = _forward_only(2, on_infeasible)
    obs, info = env.reset(options={"x0": 0.0})
    assert info["initial_inputs_certified"] is True and info["certified"] is True
    np.testing.assert_array_equal(info["initial_inputs"], [[0.5], [0.5]])
    np.testing.assert_array_equal(info["initial_inputs_certified_each"], [True, True])
    np.testing.assert_allclose(obs, [0.1], rtol=0, atol=1e-15)


def test_reset_without_delay_reports_no_initial_inputs():
    env = dsg.ShieldWrapper(_ForwardOnlyWall(), on_infeasible="best_effort")
    _, info = env.reset(options={"x0": 0.8})
    assert info["initial_inputs_certified"] is True and info["certified"] is True
    assert info["initial_inputs"].shape == (0, 1)
