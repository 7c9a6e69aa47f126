"""sdre-gym: Gymnasium environments for State-Dependent Riccati Equation control and estimation.

Importing the package registers ``SDREPendulum-v0`` and ``SDREVanDerPol-v0``
(:func:`sdre_gym.registration.register_envs`; ``max_episode_steps=1000``: 10 s at the
default ``dt = 0.01``; with another ``dt`` pass ``max_episode_steps`` to
``gymnasium.make`` too). Registration only names the entry points, so the import stays cheap.
"""

from sdre_gym.registration import register_envs

__version__ = "0.1.0"

register_envs()
