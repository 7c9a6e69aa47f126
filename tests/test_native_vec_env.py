"""agents.baselines.NativeVecEnv: a stable-baselines3 VecEnv over the native vector env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import RescaleAction

import sdre_gym  # noqa: F401
from agents import SDREAgent
from agents.variants import OracleObservation

sb3 = pytest.importorskip("stable_baselines3", reason="NativeVecEnv needs stable-baselines3 (extra 'rl')")
from stable_baselines3.common.env_checker import _check_box_obs, _check_unsupported_spaces  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecCheckNan, VecMonitor, VecNormalize  # noqa: E402

from agents.baselines import NativeVecEnv  # noqa: E402

ENV = "SDREPendulum-v0"
SHORT = {"max_episode_steps": 40, "initial_state_cov": 0.05}


def _pair(n: int, estimator: str | None, oracle: bool = False, **kw: object) -> tuple[NativeVecEnv, DummyVecEnv]:
    extra: dict[str, object] = {} if estimator is None else {"estimator": estimator}
    native = NativeVecEnv(gym.make_vec(ENV, num_envs=n, rng="per-env", **extra, **kw),
                          observation="state" if oracle else "obs")

    def single() -> gym.Env:
        env = gym.make(ENV, **extra, **kw)
        if oracle:
            env = OracleObservation(env)
        return RescaleAction(env, -1.0, 1.0)

    return native, DummyVecEnv([single for _ in range(n)])


@pytest.mark.parametrize(("estimator", "oracle"), [(None, False), ("sdre-kf", False), (None, True)])
def test_episodes_equal_single_envs(estimator: str | None, oracle: bool) -> None:
    """Copy i of a NativeVecEnv seeded s runs the episodes of a single env seeded s + i, bit for bit,
    through terminations (strong pushes) and truncations (the 100-step limit)."""
    n = 5
    native, dummy = _pair(n, estimator, oracle, max_episode_steps=100, initial_state_cov=0.05)
    native.seed(11)
    dummy.seed(11)
    assert np.array_equal(native.reset(), dummy.reset())
    rng = np.random.default_rng(3)
    ends = {"terminated": 0, "truncated": 0}
    for t in range(230):
        actions = rng.uniform(-0.2, 0.2, (n, 1))
        if 10 <= t < 80:  # full torque for a while: these copies fall
            actions[::2] = 1.0
        o1, r1, d1, i1 = native.step(actions)
        o2, r2, d2, i2 = dummy.step(actions)
        assert np.array_equal(o1, o2), t
        assert np.array_equal(r1, r2) and r1.dtype == r2.dtype == np.float32
        assert np.array_equal(d1, d2)
        for i in np.flatnonzero(d1):
            assert np.array_equal(i1[i]["terminal_observation"], i2[i]["terminal_observation"])
            assert i1[i]["TimeLimit.truncated"] == i2[i]["TimeLimit.truncated"]
            ends["truncated" if i1[i]["TimeLimit.truncated"] else "terminated"] += 1
    assert ends["terminated"] > 0 and ends["truncated"] > 0, ends


def test_sb3_conventions() -> None:
    native = NativeVecEnv(gym.make_vec(ENV, num_envs=4, estimator="sdre-kf", **SHORT))
    _check_unsupported_spaces(native, native.observation_space, native.action_space)  # type: ignore[arg-type]
    _check_box_obs(native.observation_space)
    assert native.render_mode is None and native.get_attr("render_mode") == [None] * 4
    assert native.action_space.shape == (1,) and np.all(native.action_space.high == 1.0)
    checked = VecCheckNan(native, raise_exception=True)
    checked.seed(0)
    obs = checked.reset()
    assert obs.shape == (4, 2) and len(native.reset_infos) == 4 and "state" in native.reset_infos[0]
    seen_end = False
    for _ in range(45):
        obs, rew, done, infos = checked.step(np.zeros((4, 1)))
        assert obs.shape == (4, 2) and rew.shape == (4,) and done.dtype == bool and len(infos) == 4
        for i in np.flatnonzero(done):
            seen_end = True
            assert infos[i]["terminal_observation"].shape == (2,)
            assert infos[i]["TimeLimit.truncated"] is True  # upright with zero torque: only the time limit
            # the returned observation is the new episode's first: the estimator's prior mean
            assert np.array_equal(obs[i], native.venv.unwrapped.prior_mean)
    assert seen_end
    # the seed applies at the next reset only, copy i gets seed + i
    native.seed(5)
    a = native.reset()
    native.seed(5)
    assert np.array_equal(a, native.reset())
    # options: an exact initial state for every copy
    native.set_options({"initial_state": [np.pi + 0.1, 0.0]})
    native.reset()
    assert np.allclose(native.reset_infos[0]["state"], [np.pi + 0.1, 0.0])
    # attributes are the vector env's, shared by every copy
    assert native.get_attr("num_envs", [0, 1]) == [4, 4]
    assert native.env_method("__repr__", indices=[0, 2]) == [repr(native.venv)] * 2
    with pytest.raises(ValueError, match="indices=None"):
        native.set_attr("foo", 1, indices=[0])
    assert native.env_is_wrapped(gym.Wrapper) == [False] * 4


def test_under_vec_normalize_and_monitor() -> None:
    venv = VecNormalize(VecMonitor(NativeVecEnv(gym.make_vec(ENV, num_envs=3, **SHORT))), gamma=0.98)
    venv.seed(0)
    obs = venv.reset()
    for _ in range(50):
        obs, rew, done, infos = venv.step(np.zeros((3, 1)))
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
    ended = [info for info in infos if "episode" in info]
    assert venv.obs_rms.count > 50
    assert all(info["episode"]["l"] == 40 for info in ended)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="sdre-gym vector env"):
        NativeVecEnv(gym.make_vec("Pendulum-v1", num_envs=2, vectorization_mode="sync"))
    with pytest.raises(ValueError, match="observation"):
        NativeVecEnv(gym.make_vec(ENV, num_envs=2), observation="truth")
    with pytest.raises(ValueError, match="rescale_action"):
        NativeVecEnv(gym.make_vec(ENV, num_envs=2), rescale_action=1)  # type: ignore[arg-type]


def test_sdre_for_env_accepts_vec_envs() -> None:
    """SDREAgent.for_env finds the model and the action bounds through NativeVecEnv and DummyVecEnv."""
    single = gym.make(ENV, estimator="sdre-kf", max_torque=15.0)
    ref = SDREAgent.for_env(single)
    native = NativeVecEnv(gym.make_vec(ENV, num_envs=2, estimator="sdre-kf", max_torque=15.0), rescale_action=False)
    dummy = DummyVecEnv([lambda: gym.make(ENV, estimator="sdre-kf", max_torque=15.0)])
    x = np.array([[np.pi + 0.6, -1.0], [np.pi - 0.2, 0.4]])
    for venv in (native, VecNormalize(native), dummy):
        agent = SDREAgent.for_env(venv)
        assert np.array_equal(agent.predict(x)[0], ref.predict(x)[0])
    assert np.max(np.abs(ref.predict(x)[0])) <= 15.0


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_learn_on_native(algo: str) -> None:
    cls = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[algo]
    kwargs = {"n_steps": 32, "batch_size": 32, "n_epochs": 1} if algo == "ppo" else {
        "learning_starts": 64, "batch_size": 32, "buffer_size": 1000}
    venv = NativeVecEnv(gym.make_vec(ENV, num_envs=4, estimator="sdre-kf", **SHORT))
    model = cls("MlpPolicy", venv, seed=0, device="cpu", policy_kwargs={"net_arch": [16, 16]}, **kwargs)
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    action, _ = model.predict(venv.reset(), deterministic=True)
    assert action.shape == (4, 1) and np.all(np.abs(action) <= 1.0)
