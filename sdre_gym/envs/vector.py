"""Native vector envs: all copies of an sdre-gym env stepped in numpy operations.

``gymnasium.make_vec("SDREPendulum-v0", num_envs=N)`` (the default
``vectorization_mode`` for these ids is ``"vector_entry_point"``) builds an
:class:`SDREVectorEnv`, which keeps the ``N`` states as one ``(N, n)`` array and
steps them with one batched RK4 flow, in the manner of Gymnasium's
``CartPoleVectorEnv``. Semantics per copy are those of the single env
(:class:`~sdre_gym.envs.base.SDREEnv`): the same simulation, reward,
termination, truncation at ``max_episode_steps``, observation and ``info``
content (batched).

**Autoreset** follows Gymnasium's vector convention ``AutoresetMode.NEXT_STEP``:
a copy that terminated or was truncated at step ``t`` is reset by the *next*
``step`` call, which ignores its action and returns its reset observation with
reward 0 and ``terminated = truncated = False``.

**Random numbers.** Two layouts, chosen by ``rng``:

``"per-env"`` (exact)
    copy ``i`` owns a generator seeded exactly as a single env reset with
    ``seed + i`` (Gymnasium's ``SyncVectorEnv`` convention) and draws the same
    ``n + p`` normals per reset and step. Each copy's trajectory then equals the
    single env's for that seed, bit for bit (tested), at the cost of ``N`` small
    draws per step.
``"shared"`` (default, fast)
    one generator draws one ``(n + p, N)`` block per step (row ``j``: normal
    ``j`` of every copy). Each copy's noise has
    exactly the single env's distribution, but not its realisation: trajectories
    match the single env *in distribution* (tested statistically).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sdre_gym.envs.base import SDREEnv
from sdre_gym.models.base import SDCModel, scalar_twin

__all__ = [
    "SDREVectorEnv",
    "SDREPendulumVectorEnv",
    "SDREVanDerPolVectorEnv",
    "make_pendulum_vector",
    "make_vanderpol_vector",
]

_RNG_LAYOUTS = ("shared", "per-env")


class SDREVectorEnv(VectorEnv):
    """``num_envs`` copies of a single sdre-gym env, stepped together.

    :param num_envs: number of copies ``N`` (>= 1).
    :param max_episode_steps: truncation horizon in steps (>= 1; 1000 = 10 s at dt = 0.01).
    :param rng: ``"shared"`` or ``"per-env"`` (see the module docstring).
    :param render_mode: only ``None`` is supported for vector envs (render a single env instead).
    :param kwargs: every keyword of the single env class (model parameters,
        ``initial_state``, ``initial_state_cov``, ``prior_mean``, ``prior_cov``, ...);
        validated by building one single env as a template.

    Observations ``(N, p)``, actions ``(N, m)`` (clipped per copy), rewards ``(N,)``.
    ``info`` holds ``"state" (N, n)`` (after the step; the reset state for copies
    that were reset), ``"action" (N, m)`` (applied; zeros for copies that were reset),
    ``"t" (N,)`` and ``"left_safe_region" (N,)``/``"non_finite_state" (N,)`` flags.

    Attributes: ``model``, ``state (N, n)`` (a view of the internal ``(n, N)``
    column layout; assigning an ``(N, n)`` array sets it), ``dt``, ``prior_mean``,
    ``prior_cov``, ``initial_state``, ``rng_layout``.

    **Speed.** For 2-state, 1-input, 1-output models with column twins
    (``f_columns``, ``h_columns``: both paper systems) one step works on
    contiguous ``(N,)`` columns with an RK4 written out over them, in the
    operation order of the single env's plain-float step (so ``"per-env"`` stays
    bit for bit); other models use the model's batched ``flow`` on ``(N, n)``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}
    single_env_cls: ClassVar[type[SDREEnv]]

    def __init__(
        self,
        num_envs: int = 1,
        *,
        max_episode_steps: int = 1000,
        rng: str = "shared",
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        if isinstance(num_envs, bool) or int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be an integer in [1, inf), got {num_envs!r}")
        if int(max_episode_steps) != max_episode_steps or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be an integer in [1, inf), got {max_episode_steps!r}")
        if rng not in _RNG_LAYOUTS:
            raise ValueError(f"rng must be one of {_RNG_LAYOUTS}, got {rng!r}")
        if render_mode is not None:
            raise ValueError("render_mode must be None for a vector env; render a single env instead")
        if kwargs.get("integrator", "rk4") != "rk4":
            raise ValueError("the vector env supports integrator='rk4' only")
        tpl = self.single_env_cls(**kwargs)
        self._tpl = tpl
        self.model = tpl.model
        self.dt = tpl.dt
        self.num_envs = int(num_envs)
        self.max_episode_steps = int(max_episode_steps)
        self.rng_layout = rng
        self.render_mode = None
        self.prior_mean = tpl.prior_mean.copy()
        self.prior_cov = tpl.prior_cov.copy()
        self.initial_state = tpl.initial_state.copy()
        self.single_observation_space = tpl.observation_space
        self.single_action_space = tpl.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

        model = self.model
        n, m, p = model.n_state, model.n_action, model.n_obs
        self._n, self._m, self._p = n, m, p
        self._wT = tpl._w_factor.T.copy()
        self._vT = tpl._v_factor.T.copy()
        self._x0T = tpl._x0_factor.T.copy()
        self._lo, self._hi = model.action_low, model.action_high
        self._obs_lo, self._obs_hi = tpl._obs_low, tpl._obs_high
        self._gens: list[np.random.Generator] | None = None

        # --- the column fast path (see the class docstring)
        fcol = scalar_twin(model, "f_columns", "f")
        hcol = scalar_twin(model, "h_columns", "h")
        self._fast = bool(tpl._fast2 and fcol is not None and hcol is not None)
        self._fcol, self._hcol = fcol, hcol
        self._rk4_h, self._rk4_k = tpl._rk4_h, tpl._rk4_k
        self._xt = (float(model.x_target[0]), float(model.x_target[1])) if n == 2 else ()
        self._q4 = tpl._q2
        self._r00 = tpl._r00
        self._u_lo, self._u_hi = tpl._u_lo, tpl._u_hi
        self._w4 = tpl._w4
        self._v00 = tpl._v00
        self._box = tpl._box
        self._bounds_finite = tpl._bounds_finite
        self._olo, self._ohi = tpl._obs_box
        self._neg_dt = -self.dt
        # 0-d twins of the column step's constants (the same values; cheaper as array operands)
        self._q4_0d = tuple(np.array(v) for v in self._q4)
        self._w4_0d = tuple(np.array(v) for v in self._w4)
        self._r00_0d, self._v00_0d, self._neg_dt_0d = np.array(self._r00), np.array(self._v00), np.array(self._neg_dt)

        N = self.num_envs
        self._X = np.ascontiguousarray(np.tile(self.initial_state, (N, 1)).T)  # (n, N) columns
        self._steps = np.zeros(N, dtype=np.int64)
        self._prev_done = np.zeros(N, dtype=bool)
        self._started = False

    # ---------------------------------------------------------------- state
    @property
    def state(self) -> np.ndarray:
        """True states ``(N, n)``: a view of the internal ``(n, N)`` columns (writes go through)."""
        return self._X.T

    @state.setter
    def state(self, value: Any) -> None:
        x = np.asarray(value, dtype=np.float64)
        if x.shape != (self.num_envs, self._n):
            raise ValueError(f"state must have shape ({self.num_envs}, {self._n}), got {x.shape}")
        self._X = np.ascontiguousarray(x.T)

    # ---------------------------------------------------------------- noise
    def _normals(self) -> np.ndarray:
        """``(N, n + p)`` standard normals for one reset or step of every copy."""
        k = self._n + self._p
        if self._gens is None:  # drawn as (n + p, N): each normal's column is contiguous
            return self.np_random.standard_normal((k, self.num_envs)).T
        out = np.empty((self.num_envs, k))
        for g, row in zip(self._gens, out, strict=True):
            g.standard_normal(out=row)
        return out

    def _initial(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Initial states ``(k, n)`` and clipped measurements ``(k, p)`` from reset draws ``xi (k, n + p)``.

        The same operations as the single env's reset (the noise products written out for ``n = 2``).
        """
        n = self._n
        if n == 2:
            f = self._x0T.T  # the single env's _x0_factor
            z0, z1 = xi[:, 0], xi[:, 1]
            x0 = np.empty((len(xi), 2))
            x0[:, 0] = self.initial_state[0] + (f[0, 0] * z0 + f[0, 1] * z1)
            x0[:, 1] = self.initial_state[1] + (f[1, 0] * z0 + f[1, 1] * z1)
        else:
            x0 = self.initial_state + xi[:, :n] @ self._x0T
        y0 = self.model.h(x0) + xi[:, n:] @ self._vT
        return x0, np.clip(y0, self._obs_lo, self._obs_hi)

    # -------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every copy.

        :param seed: an int ``s`` (copy ``i`` gets ``s + i`` in ``"per-env"`` mode, the shared
            generator gets ``s``), a list of ``N`` ints (``"per-env"`` only), or ``None``.
        :param options: ``{"initial_state": (n,) or (N, n)}`` sets the initial states exactly.
        :returns: ``(observations (N, p), info)`` with ``"state" (N, n)``, ``"action" (N, m)``, ``"t" (N,)``.
        """
        if self.rng_layout == "per-env":
            if seed is None and self._gens is None:
                seeds: list[int | None] = [None] * self.num_envs
            elif seed is None:
                seeds = []
            elif isinstance(seed, int | np.integer):
                seeds = [int(seed) + i for i in range(self.num_envs)]
            else:
                seeds = [int(s) for s in seed]
                if len(seeds) != self.num_envs:
                    raise ValueError(f"seed must be an int or a list of {self.num_envs} ints, got {len(seeds)}")
            if seeds:
                self._gens = [seeding.np_random(s)[0] for s in seeds]
        else:
            if seed is not None and not isinstance(seed, int | np.integer):
                raise ValueError("seed must be an int or None with rng='shared' (lists need rng='per-env')")
            super().reset(seed=None if seed is None else int(seed))
        xi = self._normals()
        x0, y0 = self._initial(xi)
        if options:
            unknown = set(options) - {"initial_state"}
            if unknown:
                raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: ['initial_state']")
            if options.get("initial_state") is not None:
                xs = np.broadcast_to(np.asarray(options["initial_state"], dtype=np.float64), x0.shape)
                for i in range(self.num_envs):
                    self._tpl._check_state(xs[i], "initial_state")
                x0 = xs.copy()
                y0 = np.clip(self.model.h(x0) + xi[:, self._n:] @ self._vT, self._obs_lo, self._obs_hi)
        self.state = x0
        self._steps[:] = 0
        self._prev_done[:] = False
        self._started = True
        return y0.copy(), {"state": x0.copy(), "action": np.zeros((self.num_envs, self._m)),
                           "t": np.zeros(self.num_envs)}

    def _check_actions(self, actions: Any) -> np.ndarray:
        """Validated actions ``(N, m)`` (``(N,)`` accepted when ``m == 1``)."""
        N, m = self.num_envs, self._m
        u = actions
        if type(u) is not np.ndarray or u.dtype != np.float64:
            u = np.asarray(u, dtype=np.float64)
        if u.shape == (N,) and m == 1:
            u = u.reshape(N, 1)
        if u.shape != (N, m):
            raise ValueError(f"actions must have shape ({N}, {m}), got {u.shape}")
        if not math.isfinite(u.sum()) and not np.all(np.isfinite(u)):  # the sum: one pass, no temporary
            raise ValueError("actions must be finite (no NaN or inf)")
        return u

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every copy by ``dt``; copies done at the previous step are reset instead.

        :param actions: ``(N, m)`` (or ``(N,)`` when ``m == 1``); clipped to the action box;
            NaN or inf raise ValueError.
        :returns: ``(observations (N, p), rewards (N,), terminated (N,), truncated (N,), info)``.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        u = self._check_actions(actions)
        if self._fast:
            return self._step_columns(u)
        return self._step_general(u)

    def _finish(
        self, X_new: np.ndarray, y: np.ndarray, reward: np.ndarray, u: np.ndarray, xi: np.ndarray,
        terminated: np.ndarray, left: np.ndarray, finite: np.ndarray, all_ok: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Truncation, next-step autoreset and ``info``; ``X_new (n, N)`` and ``y (N, p)`` are fresh arrays."""
        steps = self._steps
        steps += 1
        truncated = steps >= self.max_episode_steps
        if not all_ok:
            truncated &= ~terminated
        done = self._prev_done
        if done.any():
            # their fresh draws: the same n + p normals a single env's reset makes
            x0, y0 = self._initial(xi[done])
            X_new[:, done] = x0.T
            y[done] = y0
            reward[done] = 0.0
            terminated[done] = False
            truncated[done] = False
            left[done] = False
            finite[done] = True
            u = u.copy()
            u[done] = 0.0
            steps[done] = 0
        self._X = X_new
        self._prev_done = terminated | truncated
        # "state" (N, n): the transpose of a contiguous copy (a strided copy costs several times more)
        info = {"state": X_new.copy().T, "action": u, "t": steps * self.dt,
                "left_safe_region": left, "non_finite_state": ~finite}
        return y, reward, terminated, truncated, info  # y is fresh and the env keeps no reference

    def _step_columns(
        self, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """The fast path: the single env's plain-float step, elementwise on ``(N,)`` columns."""
        N = self.num_envs
        ua = np.minimum(np.maximum(u[:, 0], self._u_lo), self._u_hi)  # fresh (N,)
        X0, X1 = self._X[0], self._X[1]
        xt0, xt1 = self._xt
        e0 = X0 - xt0
        e1 = X1 - xt1 if xt1 != 0.0 else X1  # x - 0.0 is x
        q0, q1, q2, q3 = self._q4_0d  # 0-d: the same values without numpy's per-call float conversion
        if self._q4[1] == 0.0 and self._q4[2] == 0.0:  # the same values: the off-diagonal terms are exact zeros
            state_cost = e0 * (q0 * e0) + e1 * (q3 * e1)
        else:
            state_cost = e0 * (q0 * e0 + q1 * e1) + e1 * (q2 * e0 + q3 * e1)
        reward = (state_cost + self._r00_0d * ua * ua) * self._neg_dt_0d  # -(...) dt, exactly

        xi = self._normals()
        z0, z1 = xi[:, 0], xi[:, 1]
        f0, f1 = SDCModel._rk4_columns(self._fcol, X0, X1, ua, self._rk4_h, self._rk4_k)
        w00, w01, w10, w11 = self._w4_0d
        X_new = np.empty((2, N))
        # factor entries that are exactly 0 are skipped: x + 0 * z is x in value
        np.add(f0, _noise(w00, z0, w01, z1), out=X_new[0])
        np.add(f1, _noise(w10, z0, w11, z1), out=X_new[1])
        n0, n1 = X_new[0], X_new[1]
        y0 = self._hcol(n0, n1) + self._v00_0d * xi[:, 2]
        lo0, lo1, hi0, hi1 = self._box
        # two reductions decide the common case (NaN fails them too); the masks only otherwise
        if self._bounds_finite:
            (m0, m1), (M0, M1) = X_new.min(axis=1).tolist(), X_new.max(axis=1).tolist()
            all_ok = m0 >= lo0 and M0 <= hi0 and m1 >= lo1 and M1 <= hi1
        else:
            all_ok = False
        if all_ok:
            finite = np.ones(N, dtype=bool)
            left = np.zeros(N, dtype=bool)
            terminated = np.zeros(N, dtype=bool)
        else:
            inside = (n0 >= lo0) & (n0 <= hi0) & (n1 >= lo1) & (n1 <= hi1)
            finite = np.isfinite(n0) & np.isfinite(n1)
            inside &= finite
            left = finite & ~inside
            terminated = ~inside
            if not finite.all():  # the single env: h of the last finite state plus the new noise
                bad = ~finite
                y_old = self._hcol(X0[bad], X1[bad]) + self._v00 * xi[bad, 2]
                y0[bad] = np.nan_to_num(y_old)
        if not (y0.min() >= self._olo and y0.max() <= self._ohi):
            y0 = np.minimum(np.maximum(y0, self._olo), self._ohi)
        return self._finish(X_new, y0.reshape(N, 1), reward, ua.reshape(N, 1), xi, terminated, left, finite, all_ok)

    def _step_general(
        self, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Any model: its batched RK4 ``flow`` on ``(N, n)``."""
        n, m = self._n, self._m
        u = np.clip(u, self._lo, self._hi)
        model = self.model
        x = self.state
        e = x - model.x_target
        # same operation order as the single env, so rewards agree bit for bit
        if n == 2:
            e0, e1 = e[:, 0], e[:, 1]
            q = model.Q.ravel()
            state_cost = e0 * (q[0] * e0 + q[1] * e1) + e1 * (q[2] * e0 + q[3] * e1)
        else:
            state_cost = (e * (e @ model.Q.T)).sum(axis=1)
        if m == 1:
            action_cost = model.R[0, 0] * u[:, 0] * u[:, 0]
        else:
            action_cost = (u * (u @ model.R.T)).sum(axis=1)
        reward = -(state_cost + action_cost) * self.dt
        xi = self._normals()
        if n == 2:
            w00, w01, w10, w11 = self._w4
            z0, z1 = xi[:, 0], xi[:, 1]
            x_new = model.flow(x, u)
            x_new[:, 0] += w00 * z0 + w01 * z1
            x_new[:, 1] += w10 * z0 + w11 * z1
        else:
            x_new = model.flow(x, u) + xi[:, :n] @ self._wT
        y = model.h(x_new) + xi[:, n:] @ self._vT
        finite = np.all(np.isfinite(x_new), axis=-1)
        inside = finite & model.in_safe_region(np.where(finite[:, None], x_new, 0.0))
        left = finite & ~inside
        terminated = ~inside
        if not finite.all():
            bad = ~finite
            y[bad] = np.nan_to_num(model.h(x[bad]) + xi[bad, n:] @ self._vT)
        y = np.clip(y, self._obs_lo, self._obs_hi)
        return self._finish(np.ascontiguousarray(x_new.T), y, reward, u, xi, terminated, left, finite, False)

    def close_extras(self, **kwargs: Any) -> None:
        self._tpl.close()


def _noise(a: Any, za: np.ndarray, b: Any, zb: np.ndarray) -> np.ndarray | float:
    """``a za + b zb`` (the single env's order), skipping a term whose factor is exactly 0
    (``a``, ``b``: floats or 0-d arrays)."""
    if b == 0.0:
        return a * za if a != 0.0 else 0.0
    if a == 0.0:
        return b * zb
    return a * za + b * zb


def _single(name: str) -> type[SDREEnv]:
    if name == "pendulum":
        from sdre_gym.envs.pendulum import SDREPendulumEnv

        return SDREPendulumEnv
    from sdre_gym.envs.vanderpol import SDREVanDerPolEnv

    return SDREVanDerPolEnv


class SDREPendulumVectorEnv(SDREVectorEnv):
    """Vector twin of :class:`~sdre_gym.envs.pendulum.SDREPendulumEnv` (``gym.make_vec("SDREPendulum-v0", N)``)."""

    single_env_cls = _single("pendulum")


class SDREVanDerPolVectorEnv(SDREVectorEnv):
    """Vector twin of :class:`~sdre_gym.envs.vanderpol.SDREVanDerPolEnv`."""

    single_env_cls = _single("vanderpol")


def _with_estimator(
    venv: SDREVectorEnv, estimator: Any, estimator_kwargs: dict[str, Any] | None, include_covariance: bool
) -> Any:
    from sdre_gym.vector_wrappers import EstimatedVectorObservation
    from sdre_gym.wrappers import with_estimator

    return with_estimator(venv, estimator, EstimatedVectorObservation, estimator_kwargs, include_covariance)


def make_pendulum_vector(
    num_envs: int = 1,
    *,
    estimator: Any = None,
    estimator_kwargs: dict[str, Any] | None = None,
    include_covariance: bool = False,
    **kwargs: Any,
) -> Any:
    """Vector entry point of ``SDREPendulum-v0`` (``gym.make_vec``).

    :param num_envs: number of copies.
    :param estimator: ``None`` (the bare vector env), a registry name or a batched
        estimator: wraps the env in :class:`~sdre_gym.vector_wrappers.EstimatedVectorObservation`.
    :param estimator_kwargs: the estimator's keywords (with a name).
    :param include_covariance: see :class:`~sdre_gym.vector_wrappers.EstimatedVectorObservation`.
    :param kwargs: :class:`SDREVectorEnv` keywords (``max_episode_steps``, ``rng``, env and model keywords).
    """
    return _with_estimator(SDREPendulumVectorEnv(num_envs, **kwargs), estimator, estimator_kwargs, include_covariance)


def make_vanderpol_vector(
    num_envs: int = 1,
    *,
    estimator: Any = None,
    estimator_kwargs: dict[str, Any] | None = None,
    include_covariance: bool = False,
    **kwargs: Any,
) -> Any:
    """Vector entry point of ``SDREVanDerPol-v0`` (``gym.make_vec``); parameters as :func:`make_pendulum_vector`."""
    return _with_estimator(SDREVanDerPolVectorEnv(num_envs, **kwargs), estimator, estimator_kwargs, include_covariance)
