"""Tests of the Gymnasium envs (sdre_gym.envs) and their registration."""

from __future__ import annotations

import os

os.environ["SDL_VIDEODRIVER"] = "dummy"
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import copy  # noqa: E402
import importlib  # noqa: E402
import pickle  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils import seeding  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

import sdre_gym  # noqa: E402
from sdre_gym import registration  # noqa: E402
from sdre_gym.envs import SDREEnv, SDREPendulumEnv, SDREVanDerPolEnv, SimConfig, psd_factor  # noqa: E402
from sdre_gym.models import ODEModel, PendulumModel, VanDerPolModel  # noqa: E402

ENV_IDS = ["SDREPendulum-v0", "SDREVanDerPol-v0"]
REPO_ROOT = Path(__file__).resolve().parents[1]

# Warnings the checkers give by design: the action box is in physical units (N m), float64.
EXPECTED_WARNINGS = (
    "symmetric and normalized",  # gymnasium and stable-baselines3: action range is not [-1, 1]
    "action space has dtype float64",  # stable-baselines3: float32 recommended
)


def make(env_id: str, **kwargs) -> SDREEnv:
    return gym.make(env_id, **kwargs).unwrapped


def unexpected(records: list[warnings.WarningMessage]) -> list[str]:
    msgs = [str(r.message) for r in records]
    return [m for m in msgs if not any(ok in m for ok in EXPECTED_WARNINGS)]


def rollout(env: SDREEnv, actions: np.ndarray, seed: int | None) -> dict[str, np.ndarray]:
    obs, info = env.reset(seed=seed)
    out = {"obs": [obs], "state": [info["state"]], "reward": [], "action": []}
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        assert not term, info["termination_reason"]
        out["obs"].append(obs)
        out["state"].append(info["state"])
        out["reward"].append(r)
        out["action"].append(info["action"])
    return {k: np.array(v) for k, v in out.items()}


# ------------------------------------------------------------------ API checks
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_check_env(env_id: str) -> None:
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        check_env(env.unwrapped)  # also renders both modes through env.spec and closes twice
    assert unexpected(records) == []
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_check_env(env_id: str) -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gym.make(env_id)
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        sb3_checker.check_env(env.unwrapped, warn=True)
    assert unexpected(records) == []


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_spaces_and_info(env_id: str) -> None:
    env = make(env_id)
    m = env.model
    assert env.action_space.shape == (1,) and env.action_space.dtype == np.float64
    np.testing.assert_array_equal(env.action_space.low, m.action_low)
    np.testing.assert_array_equal(env.action_space.high, m.action_high)
    assert env.observation_space.shape == (1,) and env.observation_space.dtype == np.float64
    assert np.all(np.isfinite(env.observation_space.low)) and np.all(np.isfinite(env.observation_space.high))
    obs, info = env.reset(seed=1)
    assert set(info) == {"state", "action", "measurement", "t", "termination_reason", "params"}
    np.testing.assert_array_equal(info["measurement"], obs)
    assert info["measurement"] is not obs
    np.testing.assert_array_equal(info["action"], np.zeros(1))
    assert info["t"] == 0.0 and info["termination_reason"] is None
    assert info["state"] is not env.state and info["state"].shape == (2,)
    x_before = env.state.copy()
    obs, reward, term, trunc, info = env.step(np.array([1e6]))  # clipped to the bound
    np.testing.assert_array_equal(info["action"], m.action_high)
    e = x_before - m.x_target
    u = m.action_high
    expected = -(e @ m.Q @ e + u @ m.R @ u) * m.dt
    assert isinstance(reward, float) and reward == pytest.approx(expected, rel=1e-12)
    assert term is False and trunc is False
    assert info["t"] == pytest.approx(m.dt) and env.t == pytest.approx(m.dt)
    np.testing.assert_array_equal(info["state"], env.state)
    np.testing.assert_array_equal(info["measurement"], obs)


def test_priors_and_initial_states() -> None:
    pend = SDREPendulumEnv()
    np.testing.assert_array_equal(pend.initial_state, [np.pi + 0.5, 0.0])
    np.testing.assert_array_equal(pend.prior_mean, pend.initial_state)
    np.testing.assert_array_equal(pend.prior_cov, np.eye(2))
    vdp = SDREVanDerPolEnv()
    np.testing.assert_array_equal(vdp.initial_state, [1.0, 1.0])
    np.testing.assert_array_equal(vdp.prior_mean, [0.0, 0.0])
    np.testing.assert_array_equal(vdp.prior_cov, np.eye(2))
    custom = SDREVanDerPolEnv(prior_mean=(0.5, 0.5), prior_cov=0.3, initial_state=(0.2, 0.1))
    np.testing.assert_array_equal(custom.prior_mean, [0.5, 0.5])
    np.testing.assert_array_equal(custom.prior_cov, 0.3 * np.eye(2))
    _, info = custom.reset(seed=0)
    np.testing.assert_array_equal(info["state"], [0.2, 0.1])
    # a generic env over any model, and a ready model
    generic = SDREEnv(PendulumModel(m=0.6))
    np.testing.assert_array_equal(generic.initial_state, generic.model.x_target)
    model = VanDerPolModel(mu=0.9)
    assert SDREVanDerPolEnv(model=model).model is model


@pytest.mark.parametrize(
    ("env_id", "key", "value"), [("SDREPendulum-v0", "m", 0.7), ("SDREVanDerPol-v0", "mu", 1.1)]
)
def test_make_kwargs_reach_model(env_id: str, key: str, value: float) -> None:
    env = make(env_id, **{key: value}, dt=0.02, meas_cov=0.04)
    assert getattr(env.model, key) == value
    assert env.dt == 0.02 and env.model.dt == 0.02
    assert env.metadata["render_fps"] == 50
    np.testing.assert_array_equal(env.model.meas_cov, [[0.04]])


# ----------------------------------------------------------- seeding and noise
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_trajectory(env_id: str) -> None:
    actions = np.stack([0.5 * np.sin(0.05 * np.arange(300))], axis=1)
    a = rollout(make(env_id), actions, seed=42)
    b = rollout(make(env_id), actions, seed=42)
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    c = rollout(make(env_id), actions, seed=43)
    assert not np.array_equal(a["obs"], c["obs"])
    assert not np.array_equal(a["state"], c["state"])
    # reset(seed) again on the same env reproduces it too
    env = make(env_id)
    rollout(env, actions[:10], seed=0)
    d = rollout(env, actions, seed=42)
    assert np.array_equal(a["obs"], d["obs"]) and np.array_equal(a["state"], d["state"])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_noise_is_common_random_numbers(env_id: str) -> None:
    """The same seed gives the same process and measurement noise whatever the actions."""
    env = make(env_id)
    m = env.model
    noises = []
    for actions in (np.zeros((50, 1)), np.full((50, 1), 0.3), np.linspace(-1, 1, 50)[:, None]):
        r = rollout(env, actions, seed=7)
        w = (r["state"][1:] - m.flow(r["state"][:-1], r["action"])) / m.dt
        v = r["obs"] - m.h(r["state"])
        noises.append((w, v))
    for w, v in noises[1:]:
        np.testing.assert_allclose(w, noises[0][0], atol=1e-10)
        np.testing.assert_allclose(v, noises[0][1], atol=1e-13)


def test_noise_stream_order() -> None:
    """Reset and every step draw standard_normal(n) for the state, then standard_normal(p)."""
    env = SDREPendulumEnv(initial_state_cov=0.04, process_cov=(0.01, 0.04), meas_cov=0.09)
    rng, _ = seeding.np_random(5)
    xi_x0, xi_v0 = rng.standard_normal(2), rng.standard_normal(1)
    xi_w1, xi_v1 = rng.standard_normal(2), rng.standard_normal(1)
    obs, info = env.reset(seed=5)
    np.testing.assert_allclose(info["state"], env.initial_state + 0.2 * xi_x0, rtol=1e-14)
    np.testing.assert_allclose(obs, info["state"][:1] + 0.3 * xi_v0, rtol=1e-14)
    x0 = info["state"]
    obs, _, _, _, info = env.step(np.array([0.5]))
    w = (info["state"] - env.model.flow(x0, np.array([0.5]))) / env.dt
    np.testing.assert_allclose(w, [0.1, 0.2] * xi_w1, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(obs, info["state"][:1] + 0.3 * xi_v1, rtol=1e-14)


def _cov_bound(sigma: np.ndarray, n_samples: int, k: float = 5.0) -> np.ndarray:
    """``k`` standard errors of the sample covariance of Gaussian data, entrywise."""
    d = np.sqrt(np.diag(sigma))
    return k * np.sqrt((np.outer(d**2, d**2) + sigma**2) / n_samples)


def _collect(env: SDREEnv, n_steps: int, seed: int) -> tuple[np.ndarray, ...]:
    """Pairs (x_k, u_k, x_{k+1}) and (x_k, y_k) over n_steps, resetting when an episode ends."""
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    xs, us, xns, ys, yx = [], [], [], [obs], [info["state"]]
    for _ in range(n_steps):
        u = rng.uniform(-0.5, 0.5, size=1)
        x = info["state"]
        obs, _, term, _, info = env.step(u)
        xs.append(x)
        us.append(info["action"])
        xns.append(info["state"])
        ys.append(obs)
        yx.append(info["state"])
        if term:
            obs, info = env.reset()
            ys.append(obs)
            yx.append(info["state"])
    return tuple(np.array(a) for a in (xs, us, xns, ys, yx))


CORRELATED = np.array([[0.02, 0.01], [0.01, 0.03]])
SINGULAR = np.array([[0.01, 0.01], [0.01, 0.01]])


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("process_cov", [None, CORRELATED, SINGULAR], ids=["paper", "correlated", "singular"])
def test_noise_covariances(env_id: str, process_cov: np.ndarray | None) -> None:
    kwargs = {} if process_cov is None else {"process_cov": process_cov}
    env = make(env_id, **kwargs)
    m = env.model
    xs, us, xns, ys, yx = _collect(env, 20_000, seed=3)
    w = (xns - m.flow(xs, us)) / m.dt  # the per-step noise on the derivative
    n = len(w)
    np.testing.assert_array_less(np.abs(w.mean(0)), 5 * np.sqrt(np.diag(m.process_cov) / n) + 1e-15)
    cov_w = w.T @ w / n
    assert np.all(np.abs(cov_w - m.process_cov) <= _cov_bound(m.process_cov, n) + 1e-15), cov_w
    v = ys - m.h(yx)
    cov_v = v.T @ v / len(v)
    assert np.all(np.abs(cov_v - m.meas_cov) <= _cov_bound(m.meas_cov, len(v))), cov_v
    assert abs(v.mean()) <= 5 * np.sqrt(m.meas_cov[0, 0] / len(v))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_euler_maruyama_increments(env_id: str) -> None:
    intensity = np.array([[2e-4, 5e-5], [5e-5, 1e-4]])
    env = make(env_id, integrator="euler-maruyama", process_intensity=intensity)
    assert env.integrator == "euler-maruyama"
    m = env.model
    xs, us, xns, _, _ = _collect(env, 20_000, seed=4)
    dw = xns - xs - m.f(xs, us) * m.dt
    n = len(dw)
    cov = dw.T @ dw / n
    assert np.all(np.abs(cov - intensity * m.dt) <= _cov_bound(intensity * m.dt, n)), cov
    # default intensity: process_cov * dt, the same increment covariance as the default integrator
    default = make(env_id, integrator="euler-maruyama")
    np.testing.assert_allclose(default.process_intensity, m.process_cov * m.dt)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_initial_state_randomisation(env_id: str) -> None:
    cov = np.array([[0.04, 0.01], [0.01, 0.02]])
    env = make(env_id, initial_state_cov=cov)
    env.reset(seed=0)
    x0 = np.array([env.reset()[1]["state"] for _ in range(4000)])
    d = x0 - env.initial_state
    assert np.all(np.abs(d.T @ d / len(d) - cov) <= _cov_bound(cov, len(d)))
    # an explicit initial state is exact
    _, info = env.reset(options={"initial_state": [0.1 + env.model.x_target[0], 0.2]})
    np.testing.assert_array_equal(info["state"], [0.1 + env.model.x_target[0], 0.2])


def test_psd_factor() -> None:
    for cov in (CORRELATED, SINGULAR, np.zeros((2, 2)), np.diag([0.0, 0.3])):
        g = psd_factor(cov)
        np.testing.assert_allclose(g @ g.T, cov, atol=1e-15)


# ---------------------------------------------------- accuracy of the simulation
def _pendulum_ode(t: float, x: np.ndarray, u: float) -> list[float]:
    # the paper's equation: m l theta'' = -m g sin(theta) - k l theta' + T / l
    mass, length, k, g = 0.5, 1.5, 0.5, 9.81
    theta, omega = x
    return [omega, (-mass * g * np.sin(theta) - k * length * omega + u / length) / (mass * length)]


def _vanderpol_ode(t: float, x: np.ndarray, u: float) -> list[float]:
    # the paper's equation: x1' = x2, x2' = -x1 - mu (1 - x1^2) x2 + x1 u
    mu = 0.7
    x1, x2 = x
    return [x2, -x1 - mu * (1.0 - x1**2) * x2 + x1 * u]


@pytest.mark.parametrize(
    ("env_id", "ode"), [("SDREPendulum-v0", _pendulum_ode), ("SDREVanDerPol-v0", _vanderpol_ode)]
)
def test_noise_free_matches_solve_ivp(env_id: str, ode) -> None:
    from scipy.integrate import solve_ivp

    env = make(env_id, process_cov=0.0)
    dt = env.dt
    actions = 0.5 * np.sin(1.3 * dt * np.arange(1000))  # state-independent, piecewise constant
    _, info = env.reset(seed=0)
    x_ref = info["state"].copy()
    err = 0.0
    for k, u in enumerate(actions):
        _, _, term, _, info = env.step(np.array([u]))
        assert not term
        sol = solve_ivp(
            ode, (k * dt, (k + 1) * dt), x_ref, args=(u,), method="DOP853", rtol=1e-12, atol=1e-12
        )
        x_ref = sol.y[:, -1]
        err = max(err, float(np.max(np.abs(info["state"] - x_ref))))
    assert env.t == pytest.approx(10.0)
    assert err < 1e-6, err


# ------------------------------------------------------------------ bad inputs
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_bad_actions(env_id: str) -> None:
    env = make(env_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be finite.*\(1,\)"):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError, match=r"action must be finite"):
        env.step(np.array([-np.inf]))
    with pytest.raises(ValueError, match=r"action must have shape \(1,\)"):
        env.step(np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match=r"action must have shape \(1,\)"):
        env.step(np.zeros((1, 1)))
    with pytest.raises(ValueError, match=r"action must be a real array"):
        env.step("push")


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_action_types_accepted(env_id: str) -> None:
    outs = []
    for a in (
        np.array([0.25]),
        0.25,
        [0.25],
        np.array([0.25], dtype=np.float32),
        np.float64(0.25),
        np.array(0.25),
    ):
        env = make(env_id)
        env.reset(seed=0)
        outs.append(env.step(a))
    ref = outs[0]
    for out in outs[1:]:  # 0.25 is exact in float32 too, so every path matches bit for bit
        assert np.array_equal(out[0], ref[0]) and out[1] == ref[1]
        assert np.array_equal(out[4]["state"], ref[4]["state"])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_bad_construction(env_id: str) -> None:
    with pytest.raises(ValueError, match="dt"):
        gym.make(env_id, dt=-0.01)
    with pytest.raises(ValueError, match="process_cov.*positive semi-definite"):
        gym.make(env_id, process_cov=[[0.01, 0.02], [0.02, 0.01]])
    with pytest.raises(ValueError, match="initial_state_cov.*positive semi-definite"):
        gym.make(env_id, initial_state_cov=[[0.01, 0.02], [0.02, 0.01]])
    with pytest.raises(ValueError, match="initial_state_cov"):
        gym.make(env_id, initial_state_cov=-1.0)
    with pytest.raises(ValueError, match="prior_cov"):
        gym.make(env_id, prior_cov=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match=r"initial_state must have shape \(2,\)"):
        gym.make(env_id, initial_state=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="initial_state must lie inside"):
        gym.make(env_id, initial_state=(100.0, 0.0))
    with pytest.raises(ValueError, match="integrator"):
        gym.make(env_id, integrator="euler")
    with pytest.raises(ValueError, match="process_intensity"):
        gym.make(env_id, process_intensity=0.001)  # only with euler-maruyama
    cls = SDREPendulumEnv if env_id == "SDREPendulum-v0" else SDREVanDerPolEnv
    with pytest.raises(ValueError, match="render_mode"):
        cls(render_mode="ascii")
    model_cls = PendulumModel if env_id == "SDREPendulum-v0" else VanDerPolModel
    with pytest.raises(ValueError, match="either model or model keywords"):
        cls(model=model_cls(), dt=0.02)
    with pytest.raises(TypeError, match="SDCModel"):
        SDREEnv(object())


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_bad_reset_options(env_id: str) -> None:
    env = make(env_id)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))
    with pytest.raises(ValueError, match=r"initial_state must have shape \(2,\)"):
        env.reset(options={"initial_state": [1.0]})
    with pytest.raises(ValueError, match="initial_state must be finite"):
        env.reset(options={"initial_state": [np.nan, 0.0]})
    with pytest.raises(ValueError, match="initial_state must lie inside"):
        env.reset(options={"initial_state": [0.0, 1e3]})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"x_init": 1.0})
    obs, info = env.reset(options={})  # empty options are fine
    np.testing.assert_array_equal(info["state"], env.initial_state)


# ----------------------------------------------------------------- episode end
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_termination_leaving_safe_region(env_id: str) -> None:
    env = make(env_id)
    m = env.model
    start = np.array([m.state_high[0] - 0.01, 5.0])
    obs, info = env.reset(seed=0, options={"initial_state": start})
    np.testing.assert_array_equal(info["state"], start)
    obs, reward, term, trunc, info = env.step(np.zeros(1))
    assert term is True and trunc is False
    assert info["termination_reason"] == "left_safe_region"
    assert not m.in_safe_region(info["state"])
    assert obs in env.observation_space and np.isfinite(reward)


def test_non_finite_state_terminates() -> None:
    env = SDREVanDerPolEnv(max_state=1e300)
    env.reset(seed=0, options={"initial_state": [1e200, 1e200]})
    with np.errstate(all="ignore"):
        obs, reward, term, trunc, info = env.step(np.array([1.0]))
    assert term is True and info["termination_reason"] == "non_finite_state"
    assert np.all(np.isfinite(obs)) and obs in env.observation_space
    assert not np.all(np.isfinite(info["state"]))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([1.0]))
    env.reset(seed=0)
    env.step(np.array([1.0]))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_truncation_at_1000_steps(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 1000
    env.reset(seed=0)
    for k in range(1000):
        _, _, term, trunc, info = env.step(np.zeros(1))
        assert not term
        assert trunc == (k == 999)
    assert info["t"] == pytest.approx(10.0)


# --------------------------------------------------- the bounds are not active
def _sdre_peak(env: SDREEnv, seed: int) -> float:
    from scipy.linalg import solve_continuous_are

    m = env.model
    _, info = env.reset(seed=seed)
    peak = 0.0
    for _ in range(1000):
        x = info["state"]
        b = m.B(x)
        p = solve_continuous_are(m.A(x), b, m.Q, m.R)
        u = -np.linalg.solve(m.R, b.T @ p @ (x - m.x_target))
        peak = max(peak, float(np.max(np.abs(u))))
        _, _, term, _, info = env.step(u)
        assert not term
    return peak


@pytest.mark.parametrize(("env_id", "card_peak"), [("SDREPendulum-v0", 9.65), ("SDREVanDerPol-v0", 6.14)])
def test_full_state_sdre_peak_action_within_bounds(env_id: str, card_peak: float) -> None:
    """The peak |u| of full-state SDRE control over the paper's 10 s run, as stated in the env cards."""
    env = make(env_id)
    peak = _sdre_peak(env, seed=0)
    assert peak == pytest.approx(card_peak, abs=0.01)
    assert peak < 0.5 * float(env.model.action_high[0])


# -------------------------------------------------------------------- rendering
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_render_rgb_array(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(20):
        env.step(np.array([2.0]))
    frame = env.render()
    for f in (first, frame):
        assert isinstance(f, np.ndarray) and f.dtype == np.uint8
        assert f.ndim == 3 and f.shape[2] == 3 and f.shape[:2] == (500, 500)
        assert f.min() < 255  # something is drawn
    assert not np.array_equal(first, frame)
    env.close()
    env.close()


def test_render_without_mode_warns() -> None:
    env = gym.make("SDREPendulum-v0").unwrapped
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


# ------------------------------------------------------------------ registration
def test_registration_is_idempotent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(sdre_gym)
        registration.register_envs()
    from pathlib import Path

    import tomllib

    pyproject = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    assert sdre_gym.__version__ == pyproject["project"]["version"]  # one version number
    for env_id in ENV_IDS:
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == 1000
        assert spec.entry_point.startswith("sdre_gym.registration:")
        assert spec.vector_entry_point.startswith("sdre_gym.registration:")


def test_registration_metadata_is_the_envs() -> None:
    """gymnasium.make reads the entry point's metadata before building; it must be the env's."""
    for fn, cls in ((registration.make_pendulum, SDREPendulumEnv), (registration.make_vanderpol, SDREVanDerPolEnv)):
        assert fn.metadata == cls.metadata


def test_make_in_fresh_interpreter_and_cheap_import() -> None:
    """``import sdre_gym`` imports no env (nor numba, scipy, pygame); building and stepping an env
    imports neither the wrappers nor the estimators (scipy comes with numba's compiler)."""
    code = (
        "import sys, gymnasium as gym\n"
        "import sdre_gym\n"
        "first = [m for m in sys.modules if m.split('.')[0] in ('numba', 'scipy', 'pygame', 'matplotlib', 'torch')\n"
        "         or m.startswith('sdre_gym.envs')]\n"
        "assert not first, first\n"
        "env = gym.make('sdre_gym:SDREPendulum-v0')\n"
        "obs, info = env.reset(seed=0)\n"
        "env.step(env.action_space.sample())\n"
        "venv = gym.make_vec('SDREVanDerPol-v0', num_envs=2)\n"
        "venv.reset(seed=0)\n"
        "venv.step(venv.action_space.sample())\n"
        "heavy = [m for m in sys.modules if m.split('.')[0] in ('pygame', 'matplotlib', 'torch')\n"
        "         or m.startswith(('sdre_gym.wrappers', 'sdre_gym.vector_wrappers', 'sdre_gym.estimators'))]\n"
        "assert not heavy, heavy\n"
        "print('ok')\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


def test_envs_package_imports_no_wrapper_nor_estimator() -> None:
    """The layering rule, read from the source: ``sdre_gym/envs`` imports neither (not even lazily),
    and no private name of another module."""
    import ast

    banned = ("sdre_gym.wrappers", "sdre_gym.vector_wrappers", "sdre_gym.estimators", "sdre_gym.registration")
    for path in (REPO_ROOT / "sdre_gym" / "envs").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [(a.name, None) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [(node.module or "", a.name) for a in node.names]
            else:
                continue
            for module, name in names:
                assert not module.startswith(banned), (path.name, module)
                assert name is None or not name.startswith("_"), (path.name, module, name)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_make_with_an_estimator_wraps_the_env(env_id: str) -> None:
    from sdre_gym.wrappers import EstimatedObservation

    env = gym.make(env_id, estimator="sdre-kf")
    assert isinstance(env.unwrapped, SDREEnv)
    inner, found = env, False
    while hasattr(inner, "env"):
        found = found or isinstance(inner, EstimatedObservation)
        inner = inner.env
    assert found
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2,)
    assert isinstance(gym.make(env_id).unwrapped, SDREEnv)
    with pytest.raises(ValueError, match="need an estimator"):
        gym.make(env_id, include_covariance=True)
    with pytest.raises(ValueError, match="need an estimator"):
        gym.make(env_id, estimator_kwargs={"n_particles": 5})
    with pytest.raises(ValueError, match="include_covariance must be True or False"):
        gym.make(env_id, estimator="ekf", include_covariance="no")
    with pytest.raises(ValueError, match="include_covariance must be True or False"):
        gym.make(env_id, include_covariance="no")


# ------------------------------------------------------------ one step for every model
def _pendulum_ode_model(cls: type[ODEModel] = ODEModel, **kwargs) -> ODEModel:
    """The paper's pendulum as a user's numpy model (Python rows: the same kernel runs as Python)."""
    gl, km, b = 9.81 / 1.5, 0.5 / 0.5, 1.0 / (0.5 * 1.5**2)

    def f(x, u):
        return np.array([x[1], -gl * np.sin(x[0]) - km * x[1] + b * u[0]])

    return cls(f, lambda x: x[:1], n_state=2, n_action=1, n_obs=1, x_target=(np.pi, 0.0),
                    process_cov=0.01 * np.eye(2), meas_cov=0.01, Q=10.0 * np.eye(2), R=0.1,
                    state_low=(-np.pi, -50.0), state_high=(3 * np.pi, 50.0), action_low=-50.0,
                    action_high=50.0, **kwargs)


def test_a_numpy_model_runs_the_same_step_as_the_compiled_one() -> None:
    """A user's numpy ODE of the same pendulum: the same noise, rewards and states as the compiled model
    (to rounding: numpy's and libm's sine may differ in the last bit)."""
    actions = np.stack([0.8 * np.sin(0.07 * np.arange(100))], axis=1)
    user = SDREEnv(_pendulum_ode_model(), initial_state=(np.pi + 0.5, 0.0))
    paper = SDREPendulumEnv()
    assert not user.model.rows().jit and paper.model.rows().jit
    a, b = rollout(user, actions, seed=4), rollout(paper, actions, seed=4)
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-12, atol=1e-12, err_msg=key)


def test_a_custom_safe_region_is_honoured() -> None:
    class Narrow(ODEModel):  # a model that narrows its safe region inside the box: |theta - pi| <= 0.6
        def in_safe_region(self, x):
            return np.all((x >= self.state_low) & (x <= self.state_high), axis=-1) & (
                np.abs(np.asarray(x)[..., 0] - np.pi) <= 0.6)

    env = SDREEnv(_pendulum_ode_model(Narrow), initial_state=(np.pi + 0.5, 0.0))
    env.reset(seed=0)
    for _ in range(100):
        _, _, term, _, info = env.step(np.array([50.0]))
        if term:
            break
    assert term and info["termination_reason"] == "left_safe_region"
    assert 0.6 < info["state"][0] - np.pi < 2 * np.pi  # inside the box: only the narrower region was left
    with pytest.raises(ValueError, match="initial_state must lie inside"):
        env.reset(options={"initial_state": [np.pi + 1.0, 0.0]})


def test_config_is_shared_and_public() -> None:
    env = SDREVanDerPolEnv(mu=0.9, initial_state_cov=0.01)
    cfg = SDREVanDerPolEnv.build_config(mu=0.9, initial_state_cov=0.01)
    assert isinstance(env.config, SimConfig) and env.config.model.mu == 0.9
    for name in ("initial_state", "initial_state_cov", "prior_mean", "prior_cov", "process_intensity", "obs_low",
                 "obs_high", "constants", "params"):
        np.testing.assert_array_equal(getattr(env.config, name), getattr(cfg, name), err_msg=name)
        assert not getattr(cfg, name).flags.writeable
    np.testing.assert_array_equal(cfg.prior_mean, [0.0, 0.0])
    np.testing.assert_array_equal(cfg.initial_state_cov, 0.01 * np.eye(2))


# ----------------------------------------------------------- overflow ends the episode
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_overflow_ends_the_episode_cleanly(env_id: str) -> None:
    """An absurd dt overflows the state: termination, never an exception; finite observation and reward."""
    env = gym.make(env_id, dt=1e103)
    env.reset(seed=0)
    obs, reward, term, trunc, info = env.step(np.array([1.0]))
    assert term is True and trunc is False
    assert info["termination_reason"] == "non_finite_state"
    assert np.all(np.isfinite(obs)) and np.isfinite(reward) and isinstance(reward, float)
    assert obs in env.observation_space
    np.testing.assert_array_equal(info["measurement"], obs)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([1.0]))
    env.reset(seed=1)


def test_non_finite_observation_policy() -> None:
    """The observation is the last finite state's measurement with the step's noise; the cost is capped."""
    env = SDREVanDerPolEnv(max_state=1e300)
    start = np.array([1e200, 1e200])
    obs0, _ = env.reset(seed=0, options={"initial_state": start})
    rng, _ = seeding.np_random(0)
    rng.standard_normal(3)  # the reset's draws
    z = rng.standard_normal(3)
    obs, reward, term, _, info = env.step(np.array([1.0]))
    assert term and info["termination_reason"] == "non_finite_state"
    np.testing.assert_array_equal(obs, np.clip(start[:1] + 0.1 * z[2:], env.observation_space.low,
                                               env.observation_space.high))
    assert reward == -np.finfo(float).max  # e'Qe overflows: the cost is capped at the largest float


# ------------------------------------------------------------------ validation gaps
@pytest.mark.parametrize(("kwargs", "names"), [
    ({"m": 1e-300, "l": 1e-300}, ("m", "l")),
    ({"l": 1e-300}, ("l",)),
    ({"m": 1e308}, ("m",)),
    ({"l": 1e308}, ("l",)),
    ({"k": 1e300, "m": 1e-10}, ("k", "m")),
    ({"g": 1e300, "l": 1e-10}, ("g", "l")),
    ({"max_angle_error": 1e-300}, ("max_angle_error",)),
])
def test_pendulum_derived_parameters_are_validated(kwargs: dict, names: tuple) -> None:
    with pytest.raises(ValueError) as err:
        gym.make("SDREPendulum-v0", **kwargs)
    for name in names:
        assert name in str(err.value)
    assert "state_low" not in str(err.value)


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("bad", ["a", float("nan"), float("inf"), None, 1.5, 0, -2, True, 1e300])
def test_integer_parameters_are_validated(env_id: str, bad) -> None:
    with pytest.raises(ValueError, match="substeps must be an integer"):
        gym.make(env_id, substeps=bad)


def test_complex_actions_are_refused() -> None:
    env = SDREPendulumEnv()
    env.reset(seed=0)
    for a in (np.array([0.5 + 0.0j]), 0.5 + 1j, [1j]):
        with pytest.raises(ValueError, match="real array"):
            env.step(a)
    env.step(np.array([0.5]))  # nothing was consumed by the refusals


def test_refused_actions_change_nothing() -> None:
    ref, env = SDREPendulumEnv(), SDREPendulumEnv()
    ref.reset(seed=3)
    env.reset(seed=3)
    for bad in (np.array([np.nan]), np.array([1j]), np.zeros(2)):
        with pytest.raises(ValueError):
            env.step(bad)
    out_ref, out = ref.step(np.array([0.2])), env.step(np.array([0.2]))
    np.testing.assert_array_equal(out_ref[0], out[0])
    np.testing.assert_array_equal(out_ref[4]["state"], out[4]["state"])


@pytest.mark.parametrize("seed", [np.int64(7), np.uint32(7), np.int8(7)])
def test_numpy_integer_seeds(seed) -> None:
    env, ref = SDREPendulumEnv(initial_state_cov=0.01), SDREPendulumEnv(initial_state_cov=0.01)
    obs, info = env.reset(seed=seed)
    obs_ref, info_ref = ref.reset(seed=7)
    np.testing.assert_array_equal(obs, obs_ref)
    np.testing.assert_array_equal(info["state"], info_ref["state"])


def test_state_attribute() -> None:
    env = SDREPendulumEnv()
    env.reset(seed=0)
    x = env.state
    x[0] = 0.0  # a copy: the env is untouched
    assert env.state[0] == pytest.approx(np.pi + 0.5)
    env.state = np.array([np.pi, 0.0])
    _, reward, *_ = env.step(np.zeros(1))
    assert reward == 0.0  # at the target at rest, no action: no cost
    with pytest.raises(ValueError, match="state must have shape"):
        env.state = np.zeros(3)


# ------------------------------------------------------------ pickling and deep copies
@pytest.mark.parametrize("clone", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e))], ids=["deepcopy", "pickle"])
def test_a_copy_continues_bit_for_bit(clone) -> None:
    env = SDREVanDerPolEnv(initial_state_cov=0.01)
    env.reset(seed=5)
    for _ in range(10):
        env.step(np.array([0.3]))
    twin = clone(env)
    for a in np.linspace(-1.0, 1.0, 30):
        o1, r1, _, _, i1 = env.step(np.array([a]))
        o2, r2, _, _, i2 = twin.step(np.array([a]))
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(i1["state"], i2["state"])
        assert r1 == r2
