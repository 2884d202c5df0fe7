"""delayshield.gym.vector: N shielded envs, one batched filter call per step."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

import delayshield as ds
import delayshield.gym as dsg
from delayshield.gym.vector import filter_batch
from delayshield.systems import moving_obstacles

N = 6


def _kamikaze(obs):
    """Steer at the disc's centre (normalised action): every env would hit it."""
    heading = np.arctan2(-obs[:, 1], -obs[:, 0])
    err = np.angle(np.exp(1j * (heading - obs[:, 2])))
    return np.clip(err / np.pi, -1, 1).astype(np.float32).reshape(-1, 1)


@pytest.mark.parametrize("backend", ["python", "auto"])
def test_vector_wrapper_makes_one_call_per_step_and_matches_the_single_env_shield(backend):
    """Every row is what ShieldWrapper sends for the same state and action, and no env
    enters the disc; one filter_batch call per step."""
    envs = dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=N), backend=backend)
    single = [dsg.ShieldWrapper(gym.make(dsg.ENV_ID), backend=backend) for _ in range(N)]
    start = {"x0": [-1.6, 0.1, 0.0]}
    obs, infos = envs.reset(seed=3, options=start)
    for k, env in enumerate(single):
        o, _ = env.reset(seed=3 + k, options=start)
        np.testing.assert_array_equal(o, obs[k])
    rng = np.random.default_rng(1)
    active = 0
    for t in range(30):
        noise = rng.uniform(-0.3, 0.3, (N, 1)).astype(np.float32)
        actions = np.clip(_kamikaze(obs) + noise, -1, 1)
        obs, _, _, _, infos = envs.step(actions)
        assert envs.shield_calls == t + 1
        assert infos["certified"].all() and (infos["psi"] >= 0).all()
        for k, env in enumerate(single):
            o, _, _, _, info = env.step(actions[k])
            np.testing.assert_array_equal(o, obs[k])
            np.testing.assert_array_equal(info["u"], infos["u"][k])
        h = np.asarray(infos["h"])
        assert (h >= 0).all()
        active += int(infos["shield_active"].sum())
    assert active > 50 and envs.backend in ("python", "compiled")


def test_the_native_batch_prediction_is_ds_predict_state_row_by_row():
    """ds_predict_batch (the vector env's part of the native runtime) answers each row as
    ds_predict_state does, bit for bit; its arrays are checked before C reads them."""
    if ds.native.find_compiler() is None:
        pytest.skip("no C compiler")
    tau = 3
    envs = dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=1, wrappers=[
        lambda e: dsg.DelayedActionWrapper(e, tau)]), delay=tau, backend="compiled")
    call = envs.native
    rng = np.random.default_rng(4)
    X = np.c_[rng.uniform(-3, 3, (5, 2)), rng.uniform(-np.pi, np.pi, 5)]
    BUF = rng.uniform(-60, 60, (5, call.buffer_size))
    out = np.zeros((5, 3))
    call.predict_batch(X, BUF, out)
    for k in range(5):
        assert out[k].tolist() == call.predict(X[k], BUF[k].copy()).tolist()
    assert len({tuple(row) for row in out}) == 5
    with pytest.raises(ds.InvalidInputError, match=r"BUF must be .* shape \(5, 3\)"):
        call.predict_batch(X, BUF[:, :2].copy(), out)
    with pytest.raises(ds.InvalidInputError, match="C-contiguous"):
        call.predict_batch(np.asfortranarray(X), BUF, out)


def test_filter_batch_is_one_call_of_the_filter_and_loops_over_a_filter_of_your_own():
    system = ds.systems.unicycle.make_system()
    shield = ds.Shield(ds.systems.unicycle.make_barrier(system), on_infeasible="best_effort")
    rng = np.random.default_rng(0)
    xs = np.c_[rng.uniform(-2, 2, (40, 2)), rng.uniform(-np.pi, np.pi, 40)]
    xs = xs[np.hypot(xs[:, 0], xs[:, 1]) > 1.05]
    us = rng.uniform(-20, 20, (xs.shape[0], 1))
    batch = filter_batch(shield, xs, us)
    for k in range(len(batch)):
        one = shield.filter(xs[k], us[k])
        assert batch.u[k].tolist() == one.u.tolist() and batch.certified[k] == one.certified

    class OnlyFilter:  # no filter_batch: looped over, same rows
        calls = 0

        def filter(self, x, u):
            OnlyFilter.calls += 1
            return shield.filter(x, u)

    own = filter_batch(OnlyFilter(), xs, us)
    np.testing.assert_array_equal(own.u, batch.u)
    np.testing.assert_array_equal(own.modified, batch.modified)
    assert OnlyFilter.calls == xs.shape[0]
    with pytest.raises(ds.InvalidInputError, match="same N"):
        filter_batch(OnlyFilter(), xs, us[:-1])


def test_vector_wrapper_refuses_what_it_cannot_shield():
    with pytest.raises(ds.InvalidInputError, match="VectorEnv"):
        dsg.ShieldVectorWrapper(gym.make(dsg.ENV_ID))
    with pytest.raises(ds.InvalidInputError, match="Box"):
        dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=2, n_actions=3))
    py = {"backend": "python"}
    with pytest.raises(ds.InvalidInputError, match="DelayedActionWrapper"):
        dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=2), delay=1, **py)
    late = [lambda e: dsg.DelayedActionWrapper(e, 2)]
    with pytest.raises(ds.InvalidInputError, match="2 steps late but delay=1"):
        dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=2, wrappers=late), delay=1,
                                **py)
    envs = dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=2, wrappers=late),
                                   delay=2, **py)
    with pytest.raises(gym.error.ResetNeeded):
        envs.step(np.zeros((2, 1)))
    with pytest.raises(gym.error.ResetNeeded, match="full reset"):
        envs.reset(options={"reset_mask": np.array([True, False])})
    with pytest.raises(ds.UnsafeInitialStateError, match="sub-environment 0: x0"):
        envs.reset(options={"x0": [-0.5, 0.0, 0.0]})          # inside the disc
    envs.reset(seed=0)
    with pytest.raises(ds.InvalidInputError, match="sub-environment 1 must be finite"):
        envs.step(np.array([[0.0], [np.nan]]))
    with pytest.raises(ds.InvalidInputError, match=r"shape \(2, 1\)"):
        envs.step(np.zeros(3))


# --------------------------------------------------------------------------- with a delay
class _NearDisc(gym.Wrapper):
    """Every episode starts next to the disc, heading roughly at it (from the env's own
    random stream, so a per-env ShieldWrapper and a row see the same starts): the shield
    and Step 2 act from the first step. ``closest`` below 1.2 puts some starts outside
    C_hat."""

    def __init__(self, env, closest=1.2):
        super().__init__(env)
        self.closest = closest

    def reset(self, *, seed=None, options=None):
        self.env.reset(seed=seed)
        rng = self.env.unwrapped.np_random
        r, a = rng.uniform(self.closest, 1.8), rng.uniform(-np.pi, np.pi)
        x0 = [r * np.cos(a), r * np.sin(a), a + np.pi + rng.uniform(-0.4, 0.4)]
        return self.env.reset(options={"x0": x0})


def _makers(n, tau, closest=1.2):
    """Sub-environment k: episodes of 9 + 4 k steps (staggered autoresets)."""
    def make(k):
        env = _NearDisc(gym.make(dsg.ENV_ID, max_episode_steps=9 + 4 * k), closest)
        return dsg.DelayedActionWrapper(env, tau) if tau else env
    return [functools.partial(make, k) for k in range(n)]


def _same(ours, ref, where):
    """``ours`` holds every key of ``ref`` (a vector env's infos) with the same rows."""
    assert set(ours) == set(ref), (where, set(ours) ^ set(ref))
    for key, value in ref.items():
        if isinstance(value, dict):
            _same(ours[key], value, f"{where}[{key!r}]")
        elif isinstance(value, np.ndarray) and value.dtype == object:
            for a, b in zip(ours[key], value, strict=True):
                np.testing.assert_array_equal(a, b, err_msg=f"{where}[{key!r}]")
        else:
            np.testing.assert_array_equal(ours[key], value, err_msg=f"{where}[{key!r}]")


def _steer(obs, rng):
    """At the disc's centre with noise (normalised actions): the shield acts often."""
    return np.clip(_kamikaze(obs) + rng.uniform(-0.3, 0.3, (len(obs), 1)), -1, 1
                   ).astype(np.float32)


@pytest.mark.parametrize(("tau", "mode", "backend", "options"), [
    (0, "NextStep", "auto", {}),
    (1, "NextStep", "auto", {"penalty": dsg.InterventionPenalty(0.5, "distance")}),
    (3, "NextStep", "auto", {"on_infeasible": "best_effort"}),
    (3, "NextStep", "python", {}),
    (3, "SameStep", "auto", {}),
    (1, "Disabled", "auto", {"on_unsafe_start": "resample"}),
    (3, "NextStep", "auto", {"on_unsafe_start": "recover"}),
])
def test_each_row_equals_a_per_env_shield_wrapper_over_episodes_with_resets(
        tau, mode, backend, options):
    """Observations (the predicted states), rewards, ends and every info key (the base
    env's, the delayed layer's, the shield's step and reset keys, Gymnasium's masks) of the
    vector wrapper equal those of a SyncVectorEnv of ShieldWrapper(DelayedActionWrapper(env,
    tau), delay=tau) bit for bit, over staggered autoresets (or reset_mask resets); one
    batched filter call per step and tau per episode start."""
    n, steps = 3, 40
    mode = gym.vector.AutoresetMode(mode)
    closest = 1.05 if "on_unsafe_start" in options else 1.2   # some starts outside C_hat
    makers = _makers(n, tau, closest)
    ref = gym.vector.SyncVectorEnv(
        [lambda m=m: dsg.ShieldWrapper(m(), delay=tau, backend=backend, **options)
         for m in makers], autoreset_mode=mode)
    ours = dsg.ShieldVectorWrapper(gym.vector.SyncVectorEnv(makers, autoreset_mode=mode),
                                   delay=tau, backend=backend, **options)
    assert ours.single_observation_space == ref.single_observation_space
    obs_b, infos_b = ref.reset(seed=7)
    obs_a, infos_a = ours.reset(seed=7)
    np.testing.assert_array_equal(obs_a, obs_b)
    _same(infos_a, infos_b, "reset")
    rng = np.random.default_rng(tau)
    calls, starts, active = ours.shield_calls, 0, 0
    for t in range(steps):
        starting = ours._autoreset.sum() if mode == gym.vector.AutoresetMode.NEXT_STEP else 0
        actions = _steer(obs_a, rng)
        out_a, out_b = ours.step(actions), ref.step(actions)
        for a, b in zip(out_a[:4], out_b[:4], strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"step {t}")
        _same(out_a[4], out_b[4], f"step {t}")
        obs_a, infos = out_a[0], out_a[4]
        ended = out_a[2] | out_a[3]
        starts += int(starting) + (int(ended.sum()) if mode.value == "SameStep" else 0)
        active += int(np.sum(infos.get("shield_active", 0)))
        if mode == gym.vector.AutoresetMode.DISABLED and ended.any():
            obs_a, ia = ours.reset(options={"reset_mask": ended.copy()})
            obs_b, ib = ref.reset(options={"reset_mask": ended.copy()})
            np.testing.assert_array_equal(obs_a, obs_b)
            _same(ia, ib, f"reset_mask at {t}")
            starts += int(ended.sum())
    assert starts >= 4 and active >= 10
    assert ours.shield_calls - calls <= steps + tau * starts
    if backend == "auto" and ds.native.find_compiler() is not None:
        assert ours.backend == "compiled" and ours.native is not None   # the batched calls
    ref.close()
    ours.close()


class _Crossing(gym.Env):
    """The unicycle among two crossing obstacles; the observation is the robot alone, the
    obstacles' centres and velocities come in ``info["obstacles"]`` (the exogenous
    signal of the model)."""

    metadata: dict = {"render_modes": []}  # noqa: RUF012

    def __init__(self):
        self.model = moving_obstacles.make_system(2, max_turn_rate=60.0)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.action_space = gym.spaces.Box(-60.0, 60.0, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.z = np.concatenate([moving_obstacles.X0, moving_obstacles.initial_signal(2)])
        self.z[1] += self.np_random.uniform(-0.2, 0.2)
        return self.z[:3].copy(), {"obstacles": self.z[3:].copy()}

    def step(self, action):
        self.z = self.model.step(self.z, np.asarray(action, dtype=float))
        return self.z[:3].copy(), 0.0, False, False, {"obstacles": self.z[3:].copy()}


def test_moving_obstacles_through_the_signal_equal_per_env_shield_wrappers():
    """The signal (``signal="obstacles"``, read from ``infos``) in every row's state
    z = [x, p]: rows equal ShieldWrapper(..., signal="obstacles") bit for bit, with
    autoresets; the predicted states include the obstacles' (constant velocity); a key
    neither the observation nor infos has is named."""
    tau = 2
    model = _Crossing().model
    barriers = moving_obstacles.make_barriers(model)
    makers = [functools.partial(lambda k: dsg.DelayedActionWrapper(gym.wrappers.TimeLimit(
        _Crossing(), 58 + 7 * k), tau), k) for k in range(2)]
    # the Python backend (the signal is read the same way for both; the native calls are
    # compared above): no build for this model
    kw = {"delay": tau, "system": model, "signal": "obstacles", "backend": "python"}
    ref = gym.vector.SyncVectorEnv([lambda m=m: dsg.ShieldWrapper(m(), barriers, **kw)
                                    for m in makers])
    ours = dsg.ShieldVectorWrapper(gym.vector.SyncVectorEnv(makers), barriers, **kw)
    out_a, out_b = ours.reset(seed=3), ref.reset(seed=3)
    assert out_a[0].shape == (2, model.n_x)
    active = 0
    for t in range(75):
        np.testing.assert_array_equal(out_a[0], out_b[0], err_msg=f"step {t}")
        _same(out_a[-1], out_b[-1], f"step {t}")
        actions = np.clip([[moving_obstacles.nominal(z)[0]] for z in out_a[0]], -60.0, 60.0)
        out_a, out_b = ours.step(actions), ref.step(actions)
        active += int(np.sum(out_a[-1].get("shield_active", 0)))
    assert active >= 10 and (out_a[-1]["episode_violations"] == 0).all()
    with pytest.raises(ds.InvalidInputError, match="nowhere"):
        dsg.ShieldVectorWrapper(gym.vector.SyncVectorEnv(makers), barriers,
                                **{**kw, "signal": "nowhere"}).reset(seed=0)


def test_vector_wrapper_refuses_a_robust_margin_it_would_not_check():
    """A Shield(margin=RobustMargin) carries region and disturbance hypotheses that
    ShieldWrapper checks at every step; the vector wrapper does not check them per row, so
    it refuses such a shield instead of certifying outside the theorem."""
    from delayshield.robust import robust_margin

    env = gym.make(dsg.ENV_ID)
    system, barrier = env.unwrapped.system, env.unwrapped.barrier
    m = robust_margin(system, barrier, 0.001, 0, ([-3.0, -3.0, -4.0], [3.0, 3.0, 4.0]))
    with pytest.raises(ds.InvalidInputError, match="RobustMargin"):
        dsg.ShieldVectorWrapper(gym.make_vec(dsg.ENV_ID, num_envs=2),
                                shield=ds.Shield(barrier, margin=m), backend="python")
