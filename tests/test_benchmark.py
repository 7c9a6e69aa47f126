"""Smoke test of scripts/benchmark.py: it runs with tiny counts and writes its JSON (no timing checks)."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "benchmark.py"


def test_benchmark_runs_and_writes_json(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "sub" / "bench.json"
    results = module.run(["--systems", "pendulum", "--steps", "5", "--repeats", "1", "--n-particles", "20",
                          "--vector-sizes", "1", "4", "--vector-steps", "3", "--ppo-timesteps", "256",
                          "--out", str(out), "--docs", str(tmp_path / "bench.md")])
    on_disk = json.loads(out.read_text())
    page = (tmp_path / "bench.md").read_text()
    assert page.startswith("# Benchmarks") and "## Targets" in page and "## Compilation" in page
    # every target is a ratio to a baseline of this run, and the page lists each one
    assert {t["name"].split(": ", 1)[1] for t in on_disk["targets"]} >= {
        "raw env step / Pendulum-v1 step", "SDRE-KF wrapper + SDREAgent.predict / Pendulum-v1",
        "PF wrapped step / Pendulum-v1"}
    for t in on_disk["targets"]:
        assert t["name"] in page and t["met"] == (t["measured"] <= t["bound"] if t["op"] == "<=" else
                                                   t["measured"] >= t["bound"])
    assert set(on_disk["compile"]) >= {"import", "sdre-kf", "ekf", "pf", "ukf", "dekf", "sdre-agent", "env-step"}
    assert on_disk == json.loads(json.dumps(results))
    assert set(on_disk["systems"]) == set(on_disk["vector"]) == {"pendulum"}  # one system: compiling is most of it
    for row in on_disk["systems"].values():
        assert row["env_step_us"] > 0
        assert set(row["estimators"]) == {"sdre-kf", "ekf", "pf", "ukf", "dekf"}
        for est in row["estimators"].values():
            assert est["update_us"] > 0 and est["wrapped_step_us"] > 0
            assert abs(est["update_ratio_to_env_step"] - est["update_us"] / row["env_step_us"]) < 1e-9
    assert on_disk["machine"]["threads"]["OMP_NUM_THREADS"] == "1"
    import numba  # the page names what the ratios depend on: the CPU and the compiler's release

    assert on_disk["machine"]["numba"] == numba.__version__ and isinstance(on_disk["machine"]["cpu_model"], str)
    assert f"numba {numba.__version__}" in page
    base = on_disk["baseline"]
    assert base["pendulum_v1_step_us"] > 0 and base["sync_vector_steps_per_s"] > 0
    # each baseline is timed in passes interleaved with its figures' (one per round); the fastest counts
    assert len(base["pendulum_v1_step_us_runs"]) == 1 and len(base["sync_vector_steps_per_s_runs"]) == 1
    assert base["pendulum_v1_step_us"] == min(base["pendulum_v1_step_us_runs"])
    assert base["sync_vector_steps_per_s"] == max(base["sync_vector_steps_per_s_runs"])
    for row in on_disk["systems"].values():
        assert abs(row["env_step_ratio_to_pendulum_v1"] - row["env_step_us"] / base["pendulum_v1_step_us"]) < 1e-9
        assert row["agent_predict_us"] > 0 and row["closed_loop_us"] > 0
        assert abs(row["closed_loop_ratio_to_pendulum_v1"] - row["closed_loop_us"] / base["pendulum_v1_step_us"]) < 1e-9
    for rows in on_disk["vector"].values():
        assert [r["num_envs"] for r in rows] == [1, 4]
        for r in rows:
            assert r["raw_steps_per_s"] > 0 and r["sdre_kf_sdre_steps_per_s"] > 0
            ratio = r["sdre_kf_sdre_steps_per_s"] / base["sync_vector_steps_per_s"]
            assert abs(r["sdre_kf_sdre_ratio_to_sync16"] - ratio) < 1e-9
    ppo = on_disk["ppo_throughput"]  # a tiny budget: two rollouts of 2 steps per learn
    assert ppo["num_envs"] == 64 and ppo["n_steps"] == 2 and ppo["learn_ratio"] > 0 and ppo["rollout_ratio"] > 0
    assert "## PPO training throughput" in page
    ric = on_disk["riccati"]
    assert ric["scipy_care_us"] > 0 and ric["max_abs_difference_to_scipy"] < 1e-6
    # a soak summary already in the file survives a new benchmark run's results, and shows on the page
    out.write_text(json.dumps({**on_disk, "soak": {"summary": "soak OK: x"}}))
    module.save(json.loads(json.dumps(results)), out, tmp_path / "again.md")
    assert json.loads(out.read_text()) == {**on_disk, "soak": {"summary": "soak OK: x"}}
    assert "soak OK: x" in (tmp_path / "again.md").read_text()


def test_interleaved_runs_one_pass_of_every_figure_per_round() -> None:
    """A slow spell must cost every figure a pass, not one figure all of its passes: round r runs pass r
    of each figure in turn, and each pass's env is closed once the rounds are done."""
    spec = importlib.util.spec_from_file_location("benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    calls: list[tuple[int, str]] = []
    closed: list[str] = []
    cpus: list[int] = []

    def make(key: str):  # noqa: ANN202 - a pass
        def one(r: int) -> float:
            calls.append((r, key))
            if hasattr(os, "sched_getaffinity"):
                cpus.append(len(os.sched_getaffinity(0)))
            return float(10 * r + len(key))

        return one

    passes = {"a": make("a"), "bb": make("bb")}
    passes["bb"].close = lambda: closed.append("bb")
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    runs = module.interleaved(passes, 3)
    if affinity is not None:  # pinned to one CPU while timing, and given back
        assert cpus == [1] * 6 and os.sched_getaffinity(0) == affinity
    assert calls == [(0, "a"), (0, "bb"), (1, "a"), (1, "bb"), (2, "a"), (2, "bb")]
    assert runs == {"a": [1.0, 11.0, 21.0], "bb": [2.0, 12.0, 22.0]} and closed == ["bb"]
