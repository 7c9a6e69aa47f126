"""scripts/compare_agents.py: input checks, statistics, outputs, shipped models, cache robustness."""

from __future__ import annotations

import importlib.util
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("compare_agents", ROOT / "scripts" / "compare_agents.py")
compare = importlib.util.module_from_spec(spec)
sys.modules["compare_agents"] = compare
spec.loader.exec_module(compare)  # type: ignore[union-attr]


@pytest.mark.parametrize("bad", [
    ["--n-jobs", "0"], ["--n-jobs", "-1"], ["--variants", "kalman"], ["--env-ids", "Pendulum-v1"],
    ["--seeds", "-1"], ["--success-tol", "nan"], ["--success-tol", "-0.1"], ["--reference", "lqr"],
    ["--hyperparams", "{not json"], ["--hyperparams", '{"dqn": {}}'], ["--hyperparams", '{"sac": 3}'],
])
def test_bad_input_exits_2_before_any_job(bad: list[str], monkeypatch, capsys) -> None:
    def no_jobs(*args, **kwargs):
        raise AssertionError("a job started")

    monkeypatch.setattr(compare, "run_jobs", no_jobs)
    with pytest.raises(SystemExit) as exc:
        compare.main(bad)
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_help_states_each_default_once(capsys) -> None:
    with pytest.raises(SystemExit):
        compare.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for fragment in ("(default 8000)", "(default 0 1 2 3 4)", "(default 30)", "(default 1000)", "(default 2)",
                     "(default same)", "(default 0.2)", "(default docs/results/compare;"):
        assert text.count(fragment) == 1, fragment


def test_iqm_and_its_bootstrap_ci() -> None:
    # the IQM of 1..8 is the mean of 3, 4, 5, 6
    assert compare.iqm(np.arange(1, 9)) == pytest.approx(4.5)
    assert compare.iqm([5.0]) == 5.0
    v = np.array([3.1, 2.9, 4.0, 3.3, 10.0])
    lo, hi = compare.iqm_ci(v, seed=1)
    assert (lo, hi) == compare.iqm_ci(v, seed=1)  # seeded: the same interval again
    assert lo <= compare.iqm(v) <= hi and lo >= v.min() and hi <= v.max()
    # against a percentile bootstrap written out here
    rng = np.random.default_rng(7)
    stats = np.sort([compare.iqm(rng.choice(v, v.size)) for _ in range(4000)])
    ref = (stats[int(0.025 * 4000)], stats[int(0.975 * 4000)])
    lo7, hi7 = compare.iqm_ci(v, seed=7, n_resamples=4000)
    assert lo7 == pytest.approx(ref[0], abs=0.25) and hi7 == pytest.approx(ref[1], abs=0.25)
    assert compare.iqm_ci([2.0, 2.0, 2.0]) == (2.0, 2.0)


def _res(agent: str, variant: str, seed: int, costs: list[float], final: float = 0.01) -> dict:
    return {"agent": agent, "variant": variant, "seed": seed, "train_time": 1.0, "cached": False,
            "episodes": [{"seed": 1000 + i, "episode_return": -c, "terminated": False, "final_error": final}
                         for i, c in enumerate(costs)]}


def test_summarize_paired_differences_and_success() -> None:
    results = [_res("sdre", "sdre-kf", 0, [1.0, 2.0, 3.0]), _res("sdre", "oracle", 0, [0.5, 0.5, 0.5]),
               _res("td3", "sdre-kf", 0, [2.0, 2.0, 4.0]), _res("td3", "sdre-kf", 1, [2.0, 4.0, 4.0], final=0.5),
               _res("td3", "raw", 0, [3.0, 3.0, 3.0])]
    rows = {(r["agent"], r["variant"]): r for r in compare.summarize_results(results)}
    td3 = rows[("td3", "sdre-kf")]
    assert td3["n_seeds"] == 2 and td3["J_per_seed"] == pytest.approx([8 / 3, 10 / 3])
    # per episode, averaged over seeds: (2, 3, 4) - (1, 2, 3) = 1 each: mean 1, SE 0
    assert td3["dJ_paired"] == pytest.approx(1.0) and td3["dJ_paired_se"] == pytest.approx(0.0)
    assert td3["success"] == 0.5  # seed 1 ends 0.5 from the target
    # raw has no SDRE row of its own: it is paired with SDRE on sdre-kf
    assert rows[("td3", "raw")]["reference"] == "sdre/sdre-kf"
    assert rows[("td3", "raw")]["dJ_paired"] == pytest.approx(1.0)
    fixed = {(r["agent"], r["variant"]): r for r in compare.summarize_results(results, reference="oracle")}
    assert fixed[("td3", "sdre-kf")]["dJ_paired"] == pytest.approx(3.0 - 0.5)
    for r in rows.values():
        assert set(r) >= {"agent", "variant", "n_seeds", "J_iqm", "J_ci95", "success", "dJ_paired", "dJ_paired_se"}


def test_jobs_of_the_protocol() -> None:
    args = compare._resolve(compare.build_parser().parse_args([]))
    jobs = compare.build_jobs(args)
    kinds = {(j.env_id, j.agent, j.variant) for j in jobs}
    assert ("SDREVanDerPol-v0", "sdre", "ukf") in kinds and ("SDREPendulum-v0", "recurrent-ppo", "stack-4") in kinds
    assert ("SDREPendulum-v0", "recurrent-ppo", "oracle") not in kinds
    assert ("SDREPendulum-v0", "sdre", "raw") not in kinds
    td3 = [j for j in jobs if j.agent == "td3" and j.variant == "oracle" and j.env_id == "SDREPendulum-v0"]
    assert sorted(j.seed for j in td3) == [0, 1, 2, 3, 4]
    # every agent acts at the same rate with the same bound; only training sees scaled rewards
    sdre = next(j for j in jobs if j.agent == "sdre" and j.variant == "oracle" and j.env_id == "SDREPendulum-v0")
    assert sdre.variant_kwargs["action_repeat"] == td3[0].variant_kwargs["action_repeat"] == 5
    assert sdre.variant_kwargs["max_action"] == td3[0].variant_kwargs["max_action"] == 15.0
    assert "reward_scale" not in td3[0].variant_kwargs and td3[0].train_kwargs["reward_scale"] == 10.0


def test_end_to_end_ship_reload_and_damaged_cache(tmp_path: Path) -> None:
    argv = ["--env-ids", "SDREPendulum-v0", "--agents", "sdre", "lqr", "td3", "--variants", "oracle",
            "--budget", "120", "--seeds", "0", "1", "--episodes", "2", "--curve-points", "1", "--curve-episodes", "1",
            "--n-jobs", "1", "--out", str(tmp_path / "out"), "--cache-dir", str(tmp_path / "cache"),
            "--no-progress", "--hyperparams", '{"td3": {"learning_starts": 40, "policy_kwargs": {"net_arch": [16]}}}']
    assert compare.main(argv) == 0
    out = tmp_path / "out" / "SDREPendulum-v0"
    data = json.loads((out / "results.json").read_text())
    rows = {(r["agent"], r["variant"]): r for r in data["rows"]}
    assert rows[("td3", "oracle")]["n_seeds"] == 2 and rows[("sdre", "oracle")]["dJ_paired"] == 0.0
    assert data["settings"]["task"]["action_repeat"] == 5 and (out / "results.md").exists()
    assert (out / "curves.png").stat().st_size > 1000
    # the shipped best-seed model, reloaded from its sidecar alone, gives the reported J again
    side = json.loads((out / "models" / "td3-oracle.json").read_text())
    from agents import evaluate
    from agents.baselines import load_agent
    from agents.variants import make_variant_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = load_agent(out / "models" / "td3-oracle.zip")
    env = make_variant_env(side["env_id"], side["variant"], **side["make_variant_env"])
    J = np.mean([-m.episode_return for m in evaluate(model, env, side["episodes"], side["eval_seed"])])
    assert J == pytest.approx(side["J"], rel=1e-12)
    assert J == pytest.approx(min(rows[("td3", "oracle")]["J_per_seed"]), rel=1e-12)
    assert data["verification"][0]["J_same_seeds"] == pytest.approx(side["J"], rel=1e-12)
    # a rerun reuses the cache; a truncated model is reported and retrained, not fatal
    cached = sorted((tmp_path / "cache" / "SDREPendulum-v0").glob("td3-*.zip"))
    assert len(cached) == 2
    cached[0].write_bytes(cached[0].read_bytes()[:100])
    with pytest.warns(UserWarning, match="unusable"):
        assert compare.main(argv) == 0
    again = json.loads((out / "results.json").read_text())
    rows2 = {(r["agent"], r["variant"]): r for r in again["rows"]}
    assert rows2[("td3", "oracle")]["cached"] == 1
    assert rows2[("td3", "oracle")]["J_per_seed"] == pytest.approx(rows[("td3", "oracle")]["J_per_seed"], rel=1e-9)


def test_a_failed_verification_leaves_the_earlier_results_as_they_were(tmp_path: Path, monkeypatch) -> None:
    """The outputs of a system are written beside its folder and take its place only when complete: a
    verification that fails (or a run stopped before the end) leaves the earlier folder untouched."""
    out = tmp_path / "out" / "SDREPendulum-v0"
    (out / "models").mkdir(parents=True)
    (out / "results.json").write_text("earlier")
    (out / "models" / "td3-oracle.zip").write_bytes(b"earlier")

    def fails(shipped, fresh_seed=5000):
        raise RuntimeError("reloaded J differs")

    monkeypatch.setattr(compare, "verify_models", fails)
    argv = ["--env-ids", "SDREPendulum-v0", "--agents", "sdre", "td3", "--variants", "oracle", "--budget", "60",
            "--seeds", "0", "--episodes", "1", "--curve-points", "0", "--n-jobs", "1", "--out", str(tmp_path / "out"),
            "--cache-dir", str(tmp_path / "cache"), "--no-progress", "--no-plot",
            "--hyperparams", '{"td3": {"learning_starts": 20, "policy_kwargs": {"net_arch": [8]}}}']
    with pytest.raises(RuntimeError, match="differs"):
        compare.main(argv)
    assert (out / "results.json").read_text() == "earlier"
    assert (out / "models" / "td3-oracle.zip").read_bytes() == b"earlier"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["SDREPendulum-v0"]  # no temporary left


def test_the_readme_table_is_the_committed_results(tmp_path: Path) -> None:
    """The README's comparison table is what --write-readme makes of docs/results/compare/*/results.json:
    a changed result without a refreshed README (or a hand edit of the table) fails here."""
    readme = (ROOT / "README.md").read_text()
    start, end = compare.README_MARKERS
    block = readme.split(start)[1].split(end)[0]
    table = compare.readme_table(ROOT / "docs" / "results" / "compare")
    assert block.strip() == table.strip()
    data = json.loads((ROOT / "docs/results/compare/SDREPendulum-v0/results.json").read_text())
    sac = next(r for r in data["rows"] if r["agent"] == "sac" and r["variant"] == "oracle")
    assert f"| Pendulum | oracle | sac | {sac['n_seeds']} | {sac['J_iqm']:.3f} |" in table
    # --write-readme rewrites only the block, atomically, and refuses a file without the markers
    copy = tmp_path / "README.md"
    copy.write_text(readme.replace(block, "\nstale\n"))
    compare.write_readme_table(ROOT / "docs" / "results" / "compare", copy)
    assert copy.read_text() == readme
    (tmp_path / "plain.md").write_text("no markers")
    with pytest.raises(ValueError, match="compare-table"):
        compare.write_readme_table(ROOT / "docs" / "results" / "compare", tmp_path / "plain.md")


@pytest.mark.parametrize(("env_id", "name"), [("SDREPendulum-v0", "sac-oracle"), ("SDREVanDerPol-v0", "sac-sdre-kf")])
def test_a_committed_model_reproduces_its_reported_cost(env_id: str, name: str) -> None:
    """A model shipped in docs/results/compare/<env-id>/models/, loaded with load_agent and stepped in the env
    its sidecar describes, gives the reported J again on the reported seeds: a change of the env, the
    estimators or the wrappers that moves a committed result fails here, until the comparison is rerun.
    (The script's verification reloads every shipped model the same way, to 1e-9 in the environment that
    trained it; two keep the suite short.) Here the tolerance is 1e-6: another numpy, numba or torch release
    may round the float32 policy or the compiled kernels differently in the last bit, which 30 closed-loop
    episodes carry to about 1e-9 in J (1.4e-9 seen for sac-oracle after such an update); a change of the
    dynamics, the noise or a filter moves J by orders of magnitude more."""
    import warnings

    from agents import evaluate
    from agents.baselines import load_agent
    from agents.variants import make_variant_env

    models = ROOT / "docs" / "results" / "compare" / env_id / "models"
    assert {p.stem for p in models.glob("*.json")} >= {f"{a}-{v}" for a in ("sac", "td3", "ppo")
                                                       for v in ("oracle", "sdre-kf")}
    from agents.baselines import torch_threads

    meta = json.loads((models / f"{name}.json").read_text())
    with torch_threads(1):  # as the comparison's jobs evaluated (float32 sums in their order)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = load_agent(models / f"{name}.zip")
        env = make_variant_env(meta["env_id"], meta["variant"], **meta["make_variant_env"])
        J = np.mean([-m.episode_return for m in evaluate(model, env, meta["episodes"], meta["eval_seed"])])
    assert J == pytest.approx(meta["J"], rel=1e-6)
