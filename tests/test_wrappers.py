"""Tests of sdre_gym.wrappers: EstimatedObservation, make_estimated_env and the registered factories."""

from __future__ import annotations

import os

os.environ["SDL_VIDEODRIVER"] = "dummy"
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import warnings  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import sdre_gym  # noqa: E402,F401  (registers the envs)
from sdre_gym.envs import SDREPendulumEnv, SDREVanDerPolEnv  # noqa: E402
from sdre_gym.estimators import (  # noqa: E402
    ESTIMATORS,
    Estimator,
    ParticleFilter,
    SDREKalmanFilter,
    paper_tuning,
)
from sdre_gym.models import ODEModel, PendulumModel  # noqa: E402
from sdre_gym.wrappers import EstimatedObservation, make_estimated_env  # noqa: E402

NAMES = list(ESTIMATORS)
ENV_IDS = ["SDREPendulum-v0", "SDREVanDerPol-v0"]


class Spy(Estimator):
    """Records what the wrapper feeds it; its estimate is the last measurement padded with zeros."""

    name = "spy"

    def _reset(self, idx: np.ndarray, mean: np.ndarray, cov: np.ndarray, seed: Any) -> None:
        self.calls: list[tuple[np.ndarray, np.ndarray | None]] = []
        self.reset_args = (mean[0].copy(), cov[0].copy(), seed)
        self._X[idx] = mean
        self._P = cov.copy()

    def _update(self, U: np.ndarray, Y: np.ndarray, miss: np.ndarray, active: np.ndarray) -> None:
        self.calls.append((U[0].copy(), None if miss[0] else Y[0].copy()))
        if not miss[0]:
            self._X[0] = np.concatenate([Y[0], np.zeros(self.n_state - self.n_obs)])


class Decay(gym.Env):
    """A user's env: x' = -x + u with noise, y = x + noise; no model, no info["action"], no info["state"]."""

    def __init__(self) -> None:
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = np.array([2.0])
        return self.x + 0.1 * self.np_random.standard_normal(1), {}

    def step(self, action):
        u = np.clip(action, -1.0, 1.0)
        self.x = self.x + 0.01 * (-self.x + u) + 0.001 * self.np_random.standard_normal(1)
        return self.x + 0.1 * self.np_random.standard_normal(1), 0.0, False, False, {}


def decay_model() -> ODEModel:
    return ODEModel(lambda x, u: -x + u, lambda x: x, n_state=1, n_action=1, n_obs=1, dt=0.01,
                    process_cov=0.01, meas_cov=0.01)


def rollout(env: gym.Env, actions: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    obs, info = env.reset(seed=seed)
    out: dict[str, list] = {"obs": [obs], "state": [info["state"]], "measurement": [info["measurement"]]}
    for a in actions:
        obs, _, _, _, info = env.step(a)
        out["obs"].append(obs)
        out["state"].append(info["state"])
        out["measurement"].append(info["measurement"])
    return {k: np.array(v) for k, v in out.items()}


# ------------------------------------------------------------------------- gym.make
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gym_make_with_an_estimator(env_id: str, name: str) -> None:
    env = gym.make(env_id, estimator=name, estimator_kwargs=paper_tuning(env_id, name))
    base = env.unwrapped
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    obs, info = env.reset(seed=0)
    assert obs.shape == (2,) and obs.dtype == np.float64
    if name == "pf":  # the mean of the particles drawn from the prior
        np.testing.assert_allclose(obs, base.prior_mean, atol=0.2)
    else:  # the reset measurement is not used: the first observation is the prior mean
        np.testing.assert_array_equal(obs, base.prior_mean)
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(np.array([0.5]))
    assert obs.shape == (2,) and obs.dtype == np.float64 and np.isfinite(reward)
    np.testing.assert_array_equal(info["estimation_error"], info["state"] - obs)
    assert info["estimate_cov"].shape == (2, 2)
    assert not terminated and not truncated


def test_bare_env_and_render_mode_pass_through() -> None:
    env = gym.make("SDREPendulum-v0")
    assert env.observation_space.shape == (1,)
    assert isinstance(env.unwrapped, SDREPendulumEnv)
    env = gym.make("SDREVanDerPol-v0", estimator="ekf", render_mode="rgb_array", mu=0.5)
    assert env.unwrapped.model.mu == 0.5 and env.unwrapped.render_mode == "rgb_array"
    with pytest.raises(ValueError, match="estimator"):
        gym.make("SDREPendulum-v0", include_covariance=True)


def test_include_covariance() -> None:
    env = gym.make("SDREPendulum-v0", estimator="ekf", include_covariance=True)
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
    obs, info = env.reset(seed=1)
    np.testing.assert_array_equal(obs[2:], np.diag(env.unwrapped.prior_cov))
    obs, *_, info = env.step(np.zeros(1))
    np.testing.assert_array_equal(obs[2:], np.diag(info["estimate_cov"]))
    assert np.all(obs[2:] > 0.0) and np.all(obs[2:] < 1.0)


@pytest.mark.parametrize("name", NAMES)
def test_gymnasium_check_env_passes(name: str) -> None:
    for env_id, cov in (("SDREPendulum-v0", False), ("SDREVanDerPol-v0", True)):
        env = EstimatedObservation(gym.make(env_id).unwrapped, name, include_covariance=cov)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # infinite bounds, unnormalised actions, a wrapper: by design
            check_env(env)


# ---------------------------------------------------------------------------- actions
def test_the_estimator_gets_the_applied_clipped_action() -> None:
    base = gym.make("SDREPendulum-v0").unwrapped
    spy = Spy(base.model)
    env = EstimatedObservation(base, spy)
    env.reset(seed=0)
    env.step(np.array([1e3]))
    env.step(np.array([-0.25]))
    np.testing.assert_array_equal(spy.calls[0][0], [50.0])  # the env clips the torque at 50 N m
    np.testing.assert_array_equal(spy.calls[1][0], [-0.25])
    # an env that does not report the applied action: the wrapper clips to the action space
    spy1 = Spy(decay_model())
    env = EstimatedObservation(Decay(), spy1, prior_mean=[0.0], prior_cov=[[1.0]])
    obs, info = env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([7.0]))
    np.testing.assert_array_equal(spy1.calls[0][0], [1.0])
    assert "estimation_error" not in info and "estimate_cov" in info  # no true state to compare with


def test_the_estimator_gets_the_new_measurement() -> None:
    base = gym.make("SDREVanDerPol-v0").unwrapped
    spy = Spy(base.model)
    env = EstimatedObservation(base, spy)
    env.reset(seed=3)
    for _ in range(3):
        obs, *_, info = env.step(np.zeros(1))
        np.testing.assert_array_equal(spy.calls[-1][1], info["measurement"])
        np.testing.assert_array_equal(obs, [info["measurement"][0], 0.0])
    assert len(spy.calls) == 3


# ---------------------------------------------------------------------------- seeding
def test_every_filter_sees_the_same_env_noise_and_runs_are_reproducible() -> None:
    actions = np.linspace(-2.0, 2.0, 40).reshape(-1, 1)
    bare = rollout(gym.make("SDREVanDerPol-v0"), actions, seed=11)
    runs = {}
    for name in ("sdre-kf", "pf"):
        env = gym.make("SDREVanDerPol-v0", estimator=name, estimator_kwargs=paper_tuning("vanderpol", name))
        runs[name] = rollout(env, actions, seed=11)
        # the wrapper never draws from the env's generator: truth and measurements are the bare env's
        np.testing.assert_array_equal(runs[name]["state"], bare["state"])
        np.testing.assert_array_equal(runs[name]["measurement"], bare["measurement"])
    again = rollout(gym.make("SDREVanDerPol-v0", estimator="pf"), actions, seed=11)
    other = rollout(gym.make("SDREVanDerPol-v0", estimator="pf"), actions, seed=12)
    pf = gym.make("SDREVanDerPol-v0", estimator="pf")
    np.testing.assert_array_equal(again["obs"], rollout(pf, actions, seed=11)["obs"])
    assert not np.allclose(again["obs"][1:], other["obs"][1:])


def test_reset_seed_reaches_the_estimator_through_a_seed_sequence() -> None:
    base = gym.make("SDREPendulum-v0").unwrapped
    spy = Spy(base.model)
    env = EstimatedObservation(base, spy)
    env.reset(seed=5)
    seed = spy.reset_args[2]
    assert isinstance(seed, np.random.SeedSequence) and seed.entropy == 5 and seed.spawn_key != ()
    env.reset()
    assert spy.reset_args[2] is None  # unseeded reset: the estimator keeps its own generator


# ------------------------------------------------------------------------------ prior
def test_prior_resolution() -> None:
    base = gym.make("SDREPendulum-v0").unwrapped
    env = EstimatedObservation(base, "sdre-kf", prior_mean=[3.0, 0.5], prior_cov=0.5 * np.eye(2))
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [3.0, 0.5])
    spy = Spy(base.model)
    EstimatedObservation(base, spy, prior_cov=2.0 * np.eye(2)).reset(seed=0)
    np.testing.assert_array_equal(spy.reset_args[0], base.prior_mean)
    np.testing.assert_array_equal(spy.reset_args[1], 2.0 * np.eye(2))
    with pytest.raises(ValueError, match="prior_mean"):
        EstimatedObservation(Decay(), SDREKalmanFilter(decay_model()))
    with pytest.raises(ValueError, match="prior_cov"):
        EstimatedObservation(Decay(), SDREKalmanFilter(decay_model()), prior_mean=[0.0])
    with pytest.raises(ValueError, match=r"prior_mean must have shape \(2,\)"):
        EstimatedObservation(base, "ekf", prior_mean=[0.0])


def test_any_env_with_an_estimator_instance_converges() -> None:
    model = decay_model()
    for est in (SDREKalmanFilter(model), ParticleFilter(model, n_particles=200)):
        env = EstimatedObservation(Decay(), est, prior_mean=[0.0], prior_cov=[[4.0]])
        env.reset(seed=2)
        for _ in range(300):
            obs, *_ = env.step(np.zeros(1))
        assert abs(obs[0] - env.unwrapped.x[0]) < 0.1


# ------------------------------------------------------------------------------ errors
def test_wrapper_errors() -> None:
    with pytest.raises(ValueError, match="Estimator instance"):
        EstimatedObservation(Decay(), "ekf", prior_mean=[0.0], prior_cov=[[1.0]])
    base = gym.make("SDREPendulum-v0").unwrapped
    with pytest.raises(ValueError, match="estimator_kwargs only apply"):
        EstimatedObservation(base, SDREKalmanFilter(base.model), estimator_kwargs={"meas_cov": 1.0})
    with pytest.raises(ValueError, match="name or an Estimator"):
        EstimatedObservation(base, 3)
    with pytest.raises(ValueError, match="unknown estimator"):
        EstimatedObservation(base, "kalman")
    two_outputs = ODEModel(lambda x, u: -x + u, lambda x: np.concatenate([x, 2 * x]), n_state=1, n_action=1,
                           n_obs=2)
    with pytest.raises(ValueError, match=r"observation space must be a Box of shape \(2,\)"):
        EstimatedObservation(base, SDREKalmanFilter(two_outputs), prior_mean=[0.0], prior_cov=[[1.0]])
    two_inputs = ODEModel(lambda x, u: -x + u[:1] + u[1:], lambda x: x, n_state=1, n_action=2, n_obs=1)
    with pytest.raises(ValueError, match=r"action space must be a Box of shape \(2,\)"):
        EstimatedObservation(base, SDREKalmanFilter(two_inputs), prior_mean=[0.0], prior_cov=[[1.0]])
    with pytest.raises(ValueError, match="observation space must be a Box of shape"):
        EstimatedObservation(gym.make("CartPole-v1").unwrapped, SDREKalmanFilter(PendulumModel()),
                             prior_mean=[0.0, 0.0], prior_cov=np.eye(2))


def test_make_estimated_env() -> None:
    env = make_estimated_env(SDREVanDerPolEnv, "pf", estimator_kwargs={"n_particles": 50}, mu=0.3)
    assert isinstance(env, EstimatedObservation) and env.estimator.n_particles == 50
    assert env.unwrapped.model.mu == 0.3
    env = make_estimated_env("SDREPendulum-v0", "ukf", include_covariance=True)
    assert env.observation_space.shape == (4,) and env.spec is not None
    assert isinstance(make_estimated_env(SDREPendulumEnv), SDREPendulumEnv)
    with pytest.raises(ValueError, match="need an estimator"):
        make_estimated_env(SDREPendulumEnv, estimator_kwargs={"n_particles": 5})
    with pytest.raises(ValueError, match="env_cls_or_id"):
        make_estimated_env(42, "ekf")


def test_default_prior_follows_the_reset_initial_state() -> None:
    env = EstimatedObservation(gym.make("SDREPendulum-v0"), "ekf")
    obs, _ = env.reset(seed=0, options={"initial_state": [np.pi - 0.3, 0.2]})
    np.testing.assert_array_equal(obs, [np.pi - 0.3, 0.2])  # the estimate starts where the episode does
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs, [np.pi + 0.5, 0.0])  # back to the default initial state
    # an explicit prior (Van der Pol's target) does not follow
    vdp = EstimatedObservation(gym.make("SDREVanDerPol-v0"), "ekf")
    obs, _ = vdp.reset(seed=0, options={"initial_state": [0.5, 0.5]})
    np.testing.assert_array_equal(obs, [0.0, 0.0])


# ------------------------------------------------------------------------ NoisyObservation
def test_noisy_observation_measures_selected_components_with_its_own_noise() -> None:
    from sdre_gym.wrappers import NoisyObservation

    base = gym.make("Pendulum-v1")
    env = NoisyObservation(gym.make("Pendulum-v1"), observe=[0, 2], noise_cov=[1e-2, 4e-2])
    assert env.observation_space.shape == (2,)
    y, info = env.reset(seed=4)
    obs, _ = base.reset(seed=4)
    np.testing.assert_array_equal(info["clean_observation"], obs)  # the env's own draws are untouched
    rng = np.random.default_rng(1)
    residuals = []
    for _ in range(3000):
        a = rng.uniform(-2.0, 2.0, (1,)).astype(np.float32)
        y, _, te, tr, info = env.step(a)
        obs = base.step(a)[0]
        np.testing.assert_array_equal(info["clean_observation"], obs)
        assert info["measurement_missing"] is False
        residuals.append(y - obs[[0, 2]])
    r = np.array(residuals)
    assert (np.abs(r.mean(axis=0)) < 4 * np.sqrt(np.array([1e-2, 4e-2]) / 3000)).all()
    np.testing.assert_allclose(r.var(axis=0), [1e-2, 4e-2], rtol=0.1)  # 3000 draws: sd of the ratio ~ 2.6 %
    # the same seed gives the same noise; no seed keeps the generator going
    env2 = NoisyObservation(gym.make("Pendulum-v1"), observe=[0, 2], noise_cov=[1e-2, 4e-2])
    a, _ = env.reset(seed=9)
    b, _ = env2.reset(seed=9)
    np.testing.assert_array_equal(a, b)
    c, _ = env.reset()
    assert not np.array_equal(c, a)


def test_noisy_observation_dropout_frequency_and_callable_observe() -> None:
    from sdre_gym.wrappers import NoisyObservation

    env = NoisyObservation(gym.make("Pendulum-v1"), observe=lambda o: np.array([np.arctan2(o[1], o[0])]),
                           noise_cov=0.0, dropout=0.3)
    y, info = env.reset(seed=0)
    missing = 0
    for _ in range(4000):
        y, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
        if info["measurement_missing"]:
            assert np.isnan(y).all()
            missing += 1
        else:
            o = info["clean_observation"]
            np.testing.assert_array_equal(y, [np.arctan2(o[1], o[0])])  # zero noise: exactly the angle
    # binomial(4000, 0.3): sd = 29, so the count is within 4 sd of 1200
    assert abs(missing - 1200) < 4 * 29


def test_noisy_observation_errors_name_the_parameter() -> None:
    from sdre_gym.wrappers import NoisyObservation

    pend = gym.make("Pendulum-v1")
    with pytest.raises(ValueError, match="dropout"):
        NoisyObservation(pend, dropout=1.5)
    with pytest.raises(ValueError, match="dropout"):
        NoisyObservation(pend, dropout="often")
    with pytest.raises(ValueError, match="observe"):
        NoisyObservation(pend, observe=[0, 3])
    with pytest.raises(ValueError, match="observe"):
        NoisyObservation(pend, observe=[0.5])
    with pytest.raises(ValueError, match="noise_cov"):
        NoisyObservation(pend, observe=[0], noise_cov=-1.0)
    with pytest.raises(ValueError, match="1-D Box"):
        NoisyObservation(gym.make("FrozenLake-v1"))


def test_noisy_observation_composes_with_a_named_estimator_and_a_model() -> None:
    """A fully observed user env, made partially observed and noisy, filtered by name with a model."""
    from sdre_gym.wrappers import NoisyObservation

    class Exact(Decay):  # Decay observed without noise: the state itself
        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self.x.copy(), {}

        def step(self, action):
            super().step(action)
            return self.x.copy(), 0.0, False, False, {}

    env = EstimatedObservation(NoisyObservation(Exact(), noise_cov=0.01, dropout=0.2), "ukf",
                               model=decay_model(), prior_mean=[0.0], prior_cov=[[4.0]])
    obs, _ = env.reset(seed=3)
    errs = []
    for _ in range(400):
        obs, _, _, _, info = env.step(np.zeros(1))
        errs.append(obs[0] - info["clean_observation"][0])
    assert env.estimator.diagnostics["missing_measurements"] > 40
    assert np.sqrt(np.mean(np.square(errs[100:]))) < 0.05  # well below the measurement noise's sd 0.1
    with pytest.raises(ValueError, match="model must be an sdre_gym SDCModel"):
        EstimatedObservation(Decay(), "ukf", model="decay", prior_mean=[0.0], prior_cov=[[1.0]])
