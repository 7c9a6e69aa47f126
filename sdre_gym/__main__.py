"""``python -m sdre_gym``: the ``sdre-gym`` command (:mod:`sdre_gym.cli`), e.g. ``python -m sdre_gym --version``."""

from sdre_gym.cli import main

raise SystemExit(main())
