"""A generic Gymnasium env that simulates any :class:`~sdre_gym.models.base.SDCModel`.

Simulation (DESIGN.md, "Models"), one sample interval ``dt`` per :meth:`SDREEnv.step`::

    "rk4" (default):   x_{k+1} = Phi_dt(x_k, u_k) + dt * w_k,          w_k ~ N(0, Sigma_w)
    "euler-maruyama":  x_{k+1} = x_k + f(x_k, u_k) dt + G sqrt(dt) xi_k,  G G' = intensity, xi_k ~ N(0, I)
    measurement:       y_{k+1} = h(x_{k+1}) + v_{k+1},                  v ~ N(0, Sigma_v)
    reward:            r_k     = -(e_k' Q e_k + u_k' R u_k) dt,          e_k = x_k - x*

``Phi_dt`` is the model's RK4 flow under zero-order hold (:meth:`SDCModel.flow`),
``Sigma_w = model.process_cov`` is the covariance of the noise on the derivative
(the same as white noise of intensity ``Sigma_w dt``), ``Sigma_v = model.meas_cov``.

**Noise stream.** Every :meth:`~SDREEnv.reset` and every :meth:`~SDREEnv.step`
draws exactly ``n + p`` standard normals from ``self.np_random``, the first ``n``
for the state (initial-state randomisation on reset, process noise on step) and
the last ``p`` for the measurement; this is the same stream as
``standard_normal(n)`` followed by ``standard_normal(p)``. The draws do not depend
on the actions, on the options or on whether a covariance is zero, so one seed
gives one noise realisation whatever the policy: common random numbers for
paired comparisons of controllers and estimators.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sdre_gym._validation import as_finite_array, check_covariance
from sdre_gym.models.base import SDCModel, scalar_twin

__all__ = ["SDREEnv", "psd_factor"]

#: Observation bounds are the measured safe region padded by this many measurement standard deviations.
_OBS_PAD_SIGMAS = 10.0
_INTEGRATORS = ("rk4", "euler-maruyama")
_RESET_OPTIONS = ("initial_state",)


def psd_factor(cov: np.ndarray) -> np.ndarray:
    """A square factor ``G`` with ``G G' = cov`` for a symmetric PSD ``cov (n, n)``.

    Unlike a Cholesky factor it exists for singular covariances (e.g. zero
    process noise on some states): ``G = V diag(sqrt(max(lambda, 0)))`` from the
    eigendecomposition ``cov = V diag(lambda) V'``.

    :param cov: symmetric positive semi-definite matrix ``(n, n)``.
    :returns: ``(n, n)`` float64 factor; ``G @ xi`` with ``xi ~ N(0, I)`` has covariance ``cov``.
    """
    lam, vec = np.linalg.eigh(np.asarray(cov, dtype=np.float64))
    return vec * np.sqrt(np.clip(lam, 0.0, None))


def _as_cov(value: Any, name: str, n: int) -> np.ndarray:
    """Covariance ``(n, n)`` from a scalar ``s`` (``s I``), a vector (diagonal) or a PSD matrix."""
    if np.ndim(value) == 0:
        s = float(as_finite_array(value, name, ()))
        if s < 0.0:
            raise ValueError(f"{name} must be positive semi-definite (a scalar in [0, inf)), got {value!r}")
        return s * np.eye(n)
    return check_covariance(value, name, n)


class SDREEnv(gym.Env[np.ndarray, np.ndarray]):
    """Gymnasium env simulating an SDC model with process and measurement noise.

    The observation is the noisy measurement ``y = h(x) + v`` (shape ``(p,)``);
    the true state is never observed but is reported in ``info["state"]``.

    :param model: the :class:`SDCModel` to simulate (the single truth shared with
        estimators and controllers). Its parameters (``dt``, noise, weights,
        bounds) are read once, at construction.
    :param initial_state: mean initial state ``(n,)`` in the model's units
        (default: the class's ``default_initial_state``, else ``model.x_target``);
        must lie in the model's safe region.
    :param initial_state_cov: covariance ``(n, n)`` (scalar ``s`` means ``s I``,
        a vector a diagonal) of a Gaussian randomisation of the initial state
        around ``initial_state``; symmetric PSD. Default 0: deterministic start.
    :param prior_mean: the documented belief ``(n,)`` an estimator starts with
        (default: ``initial_state``, and then it follows a
        ``reset(options={"initial_state": ...})``), stored as ``self.prior_mean``.
    :param prior_cov: covariance ``(n, n)`` of that belief (default ``I``),
        stored as ``self.prior_cov``.
    :param integrator: ``"rk4"`` (the paper's convention, default) or
        ``"euler-maruyama"``.
    :param process_intensity: continuous-time noise intensity ``(n, n)`` for
        ``"euler-maruyama"`` (units (state units)^2 / s; increment covariance
        ``intensity * dt``). Default ``model.process_cov * model.dt``, which
        gives the same per-step increment covariance as the default
        integrator. A ValueError with ``"rk4"``, which does not use it.
    :param render_mode: ``None``, ``"human"`` or ``"rgb_array"``.

    Attributes: ``model``, ``state`` (true state, float64 ``(n,)``), ``t``
    (time of ``state`` in s), ``dt`` (s), ``initial_state``,
    ``initial_state_cov``, ``prior_mean``, ``prior_cov``, ``integrator``,
    ``process_intensity``.

    ``info`` (on reset and step): ``"state"`` (true state ``(n,)``, a copy),
    ``"action"`` (applied, clipped action ``(m,)``; zeros on reset),
    ``"measurement"`` (``(p,)``, equal to the observation), ``"t"`` (s) and
    ``"termination_reason"`` (``None``, ``"left_safe_region"`` or
    ``"non_finite_state"``).

    Subclasses set ``default_initial_state`` and may override :meth:`_draw`
    (the picture) and :meth:`_observation_bounds`.

    **Speed.** For 2-state, 1-input, 1-output models with trusted plain-float
    twins (``f_scalar``, ``h_scalar``; see :func:`~sdre_gym.models.base.scalar_twin`)
    and the default integrator, flow and safe region, :meth:`step` runs in Python
    floats (about 5 us here, half of ``Pendulum-v1``'s step), with the same
    floating-point operations as the column fast path of
    :class:`~sdre_gym.envs.vector.SDREVectorEnv`, so the two agree bit for bit.
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 100}

    #: mean initial state ``(n,)`` used when ``initial_state`` is not given (``None``: the target).
    default_initial_state: ClassVar[tuple[float, ...] | None] = None
    #: side of the square picture in pixels.
    screen_size: ClassVar[int] = 500
    #: states kept for the fading trail of the phase-plane picture.
    trail_length: ClassVar[int] = 300
    #: phase-plane view ``((x0_min, x0_max), (x1_min, x1_max))`` (``None``: from the safe region).
    phase_extent: ClassVar[tuple[tuple[float, float], tuple[float, float]] | None] = None

    def __init__(
        self,
        model: SDCModel,
        *,
        initial_state: Any = None,
        initial_state_cov: Any = 0.0,
        prior_mean: Any = None,
        prior_cov: Any = None,
        integrator: str = "rk4",
        process_intensity: Any = None,
        render_mode: str | None = None,
    ) -> None:
        if not isinstance(model, SDCModel):
            raise TypeError(f"model must be an SDCModel, got {type(model).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if integrator not in _INTEGRATORS:
            raise ValueError(f"integrator must be one of {_INTEGRATORS}, got {integrator!r}")
        n, m, p = model.n_state, model.n_action, model.n_obs
        self.model = model
        self.dt = float(model.dt)
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self.dt))}

        if initial_state is None:
            initial_state = (
                self.default_initial_state if self.default_initial_state is not None else model.x_target
            )
        self.initial_state = self._check_state(initial_state, "initial_state")
        self.initial_state_cov = _as_cov(initial_state_cov, "initial_state_cov", n)
        # Without an explicit prior_mean the prior is the mean initial state, and it follows
        # reset(options={"initial_state": ...}) so that an estimator starts where the episode does.
        self._prior_follows_initial = prior_mean is None
        self.prior_mean = (
            self.initial_state.copy()
            if prior_mean is None
            else as_finite_array(prior_mean, "prior_mean", (n,))
        )
        self.prior_cov = np.eye(n) if prior_cov is None else _as_cov(prior_cov, "prior_cov", n)

        self.integrator = integrator
        if process_intensity is not None and integrator != "euler-maruyama":
            raise ValueError("process_intensity is only used with integrator='euler-maruyama'")
        self.process_intensity = (
            model.process_cov * self.dt
            if process_intensity is None
            else _as_cov(process_intensity, "process_intensity", n)
        )

        # --- constants of the step, computed once
        self._n, self._m, self._p = n, m, p
        self._n_noise = n + p
        self._em = integrator == "euler-maruyama"
        self._w_factor = (
            psd_factor(self.process_intensity) * np.sqrt(self.dt)
            if self._em
            else psd_factor(model.process_cov) * self.dt
        )
        self._v_factor = psd_factor(model.meas_cov)
        self._x0_factor = psd_factor(self.initial_state_cov)
        self._x_target = model.x_target.copy()
        self._Q = model.Q.copy()
        self._q2 = tuple(self._Q.ravel().tolist()) if n == 2 else ()
        self._xt0, self._xt1 = (float(model.x_target[0]), float(model.x_target[1])) if n == 2 else (0.0, 0.0)
        self._R = model.R.copy()
        self._action_shape = (m,)
        self._action_low = model.action_low.copy()
        self._action_high = model.action_high.copy()
        self._low_list = model.state_low.tolist()
        self._high_list = model.state_high.tolist()
        self._bounds_finite = bool(
            np.all(np.isfinite(model.state_low)) and np.all(np.isfinite(model.state_high))
        )
        self._custom_region = type(model).in_safe_region is not SDCModel.in_safe_region

        self.action_space = spaces.Box(self._action_low, self._action_high, shape=(m,), dtype=np.float64)
        obs_low, obs_high = self._observation_bounds()
        self._obs_low = np.asarray(obs_low, dtype=np.float64).reshape(p)
        self._obs_high = np.asarray(obs_high, dtype=np.float64).reshape(p)
        self.observation_space = spaces.Box(self._obs_low, self._obs_high, shape=(p,), dtype=np.float64)
        self._obs_low_list = self._obs_low.tolist()
        self._obs_high_list = self._obs_high.tolist()
        self._u_lo = float(self._action_low[0])
        self._u_hi = float(self._action_high[0])
        self._r00 = float(self._R[0, 0])

        # --- the plain-float step of 2-state, 1-input, 1-output models (about 2x faster than numpy on
        # 2-vectors); it performs the same floating-point operations as SDREVectorEnv, column by column
        f2 = scalar_twin(model, "f_scalar", "f")
        h2 = scalar_twin(model, "h_scalar", "h")
        self._fast2 = (
            n == 2 and m == 1 and p == 1 and not self._em and f2 is not None and h2 is not None
            and type(model).flow is SDCModel.flow and not self._custom_region
        )
        self._f2, self._h2 = f2, h2
        self._rk4_h = model.dt / model.substeps
        self._rk4_k = model.substeps
        wf = self._w_factor
        self._w4 = tuple(wf.ravel().tolist()) if n == 2 else ()
        self._v00 = float(self._v_factor[0, 0]) if p == 1 else 0.0
        self._box = (*self._low_list, *self._high_list) if n == 2 else ()
        self._obs_box = (self._obs_low_list[0], self._obs_high_list[0]) if p == 1 else (0.0, 0.0)

        # --- episode state (set by reset)
        self.state: np.ndarray = self.initial_state.copy()
        self._k = 0
        self._needs_reset = True
        self._last_u = np.zeros(m)
        self._trail: deque[tuple[float, ...]] | None = (
            deque(maxlen=self.trail_length) if render_mode else None
        )
        self._screen: Any = None
        self._clock: Any = None

    # ----------------------------------------------------------------- helpers
    @staticmethod
    def _model_from(model: SDCModel | None, model_cls: type[SDCModel], model_kwargs: dict[str, Any]) -> SDCModel:
        """``model`` as given, else ``model_cls(**model_kwargs)``; both at once is a ValueError."""
        if model is not None and model_kwargs:
            raise ValueError(
                f"pass either model or model keywords, not both (got model and {sorted(model_kwargs)})"
            )
        return model_cls(**model_kwargs) if model is None else model

    @property
    def t(self) -> float:
        """Time of ``self.state`` in seconds since the last reset."""
        return self._k * self.dt

    def _check_state(self, value: Any, name: str) -> np.ndarray:
        x = as_finite_array(value, name, (self.model.n_state,)).copy()
        if not bool(self.model.in_safe_region(x)):
            raise ValueError(
                f"{name} must lie inside the model's safe region "
                f"[{self.model.state_low.tolist()}, {self.model.state_high.tolist()}], got {x.tolist()}"
            )
        return x

    def _observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(low (p,), high (p,))`` of the observation space.

        Default: when the safe region is a finite box and ``h`` is affine (``C(x)``
        constant over the box), the image of the box under ``h`` padded by
        ``10`` measurement standard deviations; otherwise ``(-inf, inf)``.
        Observations are clipped to these bounds, which only ever acts on the
        last step of an episode that leaves the safe region.
        """
        model, p = self.model, self._p
        unbounded = (np.full(p, -np.inf), np.full(p, np.inf))
        if not self._bounds_finite or self._n > 12:
            return unbounded
        corners = np.array(list(itertools.product(*zip(model.state_low, model.state_high, strict=True))))
        c_corners = np.asarray(model.C(corners))
        c_target = np.asarray(model.C(model.x_target))
        if not np.allclose(c_corners, c_target, rtol=1e-12, atol=1e-12):
            return unbounded
        y = np.asarray(model.h(corners), dtype=np.float64).reshape(len(corners), p)
        pad = _OBS_PAD_SIGMAS * np.sqrt(np.diag(model.meas_cov))
        low, high = y.min(axis=0) - pad, y.max(axis=0) + pad
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            return unbounded
        return low, high

    def _coerce_action(self, action: Any) -> np.ndarray:
        """Slow path of :meth:`step`: lists, scalars, other dtypes."""
        m = self._m
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be a real array of shape ({m},), got {action!r}") from exc
        if a.shape != self._action_shape:
            if a.ndim == 0 and m == 1:
                return a.reshape(1)
            scalar = " (or a scalar)" if m == 1 else ""
            raise ValueError(f"action must have shape ({m},){scalar}, got shape {a.shape}")
        return a

    def _clip_obs(self, y: np.ndarray) -> np.ndarray:
        """``y`` clipped to the observation space (a no-op but for a state far outside the safe region)."""
        for v, lo, hi in zip(y.tolist(), self._obs_low_list, self._obs_high_list, strict=True):
            if not lo <= v <= hi:
                return np.minimum(np.maximum(y, self._obs_low), self._obs_high)
        return y

    def _inside(self, x: np.ndarray) -> bool:
        """``x`` is finite and inside the model's safe region."""
        if self._custom_region:
            return bool(np.all(np.isfinite(x))) and bool(self.model.in_safe_region(x))
        for v, lo, hi in zip(x.tolist(), self._low_list, self._high_list, strict=True):
            if not lo <= v <= hi:  # False for NaN too
                return False
        return self._bounds_finite or bool(np.all(np.isfinite(x)))

    # --------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        :param seed: seeds ``self.np_random`` (and with it every noise draw).
        :param options: ``{"initial_state": (n,)}`` sets the initial state
            exactly (no randomisation; it must be finite and in the safe region).
        :returns: ``(observation (p,), info)``; the observation is ``h(x0) + v0``.
        """
        super().reset(seed=seed)
        x_fixed = None
        if options:
            unknown = set(options) - set(_RESET_OPTIONS)
            if unknown:
                raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: {list(_RESET_OPTIONS)}")
            if options.get("initial_state") is not None:
                x_fixed = self._check_state(options["initial_state"], "initial_state")
        n = self._n
        xi = self.np_random.standard_normal(self._n_noise)
        if x_fixed is not None:
            x0 = x_fixed
        elif n == 2:  # the products written out, in the operation order of the vector env
            f = self._x0_factor
            z0, z1 = float(xi[0]), float(xi[1])
            x0 = self.initial_state + np.array((f[0, 0] * z0 + f[0, 1] * z1, f[1, 0] * z0 + f[1, 1] * z1))
        else:
            x0 = self.initial_state + self._x0_factor.dot(xi[:n])
        y = self._clip_obs(self.model.h(x0) + self._v_factor.dot(xi[n:]))
        self.state = x0
        if self._prior_follows_initial:
            self.prior_mean = (x_fixed if x_fixed is not None else self.initial_state).copy()
        self._k = 0
        self._needs_reset = False
        self._last_u = np.zeros(self._m)
        if self._trail is not None:
            self._trail.clear()
            self._trail.append(tuple(x0.tolist()))
        if self.render_mode == "human":
            self.render()
        info = {
            "state": x0.copy(),
            "action": np.zeros(self._m),
            "measurement": y.copy(),
            "t": 0.0,
            "termination_reason": None,
        }
        return y, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` over one sample interval ``dt``.

        :param action: ``(m,)`` in the model's action units (a scalar when ``m == 1``);
            values outside the action box are clipped, NaN or inf raise ValueError.
        :returns: ``(observation (p,), reward, terminated, truncated=False, info)``.
            ``reward = -(e'Qe + u'Ru) dt`` with the state before the step and the
            clipped action. ``terminated`` when the new state leaves the safe
            region or is not finite (then the observation is the measurement of
            the last finite state and :meth:`reset` must be called).
        """
        if self._needs_reset:
            raise RuntimeError(
                "call reset() before step() (and again after a non-finite state ended the episode)"
            )
        if self._fast2:
            return self._step_fast2(action)
        a = action
        if type(a) is not np.ndarray or a.dtype != np.float64 or a.shape != self._action_shape:
            a = self._coerce_action(a)
        if self._m == 1:  # scalar fast path
            a0 = float(a[0])
            if a0 - a0 != 0.0:  # NaN or inf
                raise ValueError(f"action must be finite (no NaN or inf) with shape (1,), got {a!r}")
            if not self._u_lo <= a0 <= self._u_hi:
                a0 = min(max(a0, self._u_lo), self._u_hi)
            u = np.array([a0])
            u_cost = self._r00 * a0 * a0
        else:
            if not np.all(np.isfinite(a)):
                raise ValueError(f"action must be finite (no NaN or inf) with shape ({self._m},), got {a!r}")
            u = np.minimum(np.maximum(a, self._action_low), self._action_high)
            u_cost = float(u.dot(self._R.dot(u)))

        x = self.state
        if self._n == 2:  # plain floats, in the operation order the vector env repeats exactly
            e0 = float(x[0]) - self._xt0
            e1 = float(x[1]) - self._xt1
            q = self._q2
            state_cost = e0 * (q[0] * e0 + q[1] * e1) + e1 * (q[2] * e0 + q[3] * e1)
        else:
            e = x - self._x_target
            state_cost = float(e.dot(self._Q.dot(e)))
        reward = -(state_cost + u_cost) * self.dt

        n = self._n
        xi = self.np_random.standard_normal(self._n_noise)
        if n == 2:  # the noise products written out, in the operation order of the vector env
            z0, z1 = float(xi[0]), float(xi[1])
            w00, w01, w10, w11 = self._w4
            w = np.array((w00 * z0 + w01 * z1, w10 * z0 + w11 * z1))
        else:
            w = self._w_factor.dot(xi[:n])
        if self._em:
            x_new = x + self.model.f(x, u) * self.dt + w
        else:
            x_new = self.model.flow(x, u) + w
        v = self._v_factor.dot(xi[n:])

        self._k += 1
        self.state = x_new
        self._last_u = u
        if self._inside(x_new):
            reason = None
            y = self.model.h(x_new) + v
        elif np.all(np.isfinite(x_new)):
            reason = "left_safe_region"
            y = self.model.h(x_new) + v
        else:
            reason = "non_finite_state"
            self._needs_reset = True
            y = np.nan_to_num(self.model.h(x) + v)
        y = self._clip_obs(y)
        if self._trail is not None:
            self._trail.append(tuple(x_new.tolist()))
            if self.render_mode == "human":
                self.render()
        info = {
            "state": x_new.copy(),
            "action": u.copy(),
            "measurement": y.copy(),
            "t": self._k * self.dt,
            "termination_reason": reason,
        }
        return y, reward, reason is not None, False, info

    def _step_fast2(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """:meth:`step` of a 2-state, 1-input, 1-output model in plain floats (same results, same draws)."""
        a = action
        if type(a) is not np.ndarray or a.dtype != np.float64 or a.shape != self._action_shape:
            a = self._coerce_action(a)
        a0 = a.item()
        if a0 - a0 != 0.0:  # NaN or inf
            raise ValueError(f"action must be finite (no NaN or inf) with shape (1,), got {a!r}")
        if not self._u_lo <= a0 <= self._u_hi:
            a0 = min(max(a0, self._u_lo), self._u_hi)
        x0, x1 = self.state.tolist()
        e0 = x0 - self._xt0
        e1 = x1 - self._xt1
        q0, q1, q2, q3 = self._q2
        state_cost = e0 * (q0 * e0 + q1 * e1) + e1 * (q2 * e0 + q3 * e1)
        reward = -(state_cost + self._r00 * a0 * a0) * self.dt

        z0, z1, z2 = self.np_random.standard_normal(3).tolist()
        f0, f1 = SDCModel._rk4_scalar(self._f2, x0, x1, a0, self._rk4_h, self._rk4_k)
        w00, w01, w10, w11 = self._w4
        n0 = f0 + (w00 * z0 + w01 * z1)
        n1 = f1 + (w10 * z0 + w11 * z1)
        v = self._v00 * z2
        self._k += 1
        lo0, lo1, hi0, hi1 = self._box
        if lo0 <= n0 <= hi0 and lo1 <= n1 <= hi1 and (
            self._bounds_finite or (math.isfinite(n0) and math.isfinite(n1))
        ):
            reason = None
            y0 = self._h2(n0, n1) + v
        elif math.isfinite(n0) and math.isfinite(n1):
            reason = "left_safe_region"
            y0 = self._h2(n0, n1) + v
        else:
            reason = "non_finite_state"
            self._needs_reset = True
            y0 = float(np.nan_to_num(self._h2(x0, x1) + v))
        olo, ohi = self._obs_box
        if not olo <= y0 <= ohi:
            y0 = min(max(y0, olo), ohi)
        self.state = np.array((n0, n1))
        u = self._last_u = np.array((a0,))
        if self._trail is not None:
            self._trail.append((n0, n1))
            if self.render_mode == "human":
                self.render()
        info = {
            "state": np.array((n0, n1)),
            "action": u,  # fresh every step; the env never reads it back
            "measurement": np.array((y0,)),
            "t": self._k * self.dt,
            "termination_reason": reason,
        }
        return np.array((y0,)), reward, reason is not None, False, info

    # -------------------------------------------------------------- rendering
    def render(self) -> np.ndarray | None:
        """Draw the current state: an ``(H, W, 3)`` uint8 frame in ``"rgb_array"`` mode,
        a window in ``"human"`` mode (``None`` returned)."""
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode. "
                "You can specify the render_mode at initialization, "
                f'e.g. gym.make("{self.spec.id if self.spec else "..."}", render_mode="rgb_array")'
            )
            return None
        pygame = self._import_pygame()
        size = self.screen_size
        if self._screen is None:
            pygame.display.init()
            if self.render_mode == "human":
                self._screen = pygame.display.set_mode((size, size))
            else:
                self._screen = pygame.Surface((size, size))
            self._clock = pygame.time.Clock()
        surf = pygame.Surface((size, size))
        surf.fill((255, 255, 255))
        self._draw(surf)
        self._screen.blit(surf, (0, 0))
        if self.render_mode == "human":
            pygame.event.pump()
            self._clock.tick(self.metadata["render_fps"])
            pygame.display.flip()
            return None
        return np.transpose(np.array(pygame.surfarray.pixels3d(self._screen)), axes=(1, 0, 2))

    @staticmethod
    def _import_pygame() -> Any:
        import os

        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        try:
            import pygame
        except ImportError as exc:
            raise gym.error.DependencyNotInstalled(
                'pygame is not installed, run `pip install "gymnasium[classic_control]"`'
            ) from exc
        return pygame

    def _phase_view(self) -> tuple[tuple[float, float], tuple[float, float]]:
        if self.phase_extent is not None:
            return self.phase_extent
        x_star = self._x_target
        half = 3.0 * max(1.0, float(np.max(np.abs(self.initial_state - x_star))))
        view = []
        for i in range(2):
            c = float(x_star[i]) if i < self._n else 0.0
            lo, hi = c - half, c + half
            if i < self._n and self._bounds_finite:
                lo, hi = max(lo, self._low_list[i]), min(hi, self._high_list[i])
            view.append((lo, hi))
        return view[0], view[1]

    def _draw(self, surface: Any) -> None:
        """Subclass hook: draw the current state on the pygame ``surface`` (y axis down).

        Default: the phase plane of the first two state components (the second
        is 0 when ``n == 1``) with the target as a cross and a fading trail of
        the last ``trail_length`` states.
        """
        import pygame

        size = surface.get_width()
        (a0, a1), (b0, b1) = self._phase_view()

        def pix(state: tuple[float, ...]) -> tuple[int, int]:
            px = (state[0] - a0) / (a1 - a0) * size
            py = size - ((state[1] if len(state) > 1 else 0.0) - b0) / (b1 - b0) * size
            return int(np.clip(px, -1e4, 1e4)), int(np.clip(py, -1e4, 1e4))

        grey, point = (200, 200, 200), (204, 77, 77)
        tx, ty = pix(tuple(self._x_target.tolist()))
        pygame.draw.line(surface, grey, (0, ty), (size, ty))
        pygame.draw.line(surface, grey, (tx, 0), (tx, size))
        pygame.draw.line(surface, (0, 0, 0), (tx - 6, ty - 6), (tx + 6, ty + 6), 2)
        pygame.draw.line(surface, (0, 0, 0), (tx - 6, ty + 6), (tx + 6, ty - 6), 2)
        trail = list(self._trail) if self._trail is not None else [tuple(self.state.tolist())]
        pts = [pix(s) for s in trail]
        k = len(pts)
        for i in range(1, k):
            w = i / k  # 0: oldest (faded to white), 1: newest
            colour = tuple(int(255 + (c - 255) * w) for c in (51, 102, 204))
            pygame.draw.line(surface, colour, pts[i - 1], pts[i], 2)
        if pts:
            pygame.draw.circle(surface, point, pts[-1], 7)

    def close(self) -> None:
        """Close the pygame window or surface (safe to call more than once)."""
        if self._screen is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self._screen = None
            self._clock = None
