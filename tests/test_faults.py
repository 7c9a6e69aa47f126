"""Model mismatch, randomised parameters and faults (sdre_gym.envs.faults), in the single and the vector env."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest

import sdre_gym  # noqa: F401 - registers the envs
from agents.sdre import SDREAgent
from sdre_gym.estimators import make_estimator
from sdre_gym.models import PendulumModel, VanDerPolModel
from sdre_gym.wrappers import EstimatedObservation

ENV_IDS = ("SDREPendulum-v0", "SDREVanDerPol-v0")
FILTERS = ("sdre-kf", "ekf", "dekf", "ukf", "pf")


def rollout(env, T, seed, action=0.0):
    obs, info = env.reset(seed=seed)
    out = [(obs.copy(), info["state"].copy())]
    for _ in range(T):
        obs, r, te, tr, info = env.step(np.array([action]))
        out.append((obs.copy(), info["state"].copy()))
        if te:
            break
    return out


# ------------------------------------------------------------------------- nominal model
def test_truth_and_nominal_are_separate_and_used_where_stated() -> None:
    env = gym.make("SDREPendulum-v0", m=0.7, nominal={"m": 0.5}, estimator="ekf")
    base = env.unwrapped
    assert base.model.m == 0.7 and base.nominal_model.m == 0.5
    assert base.nominal_model.l == base.model.l == 1.5  # the other keywords are the truth's
    assert env.get_wrapper_attr("estimator").model is base.nominal_model
    assert SDREAgent.for_env(env).model is base.nominal_model
    # the truth is simulated: the same seed gives the trajectory of a plain m = 0.7 env
    plain = gym.make("SDREPendulum-v0", m=0.7)
    a = rollout(base, 200, 3)
    b = rollout(plain.unwrapped, 200, 3)
    for (oa, xa), (ob, xb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(xa, xb)
        np.testing.assert_array_equal(oa, ob)
    # without nominal, the nominal model is the truth
    env = gym.make("SDREPendulum-v0", m=0.7)
    assert env.unwrapped.nominal_model is env.unwrapped.model


def test_nominal_as_model_with_wrapper_and_vector_env() -> None:
    nominal = PendulumModel(m=0.4, l=1.2)
    env = gym.make("SDREPendulum-v0", nominal=nominal, estimator="sdre-kf")
    assert env.get_wrapper_attr("estimator").model is nominal
    # EstimatedObservation(model=...) overrides the env's nominal model
    other = PendulumModel(m=0.6)
    wrapped = EstimatedObservation(gym.make("SDREPendulum-v0", nominal=nominal), "ukf", model=other)
    assert wrapped.estimator.model is other
    venv = gym.make_vec("SDREPendulum-v0", num_envs=3, m=0.7, nominal={"m": 0.5}, estimator="ekf")
    assert venv.unwrapped.model.m == 0.7 and venv.unwrapped.nominal_model.m == 0.5
    assert venv.estimator.model.m == 0.5
    assert SDREAgent.for_env(venv).model.m == 0.5


def test_model_mismatch_degrades_control_as_reported() -> None:
    """The issue's reproducer: SDRE on an SDRE-KF estimate with a mass of 0.5 on a truth of 0.7 runs
    finite, and its cost exceeds the matched case's on the same seeds."""
    def cost(**kw):
        env = gym.make("SDREPendulum-v0", estimator="sdre-kf", **kw)
        agent = SDREAgent.for_env(env)
        total = 0.0
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            for _ in range(1000):
                obs, r, te, tr, info = env.step(agent.predict(obs)[0])
                assert np.all(np.isfinite(obs))
                total -= r
                if te:
                    break
        return total / 3

    matched, mismatched = cost(m=0.7), cost(m=0.7, nominal={"m": 0.5})
    assert mismatched > matched


@pytest.mark.parametrize("bad, match", [
    ({"nominal": {"mass": 0.5}}, "nominal"),
    ({"nominal": {"m": -1.0}}, "nominal"),
    ({"nominal": VanDerPolModel(dt=0.02)}, "nominal"),
    ({"nominal": 3}, "nominal"),
    ({"param_dist": {"mass": ("uniform", 0.4, 0.6)}}, "param_dist"),
    ({"param_dist": {"m": ("beta", 0.4, 0.6)}}, "param_dist"),
    ({"param_dist": {"m": ("uniform", 0.6, 0.4)}}, "param_dist"),
    ({"param_dist": {"m": ("normal", 0.5, -0.1)}}, "param_dist"),
    ({"param_dist": {"m": ("loguniform", 0.0, 1.0)}}, "param_dist"),
    ({"param_dist": ["m"]}, "param_dist"),
    ({"dropout": 1.5}, "dropout"),
    ({"dropout": -0.1}, "dropout"),
    ({"dropout": float("nan")}, "dropout"),
    ({"delay": -1}, "delay"),
    ({"delay": 1.5}, "delay"),
    ({"delay": True}, "delay"),
    ({"outliers": (0.1,)}, "outliers"),
    ({"outliers": (1.1, 10.0)}, "outliers"),
    ({"outliers": (0.1, 0.5)}, "outliers"),
    ({"input_disturbance": ("ramp", 1.0)}, "input_disturbance"),
    ({"input_disturbance": ("step", -1.0, 1.0)}, "input_disturbance"),
    ({"input_disturbance": [1.0, 2.0]}, "input_disturbance"),
    ({"input_disturbance": float("inf")}, "input_disturbance"),
    ({"input_disturbance": "x"}, "input_disturbance"),
    ({"process_noise_scale": -1.0}, "process_noise_scale"),
    ({"meas_noise_scale": float("inf")}, "meas_noise_scale"),
    ({"missing_fill": "zero"}, "missing_fill"),
])
def test_bad_fault_keywords_name_themselves(bad, match) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make("SDREPendulum-v0", **bad)
    with pytest.raises(ValueError, match=match):
        gym.make_vec("SDREPendulum-v0", num_envs=2, **bad)


def test_bad_reset_params() -> None:
    env = gym.make("SDREPendulum-v0").unwrapped
    with pytest.raises(ValueError, match="params"):
        env.reset(options={"params": {"mass": 0.6}})
    with pytest.raises(ValueError, match="params"):
        env.reset(options={"params": {"m": float("nan")}})
    with pytest.raises(ValueError, match="invalid model"):
        env.reset(options={"params": {"m": -0.6}})


# ------------------------------------------------------------------------- parameter draws
def test_param_dist_draws_per_episode_reproducibly() -> None:
    dist = {"m": ("uniform", 0.4, 0.6), "k": ("normal", 0.5, 0.05), "l": ("loguniform", 1.0, 2.0)}
    env = gym.make("SDREPendulum-v0", param_dist=dist).unwrapped
    draws = []
    for seed in range(200):
        _, info = env.reset(seed=seed)
        p = info["params"]
        assert env.model.m == p["m"] and env.model.k == p["k"] and env.model.l == p["l"]
        assert p["g"] == 9.81
        draws.append((p["m"], p["k"], p["l"]))
        _, _, _, _, info = env.step(np.zeros(1))
        assert info["params"] == p  # in force for the whole episode
    d = np.array(draws)
    assert np.all((0.4 <= d[:, 0]) & (d[:, 0] <= 0.6)) and np.all((1.0 <= d[:, 2]) & (d[:, 2] <= 2.0))
    assert abs(d[:, 0].mean() - 0.5) < 4 * 0.2 / np.sqrt(12 * 200)
    assert abs(d[:, 1].mean() - 0.5) < 4 * 0.05 / np.sqrt(200) and abs(d[:, 1].std() / 0.05 - 1) < 0.2
    assert abs(np.log(d[:, 2]).mean() - 0.5 * np.log(2.0)) < 4 * np.log(2.0) / np.sqrt(12 * 200)
    # the same seed gives the same draw and the same trajectory
    again = gym.make("SDREPendulum-v0", param_dist=dist).unwrapped
    _, info = again.reset(seed=7)
    _, info7 = env.reset(seed=7)
    assert info["params"] == info7["params"]
    # the drawn truth is simulated: without process noise, the trajectory of an env built with
    # those parameters (the noise streams differ: the draws come first)
    env = gym.make("SDREPendulum-v0", param_dist=dist, process_noise_scale=0.0).unwrapped
    _, info7 = env.reset(seed=7)
    fixed = gym.make("SDREPendulum-v0", m=info7["params"]["m"], k=info7["params"]["k"],
                     l=info7["params"]["l"], process_noise_scale=0.0).unwrapped
    fixed.reset(seed=7)
    for _ in range(100):
        _, _, _, _, i1 = env.step(np.array([1.0]))
        _, _, _, _, i2 = fixed.step(np.array([1.0]))
        np.testing.assert_array_equal(i1["state"], i2["state"])


def test_reset_options_params_set_one_episode() -> None:
    env = gym.make("SDREPendulum-v0", param_dist={"m": ("uniform", 0.4, 0.6)}).unwrapped
    _, info = env.reset(seed=0, options={"params": {"m": 0.9, "l": 1.1}})
    assert info["params"]["m"] == 0.9 and info["params"]["l"] == 1.1 and env.model.m == 0.9
    _, info = env.reset(seed=0)
    assert 0.4 <= info["params"]["m"] <= 0.6 and info["params"]["l"] == 1.5
    plain = gym.make("SDREVanDerPol-v0").unwrapped
    _, info = plain.reset(seed=0, options={"params": {"mu": 1.5}})
    assert info["params"] == {"mu": 1.5} and plain.model.mu == 1.5
    _, info = plain.reset(seed=0)
    assert info["params"] == {"mu": 0.7} and plain.model is plain.config.model


# ------------------------------------------------------------------------- each fault's statistics
def test_dropout_frequency_and_missing_observation() -> None:
    p, T = 0.3, 4000
    env = gym.make("SDREPendulum-v0", dropout=p, max_angle_error=1e3, max_speed=1e3).unwrapped
    obs, info = env.reset(seed=0)
    missing = []
    for _ in range(T):
        obs, _, te, _, info = env.step(np.zeros(1))
        missing.append(info["measurement_missing"])
        assert np.isnan(obs).all() == info["measurement_missing"]
        assert np.isnan(info["measurement"]).all() == info["measurement_missing"]
    rate = np.mean(missing)
    assert abs(rate - p) < 4 * np.sqrt(p * (1 - p) / T)
    # without dropout no observation is NaN and the key is absent
    env = gym.make("SDREPendulum-v0").unwrapped
    _, info = env.reset(seed=0)
    assert "measurement_missing" not in info


def test_delay_is_exactly_k_steps() -> None:
    k, T = 3, 60
    plain = rollout(gym.make("SDREPendulum-v0").unwrapped, T, 5, 1.0)
    late = rollout(gym.make("SDREPendulum-v0", delay=k).unwrapped, T, 5, 1.0)
    for t in range(T + 1):
        np.testing.assert_array_equal(late[t][1], plain[t][1])  # the state is not delayed
        if t < k:
            assert np.isnan(late[t][0]).all()
        else:
            np.testing.assert_array_equal(late[t][0], plain[t - k][0])


def test_missing_fill_hold_repeats_and_the_estimator_still_skips() -> None:
    env = gym.make("SDREPendulum-v0", dropout=0.5, delay=2, missing_fill="hold", estimator="ekf")
    base = env.unwrapped
    obs, info = base.reset(seed=1)
    np.testing.assert_array_equal(obs, base.model.h(base.initial_state))  # nothing arrived yet
    env.reset(seed=1)
    last, n_missing = None, 0
    for _ in range(300):
        _, _, _, _, info = env.step(np.zeros(1))
        y = info["measurement"]
        assert np.all(np.isfinite(y))
        if info["measurement_missing"]:
            n_missing += 1
            if last is not None:
                np.testing.assert_array_equal(y, last)
        last = y
    assert env.get_wrapper_attr("estimator").diagnostics["missing_measurements"] == n_missing > 100


def test_outlier_rate_and_scale() -> None:
    rate, scale, T = 0.05, 10.0, 20000
    env = gym.make("SDREVanDerPol-v0", outliers=(rate, scale), process_noise_scale=0.0).unwrapped
    env.reset(seed=0)
    flags, resid = [], []
    for _ in range(T):
        obs, _, te, _, info = env.step(np.zeros(1))
        flags.append(info["outlier"])
        resid.append(obs[0] - info["state"][0])
        assert not te
    flags, resid = np.array(flags), np.array(resid)
    assert abs(flags.mean() - rate) < 4 * np.sqrt(rate * (1 - rate) / T)
    sd = np.sqrt(env.model.meas_cov[0, 0])
    assert abs(resid[~flags].std() / sd - 1) < 0.05
    assert abs(resid[flags].std() / (scale * sd) - 1) < 0.1


@pytest.mark.parametrize("s", [0.0, 3.0])
def test_noise_scales_change_the_truth_not_the_filters(s) -> None:
    env = gym.make("SDREVanDerPol-v0", meas_noise_scale=s, process_noise_scale=s, estimator="sdre-kf")
    base = env.unwrapped
    np.testing.assert_array_equal(env.get_wrapper_attr("estimator").model.meas_cov, base.model.meas_cov)
    base.reset(seed=0)
    resid, x_prev, steps = [], base.state, []
    for _ in range(3000):
        obs, _, te, _, info = base.step(np.zeros(1))
        resid.append(obs[0] - info["state"][0])
        steps.append(info["state"] - base.model.flow(x_prev, np.zeros(1)))
        x_prev = info["state"]
    sd_v = np.sqrt(base.model.meas_cov[0, 0])
    sd_w = np.sqrt(np.diag(base.model.process_cov)) * base.dt
    if s == 0.0:
        assert np.all(np.array(resid) == 0.0) and np.allclose(steps, 0.0, atol=1e-15)
    else:
        assert abs(np.std(resid) / (s * sd_v) - 1) < 0.06
        np.testing.assert_allclose(np.std(steps, axis=0) / (s * sd_w), 1.0, atol=0.06)


# ------------------------------------------------------------------------- input disturbance
def test_constant_disturbance_acts_like_an_added_action() -> None:
    d = 2.0
    dist = rollout(gym.make("SDREPendulum-v0", input_disturbance=d).unwrapped, 100, 4, 0.0)
    shifted = rollout(gym.make("SDREPendulum-v0").unwrapped, 100, 4, d)
    for (o1, x1), (o2, x2) in zip(dist, shifted, strict=True):
        np.testing.assert_array_equal(x1, x2)
        np.testing.assert_array_equal(o1, o2)
    env = gym.make("SDREPendulum-v0", input_disturbance=d).unwrapped
    env.reset(seed=0)
    _, r, _, _, info = env.step(np.zeros(1))
    np.testing.assert_array_equal(info["disturbance"], [d])
    np.testing.assert_array_equal(info["action"], [0.0])  # the action applied by the agent
    e0 = env.initial_state - env.model.x_target
    assert r == pytest.approx(-(e0 @ env.model.Q @ e0) * env.dt)  # the cost is the agent's action's


@pytest.mark.parametrize("spec, expect", [
    (("step", 0.05, 1.5), lambda t: 1.5 * (t >= 0.05)),
    (("impulse", 0.053, 4.0), lambda t: 4.0 * ((t <= 0.053) & (0.053 < t + 0.01))),
    (("sine", 2.0, 5.0, 0.3), lambda t: 2.0 * np.sin(2 * np.pi * 5.0 * t + 0.3)),
    (lambda t, x: [0.5 * t + 0.0 * x[0]], lambda t: 0.5 * t),
])
def test_disturbance_kinds_follow_time(spec, expect) -> None:
    env = gym.make("SDREPendulum-v0", input_disturbance=spec).unwrapped
    env.reset(seed=0)
    got, times = [], []
    for k in range(20):
        times.append(k * env.dt)
        _, _, _, _, info = env.step(np.zeros(1))
        got.append(info["disturbance"][0])
    np.testing.assert_allclose(got, expect(np.array(times)), atol=1e-12)


def test_disturbance_callable_gets_the_state_and_bad_returns_raise() -> None:
    seen = []
    env = gym.make("SDREPendulum-v0", input_disturbance=lambda t, x: (seen.append(x.copy()), [0.0])[1]).unwrapped
    env.reset(seed=0)
    x0 = env.state
    env.step(np.zeros(1))
    np.testing.assert_array_equal(seen[0], x0)
    env = gym.make("SDREPendulum-v0", input_disturbance=lambda t, x: [np.nan]).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="input_disturbance"):
        env.step(np.zeros(1))


# ------------------------------------------------------------------------- single = vector
FAULTS = dict(param_dist={"m": ("uniform", 0.4, 0.6), "k": ("normal", 0.5, 0.05)}, dropout=0.2, delay=2,
              outliers=(0.1, 5.0), input_disturbance=("sine", 1.0, 0.7), process_noise_scale=2.0)


@pytest.mark.parametrize("estimator", [None, "sdre-kf", "pf"])
def test_vector_per_env_equals_single_env_with_every_fault(estimator) -> None:
    N, T, horizon, seed = 3, 260, 120, 21
    kw = dict(FAULTS, max_angle_error=0.6)  # some episodes end early: autoreset is exercised
    venv = gym.make_vec("SDREPendulum-v0", num_envs=N, rng="per-env", max_episode_steps=horizon,
                        estimator=estimator, **kw)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-8, 8, (T, N, 1))
    obs, info = venv.reset(seed=seed)
    V = [(obs, info["params"]["m"], info["state"])]
    for a in actions:
        obs, r, te, tr, info = venv.step(a)
        V.append((obs, info["params"]["m"], info["state"]))
    for i in range(N):
        env = gym.make("SDREPendulum-v0", estimator=estimator, max_episode_steps=horizon, **kw)
        obs, info = env.reset(seed=seed + i)
        done = False
        for t in range(T + 1):
            if t > 0:
                if done:
                    obs, info = env.reset()
                    done = False
                else:
                    obs, r, te, tr, info = env.step(actions[t - 1, i])
                    done = te or tr
            np.testing.assert_array_equal(obs, V[t][0][i])
            np.testing.assert_array_equal(info["state"], V[t][2][i])
            assert info["params"]["m"] == V[t][1][i]


def test_partial_reset_mask() -> None:
    venv = gym.make_vec("SDREPendulum-v0", num_envs=4, rng="per-env", estimator="ekf").unwrapped
    obs, _ = venv.reset(seed=0)
    x_before = venv.state
    for _ in range(5):
        obs, *_ = venv.step(np.zeros((4, 1)))
    x_mid = venv.state
    mask = np.array([True, False, True, False])
    obs2, info = venv.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(info["_state"], mask)
    np.testing.assert_array_equal(obs2[~mask], obs[~mask])
    np.testing.assert_array_equal(venv.state[~mask], x_mid[~mask])
    np.testing.assert_array_equal(venv.state[mask], np.tile(venv.initial_state, (2, 1)))
    assert not np.array_equal(x_before, x_mid)
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.array([1, 0, 1, 0])})
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed=1, options={"reset_mask": mask})


def test_partial_reset_through_the_estimator_wrapper() -> None:
    venv = gym.make_vec("SDREPendulum-v0", num_envs=3, rng="per-env", estimator="sdre-kf")
    venv.reset(seed=0)
    for _ in range(10):
        est, *_ = venv.step(np.zeros((3, 1)))
    mask = np.array([False, True, False])
    est2, _ = venv.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(est2[~mask], est[~mask])
    np.testing.assert_array_equal(est2[1], venv.unwrapped.prior_mean)


# ------------------------------------------------------------------------- every estimator stays finite
@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("name", FILTERS)
def test_every_estimator_finite_at_half_dropout_and_40pct_parameter_error(env_id, name) -> None:
    nominal = {"m": 0.5 * 1.4, "l": 1.5 * 0.6} if "Pendulum" in env_id else {"mu": 0.7 * 1.4}
    env = gym.make(env_id, estimator=name, dropout=0.5, nominal=nominal)
    agent = SDREAgent.for_env(env)
    obs, info = env.reset(seed=2)
    missing = 0
    for _ in range(1000):
        obs, r, te, tr, info = env.step(agent.predict(obs)[0])
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
        missing += info["measurement_missing"]
        if te:
            break
    est = env.get_wrapper_attr("estimator")
    assert est.diagnostics["missing_measurements"] == missing > 0


def test_faulty_env_pickles_and_continues_identically() -> None:
    env = gym.make("SDREPendulum-v0", estimator="ukf", **FAULTS)
    env.reset(seed=3)
    for _ in range(7):
        env.step(np.array([0.5]))
    for clone in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        for _ in range(20):
            a = clone.step(np.array([0.5]))
        b_env = copy.deepcopy(env)
        for _ in range(20):
            b = b_env.step(np.array([0.5]))
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[4]["state"], b[4]["state"])


def test_estimator_counts_missing_with_nan_observations_in_the_vector_env() -> None:
    venv = gym.make_vec("SDREVanDerPol-v0", num_envs=4, estimator="ukf", dropout=0.4, rng="per-env")
    venv.reset(seed=0)
    total = 0
    for _ in range(200):
        obs, r, te, tr, info = venv.step(np.zeros((4, 1)))
        assert np.all(np.isfinite(obs))
        total += int(info["measurement_missing"].sum())
    assert venv.estimator.diagnostics["missing_measurements"].sum() == total


def test_make_estimator_on_nominal_model_directly() -> None:
    est = make_estimator("ekf", PendulumModel(m=0.5))
    env = EstimatedObservation(gym.make("SDREPendulum-v0", m=0.7), est)
    assert env.estimator.model.m == 0.5


def test_fault_levels_share_the_noise_of_a_seed() -> None:
    """Dropout and outliers draw from their own stream: the state noise of a seed is the same at every
    level, and a 0 level is the fault-free env bit for bit (common random numbers across a study's levels)."""
    ref = rollout(gym.make("SDREPendulum-v0").unwrapped, 200, 9, 1.0)
    for kw in ({"dropout": 0.3}, {"outliers": (0.05, 10.0)}, {"dropout": 0.0}, {"outliers": (0.0, 10.0)}):
        got = rollout(gym.make("SDREPendulum-v0", **kw).unwrapped, 200, 9, 1.0)
        for (o1, x1), (o2, x2) in zip(ref, got, strict=True):
            np.testing.assert_array_equal(x1, x2)
            if not kw.get("dropout") and not kw.get("outliers", (0,))[0]:
                np.testing.assert_array_equal(o1, o2)


def test_shared_rng_vector_env_draws_each_copy_its_own_parameters() -> None:
    def draws(seed):
        venv = gym.make_vec("SDREVanDerPol-v0", num_envs=8, param_dist={"mu": ("uniform", 0.5, 1.5)})
        _, info = venv.reset(seed=seed)
        return info["params"]["mu"]

    a, b = draws(4), draws(4)
    np.testing.assert_array_equal(a, b)
    assert len(set(a.tolist())) == 8 and np.all((0.5 <= a) & (a <= 1.5))
    assert not np.array_equal(a, draws(5))
