"""Discrete-time models and the models of Gymnasium's own tasks, checked against the envs themselves."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sdre_gym.models import DiscreteModel
from sdre_gym.models.gymnasium import angle_of_pendulum_v1, mountain_car_continuous, pendulum_v1


def test_pendulum_v1_model_reproduces_the_env_step_for_step() -> None:
    model = pendulum_v1()
    env = gym.make("Pendulum-v1").unwrapped
    rng = np.random.default_rng(0)
    for ep in range(3):
        env.reset(seed=ep, options={"x_init": np.pi, "y_init": 8.0})
        for _ in range(400):
            a = rng.uniform(-3.0, 3.0, (1,)).astype(np.float32)  # beyond the bound: the clip is reproduced
            x = env.state.copy()
            env.step(a)
            np.testing.assert_array_equal(model.flow(x, a.astype(np.float64)), env.state)
    assert model.time_model == "discrete" and model.angle_states == (0,) and model.angle_outputs == (0,)
    obs = env._get_obs()
    np.testing.assert_allclose(angle_of_pendulum_v1(obs), [np.arctan2(np.sin(env.state[0]), np.cos(env.state[0]))],
                               atol=1e-6)


def test_mountain_car_model_reproduces_the_env_step_for_step() -> None:
    model = mountain_car_continuous()
    env = gym.make("MountainCarContinuous-v0").unwrapped
    rng = np.random.default_rng(1)
    for ep in range(3):
        env.reset(seed=ep)
        for _ in range(600):
            a = rng.uniform(-1.5, 1.5, (1,)).astype(np.float32)
            x = env.state.astype(np.float64)
            env.step(a)
            np.testing.assert_array_equal(model.flow(x, a.astype(np.float64)), env.state.astype(np.float64))


@pytest.mark.parametrize("make", [pendulum_v1, mountain_car_continuous])
def test_the_sdc_form_of_a_map_is_exact_away_from_its_clips(make) -> None:
    model = make()
    rng = np.random.default_rng(2)
    xt = model.x_target
    for _ in range(20):
        x = xt + rng.normal(scale=[0.3, 0.3] if make is pendulum_v1 else [0.05, 0.005])
        u = rng.uniform(-0.3, 0.3, (1,))
        lhs = model.A(x) @ (x - xt) + model.B(x) @ u
        np.testing.assert_allclose(lhs, model.flow(x, u) - xt, atol=1e-6 if make is mountain_car_continuous else 1e-10)


def test_discrete_model_noise_convention_and_errors() -> None:
    def F(x, u):
        return np.array([x[0] + 0.1 * x[1], 0.9 * x[1] + 0.1 * u[0]])

    m = DiscreteModel(F, lambda x: x[:1], n_state=2, n_action=1, n_obs=1, dt=0.1, process_cov=[1e-4, 4e-4])
    np.testing.assert_allclose(m.step_cov, np.diag([1e-4, 4e-4]))
    np.testing.assert_allclose(m.process_cov * m.dt**2, m.step_cov)  # the library's dt^2 Sigma_w per step
    np.testing.assert_array_equal(m.flow(np.array([1.0, 2.0]), np.array([0.5])), F(np.array([1.0, 2.0]), [0.5]))
    np.testing.assert_allclose(m.A(np.array([1.0, 2.0])), [[1.0, 0.1], [0.0, 0.9]])
    with pytest.raises(ValueError, match="fixed point"):
        DiscreteModel(lambda x, u: x + 1.0, lambda x: x[:1], n_state=2, n_action=1, n_obs=1)
    with pytest.raises(ValueError, match=r"F\(x, u\) must return shape \(2,\)"):
        DiscreteModel(lambda x, u: x[:1], lambda x: x[:1], n_state=2, n_action=1, n_obs=1)
    with pytest.raises(ValueError, match="finite"):
        DiscreteModel(lambda x, u: x * np.nan, lambda x: x[:1], n_state=2, n_action=1, n_obs=1)
    with pytest.raises(ValueError, match="substeps must be 1"):
        m.flow(np.zeros(2), np.zeros(1), substeps=2)
