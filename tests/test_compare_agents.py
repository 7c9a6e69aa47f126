"""scripts/compare_agents.py: job building, summary statistics, and one end-to-end run with tiny settings."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3", reason="the comparison trains stable-baselines3 agents (extra 'rl')")
pytest.importorskip("matplotlib", reason="the comparison draws a figure (extra 'plots')")

ROOT = Path(__file__).resolve().parents[1]


def _load_script():
    spec = importlib.util.spec_from_file_location("compare_agents", ROOT / "scripts" / "compare_agents.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["compare_agents"] = module
    spec.loader.exec_module(module)
    return module


ca = _load_script()


def _args(*argv: str):
    return ca._resolve(ca.build_parser().parse_args(list(argv)))


def test_build_jobs_pairs_agents_with_variants(tmp_path) -> None:
    args = _args("--agents", "sdre", "lqr", "sac", "--variants", "raw", "stack-2", "pf", "oracle",
                 "--seeds", "0", "1", "--budget", "100", "--out", str(tmp_path))
    jobs = ca.build_jobs(args)
    names = sorted(j.name for j in jobs)
    assert names == sorted(
        ["sdre/pf", "sdre/oracle", "lqr/pf", "lqr/oracle"]
        + [f"sac/{v}/seed{s}" for v in ("raw", "stack-2", "pf", "oracle") for s in (0, 1)]
    )
    assert jobs[0].agent == "sac"  # heavy training first
    pf = next(j for j in jobs if j.name == "sac/pf/seed0")
    assert pf.variant_kwargs["estimator_kwargs"]["n_particles"] == 500  # the paper's tuning by default
    assert pf.cache_dir == str(tmp_path / "models")
    matched = ca.build_jobs(_args("--agents", "sac", "--variants", "pf", "--estimator-tuning", "matched"))
    assert matched[0].variant_kwargs == {}


def test_quick_and_default_configs() -> None:
    quick = _args("--quick")
    assert (quick.budget, quick.episodes, quick.agents, quick.variants) == (
        ca.QUICK["budget"], ca.QUICK["episodes"], ca.QUICK["agents"], ca.QUICK["variants"])
    assert _args("--quick", "--episodes", "3").episodes == 3  # explicit flags win
    full = _args()
    assert (full.budget, full.episodes) == (ca.DEFAULTS["budget"], ca.DEFAULTS["episodes"])
    with pytest.raises(ValueError):
        _args("--variants", "nonsense")


def _fake(agent: str, variant: str, costs, final=None, terminated=None, seed0: int = 0, budget: int = 0):
    final = final if final is not None else [0.01] * len(costs)
    terminated = terminated if terminated is not None else [False] * len(costs)
    episodes = [
        {"seed": seed0 + i, "episode_return": -c, "cost": c, "length": 1000, "terminated": t, "final_error": f,
         "settling_time": 1.0, "peak_control": 1.0, "rms_control": 0.5, "est_mse": [0.1, 0.2],
         "est_mae": [0.1, 0.2], "policy_time": 1e-5}
        for i, (c, f, t) in enumerate(zip(costs, final, terminated, strict=True))
    ]
    return {"agent": agent, "variant": variant, "budget": budget, "train_time": 2.0 if budget else 0.0,
            "step_time": 3e-5, "episodes": episodes, "cached": False}


def test_summarize_results_paired_and_success() -> None:
    results = [
        _fake("sdre", "sdre-kf", [4.0, 5.0, 6.0]),
        _fake("sac", "oracle", [5.0, 7.0, 9.0], final=[0.1, 0.3, 0.05], terminated=[False, False, True], budget=10),
    ]
    rows = ca.summarize_results(results, reference="sdre/sdre-kf", success_tol=0.2)
    assert [r["agent"] for r in rows] == ["sdre", "sac"]  # sorted by mean cost
    sac = rows[1]
    assert sac["dcost"]["mean"] == pytest.approx(2.0)  # (1 + 2 + 3) / 3, paired on the seeds
    assert sac["dcost"]["se"] == pytest.approx(np.std([1, 2, 3], ddof=1) / np.sqrt(3))
    assert sac["success_rate"] == pytest.approx(1 / 3)  # 0.3 is outside the band, the last one terminated
    assert sac["terminated"] == 1 and sac["train_time_s"] == 2.0
    assert rows[0]["dcost"]["mean"] == 0.0 and rows[0]["train_time_s"] == 0.0
    assert sac["cost"]["ci_lo"] == pytest.approx(7.0 - 1.96 * 2.0 / np.sqrt(3))
    no_ref = ca.summarize_results(results, reference="lqr/pf")
    assert all(r["dcost"] is None for r in no_ref)


def test_main_end_to_end(tmp_path) -> None:
    out = tmp_path / "cmp"
    common = ["--agents", "sdre", "sac", "--variants", "sdre-kf", "oracle", "--budget", "150", "--episodes", "2",
              "--out", str(out), "--no-progress", "--hyperparams", '{"sac": {"batch_size": 32}}']
    res = ca.main([*common, "--n-jobs", "2"])
    for name in ("results.md", "results.csv", "results.json", "compare.png"):
        assert (out / name).stat().st_size > 0, name
    assert {(r["agent"], r["variant"]) for r in res["rows"]} == {
        ("sdre", "sdre-kf"), ("sdre", "oracle"), ("sac", "sdre-kf"), ("sac", "oracle")}
    ref = next(r for r in res["rows"] if (r["agent"], r["variant"]) == ("sdre", "sdre-kf"))
    assert ref["dcost"]["mean"] == 0.0 and ref["success_rate"] == 1.0
    sdre_oracle = next(r for r in res["rows"] if (r["agent"], r["variant"]) == ("sdre", "oracle"))
    assert sdre_oracle["est_mse"] is None and ref["est_mse"] is not None
    with (out / "results.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == 4
    saved = json.loads((out / "results.json").read_text())
    assert saved["config"]["budget"] == 150 and len(saved["jobs"]) == 4
    assert "| sdre | sdre-kf |" in (out / "results.md").read_text()
    # overridden hyperparameters give the cache file a hash suffix
    assert len(list((out / "models" / "SDREPendulum-v0").glob("sac-oracle-seed0-budget150-*.zip"))) == 1

    # the second run loads the cached models (in this process) and reproduces the learned agents' numbers
    again = ca.main([*common, "--n-jobs", "1", "--no-plot"])
    key = lambda r: (r["agent"], r["variant"])  # noqa: E731
    for a, b in zip(sorted(res["rows"], key=key), sorted(again["rows"], key=key), strict=True):
        assert a["cost"] == b["cost"]
        assert b["cached"] == (b["agent"] == "sac")
