"""Native vector envs: exact per-env equivalence, shared-RNG distribution, autoreset, info, errors."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest

import sdre_gym  # noqa: F401
from sdre_gym.envs import SDREEnv
from sdre_gym.envs.vector import SDREVectorEnv
from sdre_gym.models import VanDerPolModel

ENV_IDS = ["SDREPendulum-v0", "SDREVanDerPol-v0"]
#: the single env's info keys, plus the two flags
INFO_KEYS = {"state", "action", "measurement", "t", "termination_reason", "left_safe_region", "non_finite_state",
             "params"}
ALL_KEYS = INFO_KEYS | {f"_{k}" for k in INFO_KEYS}


def single_rollout(env_id, seed, actions, max_steps, **kwargs):
    """The single env driven like one copy of a vector env (next-step autoreset)."""
    env = gym.make(env_id, max_episode_steps=max_steps, **kwargs)
    obs, info = env.reset(seed=seed)
    O, R, TE, TR, X, Tm = [obs], [], [], [], [info["state"]], [info["t"]]
    A, REASON = [info["action"]], [info["termination_reason"]]
    done = False
    for a in actions:
        if done:
            obs, info = env.reset()
            r, te, tr = 0.0, False, False
        else:
            obs, r, te, tr, info = env.step(a)
        done = te or tr
        O.append(obs)
        R.append(r)
        TE.append(te)
        TR.append(tr)
        X.append(info["state"])
        Tm.append(info["t"])
        A.append(info["action"])
        REASON.append(info["termination_reason"])
    return (np.array(O), np.array(R), np.array(TE), np.array(TR), np.array(X), np.array(Tm), np.array(A),
            REASON)


def run_vector(venv, seed, actions):
    """Observations, rewards, flags and info entries of a vector env over ``actions``."""
    obs, info = venv.reset(seed=seed)
    N = venv.num_envs
    out = {"obs": [obs], "reward": [np.zeros(N)], "te": [np.zeros(N, bool)], "tr": [np.zeros(N, bool)],
           "state": [info["state"]], "action": [info["action"]], "reason": [info["termination_reason"]]}
    for a in actions:
        obs, r, te, tr, info = venv.step(a)
        for key, val in (("obs", obs), ("reward", r), ("te", te), ("tr", tr), ("state", info["state"]),
                         ("action", info["action"]), ("reason", info["termination_reason"])):
            out[key].append(val)
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_per_env_rng_matches_single_env_bit_for_bit(env_id):
    N, T, horizon = 4, 450, 200
    rng = np.random.default_rng(0)
    scale = 1.0 if "Pendulum" in env_id else 6.0  # large enough for Van der Pol to leave the safe region
    actions = scale * rng.uniform(-3, 3, (T, N, 1))
    venv = gym.make_vec(env_id, num_envs=N, rng="per-env", max_episode_steps=horizon)
    assert isinstance(venv.unwrapped, SDREVectorEnv)
    obs, info = venv.reset(seed=11)
    O, R, TE, TR, X, Tm = [obs], [], [], [], [info["state"]], [info["t"]]
    for a in actions:
        obs, r, te, tr, info = venv.step(a)
        assert set(info) == ALL_KEYS
        for key in INFO_KEYS:  # gymnasium's vector info convention: every key has a boolean mask
            mask = info[f"_{key}"]
            assert mask.dtype == bool and mask.shape == (N,) and mask.all()
        np.testing.assert_array_equal(info["left_safe_region"], te)  # no non-finite state here
        assert not info["non_finite_state"].any()
        np.testing.assert_array_equal(info["termination_reason"] == "left_safe_region", te)
        np.testing.assert_array_equal(info["measurement"], obs)
        assert info["measurement"] is not obs
        O.append(obs)
        R.append(r)
        TE.append(te)
        TR.append(tr)
        X.append(info["state"])
        Tm.append(info["t"])
    O, R, TE, TR, X, Tm = map(np.array, (O, R, TE, TR, X, Tm))
    assert TR.any()  # the horizon was reached and autoreset exercised
    for i in range(N):
        o, r, te, tr, x, tm, _, _ = single_rollout(env_id, 11 + i, actions[:, i], horizon)
        np.testing.assert_array_equal(O[:, i], o)
        np.testing.assert_array_equal(R[:, i], r)
        np.testing.assert_array_equal(TE[:, i], te)
        np.testing.assert_array_equal(TR[:, i], tr)
        np.testing.assert_array_equal(X[:, i], x)
        np.testing.assert_allclose(Tm[:, i], tm, rtol=1e-12, atol=1e-12)  # steps * dt vs a running sum
    if "VanDerPol" in env_id:
        assert TE.any()  # termination and its autoreset were exercised too


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("integrator", ["rk4", "euler-maruyama"])
def test_per_env_copies_equal_the_single_env_with_correlated_noise(env_id, integrator):
    """Correlated process noise, a randomised initial state, both integrators: copy i is the single
    env reset with seed + i, bit for bit, applied actions and termination reasons included."""
    kwargs = dict(process_cov=[[0.02, 0.01], [0.01, 0.03]], initial_state_cov=[[0.04, 0.01], [0.01, 0.02]],
                  integrator=integrator)
    N, T, horizon = 3, 120, 50
    actions = np.random.default_rng(5).uniform(-60, 60, (T, N, 1))  # beyond the bounds: clipped
    venv = gym.make_vec(env_id, num_envs=N, rng="per-env", max_episode_steps=horizon, **kwargs)
    out = run_vector(venv, 3, actions)
    for i in range(N):
        o, r, te, tr, x, _, a, reason = single_rollout(env_id, 3 + i, actions[:, i], horizon, **kwargs)
        np.testing.assert_array_equal(out["obs"][:, i], o)
        np.testing.assert_array_equal(out["reward"][1:, i], r)
        np.testing.assert_array_equal(out["te"][1:, i], te)
        np.testing.assert_array_equal(out["tr"][1:, i], tr)
        np.testing.assert_array_equal(out["state"][:, i], x)
        np.testing.assert_array_equal(out["action"][:, i], a)
        assert list(out["reason"][:, i]) == reason


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_shared_rng_matches_single_env_in_distribution(env_id):
    N, T = 4000, 100
    venv = gym.make_vec(env_id, num_envs=N, initial_state_cov=0.01)
    venv.reset(seed=0)
    zeros = np.zeros((N, 1))
    for _ in range(T):
        _, _, _, _, info = venv.step(zeros)
    shared = info["state"]
    exact = gym.make_vec(env_id, num_envs=N, rng="per-env", initial_state_cov=0.01)
    exact.reset(seed=10**6)
    for _ in range(T):
        _, _, _, _, info = exact.step(zeros)
    ref = info["state"]
    # two-sample checks on mean and variance per state, at ~5 standard errors
    se_mean = np.sqrt(shared.var(0) / N + ref.var(0) / N)
    assert np.all(np.abs(shared.mean(0) - ref.mean(0)) < 5 * se_mean)
    ratio = shared.var(0) / ref.var(0)
    assert np.all(np.abs(ratio - 1) < 5 * np.sqrt(4.0 / N))
    # and the same seed is reproducible bit for bit
    again = gym.make_vec(env_id, num_envs=N, initial_state_cov=0.01)
    again.reset(seed=0)
    for _ in range(T):
        _, _, _, _, info2 = again.step(zeros)
    np.testing.assert_array_equal(info2["state"], shared)


def test_autoreset_follows_next_step_convention():
    venv = gym.make_vec("SDREPendulum-v0", num_envs=3, max_episode_steps=5)
    obs, _ = venv.reset(seed=0)
    a = np.zeros((3, 1))
    for _ in range(4):
        _, _, _, tr, _ = venv.step(a)
        assert not tr.any()
    _, _, _, tr, _ = venv.step(a)
    assert tr.all()
    obs, r, te, tr, info = venv.step(np.full((3, 1), 7.0))  # ignored: this step resets
    np.testing.assert_array_equal(r, 0.0)
    assert not te.any() and not tr.any()
    np.testing.assert_array_equal(info["state"], np.tile(venv.unwrapped.initial_state, (3, 1)))
    np.testing.assert_array_equal(info["action"], 0.0)
    np.testing.assert_array_equal(info["t"], 0.0)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_overflow_ends_the_copy_cleanly(env_id):
    """An absurd dt overflows every copy: terminated with "non_finite_state", finite observations and
    rewards, each copy equal to the single env's, and the next step resets them."""
    N = 3
    venv = gym.make_vec(env_id, num_envs=N, rng="per-env", dt=1e103)
    venv.reset(seed=0)
    obs, r, te, tr, info = venv.step(np.ones((N, 1)))
    assert te.all() and not tr.any()
    assert info["non_finite_state"].all() and not info["left_safe_region"].any()
    assert list(info["termination_reason"]) == ["non_finite_state"] * N
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(r))
    assert venv.observation_space.contains(obs)
    for i in range(N):
        env = gym.make(env_id, dt=1e103)
        env.reset(seed=i)
        o1, r1, te1, _, info1 = env.step(np.ones(1))
        np.testing.assert_array_equal(obs[i], o1)
        assert r[i] == r1 and te1
        np.testing.assert_array_equal(info["state"][i], info1["state"])
    obs, r, te, tr, info = venv.step(np.ones((N, 1)))  # the autoreset step
    assert not te.any() and np.all(r == 0.0)
    np.testing.assert_array_equal(info["state"], np.tile(venv.unwrapped.initial_state, (N, 1)))


def test_spaces_and_shapes():
    venv = gym.make_vec("SDREVanDerPol-v0", num_envs=8)
    obs, info = venv.reset(seed=1)
    assert obs.shape == (8, 1) and venv.observation_space.contains(obs)
    assert venv.action_space.shape == (8, 1)
    obs, r, te, tr, info = venv.step(venv.action_space.sample())
    assert obs.shape == (8, 1) and r.shape == (8,) and info["state"].shape == (8, 2)
    assert info["action"].shape == (8, 1) and info["measurement"].shape == (8, 1) and info["t"].shape == (8,)
    obs, *_ = venv.step(np.zeros(8))  # (N,) accepted when m == 1
    assert np.all(np.isfinite(obs))
    single = gym.make("SDREVanDerPol-v0").unwrapped
    assert venv.unwrapped.single_observation_space == single.observation_space
    assert venv.unwrapped.single_action_space == single.action_space


def test_reset_info_and_options():
    venv = gym.make_vec("SDREPendulum-v0", num_envs=2)
    obs, info = venv.reset(seed=0, options={"initial_state": [[3.0, 0.1], [3.5, -0.2]]})
    np.testing.assert_array_equal(info["state"], [[3.0, 0.1], [3.5, -0.2]])
    assert set(info) == ALL_KEYS
    np.testing.assert_array_equal(info["action"], 0.0)
    np.testing.assert_array_equal(info["t"], 0.0)
    assert list(info["termination_reason"]) == [None, None]
    np.testing.assert_array_equal(info["measurement"], obs)
    obs, info = venv.reset(options={"initial_state": [3.0, 0.1]})  # broadcast to every copy
    np.testing.assert_array_equal(info["state"], [[3.0, 0.1], [3.0, 0.1]])
    with pytest.raises(ValueError, match="initial_state must lie inside"):
        venv.reset(options={"initial_state": [100.0, 0.0]})
    with pytest.raises(ValueError, match="unknown reset options"):
        venv.reset(options={"x0": 1})
    base = venv.unwrapped
    x = base.state
    x[:] = 0.0  # a copy: the env is untouched
    assert base.state[0, 0] == 3.0
    base.state = np.full((2, 2), 3.2)
    np.testing.assert_array_equal(base.state, 3.2)
    with pytest.raises(ValueError, match="state must have shape"):
        base.state = np.zeros(2)


def test_kwargs_reach_the_model_and_bad_input_is_named():
    venv = gym.make_vec("SDREPendulum-v0", num_envs=2, m=0.9, dt=0.02)
    assert venv.unwrapped.model.m == 0.9 and venv.unwrapped.dt == 0.02
    with pytest.raises(ValueError, match="dt must be"):
        gym.make_vec("SDREPendulum-v0", num_envs=2, dt=-1.0)
    with pytest.raises(ValueError, match="num_envs"):
        gym.make_vec("SDREPendulum-v0", num_envs=0)
    with pytest.raises(ValueError, match="m and l"):
        gym.make_vec("SDREPendulum-v0", num_envs=2, m=1e-300, l=1e-300)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 1\)"):
        venv.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="finite"):
        venv.step(np.array([[np.nan], [0.0]]))
    with pytest.raises(ValueError, match="rng"):
        gym.make_vec("SDREPendulum-v0", num_envs=2, rng="global")


@pytest.mark.parametrize("bad", ["a", float("nan"), float("inf"), None, 1.5, 0, True, 1e300])
def test_integer_arguments_are_validated(bad):
    with pytest.raises(ValueError, match="num_envs must be an integer"):
        SDREVectorEnv(bad, model=VanDerPolModel())
    with pytest.raises(ValueError, match="max_episode_steps must be an integer"):
        SDREVectorEnv(2, max_episode_steps=bad, model=VanDerPolModel())
    with pytest.raises(ValueError, match="substeps must be an integer"):
        gym.make_vec("SDREVanDerPol-v0", num_envs=2, substeps=bad)


def test_actions_and_seeds():
    venv = gym.make_vec("SDREVanDerPol-v0", num_envs=2, rng="per-env")
    venv.reset(seed=np.int64(4))
    ref = gym.make_vec("SDREVanDerPol-v0", num_envs=2, rng="per-env")
    ref.reset(seed=[4, 5])
    a = np.array([[0.5], [-0.5]])
    np.testing.assert_array_equal(venv.step(a)[0], ref.step(a)[0])
    for bad in (np.array([[1j], [0.0]]), [[1 + 1j], [0]]):
        with pytest.raises(ValueError, match="real array"):
            venv.step(bad)
    np.testing.assert_array_equal(venv.step(a)[0], ref.step(a)[0])  # the refusals consumed nothing
    shared = gym.make_vec("SDREVanDerPol-v0", num_envs=2)
    o1, _ = shared.reset(seed=np.uint16(9))
    o2, _ = shared.reset(seed=9)
    np.testing.assert_array_equal(o1, o2)
    with pytest.raises(ValueError, match="seed"):
        shared.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed=[1, 2, 3])


def test_vector_env_over_any_model():
    """The generic vector env over a ready model (its single env class is SDREEnv)."""
    model = VanDerPolModel(mu=0.4)
    venv = SDREVectorEnv(2, model=model, initial_state=(0.5, 0.0), rng="per-env", max_episode_steps=50)
    assert venv.single_env_cls is SDREEnv and venv.model is model
    out = run_vector(venv, 1, np.zeros((30, 2, 1)))
    env = SDREEnv(model, initial_state=(0.5, 0.0))
    obs, _ = env.reset(seed=2)
    np.testing.assert_array_equal(out["obs"][0, 1], obs)
    for t in range(30):
        obs, *_ = env.step(np.zeros(1))
        np.testing.assert_array_equal(out["obs"][t + 1, 1], obs)
    with pytest.raises(ValueError, match="render_mode"):
        SDREVectorEnv(2, model=model, render_mode="rgb_array")


@pytest.mark.parametrize("clone", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e))], ids=["deepcopy", "pickle"])
def test_a_copy_continues_bit_for_bit(clone):
    for rng in ("shared", "per-env"):
        venv = gym.make_vec("SDREPendulum-v0", num_envs=3, rng=rng, initial_state_cov=0.01).unwrapped
        venv.reset(seed=2)
        a = np.full((3, 1), 0.4)
        for _ in range(5):
            venv.step(a)
        twin = clone(venv)
        for _ in range(20):
            o1, r1, *_ = venv.step(a)
            o2, r2, *_ = twin.step(a)
            np.testing.assert_array_equal(o1, o2)
            np.testing.assert_array_equal(r1, r2)


def test_make_vec_with_an_estimator_wraps_the_vector_env():
    from sdre_gym.vector_wrappers import EstimatedVectorObservation

    venv = gym.make_vec("SDREPendulum-v0", num_envs=2, estimator="sdre-kf")
    assert isinstance(venv, EstimatedVectorObservation) and isinstance(venv.unwrapped, SDREVectorEnv)
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (2, 2)
    with pytest.raises(ValueError, match="need an estimator"):
        gym.make_vec("SDREPendulum-v0", num_envs=2, estimator_kwargs={"max_step": 0.1})
    with pytest.raises(ValueError, match="include_covariance must be True or False"):
        gym.make_vec("SDREPendulum-v0", num_envs=2, estimator="sdre-kf", include_covariance="no")
