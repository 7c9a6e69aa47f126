"""Unscented Kalman filter with Merwe scaled sigma points on the model's RK4 flow (an extra baseline).

Not in the paper: a second discrete-time reference beside the particle filter, the equations of Wan and
van der Merwe (2000) as filterpy's ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints`` runs them
(``docs/estimators.md``, "The equations"), with repaired factorisations (:func:`chol_jitter`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from sdre_gym.estimators.base import Estimator, SeedLike, discrete_noise
from sdre_gym.kernels import (
    ModelRows,
    all_finite,
    chol_shifted,
    chol_solve_rows,
    flow_kernel,
    jit_if,
    kernel_factory,
    njit,
    residual_rows,
)
from sdre_gym.models.base import SDCModel
from sdre_gym.validation import check_real

__all__ = ["UnscentedKalmanFilter", "sigma_point_parameters", "merwe_weights", "chol_jitter", "sigma_points",
           "weighted_outer", "ukf_kernel"]

#: relative diagonal jitters tried, in order, by :func:`chol_jitter` (times ``trace / n``)
JITTERS: tuple[float, ...] = (1e-12, 1e-9, 1e-6, 1e-3, 1.0)
_JITTERS = np.array(JITTERS)


# ----------------------------------------------------------------------------- parameters
def sigma_point_parameters(alpha: Any, beta: Any, kappa: Any, n: int) -> tuple[float, float, float]:
    """Validated Merwe sigma-point parameters ``(alpha, beta, kappa)`` (floats) for ``n`` states.

    :param alpha: spread of the sigma points, in ``(0, 1]``.
    :param beta: prior-knowledge weight of the central point, in ``[0, inf)`` (2: optimal for Gaussians).
    :param kappa: secondary scaling, in ``(-n, inf)``; ``None`` means ``max(3 - n, 0)``.
    :param n: state dimension.
    :raises ValueError: naming the parameter and its range, or where ``alpha**2 (n + kappa)`` is not positive normal.
    """
    a = check_real(alpha, "alpha", "(0, 1]", lambda v: 0.0 < v <= 1.0, finite=True)
    b = check_real(beta, "beta", "[0, inf)", lambda v: v >= 0.0, finite=True)
    k = float(max(3 - n, 0)) if kappa is None else check_real(kappa, "kappa", f"(-n, inf) = ({-n}, inf)",
                                                              lambda v: n + v > 0.0, finite=True)
    spread = a**2 * (n + k)
    if not (math.isfinite(spread) and spread >= np.finfo(float).tiny and math.isfinite(0.5 / spread)):
        raise ValueError(f"alpha**2 * (n + kappa) must be a positive normal number, got {spread!r} "
                         f"(alpha={alpha!r}, kappa={kappa!r})")
    return a, b, k


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Mean and covariance weights of the ``2 n + 1`` Merwe scaled sigma points for ``n`` states and
    ``alpha, beta, kappa`` from :func:`sigma_point_parameters`, with the floating-point operations of
    filterpy's ``MerweScaledSigmaPoints``; returns ``(Wm (2n+1,), Wc (2n+1,), n + lambda)``."""
    lam = alpha**2 * (n + kappa) - n
    c = 0.5 / (n + lam)
    Wm = np.full(2 * n + 1, c)
    Wc = np.full(2 * n + 1, c)
    Wc[0] = lam / (n + lam) + (1 - alpha**2 + beta)
    Wm[0] = lam / (n + lam)
    return Wm, Wc, lam + n


# ------------------------------------------------------------------ model-independent helpers
@njit
def chol_jitter(M: np.ndarray, L: np.ndarray) -> int:  # pragma: no cover - compiled
    """Lower factor ``L (n, n)``, ``L L' = M``, of a symmetric ``M (n, n)``: :func:`~sdre_gym.kernels.chol_shifted`
    of ``M``, else of ``M + r (trace(M) / n) I`` for the first ``r`` of :data:`JITTERS` that works.
    Returns 0 (as is), 1 (jittered), 2 (``M`` not finite) or 3 (not factorable).
    """
    n = M.shape[0]
    trace = 0.0
    for i in range(n):
        for j in range(n):
            if not math.isfinite(M[i, j]):
                return 2
        trace += M[i, i]
    if chol_shifted(M, L, 0.0):
        return 0
    mean_var = trace / n
    if not mean_var > 0.0:
        return 3
    for r in _JITTERS:
        if chol_shifted(M, L, r * mean_var):
            return 1
    return 3


@njit
def sigma_points(x: np.ndarray, L: np.ndarray, sig: np.ndarray) -> None:  # pragma: no cover - compiled
    """Merwe sigma points ``sig (2n+1, n)``: ``x``, then ``x + L_j``, then ``x - L_j`` (``L_j`` the columns
    of ``L (n, n)``), in filterpy's order."""
    n = x.shape[0]
    for a in range(n):
        sig[0, a] = x[a]
    for j in range(n):
        for a in range(n):
            sig[1 + j, a] = x[a] + L[a, j]
            sig[1 + n + j, a] = x[a] - L[a, j]


@njit
def weighted_outer(D: np.ndarray, E: np.ndarray, Wc: np.ndarray, noise: np.ndarray, out: np.ndarray,
                   sym: bool) -> None:  # pragma: no cover - compiled
    """``out (d, e) = sum_s Wc_s D_s E_s' + noise`` for deviations ``D (2n+1, d)``, ``E (2n+1, e)``;
    with ``sym`` (``E`` is ``D``) the upper triangle is computed and mirrored (exactly symmetric)."""
    for a in range(D.shape[1]):
        for b in range(a if sym else 0, E.shape[1]):
            acc = 0.0
            for s in range(D.shape[0]):
                acc += Wc[s] * D[s, a] * E[s, b]
            out[a, b] = acc + noise[a, b]
            if sym:
                out[b, a] = out[a, b]


# failure codes written by the kernel into status[i]: 4 * stage + kind
_PRIOR, _PREDICTED, _INNOVATION, _UPDATED = 1, 2, 3, 4
_NOT_FINITE, _NOT_PSD, _UNRESOLVED = 1, 2, 3
_STAGES = ("", "prior estimate", "predicted estimate", "innovation covariance S", "updated estimate")
_KINDS = ("", "is not finite",
          "is not positive semi-definite (a diagonal jitter up to its mean variance did not make it factorable)",
          "has lost its covariance to rounding (a sigma-point offset vanishes in the rounding of a mean "
          "whose magnitude is too large for its variance)")


@njit
def _estimate_kind(x: np.ndarray, P: np.ndarray, spread: float) -> int:  # pragma: no cover - compiled
    """The failure kind of an estimate ``x (n,)``, ``P (n, n)``: 0 (none), ``_NOT_FINITE``, or ``_UNRESOLVED``
    where a component of positive variance does not move by its sigma-point offset ``sqrt(spread P_aa)``
    (the mean is so large that the offset is lost in its rounding: the transform would return noise)."""
    for a in range(x.shape[0]):
        if not math.isfinite(x[a]):
            return _NOT_FINITE
    if not all_finite(P):
        return _NOT_FINITE
    for a in range(x.shape[0]):
        v = spread * P[a, a]
        if v > 0.0 and x[a] + math.sqrt(v) == x[a]:
            return _UNRESOLVED
    return 0


@njit
def _factor_scaled(Pm: np.ndarray, spread: float, M: np.ndarray, L: np.ndarray) -> int:  # pragma: no cover
    """:func:`chol_jitter` of ``M = spread * Pm`` into ``L``; its code."""
    for a in range(Pm.shape[0]):
        for b in range(Pm.shape[1]):
            M[a, b] = spread * Pm[a, b]
    return chol_jitter(M, L)


@njit
def _fail(status: np.ndarray, i: int, stage: int, kind: int) -> bool:  # pragma: no cover - compiled
    """Record failure ``kind`` (0: none) at ``stage`` for copy ``i``; whether there was one."""
    if kind:
        status[i] = 4 * stage + kind
    return kind != 0


@njit
def _store(xs: np.ndarray, Ps: np.ndarray, x: np.ndarray, P: np.ndarray) -> None:  # pragma: no cover
    """``x[:] = xs``, ``P[:] = Ps`` (as loops: slice copies are slower in compiled code)."""
    for a in range(x.shape[0]):
        x[a] = xs[a]
        for b in range(x.shape[0]):
            P[a, b] = Ps[a, b]


# ------------------------------------------------------------------------------ the kernel
@kernel_factory
def ukf_kernel(rows: ModelRows) -> Callable[..., int]:
    """The UKF's one interval for a batch (``docs/estimators.md``, "The equations").

    ``ukf(X (N, n), P (N, n, n), U (N, m), Y (N, p), miss (N,), active (N,), params (Np, k), counts (N, C),
    W (2, 2n+1), spread, Qd (n, n), R (p, p), h, k, status (N,)) -> int``: ``W = (Wm, Wc)``, ``spread = n +
    lambda``, ``Qd`` the per-step process covariance, ``k`` RK4 steps of ``h`` s. Updates ``X``, ``P`` of the
    active copies in place (``miss[i]``: predict only), adds repairs to ``counts[i, 2]``, writes ``4 * stage
    + kind`` (0: none) into ``status[i]``; returns the number of failed copies (left as they were).
    """
    flow = flow_kernel(rows)
    hrow = rows.h
    res_y, res_x, mean_x = residual_rows(rows)

    def ukf(X, P, U, Y, miss, active, params, counts, W, spread, Qd, R, h, k, status):  # pragma: no cover
        N, n = X.shape
        p = Y.shape[1]
        ns = 2 * n + 1
        last = params.shape[0] - 1
        Wm, Wc = W[0], W[1]
        sig, sigh, D, Dz = np.empty((ns, n)), np.empty((ns, p)), np.empty((ns, n)), np.empty((ns, p))
        M, L, Pp, Pn = np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n))
        S, Ls, Pxz, K = np.empty((p, p)), np.empty((p, p)), np.empty((n, p)), np.empty((n, p))
        xp, xn, zp, r, nz = np.empty(n), np.empty(n), np.empty(p), np.empty(p), np.zeros((n, p))
        work = np.empty((5, n))
        failed = 0
        for i in range(N):
            status[i] = 0
            if not active[i]:
                continue
            x, Pi, u, pr = X[i], P[i], U[i], params[min(i, last)]
            # ---- predict: sigma points of N(x, P) through the RK4 flow, unscented transform + Qd
            code = _factor_scaled(Pi, spread, M, L)
            kind = _estimate_kind(x, Pi, spread) if code < 2 else code - 1  # x, P finite: only resolution
            if _fail(status, i, _PRIOR, kind):
                failed += 1
                continue
            counts[i, 2] += code
            sigma_points(x, L, sig)
            for s in range(ns):
                flow(sig[s], u, pr, h, k, sig[s], work)
            mean_x(sig, Wm, pr, xp)
            for s in range(ns):
                res_x(sig[s], xp, pr, D[s])
            weighted_outer(D, D, Wc, Qd, Pp, True)
            if miss[i]:  # no measurement: the prediction is the estimate
                if _fail(status, i, _PREDICTED, _estimate_kind(xp, Pp, spread)):
                    failed += 1
                else:
                    _store(xp, Pp, x, Pi)
                continue
            # ---- correct: sigma points of N(x-, P-) (regenerated) through h
            code = _factor_scaled(Pp, spread, M, L)
            kind = _estimate_kind(xp, Pp, spread) if code < 2 else code - 1
            if _fail(status, i, _PREDICTED, kind):
                failed += 1
                continue
            counts[i, 2] += code
            sigma_points(xp, L, sig)
            for s in range(ns):
                hrow(sig[s], pr, sigh[s])
            # z = sum_s Wm_s Z_s with each Z_s moved onto Z_0's branch (by the plain difference less
            # res_y: whole turns for an angle output, 0 otherwise); deviations and innovation by res_y
            for c in range(p):
                acc = 0.0
                for s in range(ns):
                    acc += Wm[s] * sigh[s, c]
                zp[c] = acc
            for s in range(ns):
                res_y(sigh[s], sigh[0], pr, r)
                for c in range(p):
                    zp[c] -= Wm[s] * ((sigh[s, c] - sigh[0, c]) - r[c])
            for s in range(ns):
                res_y(sigh[s], zp, pr, Dz[s])
                res_x(sig[s], xp, pr, D[s])
            weighted_outer(Dz, Dz, Wc, R, S, True)
            weighted_outer(D, Dz, Wc, nz, Pxz, False)
            res_y(Y[i], zp, pr, r)
            code = chol_jitter(S, Ls)
            if _fail(status, i, _INNOVATION, code - 1 if code >= 2 else 0):
                failed += 1
                continue
            counts[i, 2] += code
            chol_solve_rows(Ls, Pxz, K)  # K = P_xz S^{-1}, S = Ls Ls'
            for a in range(n):
                acc = xp[a]
                for c in range(p):
                    acc += K[a, c] * r[c]
                xn[a] = acc
            for a in range(n):
                for b in range(a, n):
                    acc = 0.0
                    for c in range(p):
                        acc += K[a, c] * Pxz[b, c]
                    Pn[a, b] = Pp[a, b] - acc
                    Pn[b, a] = Pn[a, b]
            if _fail(status, i, _UPDATED, _estimate_kind(xn, Pn, spread)):
                failed += 1
            else:
                _store(xn, Pn, x, Pi)
        return failed

    return jit_if(ukf, rows.jit)


# ------------------------------------------------------------------------------- the filter
class UnscentedKalmanFilter(Estimator):
    """Unscented Kalman filter (Merwe scaled sigma points) on the model's RK4 flow and measurement.

    One filter or a batch of copies; one kernel, compiled for compiled rows, else run as Python.
    Matches filterpy's ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints(n, alpha, beta,
    kappa)``, ``fx = model.flow``, ``hx = model.h``, ``Q = process_cov * dt**2``, ``R = meas_cov`` up
    to rounding; draws no random numbers. **diagnostics**: ``steps``, ``missing_measurements``,
    ``cov_repairs`` (jittered factorisations, up to three per step).

    :param model: the SDC model.
    :param process_cov: ``Sigma_w (n, n)`` in (state units / s)^2, symmetric PSD, the noise on the
        derivative (per step ``process_cov * dt**2``); default ``model.process_cov`` (paper: ``0.1 I``).
    :param meas_cov: measurement covariance ``R (p, p)``, symmetric PD, default ``model.meas_cov``.
    :param alpha: sigma-point spread, in ``(0, 1]`` (default 1: with ``kappa = 3 - n``, points
        ``sqrt(3)`` standard deviations out).
    :param beta: prior-knowledge weight, in ``[0, inf)``.
    :param kappa: secondary scaling, in ``(-n, inf)``, default ``max(3 - n, 0)``.
    :param nan_policy: see :class:`~sdre_gym.estimators.base.Estimator`.
    :raises ValueError: naming the parameter and its range.
    """

    name = "ukf"
    time_model = "discrete"
    counters = Estimator.counters + ("cov_repairs",)

    def __init__(
        self,
        model: SDCModel,
        process_cov: Any = None,
        meas_cov: Any = None,
        *,
        alpha: float = 1.0,
        beta: float = 2.0,
        kappa: float | None = None,
        nan_policy: str = "skip",
    ) -> None:
        super().__init__(model, nan_policy=nan_policy)
        n = self.n_state
        self.process_cov, self.meas_cov = discrete_noise(model, process_cov, meas_cov)
        self.alpha, self.beta, self.kappa = sigma_point_parameters(alpha, beta, kappa, n)
        Wm, Wc, spread = merwe_weights(n, self.alpha, self.beta, self.kappa)
        self._W = np.stack([Wm, Wc])
        self._spread = float(spread)
        self._Qd = np.ascontiguousarray(self.process_cov * self.dt**2)
        self._R = np.ascontiguousarray(self.meas_cov)
        self._h = self.dt / model.substeps
        self._k = int(model.substeps)
        self._status = np.zeros(1, dtype=np.int64)

    @property
    def mean_weights(self) -> np.ndarray:
        """Mean weights ``Wm (2n+1,)`` of the sigma points (a copy)."""
        return self._W[0].copy()

    @property
    def cov_weights(self) -> np.ndarray:
        """Covariance weights ``Wc (2n+1,)`` of the sigma points (a copy)."""
        return self._W[1].copy()

    def _build_kernel(self) -> Any:
        return ukf_kernel(self.rows)

    def _reset(self, idx: np.ndarray, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        super()._reset(idx, mean, cov, seed)  # the UKF draws no random numbers
        if self._status.shape[0] != self.num_envs:
            self._status = np.zeros(self.num_envs, dtype=np.int64)

    def _update(self, U: np.ndarray, Y: np.ndarray, miss: np.ndarray, active: np.ndarray) -> None:
        failed = self._kernel()(self._X, self._P, U, Y, miss, active, self._params, self._counts,
                                self._W, self._spread, self._Qd, self._R,
                                self._h, self._k, self._status)
        if failed:
            self._raise_failure(Y)

    def _raise_failure(self, Y: np.ndarray) -> None:
        bad = np.flatnonzero(self._status)
        i = int(bad[0])
        stage, kind = divmod(int(self._status[i]), 4)
        where = f"copies {bad[:10].tolist()} (first: copy {i})" if self.batched else "the filter"
        raise FloatingPointError(
            f"{type(self).__name__}: in {where} at step {int(self._counts[i, 0])}, the {_STAGES[stage]} "
            f"{_KINDS[kind]}; estimate before the step {self._X[i].tolist()}, measurement {Y[i].tolist()}. "
            "The failed copies keep the estimate from before the step; an outlying measurement or "
            "noise settings that let the filter diverge cause this: reset them"
        )
