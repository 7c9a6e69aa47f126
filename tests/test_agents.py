"""SDRE and LQR agents, and evaluate()."""

from __future__ import annotations

import math

import control
import gymnasium as gym
import numpy as np
import pytest

import sdre_gym  # noqa: F401  (registers the envs)
from agents import LQRAgent, SDREAgent, evaluate, summarize
from agents.evaluation import DEFAULT_SETTLE_TOL
from sdre_gym.models import ODEModel, PendulumModel, VanDerPolModel
from sdre_gym.riccati import lqr_gain

ENV_IDS = ["SDREPendulum-v0", "SDREVanDerPol-v0"]

A_LIN = np.array([[0.0, 1.0], [2.0, -0.4]])
B_LIN = np.array([[0.3], [1.1]])


def linear_model() -> ODEModel:
    return ODEModel(lambda x, u: A_LIN @ x + B_LIN @ u, lambda x: x[:1], n_state=2, n_action=1, n_obs=1,
                    Q=np.diag([3.0, 1.0]), R=0.2, vectorized=False)


def test_sdre_equals_lqr_on_a_linear_model():
    model = linear_model()
    K_ref, _, _ = control.lqr(A_LIN, B_LIN, model.Q, model.R)
    agent = SDREAgent(model, clip=False)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((20, 2))
    np.testing.assert_allclose(agent.gain(x), np.broadcast_to(K_ref, (20, 1, 2)), rtol=1e-9)
    np.testing.assert_allclose(agent.predict(x)[0], -x @ K_ref.T, rtol=1e-9)
    np.testing.assert_allclose(LQRAgent(model, clip=False).predict(x)[0], -x @ K_ref.T, rtol=1e-9)


@pytest.mark.parametrize("cls", [PendulumModel, VanDerPolModel])
def test_fast_path_equals_general_path(cls):
    model = cls()
    agent = SDREAgent(model, clip=False)
    rng = np.random.default_rng(1)
    x = model.x_target + rng.uniform(-1.5, 1.5, (50, 2))
    x[0, 0] = model.x_target[0]
    general = np.array([-lqr_gain(model.A(xi), model.B(xi), model.Q, model.R, method="scipy")[0]
                        @ (xi - model.x_target) for xi in x])
    single = np.array([agent.predict(xi)[0] for xi in x])
    batch = agent.predict(x)[0]
    np.testing.assert_allclose(single, general, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(batch, single, rtol=1e-12, atol=1e-14)
    assert agent.diagnostics["fallback_steps"] == 0


def test_vanderpol_gain_vanishes_where_uncontrollable():
    agent = SDREAgent(VanDerPolModel())
    for x2 in (-1.0, 0.0, 2.0):
        np.testing.assert_array_equal(agent.gain(np.array([0.0, x2])), 0.0)
        assert agent.predict(np.array([0.0, x2]))[0].shape == (1,)
    # continuity: the gain goes smoothly to zero
    k_small = agent.gain(np.array([1e-6, 0.5]))
    assert np.all(np.isfinite(k_small)) and np.abs(k_small).max() < 1e-4
    assert agent.diagnostics["fallback_steps"] == 0


class UnstableCompanion(VanDerPolModel):
    """x1' = x2, x2' = x1 + (1 - x1^2) u: unstable A, and B = 0 at x1 = +-1 (not stabilisable there)."""

    def f(self, x, u):
        x, u = np.asarray(x, float), np.asarray(u, float)
        return np.stack([x[..., 1], x[..., 0] + (1 - x[..., 0] ** 2) * u[..., 0]], axis=-1)

    def A(self, x):
        out = np.zeros(np.shape(x)[:-1] + (2, 2))
        out[..., 0, 1] = 1.0
        out[..., 1, 0] = 1.0
        return out

    def B(self, x):
        out = np.zeros(np.shape(x)[:-1] + (2, 1))
        out[..., 1, 0] = 1 - np.asarray(x)[..., 0] ** 2
        return out

    def companion_coeffs(self, x):
        x1 = np.asarray(x, float)[..., 0]
        return np.ones_like(x1), np.zeros_like(x1), 1 - x1**2

    def companion_coeffs_scalar(self, x0, x1):
        return 1.0, 0.0, 1 - x0 * x0

    def jac_x(self, x, u):
        J = self.A(x)
        J[..., 1, 0] += -2 * np.asarray(x)[..., 0] * np.asarray(u)[..., 0]
        return J

    def jac_u(self, x, u):
        return self.B(x)


def test_unstabilisable_state_falls_back_on_target_lqr():
    model = UnstableCompanion()
    agent = SDREAgent(model, clip=False)
    K_target = lqr_gain(model.A(model.x_target), model.B(model.x_target), model.Q, model.R)[0]
    x_bad = np.array([1.0, 0.3])
    np.testing.assert_allclose(agent.gain(x_bad), K_target)
    np.testing.assert_allclose(agent.predict(x_bad)[0], -K_target @ x_bad)
    assert agent.diagnostics["fallback_steps"] == 2
    batch = np.array([[1.0, 0.3], [0.5, 0.0], [-1.0, 1.0]])
    u = agent.predict(batch)[0]
    assert np.all(np.isfinite(u))
    np.testing.assert_allclose(u[[0, 2]], -batch[[0, 2]] @ K_target.T)
    assert agent.diagnostics["fallback_steps"] == 4
    # away from x1 = +-1 the SDRE gain is used
    np.testing.assert_allclose(u[1], -lqr_gain(model.A(batch[1]), model.B(batch[1]), model.Q, model.R)[0] @ batch[1])


def test_clipping_and_shapes():
    env = gym.make("SDREPendulum-v0")
    agent = SDREAgent.for_env(env)
    far = np.array([np.pi + 2.5, 5.0])
    u = agent.predict(far)[0]
    assert u.shape == (1,) and abs(u[0]) <= env.action_space.high[0]
    assert np.abs(SDREAgent.for_env(env, clip=False).predict(far)[0]).max() > 0
    assert agent.predict(np.stack([far, far]))[0].shape == (2, 1)
    assert agent.predict(np.concatenate([far, [0.1, 0.1]]))[0].shape == (1,)  # variances ignored
    with pytest.raises(ValueError, match="observation must have shape"):
        agent.predict(np.zeros(1))
    with pytest.raises(ValueError, match="observation must be finite"):
        agent.predict(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="SDCModel"):
        SDREAgent.for_env(gym.make("Pendulum-v1"))


class OracleObservation(gym.ObservationWrapper):
    """Test helper: observe the true state."""

    def __init__(self, env):
        super().__init__(env)
        n = env.unwrapped.model.n_state
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)

    def observation(self, observation):
        return self.env.unwrapped.state.copy()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_full_state_sdre_stabilises_and_evaluate_reports(env_id):
    env = OracleObservation(gym.make(env_id))
    sdre = evaluate(SDREAgent.for_env(env), env, n_episodes=3, seed=10)
    for m in sdre:
        assert m.length == 1000 and not m.terminated
        assert m.final_error < 0.1
        assert math.isfinite(m.settling_time) and m.settling_time < 6.0
        assert m.peak_control < env.action_space.high[0]  # the documented bound does not saturate
        np.testing.assert_allclose(m.cost, -m.episode_return, rtol=1e-9)
        assert all(math.isnan(v) for v in m.est_mse)  # no estimator: no estimation error
    s = summarize(sdre)
    assert s["cost"]["n"] == 3 and s["cost"]["ci95"][0] <= s["cost"]["mean"] <= s["cost"]["ci95"][1]
    lqr = evaluate(LQRAgent.for_env(env), env, n_episodes=3, seed=10)
    assert [m.seed for m in lqr] == [10, 11, 12]
    # the same seeds give the same noise: re-running is bit-identical
    again = evaluate(SDREAgent.for_env(env), env, n_episodes=3, seed=10)
    assert [m.cost for m in again] == [m.cost for m in sdre]


def test_evaluate_accepts_a_stable_baselines3_model():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    env = OracleObservation(gym.make("SDREVanDerPol-v0"))
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, seed=0, device="cpu")
    out = evaluate(model, env, n_episodes=2, seed=0, max_steps=50)
    assert len(out) == 2 and all(m.length == 50 for m in out)
    assert all(math.isfinite(m.episode_return) for m in out)


def test_evaluate_validates_arguments():
    env = gym.make("SDREPendulum-v0")
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate(SDREAgent.for_env(env), env, n_episodes=0)
    with pytest.raises(ValueError, match="settle_tol"):
        evaluate(SDREAgent.for_env(env), env, settle_tol=-1.0)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sdre_on_the_sdre_kf_estimate_stabilises_under_noise(env_id):
    """The paper's nonlinear LQG: SDRE control on the SDRE-KF estimate, paper tuning, 10 s, 5 seeds.

    Documented bound: final error norm below 0.2 (the settling band), and the
    time-averaged squared error of the last 2 s below 0.01.
    """
    from sdre_gym.estimators import paper_tuning
    from sdre_gym.wrappers import EstimatedObservation

    env = EstimatedObservation(gym.make(env_id), "sdre-kf", estimator_kwargs=paper_tuning(env_id, "sdre-kf"))
    agent = SDREAgent.for_env(env)
    target = env.unwrapped.model.x_target
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        errs = []
        for _ in range(1000):
            obs, _, terminated, truncated, info = env.step(agent.predict(obs)[0])
            errs.append(np.sum((info["state"] - target) ** 2))
            assert not terminated
        assert truncated
        assert np.sqrt(errs[-1]) < DEFAULT_SETTLE_TOL
        assert np.mean(errs[-200:]) < 0.01


def test_json_safe_makes_strict_json():
    import json

    from agents.evaluation import json_safe

    data = {"a": [1.0, math.nan, math.inf], "b": np.float64(-math.inf), "c": np.arange(2), "d": (0.5,)}
    text = json.dumps(json_safe(data), allow_nan=False)
    assert json.loads(text) == {"a": [1.0, None, None], "b": None, "c": [0, 1], "d": [0.5]}
