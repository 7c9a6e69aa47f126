"""Batched estimators: one filter per copy of a vector env, over a leading env axis.

Each class here runs ``N`` independent copies of a single-env estimator of
:mod:`sdre_gym.estimators` in numpy operations over the copies: the same
equations, conventions, defaults, fallbacks and diagnostics, per copy::

    est = BatchedSDREKalmanFilter(model, num_envs=1024, **paper_tuning("pendulum"))
    est.reset(prior_mean, prior_cov)             # (n,) or (N, n); (n, n) or (N, n, n)
    mean = est.update(u, y)                      # u (N, m), y (N, p) -> (N, n)
    est.reset(prior_mean, prior_cov, mask=done)  # restart some copies only

Time line, noise parameters and missing measurements (a row of ``y`` with a
NaN) are those of :class:`~sdre_gym.estimators.base.Estimator`; ``update(u, y,
active=mask)`` advances only the copies in ``mask`` (the others keep their
estimate, counters and random stream untouched).

**Agreement with the single estimators** (tests/test_batched.py):

============  ===========================================================================
SDRE-KF, EKF  bit for bit with the single filter's plain-float fast path (2-state
              companion models: both paper systems): the columns go through exactly the
              same floating-point operations (:func:`~sdre_gym.riccati.companion_care_batch`,
              :func:`~sdre_gym.estimators._substeps.next_step_batch`, the model's column
              twins), including every adaptive sub-step and held-gain decision.
              (Where ``np.sin`` and ``math.sin`` differ, as with some SIMD builds of
              numpy, it is ~1e-15 instead.) Other models: a loop over single filters.
PF            bit for bit with :class:`~sdre_gym.estimators.ParticleFilter` with
              ``rng="per-env"`` (copy ``i``'s generator seeded as the single filter's):
              the single filter runs this same kernel on one copy. With ``rng="shared"``
              (one generator for all copies, faster) the copies match *in distribution*.
UKF           to ~1e-12 with filterpy's UKF (which the single filter wraps): the same
              Merwe sigma points and unscented transform in numpy, but numpy's and
              filterpy's reductions sum in different orders.
DEKF          a loop over single filters.
============  ===========================================================================

``diagnostics`` holds the single filter's counters as ``(N,)`` arrays, per copy
and since that copy's last reset; :meth:`BatchedEstimator.totals` sums them
over the copies and over every episode since construction.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np

from sdre_gym._validation import as_finite_array, check_covariance, check_positive
from sdre_gym.estimators._substeps import check_substep_options, continuous_noise, next_step_batch
from sdre_gym.estimators.base import Estimator
from sdre_gym.estimators.pf import ParticleFilter
from sdre_gym.estimators.ukf import sigma_point_parameters
from sdre_gym.models.base import SDCModel, batch_companion_functions, companion_constants, scalar_twin
from sdre_gym.riccati import RiccatiError, _companion_care_batch, _scalar, _value_range, companion_care_ranges

__all__ = [
    "BatchedEstimator",
    "BatchedSDREKalmanFilter",
    "BatchedExtendedKalmanFilter",
    "BatchedParticleFilter",
    "BatchedUnscentedKalmanFilter",
    "LoopedEstimator",
    "BATCHED_ESTIMATORS",
    "make_batched_estimator",
    "companion_observable_batch",
]

_RNG_LAYOUTS = ("shared", "per-env")


# ------------------------------------------------------------------------------------ base
class BatchedEstimator(ABC):
    """``N`` copies of an estimator over a leading env axis: ``reset(mean, cov)``, then ``update(u, y)``.

    :param model: the :class:`~sdre_gym.models.base.SDCModel` every copy filters with.
    :param num_envs: number of copies ``N`` (>= 1).
    :param nan_policy: ``"skip"`` (a row of ``y`` with a NaN is a missing
        measurement for that copy) or ``"raise"``.

    Subclasses keep the estimates as columns ``self._X (n, N)`` and implement
    :meth:`_reset`, :meth:`_update` and :meth:`_cov`.
    """

    #: registry name of the single estimator it batches, e.g. ``"sdre-kf"``
    name: ClassVar[str] = ""
    #: counters per copy (``diagnostics`` keys besides any float entries)
    counters: ClassVar[tuple[str, ...]] = ("steps", "missing_measurements")

    def __init__(self, model: SDCModel, num_envs: int, *, nan_policy: str = "skip") -> None:
        if not isinstance(model, SDCModel):
            raise ValueError(f"model must be an sdre_gym.models.SDCModel, got {type(model).__name__}")
        if isinstance(num_envs, bool) or int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be an integer in [1, inf), got {num_envs!r}")
        if nan_policy not in ("skip", "raise"):
            raise ValueError(f"nan_policy must be one of ('skip', 'raise'), got {nan_policy!r}")
        self.model = model
        self.num_envs = int(num_envs)
        self.nan_policy = nan_policy
        self.n_state, self.n_action, self.n_obs = model.n_state, model.n_action, model.n_obs
        self.dt = float(model.dt)
        self._X: np.ndarray | None = None
        self.diagnostics: dict[str, np.ndarray] = {k: np.zeros(self.num_envs, dtype=np.int64) for k in self.counters}
        self._lifetime = dict.fromkeys(self.counters, 0)

    # ------------------------------------------------------------------ public API
    def reset(self, mean: Any, cov: Any, seed: Any = None, mask: Any = None) -> np.ndarray:
        """Start copies from the prior ``N(mean, cov)``; clears their counters.

        :param mean: prior mean ``(n,)`` (every copy) or ``(N, n)``, finite.
        :param cov: prior covariance ``(n, n)`` or ``(N, n, n)``, symmetric PSD.
        :param seed: seeds the copies' random generators (only the particle filter
            draws): see :meth:`BatchedParticleFilter.reset`. ``None`` keeps them.
        :param mask: ``(N,)`` booleans: reset only these copies (``None``: all). Copies
            outside the mask keep their state; the first reset must cover all copies.
        :returns: the estimates after the reset, ``(N, n)``.
        :raises ValueError: on a wrong shape, NaN/inf, or a non-PSD ``cov``.
        """
        N, n = self.num_envs, self.n_state
        idx = self._mask_indices(mask, "mask")
        if self._X is None and idx is not None:
            raise ValueError("the first reset must reset every copy (mask=None)")
        k = N if idx is None else len(idx)
        mean = as_finite_array(mean, "mean")
        if mean.shape == (n,):
            means = np.broadcast_to(mean, (k, n))
        elif mean.shape == (N, n):
            means = mean if idx is None else mean[idx]
        else:
            raise ValueError(f"mean must have shape ({n},) or ({N}, {n}), got {mean.shape}")
        cov_arr = np.asarray(cov, dtype=np.float64) if not np.isscalar(cov) else cov
        if np.ndim(cov_arr) == 3:
            covs = as_finite_array(cov_arr, "cov")
            if covs.shape != (N, n, n):
                raise ValueError(f"cov must have shape ({n}, {n}) or ({N}, {n}, {n}), got {covs.shape}")
            covs = covs if idx is None else covs[idx]
            covs = np.stack([check_covariance(c, "cov", n) for c in covs]) if k else covs
        else:
            covs = np.broadcast_to(check_covariance(cov, "cov", n), (k, n, n))
        for key in self.counters:
            arr = self.diagnostics[key]
            self._lifetime[key] += int(arr.sum() if idx is None else arr[idx].sum())
            if idx is None:
                arr[:] = 0
            else:
                arr[idx] = 0
        if k:
            self._reset(idx, np.ascontiguousarray(means), covs, seed)
        return self.mean

    def update(self, u: Any, y: Any, active: Any = None) -> np.ndarray:
        """Advance the copies over one sample interval and condition each on its new measurement.

        :param u: actions ``(N, m)`` applied over the interval (``(N,)`` when ``m == 1``), finite.
        :param y: measurements ``(N, p)`` (``(N,)`` when ``p == 1``); a row with a NaN is a
            missing measurement for that copy (``nan_policy``); inf raises.
        :param active: ``(N,)`` booleans: update only these copies (``None``: all).
        :returns: the estimates ``(N, n)`` (a copy).
        :raises ValueError: on a wrong shape or non-finite input.
        :raises RuntimeError: before :meth:`reset`.
        :raises FloatingPointError: naming the copies whose estimate became NaN/inf.
        """
        if self._X is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) before update(u, y)")
        N, m, p = self.num_envs, self.n_action, self.n_obs
        u = self._as_batch(u, m, "u")
        y = self._as_batch(y, p, "y")
        if not math.isfinite(u.sum()) and not np.isfinite(u).all():
            raise ValueError("u must be finite (no NaN or inf)")
        missing = None
        if not math.isfinite(y.sum()):
            if np.isinf(y).any():
                raise ValueError("y must not be infinite")
            nan_rows = np.isnan(y).any(axis=1)
            if nan_rows.any():
                if self.nan_policy == "raise":
                    raise ValueError(f"y must be finite (nan_policy='raise'); NaN in copies {np.flatnonzero(nan_rows)}")
                missing = nan_rows
        idx = self._mask_indices(active, "active")
        steps = self.diagnostics["steps"]
        if idx is None:
            steps += 1
        else:
            steps[idx] += 1
        if missing is not None:
            counted = missing if idx is None else missing & _mask_of(idx, N)
            self.diagnostics["missing_measurements"] += counted
        if idx is None or len(idx):
            self._update(u, y, missing, idx)
        X = self._X
        if not math.isfinite(X.sum()):
            bad = ~np.isfinite(X).all(axis=0)
            raise FloatingPointError(
                f"{type(self).__name__} diverged in copies {np.flatnonzero(bad).tolist()[:10]}; "
                "reduce max_step / raise substeps, or check the noise parameters"
            )
        return self.mean

    @property
    def mean(self) -> np.ndarray:
        """Current estimates ``(N, n)`` (a copy; Fortran-ordered: the transpose of a contiguous
        ``(n, N)`` copy of the column layout, which costs a fraction of a strided copy)."""
        if self._X is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) first")
        return self._X.copy().T

    @property
    def cov(self) -> np.ndarray:
        """Current covariances ``(N, n, n)`` (a copy); each as the single filter defines it."""
        if self._X is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) first")
        return self._cov()

    def totals(self) -> dict[str, int]:
        """Every counter summed over the copies and over all episodes since construction."""
        return {k: self._lifetime[k] + int(self.diagnostics[k].sum()) for k in self.counters}

    # ---------------------------------------------------------------- to override
    @abstractmethod
    def _reset(self, idx: np.ndarray | None, mean: np.ndarray, cov: np.ndarray, seed: Any) -> None:
        """Reset copies ``idx`` (``None``: all) from validated ``mean (k, n)``, ``cov (k, n, n)``."""

    @abstractmethod
    def _update(self, u: np.ndarray, y: np.ndarray, missing: np.ndarray | None, idx: np.ndarray | None) -> None:
        """One interval for copies ``idx`` (``None``: all); ``missing (N,)`` marks rows without a measurement."""

    @abstractmethod
    def _cov(self) -> np.ndarray:
        """Covariances ``(N, n, n)``."""

    # ------------------------------------------------------------------- helpers
    def _mask_indices(self, mask: Any, name: str) -> np.ndarray | None:
        if mask is None:
            return None
        mask = np.asarray(mask)
        if mask.shape != (self.num_envs,) or mask.dtype != bool:
            raise ValueError(
                f"{name} must be a boolean array of shape ({self.num_envs},), got {mask.dtype} {mask.shape}"
            )
        if mask.all():
            return None
        return np.flatnonzero(mask)

    def _as_batch(self, a: Any, k: int, name: str) -> np.ndarray:
        N = self.num_envs
        if type(a) is not np.ndarray or a.dtype != np.float64:
            try:
                a = np.asarray(a, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name} must be a real array of shape ({N}, {k}), got {a!r}") from exc
        if a.shape == (N,) and k == 1:
            a = a.reshape(N, 1)
        if a.shape != (N, k):
            raise ValueError(f"{name} must have shape ({N}, {k}), got {a.shape}")
        return a

    def __repr__(self) -> str:
        return f"{type(self).__name__}(model={self.model!r}, num_envs={self.num_envs})"


def _mask_of(idx: np.ndarray, N: int) -> np.ndarray:
    mask = np.zeros(N, dtype=bool)
    mask[idx] = True
    return mask


def companion_observable_batch(a: np.ndarray, c: np.ndarray, g: np.ndarray, rtol: float) -> np.ndarray:
    """:func:`~sdre_gym.estimators.sdre_kf.companion_observable` elementwise: the same decisions, ``(k,)``."""
    ok = _observable_batch(a, c, g, rtol)
    return np.ones(np.shape(a), dtype=bool) if ok is None else ok


def _observable_batch(
    a: np.ndarray, c: np.ndarray, g: np.ndarray, rtol: float,
    a_range: tuple[float, float] | None = None, c_range: tuple[float, float] | None = None,
) -> np.ndarray | None:
    """:func:`companion_observable_batch`, ``None`` meaning "every entry is observable".

    First a sufficient test from the batch's ranges: ``||A||_2 <= ||A||_F``,
    ``||A||_F^2 = 1 + a^2 + c^2 <= 1 + max a^2 + max c^2`` and ``||A||_2 >= 1``, so
    ``min |g| > rtol (1 + 1e-6) max(1 + max a^2 + max c^2, max g^2)`` implies both rank
    conditions of the scalar test for every entry (the margin covers rounding). Only
    where it fails is the exact test evaluated, with the scalar's operations.

    :param a_range, c_range: ``(min, max)`` of ``a`` and ``c`` when the caller has them.
    """
    a_min, a_max = _value_range(a) if a_range is None else a_range
    c_min, c_max = _value_range(c) if c_range is None else c_range
    g_min, g_max = _value_range(g)
    if g_min > 0.0 or g_max < 0.0:  # one sign: min |g| from the range
        ag_min = min(abs(g_min), abs(g_max))
        f2_max = 1.0 + max(a_min * a_min, a_max * a_max) + max(c_min * c_min, c_max * c_max)
        if ag_min > (rtol * (1.0 + 1e-6)) * max(f2_max, g_min * g_min, g_max * g_max):
            return None
    f2 = 1.0 + a * a + c * c
    ag = np.abs(g)
    norm_a = np.sqrt(0.5 * (f2 + np.sqrt(np.maximum(f2 * f2 - 4.0 * a * a, 0.0))))
    s = np.maximum(norm_a, ag)
    return (ag / s > rtol) & (ag / (s * s) > rtol)


# --------------------------------------------------------------------- looped fallback
class LoopedEstimator(BatchedEstimator):
    """``N`` single estimators stepped in a Python loop: the batched interface for any estimator.

    Used for the discrete EKF and for models without the fast paths of the
    batched classes; results equal the single estimators' exactly (they *are*
    the single estimators). ``diagnostics`` gathers their integer counters.

    :param name: registry name of the single estimator (see :data:`sdre_gym.estimators.ESTIMATORS`).
    :param model: the SDC model. :param num_envs: ``N``.
    :param kwargs: the single estimator's keywords. A ``seed`` (the PF) seeds copy ``i``
        with ``SeedSequence(seed).spawn(N)[i]``.
    """

    def __init__(self, name: str, model: SDCModel, num_envs: int, **kwargs: Any) -> None:
        from sdre_gym.estimators import make_estimator

        seed = kwargs.pop("seed", None)
        nan_policy = kwargs.get("nan_policy", "skip")
        probe = make_estimator(name, model, **kwargs)
        self.name = probe.name
        self.counters = tuple(k for k, v in probe.diagnostics.items() if isinstance(v, int | bool | np.integer))
        super().__init__(model, num_envs, nan_policy=nan_policy)
        seeds = np.random.SeedSequence(seed).spawn(self.num_envs) if seed is not None else [None] * self.num_envs
        self.estimators: list[Estimator] = []
        for i in range(self.num_envs):
            kw = dict(kwargs)
            if seeds[i] is not None and "seed" in _init_params(type(probe)):
                kw["seed"] = seeds[i]
            self.estimators.append(make_estimator(name, model, **kw))

    def _reset(self, idx: np.ndarray | None, mean: np.ndarray, cov: np.ndarray, seed: Any) -> None:
        rows = range(self.num_envs) if idx is None else idx.tolist()
        seeds = _per_copy_seeds(seed, self.num_envs)
        if self._X is None:
            self._X = np.zeros((self.n_state, self.num_envs))
        for j, i in enumerate(rows):
            est = self.estimators[i]
            self._X[:, i] = est.reset(mean[j], cov[j], seed=None if seeds is None else seeds[i])
            self._sync(i)

    def _update(self, u: np.ndarray, y: np.ndarray, missing: np.ndarray | None, idx: np.ndarray | None) -> None:
        rows = range(self.num_envs) if idx is None else idx.tolist()
        for i in rows:
            self._X[:, i] = self.estimators[i].update(u[i], y[i])
            self._sync(i)

    def _sync(self, i: int) -> None:
        d = self.estimators[i].diagnostics
        for k in self.counters:
            self.diagnostics[k][i] = int(d[k])

    def _cov(self) -> np.ndarray:
        return np.stack([est.cov for est in self.estimators])


def _init_params(cls: type) -> tuple[str, ...]:
    import inspect

    return tuple(inspect.signature(cls.__init__).parameters)


def _per_copy_seeds(seed: Any, N: int) -> list[Any] | None:
    """``None``, one seed per copy (a list of ``N``), or an int/SeedSequence spawned into ``N`` children."""
    if seed is None:
        return None
    if isinstance(seed, list | tuple):
        if len(seed) != N:
            raise ValueError(f"seed must be None, an int, a SeedSequence or a list of {N} seeds, got {len(seed)}")
        return list(seed)
    if isinstance(seed, np.random.Generator):
        raise ValueError("a single Generator cannot seed several copies; pass a list of N seeds or Generators")
    return list(np.random.SeedSequence(seed).spawn(N)) if not isinstance(seed, np.random.SeedSequence) \
        else list(seed.spawn(N))


# -------------------------------------------------------------------------------- SDRE-KF
class BatchedSDREKalmanFilter(BatchedEstimator):
    """``N`` SDRE Kalman filters (paper eqs. 14-16): :class:`~sdre_gym.estimators.SDREKalmanFilter` per copy.

    For 2-state companion models (both paper systems) every sub-step is one
    pass of numpy operations over the ``(N,)`` columns: the companion
    coefficients, the observability test (eq. 16), the closed-form filter ARE
    (eq. 15, lines 2-3; :func:`~sdre_gym.riccati.companion_care_batch`, a batched
    Riccati solve with a per-copy failure mask) and the Euler step of eq. (15),
    line 1. Adaptive sub-steps run per copy: a sub-step pass covers only the
    copies with time left in the interval. Where the ARE's coefficients other
    than ``a`` are numbers (the pendulum), the solve's tests and the sub-step
    rate bound ``rho`` are settled from the range of ``a`` over the batch
    (:func:`~sdre_gym.riccati.companion_care_ranges`), without a pass over it. Where a copy's ARE fails or its pair
    is unobservable it holds its own last valid gain, exactly as the single
    filter (``held_gain_steps``, ``held_gain_substeps``, ``riccati_failures``,
    ``unobservable_substeps`` per copy; ``reset_gain_at_target`` 0/1 per copy).
    Other models: a :class:`LoopedEstimator` of single filters does the work.

    :param model: the SDC model. :param num_envs: ``N``.
    :param process_cov, meas_cov, substeps, max_step, max_substeps, observability_rtol, nan_policy:
        as :class:`~sdre_gym.estimators.SDREKalmanFilter`.
    """

    name = "sdre-kf"
    counters = ("steps", "missing_measurements", "substeps", "held_gain_steps", "held_gain_substeps",
                "riccati_failures", "unobservable_substeps", "reset_gain_at_target")

    def __init__(
        self,
        model: SDCModel,
        num_envs: int,
        process_cov: Any = None,
        meas_cov: Any = None,
        *,
        substeps: int | None = None,
        max_step: float = 0.25,
        max_substeps: int = 1000,
        observability_rtol: float = 1e-9,
        nan_policy: str = "skip",
    ) -> None:
        super().__init__(model, num_envs, nan_policy=nan_policy)
        n, p = self.n_state, self.n_obs
        self.process_cov, self.meas_cov, self.meas_intensity = continuous_noise(model, process_cov, meas_cov)
        self.substeps, self.max_step, self.max_substeps = check_substep_options(substeps, max_step, max_substeps)
        self.observability_rtol = check_positive(observability_rtol, "observability_rtol")
        self._fast = bool(model.companion_form) and n == 2 and p == 1 and self.n_action == 1
        self._loop: LoopedEstimator | None = None
        if not self._fast:
            self._loop = LoopedEstimator(
                "sdre-kf", model, num_envs, process_cov=self.process_cov, meas_cov=self.meas_cov,
                substeps=substeps, max_step=max_step, max_substeps=max_substeps,
                observability_rtol=observability_rtol, nan_policy=nan_policy,
            )
            self.diagnostics = self._loop.diagnostics
            return
        # state-independent coefficients come as scalars (the same values: fewer array operations)
        self._coeffs, self._output = batch_companion_functions(model)
        self._g_one = companion_constants(model).get("g") == 1.0  # x * 1.0 is x: the products with g are skipped
        hcol = scalar_twin(model, "h_columns", "h")
        self._hcol = hcol
        W = self.process_cov
        self._w = (float(W[0, 0]), float(W[0, 1]), float(W[1, 1]))
        self._r = float(self.meas_intensity[0, 0])
        self._inv_r = 1.0 / self._r
        self._dt0 = np.array(self.dt)
        self._xt0, self._xt1 = float(model.x_target[0]), float(model.x_target[1])
        self._G: np.ndarray | None = None  # last valid gains (5, N): l1, l2, s11, s12, s22

    # ------------------------------------------------------------------ pure steps
    def _h(self, X: np.ndarray) -> np.ndarray:
        """``h`` of states given as columns ``X (2, k)``, ``(k,)``."""
        if self._hcol is not None:
            return self._hcol(X[0], X[1])
        return np.asarray(self.model.h(X.T))[:, 0]

    def _gains(self, X: np.ndarray, bound_rate: bool = False) -> tuple[Any, ...]:
        """Companion coefficients and the filter gain at columns ``X (2, k)``: paper eqs. (15)-(16).

        :func:`~sdre_gym.estimators.sdre_kf.companion_filter_gain` elementwise.
        :returns: ``(a, c, b, g, G, observable, ok, rho_peak)``; ``G`` is the tuple ``(l1, l2, s11,
            s12, s22)`` of ``(k,)`` arrays, meaningful where the pair is observable (eq. 16:
            ``observable``) and the ARE solved (``ok``); each mask is ``None`` when it holds for
            every copy. ``rho_peak`` bounds the sub-step rate ``rho`` (see :meth:`_rho`) of every
            copy, or is ``None`` when no bound comes from the batch's ranges alone or ``bound_rate``
            is false (the caller has no use for it).
        """
        Xv = X.T
        a, c, b = self._coeffs(Xv)
        g = self._output(Xv)
        a_range, c_range = _value_range(a), _value_range(c)
        observable = _observable_batch(a, c, g, self.observability_rtol, a_range, c_range)
        w11, w12, w22 = self._w
        r = self._r
        if w12 == 0.0:  # the same values: the w12 terms are exact zeros
            h11 = c * c * w11 + w22
            h12 = -(c * w11)
        else:
            h11 = c * c * w11 - 2.0 * c * w12 + w22
            h12 = w12 - c * w11
        s = g * g / r
        _, p2, p3, ok, d = _companion_care_batch(a, c, s, h11, h12, w11, a_range, c_range, need_p1=False)
        s12 = p2 + c * p3
        s22 = (d + c * c) * p3 + c * p2 - h12  # p1 + 2 c p2 + c^2 p3, p1 = d p3 - c p2 - h12
        gr = self._inv_r if self._g_one else g * self._inv_r  # x * (1.0 * (1 / r)) is x * (1 / r)
        G = (p3 * gr, s12 * gr, p3, s12, s22)
        rho_peak = None
        fs, fg, f11, f12 = _scalar(s), _scalar(g), _scalar(h11), _scalar(h12)
        if bound_rate and observable is None and ok is None and None not in (fs, fg, f11, f12) \
                and c_range[0] == c_range[1]:
            # interval bounds: p2, p3 from the ends of the range of a (c is one number), then
            # l1 = g p3 / r, l2 = g (p2 + c p3) / r and rho = max(1 + |l1|, |a - l2| + |c|), or
            # max(1, |a| + |c|) without a measurement
            ranges = companion_care_ranges(a_range, c_range, fs, f11, f12, w11)
            if ranges is not None:
                (p2_lo, p2_hi), (p3_lo, p3_hi) = ranges
                cf = c_range[0]
                cp = sorted((cf * p3_lo, cf * p3_hi))
                l2 = sorted((fg * (p2_lo + cp[0]) / r, fg * (p2_hi + cp[1]) / r))
                l1_abs = abs(fg) * p3_hi / r
                a_l2 = max(abs(a_range[1] - l2[0]), abs(a_range[0] - l2[1]))
                ma = max(-a_range[0], a_range[1])  # max(1, |a| + |c|): a copy without a measurement
                rho_peak = max(1.0 + l1_abs, a_l2 + abs(cf), ma + abs(cf)) * (1.0 + 1e-9)
        return a, c, b, g, G, observable, ok, rho_peak

    def _rho(self, a: Any, c: Any, g: Any, G: tuple[Any, ...], miss: np.ndarray | None) -> np.ndarray:
        """The sub-step rate bound of eq. (15), line 1, per copy: ``max(1 + |l1 g|, |a - l2 g| + |c|)``
        (``max(1, |a| + |c|)`` where the measurement is missing), 1/s."""
        l1, l2 = G[0], G[1]
        if self._g_one:
            rho = np.maximum(1.0 + np.abs(l1), np.abs(a - l2) + np.abs(c))
        else:
            rho = np.maximum(1.0 + np.abs(l1 * g), np.abs(a - l2 * g) + np.abs(c))
        if miss is not None and miss.any():
            rho = np.where(~miss, rho, np.maximum(1.0, np.abs(a) + np.abs(c)))
        return rho

    @staticmethod
    def _valid(observable: np.ndarray | None, ok: np.ndarray | None, k: int) -> np.ndarray:
        obs = np.ones(k, dtype=bool) if observable is None else observable
        return obs if ok is None else obs & ok

    def _reset(self, idx: np.ndarray | None, mean: np.ndarray, cov: np.ndarray, seed: Any) -> None:
        if self._loop is not None:
            self._loop._reset(idx, mean, cov, seed)
            self._X = self._loop._X
            return
        N = self.num_envs
        if self._X is None:
            self._X = np.zeros((2, N))
            self._G = np.zeros((5, N))
        Xm = np.ascontiguousarray(mean.T)
        k = Xm.shape[1]
        G, observable, ok = self._gains(Xm)[4:7]
        valid = self._valid(observable, ok, k)
        gains = np.array(G)
        at_target = np.zeros(k, dtype=bool)
        if not valid.all():
            bad = ~valid
            Xt = np.array([[self._xt0], [self._xt1]])
            Gt, obs_t, ok_t = self._gains(Xt)[4:7]
            if not self._valid(obs_t, ok_t, 1)[0]:
                raise RiccatiError(
                    "BatchedSDREKalmanFilter: the filter ARE has no stabilising solution, or (A, C) is not "
                    f"observable, both at the prior mean of copies {np.flatnonzero(bad).tolist()[:10]} and at the "
                    f"target; the filter has no gain to start from"
                )
            gains[:, bad] = np.array(Gt)
            at_target = bad
        self._own_gains()
        sel = slice(None) if idx is None else idx
        self._X[:, sel] = Xm
        self._G[:, sel] = gains
        self.diagnostics["reset_gain_at_target"][sel] = at_target

    def _own_gains(self) -> None:
        """Make ``self._G`` a writable ``(5, N)`` array (an update may have left a tuple of fresh rows)."""
        if isinstance(self._G, tuple):
            self._G = np.array(self._G)

    def _update(self, u: np.ndarray, y: np.ndarray, missing: np.ndarray | None, idx: np.ndarray | None) -> None:
        if self._loop is not None:
            self._loop._update(u, y, missing, idx)
            return
        dt, diag = self.dt, self.diagnostics
        X = self._X
        u0, y0 = u[:, 0], y[:, 0]
        xt0, xt1 = self._xt0, self._xt1
        fixed = self.substeps
        full_rho = 0.999 * self.max_step / dt  # below it every copy takes the whole interval in one sub-step
        cur = idx  # the copies with time left in the interval (None: all)
        t_left: Any = dt  # a float while every copy in `cur` has the same time left
        held = None
        while True:
            Xc = X if cur is None else X[:, cur]
            # the rate bound decides a first, adaptive sub-step of every copy; nothing else reads it
            a, c, b, g, G, observable, ok, rho_peak = self._gains(Xc, bound_rate=cur is None and not fixed)
            if observable is not None or ok is not None:
                k = Xc.shape[1]
                valid = self._valid(observable, ok, k)
                if not valid.all():  # those copies hold their last valid gain (and count why)
                    self._own_gains()
                    Gold = self._G if cur is None else self._G[:, cur]
                    G = tuple(np.where(valid, Gn, Go) for Gn, Go in zip(G, Gold, strict=True))
                    sel = slice(None) if cur is None else cur
                    if held is None:
                        held = np.zeros(self.num_envs, dtype=np.int64)
                    obs = np.ones(k, dtype=bool) if observable is None else observable
                    held[sel] += ~valid
                    diag["unobservable_substeps"][sel] += ~obs
                    diag["riccati_failures"][sel] += obs & ~valid
            if cur is None:
                self._G = G  # the fresh rows become the held gains (no copy)
            else:
                self._own_gains()
                for row, Gn in zip(self._G, G, strict=True):
                    row[cur] = Gn
            l1, l2 = G[0], G[1]
            x0, x1 = Xc[0], Xc[1]
            e0 = x0 - xt0
            e1 = x1 - xt1 if xt1 != 0.0 else x1  # x - 0.0 is x
            innov = (y0 if cur is None else y0[cur]) - self._h(Xc)
            # eq. (15), line 1: A row 0 = [0, 1], B row 0 = 0
            d1 = a * e0 + c * e1 + b * (u0 if cur is None else u0[cur])
            miss = None if missing is None else (missing if cur is None else missing[cur])
            if miss is None or not miss.any():
                d0 = e1 + l1 * innov
                d1 = d1 + l2 * innov
            else:  # predict only where the measurement is missing
                seen = ~miss
                d0 = np.where(seen, e1 + l1 * innov, e1)
                d1 = np.where(seen, d1 + l2 * innov, d1)
            if fixed:
                h: Any = dt / fixed
            elif cur is None and rho_peak is not None and rho_peak < full_rho:
                h = t_left  # every copy's rho is below full_rho: what next_step_batch returns, without a pass
            else:
                rho = self._rho(a, c, g, G, miss)
                if cur is None and rho.max() < full_rho:
                    h = t_left  # what next_step_batch returns for every copy here, without its passes
                else:
                    h = next_step_batch(t_left, dt, rho, self.max_step, self.max_substeps)
            if cur is None:
                hs = self._dt0 if h is t_left and t_left is dt else h  # 0-d dt: no per-call conversion
                X[0] += hs * d0  # x0, x1 are these rows; nothing reads them below
                X[1] += hs * d1
                diag["substeps"] += 1
            else:
                X[0, cur] = x0 + h * d0
                X[1, cur] = x1 + h * d1
                diag["substeps"][cur] += 1
            if fixed:  # every copy takes the same steps: the single filter's scalar arithmetic
                t_left = t_left - h if h < t_left else 0.0
                if t_left > 0.0:
                    continue
                break
            if h is t_left:  # every copy finished its interval in this sub-step
                break
            t_new = np.where(h < t_left, t_left - h, 0.0)
            more = t_new > 0.0
            if not more.any():
                break
            cur = (np.arange(self.num_envs) if cur is None else cur)[more]
            t_left = t_new[more]
        if held is not None:
            diag["held_gain_substeps"] += held
            diag["held_gain_steps"] += held > 0

    def _cov(self) -> np.ndarray:
        if self._loop is not None:
            return self._loop._cov()
        G = self._G  # (N, 2, 2) as a transposed view of one contiguous (4, N) copy: no strided writes
        return np.array((G[2], G[3], G[3], G[4])).T.reshape(self.num_envs, 2, 2)

    @property
    def gain(self) -> np.ndarray:
        """The gains ``L (N, n, p)`` in use (each copy's last valid one), a copy."""
        if self._X is None:
            raise RuntimeError("call reset(mean, cov) first")
        if self._loop is not None:
            return np.stack([e.gain for e in self._loop.estimators])
        return np.stack((self._G[0], self._G[1]), axis=1).reshape(self.num_envs, 2, 1)


# ------------------------------------------------------------------------------------ EKF
class BatchedExtendedKalmanFilter(BatchedEstimator):
    """``N`` continuous-time EKFs (paper eqs. 7-11): :class:`~sdre_gym.estimators.ExtendedKalmanFilter` per copy.

    For 2-state, 1-output models the estimate and the covariance ``P`` of every
    copy live as ``(N,)`` columns and each Euler sub-step of eq. (10) is one pass
    of numpy operations over them (the Jacobians from the model's batched
    ``jac_x``/``jac_h``), in the single filter's float operation order; adaptive
    sub-steps run per copy (with ``P0 = I`` the first interval takes ~20). Other
    models: a :class:`LoopedEstimator` of single filters.

    :param model: the SDC model. :param num_envs: ``N``.
    :param process_cov, meas_cov, substeps, max_step, max_substeps, nan_policy:
        as :class:`~sdre_gym.estimators.ExtendedKalmanFilter`.
    """

    name = "ekf"
    counters = ("steps", "missing_measurements", "substeps")

    def __init__(
        self,
        model: SDCModel,
        num_envs: int,
        process_cov: Any = None,
        meas_cov: Any = None,
        *,
        substeps: int | None = None,
        max_step: float = 0.25,
        max_substeps: int = 1000,
        nan_policy: str = "skip",
    ) -> None:
        super().__init__(model, num_envs, nan_policy=nan_policy)
        n, p = self.n_state, self.n_obs
        self.process_cov, self.meas_cov, self.meas_intensity = continuous_noise(model, process_cov, meas_cov)
        self.substeps, self.max_step, self.max_substeps = check_substep_options(substeps, max_step, max_substeps)
        self._fast = n == 2 and p == 1
        self._loop: LoopedEstimator | None = None
        if not self._fast:
            self._loop = LoopedEstimator(
                "ekf", model, num_envs, process_cov=self.process_cov, meas_cov=self.meas_cov,
                substeps=substeps, max_step=max_step, max_substeps=max_substeps, nan_policy=nan_policy,
            )
            self.diagnostics = self._loop.diagnostics
            return
        W = self.process_cov
        self._w = (float(W[0, 0]), float(W[0, 1]), float(W[1, 1]))
        self._r = float(self.meas_intensity[0, 0])
        self._fcol = scalar_twin(model, "f_columns", "f") if self.n_action == 1 else None
        self._hcol = scalar_twin(model, "h_columns", "h")
        self._P3: np.ndarray | None = None  # (3, N): p11, p12, p22

    def _reset(self, idx: np.ndarray | None, mean: np.ndarray, cov: np.ndarray, seed: Any) -> None:
        if self._loop is not None:
            self._loop._reset(idx, mean, cov, seed)
            self._X = self._loop._X
            return
        if self._X is None:
            self._X = np.zeros((2, self.num_envs))
            self._P3 = np.zeros((3, self.num_envs))
        sel = slice(None) if idx is None else idx
        self._X[:, sel] = mean.T
        self._P3[0, sel] = cov[:, 0, 0]
        self._P3[1, sel] = cov[:, 0, 1]
        self._P3[2, sel] = cov[:, 1, 1]

    def _update(self, u: np.ndarray, y: np.ndarray, missing: np.ndarray | None, idx: np.ndarray | None) -> None:
        if self._loop is not None:
            self._loop._update(u, y, missing, idx)
            return
        # eq. (10) for n = 2, p = 1 on columns; the operations of ExtendedKalmanFilter._update_fast
        model, dt, diag = self.model, self.dt, self.diagnostics
        X, P3 = self._X, self._P3
        w11, w12, w22 = self._w
        r = self._r
        y0 = y[:, 0]
        fixed = self.substeps
        cur = idx
        t_left: Any = dt
        while True:
            Xc = X if cur is None else X[:, cur]
            Pc = P3 if cur is None else P3[:, cur]
            uc = u if cur is None else u[cur]
            Xv = Xc.T
            A = model.jac_x(Xv, uc)
            a11, a12, a21, a22 = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
            if self._fcol is not None:
                f0, f1 = self._fcol(Xc[0], Xc[1], uc[:, 0])
            else:
                F = model.f(Xv, uc)
                f0, f1 = F[:, 0], F[:, 1]
            p11, p12, p22 = Pc[0], Pc[1], Pc[2]
            ap11 = a11 * p11 + a12 * p12  # A P, and P A' = (A P)'
            ap12 = a11 * p12 + a12 * p22
            ap21 = a21 * p11 + a22 * p12
            ap22 = a21 * p12 + a22 * p22
            Cm = model.jac_h(Xv)
            c1, c2 = Cm[:, 0, 0], Cm[:, 0, 1]
            v1 = p11 * c1 + p12 * c2  # P C'
            v2 = p12 * c1 + p22 * c2
            k1, k2 = v1 / r, v2 / r  # eq. (10), line 2
            hx = self._hcol(Xc[0], Xc[1]) if self._hcol is not None else np.asarray(model.h(Xv))[:, 0]
            innov = (y0 if cur is None else y0[cur]) - hx
            d0, d1 = f0 + k1 * innov, f1 + k2 * innov  # eq. (10), line 1
            pd11 = 2.0 * ap11 - v1 * k1 + w11  # eq. (10), line 3 (K R_c K' = v v' / r)
            pd12 = ap12 + ap21 - v1 * k2 + w12
            pd22 = 2.0 * ap22 - v2 * k2 + w22
            rho = 2.0 * np.maximum(np.abs(a11 - k1 * c1) + np.abs(a12 - k1 * c2),
                                   np.abs(a21 - k2 * c1) + np.abs(a22 - k2 * c2))
            miss = None if missing is None else (missing if cur is None else missing[cur])
            if miss is not None and miss.any():  # predict only where the measurement is missing
                seen = ~miss
                d0, d1 = np.where(seen, d0, f0), np.where(seen, d1, f1)
                pd11 = np.where(seen, pd11, 2.0 * ap11 + w11)
                pd12 = np.where(seen, pd12, ap12 + ap21 + w12)
                pd22 = np.where(seen, pd22, 2.0 * ap22 + w22)
                rho = np.where(seen, rho, 2.0 * np.maximum(np.abs(a11) + np.abs(a12), np.abs(a21) + np.abs(a22)))
            h = dt / fixed if fixed else next_step_batch(t_left, dt, rho, self.max_step, self.max_substeps)
            new_x = (Xc[0] + h * d0, Xc[1] + h * d1)
            new_p = (p11 + h * pd11, p12 + h * pd12, p22 + h * pd22)
            if cur is None:
                X[0], X[1] = new_x
                P3[0], P3[1], P3[2] = new_p
                diag["substeps"] += 1
            else:
                X[0, cur], X[1, cur] = new_x
                P3[0, cur], P3[1, cur], P3[2, cur] = new_p
                diag["substeps"][cur] += 1
            if fixed:
                t_left = t_left - h if h < t_left else 0.0
                if t_left > 0.0:
                    continue
                break
            if h is t_left:
                break
            t_new = np.where(h < t_left, t_left - h, 0.0)
            more = t_new > 0.0
            if not more.any():
                break
            cur = (np.arange(self.num_envs) if cur is None else cur)[more]
            t_left = t_new[more]

    def _cov(self) -> np.ndarray:
        if self._loop is not None:
            return self._loop._cov()
        P3 = self._P3
        return np.stack((P3[0], P3[1], P3[1], P3[2]), axis=-1).reshape(self.num_envs, 2, 2)


# ------------------------------------------------------------------------------------- PF
class BatchedParticleFilter(BatchedEstimator):
    """``N`` bootstrap particle filters (paper Sec. III-B) over an ``(N, n, particles)`` array.

    The step is :meth:`ParticleFilter._step_batch <sdre_gym.estimators.ParticleFilter>`,
    the kernel whose one-copy specialisation is the single filter's update: the
    prediction with the filter's ``integrator`` (on contiguous particle columns where
    the model has ``f_columns``), log-space weights, the degenerate-step and
    dead-particle rules, the weighted moments and systematic resampling, all
    per copy.

    **Random numbers.** ``rng="per-env"`` (default): copy ``i`` owns a
    generator and draws from it exactly what a single filter draws (the prior
    particles at reset, then per step its process noise and, when it
    resamples, one uniform), so with the same seeds each copy equals the
    single filter bit for bit. ``rng="shared"``: one generator draws all
    copies' numbers in one call per step (faster for many copies); the copies
    are then independent filters matching the single one *in distribution*.

    :param model: the SDC model. :param num_envs: ``N``.
    :param n_particles, process_cov, meas_cov, resample_threshold, process_inflation,
        min_log_likelihood, integrator, regularization, nan_policy: as
        :class:`~sdre_gym.estimators.ParticleFilter`.
    :param seed: ``"per-env"``: an int or SeedSequence spawned into ``N`` children, or a
        list of ``N`` seeds; ``"shared"``: the one generator's seed.
    :param rng: ``"per-env"`` or ``"shared"``.
    """

    name = "pf"
    counters = ("steps", "missing_measurements", "degenerate_steps", "resampling_steps", "nonfinite_particles")

    def __init__(
        self,
        model: SDCModel,
        num_envs: int,
        n_particles: int = 500,
        process_cov: Any = None,
        meas_cov: Any = None,
        resample_threshold: float = 0.5,
        seed: Any = None,
        *,
        rng: str = "per-env",
        process_inflation: float = 1.0,
        min_log_likelihood: float = -500.0,
        integrator: str | None = None,
        regularization: float = 1.0,
        nan_policy: str = "skip",
    ) -> None:
        super().__init__(model, num_envs, nan_policy=nan_policy)
        if rng not in _RNG_LAYOUTS:
            raise ValueError(f"rng must be one of {_RNG_LAYOUTS}, got {rng!r}")
        #: the single filter whose parameters, validation and step kernel every copy shares
        self.template = ParticleFilter(
            model, n_particles, process_cov, meas_cov, resample_threshold, None,
            process_inflation=process_inflation, min_log_likelihood=min_log_likelihood, integrator=integrator,
            regularization=regularization, nan_policy=nan_policy,
        )
        t = self.template
        self.n_particles, self.process_cov, self.meas_cov = t.n_particles, t.process_cov, t.meas_cov
        self.resample_threshold, self.min_log_likelihood = t.resample_threshold, t.min_log_likelihood
        self.integrator, self.regularization = t.integrator, t.regularization
        self.rng_layout = rng
        self._gens: list[np.random.Generator] | None = None
        self._rng: np.random.Generator | None = None
        self._seed_generators(seed)
        self.diagnostics["ess"] = np.full(self.num_envs, float(self.n_particles))
        self._particles: np.ndarray | None = None  # (N, n, P)
        self._log_w: np.ndarray | None = None  # (N, P)
        self._w: np.ndarray | None = None  # (N, P)
        self._covs: np.ndarray | None = None  # (N, n, n)
        self._y0: np.ndarray | None = None  # (N, P): Heun's predictor row, with the linear-feature propagation
        self._y0_ok: np.ndarray | None = None  # (N,): it is current (not after a reset or resampling)

    def _seed_generators(self, seed: Any, idx: np.ndarray | None = None) -> None:
        N = self.num_envs
        if self.rng_layout == "shared":
            if isinstance(seed, list | tuple):
                raise ValueError("rng='shared' takes one seed (an int, SeedSequence or Generator), not a list")
            self._rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
            return
        if seed is None and self._gens is not None:
            return
        seeds = _per_copy_seeds(seed, N) if seed is not None else [None] * N
        gens = [s if isinstance(s, np.random.Generator) else np.random.default_rng(s) for s in seeds]
        if self._gens is None or idx is None:
            self._gens = gens
        else:
            for i in idx.tolist():
                self._gens[i] = gens[i]

    @property
    def particles(self) -> np.ndarray:
        """Particles ``(N, particles, n)`` (a copy; after the last resampling)."""
        if self._particles is None:
            raise RuntimeError("call reset(mean, cov) first")
        return self._particles.transpose(0, 2, 1).copy()

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights ``(N, particles)`` (a copy)."""
        if self._w is None:
            raise RuntimeError("call reset(mean, cov) first")
        return self._w.copy()

    def _reset(self, idx: np.ndarray | None, mean: np.ndarray, cov: np.ndarray, seed: Any) -> None:
        """Draw each reset copy's prior particles (``seed``: as the constructor's; per-env: a list of ``N``
        seeds reseeds the reset copies from their entries, an int/SeedSequence spawns ``N`` children)."""
        t, N, n, P = self.template, self.num_envs, self.n_state, self.n_particles
        if seed is not None:
            self._seed_generators(seed, idx)
        if self._particles is None:
            self._particles = np.zeros((N, n, P))
            self._log_w = np.tile(t._uniform_log_w, (N, 1))
            self._w = np.tile(t._uniform_w, (N, 1))
            self._covs = np.zeros((N, n, n))
            self._X = np.zeros((n, N))
            self._y0 = np.zeros((N, P))
            self._y0_ok = np.zeros(N, dtype=bool)
        rows = np.arange(N) if idx is None else idx
        for j, i in enumerate(rows.tolist()):
            gen = self._gens[i] if self._gens is not None else self._rng
            self._particles[i] = t._initial_particles(gen, mean[j], cov[j])
        self._log_w[rows] = t._uniform_log_w
        self._w[rows] = t._uniform_w
        self._y0_ok[rows] = False
        m, C, _ = t._moments(self._particles[rows], self._w[rows])
        self._X[:, rows] = m.T
        self._covs[rows] = C
        self.diagnostics["ess"][rows] = float(P)

    def _update(self, u: np.ndarray, y: np.ndarray, missing: np.ndarray | None, idx: np.ndarray | None) -> None:
        t, N, n, P = self.template, self.num_envs, self.n_state, self.n_particles
        jitter = t._bandwidth > 0.0
        rows = idx
        k = N if rows is None else len(rows)
        if self._gens is not None:
            Z = np.empty((k, n, P))
            gens = self._gens if rows is None else [self._gens[i] for i in rows.tolist()]
            for g, z in zip(gens, Z, strict=True):
                g.standard_normal(out=z)

            def resample_draws(r: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
                u0 = np.empty(len(r))
                J = np.empty((len(r), n, P)) if jitter else None
                for j, i in enumerate(r.tolist()):  # per copy: the uniform, then the jitter
                    u0[j] = gens[i].random()
                    if J is not None:
                        gens[i].standard_normal(out=J[j])
                return u0, J
        else:
            rng = self._rng
            Z = rng.standard_normal((k, n, P))

            def resample_draws(r: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
                u0 = rng.random(len(r))
                return u0, (rng.standard_normal((len(r), n, P)) if jitter else None)

        has_y = np.ones(k, dtype=bool) if missing is None else ~(missing if rows is None else missing[rows])
        yk = y if rows is None else y[rows]
        if missing is not None:
            yk = np.where(has_y[:, None], yk, 0.0)
        # particles that overflow in the flow are handled (weight 0, counted): no warnings for them
        with np.errstate(over="ignore", invalid="ignore"):
            if rows is None:
                out = t._step_batch(self._particles, self._log_w, self._w, u, yk, has_y, Z, resample_draws,
                                    self._y0, self._y0_ok)
                sel: Any = slice(None)
            else:
                Xs, lw, w = self._particles[rows], self._log_w[rows], self._w[rows]
                Y0, ok = self._y0[rows], self._y0_ok[rows]
                out = t._step_batch(Xs, lw, w, u[rows], yk, has_y, Z, resample_draws, Y0, ok)
                self._particles[rows], self._log_w[rows], self._w[rows] = Xs, lw, w
                self._y0[rows], self._y0_ok[rows] = Y0, ok
                sel = rows
        self._X[:, sel] = out["mean"].T
        self._covs[sel] = out["cov"]
        diag = self.diagnostics
        for key in ("degenerate_steps", "resampling_steps", "nonfinite_particles"):
            diag[key][sel] += out[key]
        diag["ess"][sel] = out["ess"]

    def _cov(self) -> np.ndarray:
        return self._covs.copy()


# ------------------------------------------------------------------------------------ UKF
class BatchedUnscentedKalmanFilter(BatchedEstimator):
    """``N`` unscented Kalman filters: :class:`~sdre_gym.estimators.UnscentedKalmanFilter` per copy, in numpy.

    The single filter wraps filterpy's ``UnscentedKalmanFilter`` with
    ``MerweScaledSigmaPoints``; this class re-implements exactly that algorithm
    over a leading copy axis (no filterpy: it loops over sigma points in
    Python): Merwe sigma points ``x, x + U_k, x - U_k`` with ``U' U = (lambda +
    n) P`` (Cholesky; a covariance that lost definiteness by rounding is
    repaired by clipping its eigenvalues and counted in ``cov_repairs``), the
    unscented transform through the model's RK4 flow plus ``Sigma_w dt^2``,
    sigma points *regenerated* from the predicted mean and covariance (as
    filterpy does), then the correction with ``S``, ``P_xz`` and ``K = P_xz
    S^{-1}``, and ``P`` symmetrised. Agreement with the single filter: ~1e-12
    (numpy's and filterpy's sums run in different orders), tested.

    :param model: the SDC model. :param num_envs: ``N``.
    :param process_cov, meas_cov, alpha, beta, kappa, nan_policy: as
        :class:`~sdre_gym.estimators.UnscentedKalmanFilter` (``vectorized`` is accepted and ignored).
    """

    name = "ukf"
    counters = ("steps", "missing_measurements", "cov_repairs")

    def __init__(
        self,
        model: SDCModel,
        num_envs: int,
        process_cov: Any = None,
        meas_cov: Any = None,
        *,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float | None = None,
        vectorized: bool = True,
        nan_policy: str = "skip",
    ) -> None:
        super().__init__(model, num_envs, nan_policy=nan_policy)
        del vectorized
        n, p = self.n_state, self.n_obs
        self.process_cov = Estimator._validated_noise(process_cov, model.process_cov, "process_cov", n, definite=False)
        self.meas_cov = Estimator._validated_noise(meas_cov, model.meas_cov, "meas_cov", p, definite=True)
        alpha, beta, kappa = sigma_point_parameters(alpha, beta, kappa, n)
        self.alpha, self.beta, self.kappa = alpha, beta, kappa
        # MerweScaledSigmaPoints._compute_weights
        lam = alpha**2 * (n + kappa) - n
        c = 0.5 / (n + lam)
        self._lam = lam
        self._Wm = np.full(2 * n + 1, c)
        self._Wc = np.full(2 * n + 1, c)
        self._Wc[0] = lam / (n + lam) + (1 - alpha**2 + beta)
        self._Wm[0] = lam / (n + lam)
        self._Qd = self.process_cov * self.dt**2
        fcol = scalar_twin(model, "f_columns", "f")
        self._fcol = fcol if (fcol is not None and n == 2 and self.n_action == 1
                              and type(model).flow is SDCModel.flow) else None
        self._Pm: np.ndarray | None = None  # (N, n, n)

    def _sqrt(self, M: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        """Upper factors ``U (k, n, n)`` with ``U' U = M`` for ``M (k, n, n)`` (the single filter's ``_sqrt``)."""
        try:
            return np.swapaxes(np.linalg.cholesky(M), -1, -2)
        except np.linalg.LinAlgError:
            pass
        out = np.empty_like(M)
        repairs = self.diagnostics["cov_repairs"]
        for j in range(M.shape[0]):
            try:
                out[j] = np.linalg.cholesky(M[j]).T
            except np.linalg.LinAlgError:
                repairs[j if rows is None else rows[j]] += 1
                Mj = 0.5 * (M[j] + M[j].T)
                w, V = np.linalg.eigh(Mj)
                floor = 1e-12 * max(float(w.max()), np.finfo(float).tiny)
                out[j] = (V * np.sqrt(np.clip(w, floor, None))).T
        return out

    def _sigma_points(self, x: np.ndarray, P: np.ndarray, rows: np.ndarray | None) -> np.ndarray:
        """Merwe sigma points ``(k, 2n + 1, n)`` of ``N(x (k, n), P (k, n, n))``."""
        n = self.n_state
        U = self._sqrt((self._lam + n) * P, rows)
        sig = np.empty((x.shape[0], 2 * n + 1, n))
        sig[:, 0] = x
        sig[:, 1:n + 1] = x[:, None, :] + U  # subtract(x, -U[k])
        sig[:, n + 1:] = x[:, None, :] - U
        return sig

    def _flow(self, sig: np.ndarray, u: np.ndarray) -> np.ndarray:
        if self._fcol is not None:
            k = self.model.substeps
            x0, x1 = SDCModel._rk4_columns(self._fcol, sig[:, :, 0], sig[:, :, 1], u[:, :1], self.dt / k, k)
            out = np.empty_like(sig)
            out[:, :, 0], out[:, :, 1] = x0, x1
            return out
        return self.model.flow(sig, u[:, None, :])

    def _ut(self, sig: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unscented transform: mean ``(k, d)`` and covariance ``(k, d, d)`` of sigma points ``(k, 2n + 1, d)``."""
        x = np.einsum("s,ksd->kd", self._Wm, sig)
        d = sig - x[:, None, :]
        P = np.einsum("ksi,s,ksj->kij", d, self._Wc, d) + noise
        return x, P

    def _reset(self, idx: np.ndarray | None, mean: np.ndarray, cov: np.ndarray, seed: Any) -> None:
        N, n = self.num_envs, self.n_state
        if self._X is None:
            self._X = np.zeros((n, N))
            self._Pm = np.zeros((N, n, n))
        sel = slice(None) if idx is None else idx
        self._X[:, sel] = mean.T
        self._Pm[sel] = cov

    def _update(self, u: np.ndarray, y: np.ndarray, missing: np.ndarray | None, idx: np.ndarray | None) -> None:
        rows = idx
        x = self._X.T if rows is None else self._X[:, rows].T
        P = self._Pm if rows is None else self._Pm[rows]
        uk = u if rows is None else u[rows]
        # predict
        sig_f = self._flow(self._sigma_points(x, P, rows), uk)
        x, P = self._ut(sig_f, self._Qd)
        sig_f = self._sigma_points(x, P, rows)  # filterpy: sigma points of the prior
        # correct
        seen = None if missing is None else ~(missing if rows is None else missing[rows])
        if seen is None or seen.any():
            yk = y if rows is None else y[rows]
            sig_h = np.asarray(self.model.h(sig_f))
            zp, S = self._ut(sig_h, self.meas_cov)
            SI = np.linalg.inv(S)
            dx = sig_f - x[:, None, :]
            dz = sig_h - zp[:, None, :]
            Pxz = np.einsum("ksi,s,ksj->kij", dx, self._Wc, dz)
            K = Pxz @ SI
            x_new = x + np.einsum("kij,kj->ki", K, yk - zp)
            P_new = P - K @ S @ np.swapaxes(K, -1, -2)
            if seen is None or seen.all():
                x, P = x_new, P_new
            else:
                x = np.where(seen[:, None], x_new, x)
                P = np.where(seen[:, None, None], P_new, P)
        P = 0.5 * (P + np.swapaxes(P, -1, -2))
        if rows is None:
            self._X[:] = x.T
            self._Pm[:] = P
        else:
            self._X[:, rows] = x.T
            self._Pm[rows] = P

    def _cov(self) -> np.ndarray:
        return self._Pm.copy()


# ------------------------------------------------------------------------------- registry
#: batched estimator classes by registry name (the discrete EKF: :class:`LoopedEstimator`)
BATCHED_ESTIMATORS: dict[str, type[BatchedEstimator]] = {
    "sdre-kf": BatchedSDREKalmanFilter,
    "ekf": BatchedExtendedKalmanFilter,
    "pf": BatchedParticleFilter,
    "ukf": BatchedUnscentedKalmanFilter,
}


def make_batched_estimator(name: str, model: SDCModel, num_envs: int, **kwargs: Any) -> BatchedEstimator:
    """Build a batched estimator by registry name (as :func:`sdre_gym.estimators.make_estimator`).

    :param name: ``"sdre-kf"``, ``"ekf"``, ``"pf"``, ``"ukf"`` or ``"dekf"`` (the last: a
        :class:`LoopedEstimator`); case-insensitive, ``_`` and ``-`` alike.
    :param model: the SDC model. :param num_envs: number of copies ``N``.
    :param kwargs: the estimator's keywords (those of the single estimator; the PF adds ``rng``).
    :raises ValueError: for an unknown name.
    """
    from sdre_gym.estimators import estimator_key

    key = estimator_key(name)
    cls = BATCHED_ESTIMATORS.get(key)
    if cls is None:
        return LoopedEstimator(key, model, num_envs, **kwargs)
    return cls(model, num_envs, **kwargs)
