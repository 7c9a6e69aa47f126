"""The SDRE Kalman filter: paper Sec. III-C, eqs. (14)-(16).

The filter is the steady-state Kalman-Bucy filter of the frozen SDC model,
re-solved at every Euler sub-step::

    x_hat' = A(x_hat)(x_hat - x*) + B(x_hat) u + L(x_hat) (y - h(x_hat))      eq. (15), line 1
    L      = S C(x_hat)' R_c^{-1}                                            eq. (15), line 2
    0      = A S + S A' - S C' R_c^{-1} C S + W      (A, C at x_hat)          eq. (15), line 3

The paper writes ``A(x)``, ``C(x)``, ``K_f(x)`` at the *true* state ``x``,
which a filter does not know; here every matrix is evaluated at the current
estimate ``x_hat``. The paper also writes ``A(x) x_hat`` around the origin;
with the target ``x*`` the SDC form is ``A(x_hat)(x_hat - x*)``, and
``C(x_hat)(x_hat - x*) + h(x*) = h(x_hat)`` for a valid factorisation.

Noise: ``W = process_cov`` is the continuous-time process-noise *intensity*,
used directly; ``meas_cov = R`` is the covariance of the sampled measurement,
which stands for continuous-time noise of intensity ``R_c = R * dt``. Only the
ratio of ``W`` to ``R_c`` shapes the gain.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_gym._validation import check_positive
from sdre_gym.estimators._substeps import check_substep_options, continuous_noise, next_step
from sdre_gym.estimators.base import Estimator, SeedLike
from sdre_gym.models.base import SDCModel, companion_functions, scalar_twin
from sdre_gym.riccati import RiccatiError, _companion_care_scalar, is_observable, kalman_gain

__all__ = [
    "SDREKalmanFilter",
    "filter_gain",
    "companion_filter_gain",
    "companion_observable",
    "predict_rate",
    "correct_rate",
]


# ------------------------------------------------------------------------------- pure steps
def filter_gain(A: np.ndarray, C: np.ndarray, W: np.ndarray, Rc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Filter gain from the state-dependent filter ARE, paper eq. (15), lines 2-3.

    ``S`` solves ``A S + S A' - S C' Rc^{-1} C S + W = 0``; ``L = S C' Rc^{-1}``.
    Goes through :func:`sdre_gym.riccati.kalman_gain` (its closed form for a
    companion ``A`` and ``C = [g, 0]``, else the Hamiltonian/scipy solver).

    :param A: SDC state matrix at the estimate, ``(n, n)``.
    :param C: SDC output matrix at the estimate, ``(p, n)``.
    :param W: process-noise intensity, ``(n, n)``.
    :param Rc: measurement-noise intensity ``R * dt``, ``(p, p)``.
    :returns: ``L (n, p)``, ``S (n, n)``.
    :raises RiccatiError: when the ARE has no stabilising solution.
    """
    return kalman_gain(A, C, W, Rc, validate=False)


def companion_observable(a: float, c: float, g: float, rtol: float = 1e-9) -> bool:
    """Observability of ``A = [[0, 1], [a, c]]``, ``C = [g, 0]`` in plain floats, paper eq. (16).

    The same scaled rank test as :func:`sdre_gym.riccati.is_observable`: with
    ``s = max(||A||_2, |g|)`` the scaled observability matrix has singular
    values ``|g| / s`` and ``|g| / s^2``; both must exceed ``rtol``.
    """
    f2 = 1.0 + a * a + c * c  # ||A||_F^2; ||A||_2^2 = (f2 + sqrt(f2^2 - 4 det^2)) / 2, det = -a
    norm_a = math.sqrt(0.5 * (f2 + math.sqrt(max(f2 * f2 - 4.0 * a * a, 0.0))))
    s = max(norm_a, abs(g))
    return abs(g) / s > rtol and abs(g) / (s * s) > rtol


def companion_filter_gain(
    a: float, c: float, g: float, w11: float, w12: float, w22: float, r: float
) -> tuple[float, float, float, float, float]:
    """Closed-form filter ARE for ``A = [[0, 1], [a, c]]``, ``C = [g, 0]``, scalar ``Rc = r`` (eq. 15).

    The constant similarity ``T = [[0, 1], [1, c]]`` maps the filter equation
    onto the companion control ARE (as in ``riccati.kalman_gain``'s fast path),
    solved by :func:`sdre_gym.riccati.companion_care_scalar`; all in Python
    floats (about a microsecond, no numpy overhead).

    :returns: ``(l1, l2, s11, s12, s22)``: the gain ``L = [l1, l2]'`` and ``S``.
    :raises RiccatiError: when the ARE has no stabilising solution.
    """
    h11 = c * c * w11 - 2.0 * c * w12 + w22
    h12 = w12 - c * w11
    d, _, p2, p3 = _companion_care_scalar(a, c, g * g / r, h11, h12, w11)
    s11 = p3
    s12 = p2 + c * p3
    # S = T' P T: s22 = p1 + 2 c p2 + c^2 p3 with p1 = d p3 - c p2 - h12, i.e. (d + c^2) p3 + c p2 - h12
    s22 = (d + c * c) * p3 + c * p2 - h12
    gr = g * (1.0 / r)
    return s11 * gr, s12 * gr, s11, s12, s22


def predict_rate(A: np.ndarray, e: np.ndarray, Bu: np.ndarray) -> np.ndarray:
    """Model part of paper eq. (15), line 1: ``A(x_hat)(x_hat - x*) + B(x_hat) u``.

    :param A: ``(n, n)``. :param e: ``x_hat - x*``, ``(n,)``. :param Bu: ``B(x_hat) u``, ``(n,)``.
    :returns: ``(n,)`` in state units per second.
    """
    return A @ e + Bu


def correct_rate(L: np.ndarray, innovation: np.ndarray) -> np.ndarray:
    """Correction part of paper eq. (15), line 1: ``L (y - h(x_hat))``.

    :param L: gain ``(n, p)``. :param innovation: ``y - h(x_hat)``, ``(p,)``.
    :returns: ``(n,)`` in state units per second.
    """
    return L @ innovation


# ----------------------------------------------------------------------------------- filter
class SDREKalmanFilter(Estimator):
    """SDRE Kalman filter (paper eqs. 14-16), explicit Euler with sub-steps.

    Over each sample interval the ODE of eq. (15) is integrated with explicit
    Euler. Adaptive sub-steps (the default) keep ``h * ||A - L C||_inf <=
    max_step``, where ``A - L C`` is the error dynamics at the current estimate;
    with the paper's tuning that is one sub-step per interval. ``A``, ``B``,
    ``C`` and the gain are re-evaluated at every sub-step.

    **Covariance.** ``cov`` is the ARE solution ``S`` at the estimate (the
    steady-state Riccati solution of the frozen model), *not* a propagated
    covariance: the filter has no covariance memory, which is why it recovers
    slowest from a large initial error. The ``cov`` given to :meth:`reset` is
    validated and otherwise ignored.

    **Fallback.** Where the filter ARE has no stabilising solution
    (:class:`~sdre_gym.riccati.RiccatiError`) or ``(A(x_hat), C(x_hat))`` fails
    the observability rank test (paper eq. 16), the filter *holds* the last
    valid gain ``L`` (and ``S``) while still evaluating ``A``, ``B`` and ``h`` at
    the current estimate. ``diagnostics["held_gain_steps"]`` counts the updates
    with at least one held sub-step. At :meth:`reset` the gain is solved at the
    prior mean; if that fails, at the target ``x*`` (the linearisation the
    filter would settle at); if both fail, :class:`RiccatiError` is raised, so
    a valid gain always exists after a reset.

    **Estimate, not truth.** The paper's eq. (15) evaluates ``A``, ``C`` and
    ``K_f`` at the true state ``x``; a filter cannot, so here they are
    evaluated at the estimate ``x_hat``.

    **diagnostics**: ``steps``, ``missing_measurements``, ``substeps``,
    ``held_gain_steps``, ``held_gain_substeps``, ``riccati_failures`` and
    ``unobservable_substeps`` (sub-steps), ``reset_gain_at_target`` (bool).

    **Speed.** For models with ``companion_form`` (both paper systems) the whole
    update runs in Python floats: the model's ``companion_coeffs_scalar``,
    ``companion_output_scalar`` and ``h_scalar`` twins (see
    :func:`~sdre_gym.models.base.companion_functions`) and the closed form
    :func:`companion_filter_gain`, the same formula ``riccati.kalman_gain`` uses
    (about 4-6 us per update here, against ~1 us per numpy call on 2-vectors).
    ``cov`` is built from the gain only when read. Other models go through
    :func:`filter_gain` (``riccati.kalman_gain(..., validate=False)``) and
    :func:`sdre_gym.riccati.is_observable`.

    **Measured** (tests/test_estimators.py: SDRE control on the estimate, the
    paper's tuning and prior, 10 s, seeds 0-19; measurement-noise variance
    0.01): MSE of the measured state 0.00069 (pendulum) and 0.0053 (Van der
    Pol: the unit initial error of the prior decays slowly under the frozen
    gain), 0.00068 / 0.00059 after the first 2 s. Using ``S`` as the
    covariance, the time-averaged NEES is 0.078 / 0.57 (conservative, as the
    tuning is inflated); with the matched default noise it is 2.1 on the
    pendulum, the consistent value ``n = 2``.

    :param model: the SDC model.
    :param process_cov: process-noise intensity ``W`` ``(n, n)`` used directly
        in the ARE; default ``model.process_cov * dt`` (matched to the env,
        whose per-step noise ``dt * w`` has increment covariance
        ``Sigma_w dt^2``). Paper tuning: ``0.1 I`` (see ``paper_tuning``).
    :param meas_cov: sampled-measurement covariance ``R`` ``(p, p)``; the filter
        uses ``R_c = R * dt``. Default ``model.meas_cov``. Paper tuning: ``0.1``.
    :param substeps: ``None`` for adaptive sub-steps, or a fixed count >= 1.
    :param max_step: adaptive bound on ``h * ||A - L C||_inf``, in ``(0, 2)``.
    :param max_substeps: at most this many adaptive sub-steps per interval.
    :param observability_rtol: ``rtol`` of the observability rank test.
    :param nan_policy: see :class:`Estimator`.
    """

    name = "sdre-kf"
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
        observability_rtol: float = 1e-9,
        nan_policy: str = "skip",
    ) -> None:
        super().__init__(model, nan_policy=nan_policy)
        n, p = self.n_state, self.n_obs
        self.process_cov, self.meas_cov, self.meas_intensity = continuous_noise(model, process_cov, meas_cov)
        self.substeps, self.max_step, self.max_substeps = check_substep_options(substeps, max_step, max_substeps)
        self.observability_rtol = check_positive(observability_rtol, "observability_rtol")
        self._fast = bool(model.companion_form) and n == 2 and p == 1 and self.n_action == 1
        if self._fast:
            _, self._coeffs_scalar, _, self._output_scalar = companion_functions(model)
            h2 = scalar_twin(model, "h_scalar", "h")
            self._h_scalar = h2 if h2 is not None else self._h_generic
        W = self.process_cov
        self._w = (float(W[0, 0]), float(W[0, 1]), float(W[1, 1])) if self._fast else None
        self._r = float(self.meas_intensity[0, 0])
        self._xt = model.x_target.copy()
        self._xt0, self._xt1 = (float(v) for v in self._xt[:2]) if n >= 2 else (0.0, 0.0)
        self._L: np.ndarray | None = None  # last valid gain (n, p)
        self._S: np.ndarray | None = None
        self._gain_f: tuple[float, float, float, float, float] | None = None

    def _new_diagnostics(self) -> dict[str, Any]:
        d = super()._new_diagnostics()
        d.update(substeps=0, held_gain_steps=0, held_gain_substeps=0, riccati_failures=0,
                 unobservable_substeps=0, reset_gain_at_target=False)
        return d

    @property
    def gain(self) -> np.ndarray:
        """The filter gain ``L (n, p)`` in use (the last valid one), a copy."""
        if self._fast:
            if self._gain_f is None:
                raise RuntimeError("call reset(mean, cov) first")
            return np.array([[self._gain_f[0]], [self._gain_f[1]]])
        if self._L is None:
            raise RuntimeError("call reset(mean, cov) first")
        return self._L.copy()

    # ------------------------------------------------------------------ gains
    def _h_generic(self, x0: float, x1: float) -> float:
        return self.model.h(np.array((x0, x1))).item(0)

    def _try_gain_fast(
        self, x0: float, x1: float
    ) -> tuple[float, float, float, float, tuple[float, float, float, float, float] | None]:
        """``(a, c, b, g, gain or None)`` at ``(x0, x1)`` for the companion fast path (plain floats).

        ``A = [[0, 1], [a, c]]``, ``B = [0, b]'``, ``C = [g, 0]`` from the model's
        companion coefficients (:func:`~sdre_gym.models.base.companion_functions`).
        """
        a, c, b = self._coeffs_scalar(x0, x1)
        g = self._output_scalar(x0, x1)
        diag = self.diagnostics
        if not companion_observable(a, c, g, self.observability_rtol):
            diag["unobservable_substeps"] += 1
            return a, c, b, g, None
        w11, w12, w22 = self._w
        try:
            return a, c, b, g, companion_filter_gain(a, c, g, w11, w12, w22, self._r)
        except RiccatiError:
            diag["riccati_failures"] += 1
            return a, c, b, g, None

    def _try_gain(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """``(A, C, L or None, S or None)`` at ``x`` (general path)."""
        model = self.model
        A = model.A(x)
        C = model.C(x)
        diag = self.diagnostics
        if not is_observable(A, C, rtol=self.observability_rtol):
            diag["unobservable_substeps"] += 1
            return A, C, None, None
        try:
            L, S = filter_gain(A, C, self.process_cov, self.meas_intensity)
        except RiccatiError:
            diag["riccati_failures"] += 1
            return A, C, None, None
        return A, C, L, S

    def _reset(self, mean: np.ndarray, cov: np.ndarray, seed: SeedLike) -> None:
        del cov, seed  # no propagated covariance, no randomness
        at_target = None
        for point in (mean, self._xt):
            if self._fast:
                gf = self._try_gain_fast(float(point[0]), float(point[1]))[4]
                found = gf is not None
                if found:
                    self._gain_f = gf
            else:
                L, S = self._try_gain(point)[2:]
                found = L is not None
                if found:
                    self._L, self._S = L, S
            if found:
                at_target = point is self._xt
                break
        if at_target is None:
            raise RiccatiError(
                "SDREKalmanFilter: the filter ARE has no stabilising solution, or (A, C) is not observable, "
                f"both at the prior mean {mean} and at the target {self._xt}; the filter has no gain to start from"
            )
        self.diagnostics = self._new_diagnostics()  # the failures above belong to no update
        self.diagnostics["reset_gain_at_target"] = at_target
        self._x = mean
        self._P = None  # the covariance is the ARE solution at the estimate, built on demand by ``cov``

    def _cov_from_gain(self) -> np.ndarray:
        if self._fast:
            _, _, s11, s12, s22 = self._gain_f
            S = np.empty((2, 2))
            S[0, 0], S[0, 1], S[1, 0], S[1, 1] = s11, s12, s12, s22
            return S
        return self._S.copy()

    @property
    def cov(self) -> np.ndarray:
        """The ARE solution ``S (n, n)`` at the estimate (a copy); see the class docstring."""
        if self._x is None:
            raise RuntimeError(f"{type(self).__name__}: call reset(mean, cov) first")
        return self._cov_from_gain()

    # ----------------------------------------------------------------- update
    def _update(self, u: np.ndarray, y: np.ndarray | None) -> None:
        # the covariance is built from the gain on demand (the ``cov`` property), not every step
        if self._fast:
            self._update_fast(u, y)
        else:
            self._update_general(u, y)

    def _update_general(self, u: np.ndarray, y: np.ndarray | None) -> None:
        model, dt, diag = self.model, self.dt, self.diagnostics
        x = self._x
        t_left = dt
        held = 0
        while t_left > 0.0:
            A, C, L, S = self._try_gain(x)
            if L is None:
                held += 1
                L = self._L
            else:
                self._L, self._S = L, S
            rate = predict_rate(A, x - self._xt, model.B(x) @ u)
            if y is not None:
                rate = rate + correct_rate(L, y - model.h(x))
                rho = float(np.abs(A - L @ C).sum(axis=1).max())
            else:
                rho = float(np.abs(A).sum(axis=1).max())
            h = dt / self.substeps if self.substeps else next_step(t_left, dt, rho, self.max_step, self.max_substeps)
            x = x + h * rate
            t_left = t_left - h if h < t_left else 0.0
            diag["substeps"] += 1
        self._x = x
        if held:
            diag["held_gain_steps"] += 1
            diag["held_gain_substeps"] += held

    def _update_fast(self, u: np.ndarray, y: np.ndarray | None) -> None:
        # n = 2, p = m = 1, companion A = [[0, 1], [a, c]], B = [0, b]', C = [g, 0]: eq. (15) in Python
        # floats, the gain of _try_gain_fast inlined (numpy costs ~1 us per call on 2-vectors)
        dt, diag = self.dt, self.diagnostics
        x0, x1 = self._x.tolist()
        xt0, xt1 = self._xt0, self._xt1
        u0 = u.item(0)
        yv = None if y is None else y.item(0)
        coeffs, output, h_of = self._coeffs_scalar, self._output_scalar, self._h_scalar
        w11, w12, w22 = self._w
        r, rtol = self._r, self.observability_rtol
        t_left = dt
        held = 0
        while t_left > 0.0:
            a, c, b = coeffs(x0, x1)
            g = output(x0, x1)
            gf = None
            if companion_observable(a, c, g, rtol):  # paper eq. (16)
                try:
                    gf = companion_filter_gain(a, c, g, w11, w12, w22, r)  # eq. (15), lines 2-3
                except RiccatiError:
                    diag["riccati_failures"] += 1
            else:
                diag["unobservable_substeps"] += 1
            if gf is None:
                held += 1
                gf = self._gain_f
            else:
                self._gain_f = gf
            l1, l2 = gf[0], gf[1]
            e0, e1 = x0 - xt0, x1 - xt1
            d0 = e1  # eq. (15), line 1: A row 0 = [0, 1], B row 0 = 0
            d1 = a * e0 + c * e1 + b * u0
            if yv is not None:
                innov = yv - h_of(x0, x1)
                d0 += l1 * innov
                d1 += l2 * innov
                rho = max(1.0 + abs(l1 * g), abs(a - l2 * g) + abs(c))
            else:
                rho = max(1.0, abs(a) + abs(c))
            h = dt / self.substeps if self.substeps else next_step(t_left, dt, rho, self.max_step, self.max_substeps)
            x0 += h * d0
            x1 += h * d1
            t_left = t_left - h if h < t_left else 0.0
            diag["substeps"] += 1
        self._x = np.array((x0, x1))
        if held:
            diag["held_gain_steps"] += 1
            diag["held_gain_substeps"] += held
