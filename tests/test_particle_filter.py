"""The particle filter against an exact grid filter, in closed loop, with lost tracks and escapes; seeding."""

from __future__ import annotations

import copy
import dataclasses
import pickle
import re
from typing import Any

import numpy as np
import pytest
from grid_filter import GridFilter, rk4
from scipy.linalg import solve_continuous_are

from sdre_gym.estimators.pf import ParticleFilter, kernel_bandwidth, systematic_resample
from sdre_gym.kernels import ModelRows
from sdre_gym.models import ODEModel, PendulumModel, VanDerPolModel
from sdre_gym.models.base import SDCModel


# ----------------------------------------------------------------------------------- helpers
def simulate(model: SDCModel, x0: Any, us: list[np.ndarray], seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The env's model: ``x' = Phi_dt(x, u) + dt w``, ``y = h(x') + v``; returns ``xs (T, n)``, ``ys (T, p)``."""
    rng = np.random.default_rng(seed)
    Lw = np.linalg.cholesky(model.process_cov)
    Lv = np.linalg.cholesky(model.meas_cov)
    x = np.asarray(x0, dtype=np.float64)
    xs, ys = [], []
    for u in us:
        x = model.flow(x, u) + model.dt * (Lw @ rng.standard_normal(model.n_state))
        xs.append(x)
        ys.append(model.h(x) + Lv @ rng.standard_normal(model.n_obs))
    return np.array(xs), np.array(ys)


class PythonRows:
    """A paper model whose row functions run as Python: the kernels built on them are not compiled."""

    def rows(self) -> ModelRows:
        return dataclasses.replace(super().rows(), jit=False, key=None)  # type: ignore[misc]


class PythonPendulum(PythonRows, PendulumModel):
    pass


class PythonVanDerPol(PythonRows, VanDerPolModel):
    pass


def lorenz_model() -> ODEModel:
    """Lorenz's system (s = 10, r = 28, b = 8/3) with the action on the second state, ``x`` measured."""
    s, r, b = 10.0, 28.0, 8.0 / 3.0

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([s * (x[1] - x[0]), x[0] * (r - x[2]) - x[1] + u[0], x[0] * x[1] - b * x[2]])

    return ODEModel(f, lambda x: x[:1], n_state=3, n_action=1, n_obs=1)


def run(pf: ParticleFilter, us: Any, ys: Any) -> np.ndarray:
    """Every step's mean and covariance, flattened side by side."""
    return np.array([np.concatenate([pf.update(u, y).ravel(), pf.cov.ravel()]) for u, y in zip(us, ys, strict=True)])


# ------------------------------------------------------------------------- the grid reference
def test_grid_filter_is_exact_on_a_linear_model() -> None:
    """The reference itself: on a linear Gaussian model the grid filter is filterpy's Kalman filter."""
    from filterpy.kalman import KalmanFilter

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:  # a damped oscillator driven on x1
        return np.stack([x[:, 1], -2.0 * x[:, 0] - 0.5 * x[:, 1] + u[..., 0]], axis=1)

    dt, Sw, R = 0.01, np.diag([0.01, 0.04]), np.array([[0.01]])
    F = rk4(f, np.eye(2), np.zeros(1), dt, 1).T  # the RK4 step of a linear ODE is linear: its matrix
    Bd = rk4(f, np.zeros((1, 2)), np.ones(1), dt, 1).T
    for P0 in (np.eye(2), np.diag([0.01, 0.04])):
        kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
        kf.F, kf.B, kf.H, kf.Q, kf.R = F, Bd, np.array([[1.0, 0.0]]), Sw * dt**2, R
        kf.x, kf.P = np.array([1.0, 0.0]), P0.copy()
        grid = GridFilter(f, lambda x: x[:, :1], dt, Sw, R, n_grid=160, width=7.0)
        grid.reset([1.0, 0.0], P0)
        rng = np.random.default_rng(0)
        x = np.array([1.2, -0.3])
        for k in range(30):
            u = np.array([np.sin(0.3 * k)])
            x = F @ x + Bd[:, 0] * u[0] + dt * np.sqrt(np.diag(Sw)) * rng.standard_normal(2)
            y = x[:1] + 0.1 * rng.standard_normal(1)
            kf.predict(u=u)
            kf.update(y)
            mean, cov = grid.update(u, y)
            sd = np.sqrt(np.diag(kf.P))
            np.testing.assert_allclose(mean, kf.x, rtol=0, atol=1e-4 * sd.min())
            np.testing.assert_allclose(cov, kf.P, rtol=1e-4, atol=1e-4 * np.abs(kf.P).max())


def _scenario(system: str, T: int) -> tuple[SDCModel, np.ndarray, list[np.ndarray], np.ndarray]:
    """The paper's priors (P0 = I; the pendulum at its true start, Van der Pol at the target) and a
    slowly varying open-loop action; returns the model, prior mean, actions and measurements."""
    if system == "pendulum":
        model, x0, m0 = PendulumModel(), np.array([np.pi + 0.5, 0.0]), np.array([np.pi + 0.5, 0.0])
    else:
        model, x0, m0 = VanDerPolModel(), np.array([1.0, 1.0]), np.zeros(2)
    us = [np.array([0.5 * np.sin(0.05 * k)]) for k in range(T)]
    _, ys = simulate(model, x0, us, seed=0)
    return model, m0, us, ys


def posterior_agreement(system: str, seeds: int = 200, **pf_kwargs: Any) -> tuple[float, float]:
    """The PF against the grid filter on :func:`_scenario` (60 steps): the seed-averaged posterior
    mean's error in posterior standard deviations (RMS over steps and states) and the seed-averaged
    variance over the exact one (mean over steps and states). ``seeds`` copies in one batch, copy
    ``i`` seeded ``i``."""
    T = 60
    model, m0, us, ys = _scenario(system, T)
    P0 = np.eye(2)
    grid = GridFilter(model.f, model.h, model.dt, model.process_cov, model.meas_cov, substeps=model.substeps,
                      n_grid=160, width=7.0)
    grid.reset(m0, P0)
    exact = [grid.update(u, y) for u, y in zip(us, ys, strict=True)]
    g_mean = np.array([e[0] for e in exact])
    g_sd = np.sqrt(np.array([np.diag(e[1]) for e in exact]))
    pf = ParticleFilter(model, **pf_kwargs)
    pf.reset(np.tile(m0, (seeds, 1)), P0, seed=0)
    means, variances = [], []
    for u, y in zip(us, ys, strict=True):
        means.append(pf.update(np.tile(u, (seeds, 1)), np.tile(y, (seeds, 1))))
        variances.append(np.diagonal(pf.cov, axis1=1, axis2=2))
    err = (np.mean(means, axis=1) - g_mean) / g_sd
    return float(np.sqrt((err**2).mean())), float((np.mean(variances, axis=1) / g_sd**2).mean())


@pytest.mark.parametrize("system", ["pendulum", "vanderpol"])
def test_regularised_pf_matches_the_exact_posterior(system: str) -> None:
    """The default PF's posterior (500 particles, the model's noise), averaged over 200 seeds, has the
    exact posterior's mean (within 0.05 posterior sd, RMS over steps and states) and variance (5%).

    A plain Gaussian jitter after resampling (the earlier regulariser) widens the cloud at every
    resampling and fails both bounds here.
    """
    rms, ratio = posterior_agreement(system)
    assert rms < 0.05, rms
    assert abs(ratio - 1.0) < 0.05, ratio


def test_liu_west_kernel_keeps_the_weighted_mean_and_covariance() -> None:
    """After resampling the cloud keeps the weighted moments (the jitter alone would add h^2 of the
    covariance); every particle is distinct. regularization=0: the plain bootstrap filter, duplicates."""
    model = PendulumModel()
    P = 20000
    for reg in (1.0, 2.5, 0.0):
        pf = ParticleFilter(model, n_particles=P, resample_threshold=1.0, regularization=reg, seed=3)
        pf.reset([np.pi, 0.0], 0.1 * np.eye(2))
        pf.update(np.zeros(1), np.array([np.pi + 0.05]))
        assert pf.diagnostics["resamples"] == 1
        C, X = pf.cov, pf.particles
        np.testing.assert_allclose(np.diag(np.cov(X.T, bias=True)) / np.diag(C), 1.0, rtol=0.03)
        np.testing.assert_allclose(X.mean(axis=0), pf.mean, rtol=0, atol=0.03 * np.sqrt(np.diag(C)).min())
        np.testing.assert_array_equal(pf.weights, np.full(P, 1.0 / P))
        unique = len(np.unique(X[:, 0]))
        assert unique == P if reg else unique < 0.8 * P
    assert ParticleFilter(model, regularization=0.0).bandwidth == 0.0
    assert ParticleFilter(model).bandwidth == pytest.approx(kernel_bandwidth(500, 2))


# ------------------------------------------------------------------------------ closed loop
def _lqr_closed_loop(N: int, T: int, seed: int, **kwargs: Any) -> tuple[np.ndarray, ParticleFilter]:
    """``N`` pendulum runs from the paper's start under ``u = -K (x_hat - x*)`` (LQR on the upright's
    linearisation), one batch of ``N`` filters; returns the angle errors ``(T, N)``."""
    model = PendulumModel()
    A = np.array([[0.0, 1.0], [model.g / model.l, -model.k / model.m]])
    B = np.array([[0.0], [1.0 / (model.m * model.l**2)]])
    K = np.linalg.solve(model.R, B.T @ solve_continuous_are(A, B, model.Q, model.R))
    rng = np.random.default_rng(seed)
    X = np.tile([np.pi + 0.5, 0.0], (N, 1))
    pf = ParticleFilter(model, **kwargs)
    x_hat = pf.reset(X.copy(), np.eye(2), seed=seed)
    sw, sv = np.sqrt(np.diag(model.process_cov)), np.sqrt(model.meas_cov[0, 0])
    err = np.empty((T, N))
    for k in range(T):
        U = np.clip(-(x_hat - model.x_target) @ K.T, model.action_low, model.action_high)
        X = model.flow(X, U) + model.dt * sw * rng.standard_normal((N, 2))
        x_hat = pf.update(U, X[:, :1] + sv * rng.standard_normal((N, 1)))
        err[k] = X[:, 0] - x_hat[:, 0]
    return err, pf


def test_regularised_pf_keeps_track_in_300_closed_loop_runs() -> None:
    """Lost track: ``|theta - theta_hat| >= 0.3 rad`` at some step of the second half (3 s runs). The
    default PF loses none of 300 runs; the plain bootstrap filter, with the same tiny matched process
    noise, loses many (its cloud collapses onto a few points after resampling)."""
    err, pf = _lqr_closed_loop(300, 300, seed=1)
    lost = (np.abs(err[150:]) >= 0.3).any(axis=0)
    assert lost.sum() == 0
    assert pf.diagnostics["recoveries"].sum() == 0 and pf.diagnostics["dead_particles"].sum() == 0
    assert np.median(np.sqrt((err[150:] ** 2).mean(axis=0))) < 0.03
    err0, _ = _lqr_closed_loop(100, 300, seed=1, regularization=0.0)
    assert (np.abs(err0[150:]) >= 0.3).any(axis=0).sum() >= 5


# ------------------------------------------------------------------------- numerical trouble
def test_escaped_particles_are_dead_not_cloud_spread() -> None:
    """Van der Pol escapes to infinity outside its unstable limit cycle. Without measurements the
    particles that escape die (weight 0, counted) instead of widening the cloud and its jitter."""
    model = VanDerPolModel()
    pf = ParticleFilter(model, seed=0)
    box = 10.0 * model.state_high  # the escape box: the safe region scaled by escape_factor = 10
    pf.reset([0.0, 0.0], np.eye(2))
    for _ in range(300):
        pf.update(np.zeros(1), np.array([np.nan]))
        assert np.all(np.sqrt(np.diag(pf.cov)) <= box)
    d = pf.diagnostics
    assert d["missing_measurements"] == 300 and d["dead_particles"] > 0 and d["resamples"] > 0
    assert np.all(np.isfinite(pf.particles))
    # a prior far outside the region: most particles die at once; the estimate stays in the box, or,
    # where every particle died, the filter says so
    survived = 0
    for seed in range(8):
        pf.reset([0.0, 0.0], 1e5 * np.eye(2), seed=seed)
        try:
            for _ in range(20):
                mean = pf.update(np.zeros(1), np.array([np.nan]))
                assert np.all(np.abs(mean) <= box) and np.all(np.isfinite(pf.cov))
        except FloatingPointError as exc:
            assert re.search(r"every particle of step \d+ died", str(exc))
            continue
        survived += 1
        assert pf.diagnostics["dead_particles"] > 400
        last = copy.deepcopy(pf)
    assert survived >= 1, survived
    pf = last
    # then measurements: the filter finds the state
    us = [np.zeros(1)] * 300
    xs, ys = simulate(model, [1.0, 1.0], us, seed=4)
    for u, y in zip(us, ys, strict=True):
        mean = pf.update(u, y)
    assert np.all(np.abs(mean - xs[-1]) < 0.2)


def test_every_particle_dead_raises() -> None:
    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:  # blows up in finite time from any x > 0
        return np.array([x[0] ** 2 * 1e6, -x[1] + u[0]])

    model = ODEModel(f, lambda x: x[:1], n_state=2, n_action=1, n_obs=1, state_low=-1.0, state_high=1.0)
    pf = ParticleFilter(model, n_particles=50, seed=0)
    pf.reset([0.5, 0.0], 1e-4 * np.eye(2))
    with pytest.raises(FloatingPointError, match="every particle of step 1 died"):
        pf.update(np.zeros(1), np.array([0.5]))


def test_an_outlier_is_skipped_and_counted() -> None:
    model = PendulumModel()
    x0 = [np.pi + 0.5, 0.0]
    us = [np.zeros(1)] * 200
    xs, ys = simulate(model, x0, us, seed=9)
    pf = ParticleFilter(model, seed=0)
    pf.reset(x0, np.eye(2))
    for u, y in zip(us[:100], ys[:100], strict=True):
        pf.update(u, y)
    twin = copy.deepcopy(pf)
    m_outlier = pf.update(us[100], np.array([1e6]))
    m_missing = twin.update(us[100], np.array([np.nan]))
    np.testing.assert_array_equal(m_outlier, m_missing)  # the outlier step is a prediction only
    d = pf.diagnostics
    assert d["skipped_corrections"] == 1 and d["recoveries"] == 0 and d["missing_measurements"] == 0
    for u, y in zip(us[101:], ys[101:], strict=True):
        pf.update(u, y)
    assert pf.diagnostics["skipped_corrections"] == 1 and pf.diagnostics["recoveries"] == 0
    assert abs(pf.mean[0] - xs[-1][0]) < 0.1


@pytest.mark.parametrize("recover_after", [1, 3])
def test_a_lost_track_is_recovered_around_the_measurement(recover_after: int) -> None:
    """A prior 4 rad off (every residual beyond 31.6 measurement sd): after ``recover_after``
    degenerate corrections the cloud is re-seeded around the measurement and tracks."""
    model = PendulumModel()
    us = [np.zeros(1)] * 300
    xs, ys = simulate(model, [0.0, 0.0], us, seed=2)  # hanging at rest
    pf = ParticleFilter(model, seed=1, recover_after=recover_after)
    pf.reset([4.0, 0.0], 1e-4 * np.eye(2))
    for u, y in zip(us[:recover_after], ys[:recover_after], strict=True):
        pf.update(u, y)
    d = pf.diagnostics
    assert d["recoveries"] == 1 and d["skipped_corrections"] == recover_after - 1
    assert abs(pf.mean[0] - xs[recover_after - 1][0]) < 0.3  # re-seeded around the measurement
    for u, y in zip(us[recover_after:], ys[recover_after:], strict=True):
        pf.update(u, y)
    assert pf.diagnostics["recoveries"] == 1
    assert np.all(np.abs(pf.mean - xs[-1]) < 0.1)


def test_a_lost_lorenz_track_recovers() -> None:
    """Lorenz (a user ODEModel: Python rows) from a 0.1 I prior at the origin while the state is on
    the attractor: the cloud loses the state, re-seeds around the measurement and tracks (a filter
    that only skips degenerate corrections skips most of them and stays lost)."""
    model = lorenz_model()
    assert not model.rows().jit
    us = [np.zeros(1)] * 300
    xs, ys = simulate(model, [1.0, 1.0, 20.0], us, seed=0)
    pf = ParticleFilter(model, seed=0)
    pf.reset(np.zeros(3), 0.1 * np.eye(3))
    err = np.array([pf.update(u, y) - x for u, y, x in zip(us, ys, xs, strict=True)])
    d = pf.diagnostics
    assert 1 <= d["recoveries"] <= 3 and d["skipped_corrections"] <= 6
    assert np.all(np.abs(err[-100:]) < 1.0) and np.all(np.abs(err[-1]) < 0.5)


def test_nan_likelihoods_skip_the_correction() -> None:
    class NaNMeasurement(PythonPendulum):
        def rows(self) -> ModelRows:
            def h(x: np.ndarray, p: np.ndarray, y: np.ndarray) -> None:
                y[0] = np.nan

            return dataclasses.replace(super().rows(), h=h)

    pf = ParticleFilter(NaNMeasurement(), n_particles=50, seed=1)
    pf.reset([np.pi, 0.0], np.eye(2))
    for _ in range(4):  # the third would re-seed, but h gives no finite innovation: skipped
        m = pf.update(np.zeros(1), np.array([np.pi]))
    assert pf.diagnostics["skipped_corrections"] == 4 and pf.diagnostics["recoveries"] == 0
    assert np.all(np.isfinite(m))


# --------------------------------------------------------------------------- propagation
@pytest.mark.parametrize("substeps", [1, 3])
def test_rk4_propagation_is_the_model_flow_plus_the_per_step_noise(substeps: int) -> None:
    model = VanDerPolModel(substeps=substeps)
    P = 20000
    pf = ParticleFilter(model, n_particles=P, process_cov=np.zeros((2, 2)), integrator="rk4", seed=0)
    pf.reset([0.5, 0.5], 0.3 * np.eye(2))
    X = pf.particles
    pf.update(np.array([0.7]), np.array([np.nan]))
    np.testing.assert_array_equal(pf.particles, model.flow(X, np.array([0.7])))
    Sw = np.array([[0.04, 0.01], [0.01, 0.09]])
    pf = ParticleFilter(model, n_particles=P, process_cov=Sw, integrator="rk4", seed=0)
    pf.reset([0.5, 0.5], 0.3 * np.eye(2))
    X = pf.particles
    pf.update(np.array([0.7]), np.array([np.nan]))
    np.testing.assert_allclose(np.cov((pf.particles - model.flow(X, np.array([0.7]))).T), Sw * model.dt**2,
                               rtol=0.05, atol=0.05 * model.dt**2 * 0.04)


@pytest.mark.parametrize("model", [PendulumModel(), VanDerPolModel()], ids=["pendulum", "vanderpol"])
def test_heun_propagation_is_second_order_and_close_to_the_rk4_flow(model: SDCModel) -> None:
    from scipy.integrate import solve_ivp

    x0, u = np.array([model.x_target[0] + 0.7, 0.4]), np.array([0.3])

    def heun(h: float, steps: int) -> np.ndarray:
        m = type(model)(dt=h * steps, substeps=steps)  # one interval of `steps` Heun steps of h
        pf = ParticleFilter(m, n_particles=2, process_cov=np.zeros((2, 2)), regularization=0.0)
        pf.reset(x0, np.zeros((2, 2)))
        pf.update(u, np.array([np.nan]))
        return pf.particles[0]

    ref = solve_ivp(lambda t, x: model.f(x, u), (0.0, 0.5), x0, rtol=1e-12, atol=1e-12).y[:, -1]
    e1, e2 = np.abs(heun(0.01, 50) - ref).max(), np.abs(heun(0.005, 100) - ref).max()
    assert 3.5 < e1 / e2 < 4.5  # 2nd order: halving the step quarters the error
    assert np.abs(heun(model.dt, 1) - model.flow(x0, u)).max() < 3e-5  # one interval: ~ the RK4 flow


# ---------------------------------------------------------------------------- random numbers
def test_systematic_resampling_matches_filterpy() -> None:
    from filterpy.monte_carlo import systematic_resample as filterpy_resample

    rng = np.random.default_rng(8)
    for n in (2, 7, 500):
        w = rng.exponential(size=n) ** 3
        w /= w.sum()
        np.random.seed(n)
        u0 = np.random.random()
        np.random.seed(n)
        idx = np.empty(n, dtype=np.int64)
        systematic_resample(w, u0, idx)
        np.testing.assert_array_equal(idx, filterpy_resample(w))
    w = np.array([0.5, 0.5, 0.0, 0.0])  # rounding never selects a particle of weight 0
    idx = np.empty(4, dtype=np.int64)
    systematic_resample(w, 0.999999, idx)
    assert idx.max() == 1


def _inputs(model: SDCModel, T: int, N: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    U = rng.uniform(-2.0, 2.0, (T, N, 1))
    Y = model.x_target[0] + 0.3 * rng.standard_normal((T, N, 1))
    Y[rng.random((T, N)) < 0.1] = np.nan  # some missing measurements
    return U, Y


def test_same_seed_same_trajectory_bit_for_bit() -> None:
    model = VanDerPolModel()
    U, Y = _inputs(model, 80, 1, 0)

    def go(seed: Any, reset_seed: Any = None) -> np.ndarray:
        pf = ParticleFilter(model, seed=seed, resample_threshold=0.9)
        pf.reset([0.0, 0.0], np.eye(2), seed=reset_seed)
        return run(pf, U[:, 0], Y[:, 0])

    state = np.random.get_state()
    a = go(7)
    assert np.array_equal(a, go(7))
    assert not np.allclose(a, go(8))
    assert np.array_equal(go(1, reset_seed=123), go(2, reset_seed=123))  # the reset's seed wins
    assert np.array_equal(go(np.random.SeedSequence(5)), go(np.random.default_rng(np.random.SeedSequence(5))))
    after = np.random.get_state()
    assert all(np.array_equal(x, y) for x, y in zip(state[1:3], after[1:3], strict=True))  # global RNG untouched


@pytest.mark.parametrize("model_cls", [PendulumModel, VanDerPolModel], ids=["pendulum", "vanderpol"])
def test_batch_copies_equal_single_filters_bit_for_bit(model_cls: type) -> None:
    """Copy ``i`` of a batch reset with the int seed ``s`` is the single filter seeded ``s + i``; with a
    sequence of seeds, the single filter of its seed; with a SeedSequence, of its ``i``-th child."""
    model = model_cls()
    N, T = 4, 60
    U, Y = _inputs(model, T, N, 1)
    prior = (np.asarray(model.x_target) + 0.2, 0.05 * np.eye(2))
    kw = dict(n_particles=100, resample_threshold=0.8)
    ss = np.random.SeedSequence(99)
    for batch_seed, single_seeds in ((10, [10 + i for i in range(N)]), ([3, 1, 4, 1], [3, 1, 4, 1]),
                                     (ss, np.random.SeedSequence(99).spawn(N))):
        batch = ParticleFilter(model, **kw)
        batch.reset(np.tile(prior[0], (N, 1)), prior[1], seed=batch_seed)
        singles = [ParticleFilter(model, **kw) for _ in range(N)]
        for f, s in zip(singles, single_seeds, strict=True):
            f.reset(*prior, seed=s)
        active = np.ones(N, dtype=bool)
        for k in range(T):
            active[:] = True
            active[k % N] = k % 7 != 0  # now and then a copy sits a step out
            mean = batch.update(U[k], Y[k], active=active)
            for i, f in enumerate(singles):
                if active[i]:
                    np.testing.assert_array_equal(mean[i], f.update(U[k, i], Y[k, i]))
        for i, f in enumerate(singles):
            np.testing.assert_array_equal(batch.cov[i], f.cov)
            np.testing.assert_array_equal(batch.particles[i], f.particles)
            np.testing.assert_array_equal(batch.weights[i], f.weights)
            for key, value in f.diagnostics.items():
                assert batch.diagnostics[key][i] == value
    with pytest.raises(ValueError, match="single Generator"):
        ParticleFilter(model).reset(np.zeros((2, 2)), np.eye(2), seed=np.random.default_rng(0))
    with pytest.raises(ValueError, match="sequence of 2 seeds"):
        ParticleFilter(model).reset(np.zeros((2, 2)), np.eye(2), seed=[1, 2, 3])


def test_masked_reset_reseeds_only_those_copies() -> None:
    model = PendulumModel()
    N = 3
    U, Y = _inputs(model, 40, N, 2)
    prior = (np.tile([np.pi, 0.0], (N, 1)), 0.1 * np.eye(2))
    batch = ParticleFilter(model, n_particles=80)
    batch.reset(*prior, seed=20)
    singles = [ParticleFilter(model, n_particles=80) for _ in range(N)]
    for i, f in enumerate(singles):
        f.reset(prior[0][i], prior[1], seed=20 + i)
    for k in range(20):
        batch.update(U[k], Y[k])
        for i, f in enumerate(singles):
            f.update(U[k, i], Y[k, i])
    mask = np.array([False, True, False])
    batch.reset(prior[0], prior[1], seed=[77], mask=mask)  # one seed per reset copy
    singles[1].reset(prior[0][1], prior[1], seed=77)
    assert batch.diagnostics["steps"].tolist() == [20, 0, 20]
    for k in range(20, 40):
        mean = batch.update(U[k], Y[k])
        for i, f in enumerate(singles):
            np.testing.assert_array_equal(mean[i], f.update(U[k, i], Y[k, i]))
    batch.reset(prior[0], prior[1], seed=5, mask=mask)  # an int: copy i gets 5 + i
    singles[1].reset(prior[0][1], prior[1], seed=6)
    np.testing.assert_array_equal(batch.update(U[0], Y[0])[1], singles[1].update(U[0, 1], Y[0, 1]))


@pytest.mark.parametrize("model_cls", [PendulumModel, PythonPendulum], ids=["compiled", "python"])
def test_pickle_and_deepcopy_continue_bit_identically(model_cls: type) -> None:
    model = model_cls()
    U, Y = _inputs(model, 50, 2, 3)
    for batched in (False, True):
        pf = ParticleFilter(model, n_particles=60, resample_threshold=0.9, seed=4)
        if batched:
            pf.reset(np.tile([np.pi, 0.0], (2, 1)), np.eye(2))
            us, ys = U, Y
        else:
            pf.reset([np.pi, 0.0], np.eye(2))
            us, ys = U[:, 0], Y[:, 0]
        run(pf, us[:20], ys[:20])
        for clone in (copy.deepcopy(pf), pickle.loads(pickle.dumps(pf))):
            np.testing.assert_array_equal(run(clone, us[20:], ys[20:]), run(copy.deepcopy(pf), us[20:], ys[20:]))
        assert pf.diagnostics["resamples"].sum() if batched else pf.diagnostics["resamples"] > 0


@pytest.mark.parametrize("compiled, python", [(PendulumModel, PythonPendulum), (VanDerPolModel, PythonVanDerPol)],
                         ids=["pendulum", "vanderpol"])
def test_compiled_and_python_kernels_give_the_same_numbers(compiled: type, python: type) -> None:
    """The kernel compiled and the same kernel run as Python: the same draws from the same Generator,
    the same bits (resampling, regularisation, dead particles and a recovery included)."""
    for integrator in ("heun", "rk4"):
        out = []
        for cls in (compiled, python):
            model = cls()
            assert model.rows().jit == (cls is compiled)
            U, Y = _inputs(model, 40, 2, 5)
            Y[30:33, 1] = model.x_target[0] + 4.0  # absurd measurements: copy 1 re-seeds at the third
            pf = ParticleFilter(model, n_particles=40, resample_threshold=0.7, integrator=integrator,
                                escape_factor=1.0, seed=6)
            # copy 0: a broad prior, partly outside the escape box (dead particles); copy 1: a narrow one
            pf.reset(np.tile(np.asarray(model.x_target) + 0.5, (2, 1)), np.stack([9.0 * np.eye(2), 0.05 * np.eye(2)]))
            out.append((run(pf, U, Y), pf.particles, pf.totals()))
        np.testing.assert_array_equal(out[0][0], out[1][0])
        np.testing.assert_array_equal(out[0][1], out[1][1])
        assert out[0][2] == out[1][2]
        assert out[0][2]["resamples"] > 0 and out[0][2]["recoveries"] >= 1 and out[0][2]["dead_particles"] > 0


# --------------------------------------------------------------------------- the interface
def test_shapes_counters_and_read_outs() -> None:
    model = PendulumModel()
    pf = ParticleFilter(model, n_particles=64, seed=0)
    assert pf.counters == ("steps", "missing_measurements", "resamples", "dead_particles",
                           "skipped_corrections", "recoveries")
    with pytest.raises(RuntimeError, match="reset"):
        pf.particles  # noqa: B018
    pf.reset([np.pi, 0.0], 0.1 * np.eye(2))
    assert pf.particles.shape == (64, 2) and pf.weights.shape == (64,) and pf.cov.shape == (2, 2)
    np.testing.assert_allclose(pf.mean, pf.particles.mean(axis=0))  # the prior cloud's moments
    pf.update(np.zeros(1), np.array([np.pi]))
    pf.update(np.zeros(1), np.array([np.nan]))
    d = pf.diagnostics
    assert d["steps"] == 2 and d["missing_measurements"] == 1 and 1.0 <= d["ess"] <= 64.0
    assert pf.weights.sum() == pytest.approx(1.0)
    pf.reset(np.tile([np.pi, 0.0], (5, 1)), 0.1 * np.eye(2), seed=1)
    assert pf.particles.shape == (5, 64, 2) and pf.weights.shape == (5, 64) and pf.cov.shape == (5, 2, 2)
    pf.update(np.zeros((5, 1)), np.full((5, 1), np.pi))
    assert pf.diagnostics["steps"].tolist() == [1] * 5 and pf.diagnostics["ess"].shape == (5,)
    assert pf.totals()["steps"] == 7
    np.testing.assert_array_equal(pf.process_cov, model.process_cov)
    np.testing.assert_array_equal(pf.meas_cov, model.meas_cov)
    np.testing.assert_array_equal(ParticleFilter(model, process_inflation=3.0).process_cov, 3 * model.process_cov)


@pytest.mark.parametrize("name, value", [
    ("n_particles", 1), ("n_particles", True), ("n_particles", 1.5), ("n_particles", np.nan), ("n_particles", "a"),
    ("resample_threshold", 0.0), ("resample_threshold", 1.5), ("resample_threshold", np.nan),
    ("regularization", -0.1), ("regularization", np.nan), ("regularization", np.inf), ("regularization", 3.0),
    ("min_log_likelihood", 0.0), ("min_log_likelihood", np.nan),
    ("recover_after", 0), ("recover_after", 2.5), ("escape_factor", 0.5), ("escape_factor", np.nan),
    ("process_inflation", 0.5), ("integrator", "euler"),
])
def test_options_are_validated(name: str, value: Any) -> None:
    with pytest.raises(ValueError, match=name):
        ParticleFilter(PendulumModel(), **{name: value})
