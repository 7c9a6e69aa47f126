"""Smoke test of scripts/benchmark.py: it runs with tiny counts and writes its JSON (no timing checks)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "benchmark.py"


def test_benchmark_runs_and_writes_json(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "sub" / "bench.json"
    results = module.main(["--steps", "5", "--repeats", "1", "--n-particles", "20", "--out", str(out)])
    on_disk = json.loads(out.read_text())
    assert on_disk == json.loads(json.dumps(results))
    assert set(on_disk["systems"]) == {"pendulum", "vanderpol"}
    for row in on_disk["systems"].values():
        assert row["env_step_us"] > 0
        assert set(row["estimators"]) == {"sdre-kf", "ekf", "pf", "ukf", "dekf"}
        for est in row["estimators"].values():
            assert est["update_us"] > 0 and est["wrapped_step_us"] > 0
            assert abs(est["update_ratio_to_env_step"] - est["update_us"] / row["env_step_us"]) < 1e-9
    assert on_disk["machine"]["threads"]["OMP_NUM_THREADS"] == "1"
