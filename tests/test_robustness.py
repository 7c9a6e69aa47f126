"""scripts/robustness.py: the study's outputs, their documented shape, and clean failures."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("robustness_script", ROOT / "scripts" / "robustness.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


rob = _load()
TINY = ["--quick", "--runs", "2", "--duration", "0.3", "--quiet"]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rob") / "study"
    assert rob.main([*TINY, "--out", str(out)]) == 0
    return out


def test_quick_run_writes_the_documented_shape(quick_run) -> None:
    res = json.loads((quick_run / "results.json").read_text())
    assert set(res) == {"pendulum", "vanderpol", "settings", "wall_time_s"}
    expected_levels = {"param": ["-40%", "0%", "+40%"], "noise": ["x1", "x3", "x10"], "dropout": ["0%", "30%", "50%"],
                       "delay": ["0", "3", "5"], "outliers": ["0%", "1%", "5%"]}
    for system in ("pendulum", "vanderpol"):
        assert set(res[system]) == set(rob.FAULTS)
        for fault, levels in res[system].items():
            assert list(levels) == expected_levels[fault]
            for cells in levels.values():
                assert list(cells) == list(rob.FILTERS)
                for filt, c in cells.items():
                    assert {"mse", "mse_se", "J", "J_se", "success", "lost"} <= set(c)
                    assert len(c["mse"]) == len(c["mse_se"]) == 2
                    assert 0.0 <= c["success"] <= 1.0 and 0 <= c["lost"] <= 2 and c["J"] > 0
                    if filt == "sdre-kf":  # the paired reference
                        assert c["dJ_vs_sdre_kf"] == 0.0 and c["dJ_vs_sdre_kf_se"] == 0.0
        # every fault's fault-free level is the same cell (the faults keep the noise of a seed)
        clean = [res[system][f][lv] for f, lv in (("param", "0%"), ("noise", "x1"), ("dropout", "0%"),
                                                   ("delay", "0"), ("outliers", "0%"))]
        for other in clean[1:]:
            assert other == clean[0]
        # the faults do change the results
        assert res[system]["noise"]["x10"]["ekf"]["mse"][0] > res[system]["noise"]["x1"]["ekf"]["mse"][0]
    assert res["settings"]["runs"] == 2 and res["settings"]["quick"] is True
    rows = list(csv.DictReader((quick_run / "results.csv").open()))
    assert len(rows) == 2 * 5 * 3 * 4
    report = (quick_run / "report.md").read_text()
    assert "Least degraded" in report and "## pendulum" in report
    for fault in rob.FAULTS:
        assert (quick_run / f"{fault}.png").stat().st_size > 10_000


def test_levels_and_keywords() -> None:
    assert rob.levels_for("param", False) == rob.FAULTS["param"]
    assert rob.levels_for("dropout", True) == (0.0, 0.3, 0.5)
    nominal = rob.fault_kwargs("pendulum", "param", -0.2)["nominal"]
    assert nominal == {"m": pytest.approx(0.4), "l": pytest.approx(1.2)}
    assert rob.fault_kwargs("vanderpol", "param", 0.0) == {}
    assert rob.fault_kwargs("pendulum", "outliers", 0.05) == {"outliers": (0.05, 10.0)}
    assert [rob.level_name("param", v) for v in (-0.4, 0.0, 0.1)] == ["-40%", "0%", "+10%"]
    assert rob.level_name("noise", 3.0) == "x3" and rob.level_name("delay", 5) == "5"


@pytest.mark.parametrize("argv", [
    ["--runs", "1"], ["--runs", "x"], ["--seed", "-1"], ["--duration", "inf"], ["--duration", "0.001"],
    ["--particles", "1"], ["--filters", "kalman"], ["--faults", "wind"], ["--systems", "cartpole"],
    ["--format", "gif"],
])
def test_bad_arguments_exit_2_before_any_work(argv, tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        rob.main([*argv, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert not (tmp_path / "o").exists()


def test_unusable_out_is_refused(tmp_path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit) as exc:
        rob.main([*TINY, "--out", str(f / "sub")])
    assert exc.value.code == 2


def test_an_interrupted_write_leaves_the_previous_run_whole(quick_run, tmp_path, monkeypatch) -> None:
    out = tmp_path / "study"
    res = json.loads((quick_run / "results.json").read_text())
    rob.write_outputs(res, out, "png", figures=False)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(rob, "write_report", boom)
    res2 = dict(res, wall_time_s=-1.0)
    with pytest.raises(KeyboardInterrupt):
        rob.write_outputs(res2, out, "png", figures=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["study"]  # no temporary folder left behind


def test_an_out_holding_other_files_is_refused_and_left_alone(tmp_path) -> None:
    """A run replaces --out whole, so a folder with files the study did not write is refused."""
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit) as exc:
        rob.main([*TINY, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert (tmp_path / "notes.txt").read_text() == "keep me"
    assert rob.OUTPUT_NAME.fullmatch("delay.svg") and not rob.OUTPUT_NAME.fullmatch("notes.txt")
