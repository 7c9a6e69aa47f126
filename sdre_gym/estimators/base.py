"""The one interface every state estimator implements, for one env and for a batch.

``reset(mean, cov)`` sets the prior of ``x_0``; each ``update(u_k, y_{k+1})`` carries the estimate
from ``t_k`` to ``t_{k+1}`` under the held action ``u_k`` and conditions it on the measurement
``y_{k+1}`` taken at the end, so ``mean`` then estimates ``x_{k+1}`` given ``y_1 .. y_{k+1}``. A
prior mean ``(n,)`` gives one filter, ``(N, n)`` a batch of ``N`` independent copies (inputs and
outputs gain the leading axis); internally one env is a batch of one, and each filter's equations
exist once, in a kernel that loops over the batch (:mod:`sdre_gym.kernels`). A ``y`` (row) holding
NaN is a missing measurement under ``nan_policy="skip"`` (predict only, counted) and a
:class:`ValueError` under ``"raise"``; an infinite ``y`` always raises.
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

import numpy as np

from sdre_gym.kernels import all_finite, njit
from sdre_gym.models.base import SDCModel
from sdre_gym.validation import as_finite_array, check_covariance

__all__ = ["Estimator", "SeedLike", "scan_inputs", "MAX_SUBSTEPS", "continuous_noise", "discrete_noise"]

#: what ``reset(..., seed=...)`` accepts: an int, a SeedSequence, a Generator or None
SeedLike = int | np.random.SeedSequence | np.random.Generator | None

_NAN_POLICIES = ("skip", "raise")
_F64 = np.dtype(np.float64)
#: the largest accepted ``substeps`` of a continuous filter: beyond it a sub-step is far below any
#: time scale a model at a sample time of ``dt`` resolves, and an update would take seconds
MAX_SUBSTEPS = 10_000


# ------------------------------------------------------------------------ noise settings
def continuous_noise(model: SDCModel, process_cov: Any, meas_cov: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated noise settings ``(W, R, R_c = R dt)`` of a continuous-time filter (SDRE-KF, EKF) on ``model``.

    :param process_cov: intensity ``W (n, n)`` in (state units)^2 / s, symmetric PSD (a scalar or a
        vector: a diagonal); default ``model.process_cov * dt``, matched to the env's per-step ``dt w``.
    :param meas_cov: sampled-measurement covariance ``R (p, p)``, symmetric PD; default ``model.meas_cov``.
    :raises ValueError: naming the bad parameter (wrong shape, NaN/inf, not PSD/PD).
    """
    W = check_covariance(model.process_cov * model.dt if process_cov is None else process_cov,
                         "process_cov", model.n_state)
    R = check_covariance(model.meas_cov if meas_cov is None else meas_cov, "meas_cov", model.n_obs, definite=True)
    Rc = R * model.dt
    if not np.all(np.isfinite(Rc)) or np.linalg.eigvalsh(Rc).min() <= 0.0:
        raise ValueError(f"meas_cov * dt must be positive definite and finite, got {Rc.tolist()}")
    return W, R, Rc


def discrete_noise(model: SDCModel, process_cov: Any, meas_cov: Any, inflation: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Validated noise settings ``(Sigma_w, R)`` of a discrete-time filter (PF, UKF, discrete EKF) on ``model``.

    :param process_cov: ``Sigma_w (n, n)``, the covariance of the noise on the derivative ((state
        units / s)^2; per step ``Sigma_w dt^2``), symmetric PSD; default ``inflation * model.process_cov``.
    :param meas_cov: measurement covariance ``R (p, p)``, symmetric PD; default ``model.meas_cov``.
    :raises ValueError: naming the bad parameter (wrong shape, NaN/inf, not PSD/PD).
    """
    W = check_covariance(inflation * model.process_cov if process_cov is None else process_cov, "process_cov",
                         model.n_state)
    return W, check_covariance(model.meas_cov if meas_cov is None else meas_cov, "meas_cov", model.n_obs,
                               definite=True)


@njit
def scan_inputs(U: np.ndarray, Y: np.ndarray, miss: np.ndarray, active: np.ndarray, counts: np.ndarray,
                nan_ok: bool) -> int:  # pragma: no cover - compiled
    """Check one update's inputs in one pass: returns bit flags, 1 = a non-finite ``U`` entry,
    2 = an infinite ``Y`` entry, 4 = some row of ``Y`` holds NaN; ``miss (N,)`` marks those rows. Inputs
    accepted (no flag 1 or 2, and 4 only where ``nan_ok``), the copies ``active (N,)`` count the update in
    ``counts[:, 0]`` and a missing measurement in ``counts[:, 1]``."""
    code = 0
    for i in range(U.shape[0]):
        for j in range(U.shape[1]):
            if not math.isfinite(U[i, j]):
                code |= 1
        m = False
        for j in range(Y.shape[1]):
            v = Y[i, j]
            if math.isnan(v):
                m = True
            elif math.isinf(v):
                code |= 2
        miss[i] = m
        if m:
            code |= 4
    if code == 0 or (code == 4 and nan_ok):
        for i in range(U.shape[0]):
            if active[i]:
                counts[i, 0] += 1
                counts[i, 1] += miss[i]
    return code


class Estimator:
    """State estimator: ``reset(mean, cov)``, then ``update(u, y)`` once per sample interval.

    Subclasses implement :meth:`_reset` and :meth:`_update` on the batch arrays ``self._X (N, n)`` (and,
    where they keep one, ``self._P (N, n, n)``), and may extend :attr:`counters`.

    :param model: the :class:`~sdre_gym.models.base.SDCModel` the filter uses (dynamics, measurement,
        ``dt``, default noise levels).
    :param nan_policy: ``"skip"`` (a NaN measurement is a missing one: predict only, count it) or
        ``"raise"`` (``ValueError``).
    """

    #: registry name, e.g. ``"sdre-kf"``
    name: ClassVar[str] = ""
    #: ``"continuous"`` (Kalman-Bucy-type ODE filter) or ``"discrete"``
    time_model: ClassVar[str] = ""
    #: per-copy event counters (``diagnostics`` keys); the first two are kept by this base class
    counters: ClassVar[tuple[str, ...]] = ("steps", "missing_measurements")

    def __init__(self, model: SDCModel, *, nan_policy: str = "skip") -> None:
        if not isinstance(model, SDCModel):
            raise ValueError(f"model must be an sdre_gym.models.SDCModel, got {type(model).__name__}")
        if nan_policy not in _NAN_POLICIES:
            raise ValueError(f"nan_policy must be one of {_NAN_POLICIES}, got {nan_policy!r}")
        self.model = model
        self.nan_policy = nan_policy
        self.n_state, self.n_action, self.n_obs = model.n_state, model.n_action, model.n_obs
        self.dt = float(model.dt)
        self.batched = False
        self.num_envs = 1
        self._X: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._counts = np.zeros((1, len(self.counters)), dtype=np.int64)
        self._lifetime = np.zeros(len(self.counters), dtype=np.int64)
        self._all = np.ones(1, dtype=bool)
        self._miss = np.zeros(1, dtype=bool)
        #: the model's parameter vector as one row ``(1, k)``, shared by every copy
        self._params = np.ascontiguousarray(model.rows().params.reshape(1, -1))
        #: wall time in :meth:`update` since construction, in s, and the number of calls, both without the
        #: first call (which compiles the kernel in a fresh process; its time is :attr:`first_update_seconds`)
        self.update_seconds = 0.0
        self.update_calls = 0
        self.first_update_seconds: float | None = None

    # ------------------------------------------------------------------ kernels
    @property
    def rows(self) -> Any:
        """The model's row functions (:class:`~sdre_gym.kernels.ModelRows`)."""
        return self.model.rows()

    def _kernel(self) -> Any:
        """This filter's update kernel (built once per instance from :meth:`_build_kernel`)."""
        k = self.__dict__.get("_kernel_cache")
        if k is None:
            k = self.__dict__["_kernel_cache"] = self._build_kernel()
        return k

    def _build_kernel(self) -> Any:
        raise NotImplementedError

    def __getstate__(self) -> dict[str, Any]:  # compiled closures and typed lists (``*_cache``): rebuilt on demand
        return {k: v for k, v in self.__dict__.items() if not k.endswith("_cache")}

    # ----------------------------------------------------------------- public API
    def reset(self, mean: Any, cov: Any, seed: SeedLike = None, mask: Any = None) -> np.ndarray:
        """Start from the prior ``x_0 ~ N(mean, cov)``; clears the counters of the copies reset.

        :param mean: prior mean ``(n,)`` (one filter) or ``(N, n)`` (a batch of ``N``), finite.
        :param cov: prior covariance ``(n, n)`` (every copy) or ``(N, n, n)``, symmetric PSD (a scalar
            or a vector of variances means a diagonal matrix).
        :param seed: seeds the estimator's own generator (only the particle filter draws); ``None`` keeps it.
        :param mask: batches only: ``(N,)`` booleans, reset only these copies (``None``: all); needs an
            earlier reset of the same batch size.
        :returns: the estimate after the reset, ``(n,)`` or ``(N, n)``.
        :raises ValueError: on a wrong shape, NaN/inf, or a non-PSD ``cov``.
        """
        n = self.n_state
        mean = as_finite_array(mean, "mean")
        if mean.ndim not in (1, 2) or mean.shape[-1] != n or mean.size == 0:
            raise ValueError(f"mean must have shape ({n},) or (N, {n}), got {mean.shape}")
        batched, means = mean.ndim == 2, mean.reshape(-1, n)
        N = means.shape[0]
        if mask is not None:
            if not batched or self._X is None or self._X.shape[0] != N or not self.batched:
                raise ValueError("mask needs a batch (mean of shape (N, n)) reset before with the same N")
            m = np.asarray(mask)
            if m.shape != (N,) or m.dtype != bool:
                raise ValueError(f"mask must be a boolean array of shape ({N},), got {m.dtype} {m.shape}")
            idx = np.flatnonzero(m)
        else:
            idx = np.arange(N)
        cov_arr = np.asarray(cov, dtype=np.float64) if not np.isscalar(cov) else cov
        if batched and np.ndim(cov_arr) == 3:
            if np.shape(cov_arr) != (N, n, n):
                raise ValueError(f"cov must have shape ({n}, {n}) or ({N}, {n}, {n}), got {np.shape(cov_arr)}")
            covs = np.stack([check_covariance(c, "cov", n) for c in cov_arr[idx]]) if len(idx) else cov_arr[idx]
        else:
            covs = np.broadcast_to(check_covariance(cov, "cov", n), (len(idx), n, n))
        if mask is None:
            self.batched, self.num_envs = batched, N
            if self._counts.shape[0] != N:
                self._lifetime += self._counts.sum(axis=0)
                self._counts = np.zeros((N, len(self.counters)), dtype=np.int64)
                self._all = np.ones(N, dtype=bool)
                self._miss = np.zeros(N, dtype=bool)
            if self._X is None or self._X.shape != (N, n):
                self._X = np.empty((N, n))
        self._lifetime += self._counts[idx].sum(axis=0)
        self._counts[idx] = 0
        if len(idx):
            self._reset(idx, np.ascontiguousarray(means[idx]), np.ascontiguousarray(covs), seed)
        return self.mean

    def update(self, u: Any, y: Any, active: Any = None) -> np.ndarray:
        """Advance the estimate over one sample interval and condition on the new measurement.

        :param u: the action ``u_k`` applied over ``[t_k, t_{k+1}]`` (after any clipping): ``(m,)`` for one
            filter, ``(N, m)`` (or ``(N,)`` when ``m == 1``) for a batch; finite.
        :param y: the measurement ``y_{k+1}`` at ``t_{k+1}``: ``(p,)``, or ``(N, p)`` (``(N,)`` when
            ``p == 1``); NaN marks a missing measurement (``nan_policy``).
        :param active: batches only: ``(N,)`` booleans, update only these copies.
        :returns: the new mean ``(n,)`` or ``(N, n)`` (a copy).
        :raises ValueError: on a wrong shape or a non-finite ``u``, an infinite ``y``.
        :raises RuntimeError: when :meth:`reset` has not been called.
        :raises FloatingPointError: naming the filter when the estimate becomes NaN/inf.
        """
        if self._X is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) before update(u, y)")
        t0 = time.perf_counter()
        N = self.num_envs
        U = self._as_batch(u, self.n_action, "u")
        Y = self._as_batch(y, self.n_obs, "y")
        if active is None:
            act = self._all
        else:
            if not self.batched:
                raise ValueError("active is for batches (reset with a mean of shape (N, n))")
            act = np.asarray(active)
            if act.shape != (N,) or act.dtype != bool:
                raise ValueError(f"active must be a boolean array of shape ({N},), got {act.dtype} {act.shape}")
        counts, miss = self._counts, self._miss
        code = scan_inputs(U, Y, miss, act, counts, self.nan_policy != "raise")
        if code & 1:
            raise ValueError(f"u must be finite (no NaN or inf), got {u!r}")
        if code & 2:
            raise ValueError(f"y must not be infinite, got {y!r}")
        if code and self.nan_policy == "raise":
            raise ValueError(f"y must be finite (nan_policy='raise'), got {y!r}")
        self._update(U, Y, miss, act)
        X = self._X
        if not all_finite(X):
            bad = np.flatnonzero(~np.isfinite(X).all(axis=1)).tolist()
            where = f"copies {bad[:10]}" if self.batched else f"step {int(counts[0, 0])}"
            raise FloatingPointError(
                f"{type(self).__name__} diverged in {where}: the estimate is no longer finite; "
                "check the noise parameters and the prior"
            )
        out = self._view(X)
        if self.first_update_seconds is None:
            self.first_update_seconds = time.perf_counter() - t0
        else:
            self.update_seconds += time.perf_counter() - t0
            self.update_calls += 1
        return out

    @property
    def mean(self) -> np.ndarray:
        """Current state estimate ``(n,)`` or ``(N, n)`` (a copy)."""
        return self._view(self._X)

    @property
    def cov(self) -> np.ndarray:
        """Current estimate covariance ``(n, n)`` or ``(N, n, n)`` (a copy); see each filter."""
        return self._view(self._P)

    @property
    def diagnostics(self) -> dict[str, Any]:
        """Counters since the last reset: ints for one filter, ``(N,)`` arrays for a batch."""
        if self.batched:
            return {k: self._counts[:, j].copy() for j, k in enumerate(self.counters)}
        return {k: int(self._counts[0, j]) for j, k in enumerate(self.counters)}

    def totals(self) -> dict[str, int]:
        """Every counter summed over the copies and over all episodes since construction."""
        tot = self._lifetime + self._counts.sum(axis=0)
        return {k: int(tot[j]) for j, k in enumerate(self.counters)}

    # ---------------------------------------------------------------- to override
    def _reset(self, idx: np.ndarray, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        """Reset copies ``idx (k,)`` from validated ``mean (k, n)`` and ``cov (k, n, n)``; by default
        the prior is the estimate (filters that propagate a covariance ``_P``)."""
        N, n = self.num_envs, self.n_state
        if self._P is None or self._P.shape[0] != N:
            self._P = np.zeros((N, n, n))
        self._X[idx], self._P[idx] = mean, cov

    def _update(self, U: np.ndarray, Y: np.ndarray, miss: np.ndarray, active: np.ndarray) -> None:
        """One interval: ``U (N, m)``, ``Y (N, p)``; ``miss (N,)`` rows without a measurement
        (their ``Y`` holds NaN), ``active (N,)`` the copies to advance."""
        raise NotImplementedError

    # ------------------------------------------------------------------- helpers
    def _view(self, a: np.ndarray | None) -> np.ndarray:
        """A copy of the batch array ``a (N, ...)``, without the batch axis for one filter."""
        if self._X is None or a is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) first")
        return a.copy() if self.batched else a[0].copy()

    def _as_batch(self, a: Any, k: int, name: str) -> np.ndarray:
        N = self.num_envs
        if type(a) is not np.ndarray or a.dtype is not _F64:
            if np.iscomplexobj(a):
                raise ValueError(f"{name} must be real, got {a!r}")
            try:
                a = np.asarray(a, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name} must be a real numeric array, got {a!r}") from exc
        if self.batched:
            if a.shape == (N,) and k == 1:
                return a.reshape(N, 1)
            if a.shape != (N, k):
                raise ValueError(f"{name} must have shape ({N}, {k}), got {a.shape}")
            return a
        if a.shape != (k,):
            raise ValueError(f"{name} must have shape ({k},), got {a.shape}")
        return a.reshape(1, k)

    def __repr__(self) -> str:
        shape = f", num_envs={self.num_envs}" if self.batched else ""
        return f"{type(self).__name__}(model={self.model!r}{shape})"
