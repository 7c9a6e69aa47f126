"""The paper reproduction: end to end with small settings, its figures, its refusals and its all-or-nothing output."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--runs", "3", "--duration", "2", "--particles", "200", "--quiet"]
#: one system, one filter, a few steps: the quickest full run
TINY = ["--runs", "2", "--duration", "0.2", "--particles", "50", "--systems", "pendulum", "--filters", "ekf",
        "--jobs", "1", "--quiet"]


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def repro():
    return load_script("reproduce_paper")


@pytest.fixture(scope="module")
def small_run(repro, tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "out"
    captured: list[dict] = []
    save = repro._save

    def recording_save(fig, path, fmt):
        captured.append({"name": path.name, "suptitle": fig._suptitle.get_text() if fig._suptitle else "",
                         "axes": [(ax.get_xlabel(), ax.get_ylabel(), ax.get_title()) for ax in fig.axes]})
        return save(fig, path, fmt)

    repro._save = recording_save
    try:
        results = repro.reproduce([*SMALL, "--out", str(out)])
    finally:
        repro._save = save
    return results, out, captured


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_every_output_is_written(small_run):
    results, out, _ = small_run
    for name in ("results.json", "results.csv", "report.md"):
        assert (out / name).stat().st_size > 0
    figs = sorted(p.name for p in out.glob("fig*.png"))
    assert len(figs) == 6 and figs[0].startswith("fig1_pendulum")
    extra = sorted(p.name for p in out.glob("*.png") if not p.name.startswith("fig"))
    assert extra == ["error_band_pendulum.png", "error_band_vanderpol.png", "mse_box_pendulum.png",
                     "mse_box_vanderpol.png"]
    assert all((out / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in figs + extra)
    assert sorted(Path(p).name for p in results["figures"]) == sorted(figs + extra)
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 2 * 4 * 2  # systems x filters x states
    # nothing else beside --out: the temporary folder took its place
    assert [p.name for p in out.parent.iterdir()] == ["out"]


def test_figures_name_units_and_seed(small_run):
    """Every axis carries a unit, each single-run panel its seed, each all-runs figure the seed range."""
    _, _, captured = small_run
    assert len(captured) == 10
    for fig in captured:
        for xlabel, ylabel, _title in fig["axes"]:
            for label in (xlabel, ylabel):
                if label and label != "filter":
                    assert "[" in label and "]" in label, (fig["name"], label)
            assert ylabel, fig["name"]
        if fig["name"].startswith("fig"):
            # one closed-loop run per panel: each panel names its filter and the seed
            assert "one closed-loop run per panel" in fig["suptitle"] and "env seed 0" in fig["suptitle"]
            assert len(fig["axes"]) == 4
            assert all("env seed 0" in title for _, _, title in fig["axes"])
            assert sorted(title.split(":")[0] for _, _, title in fig["axes"]) == ["ekf", "pf", "sdre-kf", "ukf"]
        else:
            assert "env seeds 0..2" in fig["suptitle"] and "3 closed-loop runs" in fig["suptitle"]
    units = {ylabel for fig in captured for _, ylabel, _ in fig["axes"]}
    assert r"$\theta$ [rad]" in units and r"$\dot\theta$ [rad/s]" in units and "$x_2$ [1/s]" in units


def test_results_json_has_the_documented_shape(small_run):
    results, out, _ = small_run
    data = json.loads((out / "results.json").read_text())
    for system in ("pendulum", "vanderpol"):
        for metric in ("mse", "mae"):
            for filt in ("sdre-kf", "ekf", "pf", "ukf"):
                vals = data[system][metric][filt]
                assert len(vals) == 2 and all(v > 0 and math.isfinite(v) for v in vals)
                assert len(data[system][f"{metric}_se"][filt]) == 2
        # MSE is the per-run mean of squared errors: consistent with the stored runs
        runs = np.array(data[system]["runs"]["ekf"]["mse"])
        np.testing.assert_allclose(runs.mean(axis=0), data[system]["mse"]["ekf"])
        # MAE^2 <= MSE per run (Jensen)
        assert np.all(np.array(data[system]["runs"]["pf"]["mae"]) ** 2 <= np.array(data[system]["runs"]["pf"]["mse"]))
        pair = data[system]["paired"]["mse"]["sdre-kf vs ekf"]
        diff = np.array(data[system]["runs"]["sdre-kf"]["mse"]) - np.array(data[system]["runs"]["ekf"]["mse"])
        np.testing.assert_allclose(pair["diff"], diff.mean(axis=0))
        assert all(t > 0 for t in data[system]["time_per_step_us"].values())
    assert data["paper"]["pendulum"]["mse"]["sdre-kf"] == [0.00048, 0.00251]
    assert data["settings"]["runs"] == 3 and data["settings"]["n_particles"] == 200
    assert data["settings"]["tuning"]["pendulum"]["pf"]["n_particles"] == 200
    # the paper's plain bootstrap PF unless asked otherwise (the library's default PF is regularised)
    assert data["settings"]["pf_regularization"] == 0.0
    assert data["settings"]["tuning"]["pendulum"]["pf"]["regularization"] == 0.0
    assert "one closed-loop run per panel" in data["settings"]["figures"]


def test_the_band_is_computed_from_the_errors_behind_the_tables(repro):
    """The per-run errors the band is drawn from give the tables' per-run MSE, and error_statistics gives
    the mean, SE and count over the runs still going (a shorter run stops contributing)."""
    runs = repro.run_filter("pendulum", "sdre-kf", 0, 3, 40, 50)
    for r in runs:
        np.testing.assert_allclose((r["err"] ** 2).mean(axis=0), r["mse"], rtol=1e-5)
    a = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    b = np.array([[3.0, 0.0], [5.0, 0.0]])
    mean, se, mse, mse_se, count = repro.error_statistics([a, b])
    np.testing.assert_array_equal(count, [2, 2, 1])
    np.testing.assert_allclose(mean, [[2.0, 1.0], [4.0, 2.0], [5.0, 6.0]])
    np.testing.assert_allclose(se[:2], [[1.0, 1.0], [1.0, 2.0]])  # std (ddof 1) / sqrt(2)
    assert np.isnan(se[2]).all() and np.isnan(mse_se[2]).all()
    np.testing.assert_allclose(mse[:2], [[5.0, 2.0], [17.0, 8.0]])
    np.testing.assert_allclose(mse_se[0], [np.std([1.0, 9.0], ddof=1) / np.sqrt(2), 2.0])


def test_common_random_numbers_across_filters(repro):
    a = repro.run_filter("pendulum", "sdre-kf", 5, 1, 50, 100, backend="sequential")[0]
    b = repro.run_filter("pendulum", "ekf", 5, 1, 50, 100, backend="sequential")[0]
    # the same seed gives the same initial measurement noise; the trajectories then differ by control only
    np.testing.assert_array_equal(a["y"][0], b["y"][0])
    again = repro.run_filter("pendulum", "pf", 5, 1, 50, 100)[0]
    again2 = repro.run_filter("pendulum", "pf", 5, 1, 50, 100)[0]
    np.testing.assert_array_equal(again["xhat"], again2["xhat"])  # bit-for-bit reproducible


@pytest.mark.parametrize("bad", [
    ["--runs", "0"], ["--jobs", "0"], ["--pf-regularization", "-1"], ["--pf-regularization", "nan"],
    ["--particles", "1"], ["--particles", "0"], ["--particles", "-5"], ["--particles", "2.5"],
    ["--duration", "-1"], ["--duration", "0"], ["--duration", "inf"], ["--duration", "nan"], ["--duration", "0.004"],
    ["--seed", "-1"], ["--seed", "x"], ["--systems", "cartpole"], ["--filters", "kf"], ["--format", "gif"],
])
def test_bad_arguments_exit_2_before_any_work(repro, tmp_path, monkeypatch, capsys, bad):
    def no_work(*args, **kwargs):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(repro, "run_filter", no_work)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        repro.main([*bad, "--out", str(out)])
    assert exc.value.code == 2
    assert bad[0] in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_unusable_out_exits_2_before_any_work(repro, tmp_path, monkeypatch, capsys):
    def no_work(*args, **kwargs):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(repro, "run_filter", no_work)
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    bad_outs = [a_file, a_file / "out", a_file / "deeper" / "out", foreign]
    if Path("/proc/self").is_dir():
        bad_outs.append(Path("/proc/sdre-gym-out"))  # a folder nobody may create folders in
    if os.geteuid() != 0:  # permissions bind only other users than root
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        bad_outs.append(locked / "out")
    for out in bad_outs:
        with pytest.raises(SystemExit) as exc:
            repro.main(["--out", str(out)])
        assert exc.value.code == 2, out
        assert "--out" in capsys.readouterr().err
    assert a_file.read_text() == "not a folder" and [p.name for p in foreign.iterdir()] == ["notes.txt"]
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "locked") == ["a_file", "foreign"]


def test_a_run_replaces_the_earlier_one_whole_and_an_interrupted_one_changes_nothing(repro, tmp_path, monkeypatch):
    out = tmp_path / "paper"
    out.mkdir()  # an empty folder is usable
    repro.main([*TINY, "--out", str(out), "--format", "svg"])
    first = snapshot(out)
    assert {"results.json", "results.csv", "report.md"} <= set(first)
    svgs = [name for name in first if name.endswith(".svg")]
    assert len(svgs) == 5 and all(b"<svg" in first[name][:2000] for name in svgs)
    assert repro.main([*TINY, "--out", str(out), "--format", "svg"]) == 0
    again = snapshot(out)
    # same seed, same numbers and the same figure files bit for bit (no dates or random ids in them)
    assert set(again) == set(first) and all(again[name] == first[name] for name in svgs)
    runs = [json.loads(snap["results.json"])["pendulum"]["runs"] for snap in (first, again)]
    assert runs[0] == runs[1]

    # interrupted while writing the figures: --out keeps the first run, and nothing is left beside it
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(repro, "make_figures", interrupted)
        with pytest.raises(KeyboardInterrupt):
            repro.main([*TINY, "--seed", "7", "--out", str(out), "--format", "pdf"])
    assert snapshot(out) == again
    assert [p.name for p in tmp_path.iterdir()] == ["paper"]

    # a complete run replaces the folder as a whole: no figure of the earlier run stays beside the new results
    repro.main([*TINY, "--seed", "7", "--out", str(out), "--format", "pdf"])
    second = snapshot(out)
    assert not any(name.endswith(".svg") for name in second)
    assert sum(name.endswith(".pdf") for name in second) == 5
    assert all(second[name][:5] == b"%PDF-" for name in second if name.endswith(".pdf"))
    assert json.loads(second["results.json"])["settings"]["seed"] == 7
    assert [p.name for p in tmp_path.iterdir()] == ["paper"]


def test_main_returns_an_exit_status_and_runs_as_a_file(repro, tmp_path):
    import subprocess

    out = tmp_path / "cli"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce_paper.py"), *TINY, "--no-figures",
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["report.md", "results.csv", "results.json"]
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "reproduce_paper.py"), "--particles", "1"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "--particles must be an integer >= 2" in proc.stderr


def test_batched_backend_gives_the_sequential_numbers(repro, small_run, tmp_path):
    """The default batched backend equals the sequential one bit for bit, every filter (with the env's
    per-env RNG layout each batched copy is the sequential run, through the same estimator class).
    The traces behind the figures agree too."""
    batched, _, _ = small_run
    sequential = repro.reproduce([*SMALL, "--out", str(tmp_path / "seq"), "--no-figures", "--backend", "sequential"])
    assert batched["settings"]["backend"] == "batched" and sequential["settings"]["backend"] == "sequential"
    for system in ("pendulum", "vanderpol"):
        for filt in ("sdre-kf", "ekf", "pf", "ukf"):
            a, b = batched[system]["runs"][filt], sequential[system]["runs"][filt]
            for key in ("mse", "mae", "final_error"):
                assert a[key] == b[key], (system, filt, key)
            assert batched[system]["diagnostics"][filt] == sequential[system]["diagnostics"][filt]
            assert batched[system]["terminated"][filt] == sequential[system]["terminated"][filt]
    for system in ("pendulum", "vanderpol"):
        run = repro.run_filter(system, "sdre-kf", 0, 2, 50, 100)[0]
        ref = repro.run_filter(system, "sdre-kf", 0, 2, 50, 100, backend="sequential")[0]
        for key in ("x", "xhat", "y", "err"):
            np.testing.assert_array_equal(run[key], ref[key])
