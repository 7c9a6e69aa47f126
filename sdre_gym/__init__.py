"""sdre-gym: Gymnasium environments for State-Dependent Riccati Equation control and estimation.

Importing the package registers ``SDREPendulum-v0`` and ``SDREVanDerPol-v0``
(:func:`sdre_gym.registration.register_envs`; ``max_episode_steps=1000``: 10 s at the
default ``dt = 0.01``; with another ``dt`` pass ``max_episode_steps`` to
``gymnasium.make`` too). Registration only names the entry points, so the import stays cheap.
"""

from sdre_gym.registration import register_envs


def _version() -> str:
    """The installed distribution's version (its one source is ``pyproject.toml``); in a source tree that
    is not installed, the version that tree's ``pyproject.toml`` states, else ``"0+unknown"``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sdre-gym")
    except PackageNotFoundError:
        import re
        from pathlib import Path

        try:
            text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text(encoding="utf-8")
        except OSError:
            return "0+unknown"
        found = re.search(r'^version\s*=\s*"([^"]+)"', text, re.MULTILINE)
        return found.group(1) if found else "0+unknown"


__version__ = _version()

register_envs()


def __getattr__(name: str):  # noqa: ANN202 - module attribute hook
    """``sdre_gym.make_estimated``, imported on first use (``import sdre_gym`` stays cheap)."""
    if name == "make_estimated":
        from sdre_gym.wrappers import make_estimated

        return make_estimated
    raise AttributeError(f"module 'sdre_gym' has no attribute {name!r}")
