"""Gymnasium integration: the registered env, DelayedActionWrapper, ShieldWrapper."""

import math

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
from gymnasium import spaces  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import delayshield as ds  # noqa: E402
import delayshield.gym as dsg  # noqa: E402
from delayshield.systems import unicycle  # noqa: E402

# the env's turn rate itself in float64 (the default is a normalised float32 Box)
PHYSICAL = {"action_space": "physical", "dtype": np.float64}

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")  # check_env's advice on spaces


def kamikaze(obs):
    """Steer straight at the centre of the unsafe disc."""
    bearing = math.atan2(-obs[1], -obs[0])
    error = math.atan2(math.sin(bearing - obs[2]), math.cos(bearing - obs[2]))
    return np.array([np.clip(4.0 * error, -math.pi / 0.05, math.pi / 0.05)])


def run(env, policy, seed=0, steps=None):
    obs, info = env.reset(seed=seed)
    infos, observations = [info], [obs]
    done, t = False, 0
    while not done and (steps is None or t < steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        infos.append(info)
        observations.append(obs)
        done = terminated or truncated
        t += 1
    return observations, infos


# --------------------------------------------------------------------------- the env
def test_registered_env_and_attributes():
    env = gym.make(dsg.ENV_ID, **PHYSICAL)
    assert env.spec.max_episode_steps == 400
    raw = env.unwrapped
    assert isinstance(raw, dsg.UnicycleObstacleEnv)
    assert isinstance(raw.system, ds.DiscreteSystem) and isinstance(raw.barrier, ds.HighOrderCBF)
    assert raw.barrier.relative_degree == 2
    assert env.action_space.high[0] == pytest.approx(math.pi / 0.05)
    np.testing.assert_allclose(raw.system.upper_bounds, [math.pi / 0.05])
    check_env(raw)
    # the "module:id" form imports delayshield.gym itself
    assert gym.make("delayshield.gym:delayshield/UnicycleObstacle-v0").unwrapped.T == 0.05


def test_env_dynamics_are_eq22_with_reward_h_and_cost():
    env = dsg.UnicycleObstacleEnv(**PHYSICAL)
    paper = unicycle.make_system()
    obs, info = env.reset(options={"x0": [0.5, 0.3, 0.0]})
    assert info == {"h": pytest.approx(0.25 + 0.09 - 1.0), "cost": 1.0}
    obs2, reward, terminated, truncated, info2 = env.step(np.array([2.0]))
    np.testing.assert_array_equal(obs2, paper.step(obs, [2.0]))
    assert reward == pytest.approx(1.0 - abs(obs2[1]))
    assert info2["h"] == pytest.approx(obs2[0] ** 2 + obs2[1] ** 2 - 1.0)
    assert info2["cost"] == 1.0 and not terminated and not truncated
    env.reset(options={"x0": [-5.0, 0.0, 0.0]})
    _, reward, *_ = env.step(np.array([0.0]))
    assert reward == 1.0  # on the x-axis
    env.reset(options={"x0": [-5.0, 3.0, 0.0]})
    _, reward, _, _, info = env.step(np.array([0.0]))
    assert reward == 0.0 and info["cost"] == 0.0


def test_env_reset_is_seeded_and_near_the_paper_start():
    env = dsg.UnicycleObstacleEnv(**PHYSICAL)
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    np.testing.assert_array_equal(a, b)
    assert a[0] == -5.5 and -0.8 <= a[1] <= 0.8 and abs(a[2]) <= 0.2
    assert not np.array_equal(a, env.reset(seed=4)[0])


def test_discrete_env_and_render():
    env = dsg.UnicycleObstacleEnv(**PHYSICAL, n_actions=9, render_mode="rgb_array")
    assert env.action_space == spaces.Discrete(9)
    np.testing.assert_allclose(env.action_inputs[:, 0], np.linspace(-62.83185307, 62.83185307, 9))
    assert env.action_inputs[4, 0] == 0.0
    check_env(env)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (240, 320, 3) and frame.std() > 0
    with pytest.raises(ds.InvalidInputError):
        env.step(9)
    with pytest.raises(ds.InvalidInputError):
        dsg.UnicycleObstacleEnv(**PHYSICAL, n_actions=1)


# --------------------------------------------------------------------------- delayed actions
@pytest.mark.parametrize("tau", [0, 1, 3])
def test_delayed_action_wrapper_applies_actions_tau_steps_late(tau):
    env = dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), tau,
                                   initial_action=np.array([1.5]))
    check_env(env)
    env.reset(seed=0)
    sent = [np.array([float(k)]) for k in range(10)]
    applied = [env.step(a)[4]["applied_action"] for a in sent]
    expected = [np.array([1.5])] * tau + sent[: 10 - tau]
    for got, want in zip(applied, expected, strict=True):
        np.testing.assert_array_equal(got, want)
    assert len(env.pending_actions) == tau


def test_delayed_action_wrapper_matches_the_delayed_plant():
    """Plant x(t+1) = f(x(t), u(t - tau)) with the initial inputs applied first."""
    tau = 2
    env = dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), tau)
    x, _ = env.reset(options={"x0": unicycle.X0})
    inputs = [np.array([0.0])] * tau + [np.array([v]) for v in (3.0, -2.0, 5.0, 0.5)]
    system = unicycle.make_system()
    for k in range(4):
        obs, *_ = env.step(inputs[k + tau])
        x = system.step(x, inputs[k])
        np.testing.assert_array_equal(obs, x)


def test_delayed_action_wrapper_validation():
    base = dsg.UnicycleObstacleEnv(**PHYSICAL)
    for bad in (-1, 1.5, True):
        with pytest.raises(ds.InvalidInputError, match="tau"):
            dsg.DelayedActionWrapper(base, bad)
    with pytest.raises(ds.InvalidInputError, match="initial_action"):
        dsg.DelayedActionWrapper(base, 1, initial_action=np.array([1e6]))
    env = dsg.DelayedActionWrapper(base, 2)
    env.reset(seed=0)
    with pytest.raises(ds.InvalidInputError, match="2 pending"):
        env.set_pending_actions([np.array([0.0])])


# --------------------------------------------------------------------------- shield wrapper
@pytest.mark.parametrize("tau", [0, 1, 2])
def test_shield_wrapper_keeps_a_kamikaze_agent_safe(tau):
    def make(shielded):
        env = gym.make(dsg.ENV_ID, **PHYSICAL)
        if tau:
            env = dsg.DelayedActionWrapper(env, tau)
        return dsg.ShieldWrapper(env, delay=tau) if shielded else env

    _, unshielded = run(make(False), kamikaze)
    assert sum(i["cost"] for i in unshielded) > 10  # it drives into the disc
    env = make(True)
    check_env(env, skip_render_check=True)
    _, infos = run(env, kamikaze)
    steps = infos[1:]
    assert len(steps) == 400
    assert all(i["cost"] == 0.0 and i["h"] >= 0 for i in steps)
    assert all(i["certified"] and i["feasible"] and i["psi"] >= 0 for i in steps)
    assert sum(i["shield_active"] for i in steps) > 20
    active = next(i for i in steps if i["shield_active"])
    assert not np.array_equal(active["u_H"], active["u"])
    np.testing.assert_array_equal(active["psi_values"], [active["psi"]])
    if tau:
        # the input sent at t is the one the plant applies at t + tau
        for t in range(len(steps) - tau):
            np.testing.assert_array_equal(steps[t]["u"], steps[t + tau]["applied_action"])


def test_agent_observes_the_predicted_state():
    tau = 2
    env = dsg.ShieldWrapper(dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), tau),
                            delay=tau)
    observations, _ = run(env, kamikaze, steps=150)
    raw = env.unwrapped
    states = [observations[0]]
    env.reset(seed=0)
    for obs in observations[:-1]:
        env.step(kamikaze(obs))
        states.append(raw.state.copy())
    # xhat(t + tau) seen at t equals the true state at t + tau (exact model)
    for t in range(len(observations) - tau):
        np.testing.assert_allclose(observations[t], states[t + tau], rtol=0, atol=1e-12)


def test_shield_wrapper_reproduces_the_safe_controller():
    """The wrapper with the paper's H as agent is the paper's compensated controller."""
    tau = 1
    raw = dsg.UnicycleObstacleEnv(**PHYSICAL)
    env = dsg.ShieldWrapper(
        dsg.DelayedActionWrapper(raw, tau, initial_action=unicycle.nominal(unicycle.X0)),
        delay=tau)
    obs, _ = env.reset(options={"x0": unicycle.X0})
    wrapper_states = [raw.state.copy()]
    for _ in range(300):
        obs, *_ = env.step(unicycle.nominal(obs))
        wrapper_states.append(raw.state.copy())
    controller = ds.SafeController(raw.system, raw.barrier, unicycle.nominal, delay=tau,
                                   backend="python")
    reference = ds.simulate(raw.system, controller, x0=unicycle.X0, steps=300, delay=tau)
    np.testing.assert_allclose(np.array(wrapper_states), reference.states, rtol=0, atol=1e-12)
    assert reference.shield_active.sum() > 20  # the comparison covers shield-active steps


def test_discrete_shield_wrapper_is_safe():
    tau = 2
    raw = dsg.UnicycleObstacleEnv(**PHYSICAL, n_actions=15)
    env = dsg.ShieldWrapper(dsg.DelayedActionWrapper(raw, tau, initial_action=7), delay=tau)
    check_env(env, skip_render_check=True)
    inputs = raw.action_inputs[:, 0]

    def nearest_index(obs):
        return int(np.argmin(np.abs(inputs - kamikaze(obs)[0])))

    _, infos = run(env, nearest_index, steps=400)
    steps = infos[1:]
    assert all(i["cost"] == 0.0 and i["certified"] for i in steps)
    assert any(i["shield_active"] for i in steps)
    for i in steps:
        assert isinstance(i["action"], (int, np.integer))
        np.testing.assert_array_equal(i["u"], raw.action_inputs[i["action"]])


def test_shield_wrapper_configuration_errors():
    base = dsg.UnicycleObstacleEnv(**PHYSICAL)
    with pytest.raises(ds.InvalidInputError, match="DelayedActionWrapper"):
        dsg.ShieldWrapper(base, delay=1)
    # a delay the env declares must be the one compensated, 0 included
    for env_tau, tau in ((1, 2), (2, 0), (0, 1)):
        with pytest.raises(ds.InvalidInputError, match="steps late"):
            dsg.ShieldWrapper(dsg.DelayedActionWrapper(base, env_tau), delay=tau)
    unbounded = unicycle.make_system()
    with pytest.raises(ds.InvalidInputError, match="wider than the action space"):
        dsg.ShieldWrapper(base, unicycle.make_barrier(unbounded), system=unbounded)
    # the shield projects inside its barrier's system's bounds: those must match the model
    with pytest.raises(ds.InvalidInputError, match=r"another model.*input bounds"):
        dsg.ShieldWrapper(base, unicycle.make_barrier(unbounded))
    # issue 18: same dimensions and bounds, another sampling period: refused too
    slow = unicycle.make_system(T=0.1, max_turn_rate=base.max_turn_rate)
    with pytest.raises(ds.InvalidInputError, match=r"another model.*different f"):
        dsg.ShieldWrapper(base, unicycle.make_barrier(slow))
    with pytest.raises(ds.InvalidInputError, match="another model"):
        dsg.ShieldWrapper(base, shield=ds.Shield(unicycle.make_barrier(slow)))
    with pytest.raises(ds.InvalidInputError, match="finite action set needs a Discrete"):
        dsg.ShieldWrapper(base, shield=ds.Shield(base.barrier, actions=[0.0, 1.0]))
    five = dsg.UnicycleObstacleEnv(**PHYSICAL, n_actions=5)
    with pytest.raises(ds.InvalidInputError, match="actions=action_inputs"):
        dsg.ShieldWrapper(five, shield=ds.Shield(five.barrier, actions=[0.0, 1.0, 2.0]))
    with pytest.raises(ds.InvalidInputError, match=r"shape \(5, 1\)"):
        dsg.ShieldWrapper(five, action_inputs=[0.0, 1.0])
    with pytest.raises(ds.InvalidInputError, match="T must be"):
        dsg.UnicycleObstacleEnv(**PHYSICAL, T=0)
    discrete = dsg.UnicycleObstacleEnv(**PHYSICAL, n_actions=5)
    discrete.action_inputs = None
    with pytest.raises(ds.InvalidInputError, match="action_inputs"):
        dsg.ShieldWrapper(discrete)
    env = dsg.ShieldWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL))
    with pytest.raises(ds.UnsafeInitialStateError):
        env.reset(options={"x0": [0.2, 0.0, 0.0]})


class _Float32Wall(gym.Env):
    """x(t+1) = x(t) + 0.1 u, wall at x = 1, float32 actions in [-1, 1]."""

    def __init__(self):
        self.system = ds.DiscreteSystem(lambda x, u: [x[0] + 0.1 * u[0]], 1, 1,
                                        input_bounds=(-1.0, 1.0))
        self.barrier = ds.HighOrderCBF(self.system, lambda x: 1.0 - x[0], alphas=[0.3])
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float64)
        self.x = np.zeros(1)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([(options or {}).get("x0", 0.0)])
        return self.x.copy(), {}

    def step(self, action):
        self.x = self.system.step(self.x, np.asarray(action, dtype=float))
        return self.x.copy(), 0.0, False, False, {"h": 1.0 - self.x[0]}


def test_float32_actions_are_recertified_after_rounding():
    env = dsg.ShieldWrapper(_Float32Wall())
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    for _ in range(60):
        obs, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))
        assert info["u"].dtype == np.float64
        # the float32 value actually sent keeps psi_1 = 0.1 u - 0.3 (x - 1)... >= 0
        assert env.shield.psi(info["x_predicted"], info["u"]) >= 0
        assert info["h"] >= 0
    assert obs[0] > 0.99  # it approaches the wall without crossing it


def test_float32_permissive_candidate_that_rounds_out_is_moved_inside():
    """A permissive float64 u_H whose float32 value is not permissive is nudged, not refused."""
    env = dsg.ShieldWrapper(_Float32Wall())
    env.reset(seed=0, options={"x0": 0.8})
    # psi_1 = 0.3 (1 - x) - 0.1 u: K(0.8) = {u <= 0.6}. Find a float64 u_H just inside
    # whose float32 value is outside.
    x = np.array([0.8])
    boundary = 3 * (1 - x[0])
    u_h = None
    for k in range(400):
        u = np.nextafter(boundary, -np.inf) - k * 1e-15
        if env.shield.psi(x, [u]) >= 0 and env.shield.psi(x, [float(np.float32(u))]) < 0:
            u_h = u
            break
    assert u_h is not None
    _, _, _, _, info = env.step(np.array([u_h]))
    assert info["certified"] and info["psi"] >= 0
    assert info["u"][0] == float(np.float32(info["u"][0])) and info["u"][0] < u_h
    assert info["psi"] == env.shield.psi(x, info["u"])  # psi describes the input sent


def test_float32_space_with_the_models_own_limits_is_accepted():
    raw = dsg.UnicycleObstacleEnv(**PHYSICAL)
    limit = math.pi / 0.05
    raw.action_space = spaces.Box(-limit, limit, shape=(1,), dtype=np.float32)
    env = dsg.ShieldWrapper(raw)
    _, infos = run(env, lambda obs: kamikaze(obs).astype(np.float32), steps=300)
    assert all(i["certified"] and i["cost"] == 0 for i in infos[1:])
    assert all(i["psi"] == env.shield.psi(i["x_predicted"], i["u"]) for i in infos[1:])


class _ShiftedDiscreteWall(gym.Env):
    """Discrete(3, start=-1): actions -1, 0, 1 mean u = -1, 0, 1."""

    def __init__(self):
        self.system = ds.DiscreteSystem(lambda x, u: [x[0] + 0.1 * u[0]], 1, 1,
                                        input_bounds=(-1, 1))
        self.barrier = ds.HighOrderCBF(self.system, lambda x: 1.0 - x[0], alphas=[0.3])
        self.action_space = spaces.Discrete(3, start=-1)
        self.action_inputs = np.array([[-1.0], [0.0], [1.0]])
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.zeros(1)
        return self.x.copy(), {}

    def step(self, a):
        assert self.action_space.contains(a), a
        self.x = self.system.step(self.x, self.action_inputs[int(a) + 1])
        return self.x.copy(), 0.0, False, False, {}


@pytest.mark.parametrize("tau", [0, 2])
def test_discrete_space_with_start_and_zero_d_array_actions(tau):
    inner = _ShiftedDiscreteWall() if tau == 0 else dsg.DelayedActionWrapper(
        _ShiftedDiscreteWall(), tau, initial_action=0)
    env = dsg.ShieldWrapper(inner, delay=tau)
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    for t in range(40):
        action = np.array(1) if t % 2 else 1  # SB3's predict returns 0-d arrays
        _, _, _, _, info = env.step(action)
        assert info["certified"] and info["action"] in (-1, 0, 1)
    assert env.unwrapped.x[0] <= 1.0
    # full speed ahead is refused near the wall: the shield picks u = 0 (index 0)
    assert info["shield_active"] and info["action"] == 0 and info["u"].tolist() == [0.0]
    raw = dsg.UnicycleObstacleEnv(**PHYSICAL, n_actions=5)
    raw.reset(seed=0)
    raw.step(np.array(2))


def test_delayed_action_wrapper_refuses_bad_actions_when_queued():
    env = dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), 3)
    env.reset(seed=0)
    for bad in (np.array([np.nan]), "left", np.zeros(2)):
        with pytest.raises(ds.InvalidInputError, match="action"):
            env.step(bad)
    discrete = dsg.DelayedActionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL, n_actions=3), 1)
    discrete.reset(seed=0)
    with pytest.raises(ds.InvalidInputError, match="not in the action space"):
        discrete.step(7)


def test_compiled_and_python_shield_wrappers_agree():
    pytest.importorskip("delayshield.native")
    if ds.native.find_compiler() is None:
        pytest.skip("no C compiler")
    runs = {}
    for backend in ("compiled", "python"):
        env = dsg.ShieldWrapper(dsg.DelayedActionWrapper(gym.make(dsg.ENV_ID, **PHYSICAL), 2),
                                delay=2,
                                backend=backend)
        assert env.backend == backend
        observations, infos = run(env, kamikaze, seed=5)
        runs[backend] = (np.array(observations), [i.get("u") for i in infos[1:]])
    np.testing.assert_allclose(runs["compiled"][0], runs["python"][0], rtol=0, atol=1e-12)


def test_vector_env_of_shielded_delayed_envs():
    tau = 2
    envs = gym.make_vec(dsg.ENV_ID, num_envs=3, vectorization_mode="sync", wrappers=[
        lambda e: dsg.ShieldWrapper(dsg.DelayedActionWrapper(e, tau), delay=tau)])
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (3, 3)
    active = np.zeros(3, dtype=int)
    for _ in range(150):
        actions = np.array([kamikaze(o) for o in obs])
        obs, _, _, _, info = envs.step(actions)
        assert info["certified"].all() and (info["cost"] == 0).all()
        active += info["shield_active"]
    assert (active > 10).all()
    envs.close()


def test_default_action_space_is_normalised_float32_and_the_shield_certifies_the_turn_rate():
    """Issue 22: the shipped env's default is Box(-1, 1, float32) (SB3 warns about +-62.8
    float64); the action maps to max_turn_rate * action, and ShieldWrapper reads the map."""
    env = gym.make(dsg.ENV_ID)
    raw = env.unwrapped
    assert env.action_space == spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_space.dtype == np.float32
    assert raw.input_of(np.float32(0.5)).tolist() == [0.5 * math.pi / 0.05]
    assert raw.system.upper_bounds[0] == math.pi / 0.05     # the physical bound, unchanged
    shielded = dsg.ShieldWrapper(dsg.DelayedActionWrapper(env, 1), delay=1)
    _, info = shielded.reset(seed=0, options={"x0": [-1.3, 0.0, 0.0]})
    for _ in range(20):                                     # straight into the disc
        _, _, _, _, info = shielded.step(np.zeros(1, dtype=np.float32))
        assert info["certified"] and info["h"] >= 0.0
        assert info["u"].shape == (1,) and abs(info["u"][0]) <= math.pi / 0.05
    with pytest.raises(ds.InvalidInputError, match="action_space must be"):
        dsg.UnicycleObstacleEnv(action_space="raw")


class _RandomStartWall(gym.Env):
    """x(t+1) = x(t) + 0.1 u, wall at x = 1 (h = 1 - x, alpha 0.3), starts uniform in
    [0, 1.6]: more than a third of the starts are outside the safe set."""

    def __init__(self):
        self.system = ds.DiscreteSystem(lambda x, u: [x[0] + 0.1 * u[0]], 1, 1,
                                        input_bounds=(-1.0, 1.0))
        self.barrier = ds.HighOrderCBF(self.system, lambda x: 1.0 - x[0], alphas=[0.3])
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(1,), dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([self.np_random.uniform(0.0, 1.6)])
        return self.x.copy(), {}

    def step(self, action):
        self.x = self.system.step(self.x, np.asarray(action, dtype=float))
        return self.x.copy(), 0.0, False, False, {}


def _unsafe_seed():
    env = _RandomStartWall()
    return next(s for s in range(100) if env.reset(seed=s)[0][0] > 1.0)


def test_an_unsafe_start_raises_recovers_or_is_resampled():
    """A vectorised training run must not die on a random unsafe start: "recover" shields
    from it (h(t+1) >= (1 - a) h(t), geometric return, flagged until h >= 0),
    "resample" draws another start; "raise" (the default) refuses it."""
    seed = _unsafe_seed()
    with pytest.raises(ds.UnsafeInitialStateError):
        dsg.ShieldWrapper(_RandomStartWall()).reset(seed=seed)
    env = dsg.ShieldWrapper(_RandomStartWall(), on_unsafe_start="recover")
    obs, info = env.reset(seed=seed)
    h = [1.0 - obs[0]]
    assert h[0] < 0 and info["recovering"] and env.recovering
    flags = []
    for _ in range(80):
        obs, _, _, _, info = env.step(np.array([1.0]))     # the agent pushes into the wall
        h.append(1.0 - obs[0])
        flags.append(info["recovering"])
        assert info["certified"]
    t = np.arange(len(h))
    assert np.all(np.array(h) >= 0.7**t * h[0] - 1e-12)
    back = flags.index(False)
    assert all(flags[:back]) and not any(flags[back:]) and min(h[back + 1:]) >= -1e-9
    env = dsg.ShieldWrapper(_RandomStartWall(), on_unsafe_start="resample")
    obs, info = env.reset(seed=seed)
    assert obs[0] <= 1.0 and info["resamples"] >= 1 and not info["recovering"]
    again, info2 = dsg.ShieldWrapper(_RandomStartWall(), on_unsafe_start="resample").reset(
        seed=seed)
    assert again[0] == obs[0] and info2["resamples"] == info["resamples"]  # reproducible
    with pytest.raises(ds.InvalidInputError, match="on_unsafe_start"):
        dsg.ShieldWrapper(_RandomStartWall(), on_unsafe_start="ignore")


def test_a_robust_margin_in_the_wrapper_checks_its_region():
    """With Shield(margin=RobustMargin) the wrapper flags info["outside_region"] once the
    state, its prediction or the input leaves the margin's region (x <= 0.5 here), warning
    once per episode, as SafeController does; starts are judged against C_hat(c), which
    for r = 1 is C_hat itself (c_0 = 0)."""
    from delayshield.robust import robust_margin

    env = _RandomStartWall()
    m = robust_margin(env.system, env.barrier, 0.01, 0, ([-1.0], [0.5]))
    short = dsg.ShieldWrapper(_RandomStartWall(), shield=ds.Shield(env.barrier, margin=m),
                              on_unsafe_start="resample")
    obs, info = short.reset(seed=_unsafe_seed())
    assert obs[0] <= 1.0 and info["resamples"] >= 1 and m.in_tightened_set(obs)
    low = next(s for s in range(100) if _RandomStartWall().reset(seed=s)[0][0] < 0.4)
    obs, info = short.reset(seed=low)
    flags = []
    with pytest.warns(ds.OutsideRegionWarning, match="no robust guarantee") as caught:
        for _ in range(60):
            obs, _, _, _, info = short.step(np.array([1.0]))  # pushes towards the wall
            flags.append(info["outside_region"])
            assert info["certified"] and obs[0] <= 1.0
            assert not info["model_error_exceeded"]  # the env is the model: d = 0
    assert len([w for w in caught if w.category is ds.OutsideRegionWarning]) == 1
    first = flags.index(True)
    assert 0 < first and all(flags[first:])
