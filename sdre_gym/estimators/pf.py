"""Bootstrap particle filter: paper Sec. III-B, eqs. (12)-(13), vectorised over particles.

One step (the paper's list, with weights kept in log space)::

    prediction     x_i^- = Phi_dt(x_i^+, u) + dt w_i,   w_i ~ N(0, Sigma_w)     eq. (13)
    update         log q_i = log p(y | x_i^-) = -1/2 |y - h(x_i^-)|^2_{R^{-1}} + const
    normalisation  log w_i <- log w_i + log q_i - max_j(...);  w_i = exp(log w_i) / sum_j exp(log w_j)
    estimation     mean = sum_i w_i x_i^-,   cov = sum_i w_i (x_i^- - mean)(x_i^- - mean)'
    resampling     systematic: one np.searchsorted over the cumulative weights (when ESS < N/2)
    regularisation x_i^+ += h G z_i,  G G' = cov,  z_i ~ N(0, I)   (after resampling; h = 0: the paper's)

The estimate is the weighted mean and covariance *before* resampling: the same
distribution as the resampled particles' (which the paper reports), without
the extra resampling noise.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_gym.estimators.base import Estimator, SeedLike
from sdre_gym.models.base import SDCModel, scalar_twin

__all__ = [
    "ParticleFilter",
    "INTEGRATORS",
    "heun_columns",
    "heun_flow",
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


#: the particle propagations ``ParticleFilter(integrator=...)`` offers
INTEGRATORS = ("heun", "rk4")


def heun_columns(f2: Any, x0: Any, x1: Any, u0: Any, h: float, k: int) -> tuple[Any, Any]:
    """Heun's method (explicit trapezoid, 2nd order) on columns with a column twin ``f2 = f_columns``.

    ``k`` steps of ``h`` seconds: ``k1 = f(x)``, ``k2 = f(x + h k1)``, ``x <- x + h/2 (k1 + k2)``.
    Elementwise operations only, so an entry does not depend on the shape it is computed in.
    """
    hh, h2 = np.array(h), np.array(0.5 * h)
    for _ in range(k):
        a0, a1 = f2(x0, x1, u0)
        b0, b1 = f2(x0 + hh * a0, x1 + hh * a1, u0)
        x0 = x0 + h2 * (a0 + b0)
        x1 = x1 + h2 * (a1 + b1)
    return x0, x1


def heun_flow(model: SDCModel, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Heun's method over one sample interval (the model's ``dt`` in ``substeps`` steps) on ``x (..., n)``."""
    k = model.substeps
    h = model.dt / k
    for _ in range(k):
        k1 = model.f(x, u)
        k2 = model.f(x + h * k1, u)
        x = x + (0.5 * h) * (k1 + k2)
    return x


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
    """Bootstrap particle filter (paper Sec. III-B), regularised, vectorised over particles.

    Propagation moves all particles at once over the sample interval with the
    filter's ``integrator`` and adds the per-step increment ``dt w``, ``w ~ N(0,
    process_cov)`` (the env's convention). Log-likelihoods are Gaussian in ``y -
    h(x)``; weights live in log space, shifted to a maximum of 0 before they are
    exponentiated (so they cannot all underflow) and then normalised. Systematic
    resampling is one ``np.searchsorted`` with a uniform from the filter's own
    :class:`numpy.random.Generator`, so the same seed gives the same estimate
    bit for bit, and the global numpy RNG is never touched.

    **Propagation.** The paper only says that the PF "requires discretization
    of the system dynamics". ``integrator="heun"`` (the default for models that
    use the base class's RK4 ``flow``) takes Heun's method, the explicit
    trapezoid: two evaluations of ``f`` per step instead of RK4's four. Over one
    0.01 s interval it stays within ~1e-5 of the RK4 flow
    (tests/test_estimators.py). That is two orders of magnitude below the
    filter's own per-step process noise (``dt sqrt(0.1) = 3.2e-3`` with the
    paper's tuning). Over 200 paired reproduction runs (``reproduce_paper.py
    --runs 200``) the PF's MSE and MAE with Heun differ from RK4's by at most
    1.3 standard errors, and in 600 pendulum runs (seeds 1000-1599) each lost
    track in 2. Through the linear-feature product (see "Layout and speed") a Heun
    update takes 40-41 us on the pendulum and 36 us on Van der Pol, against 71-75
    and 57-58 us with RK4 (paper tuning, 500 particles). ``integrator="rk4"``
    propagates with the model's ``flow``: the env's own RK4, or a model's own
    discretisation (the default for models that override ``flow``).

    **Layout and speed.** The particles are kept as contiguous columns ``(n, N)``.
    Where the model gives Heun's step in *linear-feature form* (``heun_features``,
    ``heun_matrix``: both paper systems, see :class:`~sdre_gym.models.SDCModel`),
    the particles are rows of a work array ``[x0, x1, y0, features, 1, z0, z1]``
    and one matrix product ``P @ W`` gives the propagated particles with their
    process noise, the next step's Heun predictor ``y0 = x0 + h x1`` and, where
    the measurement is ``x0``, the scaled residuals ``s (y - x0)`` (so the
    log-likelihood is ``-r^2``). ``P = B0 + u B1 + y B2`` is affine in the action
    and the measurement, so a step sets a few of its entries. The features are
    two ``sin`` for the pendulum and four products for Van der Pol. Other 2-state
    models with a column twin (``f_columns``) run Heun's method on the columns;
    the rest go through the model's ``flow`` on rows. Per step the filter draws
    ``standard_normal((n, N))`` into a preallocated buffer and, when it resamples,
    one uniform. The step is the one-copy case of :meth:`_step_batch`, the kernel
    of :class:`~sdre_gym.estimators.batched.BatchedParticleFilter`: the same
    floating-point operations, so a batched copy equals this filter bit for bit.
    The common step (finite particles, an informative measurement) is settled
    with one reduction over the log-weights; anything else takes the general
    path, which handles each case separately. With 500 particles an update
    takes about 40-43 us here on the pendulum and 35-37 us on Van der Pol
    (``scripts/benchmark.py``). Timed inside the update loop, ~12 us are the 1000
    normal draws and each of the ~20 other numpy calls costs about 1 us, twice
    its cost when timed alone: the per-call cost, not the arithmetic, dominates.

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

    **Regularisation** (``regularization``, default 1). After each resampling
    every particle is moved by ``h G z``, ``z ~ N(0, I)``, where ``G G'`` is the
    weighted covariance just before resampling and ``h = regularization * (4 /
    (N (n + 2)))^(1 / (n + 4))`` the optimal Gaussian-kernel bandwidth
    (0.355 for 500 particles and 2 states): the regularised PF of Musso,
    Oudjane and Le Gland (2001). Resampling duplicates particles; the jitter
    restores the diversity that a small process noise cannot, and costs one
    ``(n, N)`` normal draw per resampling step. ``regularization=0`` is the plain
    bootstrap filter of the paper (``scripts/reproduce_paper.py`` uses it).
    Measured in closed loop, SDRE control on the estimate, 500 particles,
    Heun propagation, through ``reproduce_paper.py`` with ``--seed 1000``:

    - Paper tuning, pendulum, 1500 runs. Plain: 3 runs lose track (MSE of
      theta > 0.01), median MSE 0.000515 (theta) and 0.00285 (theta').
      Regularised: none lose track, median 0.000474 and 0.00258. Bandwidth
      factors 0.25 and 0.5 lose none either.
    - Paper tuning, Van der Pol, 1000 runs. Plain: 5 runs above 5x the median
      MSE of x1; mean MSE 0.00181 (x1) and 0.0197 (x2). Regularised: none;
      mean MSE 0.00129 and 0.0175.
    - The matched noise (model noise, ``process_inflation=1``), pendulum, 300
      runs. Plain: 119 lose track. With the tiny matched process noise the
      per-step spread ``dt sqrt(Sigma_w) = 0.001`` cannot restore the diversity
      that resampling removes, and the cloud collapses onto a few clusters that
      drift off the unstable upright. Regularised: none lose track, median
      MSE 0.000477.

    The defaults are therefore the model's own noise (``process_inflation=1``,
    as for every other filter) with regularisation. Over 10 seeds of closed
    loop (tests/test_estimators.py) the NEES after the first 2 s is 1.98
    [1.47, 2.54] on the pendulum and 2.3 [0.85, 4.7] on Van der Pol: a
    consistent filter (n = 2).

    **Measured with the paper's tuning** (tests/test_estimators.py: SDRE control
    on the estimate, the paper's tuning and prior, 500 particles, the defaults
    otherwise, 10 s, seeds 0-19; measurement-noise variance 0.01). MSE of the
    measured state 0.00053 (pendulum) and 0.00035 (Van der Pol); after the
    first 2 s, 0.00047 and 0.00012. Time-averaged NEES, mean over seeds
    [range]: 0.20 [0.14, 0.28] and 0.24 [0.11, 0.52]. These are conservative
    because the paper's tuning inflates both noise levels. Without
    regularisation (Heun) they were 0.00068 and 0.0011 (full run), with NEES
    up to 1.64 and 4.3: a few seeds impoverished and recovered. The filter
    resamples on 2-3% of the steps. Resampling at every step
    (``resample_threshold=1``, the paper's list; measured with RK4 and no
    regularisation) gave the same accuracy (settled pendulum MSE 0.00048 over
    260 seeds either way). It lost track in one of the 260 pendulum runs,
    against none with 0.5, and costs ~8 us more per step.

    :param model: the SDC model (its ``flow`` and ``h`` must accept ``(N, n)``).
    :param n_particles: ``N``, an integer >= 2 (paper: 500).
    :param process_cov: ``Sigma_w`` of the filter, covariance of the noise on
        the derivative ``(n, n)``; per-step covariance ``process_cov * dt**2``.
        Default ``process_inflation * model.process_cov``. Paper tuning ``0.1 I``.
    :param meas_cov: measurement covariance ``R`` ``(p, p)``, default ``model.meas_cov``.
    :param process_inflation: factor on the model's process noise when
        ``process_cov`` is not given, in ``[1, inf)`` (default 1: the model's noise).
    :param resample_threshold: resample when the effective sample size is
        below ``resample_threshold * N`` (default 0.5, see "Measured"); ``1.0``
        means every step (the paper's list), ``0.0`` never.
    :param seed: seed of the filter's generator (int, SeedSequence, Generator or None).
    :param integrator: ``"heun"``, ``"rk4"`` or ``None`` (see "Propagation"): ``None`` picks
        ``"heun"`` for a model with the base class's RK4 ``flow``, else ``"rk4"`` (its own ``flow``).
    :param regularization: bandwidth factor of the jitter after resampling, in ``[0, inf)``
        (default 1: the optimal Gaussian-kernel bandwidth; 0: the plain bootstrap filter).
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
        resample_threshold: float = 0.5,
        seed: SeedLike = None,
        *,
        process_inflation: float = 1.0,
        min_log_likelihood: float = -500.0,
        integrator: str | None = None,
        regularization: float = 1.0,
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
        reg = _as_float(regularization, "regularization")
        if not (math.isfinite(reg) and reg >= 0.0):
            raise ValueError(f"regularization must be in [0, inf), got {regularization!r}")
        self.regularization = reg
        # Gaussian-kernel bandwidth of the regularised PF (Musso, Oudjane & Le Gland 2001), times `reg`
        self._bandwidth = reg * (4.0 / (self.n_particles * (n + 2))) ** (1.0 / (n + 4))
        own_flow = type(model).flow is not SDCModel.flow
        if integrator is None:
            integrator = "rk4" if own_flow else "heun"
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS} or None, got {integrator!r}")
        self.integrator = integrator
        self._col_step = heun_columns if integrator == "heun" else SDCModel._rk4_columns
        k = model.substeps
        self._k = k
        self._hh, self._h2 = np.array(model.dt / k), np.array(0.5 * (model.dt / k))  # Heun's h, h/2 (0-d)
        self._h_sub = model.dt / k
        Qd = self.process_cov * self.dt**2
        off_diag = Qd - np.diag(np.diag(Qd))
        # diagonal noise: scale standard normals per state (cheaper than a matrix product)
        noise_std = self.dt * np.sqrt(np.diag(self.process_cov))
        self._noise_col = noise_std[:, None] if not off_diag.any() else None  # (n, 1)
        # isotropic diagonal noise: one 0-d factor (a broadcast (n, 1) product costs twice as much)
        iso = self._noise_col is not None and bool((noise_std == noise_std[0]).all())
        self._noise_iso = np.array(noise_std[0]) if iso else None
        self._noise_factor = psd_sqrt(Qd)
        self._R_inv_factor = np.linalg.inv(np.linalg.cholesky(self.meas_cov))
        # -1/2 R^-1 for a scalar measurement, 0-d (no per-call float conversion)
        self._ll_scale = np.array(-0.5 * self._R_inv_factor[0, 0] ** 2) if p == 1 else None
        self._rng = np.random.default_rng(seed)
        P = self.n_particles
        self._uniform_log_w = np.zeros(P)  # log-weights up to a constant: kept at a maximum of 0
        self._uniform_w = np.full(P, 1.0 / P)
        # the propagation on contiguous columns (2-state, 1-input models with a trusted column twin)
        fcol = scalar_twin(model, "f_columns", "f")
        self._fcol = fcol if (fcol is not None and n == 2 and self.n_action == 1 and not own_flow) else None
        self._hcol = scalar_twin(model, "h_columns", "h") if p == 1 else None
        # Heun's step as one matrix product where the model has its linear-feature form (both paper
        # systems): work rows [x0, x1, features, 1, z0, z1] -> P @ rows = the new particles with their noise
        feats = scalar_twin(model, "heun_features", "f", "f_columns")
        mat = scalar_twin(model, "heun_matrix", "f", "f_columns")
        self._lin = None
        if feats is not None and mat is not None and self._fcol is not None and integrator == "heun":
            self._init_linear(feats, mat, noise_std)
        self._X2: np.ndarray | None = None  # particles as contiguous columns (n, N)
        self._buf_a, self._buf_b, self._buf_t = np.empty((n, P)), np.empty((n, P)), np.empty((n, P))
        self._log_w: np.ndarray | None = None
        self._w: np.ndarray | None = None

    def _init_linear(self, feats: Any, mat: Any, noise_std: np.ndarray) -> None:
        """Set up Heun's step as one matrix product (the model's ``heun_features`` and ``heun_matrix``).

        Work rows ``W``: ``[y0, x0, x1, features (nf), 1, z0, z1]`` with Heun's predictor ``y0 = x0 +
        h x1`` (next to ``x0``: the model takes both as one block) and the standard normals ``z``.
        Product rows ``P``: the next step's ``y0 = x0' + h x1'``, the new ``x0``, ``x1`` (``A0 + u A1``
        and the noise factor), and, where the measurement is
        ``x0`` itself (its column twin returns its first argument), the scaled residual ``s (y - x0')``
        with ``s^2 = -ll_scale``, so that ``ll = -r^2``. One product then yields the propagated
        particles with their noise, their next predictor row and their residuals.
        """
        model, P, k = self.model, self.n_particles, self._k
        h = model.dt / k
        nf = int(model.heun_n_features)
        A0, A1 = (np.ascontiguousarray(a, dtype=np.float64) for a in mat(h))
        cols = [1, 2, *range(3, 3 + nf), 3 + nf]  # the model's [x0, x1, features, 1] in the work rows
        probe = np.zeros(1)
        res = self._hcol is not None and self._hcol(probe, np.zeros(1)) is probe
        self._res_s = math.sqrt(-float(self._ll_scale)) if res else None
        n_rows = 6 + nf
        # the product rows are affine in the action and the measurement: P = B0 + u B1 + y B2
        B0, B1 = np.zeros((4 if res else 3, n_rows)), np.zeros((4 if res else 3, n_rows))
        B2 = np.zeros_like(B0)
        B0[1:3, cols], B1[1:3, cols] = A0, A1
        B0[1:3, 4 + nf:] = np.diag(noise_std) if self._noise_col is not None else self._noise_factor
        for B in (B0, B1):
            B[0] = B[1] + h * B[2]
            if res:
                B[3] = -self._res_s * B[1]
        if res:
            B2[3, 3 + nf] = self._res_s
        for B in (B0, B1, B2):
            B += 0.0  # no negative zeros: an entry then equals its batched twin B1 u + B0 + B2 y exactly
        self._B = (B0, B1, B2)
        self._P1 = B0.copy()  # the single filter's product rows
        self._lin = (feats, nf)
        # the entries that depend on u or y, as Python floats (the batch's B1 u + B0 + B2 y entrywise)
        self._P1_uy = [(int(i), int(j), float(B0[i, j]), float(B1[i, j]), float(B2[i, j]))
                       for i, j in np.argwhere((B1 != 0.0) | (B2 != 0.0))]
        self._W_a, self._W_b = np.empty((n_rows, P)), np.empty((n_rows, P))
        self._W_a[3 + nf] = self._W_b[3 + nf] = 1.0
        self._make_views()

    def _make_views(self) -> None:
        """The views the single filter's step writes through (rebuilt after a copy or unpickling,
        which turn views into arrays of their own)."""
        nf, m = self._lin[1], len(self._P1)
        # per work array: its rows [y0, x0], x1, features, normals, and the other array's product rows
        self._Wv_a, self._Wv_b = (
            (W[0:2], W[2], W[3:3 + nf], W[4 + nf:], other[:m])
            for W, other in ((self._W_a, self._W_b), (self._W_b, self._W_a))
        )

    def _batch_work(self, E: int, N: int) -> tuple[np.ndarray, np.ndarray]:
        """The batch kernel's work rows ``(E, 6 + nf, N)`` (ones row set) and product rows: leading slices
        of one pair of arrays kept for the largest batch seen (a fresh multi-megabyte array every step
        costs its page faults; one pair bounds the memory whatever subsets of copies step)."""
        bufs = self.__dict__.get("_batch_buffers")
        if bufs is None or bufs[0].shape[0] < E or bufs[0].shape[2] != N:
            nf = self._lin[1]
            W = np.empty((E, 6 + nf, N))
            W[:, 3 + nf] = 1.0
            bufs = self._batch_buffers = (W, np.empty((E, len(self._P1), N)))
        return bufs[0][:E], bufs[1][:E]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for key in ("_Wv_a", "_Wv_b", "_batch_buffers"):
            state.pop(key, None)
        if self._lin is not None and self._X2 is not None:  # which work array the particles live in
            base = self._X2.base
            state["_X2_in"] = "a" if base is self._W_a else ("b" if base is self._W_b else None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        where = state.pop("_X2_in", None)
        self.__dict__.update(state)
        if self._lin is not None:
            self._make_views()
            if where is not None:  # the particles as a view again, with their predictor row
                self._X2 = (self._W_a if where == "a" else self._W_b)[1:3]

    def _jitter_factor(self, cov: np.ndarray) -> np.ndarray:
        """``h G`` with ``G G' = cov`` (the weighted covariance before resampling) and ``h`` the bandwidth."""
        return self._bandwidth * psd_sqrt(cov)

    def _flow(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The noise-free propagation of particles ``x (..., n)`` over one sample interval."""
        return heun_flow(self.model, x, u) if self.integrator == "heun" else self.model.flow(x, u)

    def _new_diagnostics(self) -> dict[str, Any]:
        d = super()._new_diagnostics()
        d.update(degenerate_steps=0, resampling_steps=0, nonfinite_particles=0, ess=float(self.n_particles))
        return d

    @property
    def particles(self) -> np.ndarray:
        """The current particles ``(N, n)`` (a copy; after the last resampling)."""
        if self._X2 is None:
            raise RuntimeError("call reset(mean, cov) first")
        return self._X2.T.copy()

    @property
    def weights(self) -> np.ndarray:
        """The current normalised weights ``(N,)`` (a copy)."""
        if self._w is None:
            raise RuntimeError("call reset(mean, cov) first")
        return self._w.copy()

    def _initial_particles(self, rng: np.random.Generator, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """Particles ``(n, N)`` (contiguous) drawn from the prior ``N(mean, cov)`` with ``rng`` (the reset draw)."""
        z = rng.standard_normal((self.n_particles, self.n_state))
        return np.ascontiguousarray((mean + z @ psd_sqrt(cov).T).T)

    def _reset(self, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._X2 = self._initial_particles(self._rng, mean, cov)
        self._log_w, self._w = self._uniform_log_w, self._uniform_w
        m, C, _ = self._moments(self._X2[None], self._w[None])
        self._x, self._P = m[0], C[0]

    def _update(self, u: np.ndarray, y: np.ndarray | None) -> None:
        # one copy of _step_batch in 1-D arrays and Python scalars: the same floating-point operations
        # (so the batched filter matches it bit for bit) with as few numpy calls as the common case
        # allows (each costs ~1 us at 500 particles inside the loop, more than its arithmetic)
        X = self._X2
        r_scaled = None  # the scaled residuals, where the propagation's product makes them
        if self._lin is not None:  # the particles are rows 1-2 of one of two work arrays
            base = X.base
            Win = base if (base is self._W_a or base is self._W_b) else None
            if Win is None:  # fresh particles (reset, resampling): their predictor row explicitly
                Win = self._W_a
                np.copyto(Win[1:3], X)
                np.multiply(Win[2], self._h_sub, out=Win[0])
                np.add(Win[0], Win[1], out=Win[0])
            yx, x1, feat, noise, out = self._Wv_a if Win is self._W_a else self._Wv_b
            self._rng.standard_normal(out=noise)
            u0 = u.item(0)
            yv = y.item(0) if y is not None else 0.0
            P1 = self._P1
            for i, j, b0, b1, b2 in self._P1_uy:
                P1[i, j] = b1 * u0 + b0 + b2 * yv
            if self._k == 1:  # _heun_linear's one sub-step, inline
                self._lin[0](yx, x1, u0, self._h_sub, feat)
                rows = np.matmul(P1, Win, out=out)
            else:
                rows = self._heun_linear(Win, yx, x1, feat, u0, P1, out)
            Xn = rows[1:3]
            if self._res_s is not None:
                r_scaled = rows[3]
        else:
            # draw into whichever of the two work buffers does not hold the particles (no allocation)
            Z = self._rng.standard_normal(out=self._buf_b if X is self._buf_a else self._buf_a)
            self._scale_noise(Z)
            if self._fcol is None:
                Xn = np.ascontiguousarray((self._flow(X.T, u) + Z.T).T)
            elif self.integrator == "heun":
                Xn = self._heun_into(X, u.item(0), Z, self._buf_t, Z)
            else:
                x0, x1 = self._col_step(self._fcol, X[0], X[1], u.item(0), self.model.dt / self._k, self._k)
                np.add(x0, Z[0], out=Z[0])
                np.add(x1, Z[1], out=Z[1])
                Xn = Z
        # the common case: finite particles (one cheap test) and an informative measurement; anything
        # else takes the general path
        if not math.isfinite(Xn.sum()):
            return self._update_general(Xn, y, r_scaled)
        log_w, w = self._log_w, self._w
        if y is not None:
            if r_scaled is not None:
                candidate = log_w - r_scaled * r_scaled
            elif self._hcol is not None:
                r = y.item(0) - self._hcol(Xn[0], Xn[1])
                candidate = log_w + (r * r) * self._ll_scale
            else:
                candidate = log_w + self._log_likelihood(Xn[None], y[None])[0]
            c_max = candidate.max()
            # log_w <= 0, so c_max >= the threshold implies max(ll) >= it (NaN fails: general path)
            if not c_max >= self.min_log_likelihood:
                return self._update_general(Xn, y, r_scaled)
            log_w = candidate - c_max  # shifted to a maximum of 0: nothing can underflow to all-zero
            w = np.exp(log_w)
            w /= w.sum()
        self._commit(Xn, log_w, w, Xn @ w, log_w is not self._log_w, 0)

    def _commit(self, X: np.ndarray, log_w: np.ndarray, w: np.ndarray, mean: np.ndarray, changed: bool,
                n_bad: int) -> None:
        """Estimation from the weighted particles (before resampling), then resampling if due."""
        d = X - mean[:, None]
        self._x, self._P = mean, (d * w) @ d.T
        N = self.n_particles
        ess_f = 1.0 / float(w @ w)
        diag = self.diagnostics
        diag["ess"] = ess_f
        if changed and (n_bad or self.resample_threshold >= 1.0 or ess_f < self.resample_threshold * N):
            X = X[:, systematic_resample_indices(w, self._rng.random())]
            if self._bandwidth:
                X += self._jitter_factor(self._P) @ self._rng.standard_normal((self.n_state, N))
            log_w, w = self._uniform_log_w, self._uniform_w
            diag["resampling_steps"] += 1
        self._X2, self._log_w, self._w = X, log_w, w

    def _update_general(self, X: np.ndarray, y: np.ndarray | None, r_scaled: np.ndarray | None = None) -> None:
        """The weighting of the propagated particles ``X (n, N)`` with every case handled: non-finite
        particles (weight 0), NaN likelihoods, degenerate measurements (the correction skipped).
        ``r_scaled``: the scaled residuals from the propagation's product (``ll = -r^2``), if it made them."""
        diag = self.diagnostics
        N = self.n_particles
        prior_log_w = log_w = self._log_w
        bad = None
        n_bad = 0
        if not math.isfinite(X.sum()):  # cheap test; find the culprits only when needed
            bad = ~np.isfinite(X).all(axis=0)
            n_bad = int(bad.sum())
            if n_bad == N:
                raise FloatingPointError("ParticleFilter: every particle became non-finite in the prediction")
            if n_bad:
                diag["nonfinite_particles"] += n_bad
                X[:, bad] = 0.0
                log_w = log_w.copy()
                log_w[bad] = -np.inf
            else:  # the sum overflowed, no particle is bad
                bad = None
        mx = None
        if y is not None:
            if r_scaled is not None:
                ll = -(r_scaled * r_scaled)
            elif self._hcol is not None:
                r = y.item(0) - self._hcol(X[0], X[1])
                ll = (r * r) * self._ll_scale
            else:
                ll = self._log_likelihood(X[None], y[None])[0]
            if bad is not None:
                ll[bad] = -np.inf
            ll_max = ll.max()
            if math.isnan(ll_max):
                ll[np.isnan(ll)] = -np.inf
                ll_max = ll.max()
            candidate = log_w + ll
            c_max = candidate.max()
            # every likelihood vanishes, or the best particle is absurdly unlikely: skip the correction
            if ll_max >= self.min_log_likelihood and c_max > -np.inf:
                log_w, mx = candidate, c_max
            else:
                diag["degenerate_steps"] += 1
        if log_w is prior_log_w:  # no correction and no dead particle: the weights are unchanged
            w = self._w
        else:  # log-weights shifted to a maximum of 0 (nothing can underflow to all-zero), then normalised
            log_w = log_w - (log_w.max() if mx is None else mx)
            w = np.exp(log_w)
            w /= w.sum()
        self._commit(X, log_w, w, X @ w, log_w is not prior_log_w, n_bad)

    def _heun_linear(self, W: np.ndarray, yx: np.ndarray, x1: np.ndarray, feat: np.ndarray, u0: Any,
                     P: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Heun's step plus noise through the model's linear-feature form (see :meth:`_init_linear`).

        :param W: work rows ``(..., 6 + nf, N)`` with the particles, their predictor ``y0``, the ones and
            the standard normals filled in (``yx``: the view of rows 0-1, ``[y0, x0]``; ``x1``: row 2);
            the features go into ``feat`` (the view of rows ``3 .. 3 + nf``).
        :param u0: the action: a float (one filter) or ``(E,)`` (the copies of a batch).
        :param P: the product rows ``(..., 3 or 4, 6 + nf)``.
        :param out: ``(..., 3 or 4, N)``, not overlapping ``W``: ``P @ W``.
        """
        feats, nf = self._lin[0], self._lin[1]
        h = self._h_sub
        for _ in range(self._k - 1):  # the sub-steps before the last: no noise yet
            feats(yx, x1, u0, h, feat)
            W[..., :3, :] = np.matmul(np.ascontiguousarray(P[..., :3, :4 + nf]), W[..., :4 + nf, :])
        feats(yx, x1, u0, h, feat)
        return np.matmul(P, W, out=out)

    def _heun_into(self, X: np.ndarray, u0: Any, Z: np.ndarray, T: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out = Heun(X) + Z`` on columns ``X (..., 2, N)`` (``T``: scratch of that shape; ``out`` may be
        ``Z`` or ``X``). The operations of :func:`heun_columns` followed by ``+ Z``, with the last
        sub-step's update done on both rows at once: the same values, bit for bit."""
        f2, hh, h2 = self._fcol, self._hh, self._h2
        x0, x1 = X[..., 0, :], X[..., 1, :]
        for _ in range(self._k - 1):
            a0, a1 = f2(x0, x1, u0)
            b0, b1 = f2(x0 + hh * a0, x1 + hh * a1, u0)
            x0 = x0 + h2 * (a0 + b0)
            x1 = x1 + h2 * (a1 + b1)
        a0, a1 = f2(x0, x1, u0)
        b0, b1 = f2(x0 + hh * a0, x1 + hh * a1, u0)
        np.add(a0, b0, out=T[..., 0, :])
        np.add(a1, b1, out=T[..., 1, :])
        T *= h2
        if self._k == 1:
            T += X
        else:
            T[..., 0, :] += x0
            T[..., 1, :] += x1
        return np.add(T, Z, out=out)

    # ------------------------------------------------------------ the batch kernel
    def _scale_noise(self, Z: np.ndarray) -> None:
        """Standard normals ``Z (..., n, N)`` -> per-step process increments ``dt w``, in place."""
        if self._noise_iso is not None:
            Z *= self._noise_iso
        elif self._noise_col is not None:
            Z *= self._noise_col
        elif Z.shape[-2] == 2:
            F = self._noise_factor
            z0, z1 = Z[..., 0, :].copy(), Z[..., 1, :].copy()
            Z[..., 0, :] = F[0, 0] * z0 + F[0, 1] * z1
            Z[..., 1, :] = F[1, 0] * z0 + F[1, 1] * z1
        else:
            Z[:] = np.einsum("ij,...jk->...ik", self._noise_factor, Z)

    def _log_likelihood(self, X: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Update step: ``log p(y | x_i^-) = -1/2 |y - h(x_i^-)|^2_{R^-1}`` for particles ``X (E, n, N)``,
        measurements ``y (E, p)``; ``(E, N)`` (NaN where a residual is NaN)."""
        if self._hcol is not None:
            r = y[:, :1] - self._hcol(X[:, 0], X[:, 1])
            return (r * r) * self._ll_scale
        r = y[:, None, :] - np.asarray(self.model.h(X.transpose(0, 2, 1)))
        if r.shape[2] == 1:
            z = r[:, :, 0] * self._R_inv_factor[0, 0]
            return -0.5 * (z * z)
        zz = r @ self._R_inv_factor.T
        return -0.5 * np.einsum("eij,eij->ei", zz, zz)

    def _moments(self, X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Estimation step over copies: weighted means ``(E, n)``, covariances ``(E, n, n)`` and ESS ``(E,)``.

        One stacked matrix product per quantity (numpy calls BLAS per copy with the
        same shapes, so a copy's result does not depend on how many are stacked).
        """
        wc = w[:, :, None]
        mean = (X @ wc)[:, :, 0]
        d = X - mean[:, :, None]
        cov = (d * w[:, None, :]) @ d.transpose(0, 2, 1)
        ess = 1.0 / (w[:, None, :] @ wc)[:, 0, 0]
        return mean, cov, ess

    def _step_batch(
        self,
        X: np.ndarray,
        log_w: np.ndarray,
        w: np.ndarray,
        u: np.ndarray,
        y: np.ndarray,
        has_y: np.ndarray,
        Z: np.ndarray,
        resample_draws: Any,
        Y0: np.ndarray | None = None,
        y0_ok: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """One filter step for ``E`` independent copies, in place: paper eqs. (12)-(13).

        :param X: particles ``(E, n, N)``, updated in place (prediction, then resampling).
        :param log_w: log-weights ``(E, N)`` up to a per-copy constant (maximum 0), updated in place.
        :param w: weights ``(E, N)``, updated in place.
        :param u: actions ``(E, m)``. :param y: measurements ``(E, p)`` (rows without one: ignored).
        :param has_y: ``(E,)``: the copy has a measurement this step.
        :param Z: standard normals ``(E, n, N)`` for the process noise (scaled in place).
        :param resample_draws: ``resample_draws(rows) -> (u0, J)`` for the copies ``rows`` that resample: ``u0
            (len(rows),)`` uniforms in [0, 1) for the systematic resampling and, with
            ``regularization > 0``, ``J (len(rows), n, N)`` standard normals for the jitter (else
            ``None``); per copy drawn after the noise, uniform first (the single filter's stream order).
        :param Y0, y0_ok: with the linear-feature propagation, each copy's predictor row ``x0 + h x1``
            ``(E, N)`` as the previous product left it and whether it is current (``(E,)``; ``False``
            after a reset or a resampling); updated in place. ``None``: computed from ``X``.
        :returns: per-copy ``mean (E, n)``, ``cov (E, n, n)``, ``ess (E,)`` and the counter
            increments ``degenerate_steps``, ``resampling_steps``, ``nonfinite_particles`` ``(E,)``.
        :raises FloatingPointError: when every particle of a copy became non-finite.
        """
        E, n, N = X.shape
        r_scaled = None  # scaled residuals s (y - x0) from the propagation's product, where it makes them
        # prediction, eq. (13): x_i^- = Phi_dt(x_i^+, u) + dt w_i
        if self._lin is not None:
            nf = self._lin[1]
            h = self._h_sub
            W, out = self._batch_work(E, N)
            W[:, 1:3] = X
            if Y0 is not None and y0_ok is not None and y0_ok.all():
                W[:, 0] = Y0
            else:  # fresh particles: the predictor row explicitly (the single filter's operations)
                explicit = X[:, 1] * h + X[:, 0]
                W[:, 0] = explicit if Y0 is None or y0_ok is None else np.where(y0_ok[:, None], Y0, explicit)
            W[:, 4 + nf:] = Z
            u0 = np.ascontiguousarray(u[:, 0])
            yv = np.where(has_y, y[:, 0], 0.0)
            B0, B1, B2 = self._B
            Pb = B1 * u0[:, None, None] + B0 + B2 * yv[:, None, None]  # the single filter's operations
            self._heun_linear(W, W[:, 0:2], W[:, 2], W[:, 3:3 + nf], u0, Pb, out)
            X[:] = out[:, 1:3]
            if Y0 is not None and y0_ok is not None:
                Y0[:] = out[:, 0]
                y0_ok[:] = True
            if self._res_s is not None:
                r_scaled = out[:, 3]
        elif self._fcol is not None:
            self._scale_noise(Z)
            model = self.model
            k = model.substeps
            x0, x1 = self._col_step(self._fcol, X[:, 0], X[:, 1], u[:, 0, None], model.dt / k, k)
            np.add(x0, Z[:, 0], out=X[:, 0])
            np.add(x1, Z[:, 1], out=X[:, 1])
        else:
            self._scale_noise(Z)
            flowed = self._flow(X.transpose(0, 2, 1), u[:, None, :]) + Z.transpose(0, 2, 1)
            X[:] = flowed.transpose(0, 2, 1)
        changed = np.zeros(E, dtype=bool)
        n_bad = np.zeros(E, dtype=np.int64)
        bad = None
        if not math.isfinite(X.sum()):  # cheap test; find the culprits only when needed
            bad = ~np.isfinite(X).all(axis=1)
            n_bad = bad.sum(axis=1)
            if (n_bad == N).any():
                raise FloatingPointError(
                    f"ParticleFilter: every particle became non-finite in the prediction "
                    f"(copies {np.flatnonzero(n_bad == N).tolist()[:10]})"
                )
            if n_bad.any():
                X.transpose(0, 2, 1)[bad] = 0.0
                log_w[bad] = -np.inf
                changed = n_bad > 0
            else:  # the sum overflowed, no particle is bad
                bad = None
        # update: log q_i = -1/2 |y - h(x_i^-)|^2_{R^-1}
        degenerate = np.zeros(E, dtype=bool)
        corrected = np.zeros(E, dtype=bool)
        if has_y.any():
            ll = -(r_scaled * r_scaled) if r_scaled is not None else self._log_likelihood(X, y)
            if bad is not None:
                ll[bad] = -np.inf
            ll_max = ll.max(axis=1)
            if math.isnan(ll_max.sum()):
                ll[np.isnan(ll)] = -np.inf
                ll_max = ll.max(axis=1)
            candidate = log_w + ll
            # every likelihood vanishes, or the best particle is absurdly unlikely: skip the correction
            corrected = has_y & (ll_max >= self.min_log_likelihood) & (candidate.max(axis=1) > -np.inf)
            degenerate = has_y & ~corrected
            if corrected.all():
                log_w[:] = candidate
            elif corrected.any():
                log_w[corrected] = candidate[corrected]
            changed = changed | corrected
        # normalisation in log space, for the copies whose weights changed: log-weights shifted to a
        # maximum of 0 (nothing can underflow to all-zero), weights normalised
        if changed.any():
            rows = slice(None) if changed.all() else changed
            lw = log_w[rows]
            lw = lw - lw.max(axis=1, keepdims=True)
            wn = np.exp(lw)
            wn /= wn.sum(axis=1, keepdims=True)
            log_w[rows] = lw
            w[rows] = wn
        # estimation: weighted moments before resampling
        mean, cov, ess = self._moments(X, w)
        # systematic resampling
        thr = self.resample_threshold
        if thr >= 1.0:
            resample = changed
        else:
            resample = changed & ((n_bad > 0) | (ess < thr * N))
        if resample.any():
            rows_idx = np.flatnonzero(resample)
            u0s, jitter = resample_draws(rows_idx)
            for j, (r, u0) in enumerate(zip(rows_idx.tolist(), u0s.tolist(), strict=True)):
                take = systematic_resample_indices(w[r], u0)
                X[r] = X[r][:, take]
                if jitter is not None:
                    X[r] += self._jitter_factor(cov[r]) @ jitter[j]
            log_w[rows_idx] = self._uniform_log_w
            w[rows_idx] = self._uniform_w
            if y0_ok is not None:
                y0_ok[rows_idx] = False
        return {
            "mean": mean, "cov": cov, "ess": ess,
            "degenerate_steps": degenerate.astype(np.int64), "resampling_steps": resample.astype(np.int64),
            "nonfinite_particles": n_bad,
        }
