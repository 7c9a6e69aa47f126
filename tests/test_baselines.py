"""Learned baselines and observation variants: agents/variants.py and agents/baselines/."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import sdre_gym  # noqa: F401
from agents import SDREAgent, evaluate
from agents.baselines import (
    Job,
    default_hyperparams,
    fit_to_budget,
    load_agent,
    load_metadata,
    make_model,
    model_cache_path,
    run_job,
    train_agent,
)
from agents.baselines import training as training_mod
from agents.baselines.jobs import EpisodeRecorder
from agents.variants import OracleObservation, is_state_variant, make_variant_env, parse_variant, variants_for

sb3 = pytest.importorskip("stable_baselines3", reason="the learned baselines need stable-baselines3 (extra 'rl')")

ENV = "SDREPendulum-v0"
ALL_VARIANTS = ["raw", "stack-4", "sdre-kf", "ekf", "pf", "oracle"]
STATE_VARIANTS = ["sdre-kf", "ekf", "pf", "oracle"]


# ----------------------------------------------------------------------------- imports stay light
def test_agents_import_without_torch() -> None:
    code = (
        "import sys, agents, agents.baselines, agents.variants\n"
        "bad = [m for m in ('torch', 'stable_baselines3', 'sb3_contrib', 'ray') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------- variants
def test_parse_variant() -> None:
    assert parse_variant("raw") == ("raw", None)
    assert parse_variant("stack-7") == ("stack", 7)
    assert parse_variant("sdre-kf") == ("sdre-kf", None)
    for bad in ("stack-0", "stack", "kalman", "Oracle"):
        with pytest.raises(ValueError):
            parse_variant(bad)
    assert [is_state_variant(v) for v in ALL_VARIANTS] == [False, False, True, True, True, True]
    assert variants_for("sdre", ALL_VARIANTS) == STATE_VARIANTS
    assert variants_for("sac", ALL_VARIANTS) == ALL_VARIANTS
    with pytest.raises(ValueError):
        variants_for("sac", ["raw", "nope"])


@pytest.mark.parametrize("variant, dim", [("raw", 1), ("stack-3", 3), ("sdre-kf", 2), ("ekf", 2), ("pf", 2),
                                          ("oracle", 2)])
def test_variant_observations(variant: str, dim: int) -> None:
    env = make_variant_env(ENV, variant)
    assert env.observation_space.shape == (dim,)
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    obs, info = env.reset(seed=3)
    measurements = [info["measurement"].copy()]
    assert obs.shape == (dim,)
    for _ in range(5):
        obs, _, _, _, info = env.step(np.array([0.5]))
        measurements.append(info["measurement"].copy())
        # the physical action applied is the rescaled one: 0.5 of the +-50 N m box
        np.testing.assert_allclose(info["action"], [25.0])
    if variant == "raw":
        np.testing.assert_array_equal(obs, measurements[-1])
    elif variant == "stack-3":
        np.testing.assert_array_equal(obs, np.concatenate(measurements[-3:]))
    elif variant == "oracle":
        np.testing.assert_array_equal(obs, info["state"])
        assert "estimation_error" not in info
    else:
        np.testing.assert_allclose(info["estimation_error"], info["state"] - obs)
        assert info["estimate_cov"].shape == (2, 2)
    env.close()


def test_stack_is_filled_with_first_observation() -> None:
    env = make_variant_env(ENV, "stack-4")
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(obs, np.repeat(info["measurement"], 4))


def test_unscaled_env_keeps_physical_bounds() -> None:
    env = make_variant_env("SDREVanDerPol-v0", "oracle", rescale_action=False)
    np.testing.assert_array_equal(env.action_space.high, [20.0])
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5]))
    np.testing.assert_allclose(info["action"], [0.5])


def test_variant_kwargs_are_checked() -> None:
    with pytest.raises(ValueError, match="estimator variants only"):
        make_variant_env(ENV, "oracle", estimator_kwargs={"n_particles": 10})
    env = make_variant_env(ENV, "pf", include_covariance=True, estimator_kwargs={"n_particles": 50})
    assert env.observation_space.shape == (4,)


def test_oracle_needs_state_in_info() -> None:
    class NoState(gym.Wrapper):
        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            return obs, {}

    env = OracleObservation(NoState(gym.make(ENV)))
    with pytest.raises(KeyError, match="info"):
        env.reset(seed=0)


# ----------------------------------------------------------------------------- hyperparameters
def test_zoo_defaults() -> None:
    assert default_hyperparams("sac")["learning_rate"] == 1e-3
    td3 = default_hyperparams("td3")
    assert (td3["noise_type"], td3["noise_std"], td3["gamma"], td3["learning_starts"]) == ("normal", 0.1, 0.98, 10_000)
    ppo = default_hyperparams("ppo")
    got = (ppo["n_envs"], ppo["n_steps"], ppo["gae_lambda"], ppo["gamma"], ppo["use_sde"], ppo["sde_sample_freq"])
    assert got == (4, 1024, 0.95, 0.9, True, 4)
    default_hyperparams("ppo")["n_envs"] = 99
    assert default_hyperparams("ppo")["n_envs"] == 4  # a copy each time
    with pytest.raises(ValueError):
        default_hyperparams("dqn")


def test_fit_to_budget() -> None:
    td3 = fit_to_budget("td3", default_hyperparams("td3"), 20_000)
    assert td3["learning_starts"] == 10_000 and td3["buffer_size"] == 20_000
    assert fit_to_budget("td3", default_hyperparams("td3"), 300)["learning_starts"] == 150
    ppo = fit_to_budget("ppo", default_hyperparams("ppo"), 300)
    assert ppo["n_steps"] * ppo["n_envs"] <= 300 and (ppo["n_steps"] * ppo["n_envs"]) % ppo["batch_size"] == 0
    assert fit_to_budget("ppo", default_hyperparams("ppo"), 100_000)["n_steps"] == 1024


# ----------------------------------------------------------------------------- training
def _actor_params(model) -> np.ndarray:
    return np.concatenate([p.detach().cpu().numpy().ravel() for p in model.policy.parameters()])


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_sac_trains_on_every_variant(variant: str) -> None:
    result = train_agent("sac", ENV, variant, 200, seed=1, progress_bar=False, hyperparams={"batch_size": 64})
    model = result.model
    assert model.num_timesteps >= 200 and result.train_time > 0
    assert model.observation_space.shape == make_variant_env(ENV, variant).observation_space.shape
    fresh = make_model("sac", make_variant_env(ENV, variant), seed=1, hyperparams=result.hyperparams)
    assert not np.allclose(_actor_params(model), _actor_params(fresh)), "training did not update the policy"
    action, _ = model.predict(model.observation_space.sample(), deterministic=True)
    assert action.shape == (1,) and np.all(np.abs(action) <= 1.0)


@pytest.mark.parametrize("algo, variant", [("td3", "stack-4"), ("ppo", "raw"), ("ppo", "sdre-kf")])
def test_td3_ppo_train(algo: str, variant: str) -> None:
    hp = {"train_freq": 1, "gradient_steps": 1, "batch_size": 64} if algo == "td3" else None
    result = train_agent(algo, ENV, variant, 256, seed=0, progress_bar=False, hyperparams=hp)
    assert result.model.num_timesteps >= 256
    fresh = make_model(algo, make_variant_env(ENV, variant), seed=0, hyperparams=result.hyperparams)
    assert not np.allclose(_actor_params(result.model), _actor_params(fresh))


def test_progress_bar(capsys) -> None:
    train_agent("ppo", ENV, "oracle", 64, seed=0, progress_bar=True)
    assert "ppo/oracle/seed0" in capsys.readouterr().err


def test_training_is_seeded() -> None:
    a = train_agent("ppo", ENV, "oracle", 128, seed=5, progress_bar=False)
    b = train_agent("ppo", ENV, "oracle", 128, seed=5, progress_bar=False)
    c = train_agent("ppo", ENV, "oracle", 128, seed=6, progress_bar=False)
    np.testing.assert_array_equal(_actor_params(a.model), _actor_params(b.model))
    assert not np.array_equal(_actor_params(a.model), _actor_params(c.model))


@pytest.mark.parametrize("algo", ["sac", "td3", "ppo"])
def test_save_load_identical_actions(algo: str, tmp_path, monkeypatch) -> None:
    hp = {"train_freq": 1, "gradient_steps": 1} if algo == "td3" else None
    result = train_agent(algo, ENV, "sdre-kf", 200, seed=2, progress_bar=False, hyperparams=hp,
                         save_path=tmp_path / f"{algo}")
    assert result.path == tmp_path / f"{algo}.zip" and result.path.exists()
    meta = load_metadata(result.path)
    assert (meta["algo"], meta["variant"], meta["seed"], meta["total_timesteps"]) == (algo, "sdre-kf", 2, 200)
    monkeypatch.setattr(training_mod, "_pickle_warned", False)
    with pytest.warns(UserWarning, match="pickle"):
        loaded = load_agent(result.path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the warning is given once only
        load_agent(result.path)
    obs = np.random.default_rng(0).normal([np.pi, 0.0], 0.5, size=(64, 2))
    a1, _ = result.model.predict(obs, deterministic=True)
    a2, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    env = make_variant_env(ENV, "sdre-kf")
    m1 = evaluate(result.model, env, n_episodes=1, seed=11, max_steps=200)
    m2 = evaluate(loaded, env, n_episodes=1, seed=11, max_steps=200)
    assert m1[0].cost == m2[0].cost and m1[0].final_error == m2[0].final_error


def test_load_needs_algo_without_metadata(tmp_path) -> None:
    hp = fit_to_budget("ppo", {**default_hyperparams("ppo"), "n_envs": 1}, 64)
    model = make_model("ppo", make_variant_env(ENV, "oracle"), hyperparams=hp)
    model.save(tmp_path / "bare.zip")
    with pytest.raises(ValueError, match="algo"):
        load_agent(tmp_path / "bare.zip")
    assert type(load_agent(tmp_path / "bare.zip", algo="ppo")).__name__ == "PPO"


def test_recurrent_ppo_on_raw_measurement(tmp_path) -> None:
    pytest.importorskip("sb3_contrib", reason="RecurrentPPO needs sb3-contrib")
    result = train_agent("recurrent-ppo", ENV, "raw", 128, seed=0, progress_bar=False,
                         hyperparams={"n_envs": 1, "n_epochs": 1}, save_path=tmp_path / "rppo.zip")
    loaded = load_agent(result.path)
    env = make_variant_env(ENV, "raw")
    m1 = evaluate(result.model, env, n_episodes=1, seed=4, max_steps=100)
    m2 = evaluate(loaded, env, n_episodes=1, seed=4, max_steps=100)
    assert m1[0].cost == m2[0].cost and m1[0].length == 100


# ----------------------------------------------------------------------------- one evaluation for all
@pytest.mark.parametrize("variant", STATE_VARIANTS)
def test_sb3_evaluate_policy_accepts_sdre_agent(variant: str) -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(make_variant_env(ENV, variant, rescale_action=False))
    agent = SDREAgent.for_env(env)
    rewards, lengths = evaluate_policy(agent, env, n_eval_episodes=2, return_episode_rewards=True)
    assert lengths == [1000, 1000]
    # the SDRE agent holds the pendulum up: cost J about 4-5 from the paper's start (a failure costs > 100)
    assert all(-10.0 < r < -3.0 for r in rewards), rewards


def test_sb3_evaluate_policy_accepts_trained_model() -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    result = train_agent("ppo", ENV, "stack-4", 128, seed=0, progress_bar=False)
    env = Monitor(make_variant_env(ENV, "stack-4"))
    rewards, lengths = evaluate_policy(result.model, env, n_eval_episodes=1, return_episode_rewards=True)
    assert len(rewards) == 1 and np.isfinite(rewards[0]) and rewards[0] < 0 and 1 <= lengths[0] <= 1000


# ----------------------------------------------------------------------------- jobs
def test_job_validation() -> None:
    with pytest.raises(ValueError, match="state variant"):
        Job("sdre", "raw")
    with pytest.raises(ValueError, match="budget"):
        Job("sac", "oracle", budget=0)
    with pytest.raises(ValueError):
        Job("sac", "stack-x", budget=10)
    assert Job("SDRE", "oracle").name == "sdre/oracle"


def test_model_cache_path_keys(tmp_path) -> None:
    base = Job("sac", "pf", seed=3, budget=500, cache_dir=str(tmp_path))
    path = model_cache_path(base)
    assert path.parent == tmp_path / ENV and path.name.startswith("sac-pf-seed3-budget500-")
    assert model_cache_path(Job("sac", "pf", seed=3, budget=500, cache_dir=str(tmp_path))) == path
    # the key holds the library version and a digest of the env and estimator sources
    from agents.baselines.jobs import cache_key, code_digest

    key = cache_key(base)
    assert key["code"] == code_digest() and len(key["code"]) == 16 and key["version"]
    for changed in ({"train_kwargs": {"reward_scale": 10.0}}, {"variant_kwargs": {"action_repeat": 5}},
                    {"seed": 4}, {"budget": 501}):
        assert model_cache_path(Job(**{**dict(agent="sac", variant="pf", seed=3, budget=500,
                                              cache_dir=str(tmp_path)), **changed})) != path
    tuned = Job("sac", "pf", seed=3, budget=500, cache_dir=str(tmp_path), hyperparams={"learning_rate": 3e-4})
    assert model_cache_path(tuned) != model_cache_path(base)
    assert model_cache_path(Job("sdre", "pf", cache_dir=str(tmp_path))) is None
    assert model_cache_path(Job("sac", "pf", budget=500)) is None


def test_run_job_caches_and_reloads(tmp_path) -> None:
    job = Job("ppo", "oracle", seed=0, budget=128, n_episodes=2, eval_seed=7, cache_dir=str(tmp_path))
    first = run_job(job)
    assert not first["cached"] and first["train_time"] > 0
    assert model_cache_path(job).exists()
    second = run_job(job)
    assert second["cached"] and second["train_time"] == pytest.approx(first["train_time"])
    assert [e["cost"] for e in second["episodes"]] == [e["cost"] for e in first["episodes"]]
    assert [e["seed"] for e in first["episodes"]] == [7, 8]


def test_run_job_model_based_and_recorder() -> None:
    res = run_job(Job("sdre", "sdre-kf", n_episodes=3, eval_seed=100, n_trajectories=2))
    direct = evaluate(SDREAgent.for_env(make_variant_env(ENV, "sdre-kf", rescale_action=False)),
                      make_variant_env(ENV, "sdre-kf", rescale_action=False), n_episodes=3, seed=100)
    assert [e["cost"] for e in res["episodes"]] == [m.cost for m in direct]
    assert res["train_time"] == 0.0 and res["diagnostics"]["fallback_steps"] == 0
    assert len(res["trajectories"]) == 2
    tr = res["trajectories"][0]
    assert len(tr["state"]) == 1001 and len(tr["action"]) == 1000 and len(tr["obs"]) == 1001
    assert res["step_time"] > 0


def test_episode_recorder_keeps_first_episodes() -> None:
    env = EpisodeRecorder(make_variant_env(ENV, "oracle", rescale_action=False), n_keep=1)
    evaluate(SDREAgent.for_env(env), env, n_episodes=2, seed=0, max_steps=10)
    assert len(env.trajectories) == 1 and env.trajectories[0]["seed"] == 0
    np.testing.assert_array_equal(env.trajectories[0]["obs"], env.trajectories[0]["state"])


# ----------------------------------------------------------------------------- task settings
def test_action_repeat_sums_rewards_and_stops_at_the_end() -> None:
    from agents.variants import ActionRepeat

    plain = gym.make(ENV, max_episode_steps=12)
    rep = ActionRepeat(gym.make(ENV, max_episode_steps=12), 5)
    plain.reset(seed=4)
    rep.reset(seed=4)
    a = np.array([3.0])
    rewards = [plain.step(a)[1] for _ in range(12)]
    r1 = rep.step(a)
    r2 = rep.step(a)
    r3 = rep.step(a)  # only 2 env steps left: the truncation ends the repeat
    assert r1[1] == pytest.approx(sum(rewards[:5]), rel=1e-12) and r2[1] == pytest.approx(sum(rewards[5:10]))
    assert r3[4]["repeat_steps"] == 2 and r3[3] and r3[1] == pytest.approx(sum(rewards[10:]))
    np.testing.assert_array_equal(r3[4]["state"], plain.unwrapped.state)
    with pytest.raises(ValueError, match="action_repeat"):
        ActionRepeat(plain, 0)


def test_task_keywords_of_make_variant_env() -> None:
    from agents.baselines.tasks import TASKS, discount, task_settings

    env = make_variant_env(ENV, "oracle", rescale_action=False, max_action=15.0, action_repeat=5, reward_scale=10.0)
    assert np.all(env.action_space.high == 15.0)
    ref = make_variant_env(ENV, "oracle", rescale_action=False, max_action=15.0)
    env.reset(seed=1)
    ref.reset(seed=1)
    r = env.step(np.array([20.0]))[1]
    assert r == pytest.approx(10.0 * sum(ref.step(np.array([20.0]))[1] for _ in range(5)), rel=1e-12)
    assert make_variant_env("SDREVanDerPol-v0", "raw", max_action=8.0).unwrapped.model.action_high[0] == 8.0
    bads = ({"max_action": -1.0}, {"action_repeat": 0}, {"reward_scale": 0.0}, {"max_action": 1.0, "max_torque": 2.0})
    for bad in bads:
        with pytest.raises(ValueError):
            make_variant_env(ENV, "raw", **bad)
    with pytest.raises(ValueError, match="max_action"):
        make_variant_env("Pendulum-v1", "raw", max_action=1.0)
    ts = task_settings(ENV)
    assert ts.gamma == pytest.approx(np.exp(-ts.dt * ts.action_repeat / ts.tau)) and discount(0.05, 2.5) < 1
    for env_id, t in TASKS.items():
        assert gym.make(env_id).unwrapped.dt == t.dt
    # the bound sits above what SDRE needs from the default start: its closed loop is unchanged
    wide = make_variant_env(ENV, "oracle", rescale_action=False, action_repeat=5)
    narrow = make_variant_env(ENV, "oracle", rescale_action=False, **ts.eval_kwargs())
    j = [evaluate(SDREAgent.for_env(e), e, n_episodes=1, seed=1000)[0].episode_return for e in (wide, narrow)]
    assert j[0] == j[1]


def test_task_hyperparams_from_the_shipped_yaml(tmp_path) -> None:
    from agents.baselines.hyperparams import load_zoo_hyperparams, task_hyperparams, zoo_file

    for algo in ("sac", "td3", "ppo"):
        hp = task_hyperparams(algo, ENV)
        assert "env_wrapper" not in hp and hp["gamma"] < 1
        assert zoo_file(algo).exists()
    bad = tmp_path / "td3.yml"
    bad.write_text("SDREPendulum-v0: [1, 2]\n")
    with pytest.raises(ValueError, match="no mapping entry"):
        load_zoo_hyperparams("td3", ENV, bad)
