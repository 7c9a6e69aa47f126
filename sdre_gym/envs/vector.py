"""Native vector envs: all copies of an sdre-gym env stepped by the single env's kernel.

``gymnasium.make_vec("SDREPendulum-v0", num_envs=N)`` (the default
``vectorization_mode`` for these ids is ``"vector_entry_point"``) builds an
:class:`SDREVectorEnv`, which keeps the ``N`` states as one ``(N, n)`` array and
steps them with :func:`~sdre_gym.envs.base.simulator_kernel`, the very step of the
single env (:class:`~sdre_gym.envs.base.SDREEnv`, a batch of one), in the manner of
Gymnasium's ``CartPoleVectorEnv``. Both envs build their
:class:`~sdre_gym.envs.base.SimConfig` with the single env class's
:meth:`~sdre_gym.envs.base.SDREEnv.build_config`, so per copy the simulation, reward,
termination, observation and ``info`` content (batched) are the single env's, with
truncation at ``max_episode_steps``.

**Autoreset** follows Gymnasium's vector convention ``AutoresetMode.NEXT_STEP``:
a copy that terminated or was truncated at step ``t`` is reset by the *next*
``step`` call, which ignores its action and returns its reset observation with
reward 0 and ``terminated = truncated = False``.

**Random numbers.** Two layouts, chosen by ``rng``:

``"per-env"`` (exact)
    copy ``i`` owns a generator seeded exactly as a single env reset with
    ``seed + i`` (Gymnasium's ``SyncVectorEnv`` convention) and draws the same
    ``n + p`` normals per reset and step, in the same order, into its row of the
    ``(N, n + p)`` noise block. Since the step is the same compiled kernel, each copy's
    trajectory equals the single env's for that seed, bit for bit (tested), at the cost
    of ``N`` small draws per step.
``"shared"`` (default, fast)
    one generator fills the whole ``(N, n + p)`` block with one draw per step. Each
    copy's noise has exactly the single env's distribution, but not its realisation:
    trajectories match the single env *in distribution* (tested statistically).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sdre_gym.envs.base import RESET, RESET_EXACT, STEP, TERMINATION_REASONS, SDREEnv, check_int
from sdre_gym.envs.pendulum import SDREPendulumEnv
from sdre_gym.envs.vanderpol import SDREVanDerPolEnv

__all__ = ["SDREVectorEnv", "SDREPendulumVectorEnv", "SDREVanDerPolVectorEnv", "RNG_LAYOUTS", "MAX_NUM_ENVS"]

RNG_LAYOUTS = ("shared", "per-env")
#: the largest number of copies a vector env accepts
MAX_NUM_ENVS = 2**24
_REASONS = np.array(TERMINATION_REASONS, dtype=object)
# step() hands the kernel its "done at the previous step" flags viewed as int8 modes
assert (STEP, RESET) == (0, 1)


class SDREVectorEnv(VectorEnv):
    """``num_envs`` copies of a single sdre-gym env, stepped together by the single env's kernel.

    :param num_envs: number of copies ``N``, an integer in ``[1, 2**24]``.
    :param max_episode_steps: truncation horizon in steps, an integer >= 1 (1000 = 10 s at dt = 0.01).
    :param rng: ``"shared"`` or ``"per-env"`` (see the module docstring).
    :param render_mode: only ``None`` is supported for vector envs (render a single env instead).
    :param kwargs: every keyword of the single env class :attr:`single_env_cls` (a ready
        ``model`` or model keywords, ``initial_state``, ``initial_state_cov``, ``prior_mean``,
        ``prior_cov``, ``integrator``, ``process_intensity``), validated by its
        :meth:`~sdre_gym.envs.base.SDREEnv.build_config`.

    Observations ``(N, p)``, actions ``(N, m)`` (``(N,)`` accepted when ``m == 1``; clipped
    per copy), rewards ``(N,)``.

    ``info`` (Gymnasium's vector convention: each key ``k`` has a boolean mask ``"_k" (N,)``,
    all true here) holds the single env's keys, batched: ``"state" (N, n)`` (after the step;
    the reset state for copies that were reset), ``"action" (N, m)`` (applied; zeros for
    copies that were reset), ``"measurement" (N, p)`` (equal to the observations),
    ``"t" (N,)`` (s), ``"termination_reason" (N,)`` (object: ``None``,
    ``"left_safe_region"`` or ``"non_finite_state"``), and the flags
    ``"left_safe_region" (N,)`` and ``"non_finite_state" (N,)``.

    Attributes: ``model``, ``config`` (the :class:`~sdre_gym.envs.base.SimConfig`),
    ``state (N, n)`` (reading gives a copy, assigning an ``(N, n)`` array sets it), ``dt``,
    ``num_envs``, ``max_episode_steps``, ``prior_mean``, ``prior_cov``, ``initial_state``,
    ``rng_layout``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}
    #: the single env whose keywords, defaults and step the copies share
    single_env_cls: ClassVar[type[SDREEnv]] = SDREEnv

    def __init__(
        self,
        num_envs: int = 1,
        *,
        max_episode_steps: int = 1000,
        rng: str = "shared",
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        N = check_int(num_envs, "num_envs", 1, MAX_NUM_ENVS)
        self.max_episode_steps = check_int(max_episode_steps, "max_episode_steps", 1)
        if not isinstance(rng, str) or rng not in RNG_LAYOUTS:
            raise ValueError(f"rng must be one of {RNG_LAYOUTS}, got {rng!r}")
        if render_mode is not None:
            raise ValueError("render_mode must be None for a vector env; render a single env instead")
        cfg = self.single_env_cls.build_config(**kwargs)
        n, m, p = cfg.shape
        self.config = cfg
        self.model = cfg.model
        self.dt = cfg.dt
        self.num_envs = N
        self.rng_layout = rng
        self.render_mode = None
        self.prior_mean = cfg.prior_mean.copy()
        self.prior_cov = cfg.prior_cov.copy()
        self.initial_state = cfg.initial_state.copy()
        self.single_action_space, self.single_observation_space = cfg.spaces()
        self.observation_space = batch_space(self.single_observation_space, N)
        self.action_space = batch_space(self.single_action_space, N)

        self._shape = (n, m, p)
        # writable copies: the kernel sees one array type, also after a deep copy or unpickling
        self._consts, self._params = np.array(cfg.constants), np.array(cfg.params)
        self._X = np.tile(cfg.initial_state, (N, 1))
        self._Z = np.zeros((N, n + p))
        self._steps = np.zeros(N, dtype=np.int64)
        self._prev_done = np.zeros(N, dtype=bool)
        self._gens: list[np.random.Generator] | None = None
        self._started = False
        self._kernel = cfg.kernel()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_kernel", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._kernel = self.config.kernel()

    # ---------------------------------------------------------------- state
    @property
    def state(self) -> np.ndarray:
        """True states ``(N, n)`` (a copy); assigning an ``(N, n)`` array sets them."""
        return self._X.copy()

    @state.setter
    def state(self, value: Any) -> None:
        x = np.asarray(value, dtype=np.float64)
        if x.shape != self._X.shape:
            raise ValueError(f"state must have shape {self._X.shape}, got {x.shape}")
        self._X[:] = x

    # ---------------------------------------------------------------- helpers
    def _draw(self) -> None:
        """Fill the ``(N, n + p)`` noise block for one reset or step of every copy."""
        if self._gens is None:
            self.np_random.standard_normal(out=self._Z)
        else:
            for g, row in zip(self._gens, self._Z, strict=True):
                g.standard_normal(out=row)

    def _run(self, mode: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, ...]:
        """The kernel on every copy; returns fresh ``(Ua, Y, reward, code, ended)``."""
        N = self.num_envs
        _, m, p = self._shape
        Ua, Y, reward, code = np.empty((N, m)), np.empty((N, p)), np.empty(N), np.empty(N, dtype=np.int8)
        ended = self._kernel(mode, self._X, U, self._Z, self._params, self._consts, Ua, Y, reward, code)
        if self.config.custom_region:
            left = (mode == 0) & (code == 0) & ~np.asarray(self.model.in_safe_region(self._X), dtype=bool)
            code[left] = 1
            ended += int(left.sum())
        return Ua, Y, reward, code, ended

    def _info(self, Ua: np.ndarray, Y: np.ndarray, code: np.ndarray, ended: int) -> dict[str, Any]:
        N = self.num_envs
        ones = np.ones(N, dtype=bool)
        if ended:
            reasons = _REASONS.take(code)
            left, bad = code == 1, code == 2
        else:
            reasons = np.full(N, None, dtype=object)
            left, bad = np.zeros(N, dtype=bool), np.zeros(N, dtype=bool)
        return {
            "state": self._X.copy(), "_state": ones,
            "action": Ua, "_action": ones.copy(),
            "measurement": Y.copy(), "_measurement": ones.copy(),
            "t": self._steps * self.dt, "_t": ones.copy(),
            "termination_reason": reasons, "_termination_reason": ones.copy(),
            "left_safe_region": left, "_left_safe_region": ones.copy(),
            "non_finite_state": bad, "_non_finite_state": ones.copy(),
        }

    def _seed(self, seed: Any) -> None:
        N = self.num_envs
        if self.rng_layout == "shared":
            if seed is not None and not isinstance(seed, int | np.integer):
                raise ValueError("seed must be an int or None with rng='shared' (lists need rng='per-env')")
            super().reset(seed=None if seed is None else check_int(seed, "seed", 0))
            return
        if seed is None:
            if self._gens is None:
                self._gens = [seeding.np_random(None)[0] for _ in range(N)]
            return
        if isinstance(seed, int | np.integer):
            s0 = check_int(seed, "seed", 0)
            seeds = [s0 + i for i in range(N)]
        else:
            seeds = [check_int(s, "seed", 0) for s in seed]
            if len(seeds) != N:
                raise ValueError(f"seed must be an int or a list of {N} ints, got {len(seeds)}")
        self._gens = [seeding.np_random(s)[0] for s in seeds]

    def _check_actions(self, actions: Any) -> np.ndarray:
        """Validated actions ``(N, m)`` (``(N,)`` accepted when ``m == 1``), C-contiguous float64."""
        N, m = self.num_envs, self._shape[1]
        u = actions
        if type(u) is not np.ndarray or u.dtype != np.float64:
            raw = np.asarray(u)
            if raw.dtype.kind not in "biuf":
                raise ValueError(f"actions must be a real array of shape ({N}, {m}), got dtype {raw.dtype}")
            u = raw.astype(np.float64)
        if u.shape == (N,) and m == 1:
            u = u.reshape(N, 1)
        if u.shape != (N, m):
            raise ValueError(f"actions must have shape ({N}, {m}), got {u.shape}")
        if not math.isfinite(u.sum()) and not np.all(np.isfinite(u)):  # the sum: one pass, no temporary
            raise ValueError("actions must be finite (no NaN or inf)")
        return np.ascontiguousarray(u)

    # -------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every copy.

        :param seed: an int ``s`` (copy ``i`` gets ``s + i`` in ``"per-env"`` mode, the shared
            generator gets ``s``), a list of ``N`` ints (``"per-env"`` only), or ``None``.
        :param options: ``{"initial_state": (n,) or (N, n)}`` sets the initial states exactly.
        :returns: ``(observations (N, p), info)`` (the keys of :meth:`step`'s ``info``).
        """
        N, n = self._X.shape
        xs = None
        if options:
            unknown = set(options) - {"initial_state"}
            if unknown:
                raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: ['initial_state']")
            if options.get("initial_state") is not None:
                try:
                    given = np.broadcast_to(np.asarray(options["initial_state"], dtype=np.float64), (N, n))
                except ValueError as exc:
                    raise ValueError(f"initial_state must have shape ({n},) or ({N}, {n})") from exc
                xs = np.array([self.config.check_state(x, "initial_state") for x in given])
        self._seed(seed)
        if xs is not None:
            self._X[:] = xs
        mode = np.full(N, RESET if xs is None else RESET_EXACT, dtype=np.int8)
        self._draw()
        Ua, Y, _, code, _ = self._run(mode, self._X)
        self._steps[:] = 0
        self._prev_done[:] = False
        self._started = True
        return Y, self._info(Ua, Y, code, 0)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every copy by ``dt``; copies done at the previous step are reset instead.

        :param actions: ``(N, m)`` (or ``(N,)`` when ``m == 1``); clipped to the action box;
            NaN, inf or complex values raise ValueError.
        :returns: ``(observations (N, p), rewards (N,), terminated (N,), truncated (N,), info)``.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        U = self._check_actions(actions)
        done = self._prev_done
        self._draw()
        Ua, Y, reward, code, ended = self._run(done.view(np.int8), U)  # done copies: RESET (1), others STEP (0)
        steps = self._steps
        steps += 1
        if done.any():
            steps[done] = 0
        terminated = code != 0
        truncated = steps >= self.max_episode_steps
        if ended:
            truncated &= ~terminated
        self._prev_done = terminated | truncated
        return Y, reward, terminated, truncated, self._info(Ua, Y, code, ended)


class SDREPendulumVectorEnv(SDREVectorEnv):
    """Vector env of :class:`~sdre_gym.envs.pendulum.SDREPendulumEnv` (``gym.make_vec("SDREPendulum-v0", N)``)."""

    single_env_cls = SDREPendulumEnv


class SDREVanDerPolVectorEnv(SDREVectorEnv):
    """Vector env of :class:`~sdre_gym.envs.vanderpol.SDREVanDerPolEnv` (``gym.make_vec("SDREVanDerPol-v0", N)``)."""

    single_env_cls = SDREVanDerPolEnv
