"""The SDRE Kalman filter: paper Sec. III-C, eqs. (14)-(16).

The steady-state Kalman-Bucy filter of the frozen SDC model, its gain re-solved from the filter ARE at
the estimate every sub-step, with the exact solution of the frozen correction ODE; a discrete-time model
gets the discrete SDRE-KF (the filter DARE). The equations: ``docs/estimators.md``, "The equations".
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from sdre_gym.estimators.base import MAX_SUBSTEPS, Estimator, SeedLike, continuous_noise, discrete_noise
from sdre_gym.kernels import (
    ModelRows,
    flow_kernel,
    jit_if,
    kernel_factory,
    matmul,
    njit,
    quiet_if_python,
    residual_rows,
)
from sdre_gym.models.base import SDCModel
from sdre_gym.riccati import RiccatiError, discrete_kalman_gain, kalman_gain, observer_companion_care_row
from sdre_gym.validation import check_int

__all__ = ["SDREKalmanFilter", "filter_gain", "companion_filter_are", "solved_are", "phi_correction_scalar",
           "phi_correction", "pack_constants", "sdre_kf_kernels", "discrete_filter_gain", "discrete_correction"]

# counter columns (after the base class's "steps", "missing_measurements")
_SUBSTEPS, _HELD, _FAILURES, _AT_TARGET = 2, 3, 4, 5
_ARE_ERRORS = (np.linalg.LinAlgError, ValueError, ZeroDivisionError, FloatingPointError, OverflowError)


# ------------------------------------------------------------------------------- the steps
@njit(inline="always")
def filter_gain(S: np.ndarray, C: np.ndarray, Rc_inv: np.ndarray, L: np.ndarray,
                SCt: np.ndarray) -> None:  # pragma: no cover
    """Eq. (15), line 2: ``L (n, p) = S C' R_c^{-1}`` from ``S (n, n)``, ``C (p, n)``, ``R_c^{-1} (p, p)``
    (``SCt`` scratch)."""
    matmul(S, C, SCt, True)
    matmul(SCt, Rc_inv, L)


@njit(inline="always")
def companion_filter_are(A: np.ndarray, C: np.ndarray, W: np.ndarray, Rc: np.ndarray,
                         S: np.ndarray) -> bool:  # pragma: no cover - compiled
    """Eq. (15), line 3, in closed form (:func:`sdre_gym.riccati.observer_companion_care_row`) for a companion
    ``A (2, 2)``, ``C = [g, 0]``: the solution into ``S (2, 2)``; ``False`` where none is finite."""
    ok, s11, s12, s22 = observer_companion_care_row(A[1, 0], A[1, 1], C[0, 0], W[0, 0], W[0, 1], W[1, 1], Rc[0, 0])
    if not (ok and math.isfinite(s11) and math.isfinite(s12) and math.isfinite(s22)):
        return False
    S[0, 0], S[0, 1], S[1, 0], S[1, 1] = s11, s12, s12, s22
    return True


def solved_are(solve: Any, A: np.ndarray, C: np.ndarray, W: np.ndarray, R: np.ndarray, S: np.ndarray) -> bool:
    """The filter ARE for any ``A (n, n)``, ``C (p, n)``: ``S[...] = solve(A, C, W, R)[1]`` and ``True``.

    ``solve`` is :func:`sdre_gym.riccati.kalman_gain` (eq. 15, line 3) or, for a discrete model,
    :func:`sdre_gym.riccati.discrete_kalman_gain`. ``False`` (never an exception, ``S`` untouched)
    where the inputs or the solution are not finite or there is no stabilising solution.
    """
    if not (np.isfinite(A).all() and np.isfinite(C).all()):
        return False
    try:
        _, sol = solve(A, C, W, R, validate=False)
    except _ARE_ERRORS:
        return False
    if not np.isfinite(sol).all():
        return False
    S[...] = sol
    return True


def discrete_filter_gain(S: np.ndarray, C: np.ndarray, R: np.ndarray, L: np.ndarray, SCt: np.ndarray) -> None:
    """The discrete SDRE-KF's gain ``L (n, p) = S C' (C S C' + R)^{-1}`` from the predicted
    covariance ``S (n, n)``, ``C (p, n)`` and ``R (p, p)``; ``SCt (n, p)`` is scratch."""
    SCt[...] = S @ C.T
    L[...] = np.linalg.solve(C @ SCt + R, SCt.T).T


def discrete_correction(x: np.ndarray, S: np.ndarray, C: np.ndarray, L: np.ndarray, G: np.ndarray,
                        Gi: np.ndarray, e: np.ndarray, h: float) -> None:
    """The discrete SDRE-KF's correction ``x += L e`` (:func:`phi_correction`'s arguments, most unused)."""
    x += L @ e


@njit(inline="always")
def phi_correction_scalar(x: np.ndarray, S: np.ndarray, C: np.ndarray, L: np.ndarray, G: np.ndarray,
                          Gi: np.ndarray, e: np.ndarray, h: float) -> None:  # pragma: no cover
    """:func:`phi_correction` for ``p = 1``: ``x += L (1 - e^{-h C L}) / (C L) e`` (``L h e`` where ``C L = 0``)."""
    n = x.shape[0]
    cl = 0.0
    for a in range(n):
        cl += C[0, a] * L[a, 0]
    z = h * cl
    coef = h if z == 0.0 else -math.expm1(-z) / cl
    step = coef * e[0]
    for a in range(n):
        x[a] += L[a, 0] * step


def phi_correction(x: np.ndarray, S: np.ndarray, C: np.ndarray, L: np.ndarray, G: np.ndarray,
                   Gi: np.ndarray, e: np.ndarray, h: float) -> None:
    """Exact solution over ``h`` s of the frozen correction ODE ``x' = L (e - C (x - x^-))``, in place.

    ``x^+ = x^- + L h phi(C L h) e`` for the prediction ``x (n,)``, the ARE solution ``S (n, n)``
    and ``C (p, n)`` at ``x^-``, the gain ``L (n, p)``, the innovation ``e (p,)``, ``G G' = R_c``
    (lower) and ``Gi = G^{-1}``, through the eigenvalues of ``M = G^{-1} C S C' G^{-T}``
    (``docs/estimators.md``, "SDRE-KF").
    """
    if C.shape[0] == 1:
        phi_correction_scalar(x, S, C, L, G, Gi, e, h)
        return
    GiC = Gi @ C
    M = GiC @ S @ GiC.T
    M = 0.5 * (M + M.T)
    if not np.isfinite(M).all():
        x[:] = np.nan
        return
    try:
        mu, V = np.linalg.eigh(M)
    except np.linalg.LinAlgError:
        x[:] = np.nan
        return
    z = h * mu
    coef = np.full_like(mu, h)
    nz = z != 0.0
    coef[nz] = -np.expm1(-z[nz]) / mu[nz]
    x += L @ (G @ (V @ (coef * (V.T @ (Gi @ e)))))


# ------------------------------------------------------------------------------- the kernel
def pack_constants(W: np.ndarray, Rc: np.ndarray) -> np.ndarray:
    """``W (n, n)``, ``R_c (p, p)`` (PD), ``R_c^{-1}``, ``G`` (lower, ``G G' = R_c``) and ``G^{-1}``
    as one kernel argument ``(5, q, q)``, ``q = max(n, p)``, each in the top-left corner of its slice."""
    n, p = W.shape[0], Rc.shape[0]
    G = np.linalg.cholesky(Rc)
    out = np.zeros((5, max(n, p), max(n, p)))
    out[0, :n, :n] = W
    for j, M in enumerate((Rc, np.linalg.inv(Rc), G, np.linalg.inv(G)), start=1):
        out[j, :p, :p] = M
    return out


@kernel_factory
def sdre_kf_kernels(rows: ModelRows) -> tuple[Any, Any]:
    """The SDRE-KF's update and gain kernels: compiled for compiled rows in companion form, else Python
    (:func:`solved_are`); a discrete-time model's in Python (the DARE, :func:`discrete_filter_gain`,
    :func:`discrete_correction`; ``consts`` hold ``Q_d`` and ``R``, ``h`` and ``ms`` are unused).

    ``update(X (N, n), S (N, n, n), L (N, n, p), U (N, m), Y (N, p), miss (N,), active (N,), P (Np, k),
    consts, h, k, ms, counts (N, C))``: ``k`` sub-steps of ``h`` s, each predicting every copy with
    ``ms`` RK4 steps, then running ``gain(X, S, L, Y, miss, active, P, consts, h, held (N,), m)``: at
    each active ``X[i]`` the ARE into ``S[i]`` (``held[i] += 1`` where it fails: ``S[i]`` keeps the
    last valid solution), the gain into ``L[i]`` and, unless ``miss[i]``, the exact correction.
    """
    sdc, hrow = rows.sdc, rows.h
    flow = flow_kernel(rows)
    res_y = residual_rows(rows)[0]
    discrete = rows.discrete
    compiled = rows.jit and rows.companion and not discrete
    if discrete:
        are = functools.partial(solved_are, discrete_kalman_gain)
        gain_of, correct, gslot = discrete_filter_gain, discrete_correction, 1
    else:
        are = companion_filter_are if compiled else functools.partial(solved_are, kalman_gain)
        correct = phi_correction_scalar if compiled else phi_correction
        gain_of, gslot = filter_gain, 2  # L = S C' R_c^{-1}
    n_c, m_c, p_c = rows.dims or (0, 0, 0)  # constants where declared: the compiled loops unroll

    def gain(X, S, L, Y, miss, active, P, consts, h, held, m):  # pragma: no cover
        N, n, p = X.shape[0], n_c or X.shape[1], p_c or Y.shape[1]
        W, Rc, Rg = consts[0, :n, :n], consts[1, :p, :p], consts[gslot, :p, :p]
        G, Gi = consts[3, :p, :p], consts[4, :p, :p]
        A, B, C = np.zeros((n, n)), np.zeros((n, m)), np.zeros((p, n))
        # each copy is worked on in local arrays of the declared sizes, and the parameter row is
        # picked once: compiled, the loops then have constant bounds (views of the batch are slower)
        x, Si, Li, SCt = np.empty(n), np.empty((n, n)), np.empty((n, p)), np.empty((n, p))
        hx, e = np.empty(p), np.empty(p)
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
                    Si[a, b] = S[i, a, b]
            sdc(x, prm, A, B, C)
            if not are(A, C, W, Rc, Si):  # eq. (15), line 3
                held[i] += 1
            gain_of(Si, C, Rg, Li, SCt)  # eq. (15), line 2
            if not miss[i]:  # the correction part of eq. (15), line 1, solved exactly
                hrow(x, prm, hx)
                res_y(Y[i], hx, prm, e)  # the innovation y - h(x^-)
                correct(x, Si, C, Li, G, Gi, e, h)
            for a in range(n):
                X[i, a] = x[a]
                for b in range(n):
                    S[i, a, b] = Si[a, b]
                for j in range(p):
                    L[i, a, j] = Li[a, j]

    gain_inline = jit_if(gain, compiled, inline=True)

    def update(X, S, L, U, Y, miss, active, P, consts, h, k, ms, counts):  # pragma: no cover
        N, n, m = X.shape[0], n_c or X.shape[1], m_c or U.shape[1]
        x, u, work = np.empty(n), np.empty(m), np.empty((5, n))
        held = np.zeros(N, dtype=np.int64)
        hm = h / ms
        per_copy = P.shape[0] > 1
        prm = P[0]
        for _ in range(k):
            for i in range(N):  # predict every copy: the model part of eq. (15), line 1
                if not active[i]:
                    continue
                if per_copy:
                    prm = P[i]
                for a in range(n):
                    x[a] = X[i, a]
                for j in range(m):
                    u[j] = U[i, j]
                flow(x, u, prm, hm, ms, x, work)
                for a in range(n):
                    X[i, a] = x[a]
            gain_inline(X, S, L, Y, miss, active, P, consts, h, held, m)
        for i in range(N):
            if active[i]:
                counts[i, _SUBSTEPS] += k
                if held[i]:
                    counts[i, _HELD] += 1
                    counts[i, _FAILURES] += held[i]

    return quiet_if_python(update, compiled), quiet_if_python(gain, compiled)


# ----------------------------------------------------------------------------------- filter
class SDREKalmanFilter(Estimator):
    """SDRE Kalman filter (paper eqs. 14-16) for one env or a batch (``docs/estimators.md``, "The equations").

    ``cov`` is the ARE solution ``S`` at the estimate (the last sub-step's prediction), *not* a
    propagated covariance (without that memory the filter recovers slowest from a large initial
    error); the ``cov`` given to :meth:`reset` is only validated. Detectability of ``(A(x_hat),
    C(x_hat))`` is enough: the paper's observability condition (eq. 16) is sufficient, not needed.
    On a :class:`~sdre_gym.models.DiscreteModel` it is the discrete SDRE-KF, and ``cov`` the DARE's
    steady-state predicted covariance.

    **Fallback.** Where the ARE fails during an update, the filter *holds* the last valid ``S`` and
    keeps evaluating the model, ``C`` and ``L`` at the estimate (``riccati_failures`` counts such
    sub-steps, ``held_gain_steps`` the updates with one). At :meth:`reset` the ARE is solved at the
    prior mean, else at the target ``x*`` (``reset_gain_at_target`` = 1), else
    :class:`~sdre_gym.riccati.RiccatiError` is raised.

    **diagnostics**: ``steps``, ``missing_measurements``, ``substeps``, ``held_gain_steps``,
    ``riccati_failures``, ``reset_gain_at_target``.

    :param model: the SDC model.
    :param process_cov: intensity ``W (n, n)``, default ``model.process_cov * dt`` (matched); paper
        tuning ``0.1 I`` (:func:`~sdre_gym.estimators.paper_tuning`). A discrete model: ``Sigma_w``, as
        for the discrete filters (``Q_d = process_cov * dt**2``, default ``model.process_cov``).
    :param meas_cov: sampled-measurement covariance ``R (p, p)``, used as ``R_c = R * dt`` (a discrete
        model: as is); default ``model.meas_cov``; paper tuning ``0.1``.
    :param substeps: sub-steps per interval, an integer in ``[1, MAX_SUBSTEPS]`` (default 1: each part
        of the splitting is exact; more refine their coupling); 1 for a discrete model.
    :param nan_policy: see :class:`~sdre_gym.estimators.base.Estimator`.
    :raises ValueError: on a bad option (naming it and its range).
    """

    name = "sdre-kf"
    time_model = "continuous"
    counters = Estimator.counters + ("substeps", "held_gain_steps", "riccati_failures", "reset_gain_at_target")

    def __init__(self, model: SDCModel, process_cov: Any = None, meas_cov: Any = None, *, substeps: int = 1,
                 nan_policy: str = "skip") -> None:
        super().__init__(model, nan_policy=nan_policy)
        self.substeps = check_int(substeps, "substeps", 1, MAX_SUBSTEPS, integral_float=False)
        if self.rows.discrete:
            if self.substeps != 1:
                raise ValueError(f"substeps must be 1 for a discrete-time model ({model!r}), got {substeps!r}")
            self.process_cov, self.meas_cov = discrete_noise(model, process_cov, meas_cov)
            #: the measurement covariance the gain uses (``R`` itself for a discrete model)
            self.meas_intensity = self.meas_cov
            self._consts = pack_constants(self.process_cov * self.dt**2, self.meas_cov)  # Q_d, R
        else:
            self.process_cov, self.meas_cov, self.meas_intensity = continuous_noise(model, process_cov, meas_cov)
            self._consts = pack_constants(self.process_cov, self.meas_intensity)
        self._h = self.dt / self.substeps
        self._ms = model.substeps
        self._L: np.ndarray | None = None

    def _build_kernel(self) -> Any:
        return sdre_kf_kernels(self.rows)

    @property
    def gain(self) -> np.ndarray:
        """The filter gain ``L = S C' R_c^{-1}`` in use (a discrete model's ``S C' (C S C' + R)^{-1}``),
        ``(n, p)`` or ``(N, n, p)`` (a copy)."""
        return self._view(self._L)

    def _gains_at(self, X: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ARE solutions ``S (k, n, n)``, gains ``L (k, n, p)`` and success flags ``(k,)`` at
        states ``X (k, n)`` of copies ``idx (k,)``."""
        k, n, p = X.shape[0], self.n_state, self.n_obs
        S, L, held = np.zeros((k, n, n)), np.zeros((k, n, p)), np.zeros(k, dtype=np.int64)
        P = self._params[np.minimum(idx, len(self._params) - 1)]
        self._kernel()[1](np.array(X), S, L, np.zeros((k, p)), np.ones(k, dtype=bool), np.ones(k, dtype=bool), P,
                          self._consts, self._h, held, self.n_action)
        return S, L, held == 0

    def _reset(self, idx: np.ndarray, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        del cov, seed  # no propagated covariance, no randomness
        N, n, p = self.num_envs, self.n_state, self.n_obs
        S, L, ok = self._gains_at(mean, idx)
        bad = np.flatnonzero(~ok)
        if len(bad):
            St, Lt, okt = self._gains_at(np.broadcast_to(self.model.x_target, (len(bad), n)), idx[bad])
            if not okt.all():
                if len(idx) == N:
                    self._X = None  # nothing valid to start from: the filter needs a new reset
                where = f"copies {idx[bad].tolist()[:10]}" if self.batched else "the prior mean"
                raise RiccatiError(
                    f"{type(self).__name__}: the filter ARE has no stabilising solution (the pair "
                    f"(A(x), C(x)) is not detectable, or the solver failed) both at {where} and at the "
                    f"target {self.model.x_target.tolist()}; the filter has no gain to start from"
                )
            S[bad], L[bad] = St, Lt
        if self._P is None or self._P.shape[0] != N:
            self._P, self._L = np.zeros((N, n, n)), np.zeros((N, n, p))
        self._X[idx], self._P[idx], self._L[idx] = mean, S, L
        self._counts[idx, _AT_TARGET] = ~ok

    def _update(self, U: np.ndarray, Y: np.ndarray, miss: np.ndarray, active: np.ndarray) -> None:
        self._kernel()[0](self._X, self._P, self._L, U, Y, miss, active, self._params, self._consts, self._h,
                          self.substeps, self._ms, self._counts)
