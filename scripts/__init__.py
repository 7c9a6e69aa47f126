"""The project's scripts, shipped in the package as :mod:`sdre_gym.scripts` (the ``sdre-gym`` command runs them).

Each script exposes ``main(argv: list[str] | None = None) -> int`` and runs as ``python scripts/<name>.py``.
"""
