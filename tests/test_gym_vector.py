"""delayshield.gym.vector: N shielded envs, one batched filter call per step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import delayshield as ds
import delayshield.gym as dsg
from delayshield.gym.vector import filter_batch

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
