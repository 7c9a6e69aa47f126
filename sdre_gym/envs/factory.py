"""Registered entry points: build an sdre-gym env, optionally wrapped with a state estimator.

``gym.make("SDREPendulum-v0", estimator="sdre-kf")`` calls :func:`make_pendulum`
with ``estimator="sdre-kf"``; the keywords ``estimator``, ``estimator_kwargs``
and ``include_covariance`` go to :class:`~sdre_gym.wrappers.EstimatedObservation`,
every other keyword to the env class. Without ``estimator`` the bare env is returned.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from sdre_gym.envs.pendulum import SDREPendulumEnv
from sdre_gym.envs.vanderpol import SDREVanDerPolEnv
from sdre_gym.wrappers import make_estimated_env

__all__ = ["make_pendulum", "make_vanderpol"]


def make_pendulum(**kwargs: Any) -> gym.Env:
    """:class:`SDREPendulumEnv`, wrapped in ``EstimatedObservation`` when ``estimator`` is given.

    :param kwargs: ``estimator`` (name or Estimator), ``estimator_kwargs``,
        ``include_covariance``, and the env's own keywords.
    """
    return make_estimated_env(SDREPendulumEnv, **kwargs)


def make_vanderpol(**kwargs: Any) -> gym.Env:
    """:class:`SDREVanDerPolEnv`, wrapped in ``EstimatedObservation`` when ``estimator`` is given.

    :param kwargs: ``estimator`` (name or Estimator), ``estimator_kwargs``,
        ``include_covariance``, and the env's own keywords.
    """
    return make_estimated_env(SDREVanDerPolEnv, **kwargs)


# gymnasium.make reads the creator's metadata to check render_mode
make_pendulum.metadata = SDREPendulumEnv.metadata  # type: ignore[attr-defined]
make_vanderpol.metadata = SDREVanDerPolEnv.metadata  # type: ignore[attr-defined]
