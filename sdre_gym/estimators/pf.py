"""Particle filter: the paper's bootstrap filter (Sec. III-B, eqs. 12-13) with a regulariser that keeps the
posterior's first two moments; one step per copy in :func:`pf_kernel`, weights in log space. The step list:
``docs/estimators.md``, "The equations"; the rules: :class:`ParticleFilter`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numba.typed import List as TypedList

from sdre_gym.estimators.base import Estimator, SeedLike, discrete_noise
from sdre_gym.kernels import (
    ModelRows,
    chol_psd,
    chol_solve_rows,
    flow_kernel,
    jit_if,
    kernel_factory,
    matmul,
    njit,
    quiet_if_python,
    residual_rows,
)
from sdre_gym.models.base import SDCModel
from sdre_gym.validation import check_int, check_real

__all__ = ["ParticleFilter", "pf_kernel", "heun_kernel", "systematic_resample", "kernel_bandwidth",
           "INTEGRATORS", "LOG_WEIGHT_FLOOR", "MAX_INFLATION"]

# counter columns (after the base class's "steps", "missing_measurements")
_RESAMPLES, _DEAD, _SKIPPED, _RECOVERIES = 2, 3, 4, 5
#: log-weights this far below the largest give weight 0 (see :func:`_normalise`)
LOG_WEIGHT_FLOOR = -300.0
#: the largest covariance inflation a recovery applies (see ``ParticleFilter``, "Lost track")
MAX_INFLATION = 1e12
#: the particle propagations ``ParticleFilter(integrator=...)`` offers
INTEGRATORS = ("rk4", "heun")


# ------------------------------------------------------------------- model-independent helpers
def kernel_bandwidth(n_particles: int, n_state: int) -> float:
    """Silverman's optimal Gaussian-kernel bandwidth ``(4 / (P (n + 2)))^(1 / (n + 4))`` for ``P = n_particles``
    and ``n = n_state`` (Musso, Oudjane and Le Gland, 2001), in units of the cloud's spread."""
    return (4.0 / (n_particles * (n_state + 2))) ** (1.0 / (n_state + 4))


@njit
def systematic_resample(w: np.ndarray, u0: float, idx: np.ndarray) -> None:  # pragma: no cover - compiled
    """Systematic resampling of weights ``w (P,)`` with one uniform ``u0`` in ``[0, 1)``, into ``idx (P,)``
    (as ``np.searchsorted(np.cumsum(w), (u0 + j) / P, side="right")`` and filterpy's): ``idx[j]`` is the
    first ``i`` with ``(u0 + j) / P < w[0] + ... + w[i]``, never beyond the last particle of positive weight.
    """
    P = w.shape[0]
    last = P - 1
    while last > 0 and not w[last] > 0.0:
        last -= 1
    i = 0
    c = w[0]
    for j in range(P):
        pos = (u0 + j) / P
        while pos >= c and i < last:
            i += 1
            c += w[i]
        idx[j] = i


@njit
def _draw_affine(mean: np.ndarray, L: np.ndarray, z: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover
    """``out[j] = mean + L z[j]`` for standard normals ``z (P, n)``, ``L`` lower triangular ``(n, n)``."""
    for j in range(z.shape[0]):
        for r in range(mean.shape[0]):
            s = mean[r]
            for c in range(r + 1):
                s += L[r, c] * z[j, c]
            out[j, r] = s


@njit
def _normalise(lw: np.ndarray, w: np.ndarray) -> None:  # pragma: no cover
    """``lw <- lw - max(lw)`` (finite maximum required) and ``w = exp(lw) / sum(exp(lw))``; a
    particle below :data:`LOG_WEIGHT_FLOOR` gets weight 0 (its log-weight is kept)."""
    mx = -math.inf
    for j in range(lw.shape[0]):
        if lw[j] > mx:
            mx = lw[j]
    tot = 0.0
    for j in range(lw.shape[0]):
        v = lw[j] - mx
        lw[j] = v
        w[j] = math.exp(v) if v > LOG_WEIGHT_FLOOR else 0.0
        tot += w[j]
    for j in range(lw.shape[0]):
        w[j] = w[j] / tot


@njit
def _factor(cov: np.ndarray, L: np.ndarray) -> None:  # pragma: no cover
    """A lower factor ``L L' = cov`` of a PSD ``cov``; if rounding made it indefinite, the clipped diagonal's root."""
    if not chol_psd(cov, L):
        L[:] = 0.0
        for r in range(cov.shape[0]):
            L[r, r] = math.sqrt(max(cov[r, r], 0.0))


@njit
def _spd_solve(A: np.ndarray, B: np.ndarray, L: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover
    """``out = A^{-1} B`` for an SPD ``A (p, p)`` and ``B (p, k)`` (Cholesky factor into ``L``)."""
    chol_psd(A, L)
    chol_solve_rows(L, B.T, out.T)  # column c of out solves A x = B[:, c]


@njit
def _inflation(Sh: np.ndarray, R: np.ndarray, r: np.ndarray) -> float:  # pragma: no cover
    """The smallest ``lam`` in ``[1, MAX_INFLATION]`` with ``r' (lam Sh + R)^{-1} r <= p`` (``Sh = H S H'``),
    by bisection on ``log lam``."""
    p = r.shape[0]
    A, L, v = np.empty((p, p)), np.empty((p, p)), np.empty((p, 1))

    def nis(lam: float) -> float:  # r' (lam Sh + R)^{-1} r
        for a in range(p):
            for b in range(p):
                A[a, b] = lam * Sh[a, b] + R[a, b]
            v[a, 0] = r[a]
        _spd_solve(A, v.copy(), L, v)
        s = 0.0
        for a in range(p):
            s += r[a] * v[a, 0]
        return s

    if nis(1.0) <= p:
        return 1.0
    hi = math.log(MAX_INFLATION)
    if nis(MAX_INFLATION) >= p:
        return MAX_INFLATION
    lo = 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if nis(math.exp(mid)) > p:
            lo = mid
        else:
            hi = mid
    return math.exp(hi)


@njit
def _reseed_gaussian(m: np.ndarray, S: np.ndarray, H: np.ndarray, R: np.ndarray, r: np.ndarray,
                     ma: np.ndarray, Sa: np.ndarray) -> None:  # pragma: no cover
    """The inflated Kalman update of a lost cloud: ``lam`` from :func:`_inflation`, ``S_l = lam S``,
    ``K = S_l H' (H S_l H' + R)^{-1}``, ``ma = m + K r``, ``Sa = S_l - K H S_l`` (symmetrised)."""
    n, p = m.shape[0], r.shape[0]
    HS, Sh = np.empty((p, n)), np.empty((p, p))
    matmul(H, S, HS)
    matmul(HS, H, Sh, True)
    for a in range(p):
        for b in range(a):
            Sh[b, a] = Sh[a, b]
    lam = _inflation(Sh, R, r)
    A = lam * Sh + R
    HSl = lam * HS
    Kt = np.empty((p, n))  # K' = A^{-1} H S_l
    _spd_solve(A, HSl, np.empty((p, p)), Kt)
    for a in range(n):
        s = m[a]
        for b in range(p):
            s += Kt[b, a] * r[b]
        ma[a] = s
        for b in range(n):
            s = lam * S[a, b]
            for q in range(p):
                s -= Kt[q, a] * HSl[q, b]
            Sa[a, b] = s
    for a in range(n):
        for b in range(a):
            Sa[a, b] = Sa[b, a] = 0.5 * (Sa[a, b] + Sa[b, a])


# ---------------------------------------------------------------------------------- the kernel
@kernel_factory
def heun_kernel(rows: ModelRows) -> Callable[..., None]:
    """Heun's method in place: ``k`` steps of ``h`` s, ``x <- x + h/2 (f(x) + f(x + h f(x)))``.
    ``heun(x (n,), u (m,), p, h, k, k1 (n,), k2 (n,), z (n,))``; ``k1``, ``k2``, ``z`` scratch."""
    f = rows.f
    n_const = rows.dims[0] if rows.dims is not None else 0

    def heun(x, u, p, h, k, k1, k2, z):  # pragma: no cover - compiled or run as is
        n = n_const if n_const else x.shape[0]  # a constant where the rows declare it: loops unroll
        h2 = 0.5 * h
        for _ in range(k):
            f(x, u, p, k1)
            for r in range(n):
                z[r] = x[r] + h * k1[r]
            f(z, u, p, k2)
            for r in range(n):
                x[r] = x[r] + h2 * (k1[r] + k2[r])

    return jit_if(heun, rows.jit)


@kernel_factory
def moments_kernel(rows: ModelRows) -> Callable[..., float]:
    """``moments(X (P, n), w (P,), p, mean (n,), cov (n, n), d (n,)) -> ESS``: ``mean = mean_x(X, w)``,
    ``cov = sum_j w_j d_j d_j'``, ``d_j = res_x(X_j, mean)``, over particles of positive weight
    (exactly symmetric), and ``1 / sum w^2``; ``d`` scratch, every particle finite."""
    _, res_x, mean_x = residual_rows(rows)

    def moments(X, w, p, mean, cov, d):  # pragma: no cover - compiled or run as is
        P, n = X.shape
        mean_x(X, w, p, mean)
        s2 = 0.0
        for r in range(n):
            for c in range(n):
                cov[r, c] = 0.0
        for j in range(P):
            wj = w[j]
            if wj > 0.0:
                s2 += wj * wj
                res_x(X[j], mean, p, d)
                for r in range(n):
                    for c in range(r + 1):
                        cov[r, c] += wj * d[r] * d[c]
        for r in range(n):
            for c in range(r):
                cov[c, r] = cov[r, c]
        return 1.0 / s2

    return jit_if(moments, rows.jit, inline=True)


@kernel_factory
def pf_kernel(rows: ModelRows, integrator: str) -> Callable[..., int]:
    """The particle filter's step for a batch of copies (the rules are :class:`ParticleFilter`'s).

    ``step(X (N, P, n), LW (N, P), W (N, P), U (N, m), Y (N, p), miss (N,), active (N,), P (Np, k),
    gens, cfg, Lq (n, n), Qd (n, n), G (p, p), R (p, p), box (2, n), counts (N, C), streak (N,),
    M (N, n), C (N, n, n), ESS (N,), buf (P, n)) -> int``: particles, log-weights (maximum 0) and
    weights in place; copy ``i`` uses parameter row ``min(i, Np - 1)`` and generator ``gens[i]``;
    ``cfg = (h_sub (s), substeps, resample_threshold, min_log_likelihood, a, h, recover_after)``;
    ``Lq Lq' = Qd = dt^2 Sigma_w``; ``G' G = R^{-1}``; ``streak`` the consecutive degenerate
    corrections; ``M``, ``C``, ``ESS`` the estimate. Returns ``-1``, or the first copy whose
    particles all died (its state is then undefined).
    """
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    use_heun = integrator == "heun" and not rows.discrete
    rk4, heun, moments = flow_kernel(rows), heun_kernel(rows), moments_kernel(rows)
    res_y, res_x, _ = residual_rows(rows)
    hrow, jac = rows.h, rows.jac
    n_const, p_const = (rows.dims[0], rows.dims[2]) if rows.dims is not None else (0, 0)

    def step(X, LW, W, U, Y, miss, active, P, gens, cfg, Lq, Qd, G, R, box, counts, streak, M, C, ESS,
             buf):  # pragma: no cover - compiled or run as is
        N, Pn = X.shape[0], X.shape[1]
        n = n_const if n_const else X.shape[2]  # constants where the rows declare them: loops unroll
        p = p_const if p_const else Y.shape[1]
        h_sub, k_sub, thr, min_ll = cfg[0], int(cfg[1]), cfg[2], cfg[3]
        a_shrink, bw, patience = cfg[4], cfg[5], int(cfg[6])
        lo, hi = box[0], box[1]
        work, L, idx = np.empty((5, n)), np.empty((n, n)), np.empty(Pn, dtype=np.int64)
        x, k1, k2, z, d = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        yv, res, ll, live = np.empty(p), np.empty(p), np.empty(Pn), np.empty(Pn, dtype=np.bool_)
        m0, ma, S0, Sa = np.empty(n), np.empty(n), np.empty((n, n)), np.empty((n, n))
        Fx, Fu, Hm = np.empty((n, n)), np.empty((n, U.shape[1])), np.empty((p, n))
        failed = -1
        for i in range(N):
            if not active[i]:
                continue
            g = gens[i]
            prow = P[min(i, P.shape[0] - 1)]
            Xi, lw, w, u = X[i], LW[i], W[i], U[i]
            has_y = not miss[i]
            # -- prediction, eq. (13), with the dead-particle test (a dead one keeps its last state),
            #    and the update: log q_j = -1/2 |G res_y(y, h(x_j^-))|^2 (-inf when dead or NaN)
            n_dead = 0
            ll_max = -math.inf
            for j in range(Pn):
                for r in range(n):
                    x[r] = Xi[j, r]
                if use_heun:
                    heun(x, u, prow, h_sub, k_sub, k1, k2, z)
                else:
                    rk4(x, u, prow, h_sub, k_sub, x, work)
                for r in range(n):
                    z[r] = g.standard_normal()
                ok = True
                for r in range(n):
                    s = x[r]
                    for c in range(r + 1):
                        s += Lq[r, c] * z[c]
                    x[r] = s
                    if not (math.isfinite(s) and lo[r] <= s <= hi[r]):
                        ok = False
                live[j] = ok
                v = -math.inf
                if not ok:
                    n_dead += 1
                else:
                    for r in range(n):
                        Xi[j, r] = x[r]
                    if has_y:
                        hrow(x, prow, yv)
                        res_y(Y[i], yv, prow, res)
                        q = 0.0
                        for r in range(p):
                            s = 0.0
                            for c in range(r + 1):
                                s += G[r, c] * res[c]
                            q += s * s
                        v = -0.5 * q
                        if not v == v:  # h gave NaN: no likelihood
                            v = -math.inf
                        if v > ll_max:
                            ll_max = v
                ll[j] = v
            if n_dead == Pn:
                if failed < 0:
                    failed = i
                continue
            counts[i, _DEAD] += n_dead
            corrected = recover = False
            if has_y:
                if ll_max >= min_ll and ll_max > -math.inf:
                    streak[i] = 0
                    for j in range(Pn):
                        lw[j] = lw[j] + ll[j]
                    corrected = True
                else:  # every likelihood vanishes or is absurdly small: an outlier, or the track is lost
                    streak[i] += 1
                    if streak[i] >= patience:
                        streak[i] = 0
                        recover = True
                    else:
                        counts[i, _SKIPPED] += 1
            if not corrected and n_dead:
                for j in range(Pn):
                    if not live[j]:
                        lw[j] = -math.inf
            changed = corrected or n_dead > 0
            if changed:
                _normalise(lw, w)
            if recover:
                # re-seed around the measurement: the inflated Kalman update of the predicted cloud
                # (prior weights, live particles) plus the per-step process covariance
                moments(Xi, w, prow, m0, S0, d)
                for r in range(n):
                    for c in range(n):
                        S0[r, c] += Qd[r, c]
                jac(m0, u, prow, Fx, Fu, Hm)
                hrow(m0, prow, yv)
                res_y(Y[i], yv, prow, res)
                _reseed_gaussian(m0, S0, Hm, R, res, ma, Sa)
                if np.all(np.isfinite(ma)) and np.all(np.isfinite(Sa)):
                    counts[i, _RECOVERIES] += 1
                    _factor(Sa, L)
                    for j in range(Pn):
                        for r in range(n):
                            buf[j, r] = g.standard_normal()
                    _draw_affine(ma, L, buf, Xi)
                    for j in range(Pn):
                        lw[j] = 0.0
                        w[j] = 1.0 / Pn
                    ESS[i] = moments(Xi, w, prow, M[i], C[i], d)
                    continue
                counts[i, _SKIPPED] += 1  # no finite re-seed (h or its Jacobian not finite): skip
            # -- estimation: weighted moments before resampling, and the ESS
            ess = moments(Xi, w, prow, M[i], C[i], d)
            ESS[i] = ess
            # -- systematic resampling, then the Liu-West kernel (mean and covariance kept)
            if changed and (n_dead > 0 or thr >= 1.0 or ess < thr * Pn):
                counts[i, _RESAMPLES] += 1
                systematic_resample(w, g.random(), idx)
                for j in range(Pn):
                    for r in range(n):
                        buf[j, r] = Xi[idx[j], r]
                # the jitter's scale: bandwidth plus the weighted covariance's small-sample deficit
                kappa = (1.0 - 1.0 / Pn) * ess / (ess - 1.0) if ess > 1.0 else 1.0
                bwe = math.sqrt(bw * bw + max(kappa - 1.0, 0.0))
                if bw > 0.0:
                    _factor(C[i], L)
                mean = M[i]
                for j in range(Pn):
                    if bw > 0.0:
                        for r in range(n):
                            z[r] = g.standard_normal()
                        # the shrinkage's centre: the mean on the particle's branch, moved by the
                        # plain difference less the model's residual (whole turns of an angle, else 0)
                        res_x(buf[j], mean, prow, d)
                        for r in range(n):
                            s = 0.0
                            for c in range(r + 1):
                                s += L[r, c] * z[c]
                            centre = mean[r] + ((buf[j, r] - mean[r]) - d[r])
                            Xi[j, r] = a_shrink * buf[j, r] + (1.0 - a_shrink) * centre + bwe * s
                    else:
                        for r in range(n):
                            Xi[j, r] = buf[j, r]
                    lw[j] = 0.0
                    w[j] = 1.0 / Pn
        return failed

    return quiet_if_python(step, rows.jit)  # as Python: overflow is detected and counted, not warned about


# ------------------------------------------------------------------------------------ the filter
class ParticleFilter(Estimator):
    """Bootstrap particle filter (paper Sec. III-B) with moment-preserving regularisation.

    One filter or a batch of ``N`` copies, ``P = n_particles`` particles each; the step is
    :func:`pf_kernel` (compiled for compiled rows, else the same code run as Python).

    **Propagation**: the ``integrator`` plus ``dt w``, ``w ~ N(0, process_cov)`` (a
    :class:`~sdre_gym.models.DiscreteModel`'s map as it is): ``"heun"`` (:func:`heun_kernel` on the
    model's ``substeps``; its error is far below the paper systems' process noise) or ``"rk4"`` (the
    env's flow). **Resampling**: systematic, when ``ESS < resample_threshold * P`` (``1.0``: every
    corrected step, as in the paper) or a particle died, then the Liu-West kernel with bandwidth
    ``h = regularization *`` :func:`kernel_bandwidth`, which keeps mean and covariance
    (``regularization=0``: the plain bootstrap filter). **Dead particles**: non-finite, or outside the
    escape box ``x* - c (x* - state_low) <= x <= x* + c (state_high - x*)`` (``c = escape_factor``):
    weight 0, counted; all dead: :class:`FloatingPointError`. **Lost track**: a correction where no
    live particle's log-likelihood is finite and ``>= min_log_likelihood`` is skipped; the
    ``recover_after``-th in a row re-seeds the cloud from an inflated Kalman update at the
    measurement. The formulas: ``docs/estimators.md``, "PF".

    **Random numbers**: each copy owns a :class:`numpy.random.Generator` (never the global RNG),
    so a seed, a pickle or a copy reproduces the run bit for bit. A seed (the constructor's, used
    at the first reset, or :meth:`reset`'s, which wins) is an int, a
    :class:`numpy.random.SeedSequence` or a Generator (one filter only); for a batch an int ``s``
    seeds copy ``i`` with ``s + i`` (Gymnasium's convention), a SeedSequence with its ``i``-th
    child, a sequence with one seed per copy (or per reset copy); ``None`` keeps the generators.

    **diagnostics**: ``steps``, ``missing_measurements``, ``resamples``, ``dead_particles``,
    ``skipped_corrections``, ``recoveries``, ``ess`` (the last step's effective sample size).

    :param model: the SDC model.
    :param n_particles: ``P``, an integer ``>= 2`` (paper: 500).
    :param process_cov: ``Sigma_w (n, n)``, default ``process_inflation * model.process_cov``.
    :param meas_cov: measurement covariance ``R (p, p)``, default ``model.meas_cov``.
    :param resample_threshold: resample when ``ESS < resample_threshold * P``, in ``(0, 1]``.
    :param seed: the generators' seed (see "Random numbers").
    :param process_inflation: factor on ``model.process_cov``, in ``[1, inf)``.
    :param regularization: Liu-West bandwidth factor, in ``[0, 1 / kernel_bandwidth)`` (``h < 1``).
    :param min_log_likelihood: degeneracy threshold (``-1/2`` the squared Mahalanobis distance), in ``[-inf, 0)``.
    :param recover_after: degenerate corrections in a row that re-seed, an integer ``>= 1``.
    :param escape_factor: scale of the escape box, in ``[1, inf]``.
    :param integrator: ``"heun"`` or ``"rk4"``.
    :param nan_policy: see :class:`~sdre_gym.estimators.base.Estimator`.
    """

    name = "pf"
    time_model = "discrete"
    counters = Estimator.counters + ("resamples", "dead_particles", "skipped_corrections", "recoveries")

    def __init__(
        self,
        model: SDCModel,
        n_particles: int = 500,
        process_cov: Any = None,
        meas_cov: Any = None,
        resample_threshold: float = 0.5,
        seed: SeedLike | Sequence[Any] = None,
        *,
        process_inflation: float = 1.0,
        regularization: float = 1.0,
        min_log_likelihood: float = -500.0,
        recover_after: int = 3,
        escape_factor: float = 10.0,
        integrator: str = "heun",
        nan_policy: str = "skip",
    ) -> None:
        P = self.n_particles = check_int(n_particles, "n_particles", 2)
        super().__init__(model, nan_policy=nan_policy)
        n = self.n_state
        self.process_inflation = inflation = check_real(process_inflation, "process_inflation", "[1, inf)",
                                                        lambda v: math.isfinite(v) and v >= 1.0)
        self.process_cov, self.meas_cov = discrete_noise(model, process_cov, meas_cov, inflation)
        self.resample_threshold = thr = check_real(resample_threshold, "resample_threshold", "(0, 1]",
                                                   lambda v: 0.0 < v <= 1.0)
        h_opt = kernel_bandwidth(P, n)
        self.regularization = reg = check_real(
            regularization, "regularization", f"[0, {1.0 / h_opt:.6g}) (bandwidth h = regularization * "
            f"{h_opt:.6g} below 1)", lambda v: 0.0 <= v < 1.0 / h_opt)
        #: the Liu-West bandwidth ``h`` and shrinkage ``a = sqrt(1 - h^2)``
        self.bandwidth = reg * h_opt
        self.shrinkage = math.sqrt(1.0 - self.bandwidth**2)
        self.min_log_likelihood = mll = check_real(min_log_likelihood, "min_log_likelihood", "[-inf, 0)",
                                                   lambda v: v < 0.0)
        self.recover_after = check_int(recover_after, "recover_after", 1)
        self.escape_factor = esc = check_real(escape_factor, "escape_factor", "[1, inf]", lambda v: v >= 1.0)
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        self.integrator = integrator
        self.seed = seed
        # constant kernel arguments
        k = model.substeps
        self._cfg = np.array([self.dt / k, k, thr, mll, self.shrinkage, self.bandwidth, self.recover_after],
                             dtype=np.float64)
        self._Qd = np.ascontiguousarray(self.process_cov * self.dt**2)
        self._Lq = np.zeros((n, n))
        _factor(self._Qd, self._Lq)  # validated PSD: a failure is rounding only
        self._G = np.ascontiguousarray(np.linalg.inv(np.linalg.cholesky(self.meas_cov)))  # G' G = R^-1
        self._R = np.ascontiguousarray(self.meas_cov)
        xt = np.asarray(model.x_target, dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            low = xt - esc * (xt - np.asarray(model.state_low, dtype=np.float64))
            high = xt + esc * (np.asarray(model.state_high, dtype=np.float64) - xt)
        self._box = np.ascontiguousarray(np.stack([np.where(np.isnan(low), -np.inf, low),
                                                   np.where(np.isnan(high), np.inf, high)]))
        self._gens: list[np.random.Generator] | None = None
        # particles (N, P, n), log-weights (N, P) with maximum 0, weights (N, P), covariances
        # (N, n, n), ESS (N,) and consecutive degenerate corrections (N,): allocated at reset
        self._Xp = self._LW = self._W = self._P = self._ess = self._streak = None
        self._buf = np.empty((P, n))

    # ------------------------------------------------------------------ kernel and seeding
    def _build_kernel(self) -> Any:
        return pf_kernel(self.rows, self.integrator)

    def _gen_arg(self) -> Any:
        """The generators as the kernel takes them (a typed list for compiled kernels; not pickled)."""
        g = self.__dict__.get("_gen_cache")
        if g is None:
            g = self.__dict__["_gen_cache"] = TypedList(self._gens) if self.rows.jit else list(self._gens)
        return g

    def _generator(self, seed: Any, copy: int | None) -> np.random.Generator:
        """The generator for one copy: ``copy`` is its index in a batch (``None``: one filter)."""
        if isinstance(seed, np.random.Generator):
            if copy is not None and self.num_envs > 1:
                raise ValueError("a single Generator cannot seed several copies; pass a sequence of N seeds")
            return seed
        if isinstance(seed, np.random.SeedSequence):
            if copy is not None:
                seed = np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, copy),
                                              pool_size=seed.pool_size)
            return np.random.default_rng(seed)
        if seed is None:
            return np.random.default_rng()
        if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer):
            raise ValueError(f"seed must be None, an int, a SeedSequence, a Generator or a sequence of "
                             f"those, got {seed!r}")
        return np.random.default_rng(int(seed) + (copy or 0))

    def _generators(self, seed: Any, idx: list[int]) -> list[np.random.Generator]:
        """The generators of copies ``idx`` from ``seed`` (see "Random numbers")."""
        N = self.num_envs
        if isinstance(seed, list | tuple | np.ndarray):
            if len(seed) not in (N, len(idx)):
                raise ValueError(f"seed must be a sequence of {N} seeds (or one per reset copy), got {len(seed)}")
            return [self._generator(s, None) for s in ([seed[i] for i in idx] if len(seed) == N else seed)]
        return [self._generator(seed, i if self.batched else None) for i in idx]

    def _seed_copies(self, idx: np.ndarray, seed: Any) -> None:
        if self._gens is None or len(self._gens) != self.num_envs:
            self._gens = self._generators(self.seed, list(range(self.num_envs)))
            self.__dict__.pop("_gen_cache", None)
        if seed is None:
            return
        cache = self.__dict__.get("_gen_cache")
        for i, g in zip(idx.tolist(), self._generators(seed, idx.tolist()), strict=True):
            self._gens[i] = g
            if cache is not None:
                cache[i] = g

    # ------------------------------------------------------------------ reset and update
    def _reset(self, idx: np.ndarray, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        N, P, n = self.num_envs, self.n_particles, self.n_state
        if self._Xp is None or self._Xp.shape[0] != N:
            self._Xp, self._LW, self._W = np.zeros((N, P, n)), np.zeros((N, P)), np.full((N, P), 1.0 / P)
            self._P, self._ess, self._streak = np.zeros((N, n, n)), np.full(N, float(P)), np.zeros(N, dtype=np.int64)
        self._seed_copies(idx, seed)
        moments = moments_kernel(self.rows)
        L, z, d = np.empty((n, n)), np.empty((P, n)), np.empty(n)
        prow = self._params[0]
        for j, i in enumerate(idx.tolist()):
            _factor(np.ascontiguousarray(cov[j]), L)
            self._gens[i].standard_normal(out=z)
            _draw_affine(mean[j], L, z, self._Xp[i])
            self._LW[i] = 0.0
            self._W[i] = 1.0 / P
            self._ess[i] = moments(self._Xp[i], self._W[i], prow, self._X[i], self._P[i], d)
            self._streak[i] = 0

    def _update(self, U: np.ndarray, Y: np.ndarray, miss: np.ndarray, active: np.ndarray) -> None:
        failed = self._kernel()(
            self._Xp, self._LW, self._W, U, Y, miss, active, self._params, self._gen_arg(), self._cfg,
            self._Lq, self._Qd, self._G, self._R, self._box, self._counts, self._streak, self._X, self._P,
            self._ess, self._buf,
        )
        if failed >= 0:
            where = f"copy {failed}" if self.batched else f"step {int(self._counts[0, 0])}"
            raise FloatingPointError(
                f"ParticleFilter: every particle of {where} died (non-finite, or outside the escape box "
                f"{self._box.tolist()}); the prior or the noise is far outside the model's region: reset it"
            )

    @property
    def particles(self) -> np.ndarray:
        """The particles ``(P, n)`` or ``(N, P, n)`` (a copy; after the last resampling)."""
        return self._view(self._Xp)

    @property
    def weights(self) -> np.ndarray:
        """The normalised weights ``(P,)`` or ``(N, P)`` (a copy)."""
        return self._view(self._W)

    @property
    def diagnostics(self) -> dict[str, Any]:
        """The counters (see the class docstring) and ``ess``, the last step's effective sample size."""
        d = super().diagnostics
        if self._ess is not None:
            d["ess"] = self._ess.copy() if self.batched else float(self._ess[0])
        return d
