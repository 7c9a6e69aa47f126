"""EstimatedVectorObservation and gym.make_vec(..., estimator=...): per copy, the single wrapper's run.

With the env's rng="per-env" layout, copy i of a batched closed loop (SDRE agent on the estimates,
next-step autoreset) equals the single EstimatedObservation run reset with seed + i: bit for bit for
the SDRE-KF, EKF and PF (where numpy's sin is libm's; see tests/test_batched.py), to ~1e-12 for the UKF.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sdre_gym  # noqa: F401  (registers the envs)
from agents import SDREAgent
from sdre_gym.estimators import SDREKalmanFilter, paper_tuning
from sdre_gym.vector_wrappers import EstimatedVectorObservation
from sdre_gym.wrappers import EstimatedObservation

ENV_IDS = {"pendulum": "SDREPendulum-v0", "vanderpol": "SDREVanDerPol-v0"}


def single_closed_loop(env_id, name, kwargs, seed, steps, horizon, scale):
    """The single wrapper driven like one copy of the vector wrapper (next-step autoreset)."""
    env = EstimatedObservation(gym.make(env_id, max_episode_steps=horizon), name, estimator_kwargs=kwargs)
    agent = SDREAgent.for_env(env)
    obs, info = env.reset(seed=seed)
    O, X, C, R = [obs], [info["state"]], [info["estimate_cov"]], []
    done = False
    for _ in range(steps):
        action = scale * agent.predict(obs)[0]
        if done:
            obs, info = env.reset()
            r, done = 0.0, False
        else:
            obs, r, te, tr, info = env.step(action)
            done = te or tr
        O.append(obs)
        X.append(info["state"])
        C.append(info["estimate_cov"])
        R.append(r)
    return np.array(O), np.array(X), np.array(C), np.array(R)


CASES = [("pendulum", "sdre-kf", 1.0), ("vanderpol", "sdre-kf", -3.0), ("pendulum", "ekf", 1.0),
         ("vanderpol", "pf", 1.0), ("pendulum", "ukf", 1.0), ("vanderpol", "dekf", -3.0)]


@pytest.mark.parametrize(("system", "name", "scale"), CASES)
def test_each_copy_equals_the_single_wrapper(system: str, name: str, scale: float) -> None:
    env_id, N, steps, horizon = ENV_IDS[system], 3, 130, 50
    kwargs = paper_tuning(system, name, n_particles=100)
    venv = gym.make_vec(env_id, num_envs=N, rng="per-env", max_episode_steps=horizon, estimator=name,
                        estimator_kwargs=kwargs)
    assert isinstance(venv, EstimatedVectorObservation)
    agent = SDREAgent.for_env(venv)
    obs, info = venv.reset(seed=21)
    O, X, C, R, TE = [obs], [info["state"]], [info["estimate_cov"]], [], []
    for _ in range(steps):
        obs, r, te, tr, info = venv.step(scale * agent.predict(obs)[0])
        O.append(obs)
        X.append(info["state"])
        C.append(info["estimate_cov"])
        R.append(r)
        TE.append(te)
    O, X, C, R = map(np.array, (O, X, C, R))
    if scale != 1.0:
        assert np.array(TE).any()  # termination and its autoreset were exercised (truncation always is)
    for i in range(N):
        o, x, c, r = single_closed_loop(env_id, name, kwargs, 21 + i, steps, horizon, scale)
        # the same estimator class and kernel: bit for bit, every filter
        np.testing.assert_array_equal(X[:, i], x)
        np.testing.assert_array_equal(O[:, i], o)
        np.testing.assert_array_equal(C[:, i], c)
        np.testing.assert_array_equal(R[:, i], r)


def test_autoreset_restarts_the_estimator_from_the_prior_and_info() -> None:
    venv = gym.make_vec("SDREPendulum-v0", num_envs=2, max_episode_steps=3, estimator="sdre-kf",
                        include_covariance=True)
    base = venv.unwrapped
    obs, info = venv.reset(seed=0)
    assert obs.shape == (2, 4) and venv.observation_space.shape == (2, 4)
    np.testing.assert_array_equal(obs[:, :2], np.tile(base.prior_mean, (2, 1)))
    for key in ("state", "measurement", "estimate_cov", "estimation_error"):
        assert key in info
    a = np.zeros((2, 1))
    for _ in range(3):
        obs, _, _, tr, info = venv.step(a)
    assert tr.all()
    obs, r, te, tr, info = venv.step(a)  # the autoreset step
    np.testing.assert_array_equal(obs[:, :2], np.tile(base.prior_mean, (2, 1)))
    np.testing.assert_array_equal(r, 0.0)
    assert info["measurement"].shape == (2, 1)
    np.testing.assert_array_equal(info["estimation_error"], info["state"] - obs[:, :2])
    assert venv.estimator.diagnostics["steps"].tolist() == [0, 0]
    assert venv.estimator.totals()["steps"] == 6


def test_wrapper_options_and_errors() -> None:
    venv = gym.make_vec("SDREVanDerPol-v0", num_envs=4)
    est = SDREKalmanFilter(venv.unwrapped.model)
    wrapped = EstimatedVectorObservation(venv, est, prior_mean=[0.5, 0.0], prior_cov=2.0 * np.eye(2))
    obs, _ = wrapped.reset(seed=1)
    np.testing.assert_array_equal(obs, np.tile([0.5, 0.0], (4, 1)))
    assert est.batched and est.num_envs == 4
    pf = gym.make_vec("SDREPendulum-v0", num_envs=3, estimator="pf", estimator_kwargs={"n_particles": 50})
    a, _ = pf.reset(seed=3)
    a1 = pf.step(np.zeros((3, 1)))[0]
    b, _ = pf.reset(seed=3)
    b1 = pf.step(np.zeros((3, 1)))[0]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a1, b1)
    with pytest.raises(ValueError, match="estimator_kwargs"):
        EstimatedVectorObservation(venv, est, estimator_kwargs={"substeps": 2})
    with pytest.raises(ValueError, match="include_covariance must be True or False"):
        EstimatedVectorObservation(venv, "ekf", include_covariance="no")
    with pytest.raises(ValueError, match="need an estimator"):
        gym.make_vec("SDREPendulum-v0", num_envs=2, estimator_kwargs={"substeps": 2})
    with pytest.raises(ValueError, match="unknown estimator"):
        gym.make_vec("SDREPendulum-v0", num_envs=2, estimator="kf")


@pytest.mark.parametrize("name", ["sdre-kf", "pf"])
def test_vector_env_with_estimator_and_agent_pickle_and_continue_bit_for_bit(name: str) -> None:
    import pickle

    venv = gym.make_vec("SDREPendulum-v0", num_envs=2, estimator=name, rng="per-env",
                        estimator_kwargs={"n_particles": 50} if name == "pf" else None)
    agent = SDREAgent.for_env(venv)
    obs, _ = venv.reset(seed=0)
    for _ in range(5):
        obs = venv.step(agent.predict(obs)[0])[0]
    venv2, agent2 = pickle.loads(pickle.dumps((venv, agent)))
    a, b = obs, obs.copy()
    for _ in range(20):
        a = venv.step(agent.predict(a)[0])[0]
        b = venv2.step(agent2.predict(b)[0])[0]
    np.testing.assert_array_equal(a, b)
