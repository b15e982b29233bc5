"""The Gymnasium adapter passes Gymnasium's own environment checker on every task."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from gps_idg import envs
import gps_idg.envs.gym  # noqa: F401  (registers the ids 'gps_idg/<name>-v0', docs/envs.md)


@pytest.mark.parametrize("name", envs.names())
def test_check_env_passes(name):
    env = envs.gym_make(name, condition=1, render_mode="rgb_array", T=12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's complaints are warnings: none allowed
        warnings.filterwarnings("ignore", message=".*action space.*(symmetric|normali[sz]ed|unbounded).*")
        warnings.filterwarnings("ignore", message=".*observation space (minimum|maximum) value is.*infinity")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        check_env(env.unwrapped)  # the adapter itself (it carries the spec gymnasium.make gave it)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8


@pytest.mark.parametrize("name", envs.names())
def test_episode_matches_the_gps_environment(name):
    """Stepping through the adapter is stepping the GpsEnvironment; T steps, then truncated."""
    env = gymnasium.make(f"gps_idg/{name}-v0", condition=0, T=5)
    gps_env = envs.make(name, condition=0, T=5)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs[:gps_env.dX], gps_env.x0)
    rng = np.random.default_rng(0)
    x = gps_env.x0
    for t in range(5):
        u = rng.uniform(-0.5, 0.5, gps_env.dU)
        obs, reward, terminated, truncated, info = env.step(u)
        x = gps_env.step_state(x, u)
        np.testing.assert_allclose(obs[:gps_env.dX], x, rtol=1e-9, atol=1e-9)
        assert not terminated and truncated == (t == 4)
        assert reward == pytest.approx(-info["distance"])
    assert "success" in info
    if name == "youbot":
        np.testing.assert_allclose(obs[6:], gps_env.goal[:2] - obs[:2])


def test_reset_noise_follows_the_seed():
    env = envs.gym_make("peg_insertion", condition=0, init_noise=0.05)
    a, _ = env.reset(seed=1)
    b, _ = env.reset(seed=1)
    c, _ = env.reset(seed=2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
