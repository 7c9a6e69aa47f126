"""The paper reproduction runs end to end with small settings and writes every output."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    repro = load_script("reproduce_paper")
    results = repro.main(["--runs", "3", "--duration", "2", "--particles", "200", "--out", str(out), "--quiet"])
    return repro, results, out


def test_every_output_is_written(small_run):
    _, results, out = small_run
    for name in ("results.json", "results.csv", "report.md"):
        assert (out / name).stat().st_size > 0
    pngs = sorted(p.name for p in out.glob("fig*.png"))
    assert len(pngs) == 6 and pngs[0].startswith("fig1_pendulum")
    assert all((out / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 2 * 4 * 2  # systems x filters x states


def test_results_json_has_the_documented_shape(small_run):
    repro, results, out = small_run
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


def test_common_random_numbers_across_filters(small_run):
    repro, _, _ = small_run
    a = repro.run_filter("pendulum", "sdre-kf", 5, 1, 50, 100, backend="sequential")[0]
    b = repro.run_filter("pendulum", "ekf", 5, 1, 50, 100, backend="sequential")[0]
    # the same seed gives the same initial measurement noise; the trajectories then differ by control only
    np.testing.assert_array_equal(a["y"][0], b["y"][0])
    again = repro.run_filter("pendulum", "pf", 5, 1, 50, 100)[0]
    again2 = repro.run_filter("pendulum", "pf", 5, 1, 50, 100)[0]
    np.testing.assert_array_equal(again["xhat"], again2["xhat"])  # bit-for-bit reproducible


def test_bad_arguments_are_rejected():
    repro = load_script("reproduce_paper")
    with pytest.raises(SystemExit):
        repro.parse_args(["--runs", "0"])
    with pytest.raises(SystemExit):
        repro.parse_args(["--pf-regularization", "-1"])
    with pytest.raises(SystemExit):
        repro.parse_args(["--duration", "-1"])


def test_batched_backend_gives_the_sequential_numbers(small_run, tmp_path):
    """The default batched backend equals the sequential one bit for bit, every filter (with the env's
    per-env RNG layout each batched copy is the sequential run, through the same estimator class).
    The traces behind the figures agree too."""
    repro, batched, _ = small_run
    sequential = repro.main(["--runs", "3", "--duration", "2", "--particles", "200", "--out", str(tmp_path),
                             "--quiet", "--no-figures", "--backend", "sequential"])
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
        for key in ("x", "xhat", "y"):
            np.testing.assert_array_equal(run[key], ref[key])
