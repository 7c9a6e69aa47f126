"""Batched estimators (sdre_gym.estimators.batched): per copy, the single estimators' results.

SDRE-KF, EKF and PF (rng="per-env") are compared bit for bit with the single filters, the UKF to
~1e-12 (the single one is filterpy's); the shared-RNG PF in distribution. Where numpy's sin is not
libm's (some SIMD builds), "bit for bit" is relaxed to 1e-12 (see ``assert_same``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from sdc_test_models import HalfBlindModel

from sdre_gym.estimators import (
    DiscreteExtendedKalmanFilter,
    ParticleFilter,
    SDREKalmanFilter,
    UnscentedKalmanFilter,
    make_estimator,
    paper_tuning,
)
from sdre_gym.estimators.batched import (
    BatchedExtendedKalmanFilter,
    BatchedParticleFilter,
    BatchedSDREKalmanFilter,
    BatchedUnscentedKalmanFilter,
    LoopedEstimator,
    companion_observable_batch,
    make_batched_estimator,
)
from sdre_gym.estimators.sdre_kf import companion_observable
from sdre_gym.models import ODEModel, PendulumModel, VanDerPolModel
from sdre_gym.models.base import SDCModel
from sdre_gym.riccati import RiccatiError, companion_care_batch, companion_care_scalar

_x = np.random.default_rng(0).uniform(-10, 10, 2000)
#: numpy's sin is the C library's here (so numpy columns and math floats agree bit for bit)
LIBM_SIN = bool(np.array_equal(np.sin(_x), [math.sin(v) for v in _x.tolist()]))


def assert_same(a: Any, b: Any) -> None:
    """Bit for bit where numpy's sin is libm's, else to 1e-12."""
    if LIBM_SIN:
        np.testing.assert_array_equal(a, b)
    else:  # pragma: no cover - SIMD numpy builds
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def data(N: int, T: int, y_centre: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Actions ``(T, N, 1)`` and measurements ``(T, N, 1)`` (a few missing or absurd ones)."""
    rng = np.random.default_rng(seed)
    us = rng.uniform(-2, 2, (T, N, 1))
    ys = y_centre[None, :, None] + 0.3 * rng.standard_normal((T, N, 1))
    ys[5, 1 % N] = np.nan  # one missing measurement
    ys[9, :] = np.nan  # a step without any
    return us, ys


def compare(batched: Any, singles: list[Any], us: np.ndarray, ys: np.ndarray, exact: bool = True,
            resets: dict[int, np.ndarray] | None = None, prior: tuple[Any, Any] | None = None) -> None:
    """Step both and compare the estimates, covariances and every counter; copy ``t % N`` skips some steps."""
    N = len(singles)
    for t in range(len(us)):
        if resets and t in resets:
            mask = resets[t]
            batched.reset(prior[0], prior[1], mask=mask)
            for i in np.flatnonzero(mask):
                singles[i].reset(prior[0], prior[1])
        active = np.ones(N, dtype=bool)
        active[t % N] = t % 7 != 0
        mb = batched.update(us[t], ys[t], active=active)
        ms = np.array([s.update(us[t, i], ys[t, i]) if active[i] else s.mean for i, s in enumerate(singles)])
        cb, cs = batched.cov, np.array([s.cov for s in singles])
        if exact:
            assert_same(mb, ms)
            assert_same(cb, cs)
        else:
            np.testing.assert_allclose(mb, ms, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(cb, cs, rtol=1e-9, atol=1e-12)
    for key in batched.counters:
        np.testing.assert_array_equal(batched.diagnostics[key], [int(s.diagnostics[key]) for s in singles], key)


PRIORS = {
    "pendulum": (PendulumModel, np.array([[np.pi + 0.5, 0.0], [np.pi + 1.5, 1.0], [np.pi, 0.0], [np.pi - 2.0, 3.0]])),
    "vanderpol": (VanDerPolModel, np.array([[0.0, 0.0], [1.5, 1.0], [1.0, 1.0], [-2.0, 3.0]])),
}


# ------------------------------------------------------------------------- deterministic filters
@pytest.mark.parametrize("system", list(PRIORS))
@pytest.mark.parametrize("kwargs", [{}, {"max_step": 0.02}, {"substeps": 25}],
                         ids=["adaptive", "many-substeps", "fixed"])
@pytest.mark.parametrize("name", ["sdre-kf", "ekf"])
def test_sdre_kf_and_ekf_equal_the_single_filters(system: str, kwargs: dict, name: str) -> None:
    model_cls, x0 = PRIORS[system]
    model = model_cls()
    tuning = {**paper_tuning(system), **kwargs}
    N = len(x0)
    cls = BatchedSDREKalmanFilter if name == "sdre-kf" else BatchedExtendedKalmanFilter
    batched = cls(model, N, **tuning)
    singles = [make_estimator(name, model, **tuning) for _ in range(N)]
    batched.reset(x0, np.eye(2))
    for s, m in zip(singles, x0, strict=True):
        s.reset(m, np.eye(2))
    us, ys = data(N, 150, x0[:, 0])
    resets = {60: np.array([True, False, True, False])}
    compare(batched, singles, us, ys, resets=resets, prior=(x0[0], np.eye(2)))
    assert batched.totals()["steps"] > batched.diagnostics["steps"].sum()  # the reset folded counts in
    if name == "ekf":
        assert batched.diagnostics["substeps"].max() > 150  # P0 = I: many sub-steps at first


def test_sdre_kf_holds_each_copys_gain_where_unobservable() -> None:
    model = HalfBlindModel()
    N = 4
    batched = BatchedSDREKalmanFilter(model, N)
    singles = [SDREKalmanFilter(model) for _ in range(N)]
    x0 = np.array([[1.0, 0.0], [0.5, 0.2], [2.0, -1.0], [0.3, 0.0]])
    batched.reset(x0, np.eye(2))
    for s, m in zip(singles, x0, strict=True):
        s.reset(m, np.eye(2))
    us, ys = data(N, 300, x0[:, 0] - 1.5 * (np.arange(N) % 2))  # copies 1 and 3 go blind
    compare(batched, singles, us, ys)
    assert batched.diagnostics["held_gain_steps"][[1, 3]].min() > 0
    np.testing.assert_array_equal(batched.gain[:, :, 0], [s.gain[:, 0] for s in singles])
    with pytest.raises(RiccatiError, match="no gain to start from"):
        batched.reset(np.array([-1.0, 0.0]), np.eye(2))  # unobservable at the prior and at the target


def test_models_without_a_fast_path_use_single_filters() -> None:
    A, B, C = np.array([[-1.0, 1.0, 0.0], [0.0, -2.0, 1.0], [1.0, 0.0, -0.5]]), np.array([[0.0], [0.0], [1.0]]), \
        np.array([[1.0, 0.5, 0.0]])
    model = ODEModel(lambda x, u: A @ x + B @ u, lambda x: C @ x, n_state=3, n_action=1, n_obs=1)
    for name in ("sdre-kf", "ekf", "dekf"):
        batched = make_batched_estimator(name, model, 3)
        assert isinstance(batched, LoopedEstimator) or batched._loop is not None
        singles = [make_estimator(name, model) for _ in range(3)]
        batched.reset(np.ones(3), np.eye(3))
        for s in singles:
            s.reset(np.ones(3), np.eye(3))
        rng = np.random.default_rng(1)
        compare(batched, singles, rng.normal(size=(30, 3, 1)), rng.normal(size=(30, 3, 1)))


def test_batched_observability_and_riccati_match_the_scalars() -> None:
    rng = np.random.default_rng(2)
    a, c = 3.0 * rng.standard_normal((2, 400))
    a[:50] = np.abs(a[:50])  # both branches
    g = rng.standard_normal(400) * 10.0 ** -rng.integers(0, 14, 400)
    s = rng.uniform(0.0, 3.0, 400)
    s[:20] = 0.0  # B = 0: stabilisable only where A is Hurwitz
    np.testing.assert_array_equal(companion_observable_batch(a, c, g, 1e-9),
                                  [companion_observable(*v, 1e-9) for v in zip(a, c, g, strict=True)])
    p1, p2, p3, ok = companion_care_batch(a, c, s, 1.0, 0.2, 2.0)
    for i in range(400):
        try:
            ref = companion_care_scalar(a[i], c[i], s[i], 1.0, 0.2, 2.0)
        except RiccatiError:
            assert not ok[i]
            continue
        assert ok[i]
        assert (p1[i], p2[i], p3[i]) == ref
    assert not ok.all() and ok.any()


@pytest.mark.parametrize("weights", [(1.0, 0.2, 2.0), (10.0, 0.0, 10.0), (0.0, 0.0, 2.0), (1.0, 0.0, 1e-40)],
                         ids=["general", "paper", "q11=0", "q22-tiny"])
@pytest.mark.parametrize("c_kind", ["number", "array"])
def test_riccati_with_number_coefficients_matches_the_scalar(weights: tuple, c_kind: str) -> None:
    """Numbers for s and the weights take the proven path (no pass over the batch for the tests)
    where the bounds hold, and the general one otherwise: entrywise the scalar's values and failures."""
    rng = np.random.default_rng(5)
    for a_sign in ("positive", "negative", "mixed"):
        a = 3.0 * rng.standard_normal(300)
        a = np.abs(a) if a_sign == "positive" else (-np.abs(a) if a_sign == "negative" else a)
        a[:3] = (0.0, 1e-300, -1e-300) if a_sign == "mixed" else a[:3]
        c = -1.0 if c_kind == "number" else rng.standard_normal(300)
        for s in (np.float64(0.79), np.array(2.5), 1e-35, 0.0):  # 0.0: B = 0, the Lyapunov limit where A is Hurwitz
            p1, p2, p3, ok = companion_care_batch(a, c, s, *weights)
            for i in range(300):
                ci = c if c_kind == "number" else c[i]
                try:
                    ref = companion_care_scalar(float(a[i]), float(ci), float(s), *weights)
                except RiccatiError:
                    assert not ok[i]
                    continue
                assert ok[i]
                assert (p1[i], p2[i], p3[i]) == ref


def test_riccati_ranges_bound_every_entry() -> None:
    from sdre_gym.riccati import companion_care_ranges

    rng = np.random.default_rng(6)
    for _ in range(200):
        lo, hi = np.sort(rng.uniform(-20, 20, 2))
        a = np.concatenate(([lo, hi], rng.uniform(lo, hi, 500)))
        c_lo, c_hi = np.sort(rng.uniform(-5, 5, 2))
        c = np.concatenate(([c_lo, c_hi], rng.uniform(c_lo, c_hi, 500)))
        s, q11, q22 = rng.uniform(0.01, 10.0, 3)
        _, p2, p3, ok = companion_care_batch(a, c, s, q11, 0.0, q22)
        assert ok.all()
        (p2_lo, p2_hi), (p3_lo, p3_hi) = companion_care_ranges((lo, hi), (c_lo, c_hi), s, q11, 0.0, q22)
        assert p2_lo <= p2.min() and p2.max() <= p2_hi and p3_lo <= p3.min() and p3.max() <= p3_hi
        assert p2_hi - p2_lo <= 1e-6 * p2_hi + (p2.max() - p2.min())  # tight: the ends are attained
    assert companion_care_ranges((1.0, 2.0), (0.0, 0.0), 0.0, 1.0, 0.0, 1.0) is None  # B = 0, A unstable


@pytest.mark.parametrize("system", list(PRIORS))
@pytest.mark.parametrize("tuning", ["paper", "model"])
def test_sdre_kf_rate_bound_covers_every_copy(system: str, tuning: str) -> None:
    """The sub-step rate bound from the batch's ranges is never below a copy's own rate, missing
    measurements included, so skipping the pass over the batch cannot change a step."""
    model_cls, x0 = PRIORS[system]
    model = model_cls()
    kwargs = paper_tuning(system) if tuning == "paper" else {}
    batched = BatchedSDREKalmanFilter(model, 64, **kwargs)
    rng = np.random.default_rng(7)
    X = np.asarray(x0[0])[:, None] + rng.normal(0.0, 0.5, (2, 64))
    bounded = 0
    for miss in (None, rng.random(64) < 0.3):
        for scale in (0.01, 0.3, 1.5):
            Xs = np.asarray(x0[0])[:, None] + scale * (X - np.asarray(x0[0])[:, None])
            a, c, _, g, G, observable, ok, rho_peak = batched._gains(Xs, bound_rate=True)
            if rho_peak is None:
                continue
            bounded += 1
            rho = batched._rho(a, c, g, G, miss)
            assert rho.max() <= rho_peak <= 1.5 * rho.max() + 1.0
    assert bounded > 0 or system == "vanderpol"  # Van der Pol's c depends on the state: no bound


# ------------------------------------------------------------------------------- particle filter
class Exploding(PendulumModel):
    def flow(self, x, u, dt=None, substeps=None):
        out = super().flow(x, u, dt, substeps)
        out[np.asarray(x)[..., 0] > np.pi + 1.0] = np.inf
        return out


@pytest.mark.parametrize(("integrator", "regularization"), [("heun", 1.0), ("rk4", 0.0)])
@pytest.mark.parametrize("system", list(PRIORS))
def test_per_env_particle_filter_equals_the_single_filter(system: str, integrator: str, regularization: float) -> None:
    model_cls, x0 = PRIORS[system]
    model = model_cls()
    N = len(x0)
    tuning = {**paper_tuning(system, "pf", n_particles=200), "integrator": integrator,
              "regularization": regularization}
    seeds = [np.random.SeedSequence(100 + i) for i in range(N)]
    batched = BatchedParticleFilter(model, N, **tuning)
    singles = [ParticleFilter(model, **tuning) for _ in range(N)]
    batched.reset(x0, np.eye(2), seed=seeds)
    for s, m, sd in zip(singles, x0, seeds, strict=True):
        s.reset(m, np.eye(2), seed=sd)
    us, ys = data(N, 120, x0[:, 0])
    ys[30, 2] = 1e6  # an outlier: a degenerate step
    resets = {50: np.array([False, True, False, True])}  # a reset without a seed keeps the generators
    compare(batched, singles, us, ys, resets=resets, prior=(x0[0], np.eye(2)))
    assert batched.diagnostics["degenerate_steps"][2] == 1
    assert batched.diagnostics["resampling_steps"].min() > 0
    np.testing.assert_array_equal(batched.diagnostics["ess"], [s.diagnostics["ess"] for s in singles])
    assert_same(batched.particles, np.array([s.particles for s in singles]))
    assert_same(batched.weights, np.array([s.weights for s in singles]))


def test_particle_filter_dead_particles_per_copy() -> None:
    model = Exploding()
    seeds = [1, 2, 3]
    batched = BatchedParticleFilter(model, 3, n_particles=100, resample_threshold=0.0)
    singles = [ParticleFilter(model, n_particles=100, resample_threshold=0.0) for _ in range(3)]
    batched.reset(np.array([np.pi, 0.0]), np.eye(2), seed=[np.random.SeedSequence(s) for s in seeds])
    for s, sd in zip(singles, seeds, strict=True):
        s.reset([np.pi, 0.0], np.eye(2), seed=np.random.SeedSequence(sd))
    compare(batched, singles, np.zeros((3, 3, 1)), np.full((3, 3, 1), np.pi))
    assert batched.diagnostics["nonfinite_particles"].min() > 0


def test_shared_rng_particle_filter_matches_in_distribution_and_is_reproducible() -> None:
    model = PendulumModel()
    N, T = 400, 40
    x0 = np.array([np.pi + 0.3, 0.0])
    tuning = paper_tuning("pendulum", "pf", n_particles=100)
    rng = np.random.default_rng(3)
    us = np.zeros((T, N, 1))
    ys = np.pi + 0.3 + 0.3 * rng.standard_normal((T, N, 1))

    def run(layout: str, seed: int) -> np.ndarray:
        est = BatchedParticleFilter(model, N, rng=layout, **tuning)
        est.reset(x0, 0.25 * np.eye(2), seed=seed)
        for t in range(T):
            est.update(us[t], ys[t])
        return est.mean

    shared, per_env = run("shared", 0), run("per-env", 10**6)
    # the same data for every copy: only the filters' own random numbers differ; compare their spread
    se = np.sqrt(shared.var(0) / N + per_env.var(0) / N)
    assert np.all(np.abs(shared.mean(0) - per_env.mean(0)) < 5 * se)
    assert np.all(np.abs(shared.var(0) / per_env.var(0) - 1) < 5 * np.sqrt(4.0 / N))
    np.testing.assert_array_equal(run("shared", 0), shared)


# ------------------------------------------------------------------------------------------ UKF
@pytest.mark.parametrize("system", list(PRIORS))
def test_batched_ukf_matches_filterpys(system: str) -> None:
    model_cls, x0 = PRIORS[system]
    model = model_cls()
    N = len(x0)
    tuning = paper_tuning(system)
    batched = BatchedUnscentedKalmanFilter(model, N, **tuning)
    singles = [UnscentedKalmanFilter(model, **tuning) for _ in range(N)]
    batched.reset(x0, np.eye(2))
    for s, m in zip(singles, x0, strict=True):
        s.reset(m, np.eye(2))
    us, ys = data(N, 150, x0[:, 0])
    compare(batched, singles, us, ys, exact=False)


def test_discrete_ekf_is_looped() -> None:
    model = VanDerPolModel()
    batched = make_batched_estimator("DEKF", model, 2)
    assert isinstance(batched, LoopedEstimator) and batched.name == "dekf"
    singles = [DiscreteExtendedKalmanFilter(model) for _ in range(2)]
    batched.reset(np.zeros(2), np.eye(2))
    for s in singles:
        s.reset(np.zeros(2), np.eye(2))
    us, ys = data(2, 40, np.zeros(2))
    compare(batched, singles, us, ys)


# ------------------------------------------------------------------------------------ interface
def test_inputs_are_validated() -> None:
    model = PendulumModel()
    est = make_batched_estimator("sdre-kf", model, 3)
    with pytest.raises(RuntimeError, match="reset"):
        est.update(np.zeros((3, 1)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="first reset"):
        est.reset([np.pi, 0.0], np.eye(2), mask=np.array([True, False, True]))
    with pytest.raises(ValueError, match="mean must have shape"):
        est.reset(np.zeros(3), np.eye(2))
    with pytest.raises(ValueError, match="cov must be positive semi-definite"):
        est.reset([np.pi, 0.0], [[1.0, 2.0], [2.0, 1.0]])
    est.reset([np.pi, 0.0], np.eye(2))
    with pytest.raises(ValueError, match=r"u must have shape \(3, 1\)"):
        est.update(np.zeros((2, 1)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="u must be finite"):
        est.update(np.array([[np.inf], [0.0], [0.0]]), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="y must not be infinite"):
        est.update(np.zeros((3, 1)), np.array([[np.inf], [0.0], [0.0]]))
    with pytest.raises(ValueError, match="active must be a boolean array"):
        est.update(np.zeros((3, 1)), np.zeros((3, 1)), active=np.ones(2, dtype=bool))
    assert est.diagnostics["steps"].sum() == 0
    est.update(np.zeros(3), np.full(3, np.pi))  # (N,) accepted when m = p = 1
    strict = make_batched_estimator("ekf", model, 2, nan_policy="raise")
    strict.reset([np.pi, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="nan_policy='raise'"):
        strict.update(np.zeros((2, 1)), np.array([[np.nan], [0.0]]))
    with pytest.raises(ValueError, match="unknown estimator"):
        make_batched_estimator("kf", model, 2)
    with pytest.raises(ValueError, match="num_envs"):
        BatchedSDREKalmanFilter(model, 0)
    with pytest.raises(ValueError, match="rng"):
        BatchedParticleFilter(model, 2, rng="global")
    with pytest.raises(ValueError, match="max_step"):
        BatchedExtendedKalmanFilter(model, 2, max_step=3.0)


def test_divergence_names_the_copies() -> None:
    model = PendulumModel()
    est = BatchedExtendedKalmanFilter(model, 2, substeps=1, **paper_tuning("pendulum"))
    est.reset(np.array([np.pi + 0.5, 0.0]), np.eye(2))
    with pytest.raises(FloatingPointError, match="diverged in copies"):
        with np.errstate(all="ignore"):
            for _ in range(200):
                est.update(np.zeros((2, 1)), np.full((2, 1), np.pi + 0.5))


class UnstableWhereBVanishes(HalfBlindModel):
    """``A = [[0, 1], [1, -1]]`` (unstable), ``B = [0, 1 - x1]'``: not stabilisable at ``x1 = 1``."""

    def f(self, x, u):
        x = np.asarray(x)
        return np.stack([x[..., 1], x[..., 0] - x[..., 1] + (1.0 - x[..., 0]) * np.asarray(u)[..., 0]], axis=-1)

    def A(self, x):
        return np.broadcast_to(np.array([[0.0, 1.0], [1.0, -1.0]]), np.shape(x)[:-1] + (2, 2)).copy()

    def B(self, x):
        x1 = np.asarray(x)[..., 0]
        out = np.zeros(x1.shape + (2, 1))
        out[..., 1, 0] = 1.0 - x1
        return out

    def jac_u(self, x, u):
        return self.B(x)

    def jac_x(self, x, u):
        J = self.A(x)
        J[..., 1, 0] -= np.asarray(u)[..., 0]
        return J


@pytest.mark.parametrize("model", [PendulumModel(), VanDerPolModel(), UnstableWhereBVanishes()],
                         ids=["pendulum", "vanderpol", "fallback"])
def test_sdre_agent_batch_equals_its_single_path(model: SDCModel) -> None:
    from agents import SDREAgent

    agent = SDREAgent(model)
    rng = np.random.default_rng(4)
    x = model.x_target + rng.uniform(-1.5, 1.5, (300, 2))
    if isinstance(model, UnstableWhereBVanishes):
        x[:3, 0] = 1.0  # B = 0 there: no stabilising solution
    single = np.array([agent.predict(xi)[0] for xi in x])
    before = agent.diagnostics["fallback_steps"]
    batch = agent.predict(x)[0]
    assert agent.diagnostics["fallback_steps"] - before == before  # the same states fell back
    assert_same(batch, single)
    K = agent.gain(x)
    assert_same(K, np.array([agent.gain(xi) for xi in x]))
    if isinstance(model, UnstableWhereBVanishes):
        assert before == 3
