"""Extended Kalman filters: the paper's continuous-time EKF (Sec. III-A, eqs. 7-11) and a discrete cross-check.

Both run :func:`ekf_kernel`: per step, predict with the model's RK4 flow and ``P^- = F P F' + Q`` (``F`` the
flow's exact Jacobian), then a Joseph-form Kalman update; the continuous EKF with ``Q = W h`` and ``R_c / h``
over sub-steps of ``h`` (each part of its splitting exact), the discrete EKF with one step of ``dt``. The
equations: ``docs/estimators.md``, "The equations". The continuous EKF refuses a discrete-time model.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sdre_gym.estimators.base import MAX_SUBSTEPS, Estimator, continuous_noise, discrete_noise
from sdre_gym.kernels import (
    ModelRows,
    chol_shifted,
    chol_solve_rows,
    flow_kernel,
    kernel_factory,
    matmul,
    njit,
    quiet_if_python,
    residual_rows,
)
from sdre_gym.models.base import SDCModel
from sdre_gym.validation import check_int

__all__ = ["ExtendedKalmanFilter", "DiscreteExtendedKalmanFilter", "predict_covariance", "joseph_update", "ekf_kernel"]


# ------------------------------------------------------------------------- covariance steps
@njit(inline="always")
def predict_covariance(P: np.ndarray, F: np.ndarray, Q: np.ndarray, T: np.ndarray) -> None:  # pragma: no cover
    """``P <- F P F' + Q`` in place (symmetrised); ``T (n, n)`` is scratch. Continuous EKF: the
    model part of eq. (10), line 3 over one sub-step (``Q = W h``); discrete EKF: ``Q = Q_d``."""
    n = P.shape[0]
    matmul(F, P, T)
    for a in range(n):
        for c in range(a, n):
            s = 0.0
            for b in range(n):
                s += T[a, b] * F[c, b]
            v = s + 0.5 * (Q[a, c] + Q[c, a])
            P[a, c] = v
            P[c, a] = v


@njit(inline="always")
def joseph_update(  # pragma: no cover - compiled
    x: np.ndarray, P: np.ndarray, e: np.ndarray, H: np.ndarray, R: np.ndarray, PHt: np.ndarray, Sm: np.ndarray,
    Lc: np.ndarray, K: np.ndarray, T1: np.ndarray, T2: np.ndarray,
) -> bool:
    """Kalman measurement update in Joseph form, in place on mean ``x (n,)`` and covariance ``P (n, n)``.

    ``S = H P H' + R``, ``K = P H' S^{-1}`` (Cholesky of ``S``), ``x += K e``, ``P = (I - K H) P
    (I - K H)' + K R K'`` (symmetrised), for the innovation ``e (p,)``, ``H = dh/dx (p, n)`` and
    the PD measurement covariance ``R (p, p)`` (continuous EKF: ``R_c / h``, the exact
    measurement part of eq. (10) over a sub-step). ``PHt, Sm, Lc, K, T1, T2`` are scratch
    ``(n, p), (p, p), (p, p), (n, p), (n, n), (n, n)``. Returns ``False`` (``x``, ``P``
    untouched) when ``S`` is not finite or not clearly positive definite (:func:`~sdre_gym.kernels.chol_shifted`).
    """
    n, p = x.shape[0], e.shape[0]
    matmul(P, H, PHt, True)
    for i in range(p):
        for j in range(p):
            s = R[i, j]
            for b in range(n):
                s += H[i, b] * PHt[b, j]
            Sm[i, j] = s
    if not chol_shifted(Sm, Lc, 0.0):  # S = Lc Lc'
        return False
    chol_solve_rows(Lc, PHt, K)  # K = P H' S^{-1}
    for a in range(n):
        s = 0.0
        for j in range(p):
            s += K[a, j] * e[j]
        x[a] += s
    for a in range(n):  # T1 = I - K H, T2 = (I - K H) P
        for c in range(n):
            s = 1.0 if a == c else 0.0
            for j in range(p):
                s -= K[a, j] * H[j, c]
            T1[a, c] = s
    matmul(T1, P, T2)
    for a in range(n):
        for c in range(a, n):
            s = 0.0
            for b in range(n):
                s += T2[a, b] * T1[c, b]
            for i in range(p):
                for j in range(p):
                    s += K[a, i] * R[i, j] * K[c, j]
            P[a, c] = s
            P[c, a] = s
    return True


# ------------------------------------------------------------------------------- the kernel
@kernel_factory
def ekf_kernel(rows: ModelRows) -> Any:
    """The EKF update kernel (continuous and discrete EKF alike) for a model's rows.

    ``update(X (N, n), Pc (N, n, n), U (N, m), Y (N, p), miss (N,), active (N,), P (Np, k), QR (2, q, q),
    hm, ms, k, col, counts (N, C))``, ``Q = QR[0, :n, :n]``, ``R = QR[1, :p, :p]``: ``k`` times, predict
    with ``ms`` RK4 steps of ``hm`` s and ``P = F P F' + Q``, then, with a measurement, the Joseph update
    with ``R``; ``counts[i, col] += k`` when ``col >= 0``. A copy whose innovation covariance is not PD
    (only from overflow) gets a NaN estimate, which the base class reports.
    """
    hrow, jac = rows.h, rows.jac
    res_y = residual_rows(rows)[0]
    flowjac = flow_kernel(rows, True)  # the RK4 flow and its exact Jacobian
    n_c, m_c, p_c = rows.dims or (0, 0, 0)  # constants where declared: the compiled loops unroll

    def update(X, Pc, U, Y, miss, active, P, QR, hm, ms, k, col, counts):  # pragma: no cover
        N = X.shape[0]
        n, m, p = n_c or X.shape[1], m_c or U.shape[1], p_c or Y.shape[1]
        Q, R = QR[0, :n, :n], QR[1, :p, :p]
        x, u, Pi, F = np.empty(n), np.empty(m), np.empty((n, n)), np.empty((n, n))
        work, D, Fu, H = np.empty((5, n)), np.zeros((6, n, n)), np.zeros((n, m)), np.zeros((p, n))
        hx, e, PHt, K = np.empty(p), np.empty(p), np.empty((n, p)), np.empty((n, p))
        Sm, Lc, T1, T2 = np.empty((p, p)), np.zeros((p, p)), np.empty((n, n)), np.empty((n, n))
        per_copy = P.shape[0] > 1
        prm = P[0]
        for i in range(N):
            if not active[i]:
                continue
            if per_copy:
                prm = P[i]
            for a in range(n):
                x[a] = X[i, a]
                for b in range(n):
                    Pi[a, b] = Pc[i, a, b]
            for j in range(m):
                u[j] = U[i, j]
            for _ in range(k):
                flowjac(x, u, prm, hm, ms, x, F, work, D, Fu, H)  # predict: x^- = Phi_h(x, u), F
                predict_covariance(Pi, F, Q, T1)  # P^- = F P F' + Q
                if not miss[i]:
                    hrow(x, prm, hx)
                    jac(x, u, prm, D[4], Fu, H)  # C = dh/dx at x^-
                    res_y(Y[i], hx, prm, e)  # the innovation y - h(x^-)
                    if not joseph_update(x, Pi, e, H, R, PHt, Sm, Lc, K, T1, T2):
                        for a in range(n):
                            x[a] = np.nan
                        break
            for a in range(n):
                X[i, a] = x[a]
                for b in range(n):
                    Pc[i, a, b] = Pi[a, b]
            if col >= 0:
                counts[i, col] += k

    return quiet_if_python(update, rows.jit)


# ---------------------------------------------------------------------------------- filters
class _JosephKalmanFilter(Estimator):
    """The two EKFs' state and update: per-step ``Q`` and ``R`` (packed in ``_QR``), ``k`` steps
    of ``ms`` RK4 steps of ``hm`` s each, counted in counter column ``col`` (``-1``: none)."""

    def _setup(self, Q: np.ndarray, R: np.ndarray, h: float, k: int, col: int) -> None:
        n, p = Q.shape[0], R.shape[0]
        self._QR = np.zeros((2, max(n, p), max(n, p)))
        self._QR[0, :n, :n], self._QR[1, :p, :p] = Q, R
        self._ms = self.model.substeps
        self._hm, self._k, self._col = h / self._ms, k, col

    def _build_kernel(self) -> Any:
        return ekf_kernel(self.rows)

    def _update(self, U: np.ndarray, Y: np.ndarray, miss: np.ndarray, active: np.ndarray) -> None:
        self._kernel()(self._X, self._P, U, Y, miss, active, self._params, self._QR, self._hm, self._ms, self._k,
                       self._col, self._counts)


class ExtendedKalmanFilter(_JosephKalmanFilter):
    """The paper's continuous-time EKF (eqs. 7-11) for one env or a batch; the update is the
    splitting of ``docs/estimators.md``, "The equations", and ``cov`` the propagated ``P``.

    **diagnostics**: ``steps``, ``missing_measurements``, ``substeps``.

    :param model: the SDC model (its ``f``, ``h`` and Jacobian rows).
    :param process_cov: the intensity ``W`` (default ``model.process_cov * dt``), as for
        :class:`~sdre_gym.estimators.sdre_kf.SDREKalmanFilter`.
    :param meas_cov: ``R``, used as ``R_c = R * dt`` (default ``model.meas_cov``).
    :param substeps: sub-steps per interval.
    :param nan_policy: as for :class:`~sdre_gym.estimators.sdre_kf.SDREKalmanFilter`.
    :raises ValueError: on a bad option (naming it and its range), or for a discrete-time
        model (use ``"dekf"``, ``"ukf"``, ``"pf"`` or ``"sdre-kf"`` there).
    """

    name = "ekf"
    time_model = "continuous"
    counters = Estimator.counters + ("substeps",)

    def __init__(self, model: SDCModel, process_cov: Any = None, meas_cov: Any = None, *, substeps: int = 1,
                 nan_policy: str = "skip") -> None:
        super().__init__(model, nan_policy=nan_policy)
        if self.rows.discrete:
            raise ValueError(f"ExtendedKalmanFilter is a continuous-time filter; use 'dekf', 'ukf', 'pf' or "
                             f"'sdre-kf' for a DiscreteModel (got {model!r})")
        self.process_cov, self.meas_cov, self.meas_intensity = continuous_noise(model, process_cov, meas_cov)
        self.substeps = check_int(substeps, "substeps", 1, MAX_SUBSTEPS, integral_float=False)
        h = self.dt / self.substeps
        self._setup(self.process_cov * h, self.meas_intensity / h, h, self.substeps, 2)  # W h, R_c / h


class DiscreteExtendedKalmanFilter(_JosephKalmanFilter):
    """Discrete-time EKF on the RK4 flow: a paper-independent cross-check of the continuous EKF.

    Predict ``x^- = Phi_dt(x_hat, u)`` (a discrete-time model: its map ``F(x, u)``), ``P^- = F P F' +
    Q_d`` (``F`` the exact Jacobian, ``Q_d = process_cov dt^2``), then the Joseph update with ``C =
    dh/dx(x^-)`` and ``meas_cov``: on a linear model, the discrete Kalman filter of the RK4 transition.

    :param model: the SDC model.
    :param process_cov: ``Sigma_w (n, n)``, the covariance of the noise on the derivative (the env's
        ``x_{k+1} = Phi + dt w``); default ``model.process_cov`` (matched: ``Q_d`` is the model's ``step_cov``).
    :param meas_cov: measurement covariance ``R (p, p)``, default ``model.meas_cov``.
    :param nan_policy: see :class:`~sdre_gym.estimators.base.Estimator`.
    """

    name = "dekf"
    time_model = "discrete"

    def __init__(
        self, model: SDCModel, process_cov: Any = None, meas_cov: Any = None, *, nan_policy: str = "skip"
    ) -> None:
        super().__init__(model, nan_policy=nan_policy)
        self.process_cov, self.meas_cov = discrete_noise(model, process_cov, meas_cov)
        self._setup(self.process_cov * self.dt**2, self.meas_cov, self.dt, 1, -1)  # Q_d, R
