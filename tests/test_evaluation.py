"""agents.evaluate: one rollout loop for a single env and for a native vector env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sdre_gym  # noqa: F401  (registers the envs)
from agents import SDREAgent
from agents.evaluation import evaluate, summarize


@pytest.mark.parametrize("num_envs", [2, 3])
def test_a_vector_env_gives_the_single_envs_episodes(num_envs: int) -> None:
    """With the per-env seeding, copy i of round r is the single env's episode of seed + r N + i: the same
    metrics, bit for bit, whatever the batch size (5 episodes: rounds of 2 or 3, the last one partial)."""
    single = gym.make("SDREPendulum-v0", max_episode_steps=60, estimator="sdre-kf")
    vector = gym.make_vec("SDREPendulum-v0", num_envs=num_envs, rng="per-env", max_episode_steps=60,
                          estimator="sdre-kf")
    a = evaluate(SDREAgent.for_env(single), single, n_episodes=5, seed=7, include_initial=True, record=True)
    b = evaluate(SDREAgent.for_env(vector), vector, n_episodes=5, seed=7, include_initial=True, record=True)
    assert [m.seed for m in a] == [m.seed for m in b] == list(range(7, 12))
    for ma, mb in zip(a, b, strict=True):
        for key in ("episode_return", "cost", "length", "final_error", "peak_control", "est_mse", "est_mae"):
            assert getattr(ma, key) == getattr(mb, key), key
        for key in ("x", "obs", "measurement", "action"):
            np.testing.assert_array_equal(ma.trajectory[key], mb.trajectory[key])
    assert a[0].trajectory["x"].shape == (61, 2) and a[0].trajectory["action"].shape == (60, 1)
    assert set(summarize(a)) >= {"cost", "est_mse", "settled_fraction"}


def test_include_initial_adds_the_prior_estimates_error() -> None:
    env = gym.make("SDREVanDerPol-v0", max_episode_steps=20, estimator="ekf")
    agent = SDREAgent.for_env(env)
    with_prior = evaluate(agent, env, n_episodes=1, seed=0, include_initial=True)[0].est_mse
    without = evaluate(agent, env, n_episodes=1, seed=0)[0].est_mse
    _, info = env.reset(seed=0)
    e0 = info["estimation_error"]
    np.testing.assert_allclose(np.array(with_prior) * 21, np.array(without) * 20 + e0**2, rtol=1e-12)
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate(agent, env, n_episodes=0)
    with pytest.raises(ValueError, match="max_steps"):
        evaluate(agent, env, max_steps=0)
