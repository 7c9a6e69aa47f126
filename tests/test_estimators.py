"""Tests of the estimators (sdre_gym.estimators): reductions to the linear case, cross-checks
against filterpy and python-control, closed-loop accuracy and consistency on the paper systems,
the particle filter's seeding and degeneracy handling, the SDRE-KF's held-gain fallback, and
input validation."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from sdc_test_models import HalfBlindModel

import sdre_gym  # noqa: F401  (registers the envs)
from sdre_gym.estimators import (
    ESTIMATORS,
    DiscreteExtendedKalmanFilter,
    ExtendedKalmanFilter,
    ParticleFilter,
    SDREKalmanFilter,
    UnscentedKalmanFilter,
    make_estimator,
    paper_tuning,
)
from sdre_gym.estimators import sdre_kf as sdre_kf_module
from sdre_gym.estimators.ekf import flow_jacobian
from sdre_gym.estimators.pf import heun_columns, heun_flow, systematic_resample_indices
from sdre_gym.estimators.sdre_kf import companion_filter_gain, companion_observable
from sdre_gym.models import ODEModel, PendulumModel, VanDerPolModel, numerical_jacobian
from sdre_gym.models.base import SDCModel
from sdre_gym.riccati import RiccatiError, is_observable, kalman_gain, lqr_gain
from sdre_gym.wrappers import EstimatedObservation

REPO_ROOT = Path(__file__).resolve().parents[1]
NAMES = list(ESTIMATORS)
ENV_IDS = {"pendulum": "SDREPendulum-v0", "vanderpol": "SDREVanDerPol-v0"}
MEAS_VAR = 0.01  # the envs' measurement-noise variance


# ------------------------------------------------------------------------------ test models
class LinearModel(SDCModel):
    """``x' = A x + B u``, ``y = C x`` with constant matrices (target 0)."""

    def __init__(self, A: Any, B: Any, C: Any, *, companion: bool = False, **kwargs: Any) -> None:
        self._A, self._B, self._C = (np.asarray(M, dtype=np.float64) for M in (A, B, C))
        self.n_state, self.n_action = self._B.shape
        self.n_obs = self._C.shape[0]
        self.companion_form = companion
        n, m = self.n_state, self.n_action
        super().__init__(
            dt=kwargs.pop("dt", 0.01), process_cov=kwargs.pop("process_cov", 0.01 * np.eye(n)),
            meas_cov=kwargs.pop("meas_cov", 0.01 * np.eye(self.n_obs)), Q=np.eye(n), R=np.eye(m),
            x_target=np.zeros(n), state_low=-np.inf, state_high=np.inf, action_low=-1e9, action_high=1e9,
        )

    def f(self, x, u):
        return np.asarray(x) @ self._A.T + np.asarray(u) @ self._B.T

    def h(self, x):
        return np.asarray(x) @ self._C.T

    def A(self, x):
        return np.broadcast_to(self._A, np.shape(x)[:-1] + self._A.shape).copy()

    def B(self, x):
        return np.broadcast_to(self._B, np.shape(x)[:-1] + self._B.shape).copy()

    def C(self, x):
        return np.broadcast_to(self._C, np.shape(x)[:-1] + self._C.shape).copy()

    def jac_x(self, x, u):
        return self.A(x)

    def jac_u(self, x, u):
        return self.B(x)

    def jac_h(self, x):
        return self.C(x)


COMPANION = dict(A=[[0.0, 1.0], [-2.0, -0.5]], B=[[0.0], [1.0]], C=[[1.0, 0.0]])
GENERAL = dict(A=[[-1.0, 1.0, 0.0], [0.0, -2.0, 1.0], [1.0, 0.0, -0.5]], B=[[0.0], [0.0], [1.0]],
               C=[[1.0, 0.5, 0.0]])


def linear_ode_model(A, B, C, **kwargs) -> ODEModel:
    A, B, C = (np.asarray(M, dtype=np.float64) for M in (A, B, C))
    return ODEModel(lambda x, u: A @ x + B @ u, lambda x: C @ x, n_state=A.shape[0], n_action=B.shape[1],
                    n_obs=C.shape[0], **kwargs)


def lqe(A, C, W, V) -> tuple[np.ndarray, np.ndarray]:
    control = pytest.importorskip("control")
    L, P, _ = control.lqe(np.asarray(A), np.eye(len(A)), np.asarray(C), W, V)
    return np.asarray(L), np.asarray(P)


def simulate(model: SDCModel, steps: int, seed: int, x0: Any, u_scale: float = 0.5):
    """Open-loop data ``(u_k, y_{k+1}, x_{k+1})`` with the env's noise convention."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, dtype=np.float64)
    Gw = np.linalg.cholesky(model.process_cov + 1e-300 * np.eye(model.n_state))
    Gv = np.linalg.cholesky(model.meas_cov)
    us, ys, xs = [], [], []
    for k in range(steps):
        u = np.array([u_scale * np.sin(0.05 * k)])
        x = model.flow(x, u) + model.dt * Gw @ rng.standard_normal(model.n_state)
        us.append(u)
        ys.append(model.h(x) + Gv @ rng.standard_normal(model.n_obs))
        xs.append(x)
    return us, ys, xs


# ------------------------------------------------------------------ linear reductions
@pytest.mark.parametrize("kind", ["companion", "general"])
def test_sdre_kf_reduces_to_the_steady_state_kalman_filter(kind: str) -> None:
    mats = COMPANION if kind == "companion" else GENERAL
    n = len(mats["A"])
    W = np.diag(np.arange(1.0, n + 1)) * 0.05 + 0.01
    R = np.array([[0.02]])
    model = (LinearModel(**mats, companion=True) if kind == "companion" else linear_ode_model(**mats))
    est = SDREKalmanFilter(model, process_cov=W, meas_cov=R)
    assert est._fast is (kind == "companion")
    est.reset(np.ones(n), np.eye(n))
    L_ref, P_ref = lqe(mats["A"], mats["C"], W, R * model.dt)  # matching intensities: R_c = R dt
    np.testing.assert_allclose(est.gain, L_ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(est.cov, P_ref, rtol=1e-8, atol=1e-14)
    us, ys, _ = simulate(model, 50, 0, np.ones(n))
    for u, y in zip(us, ys, strict=True):
        est.update(u, y)
    np.testing.assert_allclose(est.gain, L_ref, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("kind", ["companion", "general"])
def test_ekf_covariance_converges_to_the_riccati_solution(kind: str) -> None:
    mats = COMPANION if kind == "companion" else GENERAL
    n = len(mats["A"])
    W = 0.1 * np.eye(n)
    R = np.array([[0.1]])
    model = LinearModel(**mats) if kind == "companion" else linear_ode_model(**mats)
    est = ExtendedKalmanFilter(model, process_cov=W, meas_cov=R)
    assert est._fast is (kind == "companion")
    est.reset(np.zeros(n), np.eye(n))
    u, y = np.zeros(1), np.zeros(1)
    for _ in range(2000):  # 20 s; for a linear model P does not depend on the data
        est.update(u, y)
    _, P_ref = lqe(mats["A"], mats["C"], W, R * model.dt)
    np.testing.assert_allclose(est.cov, P_ref, rtol=1e-7, atol=1e-12)
    # the first interval needs many sub-steps (P0 = I against R_c = 1e-3), the steady state one
    assert est.diagnostics["substeps"] > 2000 + 20


def test_companion_closed_form_matches_kalman_gain_and_the_rank_test() -> None:
    rng = np.random.default_rng(1)
    for i in range(300):
        a, c = rng.normal(scale=3.0, size=2)
        g = rng.normal() * (10.0 ** -rng.integers(0, 14) if i % 3 == 0 else 1.0)
        M = rng.normal(size=(2, 2))
        W = M @ M.T + 0.01 * np.eye(2)
        r = float(rng.uniform(1e-4, 1.0))
        A, C = np.array([[0.0, 1.0], [a, c]]), np.array([[g, 0.0]])
        assert companion_observable(a, c, g) == is_observable(A, C)
        if not is_observable(A, C):
            continue
        L, S = kalman_gain(A, C, W, [[r]])
        l1, l2, s11, s12, s22 = companion_filter_gain(a, c, g, W[0, 0], W[0, 1], W[1, 1], r)
        np.testing.assert_allclose([l1, l2], L.ravel(), rtol=1e-9, atol=1e-300)
        np.testing.assert_allclose([[s11, s12], [s12, s22]], S, rtol=1e-9, atol=1e-300)


@pytest.mark.parametrize("cls", [SDREKalmanFilter, ExtendedKalmanFilter])
@pytest.mark.parametrize("model_cls", [PendulumModel, VanDerPolModel])
def test_float_fast_paths_equal_the_numpy_paths(cls, model_cls) -> None:
    model = model_cls()
    x0 = model.x_target + np.array([0.5, 0.3])
    us, ys, _ = simulate(model, 300, 2, x0)
    fast, slow = cls(model, **paper_tuning("pendulum")), cls(model, **paper_tuning("pendulum"))
    slow._fast = False
    assert fast._fast
    for est in (fast, slow):
        est.reset(x0 - 0.2, np.eye(2))
    for u, y in zip(us, ys, strict=True):
        np.testing.assert_allclose(fast.update(u, y), slow.update(u, y), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(fast.cov, slow.cov, rtol=1e-9, atol=1e-14)
    assert fast.diagnostics["substeps"] == slow.diagnostics["substeps"]


def test_sdre_kf_cov_is_the_are_solution_at_the_estimate() -> None:
    model = PendulumModel()
    est = SDREKalmanFilter(model, **paper_tuning("pendulum"))
    us, ys, _ = simulate(model, 20, 3, [np.pi + 0.5, 0.0])
    est.reset([np.pi + 0.5, 0.0], np.eye(2))
    for u, y in zip(us, ys, strict=True):
        x_before = est.mean
        est.update(u, y)
        assert est.diagnostics["substeps"] == est.diagnostics["steps"]  # one sub-step per interval here
        # the (only) sub-step solved the ARE at the estimate it started from
        L, S = kalman_gain(model.A(x_before), model.C(x_before), est.process_cov, est.meas_intensity)
        np.testing.assert_allclose(est.cov, S, rtol=1e-12)
        np.testing.assert_allclose(est.gain, L, rtol=1e-12)


def test_missing_measurement_predicts_only() -> None:
    model = PendulumModel()
    est = ExtendedKalmanFilter(model, **paper_tuning("pendulum"))
    x0 = np.array([np.pi + 0.2, 0.1])
    est.reset(x0, 0.01 * np.eye(2))
    u = np.array([1.0])
    x1 = est.update(u, np.array([np.nan]))
    assert est.diagnostics["missing_measurements"] == 1 and est.diagnostics["substeps"] == 1
    np.testing.assert_allclose(x1, x0 + model.dt * model.f(x0, u), rtol=1e-14)
    for name in NAMES:
        e = make_estimator(name, model, **paper_tuning("pendulum"))
        e.reset(x0, np.eye(2))
        assert np.all(np.isfinite(e.update(u, np.array([np.nan]))))
        assert e.diagnostics["missing_measurements"] == 1


# --------------------------------------------------------------- discrete cross-checks
@pytest.mark.parametrize("model", [PendulumModel(), VanDerPolModel(), PendulumModel(substeps=3)])
def test_flow_jacobian_matches_finite_differences(model: SDCModel) -> None:
    rng = np.random.default_rng(4)
    for _ in range(10):
        x = model.x_target + rng.normal(size=2)
        u = rng.normal(size=1)
        x_next, F = flow_jacobian(model, x, u)
        np.testing.assert_allclose(x_next, model.flow(x, u), rtol=1e-14)
        F_fd = numerical_jacobian(lambda z, u=u: model.flow(z, u), x, method="central")
        np.testing.assert_allclose(F, F_fd, rtol=1e-7, atol=1e-8)


def test_discrete_ekf_agrees_with_filterpy() -> None:
    from filterpy.kalman import ExtendedKalmanFilter as FilterpyEKF

    model = PendulumModel()
    Qd, R = 0.1 * np.eye(2) * model.dt**2, np.array([[0.1]])

    class FlowEKF(FilterpyEKF):
        def predict_x(self, u=0):
            self.x = model.flow(self.x.ravel(), u).reshape(-1, 1)

    x0 = np.array([np.pi + 0.5, 0.0])
    us, ys, _ = simulate(model, 200, 5, x0, u_scale=3.0)
    ref = FlowEKF(dim_x=2, dim_z=1)
    ref.x, ref.P, ref.Q, ref.R = (x0 - 0.3).reshape(2, 1), np.eye(2), Qd, R
    ours = DiscreteExtendedKalmanFilter(model, process_cov=0.1 * np.eye(2), meas_cov=R)
    ours.reset(x0 - 0.3, np.eye(2))
    for u, y in zip(us, ys, strict=True):
        ref.F = numerical_jacobian(lambda z, u=u: model.flow(z, u), ref.x.ravel(), method="central")
        ref.predict(u=u)
        ref.update(y.reshape(1, 1), lambda x: model.jac_h(x.ravel()), lambda x: model.h(x.ravel()).reshape(1, 1))
        ours.update(u, y)
        np.testing.assert_allclose(ours.mean, ref.x.ravel(), rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(ours.cov, ref.P, rtol=1e-6, atol=1e-10)


def test_ukf_and_discrete_ekf_are_the_exact_kalman_filter_on_a_linear_model() -> None:
    model = LinearModel(**COMPANION)
    us, ys, _ = simulate(model, 200, 6, [1.0, -1.0])
    ukf, dekf = UnscentedKalmanFilter(model), DiscreteExtendedKalmanFilter(model)
    for est in (ukf, dekf):
        est.reset([0.0, 0.0], np.eye(2))
    for u, y in zip(us, ys, strict=True):
        np.testing.assert_allclose(ukf.update(u, y), dekf.update(u, y), rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(ukf.cov, dekf.cov, rtol=1e-8, atol=1e-13)


# ------------------------------------------------------------ paper systems, closed loop
def _closed_loop(
    env_id: str, name: str, seed: int, steps: int, tuned: bool, prior_mean: Any = None
) -> tuple[np.ndarray, np.ndarray]:
    """SDRE control ``u = -K(x_hat)(x_hat - x*)`` on the estimate; per-step errors ``(T, n)`` and NEES ``(T,)``."""
    env = gym.make(env_id, max_episode_steps=steps)
    kwargs = paper_tuning(env_id, name) if tuned else {}
    wrapped = EstimatedObservation(env, name, estimator_kwargs=kwargs, prior_mean=prior_mean)
    model = env.unwrapped.model
    obs, _ = wrapped.reset(seed=seed)
    err, nees = np.empty((steps, model.n_state)), np.empty(steps)
    for k in range(steps):
        K, _ = lqr_gain(model.A(obs), model.B(obs), model.Q, model.R, validate=False)
        obs, _, terminated, _, info = wrapped.step(-K @ (obs - model.x_target))
        assert not terminated
        e = info["estimation_error"]
        err[k], nees[k] = e, e @ np.linalg.solve(info["estimate_cov"], e)
    return err, nees


def _paper_runs(system: str, name: str) -> dict[str, np.ndarray]:
    runs = [_closed_loop(ENV_IDS[system], name, seed, 1000, tuned=True) for seed in range(20)]
    err = np.array([r[0] for r in runs])  # (seeds, T, n)
    nees = np.array([r[1] for r in runs])
    return {
        "mse_full": (err[:, :, 0] ** 2).mean(axis=1),
        "mse_settled": (err[:, 200:, 0] ** 2).mean(axis=1),  # after the first 2 s
        "nees": nees.mean(axis=1),
    }


# Seed-averaged, time-averaged NEES (full 10 s run, 20 seeds) measured with the paper's tuning,
# and the band each must stay in ([0.5x, 2x] of the measured value). All are below the consistent
# value n = 2: the paper's Q = 0.1 I, R = 0.1 inflate both noise levels.
NEES_MEASURED = {
    ("pendulum", "sdre-kf"): 0.078, ("pendulum", "ekf"): 0.079, ("pendulum", "pf"): 0.20,
    ("pendulum", "ukf"): 0.21, ("pendulum", "dekf"): 0.21,
    ("vanderpol", "sdre-kf"): 0.57, ("vanderpol", "ekf"): 0.097, ("vanderpol", "pf"): 0.24,
    ("vanderpol", "ukf"): 0.24, ("vanderpol", "dekf"): 0.23,
}


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("system", list(ENV_IDS))
def test_paper_systems_closed_loop_accuracy_and_nees(system: str, name: str) -> None:
    runs = _paper_runs(system, name)
    mse_settled, mse_full, nees = runs["mse_settled"].mean(), runs["mse_full"].mean(), runs["nees"].mean()
    # after the 2 s start-up transient, at least 10x below the measurement-noise variance
    assert mse_settled < MEAS_VAR / 10, (system, name, mse_settled)
    # over the whole run, transient included, still below it (the SDRE-KF's frozen gain recovers
    # slowest from the Van der Pol prior's unit error: ~0.005 there, the paper's ordering)
    assert mse_full < MEAS_VAR, (system, name, mse_full)
    if system == "pendulum":  # the pendulum prior is the true initial state: 10x below over the whole run
        assert mse_full < MEAS_VAR / 10, (system, name, mse_full)
    measured = NEES_MEASURED[(system, name)]
    assert 0.5 * measured < nees < 2.0 * measured, (system, name, nees)


@pytest.mark.parametrize("name", ["sdre-kf", "ekf", "pf", "ukf"])
def test_vanderpol_from_the_mean_initial_state_is_10x_below_the_noise(name: str) -> None:
    """With the paper's eq. (11) prior x_hat(0) = E[x(0)] = (1, 1), every filter's full-run MSE of x1,
    20 seeds, 10 s, is at least 10x below the measurement-noise variance (measured, 20-seed means: SDRE-KF
    6.0e-4, EKF 6.4e-4, PF 2.3e-4, UKF 2.1e-4)."""
    mse = [(_closed_loop("SDREVanDerPol-v0", name, seed, 1000, tuned=True, prior_mean=[1.0, 1.0])[0][:, 0] ** 2).mean()
           for seed in range(20)]
    assert np.mean(mse) < MEAS_VAR / 10, (name, np.mean(mse))


@pytest.mark.parametrize("name", ["sdre-kf", "ekf", "ukf", "dekf", "pf"])
def test_matched_filters_are_consistent(name: str) -> None:
    """With the env's true noise levels (the defaults), every filter's NEES is ~ n = 2 (the PF's thanks
    to its regularisation)."""
    nees = np.array([_closed_loop("SDREPendulum-v0", name, seed, 1000, tuned=False)[1][200:].mean()
                     for seed in range(10)])
    # measured: 2.12-2.14 for the four filters (standard error of the 10-seed mean ~ 0.11)
    assert 1.5 < nees.mean() < 2.7, (name, nees.mean())


# ---------------------------------------------------------------------- particle filter
def test_particle_filter_is_reproducible_bit_for_bit() -> None:
    model = VanDerPolModel()
    us, ys, _ = simulate(model, 100, 7, [1.0, 1.0])

    def run(seed: int, reset_seed: Any = None) -> np.ndarray:
        pf = ParticleFilter(model, seed=seed, **paper_tuning("vanderpol"))
        pf.reset([0.0, 0.0], np.eye(2), seed=reset_seed)
        out = [np.concatenate([pf.update(u, y), pf.cov.ravel()]) for u, y in zip(us, ys, strict=True)]
        return np.array(out)

    state = np.random.get_state()
    a, b = run(7), run(7)
    assert np.array_equal(a, b)
    assert not np.allclose(a, run(8))
    assert np.array_equal(run(1, reset_seed=123), run(2, reset_seed=123))  # the reset seed wins
    after = np.random.get_state()
    assert all(np.array_equal(x, y) for x, y in zip(state[1:3], after[1:3], strict=True))  # global RNG untouched


@pytest.mark.parametrize("model", [PendulumModel(), VanDerPolModel()], ids=["pendulum", "vanderpol"])
def test_heun_propagation_is_second_order_and_the_same_on_rows_and_columns(model: SDCModel) -> None:
    rng = np.random.default_rng(4)
    x = np.array([model.x_target[0], 0.0]) + 0.7 * rng.standard_normal((300, 2))
    u = rng.uniform(-1.0, 1.0, (300, 1))
    cols = heun_columns(model.f_columns, x[:, 0], x[:, 1], u[:, 0], model.dt, 1)
    np.testing.assert_array_equal(np.stack(cols, axis=1), heun_flow(model, x, u))  # one arithmetic, any layout

    def err(h: float) -> float:  # global error over 0.5 s against a fine RK4 reference
        steps = round(0.5 / h)
        ref = model.flow(x, u, dt=0.5, substeps=2000)
        x0, x1 = heun_columns(model.f_columns, x[:, 0], x[:, 1], u[:, 0], h, steps)
        return float(np.abs(np.stack((x0, x1), axis=1) - ref).max())

    ratio = err(0.02) / err(0.01)
    assert 3.5 < ratio < 4.5, ratio  # 2nd order: halving the step quarters the error
    # one sample interval at dt = 0.01 s: the Heun step is within ~1e-5 of the RK4 flow, two orders of
    # magnitude below the PF's per-step process noise (dt sqrt(0.1) = 3.2e-3 with the paper's tuning)
    assert np.abs(heun_flow(model, x, u) - model.flow(x, u)).max() < 3e-5


@pytest.mark.parametrize("substeps", [1, 3])
def test_particle_filter_heun_kernel_is_heun_columns_plus_noise(substeps: int) -> None:
    """The PF's fused Heun step (last sub-step on both rows at once) gives heun_columns' bits."""
    model = VanDerPolModel(substeps=substeps)
    pf = ParticleFilter(model, n_particles=64)
    rng = np.random.default_rng(10)
    X = rng.normal(0.0, 2.0, (2, 64))
    Z = 1e-3 * rng.standard_normal((2, 64))
    ref = np.stack(heun_columns(model.f_columns, X[0], X[1], 0.4, model.dt / substeps, substeps)) + Z
    out = Z.copy()
    np.testing.assert_array_equal(pf._heun_into(X, 0.4, out, np.empty((2, 64)), out), ref)


@pytest.mark.parametrize("substeps", [1, 3])
@pytest.mark.parametrize("model_cls", [PendulumModel, VanDerPolModel], ids=["pendulum", "vanderpol"])
def test_heun_linear_feature_form_is_heun(model_cls: type, substeps: int) -> None:
    """Both paper systems' Heun step is linear in (x0, x1) and two features: the PF's one-product
    propagation equals heun_columns plus the noise, to rounding, and single and batched agree bit for bit."""
    from sdre_gym.estimators.batched import BatchedParticleFilter
    from sdre_gym.models.base import scalar_twin

    model = model_cls(substeps=substeps)
    pf = ParticleFilter(model, n_particles=400)
    assert pf._lin is not None
    rng = np.random.default_rng(9)
    h = model.dt / substeps
    W = np.empty((8, 400))  # rows [y0, x0, x1, features (2), 1, z0, z1]
    W[1] = model.x_target[0] + rng.uniform(-3.0, 3.0, 400)
    W[2] = rng.uniform(-8.0, 8.0, 400)
    W[0] = W[2] * h + W[1]
    W[5] = 1.0
    W[6:] = rng.standard_normal((2, 400))
    X0 = W[1:3].copy()
    for u0 in (0.0, -3.7, 12.5):
        ref = np.stack(heun_columns(model.f_columns, X0[0], X0[1], u0, h, substeps))
        ref += np.diag(pf._P1[1:3, 6:])[:, None] * W[6:]
        Wk = W.copy()
        B0, B1, _ = pf._B
        P = B1 * u0 + B0
        out = pf._heun_linear(Wk, Wk[0:2], Wk[2], Wk[3:5], u0, P, np.empty((len(P), 400)))
        np.testing.assert_allclose(out[1:3], ref, rtol=0, atol=1e-13 * (1.0 + np.abs(ref).max()))
        np.testing.assert_allclose(out[0], ref[0] + h * ref[1], rtol=0, atol=1e-12 * (1.0 + np.abs(ref).max()))
    # the batched kernel takes the same path and gives each copy the single filter's bits
    seeds = [np.random.SeedSequence(40 + i) for i in range(3)]
    batched = BatchedParticleFilter(model, 3, n_particles=100)
    singles = [ParticleFilter(model, n_particles=100) for _ in range(3)]
    prior = (np.asarray(model.x_target) + 0.1, 0.01 * np.eye(2))
    batched.reset(*prior, seed=seeds)
    for f, sd in zip(singles, seeds, strict=True):
        f.reset(*prior, seed=sd)
    for _ in range(40):
        u = rng.uniform(-2.0, 2.0, (3, 1))
        y = model.x_target[0] + 0.1 * rng.standard_normal((3, 1))
        mean = batched.update(u, y)
        np.testing.assert_array_equal(mean, [f.update(u[i], y[i]) for i, f in enumerate(singles)])

    class OtherDrift(model_cls):  # a new f makes the feature form stale: not trusted, generic Heun
        def f(self, x, u):
            return 2.0 * super().f(x, u)

    # a copy or a pickle round trip keeps stepping exactly as the original (its work views are rebuilt)
    import pickle

    original = singles[0]
    for make in (copy.deepcopy, lambda f: pickle.loads(pickle.dumps(f))):
        clone = make(original)
        for _ in range(5):
            u, y = rng.uniform(-2.0, 2.0, 1), model.x_target[0] + 0.1 * rng.standard_normal(1)
            np.testing.assert_array_equal(clone.update(u, y), original.update(u, y))

    assert scalar_twin(OtherDrift(), "heun_features", "f", "f_columns") is None
    assert ParticleFilter(OtherDrift())._lin is None
    assert ParticleFilter(model_cls(), integrator="rk4")._lin is None


def test_particle_filter_integrator_choice() -> None:
    class OwnFlow(PendulumModel):  # a model with its own discretisation keeps it by default
        def flow(self, x, u, dt=None, substeps=None):
            return super().flow(x, u, dt, substeps)

    assert ParticleFilter(PendulumModel()).integrator == "heun"
    assert ParticleFilter(OwnFlow()).integrator == "rk4"
    with pytest.raises(ValueError, match="integrator must be one of"):
        ParticleFilter(PendulumModel(), integrator="euler")
    # the generic path (no column twin) runs the same arithmetic as the column path
    model, us, ys = VanDerPolModel(), *simulate(VanDerPolModel(), 60, 3, [1.0, 0.0])[:2]
    for integrator in ("heun", "rk4"):
        fast = ParticleFilter(model, n_particles=200, seed=5, integrator=integrator)
        slow = ParticleFilter(model, n_particles=200, seed=5, integrator=integrator)
        slow._fcol = None
        fast.reset([0.0, 0.0], np.eye(2))
        slow.reset([0.0, 0.0], np.eye(2))
        for u, y in zip(us, ys, strict=True):
            np.testing.assert_allclose(fast.update(u, y), slow.update(u, y), rtol=0, atol=1e-12)


def test_systematic_resampling_matches_filterpy() -> None:
    from filterpy.monte_carlo import systematic_resample

    rng = np.random.default_rng(8)
    for n in (2, 7, 500):
        w = rng.exponential(size=n) ** 3
        w /= w.sum()
        np.random.seed(n)
        u0 = np.random.random()
        np.random.seed(n)
        assert np.array_equal(systematic_resample_indices(w, u0), systematic_resample(w))


def test_particle_filter_recovers_from_an_outlier() -> None:
    model = PendulumModel()
    x0 = [np.pi + 0.5, 0.0]
    us, ys, xs = simulate(model, 200, 9, x0)
    pf = ParticleFilter(model, seed=0, **paper_tuning("pendulum", "pf"))
    pf.reset(x0, np.eye(2))
    for u, y in zip(us[:100], ys[:100], strict=True):
        pf.update(u, y)
    twin = copy.deepcopy(pf)
    m_outlier = pf.update(us[100], np.array([1e6]))
    m_missing = twin.update(us[100], np.array([np.nan]))
    assert pf.diagnostics["degenerate_steps"] == 1 and np.all(np.isfinite(pf.cov))
    assert np.array_equal(m_outlier, m_missing)  # the outlier step is a prediction only
    for u, y in zip(us[101:], ys[101:], strict=True):
        pf.update(u, y)
    assert pf.diagnostics["degenerate_steps"] == 1
    assert abs(pf.mean[0] - xs[-1][0]) < 0.1


def test_particle_filter_survives_vanishing_likelihoods_and_dead_particles() -> None:
    class NaNMeasurement(PendulumModel):
        def h(self, x):
            return np.full(np.shape(x)[:-1] + (1,), np.nan)

    pf = ParticleFilter(NaNMeasurement(), seed=1)
    pf.reset([np.pi, 0.0], np.eye(2))
    m = pf.update(np.zeros(1), np.array([np.pi]))
    assert pf.diagnostics["degenerate_steps"] == 1 and np.all(np.isfinite(m))

    class Exploding(PendulumModel):
        def flow(self, x, u, dt=None, substeps=None):
            out = super().flow(x, u, dt, substeps)
            out[np.asarray(x)[..., 0] > np.pi + 1.0] = np.inf
            return out

    pf = ParticleFilter(Exploding(), seed=2, resample_threshold=0.0)
    pf.reset([np.pi, 0.0], np.eye(2))
    m = pf.update(np.zeros(1), np.array([np.pi]))
    assert pf.diagnostics["nonfinite_particles"] > 0 and pf.diagnostics["resampling_steps"] == 1
    assert np.all(np.isfinite(m)) and np.all(np.isfinite(pf.particles))

    # the one-product propagation (the default for the paper systems) hands a non-finite particle to
    # the general path too: weight 0, counted, replaced at the forced resampling; single = batched
    from sdre_gym.estimators.batched import BatchedParticleFilter

    for model in (PendulumModel(), VanDerPolModel()):
        pf = ParticleFilter(model, seed=3, resample_threshold=0.0)
        batched = BatchedParticleFilter(model, 1, seed=[np.random.SeedSequence(3)], resample_threshold=0.0)
        assert pf._lin is not None
        x0 = np.asarray(model.x_target) + 0.1
        pf.reset(x0, 0.01 * np.eye(2))
        batched.reset(x0, 0.01 * np.eye(2), seed=[3])
        for _ in range(3):
            pf.update(np.zeros(1), x0[:1])
            batched.update(np.zeros((1, 1)), x0[None, :1])
        pf._X2[1, 7] = np.inf  # one particle's velocity
        batched._particles[0, 1, 7] = np.inf
        with np.errstate(invalid="ignore"):
            m = pf.update(np.zeros(1), x0[:1])
        mb = batched.update(np.zeros((1, 1)), x0[None, :1])
        assert pf.diagnostics["nonfinite_particles"] == 1 and pf.diagnostics["resampling_steps"] == 1
        assert np.all(np.isfinite(m)) and np.all(np.isfinite(pf.particles))
        np.testing.assert_array_equal(mb[0], m)
        np.testing.assert_array_equal(batched.particles[0], pf.particles)
        m = pf.update(np.zeros(1), x0[:1])  # and on from the resampled cloud
        np.testing.assert_array_equal(batched.update(np.zeros((1, 1)), x0[None, :1])[0], m)


# ------------------------------------------------------------------ SDRE-KF fallbacks
@pytest.mark.parametrize("companion", [True, False])
def test_sdre_kf_holds_its_gain_where_the_pair_is_unobservable(companion: bool) -> None:
    model = HalfBlindModel(companion=companion)
    est = SDREKalmanFilter(model)
    assert est._fast is companion
    with pytest.raises(RiccatiError, match="prior mean"):
        est.reset([-1.0, 0.0], np.eye(2))  # unobservable at the prior mean and at the target
    est.reset([1.0, 0.0], np.eye(2))
    assert est.diagnostics["held_gain_steps"] == 0
    held = 0
    x = np.array([1.0, 0.0])
    for _ in range(400):
        x = model.flow(x, np.zeros(1))
        before, gain_before = est.diagnostics["held_gain_steps"], est.gain
        est.update(np.zeros(1), model.h(x))
        if est.diagnostics["held_gain_steps"] > before:  # one sub-step per interval: all of it held
            held += 1
            np.testing.assert_array_equal(est.gain, gain_before)
            assert est.mean[0] <= 1e-3 or x[0] <= 0.0
    assert held > 0 and est.diagnostics["held_gain_steps"] == held == est.diagnostics["unobservable_substeps"]
    assert est.diagnostics["substeps"] == 400
    assert np.all(np.isfinite(est.mean)) and np.all(est.gain != 0.0)


def test_sdre_kf_holds_its_gain_when_the_riccati_solver_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    model = PendulumModel()
    est = SDREKalmanFilter(model, **paper_tuning("pendulum"))
    est.reset([np.pi + 0.5, 0.0], np.eye(2))
    for _ in range(5):
        est.update(np.zeros(1), np.array([np.pi + 0.5]))
    gain = est.gain

    def failing(*args: Any, **kwargs: Any) -> None:
        raise RiccatiError("no stabilising solution (test)")

    monkeypatch.setattr(sdre_kf_module, "companion_filter_gain", failing)
    for _ in range(3):
        est.update(np.zeros(1), np.array([np.pi + 0.5]))
    assert est.diagnostics["held_gain_steps"] == 3 and est.diagnostics["riccati_failures"] == 3
    np.testing.assert_array_equal(est.gain, gain)
    monkeypatch.undo()
    est.update(np.zeros(1), np.array([np.pi + 0.5]))
    assert est.diagnostics["held_gain_steps"] == 3
    # before any valid gain: the reset falls back on the target, else raises
    monkeypatch.setattr(sdre_kf_module, "companion_filter_gain", failing)
    with pytest.raises(RiccatiError, match="no gain to start from"):
        est.reset([np.pi + 0.5, 0.0], np.eye(2))


def test_sdre_kf_reset_falls_back_on_the_target() -> None:
    class BlindAwayFromTarget(HalfBlindModel):
        def C(self, x):  # observable only near the target
            x1 = np.asarray(x)[..., 0]
            out = np.zeros(x1.shape + (1, 2))
            out[..., 0, 0] = np.where(np.abs(x1) < 0.5, 1.0, 0.0)
            return out

    est = SDREKalmanFilter(BlindAwayFromTarget())
    est.reset([2.0, 0.0], np.eye(2))
    assert est.diagnostics["reset_gain_at_target"] is True
    est.reset([0.1, 0.0], np.eye(2))
    assert est.diagnostics["reset_gain_at_target"] is False


# ------------------------------------------------------------------- validation, misc
@pytest.mark.parametrize("name", NAMES)
def test_bad_inputs_raise_clear_errors(name: str) -> None:
    model = PendulumModel()
    est = make_estimator(name, model)
    with pytest.raises(RuntimeError, match="reset"):
        est.update(np.zeros(1), np.zeros(1))
    with pytest.raises(RuntimeError, match="reset"):
        _ = est.mean
    with pytest.raises(ValueError, match="mean must have shape"):
        est.reset(np.zeros(3), np.eye(2))
    with pytest.raises(ValueError, match="mean must be finite"):
        est.reset([np.nan, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="cov must be positive semi-definite"):
        est.reset(np.zeros(2), [[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="cov must be symmetric"):
        est.reset(np.zeros(2), [[1.0, 0.5], [0.0, 1.0]])
    est.reset([np.pi, 0.0], np.eye(2))
    with pytest.raises(ValueError, match=r"u must have shape \(1,\)"):
        est.update(np.zeros(2), np.zeros(1))
    with pytest.raises(ValueError, match=r"u must have shape \(1,\)"):
        est.update(0.0, np.zeros(1))
    with pytest.raises(ValueError, match="u must be finite"):
        est.update([np.inf], np.zeros(1))
    with pytest.raises(ValueError, match="u must be a real numeric array"):
        est.update(["a"], np.zeros(1))
    with pytest.raises(ValueError, match=r"y must have shape \(1,\)"):
        est.update(np.zeros(1), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="y must not be infinite"):
        est.update(np.zeros(1), [-np.inf])
    assert est.diagnostics["steps"] == 0  # nothing above advanced the filter
    strict = make_estimator(name, model, nan_policy="raise")
    strict.reset([np.pi, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="nan_policy='raise'"):
        strict.update(np.zeros(1), [np.nan])
    with pytest.raises(ValueError, match="process_cov must be positive semi-definite"):
        make_estimator(name, model, process_cov=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="meas_cov must be positive definite"):
        make_estimator(name, model, meas_cov=0.0)
    with pytest.raises(ValueError, match=r"process_cov must have shape \(2, 2\)"):
        make_estimator(name, model, process_cov=np.eye(3))
    with pytest.raises(ValueError, match="nan_policy"):
        make_estimator(name, model, nan_policy="ignore")
    with pytest.raises(ValueError, match="model must be an sdre_gym.models.SDCModel"):
        make_estimator(name, object())


def test_estimator_specific_options_are_validated() -> None:
    model = PendulumModel()
    with pytest.raises(ValueError, match="n_particles"):
        ParticleFilter(model, n_particles=1)
    with pytest.raises(ValueError, match="n_particles"):
        ParticleFilter(model, n_particles=10.5)
    with pytest.raises(ValueError, match="resample_threshold"):
        ParticleFilter(model, resample_threshold=1.5)
    with pytest.raises(ValueError, match="min_log_likelihood"):
        ParticleFilter(model, min_log_likelihood=0.0)
    for cls in (SDREKalmanFilter, ExtendedKalmanFilter):
        with pytest.raises(ValueError, match="substeps"):
            cls(model, substeps=0)
        with pytest.raises(ValueError, match="max_step"):
            cls(model, max_step=2.5)
        with pytest.raises(ValueError, match="max_substeps"):
            cls(model, max_substeps=0)
    with pytest.raises(ValueError, match="alpha"):
        UnscentedKalmanFilter(model, alpha=0.0)
    with pytest.raises(ValueError, match="unknown estimator 'kf'"):
        make_estimator("kf", model)
    assert isinstance(make_estimator("SDRE_KF", model), SDREKalmanFilter)


def test_fixed_substeps_and_their_effect() -> None:
    model = PendulumModel()
    est = ExtendedKalmanFilter(model, substeps=4, **paper_tuning("pendulum"))
    est.reset([np.pi + 0.5, 0.0], 1e-4 * np.eye(2))
    est.update(np.zeros(1), np.array([np.pi + 0.5]))
    assert est.diagnostics["substeps"] == 4
    # without sub-steps the continuous EKF from P0 = I diverges (dt * |K| = 10)
    bad = ExtendedKalmanFilter(model, substeps=1, **paper_tuning("pendulum"))
    bad.reset([np.pi + 0.5, 0.0], np.eye(2))
    with pytest.raises(FloatingPointError, match="diverged"):
        for _ in range(200):
            bad.update(np.zeros(1), np.array([np.pi + 0.5]))


def test_paper_tuning() -> None:
    t = paper_tuning("SDREPendulum-v0", "pf")
    np.testing.assert_array_equal(t["process_cov"], 0.1 * np.eye(2))
    np.testing.assert_array_equal(t["meas_cov"], [[0.1]])
    assert t["n_particles"] == 500
    assert "n_particles" not in paper_tuning("vanderpol", "ekf")
    assert paper_tuning("vanderpol", "pf", n_particles=50)["n_particles"] == 50
    with pytest.raises(ValueError, match="system"):
        paper_tuning("cartpole")
    with pytest.raises(ValueError, match="unknown estimator"):
        paper_tuning("pendulum", "kf")


def test_importing_the_estimators_does_not_import_filterpy() -> None:
    code = (
        "import sys, numpy as np\n"
        "import sdre_gym, sdre_gym.estimators, sdre_gym.wrappers\n"
        "assert 'filterpy' not in sys.modules and 'scipy.stats' not in sys.modules, 'eager import'\n"
        "from sdre_gym.estimators import UnscentedKalmanFilter\n"
        "from sdre_gym.models import PendulumModel\n"
        "UnscentedKalmanFilter(PendulumModel())\n"
        "assert 'filterpy' in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO_ROOT)


def test_particle_filter_default_keeps_track_of_the_upright_pendulum() -> None:
    """The default PF (matched noise, regularised) keeps track where the plain bootstrap filter does not."""
    from agents import SDREAgent

    def lost(env: gym.Env, seed: int) -> bool:
        agent = SDREAgent.for_env(env)
        obs, info = env.reset(seed=seed)
        for _ in range(600):
            obs, _, terminated, _, info = env.step(agent.predict(obs)[0])
            if terminated:
                return True
        return bool(np.abs(info["estimation_error"][0]) >= 0.1)

    env = gym.make("SDREPendulum-v0", estimator="pf")
    assert env.unwrapped is not env
    pf = env.get_wrapper_attr("estimator")
    np.testing.assert_array_equal(pf.process_cov, env.unwrapped.model.process_cov)
    assert pf.regularization == 1.0
    assert not any(lost(env, seed) for seed in range(10))
    # the paper's plain bootstrap filter with the same, tiny matched process noise: its cloud collapses
    # after resampling (measured: 119 of 300 closed-loop runs lose track)
    plain = gym.make("SDREPendulum-v0", estimator="pf", estimator_kwargs={"regularization": 0.0})
    assert sum(lost(plain, seed) for seed in range(10)) >= 2


def test_particle_filter_regularisation_restores_diversity() -> None:
    """After resampling, the jitter makes every particle distinct and adds h^2 of the covariance."""
    model = PendulumModel()
    N = 20000
    for reg in (0.0, 3.0):
        pf = ParticleFilter(model, n_particles=N, resample_threshold=1.0, regularization=reg, seed=3)
        pf.reset([np.pi, 0.0], 0.1 * np.eye(2))
        pf.update(np.zeros(1), np.array([np.pi + 0.05]))
        assert pf.diagnostics["resampling_steps"] == 1
        P, X = pf.cov, pf.particles
        unique = len(np.unique(X[:, 0]))
        h2 = (reg * (4.0 / (N * 4)) ** (1.0 / 6)) ** 2  # the bandwidth squared: 0.33 here
        spread = np.cov(X.T) / P  # the resampled cloud over the weighted one, per entry
        if reg:
            assert unique == N
            np.testing.assert_allclose(np.diag(spread), 1.0 + h2, rtol=0.03)
        else:
            assert unique < 0.8 * N  # systematic resampling duplicates the heavy particles
            np.testing.assert_allclose(np.diag(spread), 1.0, rtol=0.03)
    for bad in (-0.1, np.nan, np.inf):
        with pytest.raises(ValueError, match="regularization must be in"):
            ParticleFilter(model, regularization=bad)
    with pytest.raises(ValueError, match="process_inflation"):
        ParticleFilter(PendulumModel(), process_inflation=0.5)
