"""Learned baselines on the same ``predict()`` interface: stable-baselines3 SAC, TD3, PPO (and RecurrentPPO).

- :mod:`~agents.baselines.hyperparams`: rl-baselines3-zoo's ``Pendulum-v1`` defaults and their fit to a budget.
- :mod:`~agents.baselines.training`: :func:`train_agent`, :func:`save_agent`, :func:`load_agent`.
- :mod:`~agents.baselines.jobs`: agent x variant x seed train-and-evaluate jobs, run through joblib or Ray.
- :mod:`~agents.baselines.vec_env`: :class:`NativeVecEnv`, a stable-baselines3 ``VecEnv`` over the
  native vector env (imported on first use of the name: it needs stable-baselines3).

Importing this package does not import torch or stable-baselines3; the functions do, when called.
"""

from agents.baselines.hyperparams import ALGOS, ZOO_PENDULUM_V1, default_hyperparams, fit_to_budget
from agents.baselines.jobs import BACKENDS, EpisodeRecorder, Job, model_cache_path, run_job, run_jobs
from agents.baselines.training import (
    TrainResult,
    algo_class,
    load_agent,
    load_metadata,
    make_model,
    save_agent,
    torch_threads,
    train_agent,
)

__all__ = [
    "ALGOS",
    "NativeVecEnv",
    "BACKENDS",
    "ZOO_PENDULUM_V1",
    "EpisodeRecorder",
    "Job",
    "TrainResult",
    "algo_class",
    "default_hyperparams",
    "fit_to_budget",
    "load_agent",
    "load_metadata",
    "make_model",
    "model_cache_path",
    "run_job",
    "run_jobs",
    "save_agent",
    "torch_threads",
    "train_agent",
]


def __getattr__(name: str) -> object:
    """``NativeVecEnv`` on first use (importing it imports stable-baselines3 and torch)."""
    if name == "NativeVecEnv":
        from agents.baselines.vec_env import NativeVecEnv

        return NativeVecEnv
    raise AttributeError(f"module 'agents.baselines' has no attribute {name!r}")
