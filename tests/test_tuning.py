"""scripts/tune_baselines.py: a resumable Optuna study, zoo YAML that rl_zoo3 trains from."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
optuna = pytest.importorskip("optuna", reason="tuning needs optuna")

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("tune_baselines", ROOT / "scripts" / "tune_baselines.py")
tune = importlib.util.module_from_spec(spec)
sys.modules["tune_baselines"] = tune
spec.loader.exec_module(tune)  # type: ignore[union-attr]


def _args(tmp_path: Path, *extra: str) -> list[str]:
    return ["--envs", "SDREPendulum-v0", "--algos", "td3", "--trial-budget", "120", "--final-budget", "400",
            "--eval-episodes", "1", "--n-evaluations", "2", "--storage", f"sqlite:///{tmp_path / 'o.db'}",
            "--log", str(tmp_path / "trials.jsonl"), "--hyperparams-dir", str(tmp_path / "hp"), *extra]


def test_study_resumes_and_ships_yaml(tmp_path: Path) -> None:
    assert tune.main(_args(tmp_path, "--n-trials", "2")) == 0
    log = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert [e["trial"] for e in log] == [0, 1] and all(e["curve"] for e in log)
    # a rerun with the same --n-trials finds both finished in the SQLite study: no new trial
    assert tune.main(_args(tmp_path, "--n-trials", "2")) == 0
    assert len((tmp_path / "trials.jsonl").read_text().splitlines()) == 2
    # one more trial continues the study
    assert tune.main(_args(tmp_path, "--n-trials", "3")) == 0
    study = optuna.load_study(study_name="td3-SDREPendulum-v0-oracle", storage=f"sqlite:///{tmp_path / 'o.db'}")
    assert len(study.trials) == 3
    # each run (a resumption) draws new points: no trial repeats another's parameters
    params = [json.dumps(t.params, sort_keys=True) for t in study.trials]
    assert len(set(params)) == 3
    from agents.baselines.hyperparams import load_zoo_hyperparams

    hp = load_zoo_hyperparams("td3", "SDREPendulum-v0", tmp_path / "hp" / "td3.yml")
    best = min((t for t in study.trials if t.value is not None), key=lambda t: t.value)
    assert hp["learning_rate"] == pytest.approx(best.params["learning_rate"])
    assert hp["n_timesteps"] == 400 and "tuned" in (tmp_path / "hp" / "td3.yml").read_text()
    assert "Total compute" in (tmp_path / "tuning.md").read_text()
    # the best settings carried over to the other system, marked as not tuned there
    assert tune.main(_args(tmp_path, "--transfer", "SDREPendulum-v0", "SDREVanDerPol-v0")) == 0
    text = (tmp_path / "hp" / "td3.yml").read_text()
    assert "# SDREVanDerPol-v0: transferred from the tuning on SDREPendulum-v0" in text
    vdp = load_zoo_hyperparams("td3", "SDREVanDerPol-v0", tmp_path / "hp" / "td3.yml")
    assert vdp["learning_rate"] == pytest.approx(best.params["learning_rate"])
    assert "max_action: 8.0" in text and "# SDREPendulum-v0: tuned" in text


def test_a_trial_left_running_by_a_stopped_run_is_failed_on_resume(tmp_path: Path) -> None:
    """A run stopped mid-trial leaves that trial RUNNING in the SQLite study; the next run fails it and
    runs the trials still owed, so --n-trials counts only trials that really finished."""
    storage = f"sqlite:///{tmp_path / 'o.db'}"
    study = optuna.create_study(study_name="td3-SDREPendulum-v0-oracle", storage=storage, direction="minimize")
    study.ask()  # what a killed run leaves behind
    assert tune.main(_args(tmp_path, "--n-trials", "1", "--no-yaml")) == 0
    states = [t.state for t in optuna.load_study(study_name=study.study_name, storage=storage).trials]
    assert states[0] == optuna.trial.TrialState.FAIL and len(states) == 2 and states[1].is_finished()


def test_bad_input_exits_2(tmp_path: Path) -> None:
    for bad in (["--n-trials", "0"], ["--trial-budget", "-5"], ["--algos", "dqn"], ["--seed", "-1"]):
        with pytest.raises(SystemExit) as exc:
            tune.main(_args(tmp_path, *bad))
        assert exc.value.code == 2


def test_rl_zoo3_trains_from_the_shipped_yaml(tmp_path: Path) -> None:
    pytest.importorskip("rl_zoo3")
    conf = ROOT / "agents" / "baselines" / "hyperparams" / "td3.yml"
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", "td3", "--env", "SDREPendulum-v0", "--gym-packages",
           "sdre_gym", "-conf", str(conf), "-n", "150", "--eval-freq", "-1", "-f", str(tmp_path / "logs"),
           "--seed", "0", "--hyperparams", "learning_starts:50", "buffer_size:1000"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**__import__("os").environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert list((tmp_path / "logs" / "td3").glob("SDREPendulum-v0_1/SDREPendulum-v0.zip"))
