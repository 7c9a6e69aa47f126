"""SDRE and LQR agents, and evaluate().

Most tests work on models directly (``PendulumModel``, ``VanDerPolModel``, ``ODEModel``),
with scipy and python-control as references. The tests named ``test_env_*`` (at the end)
use the registered gym envs, relying only on ``env.unwrapped.model``, the action space and
``info["state"]``.
"""

from __future__ import annotations

import copy
import math
import pickle

import control
import gymnasium as gym
import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from agents import LQRAgent, SDREAgent, evaluate, summarize
from sdre_gym.models import ODEModel, PendulumModel, VanDerPolModel

A_LIN = np.array([[0.0, 1.0], [2.0, -0.4]])
B_LIN = np.array([[0.3], [1.1]])
BIG = np.finfo(np.float64).max


def linear_model() -> ODEModel:
    return ODEModel(lambda x, u: A_LIN @ x + B_LIN @ u, lambda x: x[:1], n_state=2, n_action=1, n_obs=1,
                    Q=np.diag([3.0, 1.0]), R=0.2, vectorized=False)


def unstable_companion() -> ODEModel:
    """``x1' = x2``, ``x2' = x1 + (1 - x1^2) u``: unstable ``A``, and ``B = 0`` at ``x1 = +-1``
    (not stabilisable there)."""
    return ODEModel(lambda x, u: np.array([x[1], x[0] + (1.0 - x[0] ** 2) * u[0]]), lambda x: x[:1],
                    n_state=2, n_action=1, n_obs=1, Q=np.eye(2), R=0.1)


def scipy_sdre_action(model, x, Q=None, R=None):
    """``-R^{-1} B' P (x - x*)`` with ``P`` from scipy at the model's SDC matrices."""
    Q = model.Q if Q is None else Q
    R = model.R if R is None else R
    A, B = model.A(x), model.B(x)
    P = solve_continuous_are(A, B, Q, R)
    return -np.linalg.solve(R, B.T @ P) @ (x - model.x_target)


class StubEnv(gym.Env):
    """A bare env carrying a model and an action space (``for_env`` needs nothing else)."""

    def __init__(self, model, low=-3.0, high=4.0):
        self.model = model
        self.action_space = gym.spaces.Box(low, high, (model.n_action,), np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (model.n_state,), np.float64)


class StubVectorEnv:
    """What ``for_env`` reads from a vector env: ``unwrapped.model`` and ``single_action_space``."""

    def __init__(self, model):
        self.unwrapped = self
        self.model = model
        self.single_action_space = gym.spaces.Box(-2.0, 2.0, (model.n_action,), np.float64)
        self.action_space = gym.spaces.Box(-9.0, 9.0, (8, model.n_action), np.float64)


# ------------------------------------------------------------------------------ SDRE = LQR
def test_sdre_equals_lqr_on_a_linear_model():
    model = linear_model()
    K_ref, _, _ = control.lqr(A_LIN, B_LIN, model.Q, model.R)
    P_ref = solve_continuous_are(A_LIN, B_LIN, model.Q, model.R)
    np.testing.assert_allclose(K_ref, np.linalg.solve(model.R, B_LIN.T @ P_ref), rtol=1e-10)
    agent = SDREAgent(model, clip=False)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((20, 2))
    np.testing.assert_allclose(agent.gain(x), np.broadcast_to(K_ref, (20, 1, 2)), rtol=1e-9)
    np.testing.assert_allclose(agent.predict(x)[0], -x @ K_ref.T, rtol=1e-9)
    np.testing.assert_allclose(agent.predict(x[3])[0], -K_ref @ x[3], rtol=1e-9)
    lqr = LQRAgent(model, clip=False)
    np.testing.assert_allclose(lqr.gain(), K_ref, rtol=1e-10)
    np.testing.assert_allclose(lqr.P, P_ref, rtol=1e-10)
    np.testing.assert_allclose(lqr.predict(x)[0], -x @ K_ref.T, rtol=1e-9)
    assert agent.diagnostics == {"fallback_steps": 0, "overflow_steps": 0}


@pytest.mark.parametrize("cls", [PendulumModel, VanDerPolModel])
def test_compiled_closed_form_equals_scipy_and_batch_equals_single(cls):
    model = cls()
    agent = SDREAgent(model, clip=False)
    rng = np.random.default_rng(1)
    x = model.x_target + rng.uniform(-1.5, 1.5, (50, 2))
    x[0, 0] = model.x_target[0]
    ref = np.array([scipy_sdre_action(model, xi) for xi in x])
    single = np.array([agent.predict(xi)[0] for xi in x])
    batch = agent.predict(x)[0]
    np.testing.assert_allclose(single, ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_array_equal(batch, single)  # one kernel: a batch of one is a batch
    # the gain is the one the action used
    K = agent.gain(x)
    np.testing.assert_array_equal(batch[:, 0], -np.einsum("ij,ij->i", K[:, 0, :], x - model.x_target))
    assert agent.diagnostics["fallback_steps"] == 0


def test_python_rows_take_the_same_gain_as_compiled_rows():
    # the pendulum written as a user's ODE: quadrature-built SDC matrices, the kernel run as Python
    compiled = PendulumModel()
    g_l, k_m, b = 9.81 / 1.5, 0.5 / 0.5, 1.0 / (0.5 * 1.5**2)
    user = ODEModel(lambda x, u: np.array([x[1], -g_l * np.sin(x[0]) - k_m * x[1] + b * u[0]]), lambda x: x[:1],
                    n_state=2, n_action=1, n_obs=1, x_target=(np.pi, 0.0), Q=compiled.Q, R=compiled.R)
    x = compiled.x_target + np.random.default_rng(2).uniform(-1.0, 1.0, (6, 2))
    u_user = SDREAgent(user, clip=False).predict(x)[0]
    np.testing.assert_allclose(u_user, SDREAgent(compiled, clip=False).predict(x)[0], rtol=1e-10)
    np.testing.assert_allclose(u_user[:, 0], [scipy_sdre_action(user, xi)[0] for xi in x], rtol=1e-9)


def test_weights_and_bounds_are_the_agents_own():
    model = PendulumModel()
    Q, R = np.array([[4.0, 0.5], [0.5, 1.0]]), np.array([[0.7]])
    agent = SDREAgent(model, Q=Q, R=R, clip=False)
    x = np.array([np.pi + 0.8, -0.3])
    np.testing.assert_allclose(agent.predict(x)[0], scipy_sdre_action(model, x, Q, R), rtol=1e-9)
    clipped = SDREAgent(model, Q=Q, R=R, action_low=-0.5, action_high=0.25)
    assert clipped.predict(x)[0][0] == pytest.approx(np.clip(scipy_sdre_action(model, x, Q, R)[0], -0.5, 0.25))
    with pytest.raises(ValueError, match="R must be positive definite"):
        SDREAgent(model, R=0.0)


# ------------------------------------------------------------------- uncontrollable states
def test_vanderpol_gain_vanishes_where_uncontrollable():
    agent = SDREAgent(VanDerPolModel())
    for x2 in (-1.0, 0.0, 2.0):
        np.testing.assert_array_equal(agent.gain(np.array([0.0, x2])), 0.0)
        assert agent.predict(np.array([0.0, x2]))[0].shape == (1,)
    # continuity: the gain goes smoothly to zero
    k_small = agent.gain(np.array([1e-6, 0.5]))
    assert np.all(np.isfinite(k_small)) and np.abs(k_small).max() < 1e-4
    assert agent.diagnostics["fallback_steps"] == 0


def test_unstabilisable_state_falls_back_on_target_lqr():
    model = unstable_companion()
    agent = SDREAgent(model, clip=False)
    K_target = control.lqr(np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([[0.0], [1.0]]), model.Q, model.R)[0]
    np.testing.assert_allclose(agent.fallback_gain, K_target, rtol=1e-10)
    x_bad = np.array([1.0, 0.3])
    np.testing.assert_allclose(agent.gain(x_bad), K_target, rtol=1e-10)
    np.testing.assert_allclose(agent.predict(x_bad)[0], -K_target @ x_bad, rtol=1e-10)
    assert agent.diagnostics["fallback_steps"] == 2
    batch = np.array([[1.0, 0.3], [0.5, 0.0], [-1.0, 1.0]])
    u = agent.predict(batch)[0]
    assert np.all(np.isfinite(u))
    np.testing.assert_allclose(u[[0, 2]], -batch[[0, 2]] @ K_target.T, rtol=1e-10, atol=1e-12)
    assert agent.diagnostics["fallback_steps"] == 4
    # away from x1 = +-1 the SDRE gain is used
    np.testing.assert_allclose(u[1], scipy_sdre_action(model, batch[1]), rtol=1e-9)


def test_vanderpol_with_mu_zero_constructs_and_acts():
    """Regression: with mu = 0 the linearisation at the target (B = 0, poles +-i) has no LQR gain, and
    the agent raised at construction. The fallback gain is then zero."""
    model = VanDerPolModel(mu=0.0)
    agent = SDREAgent(model)
    np.testing.assert_array_equal(agent.fallback_gain, 0.0)
    u = agent.predict(np.array([0.0, 1.0]))[0]  # B(x) = 0 and A(x) has poles +-i: no stabilising solution
    np.testing.assert_array_equal(u, 0.0)
    assert agent.diagnostics["fallback_steps"] == 1
    x = np.array([0.6, -0.4])
    np.testing.assert_allclose(agent.predict(x)[0], scipy_sdre_action(model, x), rtol=1e-9)
    assert agent.diagnostics["fallback_steps"] == 1
    with pytest.raises(np.linalg.LinAlgError):  # the fixed-gain baseline has no gain to offer
        LQRAgent(model)


# ------------------------------------------------------------------- numerical extremes
@pytest.mark.parametrize("cls", [SDREAgent, LQRAgent])
@pytest.mark.parametrize("model", [PendulumModel(), VanDerPolModel()], ids=["pendulum", "vanderpol"])
def test_no_finite_observation_gives_a_non_finite_action(cls, model):
    """Regression: ``SDREAgent(PendulumModel()).predict([1.7e308, -1.7e308])`` returned NaN."""
    rng = np.random.default_rng(3)
    x = rng.choice([-1.0, 1.0], (200, 2)) * 10.0 ** rng.uniform(-3, 308.25, (200, 2))
    x[:6] = [[1.7e308, -1.7e308], [-BIG, BIG], [BIG, BIG], [0.0, -BIG], [1.5, BIG], [-1.5, -BIG]]
    for clip in (True, False):
        agent = cls(model, clip=clip)
        u = agent.predict(x)[0]
        assert np.all(np.isfinite(u))
        if clip:
            assert np.all(np.abs(u) <= model.action_high[0])
        for xi, ui in zip(x[:20], u[:20], strict=True):
            np.testing.assert_array_equal(agent.predict(xi)[0], ui)
        K = np.broadcast_to(agent.gain(x), (len(x), 1, 2))
        if np.any(K != 0.0):  # (Van der Pol's LQR gain is 0: B(x*) = 0)
            assert agent.diagnostics["overflow_steps"] > 0
        with np.errstate(over="ignore", invalid="ignore"):
            over = ~np.isfinite(np.einsum("nij,nj->ni", K, x - model.x_target)[:, 0])
        assert np.all(np.abs(u[over, 0]) == model.action_high[0])  # overflowed feedback saturates, clip or not
    sdre = SDREAgent(PendulumModel())
    u = sdre.predict(np.array([1.7e308, -1.7e308]))[0]
    assert np.isfinite(u[0]) and abs(u[0]) == 50.0 and sdre.diagnostics == {"fallback_steps": 0, "overflow_steps": 1}


def test_overflowed_feedback_takes_the_sign_of_the_feedback():
    model = linear_model()
    agent = LQRAgent(model, clip=False, action_low=-1.0, action_high=2.0)
    K = agent.gain()
    for x in (np.array([1e308, 1e308]), np.array([-1e308, -1e308]), np.array([1e308, -1e308])):
        sign = -np.sign(K[0] @ (x * 1e-308))
        assert agent.predict(x)[0][0] == (2.0 if sign > 0 else -1.0)
    assert agent.diagnostics["overflow_steps"] == 3
    # infinite bounds: the largest finite float on that side
    unbounded = LQRAgent(model, clip=False, action_low=-np.inf, action_high=np.inf)
    assert np.abs(unbounded.predict(np.array([BIG, BIG]))[0][0]) == BIG


def test_vanderpol_far_state_falls_back_on_purpose():
    agent = SDREAgent(VanDerPolModel())
    u = agent.predict(np.array([1e200, 1.0]))[0]  # mu (1 - x1^2) overflows: no gain computable
    assert np.isfinite(u[0])
    assert agent.diagnostics["fallback_steps"] == 1


@pytest.mark.parametrize("cls", [SDREAgent, LQRAgent])
def test_non_finite_and_misshapen_observations_raise(cls):
    agent = cls(PendulumModel())
    for bad in (np.array([np.nan, 0.0]), np.array([[0.0, 1.0], [np.inf, 0.0]])):
        with pytest.raises(ValueError, match="observation must be finite"):
            agent.predict(bad)
    with pytest.raises(ValueError, match="observation must have shape"):
        agent.predict(np.zeros(1))
    with pytest.raises(ValueError, match="observation must have shape"):
        agent.predict(np.zeros((2, 2, 2)))
    assert all(v == 0 for v in agent.diagnostics.values())


def test_shapes_clipping_and_extra_columns():
    model = PendulumModel()
    agent = SDREAgent(model)
    far = np.array([np.pi + 2.5, 5.0])
    u = agent.predict(far)[0]
    assert u.shape == (1,) and abs(u[0]) <= model.action_high[0]
    assert np.abs(SDREAgent(model, clip=False).predict(far)[0]).max() > 0
    assert agent.predict(np.stack([far, far]))[0].shape == (2, 1)
    np.testing.assert_array_equal(agent.predict(np.concatenate([far, [0.1, 0.1]]))[0], u)  # variances ignored
    np.testing.assert_array_equal(agent.predict(far.tolist())[0], u)
    wide = np.column_stack([np.stack([far, far]), np.ones((2, 3))])
    np.testing.assert_array_equal(agent.predict(wide)[0], np.stack([u, u]))
    np.testing.assert_array_equal(agent.predict(wide[:, :2])[0], np.stack([u, u]))  # a non-contiguous view
    assert agent.predict(np.empty((0, 2)))[0].shape == (0, 1)
    state = ("anything",)
    assert agent.predict(far, state=state, episode_start=np.ones(1, bool), deterministic=False)[1] is state


# ------------------------------------------------------------------ determinism and copies
@pytest.mark.parametrize("cls", [SDREAgent, LQRAgent])
def test_pickle_and_deepcopy_continue_identically(cls):
    agent = cls(PendulumModel()) if cls is LQRAgent else cls(VanDerPolModel(mu=0.0))
    rng = np.random.default_rng(4)
    target = agent.model.x_target
    x = target + rng.uniform(-2.0, 2.0, (30, 2))
    x[::7, 0] = target[0]  # Van der Pol's fallback points
    x[3], x[4] = [1.5, 1e308], [1e308, -1e308]  # overflowed feedback
    agent.predict(x[:10])
    twins = [pickle.loads(pickle.dumps(agent)), copy.deepcopy(agent)]
    before = agent.diagnostics
    u = agent.predict(x)[0]
    for twin in twins:
        assert twin.diagnostics == before
        np.testing.assert_array_equal(twin.predict(x)[0], u)
        assert twin.diagnostics == agent.diagnostics
    a, b = twins
    for xi in x:
        np.testing.assert_array_equal(a.predict(xi)[0], b.predict(xi)[0])
    assert a.diagnostics == b.diagnostics
    assert a.diagnostics["overflow_steps"] > 0
    if cls is SDREAgent:
        assert a.diagnostics["fallback_steps"] > 0


def test_python_row_agent_deepcopies():
    agent = SDREAgent(unstable_companion())
    x = np.array([[1.0, 0.2], [0.3, -0.1]])
    twin = copy.deepcopy(agent)
    np.testing.assert_array_equal(twin.predict(x)[0], agent.predict(x)[0])
    assert twin.diagnostics == agent.diagnostics == {"fallback_steps": 1, "overflow_steps": 0}


def test_determinism():
    x = PendulumModel().x_target + np.random.default_rng(5).uniform(-3.0, 3.0, (257, 2))
    u1 = SDREAgent(PendulumModel()).predict(x)[0]
    u2 = SDREAgent(PendulumModel()).predict(x.copy())[0]
    np.testing.assert_array_equal(u1, u2)
    agent = SDREAgent(PendulumModel())
    np.testing.assert_array_equal(agent.predict(x)[0], agent.predict(x)[0])


# ------------------------------------------------------------------ for_env (model-level stubs)
@pytest.mark.parametrize("cls", [SDREAgent, LQRAgent])
def test_for_env_reads_the_model_and_action_bounds(cls):
    model = PendulumModel()
    agent = cls.for_env(StubEnv(model))
    assert agent.model is model
    np.testing.assert_array_equal(agent.action_low, -3.0)
    np.testing.assert_array_equal(agent.action_high, 4.0)
    assert -3.0 <= agent.predict(np.array([np.pi + 2.5, 5.0]))[0][0] <= 4.0
    vec = cls.for_env(StubVectorEnv(model))  # one copy's bounds, not the batch space's
    np.testing.assert_array_equal(vec.action_high, 2.0)
    other = VanDerPolModel()
    assert cls.for_env(StubEnv(model), model=other, clip=False).model is other
    with pytest.raises(ValueError, match="SDCModel"):
        cls.for_env(gym.make("Pendulum-v1"))


# ------------------------------------------------------------------ closed loop (model level)
@pytest.mark.parametrize(("model", "x0"), [(PendulumModel(), (np.pi + 0.5, 0.0)), (VanDerPolModel(), (1.0, 1.0))],
                         ids=["pendulum", "vanderpol"])
def test_full_state_sdre_stabilises_the_paper_systems(model, x0):
    """The paper's scenario, full state, 10 s, with process noise on the derivative (model.process_cov)."""
    agent = SDREAgent(model)
    L = np.linalg.cholesky(model.process_cov)
    rng = np.random.default_rng(6)
    x = np.array(x0, dtype=np.float64)
    errs = []
    for _ in range(1000):
        u = agent.predict(x)[0]
        assert abs(u[0]) < model.action_high[0]  # the documented bound does not saturate
        x = model.flow(x, u) + model.dt * (L @ rng.standard_normal(2))
        errs.append(np.linalg.norm(x - model.x_target))
    assert errs[-1] < 0.2 and np.mean(np.square(errs[-200:])) < 0.01
    assert agent.diagnostics == {"fallback_steps": 0, "overflow_steps": 0}


def test_json_safe_makes_strict_json():
    import json

    from agents.evaluation import json_safe

    data = {"a": [1.0, math.nan, math.inf], "b": np.float64(-math.inf), "c": np.arange(2), "d": (0.5,)}
    text = json.dumps(json_safe(data), allow_nan=False)
    assert json.loads(text) == {"a": [1.0, None, None], "b": None, "c": [0, 1], "d": [0.5]}


# ------------------------------------------------------------------ env-level tests
ENV_IDS = ["SDREPendulum-v0", "SDREVanDerPol-v0"]


class OracleObservation(gym.Wrapper):
    """Test helper: observe the true state, read from ``info["state"]``."""

    def __init__(self, env):
        super().__init__(env)
        n = env.unwrapped.model.n_state
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)

    def reset(self, **kwargs):
        _, info = self.env.reset(**kwargs)
        return np.array(info["state"], dtype=np.float64), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        return np.array(info["state"], dtype=np.float64), reward, terminated, truncated, info


def test_env_for_env_with_the_registered_envs():
    import sdre_gym  # noqa: F401  (registers the envs)

    env = gym.make("SDREPendulum-v0")
    agent = SDREAgent.for_env(env)
    assert agent.model is env.unwrapped.model
    np.testing.assert_array_equal(agent.action_high, env.action_space.high)
    u = agent.predict(np.array([np.pi + 2.5, 5.0]))[0]
    assert u.shape == (1,) and env.action_space.contains(u.astype(env.action_space.dtype))
    # regression: mu = 0 is a valid env parameter; the agent constructed for it raised
    vdp = SDREAgent.for_env(gym.make("SDREVanDerPol-v0", mu=0.0))
    np.testing.assert_array_equal(vdp.predict(np.array([0.0, 1.0]))[0], 0.0)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_env_full_state_sdre_stabilises_and_evaluate_reports(env_id):
    import sdre_gym  # noqa: F401

    env = OracleObservation(gym.make(env_id))
    sdre = evaluate(SDREAgent.for_env(env), env, n_episodes=3, seed=10)
    for m in sdre:
        assert m.length == 1000 and not m.terminated
        assert m.final_error < 0.1
        assert math.isfinite(m.settling_time) and m.settling_time < 6.0
        assert m.peak_control < env.action_space.high[0]  # the documented bound does not saturate
        np.testing.assert_allclose(m.cost, -m.episode_return, rtol=1e-9)
    s = summarize(sdre)
    assert s["cost"]["n"] == 3 and s["cost"]["ci95"][0] <= s["cost"]["mean"] <= s["cost"]["ci95"][1]
    lqr = evaluate(LQRAgent.for_env(env), env, n_episodes=3, seed=10)
    assert [m.seed for m in lqr] == [10, 11, 12]
    # the same seeds give the same noise: re-running is bit-identical
    again = evaluate(SDREAgent.for_env(env), env, n_episodes=3, seed=10)
    assert [m.cost for m in again] == [m.cost for m in sdre]


def test_env_evaluate_accepts_a_stable_baselines3_model():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    import sdre_gym  # noqa: F401

    env = OracleObservation(gym.make("SDREVanDerPol-v0"))
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, seed=0, device="cpu")
    out = evaluate(model, env, n_episodes=2, seed=0, max_steps=50)
    assert len(out) == 2 and all(m.length == 50 for m in out)
    assert all(math.isfinite(m.episode_return) for m in out)


def test_env_evaluate_validates_arguments():
    import sdre_gym  # noqa: F401

    env = gym.make("SDREPendulum-v0")
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate(SDREAgent.for_env(env), env, n_episodes=0)
    with pytest.raises(ValueError, match="settle_tol"):
        evaluate(SDREAgent.for_env(env), env, settle_tol=-1.0)
