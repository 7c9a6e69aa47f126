"""Native vector envs (``gymnasium.make_vec(id, num_envs=N)``): the ``N`` states in one ``(N, n)``
array, stepped by :func:`~sdre_gym.envs.base.simulator_kernel`, the single env's step, from the
single env class's :meth:`~sdre_gym.envs.base.SDREEnv.build_config`. Per copy everything is the
single env's, with Gymnasium's ``AutoresetMode.NEXT_STEP``; the autoreset and the random-number
layouts (``rng``) are in docs/envs.md, "Vector envs".
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from sdre_gym.envs.base import (
    RESET,
    RESET_EXACT,
    SKIP,
    STEP,
    TERMINATION_REASONS,
    BatchSetup,
    SDREEnv,
    check_actions,
    check_int,
    initial_states,
    state_property,
)
from sdre_gym.envs.pendulum import SDREPendulumEnv
from sdre_gym.envs.vanderpol import SDREVanDerPolEnv

__all__ = ["SDREVectorEnv", "SDREPendulumVectorEnv", "SDREVanDerPolVectorEnv", "RNG_LAYOUTS", "MAX_NUM_ENVS"]

RNG_LAYOUTS = ("shared", "per-env")
#: the largest number of copies a vector env accepts
MAX_NUM_ENVS = 2**24
_REASONS = np.array(TERMINATION_REASONS, dtype=object)
# step() hands the kernel its "done at the previous step" flags viewed as int8 modes
assert (STEP, RESET) == (0, 1)


class SDREVectorEnv(BatchSetup, VectorEnv):
    """``num_envs`` copies of a single sdre-gym env, stepped together by the single env's kernel.

    :param num_envs: number of copies ``N``, an integer in ``[1, 2**24]``.
    :param max_episode_steps: truncation horizon in steps, an integer >= 1 (1000 = 10 s at dt = 0.01).
    :param rng: ``"shared"`` (one draw for every copy) or ``"per-env"`` (copy ``i`` equals the
        single env at ``seed + i``, bit for bit).
    :param render_mode: only ``None`` (render a single env instead).
    :param kwargs: the keywords of the single env class :attr:`single_env_cls`.

    Observations ``(N, p)``, actions ``(N, m)`` (``(N,)`` when ``m == 1``), rewards ``(N,)``;
    ``info`` as in docs/envs.md, "Vector envs". Attributes: ``model``, ``nominal_model``,
    ``config``, ``state``, ``dt``, ``num_envs``, ``max_episode_steps``, ``prior_mean``,
    ``prior_cov``, ``initial_state``, ``rng_layout``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}
    #: the single env whose keywords, defaults and step the copies share
    single_env_cls: ClassVar[type[SDREEnv]] = SDREEnv

    def __init__(self, num_envs: int = 1, *, max_episode_steps: int = 1000, rng: str = "shared",
                 render_mode: str | None = None, **kwargs: Any) -> None:
        N = check_int(num_envs, "num_envs", 1, MAX_NUM_ENVS)
        self.max_episode_steps = check_int(max_episode_steps, "max_episode_steps", 1)
        if not isinstance(rng, str) or rng not in RNG_LAYOUTS:
            raise ValueError(f"rng must be one of {RNG_LAYOUTS}, got {rng!r}")
        if render_mode is not None:
            raise ValueError("render_mode must be None for a vector env; render a single env instead")
        cfg = self.single_env_cls.build_config(**kwargs)
        self._setup(cfg, N)
        self.num_envs, self.rng_layout, self.render_mode = N, rng, None
        self.single_action_space, self.single_observation_space = cfg.spaces()
        self.observation_space = batch_space(self.single_observation_space, N)
        self.action_space = batch_space(self.single_action_space, N)
        self._steps, self._prev_done = np.zeros(N, dtype=np.int64), np.zeros(N, dtype=bool)
        self._obs = np.zeros((N, cfg.shape[2]))  # the last observations (kept by a partial reset)
        self._gens: list[np.random.Generator] | None = None
        self._started = False
        self._bind()

    state = state_property("_X", "True states ``(N, n)`` (a copy); assigning an ``(N, n)`` array sets them.")

    # ---------------------------------------------------------------- helpers
    def _run(self, mode: np.ndarray, U: np.ndarray, resetting: np.ndarray | None,
             fixed: dict[str, Any] | None = None, active: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """Draw every copy's randomness (docs/robustness.md's order) and run the kernel on ``mode (N,)``;
        ``resetting (N,)``: the copies that start an episode (or ``None``), ``fixed``: ``options["params"]``,
        ``active (N,)``: the copies not ``SKIP`` (``None``: all; the others draw nothing). Returns fresh
        ``(Ua, Y, reward, code, ended)``, ``Y`` before the faults' delivery."""
        pert = self._pert
        pert.draw(self.np_random if self._gens is None else self._gens, self._Z, resetting, fixed, active)
        pert.disturb(self._steps, self._X, self.dt)
        N, (_, m, p) = self.num_envs, self.config.shape
        Ua, Y, reward, code = np.empty((N, m)), np.empty((N, p)), np.empty(N), np.empty(N, dtype=np.int8)
        ended = self._kernel(mode, self._X, U, pert.D, self._Z, pert.P, self._consts, Ua, Y, reward, code)
        if self.config.custom_region:
            left = (mode == 0) & (code == 0) & ~np.asarray(self.model.in_safe_region(self._X), dtype=bool)
            code[left] = 1
            ended += int(left.sum())
        return Ua, Y, reward, code, ended

    def _info(self, Ua: np.ndarray, Y: np.ndarray, code: np.ndarray, ended: int,
              mask: np.ndarray | None = None) -> dict[str, Any]:
        N = self.num_envs
        info = {"state": self._X.copy(), "action": Ua, "measurement": Y.copy(), "t": self._steps * self.dt,
                "termination_reason": _REASONS.take(code) if ended else np.empty(N, dtype=object),  # Nones
                "left_safe_region": code == 1, "non_finite_state": code == 2, **self._pert.info(False)}
        masks = np.ones((len(info), N), dtype=bool) if mask is None else np.tile(mask, (len(info), 1))
        info.update(zip(["_" + key for key in info], masks, strict=True))  # one block, a row per key
        return info

    def _seed(self, seed: Any) -> None:
        if self.rng_layout == "shared":
            if seed is not None and not isinstance(seed, int | np.integer):
                raise ValueError("seed must be an int or None with rng='shared' (lists need rng='per-env')")
            super().reset(seed=None if seed is None else check_int(seed, "seed", 0))
            self._pert.seed(None if seed is None else int(seed), self.np_random)
            return
        if seed is None:
            if self._gens is None:  # the faults' generator is then drawn from these on first use
                self._gens = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
            return
        if isinstance(seed, int | np.integer):
            seeds = [check_int(seed, "seed", 0) + i for i in range(self.num_envs)]
        else:
            seeds = [check_int(s, "seed", 0) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or a list of {self.num_envs} ints, got {len(seeds)}")
        self._gens = [seeding.np_random(s)[0] for s in seeds]
        self._pert.seed(seeds, self._gens[0])

    # -------------------------------------------------------------- gym API
    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every copy.

        :param seed: an int ``s`` (copy ``i`` gets ``s + i`` in ``"per-env"`` mode, the shared
            generator gets ``s``), a list of ``N`` ints (``"per-env"`` only), or ``None``.
        :param options: ``{"initial_state": (n,) or (N, n)}`` sets the initial states exactly;
            ``{"params": {name: value or (N,) values}}`` sets the truth's parameters for these
            episodes; ``{"reset_mask": (N,) bool}`` resets only those copies (Gymnasium's partial
            reset: no ``seed`` then; the other copies keep their state, their episode and their
            last observation, and their ``info`` masks are false).
        :returns: ``(observations (N, p), info)`` (the keys of :meth:`step`'s ``info``).
        """
        opts = dict(options or {})
        mask = opts.pop("reset_mask", None)
        xs = initial_states(self.model, opts, self._X.shape)
        fixed = self.config.param_space.check_fixed(opts["params"]) if "params" in opts else None
        N = self.num_envs
        if mask is not None:
            mask = np.array(mask)
            if mask.dtype != np.bool_ or mask.shape != (N,):
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({N},), got {mask!r}")
            if not self._started:
                raise RuntimeError("call reset() without a reset_mask first")
            if seed is not None:
                raise ValueError("seed must be None with options['reset_mask'] (the copies keep their generators)")
        else:
            self._seed(seed)
        resetting = np.ones(N, dtype=bool) if mask is None else mask
        if xs is not None:
            self._X[resetting] = xs[resetting]
        mode = np.where(resetting, np.int8(RESET if xs is None else RESET_EXACT), np.int8(SKIP)).astype(np.int8)
        Ua, Y, _, code, _ = self._run(mode, self._X, resetting, fixed, mask)
        self._steps[resetting] = 0
        self._prev_done[resetting] = False
        self._started = True
        obs = self._pert.deliver(Y, self._steps, resetting, mask)
        if mask is not None:
            keep = ~mask
            obs[keep], Ua[keep], code[keep] = self._obs[keep], 0.0, 0
        self._obs = obs
        return obs.copy(), self._info(Ua, obs, code, 0, mask)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every copy by ``dt``; copies done at the previous step are reset instead.

        :param actions: ``(N, m)`` (or ``(N,)`` when ``m == 1``); clipped to the action box;
            NaN, inf or complex values raise ValueError.
        :returns: ``(observations (N, p), rewards (N,), terminated (N,), truncated (N,), info)``.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        U = check_actions(actions, (self.num_envs, self.config.shape[1]), "actions")
        done = self._prev_done
        resetting = done.copy() if done.any() else None
        Ua, Y, reward, code, ended = self._run(done.view(np.int8), U, resetting)  # done: RESET (1), others STEP (0)
        steps = self._steps
        steps += 1
        if resetting is not None:
            steps[done] = 0
        Y = self._pert.deliver(Y, steps, resetting)
        self._obs = Y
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
