"""The particle filter and the UKF on a discrete model with an angle state and an angle output.

Gymnasium's own ``Pendulum-v1`` is the reference (its state is the env's, never simulated here):
its angle is observed with noise through ``NoisyObservation`` and filtered by
``EstimatedObservation`` on :func:`sdre_gym.models.gymnasium.pendulum_v1`. The measured angle is
wrapped to (-pi, pi] and the runs start near +-pi, so the innovations cross the wrap: a filter that
formed ``y - h(x)`` without the model's ``res_y`` sees jumps of 2 pi there.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from sdre_gym.models import DiscreteModel
from sdre_gym.models.gymnasium import angle_of_pendulum_v1, pendulum_v1
from sdre_gym.wrappers import EstimatedObservation, NoisyObservation

MEAS_STD = 0.05


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.remainder(np.asarray(a) + math.pi, 2.0 * math.pi) - math.pi


def _track(kind: str, model: DiscreteModel, seed: int, steps: int = 300) -> np.ndarray:
    """Wrapped angle errors ``(steps,)`` of the estimate against the env's state, from a start near
    +-pi (the upright's opposite side: the angle hangs around the wrap), small random torques."""
    env = NoisyObservation(gym.make("Pendulum-v1"), observe=angle_of_pendulum_v1, noise_cov=MEAS_STD**2)
    kwargs = {"n_particles": 400} if kind == "pf" else {}
    env = EstimatedObservation(env, kind, model=model, prior_mean=[0.0, 0.0], prior_cov=np.eye(2),
                               estimator_kwargs=kwargs)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    x0 = np.array([math.pi * rng.choice([-1.0, 1.0]) + rng.uniform(-0.2, 0.2), rng.uniform(-0.5, 0.5)])
    env.unwrapped.state = x0.copy()
    env.estimator.reset(x0 + [0.05, 0.1], np.diag([0.1**2, 0.2**2]), seed=seed)
    err = np.empty(steps)
    for t in range(steps):
        obs, *_ = env.step(rng.uniform(-0.3, 0.3, size=1).astype(np.float32))
        err[t] = _wrap(obs[0] - env.unwrapped.state[0])
    return err


@pytest.mark.parametrize("kind", ["ukf", "pf"])
def test_filters_track_gymnasium_pendulum_across_the_wrap(kind: str) -> None:
    errs = np.concatenate([_track(kind, pendulum_v1(meas_std=MEAS_STD), seed) for seed in (0, 1)])
    rms = float(np.sqrt(np.mean(errs[np.r_[50:300, 350:600]] ** 2)))  # after a transient
    assert rms < 0.6 * MEAS_STD, rms


def test_without_angle_residuals_the_innovation_is_corrupted() -> None:
    """One step at the wrap: the estimate at ``pi - 0.01``, the angle measured at ``-pi + 0.01``. With
    the model's ``res_y`` the UKF moves to the measured side; the same map and measurement
    without ``angle_outputs`` sees a 2 pi innovation (the check that the filters use ``res_y``)."""
    from sdre_gym.estimators import UnscentedKalmanFilter

    m = pendulum_v1(meas_std=MEAS_STD)
    plain = DiscreteModel(m._F, m.h, n_state=2, n_action=1, n_obs=1, dt=m.dt, process_cov=m.step_cov,
                          meas_cov=m.meas_cov, angle_states=(0,), angle_outputs=())
    x0, P0, y = np.array([math.pi - 0.01, 0.0]), np.diag([0.1**2, 0.1**2]), np.array([-math.pi + 0.01])
    true = m.flow(x0, np.zeros(1))[0] + 0.02  # where the measurement says the angle is, near pi
    errors = {}
    for name, model in (("angles", m), ("plain", plain)):
        ukf = UnscentedKalmanFilter(model)
        ukf.reset(x0, P0)
        errors[name] = abs(float(_wrap(ukf.update(np.zeros(1), y)[0] - true)))
    assert errors["angles"] < MEAS_STD and errors["plain"] > MEAS_STD, errors  # deterministic


def test_whole_turns_of_an_angle_state_change_neither_the_sdc_matrices_nor_the_sdre_action() -> None:
    """Pendulum-v1 keeps its angle unwrapped: after a revolution the upright is theta = 2 pi. The SDC
    matrices (the integral factorisation about the target), the SDRE and LQR actions and the SDRE-KF's
    gain must read theta = 2 pi k + 0.1 as 0.1 rad from upright. Before the fix the factorisation
    integrated the Jacobian over the whole turn (A[1, 0] of 0.012 instead of 0.75) and the controller
    pushed with the full torque (the wrong way at -2 pi + 0.1) to unwind the turn."""
    from agents import LQRAgent, SDREAgent
    from sdre_gym.estimators import SDREKalmanFilter

    model = pendulum_v1()
    sdre, lqr = SDREAgent(model), LQRAgent(model)
    near = np.array([0.1, -0.2])
    for k in (-2, -1, 1, 3):
        turned = near + [2.0 * math.pi * k, 0.0]
        np.testing.assert_allclose(model.A(turned), model.A(near), rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.C(turned), model.C(near), rtol=0, atol=1e-12)
        np.testing.assert_allclose(model.error(turned), near, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sdre.predict(turned)[0], sdre.predict(near)[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(lqr.predict(turned)[0], lqr.predict(near)[0], rtol=0, atol=1e-9)
        batch = np.stack([near, turned])
        u = sdre.predict(batch)[0]
        assert u[0, 0] == pytest.approx(u[1, 0], abs=1e-9)
    assert abs(sdre.predict(near)[0][0]) < 2.0  # not saturated: the reference is a real small-angle action
    est = {}
    for k in (0, 2):
        f = SDREKalmanFilter(model)
        f.reset(near + [2.0 * math.pi * k, 0.0], np.eye(2))
        est[k] = (f.update(np.array([0.5]), np.array([0.12])).copy(), f.gain.copy())
    np.testing.assert_allclose(est[2][1], est[0][1], rtol=0, atol=1e-12)  # the same gain
    np.testing.assert_allclose(est[2][0] - est[0][0], [4.0 * math.pi, 0.0], rtol=0, atol=1e-9)
