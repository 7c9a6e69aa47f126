"""Packaging: one version, the licence and citation files, the extras, and a wheel that ships what the
source tree runs (the scripts as sdre_gym.scripts, py.typed, the console script)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile
from importlib.metadata import metadata, version
from pathlib import Path

import pytest

import sdre_gym

ROOT = Path(__file__).resolve().parents[1]
CI_COMMAND = ('python3 -m venv .venv && . .venv/bin/activate && pip install -e ".[test]" && ruff check . && '
              "python -m pytest -q")

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
yaml = pytest.importorskip("yaml")


@pytest.fixture(scope="module")
def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_the_version_is_stated_once(pyproject):
    stated = pyproject["project"]["version"]
    assert sdre_gym.__version__ == version("sdre-gym") == stated
    # no other file of the package, nor the citation, repeats it
    for path in [*(ROOT / "sdre_gym").rglob("*.py"), ROOT / "CITATION.cff"]:
        assert not re.search(rf"""(__version__|version)\s*[:=]\s*["']?{re.escape(stated)}""", path.read_text()), path


def test_the_version_of_an_uninstalled_tree_comes_from_its_pyproject(pyproject, monkeypatch):
    import importlib.metadata as md

    def not_installed(name: str) -> str:
        raise md.PackageNotFoundError(name)

    monkeypatch.setattr(md, "version", not_installed)
    assert sdre_gym._version() == pyproject["project"]["version"]


def test_licence(pyproject):
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License\n") and "Copyright (c) 2025-2026 The sdre-gym developers" in text
    assert "THE SOFTWARE IS PROVIDED \"AS IS\"" in text
    assert pyproject["project"]["license"] == "MIT" and pyproject["project"]["license-files"] == ["LICENSE"]
    assert metadata("sdre-gym")["License-Expression"] == "MIT"
    assert not any(c.startswith("License ::") for c in pyproject["project"]["classifiers"])  # PEP 639: not both


def test_citation_cites_the_software_and_prefers_the_paper():
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software"
    for key in ("message", "title", "authors"):  # the keys CFF 1.2.0 requires
        assert cff[key]
    assert cff["license"] == "MIT"
    paper = cff["preferred-citation"]
    assert paper["type"] == "conference-paper" and paper["year"] == 2025
    assert paper["title"] == ("State Estimation and Control for Continuous-Time Nonlinear Systems: "
                              "A Unified SDRE-Based Approach")
    assert [(a["given-names"], a["family-names"]) for a in paper["authors"]] == [("Azra", "Redzovic"),
                                                                                  ("Adnan", "Tahirovic")]
    assert "CoDIT" in paper["conference"]["name"] and paper["doi"].startswith("10.1109/CoDIT")


def test_changelog_has_the_release_entry(pyproject):
    text = (ROOT / "CHANGELOG.md").read_text()
    assert re.search(rf"^## \[{re.escape(pyproject['project']['version'])}\]", text, re.MULTILINE)


def test_extras(pyproject):
    extras = pyproject["project"]["optional-dependencies"]
    assert extras["test"] == ["sdre-gym[rl,render,plots,ray,dev,docs]"]
    assert "moviepy" in extras["render"] and any(r.startswith("pygame") for r in extras["render"])
    assert "optuna>=4" in extras["rl"] and "torch==2.13.0" in extras["rl"]  # torch stays pinned
    assert extras["docs"] == ["mkdocs>=1.6", "mkdocs-material>=9.5", "mkdocstrings-python>=1.10"]
    provided = set(metadata("sdre-gym").get_all("Provides-Extra"))
    assert {"rl", "render", "plots", "ray", "dev", "docs", "test"} <= provided
    assert pyproject["project"]["scripts"] == {"sdre-gym": "sdre_gym.cli:main"}


def test_ci_runs_the_test_extra():
    lines = [ln for ln in (ROOT / ".ci" / "run").read_text().splitlines() if ln and not ln.startswith(("#", "set ",
                                                                                                        "cd "))]
    assert lines == [CI_COMMAND]


def test_readme_gives_the_ci_command():
    """The test command a new user reads is the one CI runs."""
    assert CI_COMMAND in (ROOT / "README.md").read_text()


def tracked_files(folder: str) -> list[str]:
    """The files of ``folder`` that a clone has (tracked or new, not ignored), relative to the root."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", folder], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    return [f for f in out if (ROOT / f).is_file()]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from this tree with the installed setuptools (offline: no build isolation)."""
    pytest.importorskip("setuptools")
    # a copy of what a clone has, so that the build's own build/ folder cannot leave stale files in the tree
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    for folder in ("sdre_gym", "agents", "scripts"):
        for f in tracked_files(folder):
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
                           "-w", str(out), "-v"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    log = proc.stdout + proc.stderr
    assert "SetuptoolsDeprecationWarning" not in log and "License classifiers are deprecated" not in log
    assert not re.search(r"(?i)warning:.*licen[cs]e", log)
    (found,) = out.glob("sdre_gym-*.whl")
    return found


def test_the_wheel_ships_every_file_the_tree_runs(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {f for f in tracked_files("sdre_gym") if "__pycache__" not in f}
    expected |= {f for f in tracked_files("agents") if "__pycache__" not in f}
    expected |= {"sdre_gym/scripts/" + f.split("/", 1)[1] for f in tracked_files("scripts") if f.endswith(".py")}
    missing = sorted(expected - names)
    assert not missing, (f"the wheel lacks {missing}: list new packages in pyproject's [tool.setuptools] packages, "
                         "data files in its package-data")
    assert "sdre_gym/py.typed" in names and "sdre_gym/scripts/reproduce_paper.py" in names
    assert not any(n.startswith(("scripts/", "tests/")) for n in names)  # no top-level package named scripts
    dist = f"sdre_gym-{version('sdre-gym')}.dist-info"
    assert f"{dist}/licenses/LICENSE" in names
    entry_points = zipfile.ZipFile(wheel).read(f"{dist}/entry_points.txt").decode()
    assert "sdre-gym = sdre_gym.cli:main" in entry_points
    meta = zipfile.ZipFile(wheel).read(f"{dist}/METADATA").decode()
    assert "License-Expression: MIT" in meta and f"Version: {version('sdre-gym')}" in meta


def test_the_installed_wheel_runs_its_own_scripts(wheel, tmp_path):
    """Installed from the wheel (away from the source tree), the command finds the scripts inside the package."""
    target = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--target",
                           str(target), str(wheel)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    env = {"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin", "PYTHONNOUSERSITE": "1"}
    code = ("import sdre_gym, sdre_gym.cli, sdre_gym.scripts.reproduce_paper as r; "
            "print(sdre_gym.__file__); print(r.__file__)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    package_file, script_file = proc.stdout.split()
    assert Path(package_file).is_relative_to(target) and Path(script_file).is_relative_to(target)
    proc = subprocess.run([sys.executable, "-m", "sdre_gym", "reproduce", "--help"], capture_output=True, text=True,
                          cwd=tmp_path, env=env, timeout=300)
    assert proc.returncode == 0 and "usage: sdre-gym reproduce" in proc.stdout, proc.stderr[-3000:]
    assert (target / "bin" / "sdre-gym").exists()
