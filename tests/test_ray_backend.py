"""The Ray backend of agents.baselines.jobs.run_jobs, on a local one-CPU Ray instance."""

from __future__ import annotations

import pytest

ray = pytest.importorskip(
    "ray", reason="ray is not installed (pip install 'sdre-gym[ray]'); the Ray backend is optional"
)

from agents.baselines.jobs import Job, run_job, run_jobs  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    if ray.is_initialized():  # pragma: no cover - another test left one running
        ray.shutdown()
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


def test_ray_backend_runs_jobs_like_local(local_ray) -> None:
    jobs = [Job("sdre", "sdre-kf", n_episodes=2, eval_seed=5), Job("lqr", "oracle", n_episodes=1, eval_seed=5)]
    remote = run_jobs(jobs, backend="ray", progress=False)
    assert ray.is_initialized(), "run_jobs must leave a Ray instance it did not start running"
    assert [r["name"] for r in remote] == ["sdre/sdre-kf", "lqr/oracle"]  # job order, whatever finished first
    for job, res in zip(jobs, remote, strict=True):
        local = run_job(job)
        assert [e["cost"] for e in res["episodes"]] == [e["cost"] for e in local["episodes"]]
        assert [e["seed"] for e in res["episodes"]] == [5, 6][: job.n_episodes]


def test_ray_backend_trains_a_tiny_learned_agent(local_ray) -> None:
    pytest.importorskip("stable_baselines3", reason="needs stable-baselines3 (extra 'rl')")
    (res,) = run_jobs([Job("ppo", "oracle", budget=64, n_episodes=1, eval_seed=3)], backend="ray", progress=False)
    assert res["train_time"] > 0 and not res["cached"]
    assert res["episodes"][0]["seed"] == 3 and res["episodes"][0]["length"] >= 1
