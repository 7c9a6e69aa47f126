"""The estimator interface shared by every filter, the registry, and the paper systems' closed loop.

Each filter's own equations are tested against references in test_continuous_filters.py,
test_ukf.py and test_particle_filter.py; this file checks what every filter promises alike.
"""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import sdre_gym  # noqa: F401  (registers the envs)
from agents import SDREAgent
from sdre_gym.estimators import (
    ESTIMATORS,
    Estimator,
    SDREKalmanFilter,
    estimator_key,
    make_estimator,
    paper_tuning,
)
from sdre_gym.models import PendulumModel, VanDerPolModel

REPO_ROOT = Path(__file__).resolve().parents[1]
NAMES = list(ESTIMATORS)
ENV_IDS = {"pendulum": "SDREPendulum-v0", "vanderpol": "SDREVanDerPol-v0"}
MEAS_VAR = 0.01  # the envs' measurement-noise variance


@pytest.mark.parametrize("name", NAMES)
def test_bad_inputs_raise_clear_errors(name: str) -> None:
    model = PendulumModel()
    est = make_estimator(name, model)
    with pytest.raises(RuntimeError, match="reset"):
        est.update(np.zeros(1), np.zeros(1))
    with pytest.raises(RuntimeError, match="reset"):
        _ = est.mean
    with pytest.raises(ValueError, match="mean must have shape"):
        est.reset(np.zeros(3), np.eye(2))
    with pytest.raises(ValueError, match="mean must be finite"):
        est.reset([np.nan, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="cov must be positive semi-definite"):
        est.reset(np.zeros(2), [[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="cov must be symmetric"):
        est.reset(np.zeros(2), [[1.0, 0.5], [0.0, 1.0]])
    est.reset([np.pi, 0.0], np.eye(2))
    with pytest.raises(ValueError, match=r"u must have shape \(1,\)"):
        est.update(np.zeros(2), np.zeros(1))
    with pytest.raises(ValueError, match=r"u must have shape \(1,\)"):
        est.update(0.0, np.zeros(1))
    with pytest.raises(ValueError, match="u must be finite"):
        est.update([np.inf], np.zeros(1))
    with pytest.raises(ValueError, match="u must be a real numeric array"):
        est.update(["a"], np.zeros(1))
    with pytest.raises(ValueError, match="u must be real"):
        est.update(np.array([1.0 + 1.0j]), np.zeros(1))
    with pytest.raises(ValueError, match=r"y must have shape \(1,\)"):
        est.update(np.zeros(1), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="y must not be infinite"):
        est.update(np.zeros(1), [-np.inf])
    with pytest.raises(ValueError, match="active is for batches"):
        est.update(np.zeros(1), np.zeros(1), active=np.ones(1, dtype=bool))
    with pytest.raises(ValueError, match="mask needs a batch"):
        est.reset([np.pi, 0.0], np.eye(2), mask=np.ones(1, dtype=bool))
    assert est.diagnostics["steps"] == 0  # nothing above advanced the filter
    strict = make_estimator(name, model, nan_policy="raise")
    strict.reset([np.pi, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="nan_policy='raise'"):
        strict.update(np.zeros(1), [np.nan])
    assert strict.diagnostics["steps"] == strict.diagnostics["missing_measurements"] == 0  # rejected: not counted
    with pytest.raises(ValueError, match="process_cov must be positive semi-definite"):
        make_estimator(name, model, process_cov=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="meas_cov must be positive definite"):
        make_estimator(name, model, meas_cov=0.0)
    with pytest.raises(ValueError, match=r"process_cov must have shape \(2, 2\)"):
        make_estimator(name, model, process_cov=np.eye(3))
    with pytest.raises(ValueError, match="nan_policy"):
        make_estimator(name, model, nan_policy="ignore")
    with pytest.raises(ValueError, match="model must be an sdre_gym.models.SDCModel"):
        make_estimator(name, object())


@pytest.mark.parametrize("name", NAMES)
def test_one_env_and_a_batch_share_one_class_and_agree(name: str) -> None:
    """The vector env's estimator is the single env's class, and a batch of one prior equals the single
    filter, step for step (a batch copy is the same computation)."""
    single = gym.make("SDREPendulum-v0", estimator=name)
    vector = gym.make_vec("SDREPendulum-v0", num_envs=8, estimator=name)
    assert type(vector.estimator) is type(single.get_wrapper_attr("estimator"))
    single.close()
    vector.close()
    model = VanDerPolModel()
    one, many = make_estimator(name, model), make_estimator(name, model)
    x0 = np.array([0.3, -0.2])
    one.reset(x0, 0.5 * np.eye(2), seed=3)
    many.reset(np.tile(x0, (3, 1)), 0.5 * np.eye(2), seed=[np.random.SeedSequence(3)] * 3)
    rng = np.random.default_rng(0)
    for k in range(30):
        u, y = rng.normal(size=1), np.array([0.3 * np.cos(0.1 * k)]) + 0.1 * rng.normal(size=1)
        a = one.update(u, y)
        b = many.update(np.tile(u, (3, 1)), np.tile(y, (3, 1)))
        for i in range(3):
            np.testing.assert_array_equal(b[i], a)
    assert many.cov.shape == (3, 2, 2) and one.cov.shape == (2, 2)
    assert many.diagnostics["steps"].tolist() == [30, 30, 30] and one.diagnostics["steps"] == 30


@pytest.mark.parametrize("name", NAMES)
def test_estimators_pickle_and_continue_bit_for_bit(name: str) -> None:
    est = make_estimator(name, PendulumModel())
    est.reset([np.pi + 0.2, 0.0], 0.1 * np.eye(2), seed=5)
    u, y = np.array([0.5]), np.array([np.pi + 0.1])
    est.update(u, y)
    clone = pickle.loads(pickle.dumps(est))
    for _ in range(10):
        np.testing.assert_array_equal(est.update(u, y), clone.update(u, y))
    np.testing.assert_array_equal(est.cov, clone.cov)


def test_update_time_and_totals_come_from_the_estimator() -> None:
    est = SDREKalmanFilter(PendulumModel())
    est.reset([np.pi, 0.0], np.eye(2))
    for _ in range(5):
        est.update(np.zeros(1), np.array([np.pi]))
    est.update(np.zeros(1), np.array([np.nan]))
    # the first call (compilation in a fresh process) is kept apart from the timing of the rest
    assert est.update_calls == 5 and est.update_seconds > 0.0 and est.first_update_seconds > 0.0
    est.reset([np.pi, 0.0], np.eye(2))
    est.update(np.zeros(1), np.array([np.pi]))
    assert est.totals()["steps"] == 7 and est.totals()["missing_measurements"] == 1
    assert est.diagnostics["steps"] == 1


def test_registry_names_and_paper_tuning() -> None:
    model = PendulumModel()
    assert isinstance(make_estimator("SDRE_KF", model), SDREKalmanFilter)
    assert estimator_key("sdrekf") == "sdre-kf"
    with pytest.raises(ValueError, match="unknown estimator 'kf'"):
        make_estimator("kf", model)
    with pytest.raises(ValueError, match="name must be a string"):
        estimator_key(3)
    assert all(issubclass(cls, Estimator) and cls.name == key for key, cls in ESTIMATORS.items())
    t = paper_tuning("SDREPendulum-v0", "pf")
    np.testing.assert_array_equal(t["process_cov"], 0.1 * np.eye(2))
    np.testing.assert_array_equal(t["meas_cov"], [[0.1]])
    assert t["n_particles"] == 500
    assert "n_particles" not in paper_tuning("vanderpol", "ekf")
    assert paper_tuning("vanderpol", "pf", n_particles=50)["n_particles"] == 50
    with pytest.raises(ValueError, match="system"):
        paper_tuning("cartpole")
    with pytest.raises(ValueError, match="unknown estimator"):
        paper_tuning("pendulum", "kf")


def test_the_library_does_not_import_filterpy() -> None:
    code = (
        "import sys, numpy as np\n"
        "import sdre_gym, sdre_gym.estimators, sdre_gym.wrappers\n"
        "from sdre_gym.estimators import make_estimator, ESTIMATORS\n"
        "from sdre_gym.models import PendulumModel\n"
        "for name in ESTIMATORS:\n"
        "    f = make_estimator(name, PendulumModel()); f.reset([np.pi, 0.0], np.eye(2), seed=0)\n"
        "    f.update(np.zeros(1), np.array([np.pi]))\n"
        "assert 'filterpy' not in sys.modules, 'filterpy imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO_ROOT)


# ------------------------------------------------------------ paper systems, closed loop
def _closed_loop(env_id: str, name: str, seeds: int, steps: int, tuned: bool, prior_mean=None):
    """SDRE control on the estimate for ``seeds`` runs at once (the vector env, copy i = seed i):
    per-step estimation errors ``(seeds, T, n)`` and NEES ``(seeds, T)``."""
    kwargs = paper_tuning(env_id, name) if tuned else {}
    venv = gym.make_vec(env_id, num_envs=seeds, rng="per-env", max_episode_steps=steps + 1, estimator=name,
                        estimator_kwargs=kwargs)
    if prior_mean is not None:
        from sdre_gym.vector_wrappers import EstimatedVectorObservation

        venv = EstimatedVectorObservation(venv.env, name, estimator_kwargs=kwargs, prior_mean=prior_mean)
    agent = SDREAgent.for_env(venv)
    obs, _ = venv.reset(seed=0)
    n = obs.shape[1]
    err, nees = np.empty((seeds, steps, n)), np.empty((seeds, steps))
    for k in range(steps):
        obs, _, terminated, _, info = venv.step(agent.predict(obs)[0])
        assert not terminated.any()
        e = info["estimation_error"]
        err[:, k] = e
        nees[:, k] = np.einsum("ni,ni->n", e, np.linalg.solve(info["estimate_cov"], e[..., None])[..., 0])
    venv.close()
    return err, nees


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("system", list(ENV_IDS))
def test_paper_systems_closed_loop_accuracy(system: str, name: str) -> None:
    """The paper's scenario and tuning, 20 seeds, 10 s: after the 2 s start-up every filter's MSE of the
    measured state is at least 10x below the measurement-noise variance, and below it over the whole run
    (the pendulum's prior is the true state: 10x below there too)."""
    err, _ = _closed_loop(ENV_IDS[system], name, 20, 1000, tuned=True)
    mse_settled = (err[:, 200:, 0] ** 2).mean()
    mse_full = (err[:, :, 0] ** 2).mean()
    assert mse_settled < MEAS_VAR / 10, (system, name, mse_settled)
    assert mse_full < MEAS_VAR, (system, name, mse_full)
    if system == "pendulum":
        assert mse_full < MEAS_VAR / 10, (system, name, mse_full)


@pytest.mark.parametrize("name", ["sdre-kf", "ekf", "pf", "ukf"])
def test_vanderpol_from_the_mean_initial_state_is_10x_below_the_noise(name: str) -> None:
    """With the paper's eq. (11) prior x_hat(0) = E[x(0)] = (1, 1), every filter's full-run MSE of x1,
    20 seeds, 10 s, is at least 10x below the measurement-noise variance."""
    err, _ = _closed_loop("SDREVanDerPol-v0", name, 20, 1000, tuned=True, prior_mean=[1.0, 1.0])
    assert (err[:, :, 0] ** 2).mean() < MEAS_VAR / 10, name


@pytest.mark.parametrize("name", NAMES)
def test_matched_filters_are_consistent(name: str) -> None:
    """With the env's true noise levels (the defaults), every filter's time-averaged NEES is near n = 2
    (10 seeds, after the first 2 s; the SDRE-KF's covariance is its ARE solution, which near the upright
    is the steady-state Kalman-Bucy covariance)."""
    _, nees = _closed_loop("SDREPendulum-v0", name, 10, 1000, tuned=False)
    assert 1.5 < nees[:, 200:].mean() < 2.7, (name, nees[:, 200:].mean())
