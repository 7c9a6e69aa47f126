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
