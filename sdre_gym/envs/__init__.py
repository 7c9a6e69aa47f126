"""The Gymnasium envs: stochastic simulation, noisy measurement, reward, rendering.

One simulator step (:func:`~sdre_gym.envs.base.simulator_kernel`) serves the single envs
(a batch of one) and the native vector envs (:mod:`sdre_gym.envs.vector`). The
``gymnasium`` ids and the ``gym.make(..., estimator=...)`` entry points are in
:mod:`sdre_gym.registration`.
"""

from sdre_gym.envs.base import SDREEnv, SimConfig, psd_factor, sim_config, simulator_kernel
from sdre_gym.envs.pendulum import SDREPendulumEnv
from sdre_gym.envs.vanderpol import SDREVanDerPolEnv
from sdre_gym.envs.vector import SDREPendulumVectorEnv, SDREVanDerPolVectorEnv, SDREVectorEnv

__all__ = ["SDREEnv", "SDREPendulumEnv", "SDREVanDerPolEnv", "SDREVectorEnv", "SDREPendulumVectorEnv",
           "SDREVanDerPolVectorEnv", "SimConfig", "sim_config", "simulator_kernel", "psd_factor"]
