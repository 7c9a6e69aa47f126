"""Bootstrap particle filter: paper Sec. III-B, eqs. (12)-(13), vectorised over particles.

One step (the paper's list, with weights kept in log space)::

    prediction     x_i^- = Phi_dt(x_i^+, u) + dt w_i,   w_i ~ N(0, Sigma_w)     eq. (13)
    update         log q_i = log p(y | x_i^-) = -1/2 |y - h(x_i^-)|^2_{R^{-1}} + const
    normalisation  log w_i <- log w_i + log q_i - logsumexp(...)
    estimation     mean = sum_i w_i x_i^-,   cov = sum_i w_i (x_i^- - mean)(x_i^- - mean)'
    resampling     systematic: one np.searchsorted over the cumulative weights

The estimate is the weighted mean and covariance *before* resampling: the same
distribution as the resampled particles' (which the paper reports), without
the extra resampling noise.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_gym.estimators.base import Estimator, SeedLike
from sdre_gym.models.base import SDCModel

__all__ = [
    "ParticleFilter",
    "pf_predict",
    "pf_log_likelihood",
    "normalise_log_weights",
    "weighted_moments",
    "systematic_resample_indices",
    "psd_sqrt",
]


def _as_float(value: Any, name: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real number, got {value!r}") from exc


def psd_sqrt(cov: np.ndarray) -> np.ndarray:
    """A factor ``G`` with ``G G' = cov`` for a symmetric PSD ``cov`` ``(n, n)``.

    Cholesky when ``cov`` is positive definite, else the symmetric square root
    from ``eigh`` with negative rounding eigenvalues set to 0 (a singular
    ``cov``, e.g. a known component, is allowed).
    """
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(cov)
        return V * np.sqrt(np.clip(w, 0.0, None))


def pf_predict(model: SDCModel, particles: np.ndarray, u: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Prediction step, paper eq. (13): ``x_i^- = Phi_dt(x_i^+, u) + dt w_i``.

    :param model: the model (its vectorised RK4 :meth:`~SDCModel.flow`).
    :param particles: ``x_i^+``, ``(N, n)``.
    :param u: action ``(m,)`` held over the interval.
    :param noise: the per-step increments ``dt w_i``, ``(N, n)``.
    :returns: ``x_i^-``, ``(N, n)``.
    """
    return model.flow(particles, u) + noise


def pf_log_likelihood(residual: np.ndarray, R_inv_factor: np.ndarray) -> np.ndarray:
    """Update step: ``log p(y | x_i^-) = -1/2 r_i' R^{-1} r_i`` up to a constant.

    :param residual: ``r_i = y - h(x_i^-)``, ``(N, p)``.
    :param R_inv_factor: ``G`` with ``G' G = R^{-1}``, ``(p, p)``.
    :returns: ``(N,)`` (NaN where a residual is NaN).
    """
    if residual.shape[1] == 1:
        z = residual[:, 0] * R_inv_factor[0, 0]
        return -0.5 * (z * z)
    z = residual @ R_inv_factor.T
    return -0.5 * np.einsum("ij,ij->i", z, z)


def normalise_log_weights(log_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalisation step in log space: ``log_w - logsumexp(log_w)`` and its ``exp``.

    :param log_w: unnormalised log-weights ``(N,)`` with a finite maximum.
    :returns: normalised log-weights ``(N,)`` and weights ``(N,)`` summing to 1.
    """
    mx = log_w.max()
    w = np.exp(log_w - mx)
    total = w.sum()
    w /= total
    return log_w - (mx + np.log(total)), w


def weighted_moments(particles: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Estimation step: weighted mean ``(n,)`` and covariance ``(n, n)`` of ``particles (N, n)``, ``w (N,)``."""
    mean = w @ particles
    d = particles - mean
    return mean, (d.T * w) @ d


def systematic_resample_indices(weights: np.ndarray, u0: float) -> np.ndarray:
    """Systematic resampling: indices ``(N,)`` for normalised ``weights (N,)`` and one uniform ``u0`` in [0, 1).

    Positions ``(u0 + i) / N``; index ``j`` is the first with ``positions[i] <
    cumsum(weights)[j]``: one ``np.searchsorted``, the same indices as
    ``filterpy.monte_carlo.systematic_resample`` given the same uniform.
    """
    N = weights.shape[0]
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0  # guard against rounding: every position is < 1
    positions = (u0 + np.arange(N)) / N
    return np.searchsorted(cumulative, positions, side="right")


class ParticleFilter(Estimator):
    """Bootstrap particle filter (paper Sec. III-B), vectorised over particles.

    Propagation uses the model's RK4 flow on all particles at once plus the
    per-step increment ``dt w``, ``w ~ N(0, process_cov)`` (the env's
    convention). Log-likelihoods are Gaussian in ``y - h(x)``; weights live in
    log space and are normalised with log-sum-exp. Systematic resampling is one
    ``np.searchsorted`` with a uniform from the filter's own
    :class:`numpy.random.Generator`, so the same seed gives the same estimate
    bit for bit, and the global numpy RNG is never touched.

    **Degenerate steps.** When every likelihood vanishes (all log-likelihoods
    ``-inf``) or the best particle is absurdly unlikely (max log-likelihood
    below ``min_log_likelihood``, default -500: a residual above ~31.6
    measurement standard deviations for every particle, e.g. an outlier
    ``y = 1e6``), the correction is skipped for that step: the weights stay
    the prior ones, nothing is resampled, and
    ``diagnostics["degenerate_steps"]`` counts it. The estimate never becomes
    NaN. Particles whose propagation is non-finite get weight 0 (counted in
    ``diagnostics["nonfinite_particles"]``) and are replaced at the next
    resampling, which is then forced.

    **diagnostics**: ``steps``, ``missing_measurements``,
    ``degenerate_steps``, ``resampling_steps``, ``nonfinite_particles``, and
    ``ess`` (effective sample size of the last step, not a counter).

    **Measured** (tests/test_estimators.py: SDRE control on the estimate, the
    paper's tuning and prior, 500 particles, 10 s, seeds 0-19;
    measurement-noise variance 0.01): MSE of the measured state 0.00061
    (pendulum) / 0.0011 (Van der Pol), 0.00052 / 0.00039 after the first 2 s.
    Time-averaged NEES, mean over seeds [range]: 0.25 [0.17, 0.36]
    (pendulum), 1.1 [0.18, 3.6] (Van der Pol: a few seeds impoverish during
    the transient and recover by t = 3 s; 2000 particles cut the settled MSE
    4x).

    **Fragility with the matched noise, and the default.** With the matched,
    tiny process noise (``process_inflation=1``) the per-step spread ``dt sqrt(Sigma_w)`` is 0.001: it cannot
    restore the diversity that resampling removes, the cloud collapses to a
    few tight clusters (posterior sd 0.005 against the UKF's 0.02), and on the
    unstable upright pendulum it then drifts off. From ``P0 = I`` with 500
    particles about half of the pendulum runs lose track (14 of 30 seeds in
    closed loop, 17 of 30 even with the controller on the true state); with
    2000 particles, or the paper's inflated ``process_cov = 0.1 I``, none of
    20 do. The default therefore inflates the model's process noise 10x
    (``process_inflation=10``), which for the paper systems is exactly the
    paper's ``0.1 I``; :func:`sdre_gym.estimators.paper_tuning` also sets the
    paper's measurement covariance 0.1.

    :param model: the SDC model (its ``flow`` and ``h`` must accept ``(N, n)``).
    :param n_particles: ``N``, an integer >= 2 (paper: 500).
    :param process_cov: ``Sigma_w`` of the filter, covariance of the noise on
        the derivative ``(n, n)``; per-step covariance ``process_cov * dt**2``.
        Default ``process_inflation * model.process_cov``. Paper tuning ``0.1 I``.
    :param meas_cov: measurement covariance ``R`` ``(p, p)``, default ``model.meas_cov``.
    :param process_inflation: factor on the model's process noise when
        ``process_cov`` is not given, in ``[1, inf)`` (default 10, see above).
    :param resample_threshold: resample when the effective sample size is
        below ``resample_threshold * N``; ``1.0`` (default, as the paper) means
        every step, ``0.0`` never.
    :param seed: seed of the filter's generator (int, SeedSequence, Generator or None).
    :param min_log_likelihood: degeneracy threshold on the largest
        log-likelihood (``-1/2`` squared Mahalanobis distance), in ``[-inf, 0)``;
        ``-inf`` skips a correction only when every likelihood vanishes.
    :param nan_policy: see :class:`Estimator`.
    """

    name = "pf"
    time_model = "discrete"

    def __init__(
        self,
        model: SDCModel,
        n_particles: int = 500,
        process_cov: Any = None,
        meas_cov: Any = None,
        resample_threshold: float = 1.0,
        seed: SeedLike = None,
        *,
        process_inflation: float = 10.0,
        min_log_likelihood: float = -500.0,
        nan_policy: str = "skip",
    ) -> None:
        if isinstance(n_particles, bool) or int(n_particles) != n_particles or n_particles < 2:
            raise ValueError(f"n_particles must be an integer in [2, inf), got {n_particles!r}")
        inflation = float(process_inflation)
        if not (math.isfinite(inflation) and inflation >= 1.0):
            raise ValueError(f"process_inflation must be in [1, inf), got {process_inflation!r}")
        self.n_particles = int(n_particles)
        super().__init__(model, nan_policy=nan_policy)
        n, p = self.n_state, self.n_obs
        self.process_inflation = inflation
        self.process_cov = self._validated_noise(process_cov, inflation * model.process_cov, "process_cov", n,
                                                 definite=False)
        self.meas_cov = self._validated_noise(meas_cov, model.meas_cov, "meas_cov", p, definite=True)
        thr = _as_float(resample_threshold, "resample_threshold")
        if not 0.0 <= thr <= 1.0:
            raise ValueError(f"resample_threshold must be in [0, 1], got {resample_threshold!r}")
        self.resample_threshold = thr
        mll = _as_float(min_log_likelihood, "min_log_likelihood")
        if not mll < 0.0:
            raise ValueError(f"min_log_likelihood must be in [-inf, 0), got {min_log_likelihood!r}")
        self.min_log_likelihood = mll
        Qd = self.process_cov * self.dt**2
        off_diag = Qd - np.diag(np.diag(Qd))
        # diagonal noise: scale standard normals per column (cheaper than a matrix product)
        self._noise_std = self.dt * np.sqrt(np.diag(self.process_cov)) if not off_diag.any() else None
        self._noise_factor = psd_sqrt(Qd)
        self._R_inv_factor = np.linalg.inv(np.linalg.cholesky(self.meas_cov))
        self._rng = np.random.default_rng(seed)
        self._particles: np.ndarray | None = None
        self._log_w: np.ndarray | None = None
        self._uniform_log_w = np.full(self.n_particles, -np.log(self.n_particles))
        self._uniform_w = np.full(self.n_particles, 1.0 / self.n_particles)
        self._w: np.ndarray | None = None

    def _new_diagnostics(self) -> dict[str, Any]:
        d = super()._new_diagnostics()
        d.update(degenerate_steps=0, resampling_steps=0, nonfinite_particles=0, ess=float(self.n_particles))
        return d

    @property
    def particles(self) -> np.ndarray:
        """The current particles ``(N, n)`` (a copy; after the last resampling)."""
        if self._particles is None:
            raise RuntimeError("call reset(mean, cov) first")
        return self._particles.copy()

    @property
    def weights(self) -> np.ndarray:
        """The current normalised weights ``(N,)`` (a copy)."""
        if self._w is None:
            raise RuntimeError("call reset(mean, cov) first")
        return self._w.copy()

    def _reset(self, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        z = self._rng.standard_normal((self.n_particles, self.n_state))
        self._particles = mean + z @ psd_sqrt(cov).T
        self._log_w, self._w = self._uniform_log_w, self._uniform_w
        self._x, self._P = weighted_moments(self._particles, self._w)

    def _draw_noise(self) -> np.ndarray:
        z = self._rng.standard_normal((self.n_particles, self.n_state))
        if self._noise_std is not None:
            return z * self._noise_std
        return z @ self._noise_factor.T

    def _update(self, u: np.ndarray, y: np.ndarray | None) -> None:
        diag = self.diagnostics
        X = pf_predict(self.model, self._particles, u, self._draw_noise())
        prior_log_w = log_w = self._log_w
        bad = None
        if not math.isfinite(X.sum()):  # cheap test; find the culprits only when needed
            bad = ~np.isfinite(X).all(axis=1)
            n_bad = int(bad.sum())
            if n_bad == self.n_particles:
                raise FloatingPointError("ParticleFilter: every particle became non-finite in the prediction")
            if n_bad:
                diag["nonfinite_particles"] += n_bad
                X[bad] = 0.0
                log_w = log_w.copy()
                log_w[bad] = -np.inf
            else:  # the sum overflowed, no particle is bad
                bad = None
        if y is not None:
            ll = pf_log_likelihood(y - self.model.h(X), self._R_inv_factor)
            if bad is not None:
                ll[bad] = -np.inf
            if math.isnan(ll.max()):
                ll[np.isnan(ll)] = -np.inf
            candidate = log_w + ll
            # every likelihood vanishes, or the best particle is absurdly unlikely: skip the correction
            if ll.max() >= self.min_log_likelihood and candidate.max() > -np.inf:
                log_w = candidate
            else:
                diag["degenerate_steps"] += 1
        if log_w is prior_log_w:  # no correction and no dead particle: the weights are unchanged
            w = self._w
        else:
            log_w, w = normalise_log_weights(log_w)
        self._x, self._P = weighted_moments(X, w)
        ess = 1.0 / float(w @ w)
        diag["ess"] = ess
        if log_w is not prior_log_w and (
            bad is not None or self.resample_threshold >= 1.0 or ess < self.resample_threshold * self.n_particles
        ):
            X = X.take(systematic_resample_indices(w, self._rng.random()), axis=0)
            log_w, w = self._uniform_log_w, self._uniform_w
            diag["resampling_steps"] += 1
        self._particles, self._log_w, self._w = X, log_w, w
