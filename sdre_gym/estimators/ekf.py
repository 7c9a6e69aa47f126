"""Extended Kalman filters: the paper's continuous-time EKF (Sec. III-A, eqs. 7-11) and a discrete cross-check.

Continuous-time EKF (:class:`ExtendedKalmanFilter`), integrated over each sample
interval with explicit Euler sub-steps::

    x_hat' = f(x_hat, u) + K (y - h(x_hat))                      eq. (10), line 1
    K      = P C' R_c^{-1}                                        eq. (10), line 2
    P'     = A P + P A' - K R_c K' + W                            eq. (10), line 3
    A = df/dx (x_hat, u),   C = dh/dx (x_hat)                     eq. (8)

with additive noise, so ``L = M = I`` in eqs. (8)-(9) and ``Q~ = W``,
``R~ = R_c``. ``W = process_cov`` is the process-noise *intensity* (used
directly); ``R_c = meas_cov * dt`` is the intensity that the sampled
measurement covariance stands for.

Discrete-time EKF (:class:`DiscreteExtendedKalmanFilter`): predict with the RK4
flow ``Phi_dt`` and its exact Jacobian, then the standard discrete update in
Joseph form (the same algebra as ``filterpy.kalman.ExtendedKalmanFilter``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sdre_gym.estimators._substeps import check_substep_options, continuous_noise, next_step
from sdre_gym.estimators.base import Estimator, SeedLike
from sdre_gym.models.base import SDCModel

__all__ = [
    "ExtendedKalmanFilter",
    "DiscreteExtendedKalmanFilter",
    "ekf_gain",
    "ekf_state_rate",
    "riccati_rate",
    "flow_jacobian",
    "dekf_predict",
    "dekf_correct",
]


# -------------------------------------------------------------------- continuous, pure steps
def ekf_gain(P: np.ndarray, C: np.ndarray, Rc_inv: np.ndarray) -> np.ndarray:
    """Kalman-Bucy gain, paper eq. (10), line 2: ``K = P C' R_c^{-1}``.

    :param P: covariance ``(n, n)``. :param C: ``dh/dx`` at the estimate, ``(p, n)``.
    :param Rc_inv: inverse measurement intensity ``(p, p)``.
    :returns: ``K (n, p)``.
    """
    return P @ C.T @ Rc_inv


def ekf_state_rate(fx: np.ndarray, K: np.ndarray, innovation: np.ndarray) -> np.ndarray:
    """Estimate rate, paper eq. (10), line 1: ``f(x_hat, u) + K (y - h(x_hat))``.

    :param fx: ``f(x_hat, u)``, ``(n,)``. :param K: ``(n, p)``. :param innovation: ``(p,)``.
    :returns: ``(n,)`` in state units per second.
    """
    return fx + K @ innovation


def riccati_rate(A: np.ndarray, P: np.ndarray, K: np.ndarray, Rc: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Riccati differential equation, paper eq. (10), line 3: ``A P + P A' - K R_c K' + W``.

    :param A: ``df/dx`` at the estimate, ``(n, n)``. :param P: ``(n, n)``.
    :param K: gain ``(n, p)`` (zeros when the measurement is missing).
    :param Rc: measurement intensity ``(p, p)``. :param W: process intensity ``(n, n)``.
    :returns: ``dP/dt``, ``(n, n)``.
    """
    AP = A @ P
    return AP + AP.T - K @ Rc @ K.T + W


class ExtendedKalmanFilter(Estimator):
    """The paper's continuous-time EKF (eqs. 7-11), explicit Euler with sub-steps.

    Each sample interval is integrated with explicit Euler on ``(x_hat, P)``;
    adaptive sub-steps (the default) keep ``h * 2 ||A - K C||_inf <= max_step``
    (the covariance moves at twice the rate of the error dynamics). Without
    them the filter diverges from a large initial covariance: with ``P0 = I``
    and ``R_c = 0.1 * 0.01`` the first interval takes about 20 sub-steps, and
    the steady state one. ``cov`` is the propagated ``P``.

    **diagnostics**: ``steps``, ``missing_measurements``, ``substeps``.

    **Measured** (tests/test_estimators.py: SDRE control on the estimate, the
    paper's tuning and prior, 10 s, seeds 0-19; measurement-noise variance
    0.01): MSE of the measured state 0.00072 (pendulum) / 0.00076 (Van der
    Pol), 0.00069 / 0.00059 after the first 2 s. Time-averaged NEES, mean
    over seeds [range]: 0.079 [0.059, 0.133] (pendulum), 0.097 [0.076, 0.143]
    (Van der Pol): far below the consistent ``n = 2`` because the paper's
    tuning inflates both noise levels. With the matched default noise the
    NEES is 2.1 on the pendulum: the filter is consistent.

    :param model: the SDC model (``f``, ``h``, ``jac_x``, ``jac_h``).
    :param process_cov: process-noise intensity ``W`` ``(n, n)``, used directly;
        default ``model.process_cov * dt`` (matched to the env). Paper tuning ``0.1 I``.
    :param meas_cov: sampled-measurement covariance ``R`` ``(p, p)``; the filter
        uses ``R_c = R * dt``. Default ``model.meas_cov``. Paper tuning ``0.1``.
    :param substeps: ``None`` for adaptive sub-steps, or a fixed count >= 1.
    :param max_step: adaptive bound on ``h * 2 ||A - K C||_inf``, in ``(0, 2)``.
    :param max_substeps: at most this many adaptive sub-steps per interval.
    :param nan_policy: see :class:`Estimator`.
    """

    name = "ekf"
    time_model = "continuous"

    def __init__(
        self,
        model: SDCModel,
        process_cov: Any = None,
        meas_cov: Any = None,
        *,
        substeps: int | None = None,
        max_step: float = 0.25,
        max_substeps: int = 1000,
        nan_policy: str = "skip",
    ) -> None:
        super().__init__(model, nan_policy=nan_policy)
        n, p = self.n_state, self.n_obs
        self.process_cov, self.meas_cov, self.meas_intensity = continuous_noise(model, process_cov, meas_cov)
        self._Rc_inv = np.linalg.inv(self.meas_intensity)
        self.substeps, self.max_step, self.max_substeps = check_substep_options(substeps, max_step, max_substeps)
        # n = 2, p = 1: the same equations in Python floats (numpy overhead dominates 2 x 2 algebra)
        self._fast = n == 2 and p == 1
        W = self.process_cov
        self._w = (float(W[0, 0]), float(W[0, 1]), float(W[1, 1]))
        self._r = float(self.meas_intensity[0, 0])

    def _new_diagnostics(self) -> dict[str, Any]:
        d = super()._new_diagnostics()
        d.update(substeps=0)
        return d

    def _reset(self, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        del seed
        self._x = mean
        self._P = cov

    def _step_size(self, t_left: float, rho: float) -> float:
        if self.substeps:
            return self.dt / self.substeps
        return next_step(t_left, self.dt, rho, self.max_step, self.max_substeps)

    def _update(self, u: np.ndarray, y: np.ndarray | None) -> None:
        if self._fast:
            self._update_fast(u, y)
        else:
            self._update_general(u, y)

    def _update_general(self, u: np.ndarray, y: np.ndarray | None) -> None:
        model = self.model
        x, P = self._x, self._P
        W, Rc = self.process_cov, self.meas_intensity
        t_left = self.dt
        while t_left > 0.0:
            A = model.jac_x(x, u)
            if y is not None:
                C = model.jac_h(x)
                K = ekf_gain(P, C, self._Rc_inv)
                xdot = ekf_state_rate(model.f(x, u), K, y - model.h(x))
                Pdot = riccati_rate(A, P, K, Rc, W)
                rho = 2.0 * float(np.abs(A - K @ C).sum(axis=1).max())
            else:
                xdot = model.f(x, u)
                AP = A @ P
                Pdot = AP + AP.T + W
                rho = 2.0 * float(np.abs(A).sum(axis=1).max())
            h = self._step_size(t_left, rho)
            x = x + h * xdot
            P = P + h * Pdot
            P = 0.5 * (P + P.T)
            t_left = t_left - h if h < t_left else 0.0
            self.diagnostics["substeps"] += 1
        self._x, self._P = x, P

    def _update_fast(self, u: np.ndarray, y: np.ndarray | None) -> None:
        # eq. (10) for n = 2, p = 1 in Python floats; identical to _update_general.
        model = self.model
        w11, w12, w22 = self._w
        r = self._r
        yv = None if y is None else y.item(0)
        x = self._x
        x0, x1 = x.item(0), x.item(1)
        p11, p12, p22 = self._P.item(0), self._P.item(1), self._P.item(3)
        t_left = self.dt
        while t_left > 0.0:
            a11, a12, a21, a22 = model.jac_x(x, u).ravel().tolist()
            f0, f1 = model.f(x, u).tolist()
            # A P, and P A' = (A P)'
            ap11 = a11 * p11 + a12 * p12
            ap12 = a11 * p12 + a12 * p22
            ap21 = a21 * p11 + a22 * p12
            ap22 = a21 * p12 + a22 * p22
            if yv is not None:
                c1, c2 = model.jac_h(x).ravel().tolist()
                v1 = p11 * c1 + p12 * c2  # P C'
                v2 = p12 * c1 + p22 * c2
                k1, k2 = v1 / r, v2 / r  # eq. (10), line 2
                innov = yv - model.h(x).item(0)
                d0, d1 = f0 + k1 * innov, f1 + k2 * innov  # eq. (10), line 1
                pd11 = 2.0 * ap11 - v1 * k1 + w11  # eq. (10), line 3 (K R_c K' = v v' / r)
                pd12 = ap12 + ap21 - v1 * k2 + w12
                pd22 = 2.0 * ap22 - v2 * k2 + w22
                rho = 2.0 * max(abs(a11 - k1 * c1) + abs(a12 - k1 * c2), abs(a21 - k2 * c1) + abs(a22 - k2 * c2))
            else:
                d0, d1 = f0, f1
                pd11, pd12, pd22 = 2.0 * ap11 + w11, ap12 + ap21 + w12, 2.0 * ap22 + w22
                rho = 2.0 * max(abs(a11) + abs(a12), abs(a21) + abs(a22))
            h = self._step_size(t_left, rho)
            x0 += h * d0
            x1 += h * d1
            p11 += h * pd11
            p12 += h * pd12
            p22 += h * pd22
            x = np.array((x0, x1))
            t_left = t_left - h if h < t_left else 0.0
            self.diagnostics["substeps"] += 1
        self._x = x
        self._P = np.array(((p11, p12), (p12, p22)))


# ---------------------------------------------------------------------- discrete, pure steps
def flow_jacobian(model: SDCModel, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The RK4 flow ``Phi_dt(x, u)`` and its exact Jacobian ``d Phi / dx``.

    Differentiates each RK4 stage (with the model's ``substeps``), so
    ``F = prod_j (I + h/6 (J1 + 2 J2 + 2 J3 + J4))`` with ``J_i`` the stage
    tangents; it matches finite differences of :meth:`SDCModel.flow` to rounding.

    :param model: the model (``f``, ``jac_x``, ``dt``, ``substeps``).
    :param x: state ``(n,)``. :param u: action ``(m,)``, held over the interval.
    :returns: ``x_next (n,)``, ``F (n, n)``.
    """
    n = x.shape[0]
    eye = np.eye(n)
    k = model.substeps
    h = model.dt / k
    f, jac = model.f, model.jac_x
    F = eye
    for _ in range(k):
        k1 = f(x, u)
        d1 = jac(x, u)
        x2 = x + 0.5 * h * k1
        k2 = f(x2, u)
        d2 = jac(x2, u) @ (eye + 0.5 * h * d1)
        x3 = x + 0.5 * h * k2
        k3 = f(x3, u)
        d3 = jac(x3, u) @ (eye + 0.5 * h * d2)
        x4 = x + h * k3
        k4 = f(x4, u)
        d4 = jac(x4, u) @ (eye + h * d3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        F = (eye + (h / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)) @ F
    return x, F


def dekf_predict(F: np.ndarray, P: np.ndarray, Qd: np.ndarray) -> np.ndarray:
    """Discrete EKF covariance prediction ``P^- = F P F' + Q_d`` (the mean is ``Phi_dt(x_hat, u)``).

    :param F: flow Jacobian ``(n, n)``. :param P: ``(n, n)``.
    :param Qd: per-step process covariance ``Sigma_w dt^2``, ``(n, n)``.
    :returns: ``P^- (n, n)``.
    """
    return F @ P @ F.T + Qd


def dekf_correct(
    x: np.ndarray, P: np.ndarray, y: np.ndarray, hx: np.ndarray, H: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete EKF measurement update in Joseph form (as ``filterpy``'s ``ExtendedKalmanFilter.update``).

    ``S = H P H' + R``, ``K = P H' S^{-1}``, ``x+ = x + K (y - h(x))``,
    ``P+ = (I - K H) P (I - K H)' + K R K'``.

    :param x: prior mean ``(n,)``. :param P: prior covariance ``(n, n)``.
    :param y: measurement ``(p,)``. :param hx: ``h(x)``, ``(p,)``.
    :param H: ``dh/dx`` at ``x``, ``(p, n)``. :param R: measurement covariance ``(p, p)``.
    :returns: ``x+ (n,)``, ``P+ (n, n)``.
    """
    PHt = P @ H.T
    S = H @ PHt + R
    K = PHt @ np.linalg.inv(S)
    x = x + K @ (y - hx)
    IKH = np.eye(x.shape[0]) - K @ H
    P = IKH @ P @ IKH.T + K @ R @ K.T
    return x, P


class DiscreteExtendedKalmanFilter(Estimator):
    """Discrete-time EKF on the RK4 flow: a cross-check of the continuous EKF.

    Predict ``x^- = Phi_dt(x_hat, u)``, ``P^- = F P F' + Sigma_w dt^2`` with the
    exact flow Jacobian ``F`` (:func:`flow_jacobian`), then the Joseph-form
    update with ``y``. It agrees with ``filterpy.kalman.ExtendedKalmanFilter``
    given the same ``F`` and data (tests/test_estimators.py). Measured with the
    paper's tuning (as above): MSE 0.00050 / 0.00033, NEES 0.21 [0.14, 0.28]
    (pendulum) / 0.23 [0.10, 0.51] (Van der Pol); matched: NEES 2.1.

    :param model: the SDC model.
    :param process_cov: ``Sigma_w`` of the filter: covariance of the noise on
        the derivative, ``(n, n)``; the per-step covariance is
        ``process_cov * dt**2`` (the env's ``x_{k+1} = Phi + dt w``). Default
        ``model.process_cov`` (matched). Paper tuning ``0.1 I``.
    :param meas_cov: measurement covariance ``R`` ``(p, p)``, default ``model.meas_cov``.
    :param nan_policy: see :class:`Estimator`.
    """

    name = "dekf"
    time_model = "discrete"

    def __init__(
        self, model: SDCModel, process_cov: Any = None, meas_cov: Any = None, *, nan_policy: str = "skip"
    ) -> None:
        super().__init__(model, nan_policy=nan_policy)
        n, p = self.n_state, self.n_obs
        self.process_cov = self._validated_noise(process_cov, model.process_cov, "process_cov", n, definite=False)
        self.meas_cov = self._validated_noise(meas_cov, model.meas_cov, "meas_cov", p, definite=True)
        self._Qd = self.process_cov * self.dt**2

    def _reset(self, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        del seed
        self._x = mean
        self._P = cov

    def _update(self, u: np.ndarray, y: np.ndarray | None) -> None:
        model = self.model
        x, F = flow_jacobian(model, self._x, u)
        P = dekf_predict(F, self._P, self._Qd)
        if y is not None:
            x, P = dekf_correct(x, P, y, model.h(x), model.jac_h(x), self.meas_cov)
        self._x, self._P = x, 0.5 * (P + P.T)
