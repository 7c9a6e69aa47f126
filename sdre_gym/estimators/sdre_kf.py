"""The SDRE Kalman filter: paper Sec. III-C, eqs. (14)-(16).

The filter is the steady-state Kalman-Bucy filter of the frozen SDC model, its
gain re-solved at the current estimate (eq. 15)::

    x_hat' = A(x_hat)(x_hat - x*) + B(x_hat) u + L(x_hat) (y - h(x_hat))      eq. (15), line 1
    L      = S C(x_hat)' R_c^{-1}                                            eq. (15), line 2
    0      = A S + S A' - S C' R_c^{-1} C S + W      (A, C at x_hat)          eq. (15), line 3

The paper writes ``A(x)``, ``C(x)``, ``K_f(x)`` at the *true* state ``x``,
which a filter does not know; here every matrix is evaluated at the estimate
``x_hat``. The paper also writes ``A(x) x_hat`` around the origin; with the
target ``x*`` the SDC form is ``A(x_hat)(x_hat - x*) + B(x_hat) u = f(x_hat, u)``
and ``h(x*) + C(x_hat)(x_hat - x*) = h(x_hat)`` (eq. 14, a valid factorisation).

**Discretisation.** The measurement ``y_{k+1}`` is held over the sample
interval, which is split into ``substeps`` equal sub-steps of ``h = dt /
substeps`` seconds. Line 1 of eq. (15) is the sum of a model part ``f(x_hat,
u)`` and a correction part ``L (y - h(x_hat))``; each sub-step solves the two
in turn (a Lie splitting), each *exactly* rather than with an Euler step:

1. *predict*: ``x^- = Phi_h(x_hat, u)``, the model's own RK4 flow over ``h``
   with ``u`` held (:func:`sdre_gym.kernels.flow_kernel`, with the model's
   ``substeps``): the same flow the simulator integrates, so a driven model
   is followed as the env moves it;
2. *gain*: ``S`` from the filter ARE (line 3) at ``x^-``, ``L = S C' R_c^{-1}``;
3. *correct*: the frozen correction ODE ``x' = L (y - h(x^-) - C (x - x^-))``
   has the closed-form solution over ``h``::

       x^+ = x^- + L h phi(C L h) (y - h(x^-)),      phi(Z) = Z^{-1} (I - e^{-Z})

   (:func:`phi_correction`). ``C L = C S C' R_c^{-1}`` has real eigenvalues
   ``>= 0``, so ``h phi(C L h)`` is bounded by ``h`` and by ``(C L)^{-1}``:
   the step is stable for any ``h``, however large the gain, and reduces to an
   Euler step only as ``h -> 0``.

With an explicit Euler step of line 1 instead, a large gain (a small
``R_c``) makes the correction overshoot and the filter diverge unless the
step is cut into many sub-steps, and Euler's truncation error of a driven
mean accumulates into a bias of the order of the filter's own error at the
paper's ``dt``. Both are gone with this splitting: on a linear model it is
as accurate as the exact discrete Kalman filter, and no adaptive sub-steps
are needed.

Noise: ``W = process_cov`` is the continuous-time process-noise *intensity*,
used directly; ``meas_cov = R`` is the covariance of the sampled measurement,
which stands for continuous-time noise of intensity ``R_c = R dt``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_gym.estimators.base import Estimator, SeedLike
from sdre_gym.estimators.continuous import check_substeps, continuous_noise
from sdre_gym.kernels import ModelRows, flow_kernel, jit_if, kernel_factory, njit
from sdre_gym.models.base import SDCModel
from sdre_gym.riccati import RiccatiError, kalman_gain, observer_companion_care_row

__all__ = [
    "SDREKalmanFilter",
    "filter_gain",
    "companion_filter_are",
    "general_filter_are",
    "phi_correction_scalar",
    "phi_correction",
    "pack_constants",
    "unpack_constants",
    "sdre_kf_kernels",
]

# counter columns (after the base class's "steps", "missing_measurements")
_SUBSTEPS, _HELD, _FAILURES, _AT_TARGET = 2, 3, 4, 5
_ARE_ERRORS = (np.linalg.LinAlgError, ValueError, ZeroDivisionError, FloatingPointError, OverflowError)


# ------------------------------------------------------------------------------- the steps
@njit
def filter_gain(S: np.ndarray, C: np.ndarray, Rc_inv: np.ndarray, L: np.ndarray) -> None:  # pragma: no cover
    """Filter gain, paper eq. (15), line 2: ``L = S C' R_c^{-1}``, written into ``L``.

    :param S: ARE solution ``(n, n)``. :param C: SDC output matrix ``(p, n)``.
    :param Rc_inv: inverse measurement intensity ``(p, p)``, s / (measurement units)^2.
    :param L: output, the gain ``(n, p)`` in 1/s per measurement unit.
    """
    n, p = S.shape[0], C.shape[0]
    for a in range(n):
        for j in range(p):
            s = 0.0
            for q in range(p):
                v = 0.0
                for b in range(n):
                    v += S[a, b] * C[q, b]
                s += v * Rc_inv[q, j]
            L[a, j] = s


@njit
def companion_filter_are(  # pragma: no cover - compiled
    A: np.ndarray, C: np.ndarray, W: np.ndarray, Rc: np.ndarray, S: np.ndarray
) -> bool:
    """Filter ARE, paper eq. (15), line 3, in closed form for ``A = [[0, 1], [a, c]]``, ``C = [g, 0]``.

    ``A S + S A' - S C' R_c^{-1} C S + W = 0`` through
    :func:`sdre_gym.riccati.observer_companion_care_row`.

    :param A: ``(2, 2)``. :param C: ``(1, 2)``. :param W: intensity ``(2, 2)``. :param Rc: ``(1, 1)``.
    :param S: output ``(2, 2)``, written only on success.
    :returns: ``True`` when the stabilising solution exists (``(A, C)`` detectable) and is finite.
    """
    ok, s11, s12, s22 = observer_companion_care_row(A[1, 0], A[1, 1], C[0, 0], W[0, 0], W[0, 1], W[1, 1], Rc[0, 0])
    if not (ok and math.isfinite(s11) and math.isfinite(s12) and math.isfinite(s22)):
        return False
    S[0, 0] = s11
    S[0, 1] = s12
    S[1, 0] = s12
    S[1, 1] = s22
    return True


def general_filter_are(A: np.ndarray, C: np.ndarray, W: np.ndarray, Rc: np.ndarray, S: np.ndarray) -> bool:
    """Filter ARE, paper eq. (15), line 3, for any ``(A, C)``: :func:`sdre_gym.riccati.kalman_gain`.

    Detectability of ``(A, C)`` is enough (no observability rank test): any pair
    whose ARE has a stabilising solution is accepted.

    :param A: ``(n, n)``. :param C: ``(p, n)``. :param W: intensity ``(n, n)``. :param Rc: ``(p, p)``.
    :param S: output ``(n, n)``, written only on success.
    :returns: ``True`` on success; ``False`` (never an exception) when there is no stabilising
        solution or the inputs are not finite.
    """
    if not (np.isfinite(A).all() and np.isfinite(C).all()):
        return False
    try:
        _, sol = kalman_gain(A, C, W, Rc, validate=False)
    except _ARE_ERRORS:
        return False
    if not np.isfinite(sol).all():
        return False
    S[...] = sol
    return True


@njit
def phi_correction_scalar(x: np.ndarray, S: np.ndarray, C: np.ndarray, L: np.ndarray, G: np.ndarray,
                          Gi: np.ndarray, e: np.ndarray, h: float) -> None:  # pragma: no cover
    """Exact correction over ``h`` s for one measurement (``p = 1``): see :func:`phi_correction`.

    ``x += L h phi(z) e`` with ``z = C L h`` and ``h phi(z) = (1 - e^{-z}) / (C L)``
    (``= h`` where ``C L = 0``), evaluated with ``expm1``; ``S``, ``G``, ``Gi`` are unused.
    """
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
    """Exact solution over ``h`` of the frozen correction ODE ``x' = L (e - C (x - x^-))``.

    The correction part of paper eq. (15), line 1, with ``C`` frozen at ``x^-``::

        x^+ = x^- + L h phi(C L h) e,     phi(Z) = Z^{-1} (I - e^{-Z}) = int_0^1 e^{-Z s} ds

    ``C L = C S C' R_c^{-1} = G M G^{-1}`` with ``R_c = G G'`` (Cholesky) and the
    symmetric PSD ``M = G^{-1} C S C' G^{-T} = V diag(mu) V'``, so
    ``h phi(C L h) = G V diag((1 - e^{-h mu}) / mu) V' G^{-1}`` (``h`` where ``mu = 0``).
    ``p = 1`` goes to :func:`phi_correction_scalar`.

    :param x: the predicted estimate ``x^- (n,)``, updated in place to ``x^+``.
    :param S: ARE solution ``(n, n)``. :param C: SDC output matrix at ``x^-``, ``(p, n)``.
    :param L: gain ``S C' R_c^{-1}``, ``(n, p)``.
    :param G: lower Cholesky factor of ``R_c``, ``(p, p)``. :param Gi: its inverse.
    :param e: innovation ``y - h(x^-)``, ``(p,)``. :param h: sub-step in s.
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
    """The filter's constant matrices in one flat array: ``W``, ``R_c``, ``R_c^{-1}``, ``G``, ``G^{-1}``.

    :param W: process-noise intensity ``(n, n)``. :param Rc: measurement intensity ``(p, p)``, PD.
    :returns: ``(n^2 + 4 p^2,)``; ``G`` is the lower Cholesky factor of ``R_c``.
    """
    G = np.linalg.cholesky(Rc)
    return np.ascontiguousarray(np.concatenate([M.ravel() for M in (W, Rc, np.linalg.inv(Rc), G, np.linalg.inv(G))]))


@njit
def unpack_constants(c: np.ndarray, n: int, p: int) -> tuple[np.ndarray, ...]:  # pragma: no cover
    """Views ``(W, R_c, R_c^{-1}, G, G^{-1})`` into an array from :func:`pack_constants`."""
    nn, pp = n * n, p * p
    W = c[0:nn].reshape((n, n))
    Rc = c[nn:nn + pp].reshape((p, p))
    Rc_inv = c[nn + pp:nn + 2 * pp].reshape((p, p))
    G = c[nn + 2 * pp:nn + 3 * pp].reshape((p, p))
    Gi = c[nn + 3 * pp:nn + 4 * pp].reshape((p, p))
    return W, Rc, Rc_inv, G, Gi


@kernel_factory
def sdre_kf_kernels(rows: ModelRows) -> tuple[Any, Any]:
    """The SDRE-KF's update and gain kernels for a model's rows.

    Compiled where the rows are compiled and the model declares the companion form
    (the ARE in closed form, :func:`companion_filter_are`); otherwise plain Python
    (the ARE through :func:`general_filter_are`, i.e. scipy/numpy).

    ``update(X (N, n), S (N, n, n), L (N, n, p), U (N, m), Y (N, p), miss (N,), active (N,),
    P (Np, k), consts, h, k, ms, counts (N, C))``: ``k`` sub-steps of ``h`` s, each predicting
    with ``ms`` RK4 steps; ``S``, ``L`` hold each copy's last valid ARE solution and gain.
    ``consts`` is :func:`pack_constants` ``(W, R_c, R_c^{-1}, G, G^{-1})`` (one argument
    instead of five: each array argument costs dispatch time).

    ``gains(X (k, n), idx (k,), P, consts, S (k, n, n), L (k, n, p), ok (k,), m)``: the ARE
    and gain at states ``X`` (copy ``idx[i]``'s parameters); ``ok[i]`` false where it fails.
    """
    sdc, hrow = rows.sdc, rows.h
    flow = flow_kernel(rows)
    compiled = rows.jit and rows.companion
    are = companion_filter_are if compiled else general_filter_are
    correct = phi_correction_scalar if compiled else phi_correction

    def update(X, S, L, U, Y, miss, active, P, consts, h, k, ms, counts):  # pragma: no cover
        N, n = X.shape
        m, p = U.shape[1], Y.shape[1]
        W, Rc, Rc_inv, G, Gi = unpack_constants(consts, n, p)
        A = np.zeros((n, n))
        B = np.zeros((n, m))
        C = np.zeros((p, n))
        work = np.empty((5, n))
        hx = np.empty(p)
        e = np.empty(p)
        hm = h / ms
        last = P.shape[0] - 1
        for i in range(N):
            if not active[i]:
                continue
            pi = P[min(i, last)]
            x, u, Si, Li = X[i], U[i], S[i], L[i]
            held = 0
            for _ in range(k):
                flow(x, u, pi, hm, ms, x, work)  # predict: the model part of eq. (15), line 1
                sdc(x, pi, A, B, C)
                if not are(A, C, W, Rc, Si):  # eq. (15), line 3 at the predicted estimate
                    held += 1  # Si keeps the last valid solution
                filter_gain(Si, C, Rc_inv, Li)  # eq. (15), line 2
                if not miss[i]:
                    hrow(x, pi, hx)
                    for j in range(p):
                        e[j] = Y[i, j] - hx[j]
                    correct(x, Si, C, Li, G, Gi, e, h)  # the correction part, solved exactly
            counts[i, _SUBSTEPS] += k
            if held:
                counts[i, _HELD] += 1
                counts[i, _FAILURES] += held

    def gains(X, idx, P, consts, S, L, ok, m):  # pragma: no cover
        K, n = X.shape
        p = L.shape[2]
        W, Rc, Rc_inv, _, _ = unpack_constants(consts, n, p)
        A = np.zeros((n, n))
        B = np.zeros((n, m))
        C = np.zeros((p, n))
        last = P.shape[0] - 1
        for i in range(K):
            pi = P[min(idx[i], last)]
            sdc(X[i], pi, A, B, C)
            ok[i] = are(A, C, W, Rc, S[i])
            if ok[i]:
                filter_gain(S[i], C, Rc_inv, L[i])

    return jit_if(update, compiled), jit_if(gains, compiled)


# ----------------------------------------------------------------------------------- filter
class SDREKalmanFilter(Estimator):
    """SDRE Kalman filter (paper eqs. 14-16) for one env or a batch.

    Each sample interval runs ``substeps`` sub-steps of ``h = dt / substeps``:
    predict with the model's RK4 flow, solve the filter ARE at the predicted
    estimate, and apply the exact solution of the frozen correction ODE
    (see the module docstring for the equations and why this discretisation).

    **Covariance.** ``cov`` is the ARE solution ``S`` at the estimate (at the
    predicted estimate of the last sub-step), *not* a propagated covariance:
    the filter has no covariance memory, which is why it recovers slowest from
    a large initial error. The ``cov`` given to :meth:`reset` is validated and
    otherwise ignored.

    **Detectability.** Any ``(A(x_hat), C(x_hat))`` whose filter ARE has a
    stabilising solution is accepted; the paper's observability condition
    (eq. 16) is sufficient but not needed (a Lorenz system measured in its
    first state is detectable, not observable, at the origin).

    **Fallback.** Where the ARE has no stabilising solution (or its solver
    fails) during an update, the filter *holds* the last valid solution ``S``
    and keeps evaluating the model, ``C`` and the gain ``L = S C' R_c^{-1}`` at
    the current estimate; ``riccati_failures`` counts such sub-steps and
    ``held_gain_steps`` the updates with at least one. At :meth:`reset` the
    ARE is solved at the prior mean; if that fails, at the target ``x*``
    (``reset_gain_at_target`` is then 1); if both fail,
    :class:`~sdre_gym.riccati.RiccatiError` is raised, so a valid gain always
    exists after a reset.

    **Speed.** For models with compiled rows in companion form (both paper
    systems) the update is one compiled kernel over the batch with the ARE in
    closed form; other models run the same kernel as Python, with the ARE
    through :func:`sdre_gym.riccati.kalman_gain`.

    **diagnostics**: ``steps``, ``missing_measurements``, ``substeps``,
    ``held_gain_steps``, ``riccati_failures``, ``reset_gain_at_target``.

    :param model: the SDC model.
    :param process_cov: process-noise intensity ``W`` ``(n, n)`` used directly
        in the ARE; default ``model.process_cov * dt`` (matched to the env).
        Paper tuning: ``0.1 I`` (see :func:`~sdre_gym.estimators.paper_tuning`).
    :param meas_cov: sampled-measurement covariance ``R`` ``(p, p)``; the filter
        uses ``R_c = R * dt``. Default ``model.meas_cov``. Paper tuning: ``0.1``.
    :param substeps: sub-steps per sample interval, an integer in
        ``[1, MAX_SUBSTEPS]`` (default 1: each part of the splitting is exact,
        so more sub-steps only refine the coupling of the two parts).
    :param nan_policy: see :class:`~sdre_gym.estimators.base.Estimator`.
    :raises ValueError: on a bad option (naming it and its range).
    """

    name = "sdre-kf"
    time_model = "continuous"
    counters = Estimator.counters + ("substeps", "held_gain_steps", "riccati_failures", "reset_gain_at_target")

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
        self._consts = pack_constants(self.process_cov, self.meas_intensity)
        self._h = self.dt / self.substeps
        self._ms = model.substeps
        rows = self.rows
        self._python = not (rows.jit and rows.companion)
        self._L: np.ndarray | None = None

    def _build_kernel(self) -> Any:
        return sdre_kf_kernels(self.rows)

    @property
    def gain(self) -> np.ndarray:
        """The filter gain ``L = S C' R_c^{-1}`` in use, ``(n, p)`` or ``(N, n, p)`` (a copy)."""
        if self._X is None or self._L is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) first")
        return self._L.copy() if self.batched else self._L[0].copy()

    def _gains_at(self, X: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k, n, p = X.shape[0], self.n_state, self.n_obs
        S, L, ok = np.zeros((k, n, n)), np.zeros((k, n, p)), np.zeros(k, dtype=bool)
        kern = self._kernel()[1]
        args = (np.ascontiguousarray(X), np.ascontiguousarray(idx, dtype=np.int64), self._params, self._consts,
                S, L, ok, self.n_action)
        if self._python:
            with np.errstate(all="ignore"):
                kern(*args)
        else:
            kern(*args)
        return S, L, ok

    def _reset(self, idx: np.ndarray, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        del cov, seed  # no propagated covariance, no randomness
        N, n, p = self.num_envs, self.n_state, self.n_obs
        S, L, ok = self._gains_at(mean, idx)
        bad = np.flatnonzero(~ok)
        if len(bad):
            target = np.broadcast_to(self.model.x_target, (len(bad), n))
            St, Lt, okt = self._gains_at(target, idx[bad])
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
            self._P = np.zeros((N, n, n))
            self._L = np.zeros((N, n, p))
        self._X[idx] = mean
        self._P[idx] = S
        self._L[idx] = L
        self._counts[idx, _AT_TARGET] = ~ok

    def _update(self, U: np.ndarray, Y: np.ndarray, miss: np.ndarray, active: np.ndarray) -> None:
        kern = self._kernel()[0]
        if self._python:
            with np.errstate(all="ignore"):
                kern(self._X, self._P, self._L, U, Y, miss, active, self._params, self._consts, self._h,
                     self.substeps, self._ms, self._counts)
        else:
            kern(self._X, self._P, self._L, U, Y, miss, active, self._params, self._consts, self._h,
                 self.substeps, self._ms, self._counts)
