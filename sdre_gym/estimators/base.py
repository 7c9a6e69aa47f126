"""The one interface every state estimator implements.

Time line (the env's convention, ``dt = model.dt``)::

    t_k --------- u_k held (zero-order hold) ---------> t_{k+1}
    x_k                                                 x_{k+1} = Phi_dt(x_k, u_k) + dt w_k
                                                        y_{k+1} = h(x_{k+1}) + v_{k+1}

After ``reset(mean, cov)`` the estimate describes ``x_0`` *before* any
measurement. Each ``update(u_k, y_{k+1})`` carries the estimate from ``t_k`` to
``t_{k+1}`` with the action ``u_k`` that was applied over the interval and
conditions it on the measurement ``y_{k+1}`` taken at its end, so after the
call ``mean`` estimates ``x_{k+1}`` given ``y_1 .. y_{k+1}``. The
continuous-time filters (SDRE-KF, EKF) integrate their ODE over the interval
with explicit Euler sub-steps, using ``u_k`` and the end-of-interval
measurement ``y_{k+1}`` held constant over the interval; the innovation
``y_{k+1} - h(x_hat(tau))`` is re-evaluated at every sub-step. The
discrete-time filters (PF, UKF, discrete EKF) predict with the RK4 flow (the
PF by default with Heun's method, see :class:`~sdre_gym.estimators.ParticleFilter`)
and then correct with ``y_{k+1}``.

Missing measurements: a ``y`` containing NaN means "no measurement this step"
when ``nan_policy="skip"`` (the default): the filter only predicts and
``diagnostics["missing_measurements"]`` counts the step. With
``nan_policy="raise"`` such a ``y`` raises :class:`ValueError`. An infinite
``y`` always raises.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np

from sdre_gym._validation import as_finite_array, check_covariance
from sdre_gym.models.base import SDCModel

__all__ = ["Estimator", "SeedLike"]

#: what ``reset(..., seed=...)`` accepts: an int, a SeedSequence, a Generator or None
SeedLike = int | np.random.SeedSequence | np.random.Generator | None

_NAN_POLICIES = ("skip", "raise")


_F64 = np.dtype(np.float64)


def _all_finite(a: np.ndarray) -> bool:
    """``np.isfinite(a).all()``, without numpy's per-call overhead for the small vectors of a step."""
    size = a.size
    if size <= 16:
        if size == 1:
            return math.isfinite(a.item())
        # a sum of finite floats is finite unless it overflows; NaN and inf propagate
        return math.isfinite(sum(a.tolist() if a.ndim == 1 else a.ravel().tolist())) or bool(np.isfinite(a).all())
    return bool(np.isfinite(a).all())


class Estimator(ABC):
    """Abstract state estimator: ``reset(mean, cov)``, then ``update(u, y)`` once per sample interval.

    Subclasses implement :meth:`_reset` and :meth:`_update` and keep the
    estimate in ``self._x`` ``(n,)`` and its covariance in ``self._P`` ``(n, n)``.

    :param model: the :class:`~sdre_gym.models.base.SDCModel` the filter uses
        (dynamics, measurement, ``dt``, default noise levels).
    :param nan_policy: ``"skip"`` (a NaN measurement is a missing one: predict
        only, count it) or ``"raise"`` (``ValueError``).
    """

    #: registry name, e.g. ``"sdre-kf"``
    name: ClassVar[str] = ""
    #: ``"continuous"`` (Euler-integrated ODE filter) or ``"discrete"``
    time_model: ClassVar[str] = ""

    def __init__(self, model: SDCModel, *, nan_policy: str = "skip") -> None:
        if not isinstance(model, SDCModel):
            raise ValueError(f"model must be an sdre_gym.models.SDCModel, got {type(model).__name__}")
        if nan_policy not in _NAN_POLICIES:
            raise ValueError(f"nan_policy must be one of {_NAN_POLICIES}, got {nan_policy!r}")
        self.model = model
        self.nan_policy = nan_policy
        self.n_state, self.n_action, self.n_obs = model.n_state, model.n_action, model.n_obs
        self.dt = float(model.dt)
        self._u_shape, self._y_shape = (self.n_action,), (self.n_obs,)
        self._x: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self.diagnostics: dict[str, Any] = self._new_diagnostics()

    # ----------------------------------------------------------------- public API
    def reset(self, mean: Any, cov: Any, seed: SeedLike = None) -> np.ndarray:
        """Start from the prior ``x_0 ~ N(mean, cov)``; clears :attr:`diagnostics`.

        :param mean: prior mean ``(n,)``, finite.
        :param cov: prior covariance ``(n, n)`` symmetric PSD (a scalar or a
            vector of variances means a diagonal matrix).
        :param seed: seeds the estimator's own random generator (only the
            particle filter draws random numbers); ``None`` keeps its current
            generator.
        :returns: the estimate after the reset, ``(n,)``.
        :raises ValueError: on a wrong shape, NaN/inf, or a non-PSD ``cov``.
        """
        n = self.n_state
        mean = as_finite_array(mean, "mean", (n,)).copy()
        cov = check_covariance(cov, "cov", n).copy()
        self.diagnostics = self._new_diagnostics()
        self._reset(mean, cov, seed)
        return self.mean

    def update(self, u: Any, y: Any) -> np.ndarray:
        """Advance the estimate over one sample interval and condition on the new measurement.

        :param u: the action ``u_k`` ``(m,)`` actually applied over ``[t_k, t_{k+1}]``
            (after any clipping), finite.
        :param y: the measurement ``y_{k+1}`` ``(p,)`` taken at ``t_{k+1}``; NaN
            marks a missing measurement (see ``nan_policy``).
        :returns: the new mean ``(n,)`` (a copy).
        :raises ValueError: on a wrong shape or a non-finite ``u``/``y``.
        :raises RuntimeError: when :meth:`reset` has not been called.
        :raises FloatingPointError: when the estimate diverges to NaN/inf.
        """
        if self._x is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) before update(u, y)")
        # common case first: float64 arrays of the right shape with finite entries (a few attribute
        # reads); anything else goes through the full checks and their error messages
        if not (type(u) is np.ndarray and u.dtype is _F64 and u.shape == self._u_shape and _all_finite(u)):
            u = self._check_action(u)
        if not (type(y) is np.ndarray and y.dtype is _F64 and y.shape == self._y_shape and _all_finite(y)):
            y = self._check_measurement(y)
        diag = self.diagnostics
        diag["steps"] += 1
        if y is None:
            diag["missing_measurements"] += 1
        self._update(u, y)
        x = self._x
        if not _all_finite(x):
            raise FloatingPointError(
                f"{type(self).__name__} diverged at step {diag['steps']}: estimate {x!r}; "
                "reduce max_step / raise substeps, or check the noise parameters"
            )
        return x.copy()

    @property
    def mean(self) -> np.ndarray:
        """Current state estimate ``(n,)`` (a copy)."""
        if self._x is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) first")
        return self._x.copy()

    @property
    def cov(self) -> np.ndarray:
        """Current estimate covariance ``(n, n)`` (a copy); see each filter for what it means."""
        if self._P is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) first")
        return self._P.copy()

    # ---------------------------------------------------------------- to override
    @abstractmethod
    def _reset(self, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        """Set ``self._x``/``self._P`` (and any internal state) from a validated prior."""

    @abstractmethod
    def _update(self, u: np.ndarray, y: np.ndarray | None) -> None:
        """One sample interval with validated ``u (m,)`` and ``y (p,)`` (``None``: missing)."""

    def _new_diagnostics(self) -> dict[str, Any]:
        """Fresh counters; subclasses extend the dict."""
        return {"steps": 0, "missing_measurements": 0}

    # ------------------------------------------------------------------- helpers
    def _check_action(self, u: Any) -> np.ndarray:
        try:
            u = np.asarray(u, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"u must be a real numeric array of shape ({self.n_action},), got {u!r}") from exc
        if u.shape != (self.n_action,):
            raise ValueError(f"u must have shape ({self.n_action},), got {u.shape}")
        if not _all_finite(u):
            raise ValueError(f"u must be finite (no NaN or inf), got {u!r}")
        return u

    def _check_measurement(self, y: Any) -> np.ndarray | None:
        try:
            y = np.asarray(y, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"y must be a real numeric array of shape ({self.n_obs},), got {y!r}") from exc
        if y.shape != (self.n_obs,):
            raise ValueError(f"y must have shape ({self.n_obs},), got {y.shape}")
        if not _all_finite(y):
            if np.isinf(y).any():
                raise ValueError(f"y must not be infinite, got {y!r}")
            if self.nan_policy == "raise":
                raise ValueError(f"y must be finite (nan_policy='raise'), got {y!r}")
            return None
        return y

    @staticmethod
    def _validated_noise(value: Any, default: np.ndarray, name: str, n: int, *, definite: bool) -> np.ndarray:
        arr = default if value is None else value
        return check_covariance(arr, name, n, definite=definite)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(model={self.model!r})"
