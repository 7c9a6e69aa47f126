"""Extended Kalman filters: the paper's continuous-time EKF (Sec. III-A, eqs. 7-11) and a discrete cross-check.

**Continuous-time EKF** (:class:`ExtendedKalmanFilter`), paper eq. (10) with
additive noise (``L = M = I`` in eqs. 8-9, so ``Q~ = W``, ``R~ = R_c``)::

    x_hat' = f(x_hat, u) + K (y - h(x_hat))                      eq. (10), line 1
    K      = P C' R_c^{-1}                                        eq. (10), line 2
    P'     = A P + P A' - K R_c K' + W                            eq. (10), line 3
    A = df/dx (x_hat, u),   C = dh/dx (x_hat)                     eq. (8)

started from ``x_hat(0) = E[x(0)]``, ``P(0) = cov(x(0))`` (eq. 11).
``W = process_cov`` is the process-noise *intensity* (used directly);
``R_c = meas_cov * dt`` is the intensity that the sampled measurement
covariance stands for.

*Discretisation.* The measurement ``y_{k+1}`` is held over the sample
interval, split into ``substeps`` sub-steps of ``h = dt / substeps``. The
right-hand sides of eq. (10) are the sum of a model part (``f``, and ``A P + P
A' + W``) and a measurement part (``K (y - h)``, and ``-P C' R_c^{-1} C P``);
each sub-step solves the two in turn (a Lie splitting), each exactly for the
frozen linearisation:

1. *predict*: ``x^- = Phi_h(x_hat, u)`` with the model's own RK4 flow
   (the model's ``substeps``), and ``P^- = F P F' + W h`` with ``F = dPhi_h /
   dx`` the exact Jacobian of that RK4 flow (:func:`flow_jacobian_kernel`):
   the linearised flow of ``P' = A P + P A'``, plus the noise of intensity
   ``W`` accumulated over ``h`` (injected once per sub-step, as the env
   injects its noise);
2. *correct*: with ``C`` frozen at ``x^-``, ``P' = -P C' R_c^{-1} C P`` and the
   mean's correction are solved exactly by the information-form update
   ``P(h)^{-1} = P^{-1} + h C' R_c^{-1} C``, i.e. a Kalman update with
   measurement covariance ``R_c / h``::

       K = P^- C' (C P^- C' + R_c / h)^{-1},    x^+ = x^- + K (y - h(x^-)),
       P^+ = (I - K C) P^- (I - K C)' + K (R_c / h) K'          (Joseph form)

   (:func:`joseph_update`), which keeps ``P`` symmetric positive definite.

Neither part has a step-size limit, so a large initial covariance or a tiny
``R_c`` does not destabilise the filter (an explicit Euler step diverges
there), and the driven mean follows the model's flow. With one sub-step and
the default noise (``W h = Sigma_w dt^2``, ``R_c / h = R``) the update is the
exact discrete Kalman filter of a linear model, up to RK4's truncation error.

**Discrete-time EKF** (:class:`DiscreteExtendedKalmanFilter`): predict with the
RK4 flow ``Phi_dt`` and its exact Jacobian ``F``, ``P^- = F P F' + Q_d`` with
``Q_d = process_cov dt^2``, then the Joseph-form update with ``meas_cov``. It is
the same kernel as the continuous EKF's with one step of ``dt``, other
constants and no paper equation behind it: a paper-independent cross-check.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_gym.estimators.base import Estimator, SeedLike
from sdre_gym.estimators.continuous import check_substeps, continuous_noise
from sdre_gym.kernels import ModelRows, jit_if, kernel_factory, njit
from sdre_gym.models.base import SDCModel

__all__ = [
    "ExtendedKalmanFilter",
    "DiscreteExtendedKalmanFilter",
    "flow_jacobian_kernel",
    "flow_jacobian",
    "predict_covariance",
    "joseph_update",
    "ekf_kernel",
]


# ---------------------------------------------------------------------- the RK4 flow's Jacobian
@kernel_factory
def flow_jacobian_kernel(rows: ModelRows) -> Any:
    """The RK4 flow of one state and its exact Jacobian, ``k`` steps of ``h`` seconds.

    ``flowjac(x (n,), u (m,), p, h, k, out (n,), F (n, n), work (5, n), D (6, n, n), Fu (n, m),
    H (p, n))``: ``out`` receives ``Phi(x, u)``, bit for bit the value of
    :func:`sdre_gym.kernels.flow_kernel` (the same operations), and ``F`` its Jacobian
    ``d Phi / dx``: each RK4 stage differentiated with the model's ``jac`` row,
    ``F = prod_j (I + h/6 (D1 + 2 D2 + 2 D3 + D4))`` with ``D1 = J(x)``,
    ``D2 = J(x2)(I + h/2 D1)``, ``D3 = J(x3)(I + h/2 D2)``, ``D4 = J(x4)(I + h D3)``.
    ``work``, ``D``, ``Fu``, ``H`` are scratch space; ``out`` may be ``x``.
    """
    f, jac = rows.f, rows.jac

    def flowjac(x, u, p, h, k, out, F, work, D, Fu, H):  # pragma: no cover - compiled or run as is
        n = x.shape[0]
        k1, k2, k3, k4, z = work[0], work[1], work[2], work[3], work[4]
        D1, D2, D3, D4, J, T = D[0], D[1], D[2], D[3], D[4], D[5]
        for j in range(n):
            out[j] = x[j]
            for c in range(n):
                F[j, c] = 1.0 if j == c else 0.0
        h2 = 0.5 * h
        h6 = h / 6.0
        for _ in range(k):
            f(out, u, p, k1)
            jac(out, u, p, D1, Fu, H)
            for j in range(n):
                z[j] = out[j] + h2 * k1[j]
            f(z, u, p, k2)
            jac(z, u, p, J, Fu, H)
            _stage_tangent(J, D1, h2, D2)
            for j in range(n):
                z[j] = out[j] + h2 * k2[j]
            f(z, u, p, k3)
            jac(z, u, p, J, Fu, H)
            _stage_tangent(J, D2, h2, D3)
            for j in range(n):
                z[j] = out[j] + h * k3[j]
            f(z, u, p, k4)
            jac(z, u, p, J, Fu, H)
            _stage_tangent(J, D3, h, D4)
            for j in range(n):
                out[j] = out[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
            for a in range(n):  # J = I + h/6 (D1 + 2 D2 + 2 D3 + D4): this step's Jacobian
                for c in range(n):
                    J[a, c] = (1.0 if a == c else 0.0) + h6 * (D1[a, c] + 2.0 * D2[a, c] + 2.0 * D3[a, c] + D4[a, c])
            for a in range(n):  # F <- J F
                for c in range(n):
                    s = 0.0
                    for b in range(n):
                        s += J[a, b] * F[b, c]
                    T[a, c] = s
            for a in range(n):
                for c in range(n):
                    F[a, c] = T[a, c]

    return jit_if(flowjac, rows.jit)


@njit
def _stage_tangent(J: np.ndarray, Dprev: np.ndarray, c: float, out: np.ndarray) -> None:  # pragma: no cover
    """``out = J (I + c Dprev)``: the tangent of an RK4 stage."""
    n = J.shape[0]
    for a in range(n):
        for b in range(n):
            s = J[a, b]
            for q in range(n):
                s += c * (J[a, q] * Dprev[q, b])
            out[a, b] = s


def flow_jacobian(
    model: SDCModel, x: Any, u: Any, dt: float | None = None, substeps: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The RK4 flow ``Phi_dt(x, u)`` of one state and its exact Jacobian ``d Phi / dx``.

    :param model: the model (its row functions, ``dt``, ``substeps``).
    :param x: state ``(n,)``. :param u: action ``(m,)``, held over the interval.
    :param dt: interval in s (default ``model.dt``). :param substeps: RK4 steps (default the model's).
    :returns: ``x_next (n,)`` (equal to ``model.flow(x, u, dt, substeps)``) and ``F (n, n)``.
    """
    rows = model.rows()
    n, m, p = model.n_state, model.n_action, model.n_obs
    dt = model.dt if dt is None else float(dt)
    k = model.substeps if substeps is None else check_substeps(substeps)
    x = np.ascontiguousarray(x, dtype=np.float64).reshape(n)
    u = np.ascontiguousarray(u, dtype=np.float64).reshape(m)
    out, F = np.empty(n), np.empty((n, n))
    flow_jacobian_kernel(rows)(x, u, rows.params, dt / k, k, out, F, np.empty((5, n)), np.empty((6, n, n)),
                               np.zeros((n, m)), np.zeros((p, n)))
    return out, F


# ------------------------------------------------------------------------- covariance steps
@njit
def predict_covariance(P: np.ndarray, F: np.ndarray, Q: np.ndarray, T: np.ndarray) -> None:  # pragma: no cover
    """Covariance prediction ``P <- F P F' + Q`` in place (symmetrised); ``T (n, n)`` is scratch.

    Continuous EKF: the model part of eq. (10), line 3 over one sub-step (``F`` the
    flow's Jacobian, ``Q = W h``); discrete EKF: ``Q = Q_d``.
    """
    n = P.shape[0]
    for a in range(n):
        for c in range(n):
            s = 0.0
            for b in range(n):
                s += F[a, b] * P[b, c]
            T[a, c] = s
    for a in range(n):
        for c in range(a, n):
            s = 0.0
            for b in range(n):
                s += T[a, b] * F[c, b]
            v = s + 0.5 * (Q[a, c] + Q[c, a])
            P[a, c] = v
            P[c, a] = v


@njit
def joseph_update(  # pragma: no cover - compiled
    x: np.ndarray, P: np.ndarray, e: np.ndarray, H: np.ndarray, R: np.ndarray, PHt: np.ndarray, Sm: np.ndarray,
    Lc: np.ndarray, K: np.ndarray, T1: np.ndarray, T2: np.ndarray,
) -> bool:
    """Kalman measurement update in Joseph form, in place on ``x`` and ``P``.

    ``S = H P H' + R``, ``K = P H' S^{-1}`` (Cholesky of ``S``), ``x += K e``,
    ``P = (I - K H) P (I - K H)' + K R K'`` (symmetrised). Continuous EKF: the exact
    measurement part of eq. (10) over one sub-step, ``R = R_c / h``; discrete EKF: ``R``.

    :param x: prior mean ``(n,)``. :param P: prior covariance ``(n, n)``.
    :param e: innovation ``y - h(x)``, ``(p,)``. :param H: ``dh/dx`` at ``x``, ``(p, n)``.
    :param R: measurement covariance ``(p, p)``, PD.
    :param PHt, Sm, Lc, K, T1, T2: scratch ``(n, p)``, ``(p, p)``, ``(p, p)``, ``(n, p)``, ``(n, n)``, ``(n, n)``.
    :returns: ``False`` (``x``, ``P`` untouched) when ``S`` is not positive definite or not finite.
    """
    n, p = x.shape[0], e.shape[0]
    for a in range(n):
        for j in range(p):
            s = 0.0
            for b in range(n):
                s += P[a, b] * H[j, b]
            PHt[a, j] = s
    for i in range(p):
        for j in range(p):
            s = R[i, j]
            for b in range(n):
                s += H[i, b] * PHt[b, j]
            Sm[i, j] = s
    for j in range(p):  # Cholesky S = Lc Lc'
        s = Sm[j, j]
        for q in range(j):
            s -= Lc[j, q] * Lc[j, q]
        if not (s > 0.0 and math.isfinite(s)):
            return False
        d = math.sqrt(s)
        Lc[j, j] = d
        for i in range(j + 1, p):
            s = Sm[i, j]
            for q in range(j):
                s -= Lc[i, q] * Lc[j, q]
            Lc[i, j] = s / d
    for a in range(n):  # row a of K solves S k' = (P H')[a]' (S symmetric)
        for i in range(p):  # forward: Lc w = b
            s = PHt[a, i]
            for q in range(i):
                s -= Lc[i, q] * K[a, q]
            K[a, i] = s / Lc[i, i]
        for i in range(p - 1, -1, -1):  # backward: Lc' k = w
            s = K[a, i]
            for q in range(i + 1, p):
                s -= Lc[q, i] * K[a, q]
            K[a, i] = s / Lc[i, i]
    for a in range(n):
        s = 0.0
        for j in range(p):
            s += K[a, j] * e[j]
        x[a] += s
    for a in range(n):  # T1 = I - K H
        for c in range(n):
            s = 1.0 if a == c else 0.0
            for j in range(p):
                s -= K[a, j] * H[j, c]
            T1[a, c] = s
    for a in range(n):  # T2 = (I - K H) P
        for c in range(n):
            s = 0.0
            for b in range(n):
                s += T1[a, b] * P[b, c]
            T2[a, c] = s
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

    ``update(X (N, n), Pc (N, n, n), U (N, m), Y (N, p), miss (N,), active (N,), P (Np, k),
    QR (n^2 + p^2,), hm, ms, k, col, counts (N, C))``, ``QR`` the flattened ``Q (n, n)`` and
    ``R (p, p)`` (one argument: each array argument costs dispatch time): ``k`` times: predict the mean and
    ``F`` with ``ms`` RK4 steps of ``hm`` s (:func:`flow_jacobian_kernel`), ``P = F P F' + Q``
    (:func:`predict_covariance`), then, where a measurement is present, the Joseph update
    with ``C = dh/dx`` at the predicted mean and covariance ``R`` (:func:`joseph_update`).
    ``counts[i, col] += k`` when ``col >= 0``. A copy whose innovation covariance is not
    positive definite (only from overflow) gets a NaN estimate, which the base class reports.
    """
    hrow, jac = rows.h, rows.jac
    flowjac = flow_jacobian_kernel(rows)

    def update(X, Pc, U, Y, miss, active, P, QR, hm, ms, k, col, counts):  # pragma: no cover
        N, n = X.shape
        m, p = U.shape[1], Y.shape[1]
        Q = QR[:n * n].reshape((n, n))
        R = QR[n * n:].reshape((p, p))
        F = np.empty((n, n))
        work = np.empty((5, n))
        D = np.zeros((6, n, n))
        Fu = np.zeros((n, m))
        H = np.zeros((p, n))
        hx = np.empty(p)
        e = np.empty(p)
        PHt = np.empty((n, p))
        Sm = np.empty((p, p))
        Lc = np.zeros((p, p))
        K = np.empty((n, p))
        T1 = np.empty((n, n))
        T2 = np.empty((n, n))
        last = P.shape[0] - 1
        for i in range(N):
            if not active[i]:
                continue
            pi = P[min(i, last)]
            x, u, Pi = X[i], U[i], Pc[i]
            for _ in range(k):
                flowjac(x, u, pi, hm, ms, x, F, work, D, Fu, H)  # predict: x^- = Phi_h(x, u), F
                predict_covariance(Pi, F, Q, T1)  # P^- = F P F' + Q
                if not miss[i]:
                    hrow(x, pi, hx)
                    jac(x, u, pi, D[4], Fu, H)  # C = dh/dx at x^-
                    for j in range(p):
                        e[j] = Y[i, j] - hx[j]
                    if not joseph_update(x, Pi, e, H, R, PHt, Sm, Lc, K, T1, T2):
                        for j in range(n):
                            x[j] = np.nan
                        break
            if col >= 0:
                counts[i, col] += k

    return jit_if(update, rows.jit)


# ---------------------------------------------------------------------------------- filters
class _JosephKalmanFilter(Estimator):
    """Shared state and update of the two EKFs: ``_QR`` (the flattened per-step ``Q`` and ``R``),
    ``_hm``, ``_ms``, ``_k``, ``_col``."""

    _QR: np.ndarray
    _hm: float
    _ms: int
    _k: int
    _col: int = -1

    def _build_kernel(self) -> Any:
        return ekf_kernel(self.rows)

    def _reset(self, idx: np.ndarray, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        del seed
        N, n = self.num_envs, self.n_state
        if self._P is None or self._P.shape[0] != N:
            self._P = np.zeros((N, n, n))
        self._X[idx] = mean
        self._P[idx] = cov

    def _update(self, U: np.ndarray, Y: np.ndarray, miss: np.ndarray, active: np.ndarray) -> None:
        kern = self._kernel()
        if self._python:
            with np.errstate(all="ignore"):
                kern(self._X, self._P, U, Y, miss, active, self._params, self._QR, self._hm, self._ms, self._k,
                     self._col, self._counts)
        else:
            kern(self._X, self._P, U, Y, miss, active, self._params, self._QR, self._hm, self._ms, self._k,
                 self._col, self._counts)


class ExtendedKalmanFilter(_JosephKalmanFilter):
    """The paper's continuous-time EKF (eqs. 7-11) for one env or a batch.

    Each sample interval runs ``substeps`` sub-steps of ``h = dt / substeps``:
    predict the mean with the model's RK4 flow and the covariance with the
    flow's Jacobian, ``P^- = F P F' + W h``, then the exact measurement part of
    the Riccati equation, a Joseph-form update with covariance ``R_c / h``
    (see the module docstring for the equations and why this discretisation).
    ``cov`` is the propagated ``P``.

    **diagnostics**: ``steps``, ``missing_measurements``, ``substeps``.

    :param model: the SDC model (its ``f``, ``h`` and Jacobian rows).
    :param process_cov: process-noise intensity ``W`` ``(n, n)``, used directly;
        default ``model.process_cov * dt`` (matched to the env). Paper tuning ``0.1 I``.
    :param meas_cov: sampled-measurement covariance ``R`` ``(p, p)``; the filter
        uses ``R_c = R * dt``. Default ``model.meas_cov``. Paper tuning ``0.1``.
    :param substeps: sub-steps per sample interval, an integer in ``[1, MAX_SUBSTEPS]``
        (default 1: each part is exact, more sub-steps only refine their coupling).
    :param nan_policy: see :class:`~sdre_gym.estimators.base.Estimator`.
    :raises ValueError: on a bad option (naming it and its range).
    """

    name = "ekf"
    time_model = "continuous"
    counters = Estimator.counters + ("substeps",)

    def __init__(
        self,
        model: SDCModel,
        process_cov: Any = None,
        meas_cov: Any = None,
        *,
        substeps: int = 1,
        nan_policy: str = "skip",
    ) -> None:
        super().__init__(model, nan_policy=nan_policy)
        self.process_cov, self.meas_cov, self.meas_intensity = continuous_noise(model, process_cov, meas_cov)
        self.substeps = check_substeps(substeps)
        h = self.dt / self.substeps
        self._QR = np.concatenate([(self.process_cov * h).ravel(), (self.meas_intensity / h).ravel()])  # W h, R_c / h
        self._ms = model.substeps
        self._hm = h / self._ms
        self._k = self.substeps
        self._col = 2
        self._python = not self.rows.jit


class DiscreteExtendedKalmanFilter(_JosephKalmanFilter):
    """Discrete-time EKF on the RK4 flow: a paper-independent cross-check of the continuous EKF.

    Predict ``x^- = Phi_dt(x_hat, u)``, ``P^- = F P F' + Q_d`` with the exact
    Jacobian ``F`` of the RK4 flow (:func:`flow_jacobian`) and ``Q_d =
    process_cov dt^2``; then the Joseph-form update with ``C = dh/dx(x^-)`` and
    ``meas_cov``. On a linear model it is the discrete Kalman filter with
    ``Phi`` the RK4 transition matrix.

    :param model: the SDC model.
    :param process_cov: ``Sigma_w`` of the filter: covariance of the noise on
        the derivative, ``(n, n)``; the per-step covariance is
        ``process_cov * dt**2`` (the env's ``x_{k+1} = Phi + dt w``). Default
        ``model.process_cov`` (matched). Paper tuning ``0.1 I``.
    :param meas_cov: measurement covariance ``R`` ``(p, p)``, default ``model.meas_cov``.
    :param nan_policy: see :class:`~sdre_gym.estimators.base.Estimator`.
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
        self._QR = np.concatenate([(self.process_cov * self.dt**2).ravel(), self.meas_cov.ravel()])  # Q_d, R
        self._ms = model.substeps
        self._hm = self.dt / self._ms
        self._k = 1
        self._col = -1
        self._python = not self.rows.jit
