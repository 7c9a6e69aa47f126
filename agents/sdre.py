"""Model-based policies on the stable-baselines3 ``predict()`` interface: SDRE and LQR.

Both act on a *state estimate* (or the true state): the observation's first
``n`` components are read as the state, so an :class:`~sdre_gym.wrappers.EstimatedObservation`
observation with variances appended works too. SDRE control fed by the SDRE-KF
is the paper's nonlinear LQG.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from sdre_gym._validation import check_covariance
from sdre_gym.models import SDCModel
from sdre_gym.models.base import batch_companion_functions, companion_functions
from sdre_gym.riccati import RiccatiError, _companion_care_batch, companion_care_scalar, lqr_gain

__all__ = ["SDREAgent", "LQRAgent"]


def _model_of(env: gym.Env) -> SDCModel:
    model = getattr(env.unwrapped, "model", None)
    if not isinstance(model, SDCModel):
        raise ValueError("env.unwrapped has no SDCModel 'model' attribute; pass model=... explicitly")
    return model


class _ModelPolicy:
    """Shared plumbing: observation parsing, clipping, the predict() protocol."""

    def __init__(
        self,
        model: SDCModel,
        Q: Any = None,
        R: Any = None,
        *,
        clip: bool = True,
        action_low: Any = None,
        action_high: Any = None,
    ) -> None:
        self.model = model
        n, m = model.n_state, model.n_action
        self.Q = model.Q if Q is None else check_covariance(Q, "Q", n)
        self.R = model.R if R is None else check_covariance(R, "R", m, definite=True)
        self.clip = bool(clip)
        self.action_low = np.asarray(model.action_low if action_low is None else action_low, dtype=np.float64)
        self.action_high = np.asarray(model.action_high if action_high is None else action_high, dtype=np.float64)
        self.diagnostics: dict[str, int] = {"fallback_steps": 0}
        self._scalar_ok = False  # subclasses with a plain-float _action_scalar set it

    def _action_scalar(self, x0: float, x1: float) -> np.ndarray:  # pragma: no cover - see _scalar_ok
        raise NotImplementedError

    @classmethod
    def for_env(cls, env: gym.Env, **kwargs: Any) -> _ModelPolicy:
        """Build the policy from ``env.unwrapped.model`` and ``env.action_space``.

        :param env: any env whose ``unwrapped`` carries an :class:`SDCModel` (wrappers allowed).
        :param kwargs: forwarded to the constructor (``Q``, ``R``, ``clip``, ...).
        """
        model = kwargs.pop("model", None) or _model_of(env)
        space = getattr(env, "single_action_space", env.action_space)  # a vector env: one copy's bounds
        if isinstance(space, gym.spaces.Box):
            kwargs.setdefault("action_low", space.low)
            kwargs.setdefault("action_high", space.high)
        return cls(model, **kwargs)

    def _states(self, observation: Any) -> tuple[np.ndarray, bool]:
        obs = np.asarray(observation, dtype=np.float64)
        n = self.model.n_state
        if obs.ndim not in (1, 2) or obs.shape[-1] < n:
            raise ValueError(f"observation must have shape ({n},) or (N, {n}) (extra columns ignored), got {obs.shape}")
        if not np.all(np.isfinite(obs[..., :n])):
            raise ValueError("observation must be finite (no NaN or inf)")
        return obs[..., :n], obs.ndim == 1

    def _finish(self, u: np.ndarray) -> np.ndarray:
        if self.clip:
            u = np.clip(u, self.action_low, self.action_high)
        return u

    def action(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """stable-baselines3's ``predict``: ``(action, state)`` for one ``(n,)`` or a batch ``(N, n)``.

        :param observation: the state estimate (extra trailing columns are ignored).
        :param state: recurrent state, passed through unchanged (the policy is memoryless).
        :param episode_start: ignored.
        :param deterministic: ignored (the policy is deterministic).
        :returns: ``(action (m,) or (N, m), state)``.
        """
        obs = observation
        if (
            self._scalar_ok and type(obs) is np.ndarray and obs.dtype == np.float64 and obs.ndim == 1
            and obs.shape[0] >= 2
        ):
            # one state of a 2-state, 1-input companion model: plain floats end to end
            x0, x1 = obs[:2].tolist()
            if x0 - x0 == 0.0 and x1 - x1 == 0.0:  # finite (NaN and inf fail)
                return self._action_scalar(x0, x1), state
        if self._scalar_ok and type(obs) is np.ndarray and obs.dtype == np.float64 and obs.ndim == 2 \
                and obs.shape[1] >= 2:
            # a batch of states of a 2-state companion model: one pass over contiguous columns
            X = obs[:, :2].T.copy()
            if math.isfinite(X.sum()):  # finite (NaN and inf propagate; an overflow takes the checks below)
                return self._action_columns(X), state
        x, single = self._states(observation)
        return self.action(x), state


class SDREAgent(_ModelPolicy):
    """SDRE state feedback ``u = -K(x_hat)(x_hat - x*)``, ``K = R^{-1} B(x_hat)' P(x_hat)``.

    ``P(x_hat)`` is the stabilising solution of the state-dependent Riccati
    equation ``A'P + PA - P B R^{-1} B' P + Q = 0`` (paper eqs. 3-4) with the
    model's SDC matrices at the estimate, through :mod:`sdre_gym.riccati`
    (closed form for the companion-form paper systems, about a microsecond).

    **Uncontrollable states.** Where ``(A(x), B(x))`` loses controllability but
    stays stabilisable (Van der Pol at ``x1 = 0``: ``B = 0``, ``A`` Hurwitz) the
    Riccati solution is the Lyapunov limit and the gain goes continuously to 0:
    the policy applies no control there, which is the correct SDRE answer. Where
    the equation has no stabilising solution at all (:class:`RiccatiError`), the
    policy falls back on the LQR gain of the linearisation at the target and
    counts the step in ``diagnostics["fallback_steps"]``.

    :param model: the SDC model to control with.
    :param Q: state weight ``(n, n)`` (default: the model's, the paper's).
    :param R: action weight ``(m, m)`` (default: the model's).
    :param clip: clip actions to ``[action_low, action_high]``.
    :param action_low, action_high: bounds (default: the model's; ``for_env`` uses the env's action space).
    """

    def __init__(self, model: SDCModel, Q: Any = None, R: Any = None, **kwargs: Any) -> None:
        super().__init__(model, Q, R, **kwargs)
        self._fast = bool(model.companion_form) and model.n_action == 1
        u0 = np.zeros(model.n_action)
        self._K_target, _ = lqr_gain(model.jac_x(model.x_target, u0), model.jac_u(model.x_target, u0), self.Q, self.R)
        if self._fast:
            _, self._coeffs_scalar, _, _ = companion_functions(model)
            # the batched paths' coefficients: state-independent ones as scalars (the same values)
            self._coeffs, _ = batch_companion_functions(model)
            self._kt0, self._kt1 = (float(v) for v in self._K_target[0])
            self._scalar_ok = model.n_state == 2
            self._q = (float(self.Q[0, 0]), float(self.Q[0, 1]), float(self.Q[1, 1]))
            self._r = float(self.R[0, 0])
            self._x0 = float(model.x_target[0])
            self._x1 = float(model.x_target[1])
            self._lo = float(self.action_low[0])
            self._hi = float(self.action_high[0])
            self._lo0, self._hi0 = np.array(self._lo), np.array(self._hi)  # 0-d: no per-call conversion

    def gain(self, x: np.ndarray) -> np.ndarray:
        """SDRE gain ``K(x)``: ``(m, n)`` for one state, ``(N, m, n)`` for a batch."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 1:
            return self._gain_single(x)
        return np.stack([self._gain_single(xi) for xi in x]) if not self._fast else self._gain_batch_fast(x)

    def _gain_single(self, x: np.ndarray) -> np.ndarray:
        m = self.model
        try:
            if self._fast:
                a, c, b = self._coeffs_scalar(float(x[0]), float(x[1]))
                s = b * b / self._r
                _, p2, p3 = companion_care_scalar(a, c, s, *self._q)
                return np.array([[b / self._r * p2, b / self._r * p3]])
            K, _ = lqr_gain(m.A(x), m.B(x), self.Q, self.R, validate=False)
            return K
        except RiccatiError:
            self.diagnostics["fallback_steps"] += 1
            return self._K_target.copy()

    def _gain_batch_fast(self, x: np.ndarray) -> np.ndarray:
        """:meth:`_gain_single` over a batch ``x (N, 2)``: the same operations and the same fallbacks."""
        a, c, b = self._coeffs(x)
        r = self._r
        _, p2, p3, ok, _ = _companion_care_batch(a, c, b * b / r, *self._q, need_p1=False)
        K = np.empty((x.shape[0], 1, 2))
        with np.errstate(invalid="ignore", over="ignore"):  # entries where ok is False are replaced below
            K[:, 0, 0] = b / r * p2
            K[:, 0, 1] = b / r * p3
        if ok is not None and not ok.all():
            bad = ~ok
            self.diagnostics["fallback_steps"] += int(bad.sum())
            K[bad] = self._K_target
        return K

    def _action_scalar(self, x0: float, x1: float) -> np.ndarray:
        """:meth:`action` of one state of a 2-state companion model in plain floats, ``(1,)``."""
        e0, e1 = x0 - self._x0, x1 - self._x1
        try:
            a, c, b = self._coeffs_scalar(x0, x1)
            _, p2, p3 = companion_care_scalar(a, c, b * b / self._r, *self._q)
            u = -(b / self._r) * (p2 * e0 + p3 * e1)
        except RiccatiError:
            self.diagnostics["fallback_steps"] += 1
            u = -(self._kt0 * e0 + self._kt1 * e1)
        if self.clip:
            u = min(max(u, self._lo), self._hi)
        return np.array((u,))

    def _action_batch(self, x: np.ndarray) -> np.ndarray:
        """:meth:`_action_scalar` elementwise over a batch ``x (N, 2)``: ``(N, 1)``, the same operations."""
        return self._action_columns(np.ascontiguousarray(x.T))

    def _action_columns(self, X: np.ndarray) -> np.ndarray:
        """:meth:`_action_scalar` elementwise over states as columns ``X (2, N)``: ``(N, 1)``, the same operations.

        The batched Riccati solve :func:`~sdre_gym.riccati.companion_care_batch` flags
        exactly the states where the scalar solve raises; those fall back on the
        target's LQR gain (counted in ``diagnostics["fallback_steps"]``).
        """
        a, c, b = self._coeffs(X.T)  # X.T[..., 0] is the contiguous row X[0]
        r = self._r
        q11, q12, q22 = self._q
        _, p2, p3, ok, _ = _companion_care_batch(a, c, b * b / r, q11, q12, q22, need_p1=False)
        e0 = X[0] - self._x0
        e1 = X[1] - self._x1 if self._x1 != 0.0 else X[1]  # x - 0.0 is x
        if ok is None:
            u = -(b / r) * (p2 * e0 + p3 * e1)
        else:  # some solves failed: their entries are replaced below
            with np.errstate(invalid="ignore", over="ignore"):
                u = -(b / r) * (p2 * e0 + p3 * e1)
        if ok is not None and not ok.all():
            bad = ~ok
            self.diagnostics["fallback_steps"] += int(bad.sum())
            u[bad] = -(self._kt0 * e0[bad] + self._kt1 * e1[bad])
        if self.clip:  # in place: u is a fresh array
            np.maximum(u, self._lo0, out=u)
            np.minimum(u, self._hi0, out=u)
        return u.reshape(-1, 1)

    def action(self, x: np.ndarray) -> np.ndarray:
        """Control ``u = -K(x)(x - x*)`` (clipped when ``clip``), ``(m,)`` or ``(N, m)``."""
        if self._fast and self._scalar_ok:
            if x.ndim == 1:
                return self._action_scalar(float(x[0]), float(x[1]))
            return self._action_batch(x)
        K = self.gain(x)
        e = x - self.model.x_target
        u = -np.einsum("...ij,...j->...i", K, e)
        return self._finish(u)


class LQRAgent(_ModelPolicy):
    """Fixed-gain LQR ``u = -K0 (x_hat - x*)`` from the linearisation at the target: the linear baseline.

    ``K0`` solves the Riccati equation with the Jacobians ``df/dx``, ``df/du`` at
    ``(x*, 0)``. Parameters as :class:`SDREAgent`.

    :raises RiccatiError: when the linearisation at the target is not stabilisable.
    """

    def __init__(self, model: SDCModel, Q: Any = None, R: Any = None, **kwargs: Any) -> None:
        super().__init__(model, Q, R, **kwargs)
        u0 = np.zeros(model.n_action)
        self.K, self.P = lqr_gain(model.jac_x(model.x_target, u0), model.jac_u(model.x_target, u0), self.Q, self.R)

    def gain(self, x: np.ndarray | None = None) -> np.ndarray:
        """The constant gain ``K0 (m, n)``."""
        return self.K

    def action(self, x: np.ndarray) -> np.ndarray:
        """Control ``u = -K0 (x - x*)``, ``(m,)`` or ``(N, m)``."""
        return self._finish(-(x - self.model.x_target) @ self.K.T)
