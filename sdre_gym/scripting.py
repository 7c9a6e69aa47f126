"""What the command-line scripts share: argparse types and output folders that are replaced whole.

A script writes its run into a temporary folder beside ``--out`` and, only when the run is
complete, swaps it in with :func:`publish`, so ``--out`` always holds one whole run and an
interrupted run leaves the earlier one as it was. Because the swap replaces the whole folder,
:func:`out_problem` refuses an ``--out`` that holds files the script did not write.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["int_at_least", "out_problem", "publish", "staged"]


def int_at_least(low: int, name: str = "value") -> Callable[[str], int]:
    """An argparse ``type``: the argument as an ``int >= low``; anything else is an argparse error
    (exit status 2) that names ``name`` and the bound."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= {low}, got {text!r}") from exc
        if v < low:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= {low}, got {v}")
        return v

    return parse


def out_problem(out: Path, output_name: re.Pattern[str]) -> str | None:
    """Why ``out`` cannot take a script's outputs, or ``None``.

    ``out`` must be a folder of the script's outputs (files whose names ``output_name`` matches
    in full), an empty folder or a new path; the nearest existing folder above it must accept a
    new folder (the run is written into a temporary folder beside ``out``). Creating and removing
    a probe folder there tests that, for any user and file system.
    """
    path = Path(os.path.abspath(out.expanduser()))
    if path.is_symlink() or path.exists():
        if not path.is_dir() or path.is_symlink():
            return f"--out {out}: exists and is not a folder"
        try:
            foreign = sorted(p.name for p in path.iterdir() if not (p.is_file() and output_name.fullmatch(p.name)))
        except OSError as exc:
            return f"--out {out}: cannot be read ({exc.strerror})"
        if foreign:
            return (f"--out {out}: holds files that this script did not write ({', '.join(foreign[:3])}"
                    f"{', ...' if len(foreign) > 3 else ''}); a run replaces the whole folder, so choose a new or "
                    "empty folder or one of an earlier run")
    above = path.parent
    while not (above.exists() or above.is_symlink()):
        above = above.parent
    if not above.is_dir():
        return f"--out {out}: lies under {above}, which is not a folder"
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".sdre-gym-probe-", dir=above))
    except OSError as exc:
        return f"--out {out}: cannot create a folder in {above} ({exc.strerror})"
    return None


def publish(tmp: Path, out: Path) -> None:
    """Put the complete run in ``tmp`` in the place of ``out``: an earlier run's folder is renamed aside,
    ``tmp`` renamed to ``out`` (both renames within one folder), and the earlier run deleted."""
    aside = None
    if out.exists():
        aside = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, aside / out.name)
    os.replace(tmp, out)
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)


@contextlib.contextmanager
def staged(out: Path) -> Iterator[Path]:
    """A temporary folder beside ``out`` to write a run into; it is :func:`publish`-ed in the place of
    ``out`` when the ``with`` block completes, and deleted when the block raises (``out`` untouched).

    The folder has the permissions ``mkdir`` would give it (``mkdtemp``'s own are private).
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        yield tmp
        publish(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
