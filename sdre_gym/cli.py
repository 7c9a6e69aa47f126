"""The ``sdre-gym`` command: the project's scripts as subcommands.

``sdre-gym <command> [options]`` runs ``main(options)`` of the script in ``scripts/`` that the command names
(the package ships ``scripts/`` as :mod:`sdre_gym.scripts`), so ``sdre-gym reproduce --runs 5`` and
``python scripts/reproduce_paper.py --runs 5`` run the same code; ``sdre-gym <command> --help`` shows the
script's own options. Each script is imported only when its command runs, so a script that is missing, or
whose optional dependencies are not installed, makes only its own command fail, with a message that says so.

Exit status: the script's (0 on success, 2 for refused options), 2 for an unknown or unavailable command.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["COMMANDS", "main"]

#: command -> (module in :mod:`sdre_gym.scripts`, one-line description)
COMMANDS: dict[str, tuple[str, str]] = {
    "reproduce": ("reproduce_paper", "reproduce the paper's experiments (tables, figures, report)"),
    "compare": ("compare_agents", "compare SDRE with learned policies (stable-baselines3)"),
    "robustness": ("robustness", "robustness study: model mismatch, noise, dropout, delay, outliers"),
    "benchmark": ("benchmark", "speed benchmarks against Gymnasium's Pendulum-v1"),
    "soak": ("soak", "long-run stability and memory check"),
}

#: top-level modules of optional dependencies -> the extra that installs them
_EXTRAS = {
    "stable_baselines3": "rl", "sb3_contrib": "rl", "torch": "rl", "optuna": "rl", "joblib": "rl", "rich": "rl",
    "matplotlib": "plots", "tqdm": "plots", "ray": "ray", "pygame": "render", "moviepy": "render",
}


def _parser() -> argparse.ArgumentParser:
    from sdre_gym import __version__

    lines = [f"  {name:<11} {desc}" for name, (_, desc) in COMMANDS.items()]
    p = argparse.ArgumentParser(
        prog="sdre-gym",
        description="SDRE control and estimation on Gymnasium environments: the project's scripts.",
        epilog="commands:\n" + "\n".join(lines) + "\n\n'sdre-gym <command> --help' lists a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("command", metavar="command", choices=list(COMMANDS), help="one of: " + ", ".join(COMMANDS))
    p.add_argument("args", nargs=argparse.REMAINDER, help="the command's own options")
    return p


def _load(command: str, parser: argparse.ArgumentParser):  # noqa: ANN202 - a module
    """Import the command's script module; an absent script or dependency is a parser error (exit 2)."""
    module_name = f"sdre_gym.scripts.{COMMANDS[command][0]}"
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = exc.name or ""
        if missing in (module_name, "sdre_gym.scripts"):
            parser.error(f"command {command!r} is not available in this installation ({module_name} is missing)")
        top = missing.split(".")[0]
        extra = _EXTRAS.get(top)
        hint = f'; install it with: pip install "sdre-gym[{extra}]"' if extra else ""
        parser.error(f"command {command!r} needs the module {top!r}, which is not installed{hint}")


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``sdre-gym``; ``argv`` defaults to ``sys.argv[1:]``. Returns the exit status."""
    parser = _parser()
    ns = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    module = _load(ns.command, parser)
    run = getattr(module, "main", None)
    if not callable(run):
        parser.error(f"command {ns.command!r} is not available: {module.__name__} has no main()")
    # the script's own parser names itself after argv[0]: make its usage and errors read "sdre-gym <command>"
    saved = sys.argv[0] if sys.argv else None
    if sys.argv:
        sys.argv[0] = f"sdre-gym {ns.command}"
    try:
        status = run(list(ns.args))
    finally:
        if saved is not None:
            sys.argv[0] = saved
    return status if isinstance(status, int) and not isinstance(status, bool) else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
