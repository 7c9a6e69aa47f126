"""sdre-gym: Gymnasium environments for State-Dependent Riccati Equation control and estimation.

Importing the package registers ``SDREPendulum-v0`` and ``SDREVanDerPol-v0``
(``max_episode_steps=1000``: 10 s at the default ``dt = 0.01``; with another
``dt`` pass ``max_episode_steps`` to ``gymnasium.make`` too). Registration only
names the entry points, so the import stays cheap.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

for _id, _entry, _vector in (
    ("SDREPendulum-v0", "sdre_gym.envs.factory:make_pendulum", "sdre_gym.envs.vector:make_pendulum_vector"),
    ("SDREVanDerPol-v0", "sdre_gym.envs.factory:make_vanderpol", "sdre_gym.envs.vector:make_vanderpol_vector"),
):
    if _id not in registry:
        register(id=_id, entry_point=_entry, vector_entry_point=_vector, max_episode_steps=1000)

del _id, _entry, _vector
