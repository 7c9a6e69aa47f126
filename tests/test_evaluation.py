"""agents.evaluate: one rollout loop for a single env and for a native vector env."""

from __future__ import annotations

import tracemalloc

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


class _TwoCopies(gym.vector.VectorEnv):
    """Two copies whose ``info["state"]`` is present for copy 0 only (``"_state"`` masks copy 1 out);
    copy 0's episode ends at step 5, copy 1's at step 3 (it then runs on, as under autoreset)."""

    def __init__(self) -> None:
        self.num_envs = 2
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (1,))
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (1,))
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, 2)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, 2)
        self.t = 0

    def _info(self) -> dict:
        return {"state": np.array([[float(self.t)], [99.0]]), "_state": np.array([True, False])}

    def reset(self, *, seed=None, options=None):  # noqa: ANN001, ANN201
        self.t = 0
        return np.zeros((2, 1)), self._info()

    def step(self, actions):  # noqa: ANN001, ANN201
        self.t += 1
        term = np.array([self.t >= 5, self.t >= 3])
        return np.full((2, 1), float(self.t)), np.ones(2), term, np.zeros(2, dtype=bool), self._info()


class _Half:
    def predict(self, obs, state=None, episode_start=None, deterministic=True):  # noqa: ANN001, ANN201
        return np.full((len(obs), 1), 0.5), state


def test_a_vector_envs_masked_info_rows_and_late_steps_are_left_out() -> None:
    a, b = evaluate(_Half(), _TwoCopies(), n_episodes=2, record=True)
    assert (a.length, b.length) == (5, 3) and (a.episode_return, b.episode_return) == (5.0, 3.0)
    assert a.terminated and b.terminated
    np.testing.assert_array_equal(a.trajectory["x"], np.arange(6.0)[:, None])
    assert b.trajectory["x"].size == 0  # masked out at every step
    np.testing.assert_array_equal(b.trajectory["obs"], np.arange(4.0)[:, None])
    np.testing.assert_array_equal(b.trajectory["action"], np.full((3, 1), 0.5))  # no info["action"]: the agent's


class _ListInfo(_TwoCopies):
    """As :class:`_TwoCopies`, with ``info["state"]`` as a vector env batches values it cannot stack
    (e.g. lists): an object array, ``None`` in the masked row."""

    def _info(self) -> dict:
        state = np.empty(2, dtype=object)
        state[0] = [float(self.t)]
        return {"state": state, "_state": np.array([True, False])}


def test_an_object_array_info_keeps_its_present_rows() -> None:
    a, b = evaluate(_Half(), _ListInfo(), n_episodes=2, record=True)
    assert (a.length, b.length) == (5, 3)
    np.testing.assert_array_equal(a.trajectory["x"], np.arange(6.0)[:, None])
    assert b.trajectory["x"].size == 0


def test_a_vector_run_is_kept_in_blocks() -> None:
    """A vector run keeps each step as (N, n) blocks, not small per-copy arrays: its peak memory is at most
    250 bytes per copy and step (states, estimation errors and actions hold 40; per-copy arrays took over 400)."""
    N, T = 64, 200
    venv = gym.make_vec("SDREPendulum-v0", num_envs=N, max_episode_steps=T, estimator="sdre-kf")
    agent = SDREAgent.for_env(venv)
    evaluate(agent, venv, n_episodes=N, seed=0)  # compiles the kernels
    tracemalloc.start()
    metrics = evaluate(agent, venv, n_episodes=N, seed=1)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    copy_steps = sum(m.length for m in metrics)
    assert copy_steps > N * T // 2
    assert peak / copy_steps < 250, peak / copy_steps
