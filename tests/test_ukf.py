"""The unscented Kalman filter (sdre_gym.estimators.ukf) against filterpy and the exact Kalman filter.

References not written here: filterpy's ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints``
(imported inside the tests: it imports scipy.stats, which is slow), filterpy's linear
``KalmanFilter`` and numpy's Cholesky factorisation. A batch is checked bit for bit against single
filters fed the same inputs, and pickling against an uninterrupted run.
"""

from __future__ import annotations

import copy
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sdre_gym.estimators.ukf import (
    JITTERS,
    UnscentedKalmanFilter,
    chol_jitter,
    merwe_weights,
    sigma_point_parameters,
)
from sdre_gym.models import ODEModel, PendulumModel, VanDerPolModel
from sdre_gym.models.base import SDCModel

REPO_ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- models, data
def f3(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A nonlinear 3-state system with an equilibrium at 0 (control-affine)."""
    return np.array([x[1], -np.sin(x[0]) - 0.4 * x[1] + x[2], -x[2] + 0.5 * x[0] * x[1] + u[0]])


def h3(x: np.ndarray) -> np.ndarray:
    """Two nonlinear measurements of the 3-state system."""
    return np.array([x[0], x[2] + 0.1 * x[1] ** 2])


def ode3() -> ODEModel:
    return ODEModel(f3, h3, n_state=3, n_action=1, n_obs=2, dt=0.02, process_cov=0.05 * np.eye(3),
                    meas_cov=np.diag([0.01, 0.02]))


def linear2() -> ODEModel:
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    return ODEModel(lambda x, u: A @ x + np.array([0.0, 1.0]) * u[0], lambda x: np.array([x[0] + 0.5 * x[1]]),
                    n_state=2, n_action=1, n_obs=1, dt=0.05, process_cov=0.2 * np.eye(2), meas_cov=0.05)


#: model, filter options, prior mean and the true initial state
CASES: dict[str, tuple[Any, dict[str, Any], list[float], list[float]]] = {
    "pendulum": (PendulumModel, {"process_cov": 0.1 * np.eye(2), "meas_cov": 0.1}, [np.pi + 0.2, 0.3],
                 [np.pi + 0.5, 0.0]),
    "vanderpol": (VanDerPolModel, {"alpha": 0.7, "beta": 2.0, "kappa": 0.5}, [0.0, 0.0], [1.0, 1.0]),
    "ode3": (ode3, {"alpha": 0.8, "beta": 1.5, "kappa": 1.0}, [0.3, 0.0, 0.2], [0.5, -0.2, 0.1]),
}


def simulate(model: SDCModel, steps: int, x0: Any, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Actions ``u_k (steps, m)`` and measurements ``y_{k+1} (steps, p)`` under the env's noise
    convention; every 17th measurement is missing (NaN)."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, dtype=np.float64)
    Gw, Gv = np.linalg.cholesky(model.process_cov), np.linalg.cholesky(model.meas_cov)
    us, ys = [], []
    for k in range(steps):
        u = np.array([np.sin(0.05 * k)]) + 0.3 * rng.standard_normal(model.n_action)
        x = model.flow(x, u) + model.dt * Gw @ rng.standard_normal(model.n_state)
        y = model.h(x) + Gv @ rng.standard_normal(model.n_obs)
        if k % 17 == 16:
            y[:] = np.nan
        us.append(u)
        ys.append(y)
    return np.array(us), np.array(ys)


def filterpy_ukf(model: SDCModel, ours: UnscentedKalmanFilter, mean: Any, cov: Any, sqrt: Any = None) -> Any:
    """filterpy's UKF on the same flow, measurement, weights and noise as ``ours``."""
    from filterpy.kalman import MerweScaledSigmaPoints
    from filterpy.kalman import UnscentedKalmanFilter as FilterpyUKF

    points = MerweScaledSigmaPoints(model.n_state, alpha=ours.alpha, beta=ours.beta, kappa=ours.kappa,
                                    sqrt_method=sqrt)
    ref = FilterpyUKF(dim_x=model.n_state, dim_z=model.n_obs, dt=model.dt, hx=model.h,
                      fx=lambda x, dt, u: model.flow(x, u), points=points)
    ref.Q = ours.process_cov * model.dt**2
    ref.R = ours.meas_cov.copy()
    ref.x = np.array(mean, dtype=np.float64)
    ref.P = np.array(cov, dtype=np.float64)
    return ref


def rel_dev(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.abs(a - ref).max() / np.abs(ref).max())


# -------------------------------------------------------------------------------- filterpy
@pytest.mark.parametrize("case", list(CASES))
def test_means_and_covariances_equal_filterpys(case: str) -> None:
    make, options, mean0, x0 = CASES[case]
    model = make()
    ukf = UnscentedKalmanFilter(model, **options)
    P0 = 0.5 * np.eye(model.n_state)
    ukf.reset(mean0, P0)
    ref = filterpy_ukf(model, ukf, mean0, P0)
    np.testing.assert_array_equal(ukf.mean_weights, ref.Wm)
    np.testing.assert_array_equal(ukf.cov_weights, ref.Wc)
    us, ys = simulate(model, 200, x0)
    for u, y in zip(us, ys, strict=True):
        mean = ukf.update(u, y)
        ref.predict(u=u)
        if not np.isnan(y).any():
            ref.update(y)
        assert rel_dev(mean, ref.x) < 1e-10
        assert rel_dev(ukf.cov, ref.P) < 1e-10
        np.testing.assert_array_equal(ukf.cov, ukf.cov.T)
    d = ukf.diagnostics
    assert d == {"steps": 200, "missing_measurements": 11, "cov_repairs": 0}


def test_on_a_linear_model_it_is_the_exact_kalman_filter() -> None:
    """The RK4 flow of a linear ODE is linear (``F x + G u``): the UKF is then the Kalman filter."""
    from filterpy.kalman import KalmanFilter

    model = linear2()
    ukf = UnscentedKalmanFilter(model)
    ukf.reset([1.0, -1.0], np.eye(2))
    F = np.stack([model.flow(e, [0.0]) for e in np.eye(2)], axis=1)
    G = model.flow(np.zeros(2), [1.0]).reshape(2, 1)
    kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
    kf.x, kf.P, kf.F, kf.B = np.array([1.0, -1.0]), np.eye(2), F, G
    kf.H, kf.Q, kf.R = np.array([[1.0, 0.5]]), model.process_cov * model.dt**2, model.meas_cov
    us, ys = simulate(model, 60, [0.5, 0.5], seed=3)
    for u, y in zip(us, ys, strict=True):
        ukf.update(u, y)
        kf.predict(u=u)
        if not np.isnan(y).any():
            kf.update(y)
        np.testing.assert_allclose(ukf.mean, kf.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ukf.cov, kf.P, rtol=1e-9, atol=1e-14)


# ---------------------------------------------------------------------- numerical trouble
@pytest.mark.parametrize("case", ["pendulum", "vanderpol"])
def test_an_absurd_finite_measurement_raises_and_leaves_the_filter_where_it_was(case: str) -> None:
    make, options, mean0, x0 = CASES[case]
    model = make()
    ukf = UnscentedKalmanFilter(model, **options)
    ukf.reset(mean0, np.eye(2))
    us, ys = simulate(model, 20, x0)
    for t in range(10):
        ukf.update(us[t], ys[t])
    before, cov_before = ukf.mean, ukf.cov
    with pytest.raises(FloatingPointError, match=r"UnscentedKalmanFilter.*step 11.*updated estimate has lost "
                       r"its covariance to rounding.*1e\+300"):
        ukf.update(us[10], np.array([1e300]))
    np.testing.assert_array_equal(ukf.mean, before)
    np.testing.assert_array_equal(ukf.cov, cov_before)
    for t in range(11, 20):  # and it goes on from there
        assert np.isfinite(ukf.update(us[t], ys[t])).all()


def test_a_prior_beyond_the_resolution_of_its_covariance_raises() -> None:
    ukf = UnscentedKalmanFilter(PendulumModel())
    ukf.reset([1e300, 0.0], np.eye(2))
    with pytest.raises(FloatingPointError, match="UnscentedKalmanFilter.*prior estimate has lost its covariance"):
        ukf.update([0.0], [np.pi])


def test_a_singular_covariance_is_repaired_and_counted_where_filterpy_fails() -> None:
    model = PendulumModel()
    v = np.array([1.0, 1.0 / 3.0])
    P0 = np.outer(v, v)  # rank one: definiteness lost by rounding
    ukf = UnscentedKalmanFilter(model)
    ukf.reset([np.pi + 0.5, 0.0], P0)
    ref = filterpy_ukf(model, ukf, [np.pi + 0.5, 0.0], P0)
    with pytest.raises(np.linalg.LinAlgError):
        ref.predict(u=np.zeros(1))
    us, ys = simulate(model, 20, [np.pi + 0.5, 0.0])
    for u, y in zip(us, ys, strict=True):
        assert np.isfinite(ukf.update(u, y)).all()
    assert ukf.diagnostics["cov_repairs"] >= 1
    assert ukf.totals()["cov_repairs"] == ukf.diagnostics["cov_repairs"]


def test_an_exactly_known_component_needs_no_repair() -> None:
    """A zero row of the covariance (exact factor ``diag(sqrt)``); filterpy with that square root agrees."""
    model = VanDerPolModel()
    ukf = UnscentedKalmanFilter(model)
    P0 = np.diag([0.5, 0.0])
    ukf.reset([1.0, 1.0], P0)

    def sqrt(M: np.ndarray) -> np.ndarray:
        import scipy.linalg

        return np.diag(np.sqrt(np.diag(M))) if np.count_nonzero(M - np.diag(np.diag(M))) == 0 else \
            scipy.linalg.cholesky(M)

    ref = filterpy_ukf(model, ukf, [1.0, 1.0], P0, sqrt=sqrt)
    us, ys = simulate(model, 30, [1.0, 1.0])
    for u, y in zip(us, ys, strict=True):
        ukf.update(u, y)
        ref.predict(u=u)
        if not np.isnan(y).any():
            ref.update(y)
        assert rel_dev(ukf.mean, ref.x) < 1e-10 and rel_dev(ukf.cov, ref.P) < 1e-10
    assert ukf.diagnostics["cov_repairs"] == 0


def test_chol_jitter() -> None:
    rng = np.random.default_rng(1)
    L = np.empty((4, 4))
    for _ in range(20):  # positive definite: numpy's Cholesky factor
        A = rng.standard_normal((4, 4))
        M = A @ A.T + 0.1 * np.eye(4)
        assert chol_jitter(M, L) == 0
        np.testing.assert_allclose(L, np.linalg.cholesky(M), rtol=1e-12, atol=1e-14)
    v = rng.standard_normal(4)
    M = np.outer(v, v) + np.outer(v[::-1], v[::-1])  # rank two
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(M)
    assert chol_jitter(M, L) == 1  # L L' = M + r (trace / n) I, r one of the jitters
    D = L @ L.T - M
    assert np.abs(D - np.diag(np.diag(D))).max() < 1e-12 * np.abs(M).max()
    r = np.diag(D) / (np.trace(M) / 4)
    np.testing.assert_allclose(r, r[0], rtol=1e-3)
    assert any(np.isclose(r[0], j, rtol=1e-3) for j in JITTERS)
    L2 = np.empty((2, 2))
    assert chol_jitter(np.array([[1.0, 2.0], [2.0, 1.0]]), L2) == 3  # indefinite, not by rounding
    assert chol_jitter(np.array([[-1.0, 0.0], [0.0, -1.0]]), L2) == 3
    assert chol_jitter(np.array([[1.0, np.nan], [np.nan, 1.0]]), L2) == 2
    assert chol_jitter(np.array([[np.inf, 0.0], [0.0, 1.0]]), L2) == 2
    assert chol_jitter(np.zeros((2, 2)), L2) == 0 and not L2.any()
    assert chol_jitter(np.diag([4.0, 0.0]), L2) == 0
    np.testing.assert_array_equal(L2, np.diag([2.0, 0.0]))


# ------------------------------------------------------------------------------- batches
def _batch_vs_singles(case: str, N: int, T: int) -> None:
    make, options, mean0, x0 = CASES[case]
    model = make()
    n = model.n_state
    rng = np.random.default_rng(7)
    means = np.asarray(mean0) + 0.2 * rng.standard_normal((N, n))
    covs = np.stack([np.diag(rng.uniform(0.2, 1.0, n)) for _ in range(N)])
    batch = UnscentedKalmanFilter(model, **options)
    batch.reset(means, covs)
    singles = [UnscentedKalmanFilter(model, **options) for _ in range(N)]
    for s, m, c in zip(singles, means, covs, strict=True):
        s.reset(m, c)
    data = [simulate(model, T, np.asarray(x0) + 0.1 * i, seed=i) for i in range(N)]
    us = np.stack([d[0] for d in data], axis=1)  # (T, N, m)
    ys = np.stack([d[1] for d in data], axis=1)  # (T, N, p)
    ys[3, 1] = np.nan
    for t in range(T):
        if t == T // 2:  # reset copies 0 and N - 1 to a new prior, in the batch and their singles
            mask = np.zeros(N, dtype=bool)
            mask[[0, N - 1]] = True
            batch.reset(np.tile(mean0, (N, 1)), np.eye(n), mask=mask)
            for i in (0, N - 1):
                singles[i].reset(mean0, np.eye(n))
        active = rng.random(N) > 0.2
        out = batch.update(us[t], ys[t], active=active)
        for i, s in enumerate(singles):
            if active[i]:
                s.update(us[t, i], ys[t, i])
            np.testing.assert_array_equal(out[i], s.mean)
            np.testing.assert_array_equal(batch.cov[i], s.cov)
    for key in batch.counters:
        np.testing.assert_array_equal(batch.diagnostics[key], [s.diagnostics[key] for s in singles])
    assert batch.diagnostics["missing_measurements"].sum() > 0


def test_a_batch_copy_equals_a_single_filter_bit_for_bit_compiled() -> None:
    _batch_vs_singles("pendulum", 5, 60)


def test_a_batch_copy_equals_a_single_filter_bit_for_bit_python_rows() -> None:
    _batch_vs_singles("ode3", 3, 12)


def test_a_failing_copy_raises_and_the_others_are_updated() -> None:
    model = VanDerPolModel()
    batch = UnscentedKalmanFilter(model)
    batch.reset(np.zeros((3, 2)), np.eye(2))
    single = UnscentedKalmanFilter(model)
    single.reset(np.zeros(2), np.eye(2))
    u, y = np.zeros((3, 1)), np.array([[0.1], [1e300], [0.1]])
    with pytest.raises(FloatingPointError, match=r"UnscentedKalmanFilter: in copies \[1\]"):
        batch.update(u, y)
    single.update(u[0], y[0])
    np.testing.assert_array_equal(batch.mean, [single.mean, np.zeros(2), single.mean])
    np.testing.assert_array_equal(batch.cov[1], np.eye(2))


@pytest.mark.parametrize("case", ["vanderpol", "ode3"])
@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_pickle_and_deepcopy_mid_run_continue_bit_for_bit(case: str, how: str) -> None:
    make, options, mean0, x0 = CASES[case]
    model = make()
    T = 40 if case == "vanderpol" else 10
    us, ys = simulate(model, T, x0)
    ukf = UnscentedKalmanFilter(model, **options)
    ukf.reset(np.tile(mean0, (2, 1)), np.eye(model.n_state))
    for t in range(T // 2):
        ukf.update(np.tile(us[t], (2, 1)), np.tile(ys[t], (2, 1)))
    twin = pickle.loads(pickle.dumps(ukf)) if how == "pickle" else copy.deepcopy(ukf)
    for t in range(T // 2, T):
        a = ukf.update(np.tile(us[t], (2, 1)), np.tile(ys[t], (2, 1)))
        b = twin.update(np.tile(us[t], (2, 1)), np.tile(ys[t], (2, 1)))
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ukf.cov, twin.cov)
    assert ukf.totals() == twin.totals()


def test_deterministic() -> None:
    model = PendulumModel()
    us, ys = simulate(model, 50, [np.pi + 0.5, 0.0])

    def run() -> np.ndarray:
        ukf = UnscentedKalmanFilter(model)
        ukf.reset([np.pi, 0.0], np.eye(2), seed=123)
        return np.array([np.concatenate([ukf.update(u, y), ukf.cov.ravel()]) for u, y in zip(us, ys, strict=True)])

    np.testing.assert_array_equal(run(), run())


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize(("kwargs", "match"), [
    ({"alpha": 0.0}, r"alpha must be in \(0, 1\]"),
    ({"alpha": 1.5}, r"alpha must be in \(0, 1\]"),
    ({"alpha": np.nan}, "alpha must be finite"),
    ({"alpha": "big"}, "alpha must be a real"),
    ({"alpha": 1e-200}, r"alpha\*\*2 \* \(n \+ kappa\) must be a positive normal number"),
    ({"beta": -0.1}, r"beta must be in \[0, inf\)"),
    ({"beta": np.inf}, "beta must be finite"),
    ({"kappa": -2.0}, r"kappa must be in \(-n, inf\) = \(-2, inf\)"),
    ({"kappa": 1j}, "kappa must be a real"),
    ({"kappa": True}, "kappa must be a real"),
    ({"process_cov": [[1.0, 2.0], [2.0, 1.0]]}, "process_cov must be positive semi-definite"),
    ({"meas_cov": 0.0}, "meas_cov must be positive definite"),
    ({"nan_policy": "ignore"}, "nan_policy"),
])
def test_options_are_validated(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        UnscentedKalmanFilter(PendulumModel(), **kwargs)


def test_parameters_and_weights() -> None:
    assert sigma_point_parameters(0.5, 0.0, None, 2) == (0.5, 0.0, 1.0)
    assert sigma_point_parameters(1.0, 2.0, None, 5) == (1.0, 2.0, 0.0)
    assert sigma_point_parameters(1.0, 2.0, -4.5, 5)[2] == -4.5
    Wm, Wc, spread = merwe_weights(3, 0.5, 2.0, 1.0)
    assert np.isclose(Wm.sum(), 1.0) and spread == 0.25 * 4
    ukf = UnscentedKalmanFilter(PendulumModel(), alpha=0.5, kappa=1.0)
    assert (ukf.alpha, ukf.beta, ukf.kappa) == (0.5, 2.0, 1.0)
    assert ukf.name == "ukf" and ukf.time_model == "discrete"
    assert ukf.counters == ("steps", "missing_measurements", "cov_repairs")


def test_nan_policy_raise_and_missing_rows() -> None:
    strict = UnscentedKalmanFilter(PendulumModel(), nan_policy="raise")
    strict.reset([np.pi, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="nan_policy='raise'"):
        strict.update([0.0], [np.nan])
    with pytest.raises(ValueError, match="y must not be infinite"):
        strict.update([0.0], [np.inf])


def test_the_library_does_not_import_filterpy() -> None:
    code = (
        "import sys, numpy as np\n"
        "from sdre_gym.estimators.ukf import UnscentedKalmanFilter\n"
        "from sdre_gym.models import VanDerPolModel\n"
        "ukf = UnscentedKalmanFilter(VanDerPolModel())\n"
        "ukf.reset([1.0, 1.0], np.eye(2))\n"
        "ukf.update([0.0], [1.0])\n"
        "assert 'filterpy' not in sys.modules and 'scipy.stats' not in sys.modules, 'filterpy imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO_ROOT)
