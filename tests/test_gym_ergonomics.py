"""Gymnasium ergonomics, issue #13: action maps, float32, pickling, prediction, penalties."""

import copy
import functools
import math
import pickle

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
import casadi as ca  # noqa: E402
from gymnasium import spaces  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.wrappers import ClipAction, RescaleAction, TransformAction  # noqa: E402

import delayshield as ds  # noqa: E402
import delayshield.gym as dsg  # noqa: E402
from delayshield.systems import unicycle  # noqa: E402

# the env's turn rate itself in float64 (the default is a normalised float32 Box)
PHYSICAL = {"action_space": "physical", "dtype": np.float64}

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")  # check_env's advice on spaces
LIMIT = math.pi / 0.05
TAU = 2


def steer_at_disc(obs, limit=1.0, dtype=np.float32):
    """Turn towards the centre of the unsafe disc, as a fraction ``limit`` of full scale."""
    bearing = math.atan2(-obs[1], -obs[0])
    error = math.atan2(math.sin(bearing - obs[2]), math.cos(bearing - obs[2]))
    return np.array([np.clip(4.0 * error / LIMIT, -1, 1) * limit], dtype=dtype)


def delayed(dtype=np.float64, **kwargs):
    return dsg.DelayedActionWrapper(
        gym.make(dsg.ENV_ID, action_space="physical", dtype=dtype, **kwargs), TAU)


def rollout(env, policy, steps, seed=0):
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, info)]
    for _ in range(steps):
        obs, reward, _, _, info = env.step(policy(obs))
        out.append((obs, reward, info))
    return out


# --------------------------------------------------------------------------- action maps
def test_affine_action_map():
    m = dsg.AffineActionMap.normalized(-60.0, 20.0)
    assert m.scale == (40.0,) and m.offset == (-20.0,)
    np.testing.assert_array_equal(m.to_input([-1.0]), [-60.0])
    np.testing.assert_array_equal(m.to_input([1.0]), [20.0])
    np.testing.assert_array_equal(m.to_action([0.0]), [0.5])
    inv = m.inverse()
    np.testing.assert_array_equal(inv.to_input([20.0]), [1.0])
    assert m.action_space(-60.0, 20.0) == spaces.Box(-1.0, 1.0, (1,), np.float64)
    two = dsg.AffineActionMap.between([0, 0], [1, 2], [-1, -4], [1, 4])
    np.testing.assert_array_equal(two.to_input([0.5, 2.0]), [0.0, 4.0])
    assert two.size == 2
    assert dsg.AffineActionMap((2.0,)) == dsg.AffineActionMap([2.0], [0.0])  # frozen, typed
    for bad in ({"scale": (0.0,)}, {"scale": (1.0, 2.0), "offset": (0.0, 0.0, 0.0)},
                {"scale": (math.nan,)}, {"scale": "x"}):
        with pytest.raises(ds.InvalidInputError):
            dsg.AffineActionMap(**bad)
    with pytest.raises(ds.InvalidInputError, match="low < high"):
        dsg.AffineActionMap.between(1, 0, -1, 1)
    assert pickle.loads(pickle.dumps(m)) == m


def test_action_map_of_reads_rescale_and_clip_wrappers_bit_for_bit():
    inner = delayed(np.float32)
    env = ClipAction(RescaleAction(inner, np.float32(-1), np.float32(1)))
    amap = dsg.action_map_of(env)
    rng = np.random.default_rng(0)
    for a in rng.uniform(-1, 1, size=(200, 1)).astype(np.float32):
        # exactly the value the stack hands to the delayed env
        expected = env.env.action(env.action(a))
        np.testing.assert_array_equal(amap.to_input(a), expected.astype(float))
        back = np.asarray(amap.to_action(amap.to_input(a)), dtype=np.float32)
        assert abs(float(back[0]) - float(a[0])) <= 1e-6
    assert isinstance(dsg.action_map_of(inner), dsg.IdentityActionMap)
    odd = TransformAction(inner, lambda a: 2 * a, inner.action_space)
    with pytest.raises(ds.InvalidInputError, match="cannot invert"):
        dsg.ShieldWrapper(odd, delay=TAU)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("side", ["outside", "inside"])
def test_rescale_action_on_either_side_passes_check_env_and_certifies_the_applied_input(
        dtype, side):
    if side == "outside":
        env = RescaleAction(dsg.ShieldWrapper(delayed(dtype), delay=TAU), -1.0, 1.0)
        shielded = env.env
    else:
        env = dsg.ShieldWrapper(RescaleAction(delayed(dtype), -1.0, 1.0), delay=TAU)
        shielded = env
    assert env.action_space == spaces.Box(-1.0, 1.0, (1,), dtype)
    check_env(env, skip_render_check=True)
    steps = rollout(env, lambda o: steer_at_disc(o, dtype=dtype), 300)
    infos = [i for _, _, i in steps[1:]]
    assert sum(i["shield_active"] for i in infos) > 100
    assert all(i["cost"] == 0 and i["certified"] and i["psi"] >= 0 for i in infos)
    for t, info in enumerate(infos):
        # psi describes the input sent, in system units, and that input is the one the
        # plant applies tau steps later (bit for bit)
        assert info["psi"] == shielded.shield.psi(info["x_predicted"], info["u"])
        assert shielded.shield.within_bounds(info["u"])
        if t + TAU < len(infos):
            applied = infos[t + TAU]["applied_action"]
            assert applied.dtype == dtype
            np.testing.assert_array_equal(applied.astype(float), info["u"])
    assert infos[-1]["episode_interventions"] == sum(i["shield_active"] for i in infos)


def test_explicit_action_map_for_an_env_with_normalised_actions():
    """A base env whose own actions are in [-1, 1] declares how they map to inputs."""

    class Normalised(dsg.UnicycleObstacleEnv):
        def __init__(self):
            super().__init__(max_turn_rate=30.0)
            self.action_map = dsg.AffineActionMap.normalized(-30.0, 30.0)
            self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float64)

        def input_of(self, action):
            return self.action_map.to_input(action)

    env = dsg.ShieldWrapper(dsg.DelayedActionWrapper(Normalised(), TAU), delay=TAU)
    check_env(env, skip_render_check=True)
    infos = [i for _, _, i in rollout(env, lambda o: steer_at_disc(o, dtype=np.float64), 250)]
    steps = infos[1:]
    assert any(i["shield_active"] for i in steps)
    assert all(i["cost"] == 0 and i["certified"] for i in steps)
    assert all(abs(i["u"][0]) <= 30.0 for i in steps)
    for t in range(len(steps) - TAU):
        np.testing.assert_array_equal(30.0 * steps[t + TAU]["applied_action"], steps[t]["u"])
    # the same map given explicitly
    raw = Normalised()
    amap = raw.action_map
    del raw.action_map
    explicit = dsg.ShieldWrapper(raw, action_map=amap)
    assert explicit.action_map == amap
    with pytest.raises(ds.InvalidInputError, match="ActionMap"):
        dsg.ShieldWrapper(Normalised(), action_map="scale")
    with pytest.raises(ds.InvalidInputError, match="wider than the action space"):
        dsg.ShieldWrapper(Normalised(), action_map=dsg.AffineActionMap.normalized(-20, 20))


# --------------------------------------------------------------------------- the env options
def test_env_input_bound_and_float32_spaces():
    env = dsg.UnicycleObstacleEnv(**PHYSICAL, max_turn_rate=10.0)
    assert env.action_space == spaces.Box(-10.0, 10.0, (1,), np.float64)
    np.testing.assert_array_equal(env.system.upper_bounds, [10.0])
    np.testing.assert_array_equal(
        dsg.UnicycleObstacleEnv(**PHYSICAL, max_turn_rate=10.0, n_actions=3)
                                  .action_inputs[:, 0], [-10.0, 0.0, 10.0])
    f32 = dsg.UnicycleObstacleEnv(action_space="physical", dtype=np.float32)
    assert f32.action_space.dtype == np.float32 and f32.observation_space.dtype == np.float32
    # the bound is the largest float32 inside pi/T, and the model's bound is that value
    assert float(f32.action_space.high[0]) == f32.system.upper_bounds[0] <= LIMIT
    assert f32.max_turn_rate == f32.system.upper_bounds[0]
    check_env(f32)
    obs, info = f32.reset(seed=0)
    assert obs.dtype == np.float32 and info["state"].dtype == np.float64
    np.testing.assert_array_equal(obs, info["state"].astype(np.float32))
    for bad in (0, -1.0, math.inf, True, "fast"):
        with pytest.raises(ds.InvalidInputError, match="max_turn_rate"):
            dsg.UnicycleObstacleEnv(**PHYSICAL, max_turn_rate=bad)
    with pytest.raises(ds.InvalidInputError, match="dtype"):
        dsg.UnicycleObstacleEnv(action_space="physical", dtype=np.int32)
    assert gym.make(dsg.ENV_ID, **PHYSICAL, max_turn_rate=5.0).action_space.high[0] == 5.0


def test_a_lower_turn_rate_bound_is_shielded_within_it():
    env = dsg.ShieldWrapper(delayed(max_turn_rate=20.0), delay=TAU, on_infeasible="best_effort")
    infos = [i for _, _, i in rollout(env, lambda o: steer_at_disc(o, 20.0, np.float64), 300)]
    assert all(abs(i["u"][0]) <= 20.0 for i in infos[1:])
    assert all(i["cost"] == 0 for i in infos[1:] if i["certified"])


def test_float32_shielded_stack_sends_certified_float32_inputs():
    """Certification is in float64: the float32 action sent is what is certified."""
    env = dsg.ShieldWrapper(RescaleAction(delayed(np.float32), np.float32(-1), np.float32(1)),
                            delay=TAU)
    infos = [i for _, _, i in rollout(env, steer_at_disc, 400, seed=3)[1:]]
    active = [i for i in infos if i["shield_active"]]
    assert len(active) > 100
    for i in infos:
        assert i["certified"] and i["psi"] >= 0 and i["cost"] == 0
        # the float64 value of a float32 action, through the wrapper's float32 arithmetic
        assert env.shield.psi(i["x_predicted"], i["u"]) == i["psi"]
    # the shield acted at the exact state, not at the float32 observation
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float64 and info["state"].dtype == np.float64
    np.testing.assert_array_equal(obs, env.predictor.predict(info["state"]))


# --------------------------------------------------------------------------- pickling
def _assert_same_steps(a, b):
    for (oa, ra, ia), (ob, rb, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb
        assert ia.keys() == ib.keys()
        for key in ia:
            np.testing.assert_array_equal(ia[key], ib[key], err_msg=key)


def _shield_stack(backend="auto", penalty=None):
    return dsg.ShieldWrapper(delayed(), delay=TAU, backend=backend, penalty=penalty)


def _policy(obs):
    return steer_at_disc(obs, LIMIT, np.float64)


@pytest.mark.parametrize("backend", ["python", "auto"])
@pytest.mark.parametrize("clone", ["pickle", "deepcopy"])
def test_pickled_stack_steps_identically_mid_episode(backend, clone):
    env = _shield_stack(backend, dsg.InterventionPenalty(0.1))
    obs, _ = env.reset(seed=7)
    for _ in range(40):  # mid-episode, with the shield acting, into the pending queue
        obs, *_ = env.step(_policy(obs))
    twin = pickle.loads(pickle.dumps(env)) if clone == "pickle" else copy.deepcopy(env)
    assert twin.backend == env.backend
    assert twin.shield is not env.shield and twin.unwrapped is not env.unwrapped
    np.testing.assert_array_equal(twin.unwrapped.state, env.unwrapped.state)
    np.testing.assert_array_equal(twin.predictor.buffer, env.predictor.buffer)
    if env.backend == "compiled":  # loaded again through the verified cache, same library
        assert twin.compiled_filter.library_path == env.compiled_filter.library_path
    runs = []
    for e in (env, twin):
        o, steps = obs, []
        for _ in range(50):
            o, r, _, _, info = e.step(_policy(o))
            steps.append((o, r, info))
        runs.append(steps)
    _assert_same_steps(*runs)
    assert sum(i["shield_active"] for _, _, i in runs[0]) >= 3  # the comparison covers them
    # and after a reset with the same seed
    _assert_same_steps(rollout(env, _policy, 50, seed=11), rollout(twin, _policy, 50, seed=11))


def test_core_classes_pickle_with_their_symbols(unicycle_barrier):
    system = unicycle.make_system(max_turn_rate=30.0)
    barrier = unicycle.make_barrier(system)
    restored = pickle.loads(pickle.dumps(barrier))
    s2 = restored.system
    assert s2._user_f is None and system._user_f is not None  # user functions are dropped
    assert (s2.n_x, s2.n_u, s2.name) == (3, 1, system.name)
    np.testing.assert_array_equal(s2.upper_bounds, [30.0])
    x, u = np.array([-1.3, 0.2, 0.1]), np.array([3.0])
    np.testing.assert_array_equal(s2.step(x, u), system.step(x, u))
    np.testing.assert_array_equal(s2.linearize(x, u)[0], system.linearize(x, u)[0])
    assert restored.psi(2, x, u) == barrier.psi(2, x, u)
    assert restored.relative_degree == 2
    # the expressions are written in the restored system's own symbols
    for expr in (restored.psi_exprs[2], s2.next_state_expr):
        assert ca.depends_on(expr, s2.u_sym)
    fn = ca.Function("f", [s2.x_sym, s2.u_sym], [restored.psi_exprs[2]])
    assert float(fn(x, u)) == barrier.psi(2, x, u)
    lower = ca.substitute(restored.psi_exprs[1], s2.u_sym, ca.DM.zeros(1))
    assert not ca.depends_on(lower, s2.u_sym)
    # deep copies too; derived objects built on the copy work
    clone = copy.deepcopy(barrier)
    assert ds.Shield(clone).filter(x, [0.0]).u == ds.Shield(barrier).filter(x, [0.0]).u
    shield = ds.Shield(barrier, margin=0.01, on_infeasible="best_effort")
    shield2 = pickle.loads(pickle.dumps(shield))
    assert shield2.settings == shield.settings and shield2.margin == 0.01
    assert shield2.filter(x, [60.0]).u == shield.filter(x, [60.0]).u
    predictor = ds.Predictor(system, 2)
    predictor.reset([[1.0], [2.0]])
    p2 = pickle.loads(pickle.dumps(predictor))
    np.testing.assert_array_equal(p2.predict(x), predictor.predict(x))
    aug = ds.augment(system, 2)
    a2 = pickle.loads(pickle.dumps(aug))
    z = np.concatenate([x, [1.0, 2.0]])
    np.testing.assert_array_equal(a2.step(z, u), aug.step(z, u))
    assert a2.tau == 2 and a2.base.n_x == 3


def _make_shielded_env():
    return dsg.ShieldWrapper(dsg.DelayedActionWrapper(gym.make(dsg.ENV_ID, **PHYSICAL), TAU),
                             delay=TAU)


def test_async_vector_env_with_spawned_workers_matches_the_sync_one():
    fns = [functools.partial(_make_shielded_env)] * 2
    sync = gym.vector.SyncVectorEnv(fns)
    spawned = gym.vector.AsyncVectorEnv(fns, context="spawn")
    try:
        obs_a, _ = sync.reset(seed=[1, 2])
        obs_b, _ = spawned.reset(seed=[1, 2])
        np.testing.assert_array_equal(obs_a, obs_b)
        for _ in range(20):
            actions = np.stack([_policy(o) for o in obs_a])
            obs_a, ra, _, _, ia = sync.step(actions)
            obs_b, rb, _, _, ib = spawned.step(actions)
            np.testing.assert_array_equal(obs_a, obs_b)
            np.testing.assert_array_equal(ra, rb)
            np.testing.assert_array_equal(ia["u"], ib["u"])
    finally:
        spawned.close()
        sync.close()


# --------------------------------------------------------------------------- prediction only
def test_prediction_wrapper_gives_the_shield_wrappers_observation():
    def far(obs):
        return np.array([0.0])  # drives along y = y0: never near the disc from y0 = 1.5

    options = {"x0": [-5.5, 1.5, 0.0]}
    shielded = dsg.ShieldWrapper(delayed(), delay=TAU)
    predicted = dsg.PredictionWrapper(delayed())
    assert predicted.delay == TAU and predicted.observation_space == shielded.observation_space
    check_env(predicted, skip_render_check=True)
    a, ia = shielded.reset(options=options)
    b, ib = predicted.reset(options=options)
    np.testing.assert_array_equal(a, b)
    for _ in range(60):
        a, _, _, _, ia = shielded.step(far(a))
        b, _, _, _, ib = predicted.step(far(b))
        assert not ia["shield_active"]
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(ib["x_predicted"], b)


def test_prediction_wrapper_predicts_the_true_state_tau_steps_ahead():
    env = dsg.PredictionWrapper(RescaleAction(delayed(np.float32), np.float32(-1), np.float32(1)))
    observations = [env.reset(seed=4)[0]]
    states = [env.unwrapped.state.copy()]
    for _ in range(80):
        obs, *_ = env.step(steer_at_disc(observations[-1]))
        observations.append(obs)
        states.append(env.unwrapped.state.copy())
    for t in range(len(observations) - TAU):
        np.testing.assert_allclose(observations[t], states[t + TAU], rtol=0, atol=1e-12)
    with pytest.raises(ds.InvalidInputError, match="DelayedActionWrapper"):
        dsg.PredictionWrapper(dsg.UnicycleObstacleEnv(**PHYSICAL), delay=1)


# --------------------------------------------------------------------------- penalty, counts
@pytest.mark.parametrize("kind", ["indicator", "distance"])
def test_intervention_penalty_and_episode_counts(kind):
    plain, penalised = _shield_stack(), _shield_stack(penalty=dsg.InterventionPenalty(0.25, kind))
    a = rollout(plain, _policy, 150, seed=2)
    b = rollout(penalised, _policy, 150, seed=2)
    count = 0
    for (oa, ra, ia), (ob, rb, ib) in zip(a[1:], b[1:], strict=True):
        np.testing.assert_array_equal(oa, ob)
        expected = 0.25 * (float(ia["shield_active"]) if kind == "indicator"
                           else float(np.linalg.norm(ia["u"] - ia["u_H"])))
        assert ib["intervention_penalty"] == expected
        assert rb == ra - expected
        count += ia["shield_active"]
        assert ib["episode_interventions"] == count and ib["episode_violations"] == 0
    assert count > 20 and "intervention_penalty" not in a[1][2]
    _, info = penalised.reset(seed=2)
    assert info["episode_interventions"] == 0 and info["episode_violations"] == 0
    for bad in ({"weight": -1.0}, {"weight": math.nan}, {"weight": 1.0, "kind": "l1"}):
        with pytest.raises(ds.InvalidInputError):
            dsg.InterventionPenalty(**bad)
    with pytest.raises(ds.InvalidInputError, match="InterventionPenalty"):
        dsg.ShieldWrapper(delayed(), delay=TAU, penalty=0.1)


def test_unshielded_violations_are_counted_like_trajectory():
    env = dsg.PredictionWrapper(delayed())
    steps = rollout(env, _policy, 200, seed=0)
    infos = [i for _, _, i in steps[1:]]
    expected = np.cumsum([i["h"] < -1e-9 for i in infos])
    assert expected[-1] > 10  # it drives into the disc
    assert [i["episode_violations"] for i in infos] == expected.tolist()
    assert env.reset(seed=0)[1]["episode_violations"] == 0
