"""Unscented Kalman filter: filterpy's ``UnscentedKalmanFilter`` on the model's RK4 flow (an extra baseline).

The paper does not use a UKF; it is here as a second discrete-time reference.
``filterpy`` imports ``scipy.stats`` (seconds), so it is imported only when a
UKF is built, never at ``import sdre_gym``.

One step::

    predict   sigma points of N(x_hat, P) -> Phi_dt(., u) -> unscented mean/cov + Sigma_w dt^2
    correct   sigma points -> h(.) -> S, P_xy, K = P_xy S^{-1}, x_hat += K (y - y_hat), P -= K S K'
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sdre_gym._validation import as_finite_array, check_positive
from sdre_gym.estimators.base import Estimator, SeedLike
from sdre_gym.models.base import SDCModel

__all__ = ["UnscentedKalmanFilter", "sigma_point_parameters", "ukf_predict", "ukf_correct"]


def sigma_point_parameters(alpha: Any, beta: Any, kappa: Any, n: int) -> tuple[float, float, float]:
    """Validated Merwe sigma-point parameters for ``n`` states: ``alpha`` in ``(0, 1]``, ``beta`` finite,
    ``kappa`` in ``(-n, inf)`` (``None``: ``max(3 - n, 0)``). Shared by the single and the batched UKF."""
    alpha = check_positive(alpha, "alpha")
    if alpha > 1.0:
        raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
    beta = float(as_finite_array(beta, "beta", ()))
    kappa = float(max(3 - n, 0)) if kappa is None else float(as_finite_array(kappa, "kappa", ()))
    if n + kappa <= 0:
        raise ValueError(f"kappa must be in (-n, inf) = ({-n}, inf), got {kappa!r}")
    return alpha, beta, kappa


def ukf_predict(ukf: Any, u: np.ndarray) -> None:
    """Unscented prediction through the RK4 flow (filterpy ``predict``), in place.

    :param ukf: a ``filterpy.kalman.UnscentedKalmanFilter`` whose ``fx`` is the flow.
    :param u: action ``(m,)`` held over the interval.
    """
    ukf.predict(u=u)


def ukf_correct(ukf: Any, y: np.ndarray) -> None:
    """Unscented measurement update with ``y (p,)`` (filterpy ``update``), in place."""
    ukf.update(y)


class UnscentedKalmanFilter(Estimator):
    """filterpy's UKF with Merwe scaled sigma points on the model's flow and measurement.

    ``fx = model.flow`` (vectorised: all ``2 n + 1`` sigma points go through one
    batched flow call unless ``vectorized=False``) and ``hx = model.h``. The
    matrix square root is numpy's Cholesky; a covariance that lost
    definiteness by rounding is repaired by clipping its eigenvalues
    (``diagnostics["cov_repairs"]`` counts it).

    **diagnostics**: ``steps``, ``missing_measurements``, ``cov_repairs``.

    **Measured** (tests/test_estimators.py: SDRE control on the estimate, the
    paper's tuning and prior, 10 s, seeds 0-19; measurement-noise variance
    0.01): MSE of the measured state 0.00050 (pendulum) / 0.00033 (Van der
    Pol), 0.00044 / 0.00012 after the first 2 s. Time-averaged NEES, mean
    over seeds [range]: 0.21 [0.14, 0.28] (pendulum), 0.24 [0.10, 0.50] (Van
    der Pol), conservative under the inflated tuning; with the matched default
    noise it is 2.1 on the pendulum (consistent).

    :param model: the SDC model.
    :param process_cov: ``Sigma_w`` of the filter, covariance of the noise on
        the derivative ``(n, n)``; per-step covariance ``process_cov * dt**2``.
        Default ``model.process_cov`` (matched). Paper tuning ``0.1 I``.
    :param meas_cov: measurement covariance ``R`` ``(p, p)``, default ``model.meas_cov``.
    :param alpha: sigma-point spread, in ``(0, 1]`` (default 1: with ``kappa = 3 - n``
        the classic UKF whose points sit ``sqrt(3)`` standard deviations out).
    :param beta: prior-knowledge weight (2 is optimal for Gaussians).
    :param kappa: secondary scaling; default ``max(3 - n, 0)``.
    :param vectorized: propagate all sigma points with one batched ``model.flow`` call.
    :param nan_policy: see :class:`Estimator`.
    """

    name = "ukf"
    time_model = "discrete"

    def __init__(
        self,
        model: SDCModel,
        process_cov: Any = None,
        meas_cov: Any = None,
        *,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float | None = None,
        vectorized: bool = True,
        nan_policy: str = "skip",
    ) -> None:
        super().__init__(model, nan_policy=nan_policy)
        n, p = self.n_state, self.n_obs
        self.process_cov = self._validated_noise(process_cov, model.process_cov, "process_cov", n, definite=False)
        self.meas_cov = self._validated_noise(meas_cov, model.meas_cov, "meas_cov", p, definite=True)
        alpha, beta, kappa = sigma_point_parameters(alpha, beta, kappa, n)
        self.alpha, self.beta, self.kappa = alpha, beta, kappa

        from filterpy.kalman import MerweScaledSigmaPoints
        from filterpy.kalman import UnscentedKalmanFilter as FilterpyUKF

        points = MerweScaledSigmaPoints(n, alpha=alpha, beta=self.beta, kappa=kappa, sqrt_method=self._sqrt)
        self._ukf = FilterpyUKF(dim_x=n, dim_z=p, dt=self.dt, hx=self._hx, fx=self._fx, points=points)
        self._ukf.Q = self.process_cov * self.dt**2
        self._ukf.R = self.meas_cov.copy()
        if vectorized:
            # filterpy calls self.compute_process_sigmas(dt, fx, **fx_args); an instance attribute shadows it
            self._ukf.compute_process_sigmas = self._compute_process_sigmas

    def _new_diagnostics(self) -> dict[str, Any]:
        d = super()._new_diagnostics()
        d.update(cov_repairs=0)
        return d

    # -- filterpy callbacks
    def _fx(self, x: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
        return self.model.flow(x, u, dt=dt)

    def _hx(self, x: np.ndarray) -> np.ndarray:
        return self.model.h(x)

    def _compute_process_sigmas(self, dt: float, fx: Any = None, **fx_args: Any) -> None:
        ukf = self._ukf
        sigmas = ukf.points_fn.sigma_points(ukf.x, ukf.P)
        ukf.sigmas_f = self.model.flow(sigmas, fx_args["u"], dt=dt)

    def _sqrt(self, M: np.ndarray) -> np.ndarray:
        """Upper factor ``U`` with ``U' U = M`` (filterpy takes the rows of ``U`` as offsets)."""
        try:
            return np.linalg.cholesky(M).T
        except np.linalg.LinAlgError:
            self.diagnostics["cov_repairs"] += 1
            M = 0.5 * (M + M.T)
            w, V = np.linalg.eigh(M)
            floor = 1e-12 * max(float(w.max()), np.finfo(float).tiny)
            return (V * np.sqrt(np.clip(w, floor, None))).T

    # -- Estimator
    def _reset(self, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        del seed
        self._ukf.x = mean.copy()
        self._ukf.P = cov.copy()
        self._x, self._P = mean, cov

    def _update(self, u: np.ndarray, y: np.ndarray | None) -> None:
        ukf = self._ukf
        ukf_predict(ukf, u)
        if y is not None:
            ukf_correct(ukf, y)
        ukf.P = 0.5 * (ukf.P + ukf.P.T)
        self._x, self._P = ukf.x.copy(), ukf.P.copy()
