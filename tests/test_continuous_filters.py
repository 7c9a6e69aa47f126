"""Tests of the continuous-time filters (SDRE-KF, EKF) and the discrete EKF.

References: filterpy's exact discrete Kalman filter (``Phi = expm(A dt)``) and EKF,
python-control's ``lqe``, scipy's ``solve_continuous_are``/``solve_discrete_are``,
``expm`` and ``solve_ivp``, and central differences. Each fixed defect of version 0.1
has a regression test here (sub-step count, Euler mean error, Euler divergence, the
observability demand, overflow in the closed form).
"""

from __future__ import annotations

import copy
import math
import pickle
from collections.abc import Callable
from typing import Any

import control
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm, solve_continuous_are, solve_discrete_are

from sdre_gym.estimators.base import MAX_SUBSTEPS
from sdre_gym.estimators.ekf import (
    DiscreteExtendedKalmanFilter,
    ExtendedKalmanFilter,
    joseph_update,
)
from sdre_gym.estimators.sdre_kf import SDREKalmanFilter, phi_correction
from sdre_gym.kernels import flow_kernel
from sdre_gym.models import ODEModel, PendulumModel, VanDerPolModel
from sdre_gym.models.base import SDCModel
from sdre_gym.riccati import RiccatiError

FILTERS = {"sdre-kf": SDREKalmanFilter, "ekf": ExtendedKalmanFilter, "dekf": DiscreteExtendedKalmanFilter}
CONTINUOUS = {"sdre-kf": SDREKalmanFilter, "ekf": ExtendedKalmanFilter}


# ------------------------------------------------------------------------------ test models
def linear_ode_model(A: Any, B: Any, C: Any, **kwargs: Any) -> ODEModel:
    """``x' = A x + B u``, ``y = C x`` as a user's ODEModel (Python rows), analytic Jacobians."""
    A, B, C = (np.asarray(M, dtype=np.float64) for M in (A, B, C))
    return ODEModel(lambda x, u: A @ x + B @ u, lambda x: C @ x, n_state=A.shape[0], n_action=B.shape[1],
                    n_obs=C.shape[0], jac_x=lambda x, u: A, jac_u=lambda x, u: B, jac_h=lambda x: C, **kwargs)


def lorenz_model() -> ODEModel:
    """Lorenz system driven in its second state, measured in its first: detectable, not observable, at 0."""
    s, r, b = 10.0, 28.0, 8.0 / 3.0

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([s * (x[1] - x[0]), x[0] * (r - x[2]) - x[1] + u[0], x[0] * x[1] - b * x[2]])

    return ODEModel(f, lambda x: x[:1], n_state=3, n_action=1, n_obs=1, process_cov=0.01, meas_cov=0.01)


class BlindModel(SDCModel):
    """``x1' = x2``, ``x2' = x1 + u`` (a saddle) with ``C(x) = [c(x1), 0]``, ``h = h* + c(x1) x1``.

    ``mode="negative"``: ``c = max(x1, 0)`` (blind, hence not detectable, for ``x1 <= 0``, the
    target included); ``mode="far"``: ``c = 1`` for ``|x1| < 0.5`` else ``0`` (only near the target).
    """

    n_state, n_action, n_obs = 2, 1, 1

    def __init__(self, mode: str = "negative") -> None:
        self.mode = mode
        super().__init__(dt=0.01, process_cov=0.01, meas_cov=0.01, Q=np.eye(2), R=1.0, x_target=np.zeros(2),
                         state_low=-1e6, state_high=1e6, action_low=-5, action_high=5)

    def _c(self, x: np.ndarray) -> np.ndarray:
        x1 = np.asarray(x, dtype=np.float64)[..., 0]
        return np.maximum(x1, 0.0) if self.mode == "negative" else np.where(np.abs(x1) < 0.5, 1.0, 0.0)

    def f(self, x, u):
        x = np.asarray(x, dtype=np.float64)
        return np.stack([x[..., 1], x[..., 0] + np.asarray(u)[..., 0]], axis=-1)

    def h(self, x):
        x = np.asarray(x, dtype=np.float64)
        return (self._c(x) * x[..., 0])[..., None]

    def A(self, x):
        return np.broadcast_to(np.array([[0.0, 1.0], [1.0, 0.0]]), np.shape(x)[:-1] + (2, 2)).copy()

    def B(self, x):
        return np.broadcast_to(np.array([[0.0], [1.0]]), np.shape(x)[:-1] + (2, 1)).copy()

    def C(self, x):
        out = np.zeros(np.shape(x)[:-1] + (1, 2))
        out[..., 0, 0] = self._c(x)
        return out

    def jac_x(self, x, u):
        return self.A(x)

    def jac_u(self, x, u):
        return self.B(x)

    def jac_h(self, x):
        return self.C(x)


def pendulum_ode() -> ODEModel:
    """The paper's pendulum as a user's ODEModel: the same equations on Python rows."""
    pm = PendulumModel()
    g, l, k, m = pm.g, pm.l, pm.k, pm.m
    return ODEModel(lambda x, u: np.array([x[1], -(g / l) * np.sin(x[0]) - (k / m) * x[1] + u[0] / (m * l * l)]),
                    lambda x: x[:1], n_state=2, n_action=1, n_obs=1, x_target=[np.pi, 0.0],
                    process_cov=pm.process_cov, meas_cov=pm.meas_cov)


def simulate(model: SDCModel, x0: Any, T: int, seed: int, u_of: Callable[[int], np.ndarray] | None = None):
    """Open-loop data with the env's noise convention: ``(us (T, m), ys (T, p), xs (T, n))``."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, dtype=np.float64)
    n, p = model.n_state, model.n_obs
    Gw = np.linalg.cholesky(model.process_cov + 1e-300 * np.eye(n))
    Gv = np.linalg.cholesky(model.meas_cov)
    us, ys, xs = [], [], []
    for k in range(T):
        u = np.array([0.5 * np.sin(0.05 * k)]) if u_of is None else u_of(k)
        x = model.flow(x, u) + model.dt * Gw @ rng.standard_normal(n)
        us.append(u)
        ys.append(model.h(x) + Gv @ rng.standard_normal(p))
        xs.append(x)
    return np.array(us), np.array(ys), np.array(xs)


def exact_discretisation(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``Phi = expm(A dt)`` and ``B_d = int_0^dt expm(A s) ds B`` (zero-order hold)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * dt)
    return E[:n, :n], E[:n, n:]


def rk4_discretisation(A: np.ndarray, B: np.ndarray, h: float, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The transition and input matrices of ``k`` RK4 steps of ``h`` on ``x' = A x + B u`` (u held)."""
    n = A.shape[0]
    Z = h * A
    T = np.eye(n) + Z + Z @ Z / 2 + Z @ Z @ Z / 6 + Z @ Z @ Z @ Z / 24
    G = h * (np.eye(n) + Z / 2 + Z @ Z / 6 + Z @ Z @ Z / 24) @ B
    Phi, Bd = np.eye(n), np.zeros_like(B)
    for _ in range(k):
        Phi, Bd = T @ Phi, T @ Bd + G
    return Phi, Bd


def lqe(A: Any, C: Any, W: Any, V: Any) -> tuple[np.ndarray, np.ndarray]:
    control = pytest.importorskip("control")
    L, P, _ = control.lqe(np.asarray(A), np.eye(len(A)), np.asarray(C), W, V)
    return np.asarray(L), np.asarray(P)


# ---------------------------------------------------------------- 1. exactly k sub-steps
def test_fixed_substeps_count_is_exact() -> None:
    model = PendulumModel()
    x0, u, y = np.array([np.pi + 0.5, 0.0]), np.zeros(1), np.array([np.pi + 0.5])
    f = SDREKalmanFilter(model, substeps=100)  # 0.1 ran 101 (float remainders)
    f.reset(x0, np.eye(2))
    f.update(u, y)
    assert f.diagnostics["substeps"] == 100
    for cls in CONTINUOUS.values():
        for k in range(1, 201):
            est = cls(model, substeps=k)
            est.reset(x0, np.eye(2))
            est.update(u, y)
            est.update(u, y)
            assert est.diagnostics["substeps"] == 2 * k, (cls.__name__, k)


@pytest.mark.parametrize("name", list(CONTINUOUS))
@pytest.mark.parametrize("k", [3, 10, 100])
def test_k_substeps_equal_k_intervals_of_dt_over_k(name: str, k: int) -> None:
    """One update with ``substeps=k`` is ``k`` one-sub-step updates of a model sampled at ``dt / k``
    with the same intensities (``R k`` at ``dt / k`` is ``R_c = R dt``) and the measurement held."""
    coarse, fine = PendulumModel(), PendulumModel(dt=0.01 / k)
    W, R = 0.1 * np.eye(2), np.array([[0.1]])
    a = CONTINUOUS[name](coarse, W, R, substeps=k)
    b = CONTINUOUS[name](fine, W, R * k)
    x0 = np.array([np.pi + 0.5, 0.3])
    a.reset(x0, np.eye(2))
    b.reset(x0, np.eye(2))
    us, ys, _ = simulate(coarse, x0, 20, 0, lambda j: np.array([2.0 * np.sin(0.3 * j)]))
    for u, y in zip(us, ys, strict=True):
        for _ in range(k):
            b.update(u, y)
        np.testing.assert_allclose(a.update(u, y), b.mean, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(a.cov, b.cov, rtol=1e-9, atol=1e-15)


# ------------------------------------------------- 2. accuracy against the exact discrete KF
def _exact_kf_ratios(model: SDCModel, A: np.ndarray, B: np.ndarray, C: np.ndarray, driven: bool, N: int, T: int,
                     seed: int) -> dict[str, float]:
    """MSE of each filter over the exact (filterpy) discrete Kalman filter's, common random numbers.

    Truth: the exact zero-order-hold discretisation plus the env's noise ``dt w``; the prior is the
    exact filter's steady-state posterior (so the SDRE-KF's steady-state gain has no transient to
    make up for).
    """
    from filterpy.kalman import KalmanFilter

    dt = model.dt
    Phi, Bd = exact_discretisation(A, B, dt)
    Qd, R = model.process_cov * dt**2, model.meas_cov
    Pd = solve_discrete_are(Phi.T, C.T, Qd, R)
    P0 = Pd - Pd @ C.T @ np.linalg.solve(C @ Pd @ C.T + R, C @ Pd)
    rng = np.random.default_rng(seed)
    m0 = model.x_target + np.array([0.3, 0.0])
    X = m0 + rng.standard_normal((N, 2)) @ np.linalg.cholesky(P0).T
    u = 2.0 * np.sin(0.7 * dt * np.arange(T)) if driven else np.zeros(T)
    xs, ys = np.empty((T, N, 2)), np.empty((T, N, 1))
    Lw, sv = np.linalg.cholesky(Qd), np.sqrt(R[0, 0])
    for j in range(T):
        X = X @ Phi.T + Bd[:, 0] * u[j] + rng.standard_normal((N, 2)) @ Lw.T
        xs[j], ys[j] = X, X @ C.T + sv * rng.standard_normal((N, 1))
    sq = {}
    err = np.empty((T, N, 2))
    for i in range(N):
        kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
        kf.F, kf.B, kf.H, kf.Q, kf.R = Phi, Bd, C, Qd, R
        kf.x, kf.P = m0.reshape(2, 1).copy(), P0.copy()
        for j in range(T):
            kf.predict(u=np.array([[u[j]]]))
            kf.update(ys[j, i].reshape(1, 1))
            err[j, i] = kf.x.ravel() - xs[j, i]
    sq["kf"] = (err**2).sum(axis=2)
    for name, cls in FILTERS.items():
        f = cls(model)
        f.reset(np.tile(m0, (N, 1)), P0)
        for j in range(T):
            err[j] = f.update(np.full((N, 1), u[j]), ys[j]) - xs[j]
        sq[name] = (err**2).sum(axis=2)
    base = sq["kf"].mean()
    return {name: float(s.mean() / base) for name, s in sq.items() if name != "kf"}


@pytest.mark.parametrize("driven", [True, False], ids=["driven", "undriven"])
def test_mse_matches_the_exact_kalman_filter_on_a_linear_pendulum(driven: bool) -> None:
    """The pendulum without gravity is linear (``A = [[0, 1], [0, -k/m]]``) and runs the compiled
    kernels. 0.1 (one Euler step per sub-step) gave 1.67x here driven (and 1.00x undriven)."""
    model = PendulumModel(g=0.0)
    A = np.array([[0.0, 1.0], [0.0, -model.k / model.m]])
    B = np.array([[0.0], [1.0 / (model.m * model.l**2)]])
    C = np.array([[1.0, 0.0]])
    ratios = _exact_kf_ratios(model, A, B, C, driven, N=48, T=600, seed=1)
    bound = 1.1 if driven else 1.02
    for name in CONTINUOUS:
        assert ratios[name] <= bound, ratios
    assert abs(ratios["dekf"] - 1.0) < 1e-4, ratios  # the same filter up to RK4's truncation error
    assert min(ratios.values()) > 0.98, ratios  # nothing beats the optimal filter by more than noise


@pytest.mark.parametrize("driven", [True, False], ids=["driven", "undriven"])
def test_mse_matches_the_exact_kalman_filter_on_a_linearised_ode_model(driven: bool) -> None:
    """The hanging pendulum linearised, as a user's ODEModel (the Python path). 0.1 gave 1.45x here
    driven and 1.43x undriven."""
    pm = PendulumModel()
    A = np.array([[0.0, 1.0], [-pm.g / pm.l, -pm.k / pm.m]])
    B = np.array([[0.0], [1.0 / (pm.m * pm.l**2)]])
    C = np.array([[1.0, 0.0]])
    model = linear_ode_model(A, B, C, process_cov=0.01, meas_cov=0.01)
    ratios = _exact_kf_ratios(model, A, B, C, driven, N=12, T=300, seed=2)
    bound = 1.1 if driven else 1.02
    for name in CONTINUOUS:
        assert ratios[name] <= bound, ratios
    assert abs(ratios["dekf"] - 1.0) < 1e-4, ratios


def test_each_part_of_the_sdre_kf_correction_is_exact() -> None:
    """``x^- + L h phi(C L h) e`` solves ``x' = L (e - C (x - x^-))`` (solve_ivp, expm), p = 1 and 2."""
    rng = np.random.default_rng(3)
    for p in (1, 2):
        n = 3
        M = rng.standard_normal((n, n))
        S = M @ M.T + 0.1 * np.eye(n)
        C = rng.standard_normal((p, n))
        Mr = rng.standard_normal((p, p))
        Rc = Mr @ Mr.T + 0.05 * np.eye(p)
        G = np.linalg.cholesky(Rc)
        L = S @ C.T @ np.linalg.inv(Rc)
        e = rng.standard_normal(p)
        x0 = rng.standard_normal(n)
        for h in (1e-3, 0.05, 2.0):
            x = x0.copy()
            phi_correction(x, S, C, L, G, np.linalg.inv(G), e, h)
            sol = solve_ivp(lambda t, z, L, e, C, x0: L @ (e - C @ (z - x0)), (0.0, h), x0, rtol=1e-12,
                            atol=1e-14, method="DOP853", args=(L, e, C, x0))
            np.testing.assert_allclose(x, sol.y[:, -1], rtol=1e-8, atol=1e-10)
            Z = C @ L  # int_0^h e^{-Z s} ds: the top-right block of expm([[-Z, I], [0, 0]] h)
            blk = expm(np.block([[-Z, np.eye(p)], [np.zeros((p, p)), np.zeros((p, p))]]) * h)[:p, p:]
            np.testing.assert_allclose(x, x0 + L @ blk @ e, rtol=1e-10, atol=1e-12)


def test_the_ekf_measurement_part_is_exact() -> None:
    """The Joseph update with ``R_c / h`` solves the measurement part of eq. (10) over ``h`` exactly:
    ``P' = -P C' R_c^{-1} C P``, ``x' = P C' R_c^{-1} (y - C x)`` (solve_ivp), p = 1 and 2."""
    rng = np.random.default_rng(4)
    n = 3
    for p in (1, 2):
        M = rng.standard_normal((n, n))
        P0 = M @ M.T + 0.1 * np.eye(n)
        C = rng.standard_normal((p, n))
        Mr = rng.standard_normal((p, p))
        Rc = Mr @ Mr.T + 0.05 * np.eye(p)
        Ri = np.linalg.inv(Rc)
        x0, y = rng.standard_normal(n), rng.standard_normal(p)

        def rhs(t: float, z: np.ndarray, C: np.ndarray, Ri: np.ndarray, y: np.ndarray) -> np.ndarray:
            x, P = z[:n], z[n:].reshape(n, n)
            K = P @ C.T @ Ri
            return np.concatenate([K @ (y - C @ x), (-K @ C @ P).ravel()])

        for h in (1e-3, 0.5):
            sol = solve_ivp(rhs, (0.0, h), np.concatenate([x0, P0.ravel()]), rtol=1e-12, atol=1e-14,
                            method="DOP853", args=(C, Ri, y))
            x, P = x0.copy(), P0.copy()
            ok = joseph_update(x, P, y - C @ x0, C, Rc / h, np.empty((n, p)), np.empty((p, p)), np.zeros((p, p)),
                               np.empty((n, p)), np.empty((n, n)), np.empty((n, n)))
            assert ok
            np.testing.assert_allclose(x, sol.y[:n, -1], rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(P, sol.y[n:, -1].reshape(n, n), rtol=1e-8, atol=1e-10)


# ------------------------------------------------------------------ linear reductions
@pytest.mark.parametrize("kind", ["compiled", "ode-companion", "ode-3-state-2-outputs"])
def test_sdre_kf_reduces_to_the_steady_state_kalman_bucy_filter(kind: str) -> None:
    if kind == "compiled":
        model = PendulumModel(g=0.0)  # linear: A = [[0, 1], [0, -k/m]]
        A, C = np.array([[0.0, 1.0], [0.0, -model.k / model.m]]), np.array([[1.0, 0.0]])
        x0 = model.x_target + 0.3
    else:
        if kind == "ode-companion":
            A, B, C = np.array([[0.0, 1.0], [-2.0, -0.5]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]])
        else:
            A = np.array([[-1.0, 1.0, 0.0], [0.0, -2.0, 1.0], [1.0, 0.0, -0.5]])
            B, C = np.array([[0.0], [0.0], [1.0]]), np.array([[1.0, 0.5, 0.0], [0.0, 0.0, 1.0]])
        model = linear_ode_model(A, B, C)
        x0 = np.full(A.shape[0], 0.3)
    n, p = A.shape[0], C.shape[0]
    W = np.diag(np.arange(1.0, n + 1)) * 0.05 + 0.01
    R = 0.02 * np.eye(p)
    est = SDREKalmanFilter(model, process_cov=W, meas_cov=R)
    est.reset(x0, np.eye(n))
    L_ref, P_ref = lqe(A, C, W, R * model.dt)  # matching intensities: R_c = R dt
    np.testing.assert_allclose(est.gain, L_ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(est.cov, P_ref, rtol=1e-8, atol=1e-14)
    S = solve_continuous_are(A.T, C.T, W, R * model.dt)  # the dual CARE
    np.testing.assert_allclose(est.cov, S, rtol=1e-8, atol=1e-14)
    us, ys, _ = simulate(model, x0, 30, 0)
    for u, y in zip(us, ys, strict=True):
        est.update(u, y)
    np.testing.assert_allclose(est.gain, L_ref, rtol=1e-8, atol=1e-12)
    assert est.diagnostics["riccati_failures"] == 0


def test_ekf_covariance_converges_to_the_discrete_riccati_solution() -> None:
    """With one sub-step, the EKF on a linear model is the discrete Kalman filter of its RK4 flow."""
    model = PendulumModel(g=0.0)
    A, B, C = np.array([[0.0, 1.0], [0.0, -1.0]]), np.array([[0.0], [1.0 / 1.125]]), np.array([[1.0, 0.0]])
    W, R = 0.1 * np.eye(2), np.array([[0.1]])
    est = ExtendedKalmanFilter(model, process_cov=W, meas_cov=R)
    est.reset(model.x_target, np.eye(2))
    for _ in range(3000):  # for a linear model P does not depend on the data
        est.update(np.zeros(1), np.array([np.pi]))
    Phi, _ = rk4_discretisation(A, B, model.dt)
    Pd = solve_discrete_are(Phi.T, C.T, W * model.dt, R)  # Q per step W h, R_c / h = R
    P_post = Pd - Pd @ C.T @ np.linalg.solve(C @ Pd @ C.T + R, C @ Pd)
    np.testing.assert_allclose(est.cov, P_post, rtol=1e-9)


@pytest.mark.parametrize("model", [PendulumModel(), VanDerPolModel()], ids=["pendulum", "vanderpol"])
def test_ekf_with_one_substep_is_the_discrete_ekf_with_matched_noise(model: SDCModel) -> None:
    """Default noise: ``W h = Sigma_w dt^2`` and ``R_c / h = R``, so the two EKFs coincide."""
    x0 = model.x_target + np.array([0.5, 0.3])
    us, ys, _ = simulate(model, x0, 200, 5, lambda j: np.array([2.0 * np.sin(0.05 * j)]))
    ekf, dekf = ExtendedKalmanFilter(model), DiscreteExtendedKalmanFilter(model)
    for est in (ekf, dekf):
        est.reset(x0 - 0.2, np.eye(2))
    for u, y in zip(us, ys, strict=True):
        np.testing.assert_allclose(ekf.update(u, y), dekf.update(u, y), rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(ekf.cov, dekf.cov, rtol=1e-10, atol=1e-16)


# --------------------------------------------------------------- discrete cross-checks
@pytest.mark.parametrize("which", ["pendulum", "vanderpol", "pendulum-3-substeps", "ode"])
def test_flow_jacobian_is_the_flow_and_its_derivative(which: str) -> None:
    model = {"pendulum": PendulumModel, "vanderpol": VanDerPolModel,
             "pendulum-3-substeps": lambda: PendulumModel(substeps=3), "ode": pendulum_ode}[which]()
    rng = np.random.default_rng(4)
    for _ in range(5):
        x = model.x_target + rng.normal(size=2)
        u = rng.normal(size=1)
        x_next, F, k = np.empty(2), np.empty((2, 2)), model.substeps
        flow_kernel(model.rows(), True)(x, u, model.rows().params, model.dt / k, k, x_next, F, np.empty((5, 2)),
                                        np.empty((6, 2, 2)), np.zeros((2, 1)), np.zeros((1, 2)))
        np.testing.assert_array_equal(x_next, model.flow(x, u))  # the same operations as the one RK4
        eps = 1e-6
        F_fd = np.stack([(model.flow(x + eps * d, u) - model.flow(x - eps * d, u)) / (2 * eps) for d in np.eye(2)],
                        axis=1)
        np.testing.assert_allclose(F, F_fd, rtol=1e-7, atol=1e-8)


def test_discrete_ekf_equals_filterpy_on_a_linear_model() -> None:
    """filterpy's KalmanFilter with the RK4 transition (to 1e-10) and with expm (to RK4's truncation)."""
    from filterpy.kalman import KalmanFilter

    model = PendulumModel(g=0.0, substeps=2)
    A, B, C = np.array([[0.0, 1.0], [0.0, -1.0]]), np.array([[0.0], [1.0 / 1.125]]), np.array([[1.0, 0.0]])
    x0 = model.x_target + np.array([0.5, -0.2])
    us, ys, _ = simulate(model, x0, 300, 6, lambda j: np.array([2.0 * np.sin(0.007 * j)]))
    ours = DiscreteExtendedKalmanFilter(model, process_cov=0.1 * np.eye(2), meas_cov=0.05)
    ours.reset(x0, 0.5 * np.eye(2))
    refs = []
    for Phi, Bd in (rk4_discretisation(A, B, model.dt / 2, 2), exact_discretisation(A, B, model.dt)):
        kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
        kf.F, kf.B, kf.H, kf.Q, kf.R = Phi, Bd, C, 0.1 * np.eye(2) * model.dt**2, np.array([[0.05]])
        kf.x, kf.P = x0.reshape(2, 1).copy(), 0.5 * np.eye(2)
        refs.append(kf)
    for u, y in zip(us, ys, strict=True):
        ours.update(u, y)
        for kf, tol in zip(refs, (1e-10, 1e-8), strict=True):
            kf.predict(u=u.reshape(1, 1))
            kf.update(y.reshape(1, 1))
            np.testing.assert_allclose(ours.mean, kf.x.ravel(), rtol=tol, atol=tol)
            np.testing.assert_allclose(ours.cov, kf.P, rtol=tol, atol=tol * 1e-3)


def test_discrete_ekf_equals_filterpy_with_two_outputs() -> None:
    """The Joseph update for p = 2 (a 3-state ODEModel) against filterpy's KalmanFilter."""
    from filterpy.kalman import KalmanFilter

    A = np.array([[-1.0, 1.0, 0.0], [0.0, -2.0, 1.0], [1.0, 0.0, -0.5]])
    B, C = np.array([[0.0], [0.0], [1.0]]), np.array([[1.0, 0.5, 0.0], [0.0, 0.0, 1.0]])
    model = linear_ode_model(A, B, C)
    R = np.array([[0.02, 0.005], [0.005, 0.03]])
    Q = np.diag([0.1, 0.2, 0.3])
    us, ys, _ = simulate(model, np.ones(3), 60, 7)
    ours = DiscreteExtendedKalmanFilter(model, process_cov=Q, meas_cov=R)
    ours.reset(np.zeros(3), np.eye(3))
    kf = KalmanFilter(dim_x=3, dim_z=2, dim_u=1)
    Phi, Bd = rk4_discretisation(A, B, model.dt)
    kf.F, kf.B, kf.H, kf.Q, kf.R = Phi, Bd, C, Q * model.dt**2, R
    kf.x, kf.P = np.zeros((3, 1)), np.eye(3)
    for u, y in zip(us, ys, strict=True):
        ours.update(u, y)
        kf.predict(u=u.reshape(1, 1))
        kf.update(y.reshape(2, 1))
        np.testing.assert_allclose(ours.mean, kf.x.ravel(), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ours.cov, kf.P, rtol=1e-9, atol=1e-14)


def test_discrete_ekf_agrees_with_filterpy_ekf_on_the_pendulum() -> None:
    from filterpy.kalman import ExtendedKalmanFilter as FilterpyEKF

    model = PendulumModel()
    Qd, R = 0.1 * np.eye(2) * model.dt**2, np.array([[0.1]])

    class FlowEKF(FilterpyEKF):
        def predict_x(self, u=0):
            self.x = model.flow(self.x.ravel(), u).reshape(-1, 1)

    x0 = np.array([np.pi + 0.5, 0.0])
    us, ys, _ = simulate(model, x0, 200, 5, lambda j: np.array([3.0 * np.sin(0.05 * j)]))
    ref = FlowEKF(dim_x=2, dim_z=1)
    ref.x, ref.P, ref.Q, ref.R = (x0 - 0.3).reshape(2, 1), np.eye(2), Qd, R
    ours = DiscreteExtendedKalmanFilter(model, process_cov=0.1 * np.eye(2), meas_cov=R)
    ours.reset(x0 - 0.3, np.eye(2))
    eps = 1e-6
    for u, y in zip(us, ys, strict=True):
        x = ref.x.ravel()
        ref.F = np.stack([(model.flow(x + eps * d, u) - model.flow(x - eps * d, u)) / (2 * eps) for d in np.eye(2)],
                         axis=1)
        ref.predict(u=u)
        ref.update(y.reshape(1, 1), lambda z: model.jac_h(z.ravel()), lambda z: model.h(z.ravel()).reshape(1, 1))
        ours.update(u, y)
        np.testing.assert_allclose(ours.mean, ref.x.ravel(), rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(ours.cov, ref.P, rtol=1e-6, atol=1e-10)


# --------------------------------------------------- 3. no divergence, 5. no stray exceptions
def _lqr_gain(model: SDCModel) -> np.ndarray:
    A, B = model.A(model.x_target), model.B(model.x_target)
    P = solve_continuous_are(A, B, model.Q, model.R)
    return np.linalg.solve(model.R, B.T @ P)


@pytest.mark.parametrize("system", ["pendulum-closed-loop", "pendulum-open-loop", "vanderpol-open-loop"])
@pytest.mark.parametrize("name,substeps", [("sdre-kf", 1), ("sdre-kf", 7), ("ekf", 1), ("ekf", 7), ("dekf", None)])
@pytest.mark.parametrize("prior_cov,meas_cov", [(1e4, None), (1.0, 1e-10), (1e4, 1e-10)])
def test_large_prior_and_tiny_measurement_noise_stay_finite(system: str, name: str, substeps: int | None,
                                                            prior_cov: float, meas_cov: float | None) -> None:
    """0.1's EKF raised FloatingPointError at step 1 from P0 = 100 I (an Euler step of the Riccati
    equation with dt |K| >> 2); every filter now runs 1000 steps finite from P0 up to 1e4 I and with
    the filter's R down to 1e-10 (against the true 0.01)."""
    pend = system.startswith("pendulum")
    model = PendulumModel() if pend else VanDerPolModel()
    x0 = np.array([np.pi + 0.5, 0.0]) if pend else np.array([1.0, 1.0])
    prior = x0 if pend else np.zeros(2)  # the paper's priors
    K = _lqr_gain(model) if system == "pendulum-closed-loop" else None
    kwargs = {} if substeps is None else {"substeps": substeps}
    est = FILTERS[name](model, meas_cov=meas_cov, **kwargs)
    xh = est.reset(prior, prior_cov * np.eye(2))
    rng = np.random.default_rng(8)
    x = x0.copy()
    for j in range(1000):
        if K is not None:
            u = np.clip(-K @ (xh - model.x_target), model.action_low, model.action_high)
        else:
            u = np.array([2.0 * np.sin(0.7 * j * model.dt)]) if pend else np.zeros(1)
        x = model.flow(x, u) + model.dt * 0.1 * rng.standard_normal(2)
        xh = est.update(u, model.h(x) + 0.1 * rng.standard_normal(1))
    assert np.all(np.isfinite(xh)) and np.all(np.isfinite(est.cov))
    assert np.abs(xh[0] - x[0]) < 0.5  # still tracking the measured state
    if name != "sdre-kf":
        assert np.all(np.linalg.eigvalsh(est.cov) > 0.0)  # the Joseph form keeps P positive definite


@pytest.mark.parametrize("name", list(FILTERS))
def test_tiny_meas_cov_and_overflow(name: str) -> None:
    """0.1's SDRE-KF raised ``ValueError: math domain error`` on the first update with meas_cov=1e-14;
    an overflow inside a filter ends as FloatingPointError naming it, never another exception."""
    model = PendulumModel()
    est = FILTERS[name](model, meas_cov=1e-14)
    x0 = np.array([np.pi + 0.5, 0.0])
    est.reset(x0, np.eye(2))
    for _ in range(20):
        m = est.update(np.zeros(1), np.array([np.pi + 0.4]))
    assert np.all(np.isfinite(m)) and abs(m[0] - (np.pi + 0.4)) < 1e-5
    vdp = FILTERS[name](VanDerPolModel())  # the cubic drift overflows from an absurd measurement
    vdp.reset(np.zeros(2), np.eye(2))
    with pytest.raises(FloatingPointError, match=type(vdp).__name__):
        for _ in range(5):
            vdp.update(np.zeros(1), np.array([1e200]))
    cubic = ODEModel(lambda x, u: np.array([x[1], -x[0] ** 3 - x[1] + u[0]]), lambda x: x[:1], n_state=2,
                     n_action=1, n_obs=1)
    with np.errstate(all="raise"):  # Python rows too, even where numpy is set to raise
        py = FILTERS[name](cubic)
        py.reset(np.zeros(2), np.eye(2))
        with pytest.raises(FloatingPointError, match=type(py).__name__):
            for _ in range(5):
                py.update(np.zeros(1), np.array([1e200]))


# ----------------------------------------------------- 4., 6. detectability and general models
def test_sdre_kf_runs_on_a_detectable_lorenz_model() -> None:
    """At the origin the Lorenz pair (A, C = [1, 0, 0]) is not observable (z decouples) but detectable
    (z decays): 0.1 raised RiccatiError at reset; the filter ARE has a stabilising solution."""
    model = lorenz_model()
    A0, C0 = model.A(np.zeros(3)), model.C(np.zeros(3))
    assert np.linalg.matrix_rank(control.obsv(A0, C0)) < 3  # python-control: not observable
    S = solve_continuous_are(A0.T, C0.T, model.process_cov * model.dt, model.meas_cov * model.dt)
    est = SDREKalmanFilter(model)
    est.reset(np.zeros(3), np.eye(3))
    assert est.diagnostics["reset_gain_at_target"] == 0
    np.testing.assert_allclose(est.cov, S, rtol=1e-7, atol=1e-12)
    x0 = np.array([1.0, 1.0, 1.0])
    us, ys, xs = simulate(model, x0, 150, 9, lambda j: np.zeros(1))
    err = np.array([est.update(u, y) - x for u, y, x in zip(us, ys, xs, strict=True)])
    assert np.all(np.isfinite(err))
    assert np.abs(err[-30:]).max() < 0.5  # tracking the chaotic truth


def test_python_path_and_compiled_path_are_the_same_algorithm() -> None:
    """The pendulum as a user's ODEModel (Python rows, scipy-side ARE, integral SDC factorisation)
    against the compiled PendulumModel (closed-form ARE): the same filter up to rounding."""
    compiled, python = PendulumModel(), pendulum_ode()
    x0 = np.array([np.pi + 0.5, 0.0])
    us, ys, _ = simulate(compiled, x0, 40, 10)
    for name, cls in FILTERS.items():
        kwargs = {"substeps": 2} if name in CONTINUOUS else {}
        a, b = cls(compiled, **kwargs), cls(python, **kwargs)
        a.reset(x0, np.eye(2))
        b.reset(x0, np.eye(2))
        for u, y in zip(us, ys, strict=True):
            np.testing.assert_allclose(a.update(u, y), b.update(u, y), rtol=1e-10, atol=1e-11)
            np.testing.assert_allclose(a.cov, b.cov, rtol=1e-7, atol=1e-12)
        assert a.diagnostics == b.diagnostics


def test_sdre_kf_holds_the_last_valid_solution_where_the_are_fails() -> None:
    model = BlindModel("negative")
    est = SDREKalmanFilter(model)
    with pytest.raises(RiccatiError, match="no gain to start from"):
        est.reset([-1.0, 0.0], np.eye(2))  # blind at the prior mean and at the target
    with pytest.raises(RuntimeError, match="reset"):
        est.update(np.zeros(1), np.zeros(1))  # a failed reset leaves no filter to update
    est.reset([0.5, -5.0], np.eye(2))  # x2 < 0 carries x1 below 0, where (A, C) is not detectable
    held = 0
    for _ in range(30):
        before, cov_before = est.diagnostics["riccati_failures"], est.cov
        est.update(np.zeros(1), np.array([np.nan]))
        if est.diagnostics["riccati_failures"] > before:
            held += 1
            assert est.mean[0] <= 0.0
            np.testing.assert_array_equal(est.cov, cov_before)  # the last valid S is held
            np.testing.assert_array_equal(est.gain, 0.0)  # L = S C(x)' R_c^{-1} with C(x) = 0
        else:
            assert est.mean[0] > 0.0
    d = est.diagnostics
    assert held >= 15 and d["held_gain_steps"] == d["riccati_failures"] == held  # one sub-step per step
    assert np.all(np.isfinite(est.mean)) and np.all(np.isfinite(est.cov))
    sub = SDREKalmanFilter(model, substeps=4)
    sub.reset([0.5, -5.0], np.eye(2))
    for _ in range(30):
        sub.update(np.zeros(1), np.array([np.nan]))
    assert sub.diagnostics["riccati_failures"] > sub.diagnostics["held_gain_steps"] > 0


def test_sdre_kf_reset_falls_back_on_the_target() -> None:
    model = BlindModel("far")  # detectable only near the target
    est = SDREKalmanFilter(model)
    est.reset([2.0, 0.0], np.eye(2))
    assert est.diagnostics["reset_gain_at_target"] == 1
    ref = SDREKalmanFilter(model)
    ref.reset([0.0, 0.0], np.eye(2))
    np.testing.assert_array_equal(est.cov, ref.cov)
    est.reset([0.1, 0.0], np.eye(2))
    assert est.diagnostics["reset_gain_at_target"] == 0
    est.reset(np.array([[2.0, 0.0], [0.1, 0.0], [-3.0, 1.0]]), np.eye(2))
    np.testing.assert_array_equal(est.diagnostics["reset_gain_at_target"], [1, 0, 1])
    blind = SDREKalmanFilter(BlindModel("negative"))
    blind.reset(np.array([[1.0, 0.0], [0.5, 0.0]]), np.eye(2))
    with pytest.raises(RiccatiError, match=r"copies \[1\]"):
        blind.reset(np.array([[1.0, 0.0], [-0.5, 0.0]]), np.eye(2), mask=np.array([False, True]))
    assert issubclass(RiccatiError, np.linalg.LinAlgError)


# ---------------------------------------------------------- 7. one class, one env or a batch
def _batch_against_singles(make: Callable[[], Any], model: SDCModel, x0s: np.ndarray, T: int) -> None:
    N = len(x0s)
    rng = np.random.default_rng(11)
    us = rng.uniform(-2, 2, (T, N, 1))
    ys = model.h(x0s)[None] + 0.3 * rng.standard_normal((T, N, 1))
    ys[5, 1] = np.nan  # one missing measurement
    ys[9] = np.nan  # a step without any
    batch, singles = make(), [make() for _ in range(N)]
    batch.reset(x0s, np.eye(2))
    for s, m in zip(singles, x0s, strict=True):
        s.reset(m, np.eye(2))
    new = x0s[::-1].copy()
    for t in range(T):
        if t == T // 2:  # a partial reset
            mask = np.arange(N) % 2 == 0
            batch.reset(new, 0.5 * np.eye(2), mask=mask)
            for i in np.flatnonzero(mask):
                singles[i].reset(new[i], 0.5 * np.eye(2))
        active = np.ones(N, dtype=bool)
        active[t % N] = t % 3 != 0
        mb = batch.update(us[t], ys[t], active=active)
        for i, s in enumerate(singles):
            if active[i]:
                s.update(us[t, i], ys[t, i])
        np.testing.assert_array_equal(mb, np.array([s.mean for s in singles]))
        np.testing.assert_array_equal(batch.cov, np.array([s.cov for s in singles]))
        if hasattr(batch, "gain"):
            np.testing.assert_array_equal(batch.gain, np.array([s.gain for s in singles]))
    for key in batch.counters:
        np.testing.assert_array_equal(batch.diagnostics[key], [s.diagnostics[key] for s in singles], key)
    assert batch.totals()["steps"] > batch.diagnostics["steps"].sum()  # the partial reset folded counts in


@pytest.mark.parametrize("name", list(FILTERS))
@pytest.mark.parametrize("system", ["pendulum", "vanderpol"])
def test_batch_copies_equal_single_filters_bit_for_bit(name: str, system: str) -> None:
    model = PendulumModel() if system == "pendulum" else VanDerPolModel()
    x0s = model.x_target + np.array([[0.5, 0.0], [1.5, 1.0], [0.0, 0.0], [-2.0, 3.0]])
    kwargs = {"substeps": 3} if name in CONTINUOUS else {}
    _batch_against_singles(lambda: FILTERS[name](model, 0.1 * np.eye(2), 0.1, **kwargs), model, x0s, 40)


@pytest.mark.parametrize("name", list(FILTERS))
def test_batch_copies_equal_single_filters_on_python_rows(name: str) -> None:
    model = pendulum_ode()
    x0s = model.x_target + np.array([[0.5, 0.0], [1.5, 1.0], [0.0, 0.0]])
    _batch_against_singles(lambda: FILTERS[name](model), model, x0s, 14)


def test_one_filter_serves_one_env_and_a_batch() -> None:
    model = PendulumModel()
    f = SDREKalmanFilter(model)
    x0 = np.array([np.pi + 0.5, 0.0])
    f.reset(np.tile(x0, (8, 1)), np.eye(2))
    assert f.batched and f.num_envs == 8
    assert f.update(np.zeros((8, 1)), np.full(8, np.pi + 0.4)).shape == (8, 2)  # (N,) when p == 1
    assert f.cov.shape == (8, 2, 2) and f.gain.shape == (8, 2, 1)
    assert np.all(f.mean == f.mean[0])
    f.reset(x0, np.eye(2))
    assert not f.batched and f.mean.shape == (2,) and f.cov.shape == (2, 2) and f.gain.shape == (2, 1)
    assert isinstance(f.diagnostics["substeps"], int)


@pytest.mark.parametrize("name", list(FILTERS))
def test_pickle_and_deepcopy_continue_bit_identically(name: str) -> None:
    model = VanDerPolModel()
    x0s = np.array([[1.0, 1.0], [0.0, 0.5]])
    us, ys, _ = simulate(model, x0s[0], 60, 12)
    for batch in (False, True):
        est = FILTERS[name](model)
        est.reset(x0s if batch else x0s[0], np.eye(2))
        U = (lambda u: np.tile(u, (2, 1))) if batch else (lambda u: u)
        for u, y in zip(us[:30], ys[:30], strict=True):
            est.update(U(u), U(y))
        clones = [pickle.loads(pickle.dumps(est)), copy.deepcopy(est)]
        for u, y in zip(us[30:], ys[30:], strict=True):
            m = est.update(U(u), U(y))
            for c in clones:
                np.testing.assert_array_equal(c.update(U(u), U(y)), m)
                np.testing.assert_array_equal(c.cov, est.cov)
        for c in clones:
            assert c.totals() == est.totals()


@pytest.mark.parametrize("name", list(FILTERS))
def test_deterministic_and_missing_measurements_predict_only(name: str) -> None:
    model = PendulumModel()
    x0 = np.array([np.pi + 0.2, 0.1])
    u = np.array([1.0])
    a, b = FILTERS[name](model), FILTERS[name](model)
    for est in (a, b):
        est.reset(x0, 0.01 * np.eye(2))
    x1 = a.update(u, np.array([np.nan]))
    np.testing.assert_array_equal(x1, model.flow(x0, u))  # predict only: the model's RK4 flow
    assert a.diagnostics["missing_measurements"] == 1
    if name == "sdre-kf":
        S = solve_continuous_are(model.A(x1).T, model.C(x1).T, a.process_cov, a.meas_intensity)
        np.testing.assert_allclose(a.cov, S, rtol=1e-9)  # the ARE solution at the estimate
    us, ys, _ = simulate(model, x0, 50, 13)
    b.update(u, np.array([np.nan]))
    for uu, y in zip(us, ys, strict=True):
        np.testing.assert_array_equal(a.update(uu, y), b.update(uu, y))


# ----------------------------------------------------------------------- 8. names and options
def test_public_names() -> None:
    assert (SDREKalmanFilter.name, ExtendedKalmanFilter.name, DiscreteExtendedKalmanFilter.name) == \
        ("sdre-kf", "ekf", "dekf")
    assert SDREKalmanFilter.time_model == ExtendedKalmanFilter.time_model == "continuous"
    assert DiscreteExtendedKalmanFilter.time_model == "discrete"
    assert {"held_gain_steps", "riccati_failures", "substeps", "reset_gain_at_target"} <= \
        set(SDREKalmanFilter.counters)
    model = PendulumModel()
    est = SDREKalmanFilter(model, 0.1, 0.1)
    np.testing.assert_array_equal(est.process_cov, 0.1 * np.eye(2))
    np.testing.assert_array_equal(est.meas_intensity, [[0.1 * model.dt]])
    np.testing.assert_array_equal(SDREKalmanFilter(model).process_cov, model.process_cov * model.dt)
    np.testing.assert_array_equal(DiscreteExtendedKalmanFilter(model).process_cov, model.process_cov)
    with pytest.raises(RuntimeError, match="reset"):
        _ = est.gain


@pytest.mark.parametrize("bad", [0, -1, True, False, 1.5, 4.0, np.nan, np.inf, "a", None, [2], 1e300, 10**300,
                                 MAX_SUBSTEPS + 1])
@pytest.mark.parametrize("name", list(CONTINUOUS))
def test_substeps_are_validated(name: str, bad: Any) -> None:
    with pytest.raises(ValueError, match=rf"substeps must be an integer in \[1, {MAX_SUBSTEPS}\]"):
        CONTINUOUS[name](PendulumModel(), substeps=bad)


@pytest.mark.parametrize("name", list(FILTERS))
def test_bad_options_and_inputs_raise_clear_errors(name: str) -> None:
    model = PendulumModel()
    cls = FILTERS[name]
    if name in CONTINUOUS:
        assert cls(model, substeps=np.int64(3)).substeps == 3
        assert cls(model, substeps=MAX_SUBSTEPS).substeps == MAX_SUBSTEPS
        with pytest.raises(TypeError):
            cls(model, max_step=0.1)  # 0.1's adaptive options are gone
    with pytest.raises(ValueError, match="process_cov must be positive semi-definite"):
        cls(model, process_cov=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="meas_cov must be positive definite"):
        cls(model, meas_cov=0.0)
    with pytest.raises(ValueError, match=r"process_cov must have shape \(2, 2\)"):
        cls(model, process_cov=np.eye(3))
    with pytest.raises(ValueError, match="meas_cov must be finite"):
        cls(model, meas_cov=np.nan)
    with pytest.raises(ValueError, match="nan_policy"):
        cls(model, nan_policy="ignore")
    with pytest.raises(ValueError, match="model must be an sdre_gym.models.SDCModel"):
        cls(object())
    est = cls(model)
    with pytest.raises(RuntimeError, match="reset"):
        est.update(np.zeros(1), np.zeros(1))
    with pytest.raises(ValueError, match="mean must have shape"):
        est.reset(np.zeros(3), np.eye(2))
    est.reset([np.pi, 0.0], np.eye(2))
    with pytest.raises(ValueError, match=r"u must have shape \(1,\)"):
        est.update(np.zeros(2), np.zeros(1))
    with pytest.raises(ValueError, match="y must not be infinite"):
        est.update(np.zeros(1), [np.inf])
    assert est.diagnostics["steps"] == 0
    strict = cls(model, nan_policy="raise")
    strict.reset([np.pi, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="nan_policy='raise'"):
        strict.update(np.zeros(1), [np.nan])


@pytest.mark.parametrize("cls", [SDREKalmanFilter, ExtendedKalmanFilter])
def test_angle_output_innovation_is_wrapped(cls: type) -> None:
    """A user model with an angle output: an estimate just below +pi and a measurement just above
    -pi differ by 0.02 rad, and the correction is that small, not a jump of 2 pi."""
    model = ODEModel(lambda x, u: np.array([x[1], -math.sin(x[0]) + u[0]]),
                     lambda x: np.array([math.remainder(x[0], 2 * math.pi)]), n_state=2, n_action=1, n_obs=1,
                     x_target=(math.pi, 0.0), dt=0.05, meas_cov=0.01, angle_outputs=(0,))
    est = cls(model)
    x0 = np.array([math.pi - 0.01, 0.0])
    est.reset(x0, 0.01 * np.eye(2))
    x_pred = model.flow(x0, np.zeros(1))
    y = np.array([math.remainder(x_pred[0] + 0.02, 2 * math.pi)])
    assert y[0] < 0.0
    x = est.update(np.zeros(1), y)
    assert abs(x[0] - x_pred[0]) < 0.02
