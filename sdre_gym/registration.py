"""The gymnasium ids of sdre-gym and their entry points, with an optional state estimator.

``gym.make(id, estimator=...)`` and ``gym.make_vec(id, num_envs=N, estimator=...)`` call the id's entry
point: ``estimator``, ``estimator_kwargs`` and ``include_covariance`` go to
:class:`~sdre_gym.wrappers.EstimatedObservation` (:class:`~sdre_gym.vector_wrappers.EstimatedVectorObservation`),
every other keyword to the env class; without ``estimator`` the bare env is returned (and the other two are
refused). The envs and the wrappers are imported inside the entry points, so ``import sdre_gym`` (which calls
:func:`register_envs`) stays cheap.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS", "register_envs", "make_pendulum", "make_vanderpol", "make_pendulum_vector",
           "make_vanderpol_vector"]

#: the registered ids, with their single and vector entry points
ENV_IDS: dict[str, tuple[str, str]] = {
    "SDREPendulum-v0": ("sdre_gym.registration:make_pendulum", "sdre_gym.registration:make_pendulum_vector"),
    "SDREVanDerPol-v0": ("sdre_gym.registration:make_vanderpol", "sdre_gym.registration:make_vanderpol_vector"),
}
#: episode length of every id: 10 s at the default dt = 0.01
MAX_EPISODE_STEPS = 1000
#: what ``gymnasium.make`` reads from an entry point before building the env (its render modes): the same as
#: :attr:`sdre_gym.envs.SDREEnv.metadata` (tested), kept here so that registering imports no env
ENV_METADATA: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 100}


def register_envs() -> None:
    """Register ``SDREPendulum-v0`` and ``SDREVanDerPol-v0`` (idempotent; imports no env)."""
    for env_id, (entry, vector_entry) in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry, vector_entry_point=vector_entry,
                     max_episode_steps=MAX_EPISODE_STEPS)


def _wrap(env: Any, estimator: Any, estimator_kwargs: dict[str, Any] | None, include_covariance: Any,
          vector: bool) -> Any:
    """``env`` itself without an estimator (then no estimator option may be given), else wrapped
    (:func:`sdre_gym.wrappers.with_estimator`, the one place of that rule); a bare env imports no wrapper."""
    if estimator is None and estimator_kwargs is None and include_covariance is False:
        return env
    from sdre_gym.wrappers import with_estimator

    if vector:
        from sdre_gym.vector_wrappers import EstimatedVectorObservation as wrapper
    else:
        from sdre_gym.wrappers import EstimatedObservation as wrapper
    return with_estimator(env, estimator, wrapper, estimator_kwargs, include_covariance)


def make_pendulum(*, estimator: Any = None, estimator_kwargs: dict[str, Any] | None = None,
                  include_covariance: bool = False, **kwargs: Any) -> gym.Env:
    """Entry point of ``SDREPendulum-v0``: :class:`~sdre_gym.envs.SDREPendulumEnv`, wrapped in
    :class:`~sdre_gym.wrappers.EstimatedObservation` when ``estimator`` is given.

    :param estimator: ``None`` (the bare env), a registry name (``"sdre-kf"``, ``"ekf"``, ``"pf"``, ``"ukf"``,
        ``"dekf"``) or an Estimator instance.
    :param estimator_kwargs: the estimator's keywords (with a name).
    :param include_covariance: ``True``/``False``: append ``diag(cov)`` to the observation.
    :param kwargs: the env's own keywords (``render_mode``, model keywords, ...).
    """
    from sdre_gym.envs.pendulum import SDREPendulumEnv

    return _wrap(SDREPendulumEnv(**kwargs), estimator, estimator_kwargs, include_covariance, vector=False)


def make_vanderpol(*, estimator: Any = None, estimator_kwargs: dict[str, Any] | None = None,
                   include_covariance: bool = False, **kwargs: Any) -> gym.Env:
    """Entry point of ``SDREVanDerPol-v0`` (:class:`~sdre_gym.envs.SDREVanDerPolEnv`); parameters as
    :func:`make_pendulum`."""
    from sdre_gym.envs.vanderpol import SDREVanDerPolEnv

    return _wrap(SDREVanDerPolEnv(**kwargs), estimator, estimator_kwargs, include_covariance, vector=False)


def make_pendulum_vector(num_envs: int = 1, *, estimator: Any = None, estimator_kwargs: dict[str, Any] | None = None,
                         include_covariance: bool = False, **kwargs: Any) -> Any:
    """Vector entry point of ``SDREPendulum-v0`` (``gym.make_vec``): :class:`~sdre_gym.envs.SDREPendulumVectorEnv`,
    wrapped in :class:`~sdre_gym.vector_wrappers.EstimatedVectorObservation` when ``estimator`` is given;
    ``estimator``, ``estimator_kwargs`` and ``include_covariance`` (each copy's ``diag(cov)``) as :func:`make_pendulum`.

    :param num_envs: number of copies.
    :param kwargs: :class:`~sdre_gym.envs.SDREVectorEnv` keywords (``max_episode_steps``, ``rng``, env and
        model keywords).
    """
    from sdre_gym.envs.vector import SDREPendulumVectorEnv

    return _wrap(SDREPendulumVectorEnv(num_envs, **kwargs), estimator, estimator_kwargs, include_covariance, True)


def make_vanderpol_vector(num_envs: int = 1, *, estimator: Any = None, estimator_kwargs: dict[str, Any] | None = None,
                          include_covariance: bool = False, **kwargs: Any) -> Any:
    """Vector entry point of ``SDREVanDerPol-v0``; parameters as :func:`make_pendulum_vector`."""
    from sdre_gym.envs.vector import SDREVanDerPolVectorEnv

    return _wrap(SDREVanDerPolVectorEnv(num_envs, **kwargs), estimator, estimator_kwargs, include_covariance, True)


# gymnasium.make reads the creator's metadata to check render_mode
for _fn in (make_pendulum, make_vanderpol):
    _fn.metadata = ENV_METADATA  # type: ignore[attr-defined]
del _fn
