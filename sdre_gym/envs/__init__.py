"""The Gymnasium envs: stochastic simulation, noisy measurement, reward, rendering."""

from sdre_gym.envs.base import SDREEnv, psd_factor
from sdre_gym.envs.pendulum import SDREPendulumEnv
from sdre_gym.envs.vanderpol import SDREVanDerPolEnv

__all__ = ["SDREEnv", "SDREPendulumEnv", "SDREVanDerPolEnv", "psd_factor"]
