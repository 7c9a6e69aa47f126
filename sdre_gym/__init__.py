"""sdre-gym: Gymnasium environments for State-Dependent Riccati Equation control and estimation.

Importing the package registers ``SDREPendulum-v0`` and ``SDREVanDerPol-v0``
(:func:`sdre_gym.registration.register_envs`; ``max_episode_steps=1000``: 10 s at the
default ``dt = 0.01``; with another ``dt`` pass ``max_episode_steps`` to
``gymnasium.make`` too). Registration only names the entry points, so the import stays cheap.
"""

from sdre_gym.registration import register_envs

__version__ = "0.1.0"

register_envs()


def __getattr__(name: str):  # noqa: ANN202 - module attribute hook
    """``sdre_gym.make_estimated``, imported on first use (``import sdre_gym`` stays cheap)."""
    if name == "make_estimated":
        from sdre_gym.wrappers import make_estimated

        return make_estimated
    raise AttributeError(f"module 'sdre_gym' has no attribute {name!r}")
