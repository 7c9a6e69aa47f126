"""The ``sdre-gym`` command: subcommands that run the scripts' own main(), a version, clear refusals."""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

import sdre_gym
from sdre_gym import cli

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--runs", "2", "--duration", "0.2", "--particles", "50", "--systems", "pendulum", "--filters", "ekf",
        "--jobs", "1", "--quiet", "--no-figures"]


def run(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=300, cwd=kwargs.pop("cwd", ROOT),
                          **kwargs)


def console_script() -> str:
    found = shutil.which("sdre-gym", path=str(Path(sys.executable).parent)) or shutil.which("sdre-gym")
    if found is None:
        pytest.skip("the sdre-gym console script is not installed (pip install -e .)")
    return found


def test_version_is_the_installed_distributions(capsys):
    assert sdre_gym.__version__ == version("sdre-gym")
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"sdre-gym {version('sdre-gym')}"
    proc = run(sys.executable, "-m", "sdre_gym", "--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"sdre-gym {version('sdre-gym')}"


def test_help_lists_every_command():
    proc = run(console_script(), "--help")
    assert proc.returncode == 0
    for command in ("reproduce", "compare", "robustness", "benchmark", "soak"):
        assert command in proc.stdout
    assert set(cli.COMMANDS) == {"reproduce", "compare", "robustness", "benchmark", "soak"}


def test_each_command_runs_the_file_in_scripts():
    """The console script imports the very files of scripts/ (no copy): sdre_gym.scripts is that folder."""
    for command, (module, _) in cli.COMMANDS.items():
        path = ROOT / "scripts" / f"{module}.py"
        if not path.exists():
            continue
        mod = importlib.import_module(f"sdre_gym.scripts.{module}")
        assert Path(mod.__file__).resolve() == path.resolve(), command
        assert callable(mod.main), command


@pytest.mark.parametrize("command", list(cli.COMMANDS))
def test_command_help_is_the_scripts_own(command):
    path = ROOT / "scripts" / f"{cli.COMMANDS[command][0]}.py"
    proc = run(console_script(), command, "--help")
    if not path.exists():
        assert proc.returncode == 2 and "not available" in proc.stderr
        return
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage:")
    direct = run(sys.executable, str(path), "--help")
    # the same parser: the same options, whichever way it is started
    assert direct.returncode == 0
    options = {w for w in proc.stdout.split() if w.startswith("--")}
    assert options == {w for w in direct.stdout.split() if w.startswith("--")}


def test_reproduce_through_the_command_writes_the_scripts_outputs(tmp_path):
    out = tmp_path / "paper"
    assert cli.main(["reproduce", *TINY, "--out", str(out)]) == 0
    data = json.loads((out / "results.json").read_text())
    assert data["settings"]["runs"] == 2 and data["systems"] == ["pendulum"]
    # the console script gives the same numbers as the file run directly (same code, same seed)
    direct = tmp_path / "direct"
    proc = run(sys.executable, str(ROOT / "scripts" / "reproduce_paper.py"), *TINY, "--out", str(direct))
    assert proc.returncode == 0, proc.stderr
    assert json.loads((direct / "results.json").read_text())["pendulum"]["runs"] == data["pendulum"]["runs"]


def test_refusals_exit_2_with_the_commands_name(tmp_path):
    proc = run(console_script(), "reproduce", "--particles", "1", "--out", str(tmp_path / "x"))
    assert proc.returncode == 2
    assert "usage: sdre-gym reproduce" in proc.stderr and "--particles must be an integer >= 2" in proc.stderr
    assert not (tmp_path / "x").exists()
    proc = run(console_script(), "bogus")
    assert proc.returncode == 2 and "invalid choice: 'bogus'" in proc.stderr
    proc = run(console_script())
    assert proc.returncode == 2 and "command" in proc.stderr


def test_a_missing_script_or_dependency_fails_only_its_command(monkeypatch, capsys):
    monkeypatch.setitem(cli.COMMANDS, "absent", ("no_such_script", "a command whose script is missing"))
    with pytest.raises(SystemExit) as exc:
        cli.main(["absent"])
    assert exc.value.code == 2
    assert "command 'absent' is not available" in capsys.readouterr().err
    real_import = importlib.import_module

    def without_sb3(name: str, *args):
        if name == "sdre_gym.scripts.compare_agents":
            raise ModuleNotFoundError("No module named 'stable_baselines3'", name="stable_baselines3")
        return real_import(name, *args)

    monkeypatch.setattr(cli.importlib, "import_module", without_sb3)
    with pytest.raises(SystemExit) as exc:
        cli.main(["compare", "--help"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "'stable_baselines3'" in err and 'pip install "sdre-gym[rl]"' in err
    # the other commands are untouched
    with pytest.raises(SystemExit) as exc:
        cli.main(["reproduce", "--help"])
    assert exc.value.code == 0


def test_the_command_restores_argv(tmp_path):
    saved = list(sys.argv)
    with pytest.raises(SystemExit):
        cli.main(["reproduce", "--seed", "-1", "--out", str(tmp_path / "x")])
    assert sys.argv == saved


@pytest.mark.skipif(os.name != "posix", reason="the module runs as python -m on any OS; checked once here")
def test_python_m_sdre_gym_runs_a_command(tmp_path):
    proc = run(sys.executable, "-m", "sdre_gym", "reproduce", *TINY, "--out", str(tmp_path / "m"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "m" / "report.md").exists()
