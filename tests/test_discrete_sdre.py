"""Discrete-time SDRE: the SDRE-KF, the DEKF and SDRE/LQR control on a DiscreteModel.

References: filterpy's KalmanFilter, scipy's discrete Riccati solver, python-control's
``dlqr``, and Gymnasium's own Pendulum-v1 env.
"""

from __future__ import annotations

import math

import control
import gymnasium as gym
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.linalg import solve_discrete_are

from agents.sdre import LQRAgent, SDREAgent
from sdre_gym.estimators.ekf import DiscreteExtendedKalmanFilter, ExtendedKalmanFilter
from sdre_gym.estimators.sdre_kf import SDREKalmanFilter
from sdre_gym.models import DiscreteModel
from sdre_gym.models.gymnasium import angle_of_pendulum_v1, pendulum_v1
from sdre_gym.wrappers import EstimatedObservation, NoisyObservation

A_LIN = np.array([[1.0, 0.1], [-0.2, 0.95]])
B_LIN = np.array([[0.005], [0.1]])
C_LIN = np.array([[1.0, 0.0]])
STEP_COV = np.array([[2e-4, 5e-5], [5e-5, 1e-3]])
MEAS_COV = np.array([[0.04]])
DT = 0.1


def linear_model() -> DiscreteModel:
    """``x' = A x + B u + w``, ``y = C x + v`` with a non-unit step (``dt = 0.1``)."""
    return DiscreteModel(
        lambda x, u: A_LIN @ x + B_LIN @ u, lambda x: C_LIN @ x, n_state=2, n_action=1, n_obs=1, dt=DT,
        process_cov=STEP_COV, meas_cov=MEAS_COV, jac_x=lambda x, u: A_LIN, jac_u=lambda x, u: B_LIN,
        jac_h=lambda x: C_LIN, Q=(1.0, 0.5), R=0.2,
    )


def filterpy_kf(x0: np.ndarray, P0: np.ndarray) -> KalmanFilter:
    kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
    kf.F, kf.B, kf.H, kf.Q, kf.R = A_LIN.copy(), B_LIN.copy(), C_LIN.copy(), STEP_COV.copy(), MEAS_COV.copy()
    kf.x, kf.P = x0.copy(), P0.copy()
    return kf


# ------------------------------------------------------------------------------------ filters
def test_sdre_kf_on_a_linear_map_is_the_steady_state_kalman_filter() -> None:
    model = linear_model()
    est = SDREKalmanFilter(model)
    np.testing.assert_allclose(est.process_cov * DT**2, STEP_COV, rtol=1e-12)
    x0 = np.array([0.5, -0.3])
    est.reset(x0, np.eye(2))
    # filterpy's filter run to its steady state gives the reference gain and predicted covariance
    kf = filterpy_kf(np.zeros(2), np.eye(2))
    for _ in range(3000):
        kf.predict()
        kf.update(np.zeros(1))
    P_ref = solve_discrete_are(A_LIN.T, C_LIN.T, STEP_COV, MEAS_COV)
    rng = np.random.default_rng(3)
    x = x0.copy()
    for _ in range(10):
        u, y = rng.normal(size=1), rng.normal(size=1)
        x_pred = A_LIN @ x + B_LIN @ u
        x = x_pred + kf.K @ (y - C_LIN @ x_pred)
        np.testing.assert_allclose(est.update(u, y), x, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(est.gain, kf.K, rtol=1e-8)
        np.testing.assert_allclose(est.cov, P_ref, rtol=1e-8)
    assert est.diagnostics["riccati_failures"] == 0


def test_dekf_on_a_linear_map_is_filterpys_kalman_filter_step_for_step() -> None:
    model = linear_model()
    x0, P0 = np.array([0.2, 0.1]), np.diag([0.5, 0.3])
    est = DiscreteExtendedKalmanFilter(model)
    est.reset(x0, P0)
    kf = filterpy_kf(x0, P0)
    rng = np.random.default_rng(4)
    for _ in range(25):
        u, y = rng.normal(size=1), rng.normal(size=1)
        kf.predict(u=u)
        kf.update(y)
        np.testing.assert_allclose(est.update(u, y), kf.x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(est.cov, kf.P, rtol=1e-10, atol=1e-14)


def test_continuous_ekf_refuses_a_discrete_model() -> None:
    with pytest.raises(ValueError, match="ExtendedKalmanFilter is a continuous-time filter.*'dekf'.*DiscreteModel"):
        ExtendedKalmanFilter(linear_model())


def test_discrete_sdre_kf_rejects_substeps() -> None:
    with pytest.raises(ValueError, match="substeps"):
        SDREKalmanFilter(linear_model(), substeps=2)


@pytest.mark.parametrize("cls", [SDREKalmanFilter, DiscreteExtendedKalmanFilter])
def test_angle_innovation_is_wrapped(cls: type) -> None:
    """An estimate just below +pi and a measurement just above -pi are 0.02 rad apart, not 2 pi."""
    model = pendulum_v1(meas_std=0.05)
    est = cls(model)
    est.reset(np.array([math.pi - 0.01, 0.0]), np.diag([0.01, 0.01]))
    x_pred = model.flow(np.array([math.pi - 0.01, 0.0]), np.zeros(1))
    y = np.array([math.remainder(x_pred[0] + 0.02, 2 * math.pi)])  # wrapped to just above -pi
    assert y[0] < 0.0
    x = est.update(np.zeros(1), y)
    assert abs(x[0] - x_pred[0]) < 0.02 and abs(x[1] - x_pred[1]) < 1.0


def test_dekf_uses_the_maps_jacobian() -> None:
    """On the pendulum map the DEKF's covariance prediction is F P F' + Q_d with F = dF/dx."""
    model = pendulum_v1(meas_std=0.05)
    x0, P0 = np.array([0.4, -0.5]), np.diag([0.02, 0.05])
    est = DiscreteExtendedKalmanFilter(model)
    est.reset(x0, P0)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x, kf.P = model.flow(x0, np.array([0.3])), P0.copy()
    F = model.jac_x(x0, np.array([0.3]))
    kf.P = F @ P0 @ F.T + model.step_cov
    kf.H, kf.R = np.array([[1.0, 0.0]]), np.array([[0.05**2]])
    y = np.array([kf.x[0] + 0.01])
    kf.update(y)
    np.testing.assert_allclose(est.update(np.array([0.3]), y), kf.x, rtol=1e-12)
    np.testing.assert_allclose(est.cov, kf.P, rtol=1e-10)


# ------------------------------------------------------------------------------------ control
def test_sdre_agent_on_a_linear_map_is_the_discrete_lqr() -> None:
    model = linear_model()
    K_ref, _, _ = control.dlqr(A_LIN, B_LIN, model.Q, model.R)
    agent = SDREAgent(model, clip=False)
    X = np.random.default_rng(5).normal(size=(6, 2))
    np.testing.assert_allclose(agent.gain(X), np.broadcast_to(K_ref, (6, 1, 2)), rtol=1e-8)
    np.testing.assert_allclose(agent.predict(X)[0], -X @ K_ref.T, rtol=1e-8)
    np.testing.assert_allclose(agent.fallback_gain, K_ref, rtol=1e-8)
    np.testing.assert_allclose(LQRAgent(model).K, K_ref, rtol=1e-8)
    assert agent.diagnostics["fallback_steps"] == 0


def test_discrete_sdre_falls_back_where_the_dare_fails() -> None:
    """A state where B(x) = 0 and A(x) is unstable has no stabilising solution: the fallback
    gain (the discrete LQR at the target) is applied and counted."""
    def F(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([1.1 * x[0] + 0.1 * x[1], x[1] + 0.1 * math.cos(x[0]) * u[0]])

    model = DiscreteModel(F, lambda x: x[:1].copy(), n_state=2, n_action=1, n_obs=1)
    agent = SDREAgent(model)
    K_ref, _, _ = control.dlqr(model.jac_x(np.zeros(2), np.zeros(1)), model.jac_u(np.zeros(2), np.zeros(1)),
                               model.Q, model.R)
    np.testing.assert_allclose(agent.gain(np.array([math.pi / 2, 0.0])), K_ref, rtol=1e-8)
    assert agent.diagnostics["fallback_steps"] == 1


def test_sdre_on_the_sdre_kf_holds_gymnasiums_pendulum_up() -> None:
    """Pendulum-v1 with only a noisy angle: SDRE control on the discrete SDRE-KF's estimate keeps
    the pendulum upright from |theta| <= 0.3 rad in at least 29 of 30 episodes of 200 steps."""
    model = pendulum_v1(meas_std=0.05)
    env = NoisyObservation(gym.make("Pendulum-v1"), observe=angle_of_pendulum_v1, noise_cov=0.05**2)
    env = EstimatedObservation(env, "sdre-kf", model=model, prior_mean=[0.0, 0.0],
                               prior_cov=np.diag([0.3**2, 0.1]))
    agent = SDREAgent(model)
    np.testing.assert_array_equal(agent.action_high, [2.0])
    up = 0
    for seed in range(30):
        obs, _ = env.reset(seed=seed, options={"x_init": 0.3, "y_init": 0.0})
        for _ in range(200):
            obs, _, terminated, truncated, _ = env.step(agent.predict(obs)[0])
            if terminated or truncated:
                break
        theta = float(env.unwrapped.state[0])
        up += abs(math.remainder(theta, 2 * math.pi)) < 0.1
    env.close()
    assert up >= 29, f"upright in {up} of 30 episodes"
