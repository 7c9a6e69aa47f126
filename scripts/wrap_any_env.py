"""Wrap envs that sdre-gym did not write: a user's ODE, and Gymnasium's own Pendulum-v1.

The first env below is a noisy Duffing oscillator that knows nothing of sdre-gym:
it has no ``.model`` and reports no applied action. All a user provides is the
drift ``f`` and the measurement ``h``; :class:`sdre_gym.models.ODEModel` turns
them into an SDC model (``A(x)`` by the integral factorisation, Jacobians by
complex-step differentiation), and every estimator runs on that model.

The second is ``gym.make("Pendulum-v1")``, a discrete-time map with a wrapping
angle: :func:`sdre_gym.make_estimated` observes only its angle with noise, filters it
with the matching :class:`~sdre_gym.models.DiscreteModel`, and SDRE control on the
estimate holds it upright within the env's own ±2 N m; swinging freely, every filter tracks its
angle within 2x the UKF's error.

Run: ``python scripts/wrap_any_env.py``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

import sdre_gym
from agents import SDREAgent
from sdre_gym.estimators import (
    ExtendedKalmanFilter,
    ParticleFilter,
    SDREKalmanFilter,
    UnscentedKalmanFilter,
)
from sdre_gym.models import ODEModel
from sdre_gym.wrappers import EstimatedObservation

DT, PROCESS_STD, MEAS_STD = 0.01, 0.3, 0.1


def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Duffing drift x1' = x2, x2' = -0.3 x2 - x1 - x1^3 + u; batches (..., 2) and complex input work."""
    x1, x2 = x[..., 0], x[..., 1]
    return np.stack([x2, -0.3 * x2 - x1 - x1**3 + u[..., 0]], axis=-1)


def h(x: np.ndarray) -> np.ndarray:
    """Only the position is measured."""
    return x[..., :1]


class NoisyDuffing(gym.Env):
    """A user's env: Euler sub-steps plus noise on the derivative; observation y = x1 + noise."""

    def __init__(self) -> None:
        self.action_space = gym.spaces.Box(-5.0, 5.0, (1,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.x = np.array([1.5, 0.0])
        return self._measure(), {"state": self.x.copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        u = np.clip(action, -5.0, 5.0)
        for _ in range(10):
            self.x = self.x + DT / 10 * f(self.x, u)
        self.x = self.x + DT * PROCESS_STD * self.np_random.standard_normal(2)
        return self._measure(), -float(self.x @ self.x) * DT, False, False, {"state": self.x.copy()}

    def _measure(self) -> np.ndarray:
        return h(self.x) + MEAS_STD * self.np_random.standard_normal(1)


def main(steps: int = 1000, seed: int = 0) -> dict[str, Any]:
    """Run each estimator on the same noise (same seed) with damping injected on the estimate.

    :returns: per estimator, the mean squared estimation error of each state after
        the first 2 s, and the final estimation error.
    """
    model = ODEModel(f, h, n_state=2, n_action=1, n_obs=1, dt=DT, vectorized=True,
                     process_cov=PROCESS_STD**2 * np.eye(2), meas_cov=MEAS_STD**2)
    filters = {
        "sdre-kf": SDREKalmanFilter(model),
        "ekf": ExtendedKalmanFilter(model),
        "pf": ParticleFilter(model, n_particles=500),
        "ukf": UnscentedKalmanFilter(model),
    }
    results = {}
    for name, estimator in filters.items():
        # The user does not know the initial state (1.5, 0): start at the origin, P0 = I.
        env = EstimatedObservation(NoisyDuffing(), estimator, prior_mean=[0.0, 0.0], prior_cov=np.eye(2))
        obs, info = env.reset(seed=seed)
        errors = []
        for _ in range(steps):
            obs, reward, terminated, truncated, info = env.step(np.array([-1.0 * obs[1]]))
            errors.append(info["estimation_error"])
        errors = np.array(errors)
        settled = errors[int(2.0 / DT):]
        results[name] = {"mse_after_2s": (settled**2).mean(axis=0).tolist(), "final_error": errors[-1].tolist()}
    for name, res in results.items():
        print(f"{name:8s} MSE after 2 s (x1, x2): {res['mse_after_2s'][0]:.2e}, {res['mse_after_2s'][1]:.2e}"
              f"   (measurement noise variance {MEAS_STD**2:.0e})")
    return results


def pendulum_v1(seeds: int = 10, estimator: str = "sdre-kf") -> list[float]:
    """Gymnasium's Pendulum-v1, only its angle observed (noise 0.05 rad), SDRE control on the estimate
    from a start within 0.3 rad of upright; returns the final |angle| of each seeded episode (rad)."""
    env = sdre_gym.make_estimated("Pendulum-v1", observe="angle", noise_std=0.05, estimator=estimator)
    agent = SDREAgent.for_env(env)  # the model comes from the estimator; the bounds are the env's ±2 N m
    final = []
    for seed in range(seeds):
        obs, info = env.reset(seed=seed, options={"x_init": 0.3, "y_init": 0.0})
        for _ in range(200):  # 10 s
            action, _ = agent.predict(obs)
            obs, reward, terminated, truncated, info = env.step(action.astype(np.float32))
        final.append(abs(float(np.remainder(env.unwrapped.state[0] + np.pi, 2 * np.pi) - np.pi)))
    print(f"Pendulum-v1, {estimator} + SDRE: final |angle| below 0.1 rad in "
          f"{sum(a < 0.1 for a in final)} of {seeds} episodes")
    return final


def track_pendulum_v1(seeds: int = 10, estimators: tuple[str, ...] = ("ukf", "sdre-kf", "dekf", "pf")
                      ) -> dict[str, float]:
    """Pendulum-v1 swinging freely from the env's whole start range under small random torques, only its
    angle observed (noise 0.05 rad); returns each estimator's RMS angle error over steps 100..299 of all
    seeded episodes (rad), every filter with the model's own noise."""
    rms = {}
    for name in estimators:
        errors = []
        for seed in range(seeds):
            env = sdre_gym.make_estimated("Pendulum-v1", observe="angle", noise_std=0.05, estimator=name)
            obs, info = env.reset(seed=seed, options={"x_init": np.pi, "y_init": 1.0})
            torques = np.random.default_rng(seed).uniform(-0.3, 0.3, (300, 1)).astype(np.float32)
            for k in range(300):
                obs, reward, terminated, truncated, info = env.step(torques[k])
                if k >= 100:  # the angle error, wrapped: the env keeps its angle unwrapped
                    errors.append(np.remainder(obs[0] - env.unwrapped.state[0] + np.pi, 2 * np.pi) - np.pi)
        rms[name] = float(np.sqrt(np.mean(np.square(errors))))
    print("Pendulum-v1, RMS angle error: " + ", ".join(f"{k} {v:.4f} rad ({v / rms[estimators[0]]:.2f}x)"
                                                       for k, v in rms.items()))
    return rms


if __name__ == "__main__":
    main()
    pendulum_v1()
    track_pendulum_v1()
