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
    one generator draws one ``(N, n + p)`` block per step. Each copy's noise has
    exactly the single env's distribution, but not its realisation: trajectories
    match the single env *in distribution* (tested statistically).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sdre_gym.envs.base import SDREEnv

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
    Attributes: ``model``, ``state (N, n)``, ``dt``, ``prior_mean``, ``prior_cov``.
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
        if int(num_envs) != num_envs or num_envs < 1:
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
        n, m, p = self.model.n_state, self.model.n_action, self.model.n_obs
        self._n, self._m, self._p = n, m, p
        self._wT = tpl._w_factor.T.copy()
        self._vT = tpl._v_factor.T.copy()
        self._x0T = tpl._x0_factor.T.copy()
        self._lo, self._hi = self.model.action_low, self.model.action_high
        self._obs_lo, self._obs_hi = tpl._obs_low, tpl._obs_high
        self._gens: list[np.random.Generator] | None = None
        N = self.num_envs
        self.state = np.tile(self.initial_state, (N, 1))
        self._steps = np.zeros(N, dtype=np.int64)
        self._prev_done = np.zeros(N, dtype=bool)
        self._last_obs = np.zeros((N, p))
        self._started = False

    # ---------------------------------------------------------------- noise
    def _normals(self) -> np.ndarray:
        """``(N, n + p)`` standard normals for one reset or step of every copy."""
        k = self._n + self._p
        if self._gens is None:
            return self.np_random.standard_normal((self.num_envs, k))
        return np.stack([g.standard_normal(k) for g in self._gens])

    def _initial(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self._n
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
        self._last_obs = y0
        self._started = True
        return y0.copy(), {"state": x0.copy(), "action": np.zeros((self.num_envs, self._m)),
                           "t": np.zeros(self.num_envs)}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every copy by ``dt``; copies done at the previous step are reset instead.

        :param actions: ``(N, m)`` (or ``(N,)`` when ``m == 1``); clipped to the action box;
            NaN or inf raise ValueError.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        N, n, m = self.num_envs, self._n, self._m
        u = np.asarray(actions, dtype=np.float64)
        if u.shape == (N,) and m == 1:
            u = u.reshape(N, 1)
        if u.shape != (N, m):
            raise ValueError(f"actions must have shape ({N}, {m}), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("actions must be finite (no NaN or inf)")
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
        x_new = model.flow(x, u) + xi[:, :n] @ self._wT
        y = model.h(x_new) + xi[:, n:] @ self._vT
        finite = np.all(np.isfinite(x_new), axis=-1)
        inside = finite & model.in_safe_region(np.where(finite[:, None], x_new, 0.0))
        left = finite & ~inside
        terminated = ~inside
        y = np.where(finite[:, None], y, self._last_obs)
        y = np.clip(y, self._obs_lo, self._obs_hi)
        self._steps += 1
        truncated = (self._steps >= self.max_episode_steps) & ~terminated
        # next-step autoreset of the copies that were done at the previous step
        done = self._prev_done
        if done.any():
            # their fresh draws: the same n + p normals a single env's reset makes
            x0, y0 = self._initial(xi[done])
            x_new[done], y[done] = x0, y0
            reward[done] = 0.0
            terminated[done] = False
            truncated[done] = False
            left[done] = False
            finite[done] = True
            u = u.copy()
            u[done] = 0.0
            self._steps[done] = 0
        self.state = x_new
        self._last_obs = y
        self._prev_done = terminated | truncated
        info = {"state": x_new.copy(), "action": u, "t": self._steps * self.dt,
                "left_safe_region": left, "non_finite_state": ~finite}
        return y.copy(), reward, terminated, truncated, info

    def close_extras(self, **kwargs: Any) -> None:
        self._tpl.close()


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


def make_pendulum_vector(num_envs: int = 1, **kwargs: Any) -> SDREVectorEnv:
    """Vector entry point of ``SDREPendulum-v0`` (``gym.make_vec``)."""
    return SDREPendulumVectorEnv(num_envs, **kwargs)


def make_vanderpol_vector(num_envs: int = 1, **kwargs: Any) -> SDREVectorEnv:
    """Vector entry point of ``SDREVanDerPol-v0`` (``gym.make_vec``)."""
    return SDREVanDerPolVectorEnv(num_envs, **kwargs)
