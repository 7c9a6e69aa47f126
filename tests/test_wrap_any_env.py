"""The worked example scripts/wrap_any_env.py: every estimator tracks a user's env from f and h alone."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "wrap_any_env.py"


def load_script():
    spec = importlib.util.spec_from_file_location("wrap_any_env", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("seed", [0, 1])
def test_every_estimator_converges_on_a_foreign_env(seed: int, capsys: pytest.CaptureFixture) -> None:
    script = load_script()
    results = script.main(seed=seed)
    assert set(results) == {"sdre-kf", "ekf", "pf", "ukf"}
    noise_var = script.MEAS_STD**2
    for name, res in results.items():
        mse_x1, mse_x2 = res["mse_after_2s"]
        # measured (seeds 0-3): x1 2.4e-4 .. 9.2e-4, x2 4.5e-4 .. 3.4e-3 (SDRE-KF the largest)
        assert mse_x1 < noise_var / 5, (name, mse_x1)
        assert mse_x2 < noise_var, (name, mse_x2)
        assert abs(res["final_error"][0]) < 0.3, (name, res["final_error"])
    assert "MSE after 2 s" in capsys.readouterr().out


def test_the_example_env_has_no_model() -> None:
    script = load_script()
    env = script.NoisyDuffing()
    assert not hasattr(env, "model") and not hasattr(env.unwrapped, "prior_mean")


def test_readme_shows_the_script_verbatim() -> None:
    readme = (SCRIPT.parents[1] / "README.md").read_text()
    block = readme.split("<!-- wrap-any-env:start -->")[1].split("<!-- wrap-any-env:end -->")[0]
    code = block.split("```python\n")[1].split("```")[0]
    body = SCRIPT.read_text().split('"""', 2)[2].replace("from __future__ import annotations\n\n", "").strip()
    assert code.strip() == body


def test_the_pendulum_v1_recipe_holds_gymnasiums_pendulum_upright(capsys: pytest.CaptureFixture) -> None:
    """Gymnasium's own Pendulum-v1, only a noisy wrapped angle observed, SDRE on the SDRE-KF estimate
    within the env's ±2 N m: no episode falls (the final angle stays within 0.3 rad of upright)."""
    final = load_script().pendulum_v1(seeds=6)
    assert max(final) < 0.3, final
    assert "Pendulum-v1" in capsys.readouterr().out


def test_every_estimator_tracks_pendulum_v1_from_a_noisy_angle() -> None:
    """Pendulum-v1 with only its wrapped angle observed (sd 0.05 rad), small random torques, from the env's
    whole start range (it swings and turns over): the SDRE-KF, the DEKF and the PF, each with the model's own
    noise, track within 2x the UKF's RMS angle error (the continuous-time EKF refuses a map, by design). The
    SDRE-KF's gain is solved at the estimate's SDC matrices, which must not count the whole turns of the
    env's unwrapped angle: before that was fixed its error was 0.7 rad RMS here."""
    import gymnasium as gym

    import sdre_gym

    rms = load_script().track_pendulum_v1(seeds=3)
    assert rms["ukf"] < 0.05, rms
    assert all(rms[name] <= 2.0 * rms["ukf"] for name in ("sdre-kf", "dekf", "pf")), rms
    with pytest.raises(ValueError, match="continuous-time filter"):
        sdre_gym.make_estimated("Pendulum-v1", estimator="ekf")
    with pytest.raises(ValueError, match="env_id must be one of"):
        sdre_gym.make_estimated("CartPole-v1")
    with pytest.raises(ValueError, match="observe must be one of"):
        sdre_gym.make_estimated("Pendulum-v1", observe="speed")
    assert isinstance(gym.make("Pendulum-v1"), gym.Env)


def cart_pole_model():
    """A cart-pole with a continuous force, written as a user would: x = (cart position, speed, pole angle
    from upright, angular speed), u = (force in N,); the cart position and the angle are measured."""
    import numpy as np

    from sdre_gym.models import ODEModel

    g, m_cart, m_pole, half = 9.8, 1.0, 0.1, 0.5
    total = m_cart + m_pole

    def f(x, u):
        pos_dot, th, th_dot = x[1], x[2], x[3]
        s, c = np.sin(th), np.cos(th)
        tmp = (u[0] + m_pole * half * th_dot**2 * s) / total
        th_acc = (g * s - c * tmp) / (half * (4.0 / 3.0 - m_pole * c**2 / total))
        x_acc = tmp - m_pole * half * th_acc * c / total
        return np.array([pos_dot, x_acc, th_dot, th_acc])

    return ODEModel(f, lambda x: np.array([x[0], x[2]]), n_state=4, n_action=1, n_obs=2, dt=0.02,
                    process_cov=1e-4 * np.eye(4), meas_cov=np.diag([1e-4, 1e-4]), Q=np.diag([1.0, 1.0, 10.0, 1.0]),
                    R=0.1, action_low=-20.0, action_high=20.0)


@pytest.mark.parametrize("name", ["sdre-kf", "ekf", "dekf", "ukf", "pf"])
def test_a_user_cart_pole_balances_under_sdre_on_every_estimate(name: str) -> None:
    """A 4-state cart-pole from f and h alone: every filter estimates it and SDRE control on the estimate
    brings a 0.1 rad tilt back upright (simulated with the model's own flow and noise)."""
    import numpy as np

    from agents import SDREAgent
    from sdre_gym.estimators import make_estimator

    model = cart_pole_model()
    est = make_estimator(name, model, **({"n_particles": 500} if name == "pf" else {}))
    agent = SDREAgent(model)
    rng = np.random.default_rng(0)
    x = np.array([0.0, 0.0, 0.1, 0.0])
    xhat = est.reset(np.zeros(4), np.diag([0.01, 0.01, 0.04, 0.01]), seed=0)
    for _ in range(150):  # 3 s
        u, _ = agent.predict(xhat)
        x = model.flow(x, u) + model.dt * 1e-2 * rng.standard_normal(4)
        y = model.h(x) + 1e-2 * rng.standard_normal(2)
        xhat = est.update(u, y)
    assert abs(x[2]) < 0.05 and abs(x[3]) < 0.2, (name, x)
    assert np.abs(xhat - x).max() < 0.1, (name, xhat - x)
