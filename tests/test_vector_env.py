"""Native vector envs: exact per-env equivalence, shared-RNG distribution, autoreset, errors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sdre_gym  # noqa: F401
from sdre_gym.envs.vector import SDREVectorEnv

ENV_IDS = ["SDREPendulum-v0", "SDREVanDerPol-v0"]


def single_rollout(env_id, seed, actions, max_steps):
    """The single env driven like one copy of a vector env (next-step autoreset)."""
    env = gym.make(env_id, max_episode_steps=max_steps)
    obs, info = env.reset(seed=seed)
    O, R, TE, TR, X, Tm = [obs], [], [], [], [info["state"]], [info["t"]]
    done = False
    for a in actions:
        if done:
            obs, info = env.reset()
            r, te, tr = 0.0, False, False
        else:
            obs, r, te, tr, info = env.step(a)
        done = te or tr
        O.append(obs)
        R.append(r)
        TE.append(te)
        TR.append(tr)
        X.append(info["state"])
        Tm.append(info["t"])
    return np.array(O), np.array(R), np.array(TE), np.array(TR), np.array(X), np.array(Tm)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_per_env_rng_matches_single_env_bit_for_bit(env_id):
    N, T, horizon = 4, 450, 200
    rng = np.random.default_rng(0)
    scale = 1.0 if "Pendulum" in env_id else 6.0  # large enough for Van der Pol to leave the safe region
    actions = scale * rng.uniform(-3, 3, (T, N, 1))
    venv = gym.make_vec(env_id, num_envs=N, rng="per-env", max_episode_steps=horizon)
    assert isinstance(venv.unwrapped, SDREVectorEnv)
    obs, info = venv.reset(seed=11)
    O, R, TE, TR, X, Tm = [obs], [], [], [], [info["state"]], [info["t"]]
    for a in actions:
        obs, r, te, tr, info = venv.step(a)
        assert set(info) >= {"state", "action", "t", "left_safe_region", "non_finite_state"}
        np.testing.assert_array_equal(info["left_safe_region"], te)  # no non-finite state here
        O.append(obs)
        R.append(r)
        TE.append(te)
        TR.append(tr)
        X.append(info["state"])
        Tm.append(info["t"])
    O, R, TE, TR, X, Tm = map(np.array, (O, R, TE, TR, X, Tm))
    assert TR.any()  # the horizon was reached and autoreset exercised
    for i in range(N):
        o, r, te, tr, x, tm = single_rollout(env_id, 11 + i, actions[:, i], horizon)
        np.testing.assert_array_equal(O[:, i], o)
        np.testing.assert_array_equal(R[:, i], r)
        np.testing.assert_array_equal(TE[:, i], te)
        np.testing.assert_array_equal(TR[:, i], tr)
        np.testing.assert_array_equal(X[:, i], x)
        np.testing.assert_allclose(Tm[:, i], tm, rtol=1e-12, atol=1e-12)  # steps * dt vs a running sum
    if "VanDerPol" in env_id:
        assert TE.any()  # termination and its autoreset were exercised too


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_shared_rng_matches_single_env_in_distribution(env_id):
    N, T = 4000, 100
    venv = gym.make_vec(env_id, num_envs=N, initial_state_cov=0.01)
    venv.reset(seed=0)
    zeros = np.zeros((N, 1))
    for _ in range(T):
        _, _, _, _, info = venv.step(zeros)
    shared = info["state"]
    exact = gym.make_vec(env_id, num_envs=N, rng="per-env", initial_state_cov=0.01)
    exact.reset(seed=10**6)
    for _ in range(T):
        _, _, _, _, info = exact.step(zeros)
    ref = info["state"]
    # two-sample checks on mean and variance per state, at ~5 standard errors
    se_mean = np.sqrt(shared.var(0) / N + ref.var(0) / N)
    assert np.all(np.abs(shared.mean(0) - ref.mean(0)) < 5 * se_mean)
    ratio = shared.var(0) / ref.var(0)
    assert np.all(np.abs(ratio - 1) < 5 * np.sqrt(4.0 / N))
    # and the same seed is reproducible bit for bit
    again = gym.make_vec(env_id, num_envs=N, initial_state_cov=0.01)
    again.reset(seed=0)
    for _ in range(T):
        _, _, _, _, info2 = again.step(zeros)
    np.testing.assert_array_equal(info2["state"], shared)


def test_autoreset_follows_next_step_convention():
    venv = gym.make_vec("SDREPendulum-v0", num_envs=3, max_episode_steps=5)
    obs, _ = venv.reset(seed=0)
    a = np.zeros((3, 1))
    for _ in range(4):
        _, _, _, tr, _ = venv.step(a)
        assert not tr.any()
    _, _, _, tr, _ = venv.step(a)
    assert tr.all()
    obs, r, te, tr, info = venv.step(np.full((3, 1), 7.0))  # ignored: this step resets
    np.testing.assert_array_equal(r, 0.0)
    assert not te.any() and not tr.any()
    np.testing.assert_array_equal(info["state"], np.tile(venv.unwrapped.initial_state, (3, 1)))
    np.testing.assert_array_equal(info["action"], 0.0)


def test_spaces_and_shapes():
    venv = gym.make_vec("SDREVanDerPol-v0", num_envs=8)
    obs, info = venv.reset(seed=1)
    assert obs.shape == (8, 1) and venv.observation_space.contains(obs)
    assert venv.action_space.shape == (8, 1)
    obs, r, te, tr, info = venv.step(venv.action_space.sample())
    assert obs.shape == (8, 1) and r.shape == (8,) and info["state"].shape == (8, 2)
    obs, *_ = venv.step(np.zeros(8))  # (N,) accepted when m == 1
    assert np.all(np.isfinite(obs))


def test_kwargs_reach_the_model_and_bad_input_is_named():
    venv = gym.make_vec("SDREPendulum-v0", num_envs=2, m=0.9, dt=0.02)
    assert venv.unwrapped.model.m == 0.9 and venv.unwrapped.dt == 0.02
    with pytest.raises(ValueError, match="dt must be"):
        gym.make_vec("SDREPendulum-v0", num_envs=2, dt=-1.0)
    with pytest.raises(ValueError, match="num_envs"):
        gym.make_vec("SDREPendulum-v0", num_envs=0)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 1\)"):
        venv.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="finite"):
        venv.step(np.array([[np.nan], [0.0]]))
    with pytest.raises(ValueError, match="rng"):
        gym.make_vec("SDREPendulum-v0", num_envs=2, rng="global")


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_column_fast_path_equals_the_general_path_and_the_single_env(env_id):
    """The (N,) column step and the (N, n) batched-flow step agree bit for bit, with correlated
    process noise and a randomised initial state (the written-out noise products), and each copy
    still equals the single env."""
    kwargs = dict(process_cov=[[0.02, 0.01], [0.01, 0.03]], initial_state_cov=[[0.04, 0.01], [0.01, 0.02]])
    N, T, horizon = 3, 120, 50
    actions = np.random.default_rng(5).uniform(-2, 2, (T, N, 1))
    runs = []
    for fast in (True, False):
        venv = gym.make_vec(env_id, num_envs=N, rng="per-env", max_episode_steps=horizon, **kwargs)
        assert venv.unwrapped._fast
        venv.unwrapped._fast = fast
        obs, info = venv.reset(seed=3)
        out = [(obs, info["state"], np.zeros(N))]
        for a in actions:
            obs, r, _, _, info = venv.step(a)
            out.append((obs, info["state"], r))
        runs.append(out)
    for (o1, x1, r1), (o2, x2, r2) in zip(*runs, strict=True):
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(x1, x2)
        np.testing.assert_array_equal(r1, r2)
    for i in range(N):
        env = gym.make(env_id, max_episode_steps=horizon, **kwargs)
        obs, info = env.reset(seed=3 + i)
        np.testing.assert_array_equal(runs[0][0][1][i], info["state"])
        done = False
        for t, a in enumerate(actions):
            if done:
                obs, info = env.reset()
                done = False
            else:
                obs, _, te, tr, info = env.step(a[i])
                done = te or tr
            np.testing.assert_array_equal(runs[0][t + 1][0][i], obs)
            np.testing.assert_array_equal(runs[0][t + 1][1][i], info["state"])
