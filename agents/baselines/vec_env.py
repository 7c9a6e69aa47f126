"""A stable-baselines3 ``VecEnv`` over sdre-gym's native vector env.

``NativeVecEnv(gym.make_vec("SDREPendulum-v0", num_envs=64, estimator="sdre-kf"))`` lets
stable-baselines3 train on all 64 copies stepped by one compiled kernel call, instead of 64
single envs in a :class:`~stable_baselines3.common.vec_env.DummyVecEnv`::

    from stable_baselines3 import PPO
    venv = NativeVecEnv(gym.make_vec("SDREPendulum-v0", num_envs=64, estimator="sdre-kf"))
    PPO("MlpPolicy", venv, seed=0).learn(50_000)

**Autoreset.** The native vector env resets a copy that ended at step ``t`` at step ``t + 1``
(Gymnasium's ``NEXT_STEP`` mode). stable-baselines3 wants the reset in the same step: the
returned observation of an ended copy is the first observation of its next episode, the last
one goes to ``infos[i]["terminal_observation"]``. :class:`NativeVecEnv` therefore resets the
ended copies itself, right after the step, with the simulator kernel's per-copy modes (``RESET``
for the ended copies, ``SKIP`` for the others): one kernel run over the batch, through the
vector env's own ``_run``; the other copies' states and random streams are untouched. Each reset
copy draws its reset noise from its own generator (``rng="per-env"``) exactly as a single env's
``reset()`` would, and an estimator wrapper's copies are reset to the prior with the same mask, so copy ``i`` of a
``NativeVecEnv`` seeded ``s`` steps through the same episodes, bit for bit, as a single env in a
``DummyVecEnv`` seeded ``s + i`` (tests/test_native_vec_env.py). With ``rng="shared"`` the
reset noise of the ended copies comes from the shared generator.

**Conventions of stable-baselines3 followed:** ``infos[i]["terminal_observation"]`` and
``infos[i]["TimeLimit.truncated"]`` at the end of an episode (plus ``"termination_reason"``),
:attr:`reset_infos`, :meth:`seed` (applied at the next :meth:`reset`, copy ``i`` gets ``seed +
i``), :meth:`set_options`, ``render_mode = None``, :meth:`get_attr` / :meth:`set_attr` /
:meth:`env_method` on the vector env (all copies share it: ``indices`` selects how many times
the answer is repeated), and wrapping by ``VecNormalize`` / ``VecMonitor``.

**Actions** are scaled from ``[-1, 1]`` to the env's physical box (``rescale_action=True``, the
default, with Gymnasium's :func:`~gymnasium.wrappers.utils.rescale_box`, as
:class:`~gymnasium.wrappers.RescaleAction` does for a single env). **Observations** are the vector
env's (measurements, or estimates under an estimator) or, with ``observation="state"``, the true
states ``info["state"]`` (the ``"oracle"`` variant of :mod:`agents.variants`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers.utils import rescale_box

from sdre_gym.envs.vector import SDREVectorEnv
from sdre_gym.vector_wrappers import EstimatedVectorObservation

try:  # stable-baselines3 is in the rl extra
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError as exc:  # pragma: no cover - depends on the install
    raise ImportError('agents.baselines.vec_env needs stable-baselines3: pip install "sdre-gym[rl]"') from exc

__all__ = ["OBSERVATIONS", "NativeVecEnv"]

#: what :class:`NativeVecEnv` can observe
OBSERVATIONS: tuple[str, ...] = ("obs", "state")


def _layers(venv: Any) -> tuple[SDREVectorEnv, EstimatedVectorObservation | None]:
    """The native vector env and its estimator wrapper (or ``None``) of ``venv``."""
    if isinstance(venv, SDREVectorEnv):
        return venv, None
    if isinstance(venv, EstimatedVectorObservation) and isinstance(venv.env, SDREVectorEnv):
        return venv.env, venv
    raise ValueError(
        "venv must be an sdre-gym vector env (gym.make_vec(id, num_envs=N), optionally with estimator=...), "
        f"got {type(venv).__name__}"
    )


class NativeVecEnv(VecEnv):
    """stable-baselines3 ``VecEnv`` over :class:`~sdre_gym.envs.vector.SDREVectorEnv` (see the module docstring).

    :param venv: ``gym.make_vec(id, num_envs=N)`` or ``gym.make_vec(id, num_envs=N, estimator=...)``
        (an :class:`~sdre_gym.envs.vector.SDREVectorEnv`, bare or inside an
        :class:`~sdre_gym.vector_wrappers.EstimatedVectorObservation`).
    :param rescale_action: the agent acts in ``[-1, 1]`` (mapped to the physical box); ``False``:
        physical actions.
    :param observation: ``"obs"`` (the vector env's observation) or ``"state"`` (the true state).

    Observations ``(N, d)`` float64, actions ``(N, m)``, rewards ``(N,)`` float32 (as
    :class:`~stable_baselines3.common.vec_env.DummyVecEnv`), dones ``(N,)``.
    """

    def __init__(self, venv: gym.vector.VectorEnv, *, rescale_action: bool = True, observation: str = "obs") -> None:
        base, est = _layers(venv)
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {list(OBSERVATIONS)}, got {observation!r}")
        if not isinstance(rescale_action, bool):
            raise ValueError(f"rescale_action must be a bool, got {rescale_action!r}")
        self.venv, self._base, self._est = venv, base, est
        self.observation_mode, self.rescale_action = observation, rescale_action
        self.render_mode = None
        physical = base.single_action_space
        self.physical_action_space = physical
        if rescale_action:
            act_space, _, self._to_physical = rescale_box(physical, -np.ones(physical.shape), np.ones(physical.shape))
        else:
            act_space, self._to_physical = physical, None
        if observation == "state":
            model = base.model
            obs_space = spaces.Box(np.asarray(model.state_low, dtype=np.float64),
                                   np.asarray(model.state_high, dtype=np.float64), dtype=np.float64)
        else:
            obs_space = venv.single_observation_space
        super().__init__(venv.num_envs, obs_space, act_space)
        self.metadata = {"render_modes": [], "autoreset_mode": "same-step"}
        self._actions: np.ndarray | None = None
        self._obs: np.ndarray | None = None

    # ------------------------------------------------------------------ model access
    @property
    def model(self) -> Any:
        """The simulated model (the vector env's ``model``)."""
        return self._base.model

    @property
    def nominal_model(self) -> Any:
        """The model a controller may know (the vector env's ``nominal_model`` where it has one, else ``model``)."""
        return getattr(self._base, "nominal_model", self._base.model)

    @property
    def estimator(self) -> Any:
        """The estimator of the wrapped vector env, or ``None``."""
        return None if self._est is None else self._est.estimator

    # ------------------------------------------------------------------ helpers
    def _observe(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        if self.observation_mode == "state":
            return np.array(info["state"], dtype=np.float64)
        return np.array(obs, dtype=np.float64)

    def _reset_copies(self, done: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reset the copies ``done`` now, through the vector env's partial reset
        (``reset(options={"reset_mask": done})``): only they draw their reset noise, from their own
        generators with ``rng="per-env"`` (as a single env's ``reset()``), and an estimator wrapper
        resets only their estimators; the other copies are untouched.

        :returns: the observations ``(N, d)`` after the reset (the rows of the ``done`` copies are
            their new episodes' first observations) and the true states ``(N, n)``.
        """
        obs, info = self.venv.reset(options={"reset_mask": done.copy()})
        states = np.asarray(info["state"], dtype=np.float64)
        if self.observation_mode == "state":
            return states.copy(), states
        return np.asarray(obs, dtype=np.float64), states

    # ------------------------------------------------------------------ VecEnv API
    def reset(self) -> np.ndarray:
        """Reset every copy (with the seeds of :meth:`seed` and the options of :meth:`set_options`, if set).

        :returns: observations ``(N, d)``; :attr:`reset_infos` holds each copy's ``"state"`` and ``"t"``.
        """
        seeds = self._seeds
        seed: Any = None
        if seeds[0] is not None:
            seed = [int(s) for s in seeds] if self._base.rng_layout == "per-env" else int(seeds[0])
        options = self._options[0] or None
        obs, info = self.venv.reset(seed=seed, options=options)
        self._reset_seeds()
        self._reset_options()
        self._obs = self._observe(obs, info)
        states = np.asarray(info["state"])
        self.reset_infos = [{"state": states[i].copy(), "t": 0.0} for i in range(self.num_envs)]
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions ``(N, m)`` (or ``(N,)`` for ``m == 1``) for :meth:`step_wait`."""
        self._actions = actions

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Step every copy; the copies that ended are reset in the same call (module docstring).

        :returns: ``(observations (N, d), rewards (N,) float32, dones (N,), infos)``; an ended
            copy's info has ``"terminal_observation" (d,)``, ``"TimeLimit.truncated"`` and
            ``"termination_reason"``.
        """
        if self._obs is None or self._actions is None:
            raise RuntimeError("call reset() and step_async() before step_wait()")
        actions = np.asarray(self._actions, dtype=np.float64).reshape(self.num_envs, -1)
        if self._to_physical is not None:
            actions = self._to_physical(actions)
        self._actions = None
        obs, reward, terminated, truncated, info = self.venv.step(actions)
        obs = self._observe(obs, info)
        done = np.logical_or(terminated, truncated)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if done.any():
            new_obs, states = self._reset_copies(done)
            reasons = info["termination_reason"]
            for i in np.flatnonzero(done):
                infos[i] = {
                    "terminal_observation": obs[i].copy(),
                    "TimeLimit.truncated": bool(truncated[i] and not terminated[i]),
                    "termination_reason": reasons[i],
                }
                self.reset_infos[i] = {"state": states[i].copy(), "t": 0.0}
            obs[done] = new_obs[done]
        self._obs = obs
        return obs.copy(), np.asarray(reward, dtype=np.float32), done, infos

    def close(self) -> None:
        """Close the vector env."""
        self.venv.close()

    def _count(self, indices: Any) -> int:
        return len(list(self._get_indices(indices)))

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """The vector env's attribute ``attr_name`` (shared by all copies), once per selected copy.

        Looked up on this adapter first (``model``, ``nominal_model``, ``estimator``,
        ``render_mode``, ...), then on the wrapped vector env.
        """
        if attr_name in ("render_mode", "model", "nominal_model", "estimator"):
            value = getattr(self, attr_name)
        elif attr_name == "unwrapped":
            value = self._base
        else:
            value = getattr(self.venv, attr_name)
        return [value] * self._count(indices)

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """Set an attribute of the vector env: all copies share it, so ``indices`` must select all of them."""
        if self._count(indices) != self.num_envs:
            raise ValueError("the copies of a native vector env share their attributes: set_attr needs indices=None")
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        """Call a method of the vector env once; its result is repeated once per selected copy."""
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result] * self._count(indices)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        """Always ``False``: the copies are not single Gymnasium envs (so no ``Monitor`` either)."""
        return [False] * self._count(indices)

    def get_images(self) -> Sequence[np.ndarray | None]:
        """No images: the native vector env does not render (render a single env instead)."""
        return [None] * self.num_envs

    def _get_indices(self, indices: Any) -> Iterable[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int | np.integer):
            return [int(indices)]
        return list(indices)
