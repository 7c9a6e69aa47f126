"""The documentation: the site builds in strict mode, its links and paths exist in a clone, its commands and code run.

The site is ``mkdocs.yml`` over ``docs/`` (mkdocs-material, mkdocstrings-python; the ``docs`` extra). The build
runs on a copy of the tree, so that it writes nothing into the checkout.
"""

from __future__ import annotations

import html
import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

#: folders that scripts write into (git-ignored, absent from a clone): paths there name outputs, not files
GENERATED = ("results", "build")

_FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.S | re.M)
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_SPAN = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
_PATHLIKE = re.compile(r"^\.?[\w.-]+(/[\w.-]+)*/?$")


def _markdown_files() -> list[Path]:
    return [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def _git(*args: str) -> subprocess.CompletedProcess | None:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        return None
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True)


def _ignored(path: Path) -> bool:
    """The path is git-ignored (a clone lacks it); False without git."""
    res = _git("check-ignore", "-q", str(path))
    return res is not None and res.returncode == 0


def _prose(text: str) -> str:
    """The text without its fenced code blocks (links there are code, not links)."""
    return _FENCE.sub("", text)


def _targets(path: Path) -> list[tuple[str, Path]]:
    """Every relative link target of a markdown file and the file it resolves to (anchors dropped)."""
    out = []
    for target in _LINK.findall(_prose(path.read_text(encoding="utf-8"))):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
            continue  # a URL (http:, mailto:) or an anchor on the same page
        file_part = target.split("#", 1)[0]
        out.append((target, (path.parent / file_part).resolve()))
    return out


def _path_spans(text: str) -> list[str]:
    """Code spans of a markdown text that name a path of the repository: their first part is a top-level
    entry of it (``scripts/x.py``, ``docs/``), not any word with a slash (``dF/dx``)."""
    top = {p.name for p in ROOT.iterdir()} | set(GENERATED)
    spans = []
    for span in _SPAN.findall(_prose(text)):
        span = span.strip()
        if "/" in span and _PATHLIKE.match(span) and span.split("/", 1)[0] in top:
            spans.append(span)
    return spans


def test_every_relative_link_points_to_a_file_a_clone_has() -> None:
    bad = []
    for md in _markdown_files():
        for target, resolved in _targets(md):
            rel = resolved.relative_to(ROOT) if resolved.is_relative_to(ROOT) else None
            if rel is None:
                bad.append(f"{md.relative_to(ROOT)}: {target} points outside the repository")
            elif not resolved.exists():
                bad.append(f"{md.relative_to(ROOT)}: {target} does not exist")
            elif _ignored(resolved):
                bad.append(f"{md.relative_to(ROOT)}: {target} is git-ignored (a clone lacks it)")
    assert not bad, "\n".join(bad)


def test_every_path_the_docs_name_exists() -> None:
    """A path in a code span (``scripts/x.py``, ``docs/design.md``) names a file or folder of the repository;
    paths in the folders that scripts write into (``results/``, ``build/``) name outputs and are not checked."""
    bad = []
    for md in _markdown_files():
        for span in _path_spans(md.read_text(encoding="utf-8")):
            first = span.split("/", 1)[0]
            if first in GENERATED:
                continue
            p = ROOT / span
            if not p.exists():
                bad.append(f"{md.relative_to(ROOT)}: `{span}` does not exist")
            elif _ignored(p):
                bad.append(f"{md.relative_to(ROOT)}: `{span}` is git-ignored (a clone lacks it)")
    assert not bad, "\n".join(bad)


def test_the_link_checker_sees_broken_links(tmp_path: Path) -> None:
    """The checks above find links and paths: a page with a broken link, a URL, an anchor and a code block."""
    page = DOCS / "index.md"
    assert ("getting-started.md", (DOCS / "getting-started.md").resolve()) in _targets(page)
    fake = tmp_path / "page.md"
    fake.write_text("[a](missing.md) [b](https://example.org/x.md) [c](#here)\n```\n[d](in-code.md)\n```\n"
                    "`scripts/no_such_script.py` `dF/dx` `results/paper/report.md`\n")
    assert [t for t, _ in _targets(fake)] == ["missing.md"]
    assert _path_spans(fake.read_text()) == ["scripts/no_such_script.py", "results/paper/report.md"]


def _ci_command() -> str:
    lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    commands = [ln for ln in lines if ln and not ln.startswith("#") and not ln.startswith(("set ", "cd "))]
    assert len(commands) == 1, commands
    return commands[0]


def _bash_blocks(path: Path) -> list[str]:
    return [b.strip() for b in re.findall(r"^```bash\n(.*?)^```", path.read_text(encoding="utf-8"), re.S | re.M)]


def test_the_readme_and_getting_started_give_the_ci_command() -> None:
    """The test command shown to a new user is exactly the one CI runs, and both pages give the same two."""
    ci = _ci_command()
    readme, start = _bash_blocks(ROOT / "README.md"), _bash_blocks(DOCS / "getting-started.md")
    assert ci in readme, (ci, readme)
    assert ci in start, (ci, start)
    reproduce = [b for b in readme if "scripts/reproduce_paper.py" in b]
    assert len(reproduce) == 1 and reproduce[0] in start


def _python_blocks(path: Path, section: str) -> list[str]:
    """The python code blocks of one ``## section`` of a markdown file (its subsections included)."""
    text = path.read_text(encoding="utf-8")
    match = re.search(rf"^## {re.escape(section)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert match, f"{path.name} has no section {section!r}"
    return re.findall(r"^```python\n(.*?)^```", match.group(1), re.S | re.M)


def _run_blocks(blocks: list[str], tmp_path: Path, timeout: float) -> subprocess.CompletedProcess:
    """Run code blocks one after another in one fresh interpreter (each in its own namespace)."""
    script = tmp_path / "blocks.py"
    script.write_text("import sys\n\nfor code in sys.argv[1:]:\n    exec(compile(code, 'doc', 'exec'), {})\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(script), *blocks], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_the_quick_starts_run(tmp_path: Path) -> None:
    """The README's quick start and the Getting started page's code run as shown."""
    blocks = _python_blocks(ROOT / "README.md", "Quick start") + _python_blocks(DOCS / "getting-started.md",
                                                                                "Quick start")
    assert len(blocks) >= 3
    res = _run_blocks(blocks, tmp_path, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


def test_the_rllib_example_trains(tmp_path: Path) -> None:
    """The RLlib example of docs/rllib.md: one PPO iteration on ``sdre_gym:SDREPendulum-v0``.

    Runs only where RLlib is installed: ``ray[rllib]`` pins ``gymnasium==1.2.2``, so the test extras (and CI)
    keep core ``ray`` without it (docs/rllib.md, "Why the test suite does not run it")."""
    pytest.importorskip("ray.rllib", reason="ray[rllib] is not installed (it pins gymnasium==1.2.2, "
                                            "so the test extras leave it out; see docs/rllib.md)")
    blocks = _python_blocks(DOCS / "rllib.md", "RLlib")
    assert len(blocks) == 1 and "PPOConfig" in blocks[0]
    res = _run_blocks(blocks, tmp_path, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


def _tree_copy(dest: Path) -> Path:
    """A copy of the files a clone has (tracked, or new and not ignored); without git, the tree minus caches."""
    res = _git("ls-files", "-co", "--exclude-standard", "-z")
    if res is not None and res.returncode == 0:
        for name in filter(None, res.stdout.split("\0")):
            src = ROOT / name
            if src.is_file():
                (dest / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dest / name)
    else:
        caches = shutil.ignore_patterns(".git", ".venv", "__pycache__", "*.egg-info", ".*_cache")

        def ignore(folder: str, names: list[str]) -> set[str]:
            top = set(GENERATED) & set(names) if Path(folder) == ROOT else set()  # results/ at the top only
            return set(caches(folder, names)) | top

        shutil.copytree(ROOT, dest, dirs_exist_ok=True, ignore=ignore)
    return dest


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``mkdocs build --strict`` of a copy of the tree, into a temporary folder."""
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed: pip install -e '.[docs]' (mkdocs, mkdocs-material, "
                        "mkdocstrings-python) to build the docs")
    tree = _tree_copy(tmp_path_factory.mktemp("tree"))
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    res = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(tree / "mkdocs.yml"),
                          "-d", str(out)], cwd=tree, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-5000:] + res.stderr[-5000:]
    return out


def _page_text(site: Path, page: str) -> str:
    raw = (site / page / "index.html").read_text(encoding="utf-8")
    return html.unescape(re.sub(r"<[^>]+>", "", raw))


def test_mkdocs_builds_in_strict_mode(site: Path) -> None:
    nav = re.findall(r":\s*([\w/.-]+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.M)
    assert {"index.md", "design.md", "benchmarks.md", "wrapping.md"} <= set(nav)
    for page in nav:
        built = site / ("index.html" if page == "index.md" else page.removesuffix(".md") + "/index.html")
        assert built.exists(), page


def test_the_wrapping_page_shows_the_script_as_it_is(site: Path) -> None:
    """docs/wrapping.md includes scripts/wrap_any_env.py at build time: the page holds every line of it."""
    text = _page_text(site, "wrapping")
    script = (ROOT / "scripts" / "wrap_any_env.py").read_text(encoding="utf-8")
    missing = [ln for ln in script.splitlines() if ln.strip() and ln not in text]
    assert not missing, missing[:5]
    assert "--8<--" not in text


@pytest.mark.parametrize(("page", "names"), [
    ("api/envs", ["SDREPendulumEnv", "SDREVanDerPolEnv"]),
    ("api/estimators", ["SDREKalmanFilter", "ExtendedKalmanFilter", "ParticleFilter", "UnscentedKalmanFilter",
                        "paper_tuning"]),
    ("api/models", ["ODEModel", "DiscreteModel"]),
    ("api/wrappers", ["EstimatedObservation", "NoisyObservation", "make_estimated"]),
    ("api/vector_wrappers", ["EstimatedVectorObservation"]),
    ("api/riccati", ["RiccatiError", "companion_care", "lqr_gain"]),
    ("api/kernels", ["ModelRows", "kernel_factory"]),
    ("api/agents", ["SDREAgent", "LQRAgent", "evaluate"]),
    ("api/baselines", ["train_agent", "load_agent"]),
])
def test_the_api_reference_is_generated_from_the_docstrings(site: Path, page: str, names: list[str]) -> None:
    text = _page_text(site, page)
    for name in names:
        assert name in text, (page, name)
    # the sphinx fields are parsed into tables, not shown raw (two fields on one line show the second raw)
    raw = re.findall(r".{0,60}:(?:param|ivar|returns?|raises|rtype)\b.{0,40}", text)
    assert not raw, (page, raw)
    # one name per field: ":param a, b: ..." documents "b" with the type "a," and drops "a"
    rows = re.findall(r'<tr class="doc-section-item">\s*<td>(.*?)</td>\s*<td>(.*?)</td>',
                      (site / page / "index.html").read_text(encoding="utf-8"), re.S)
    grouped = [(re.sub(r"<[^>]+>", "", n).strip(), html.unescape(re.sub(r"<[^>]+>", "", t)).strip())
               for n, t in rows]
    grouped = [(n, t) for n, t in grouped if re.search(r",\)?$", t)]
    assert not grouped, (page, grouped)
