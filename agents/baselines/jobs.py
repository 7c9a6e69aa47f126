"""Train-and-evaluate jobs (one agent x observation variant x seed each), run in parallel.

A :class:`Job` names an agent (``"sdre"``, ``"lqr"`` or a learned algorithm), an
observation variant and a training seed. :func:`run_job` trains the learned
agent (or loads it from the cache, keyed by env, algorithm, variant, seed and
budget), then evaluates it with :func:`agents.evaluate` on ``n_episodes``
episodes seeded ``eval_seed, eval_seed + 1, ...``. sdre-gym envs draw their
noise independently of the actions, so every job with the same ``eval_seed``
sees the same noise realisations: the results can be compared pairwise.

:func:`run_jobs` runs many jobs through joblib's local process pool (``"loky"``,
the default), in this process (``"sequential"``), or on a Ray cluster
(``"ray"``). Ray support needs only core Ray (``pip install "sdre-gym[ray]"``, i.e.
``ray``): do not install ``ray[rllib]``, which pins an older Gymnasium than
sdre-gym needs. The cluster's nodes need sdre-gym (with its ``rl`` extra)
installed, as the jobs import ``agents`` and ``sdre_gym`` there.

Every job limits torch to one thread (``torch.set_num_threads(1)``): these small
networks train faster on one thread than on two, and parallel jobs do not fight
over the cores.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from agents.evaluation import evaluate
from agents.variants import MODEL_BASED_AGENTS, is_state_variant, make_variant_env, parse_variant

__all__ = ["BACKENDS", "EpisodeRecorder", "Job", "cache_key", "code_digest", "model_cache_path", "run_job", "run_jobs"]

#: execution backends of :func:`run_jobs`
BACKENDS: tuple[str, ...] = ("loky", "sequential", "ray")


@dataclass
class Job:
    """One agent x variant x seed: train (learned agents) and evaluate.

    :ivar agent: ``"sdre"``, ``"lqr"``, ``"sac"``, ``"td3"``, ``"ppo"`` or ``"recurrent-ppo"``.
    :ivar variant: observation variant (:func:`agents.variants.make_variant_env`); SDRE/LQR need a
        state variant (an estimator or ``"oracle"``).
    :ivar env_id: registered env id.
    :ivar seed: training seed (model-based agents are deterministic and ignore it).
    :ivar budget: training budget in env steps (learned agents; ignored otherwise).
    :ivar n_episodes: evaluation episodes, >= 1.
    :ivar eval_seed: evaluation episode ``i`` is reset with ``eval_seed + i``.
    :ivar env_kwargs: forwarded to ``gym.make`` for training and evaluation.
    :ivar variant_kwargs: forwarded to ``make_variant_env`` (``estimator_kwargs``, ``include_covariance``).
    :ivar hyperparams: overrides of the zoo hyperparameters (learned agents).
    :ivar cache_dir: folder of cached models (``None``: train, do not save).
    :ivar n_trajectories: evaluation episodes whose trajectories are returned.
    :ivar progress_bar: show the training progress bar.
    :ivar train_kwargs: keywords of ``make_variant_env`` for the training env only (e.g. ``reward_scale``,
        ``initial_state_cov``), on top of ``variant_kwargs`` and ``env_kwargs``.
    :ivar curve_every: a learning-curve point every this many agent steps (0: none);
        :class:`~agents.baselines.training.EvalCurveCallback` on ``curve_episodes`` episodes seeded from
        ``curve_seed`` (not the evaluation seeds).
    :ivar success_tol: success band on the final state error (state units), for the curve's success rate.
    """

    agent: str
    variant: str
    env_id: str = "SDREPendulum-v0"
    seed: int = 0
    budget: int = 0
    n_episodes: int = 10
    eval_seed: int = 1000
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    variant_kwargs: dict[str, Any] = field(default_factory=dict)
    hyperparams: dict[str, Any] | None = None
    cache_dir: str | None = None
    n_trajectories: int = 1
    progress_bar: bool = False
    train_kwargs: dict[str, Any] = field(default_factory=dict)
    curve_every: int = 0
    curve_episodes: int = 5
    curve_seed: int = 2000
    success_tol: float = 0.2

    def __post_init__(self) -> None:
        self.agent = self.agent.lower()
        parse_variant(self.variant)
        if self.is_model_based and not is_state_variant(self.variant):
            raise ValueError(f"agent {self.agent!r} needs a state variant (an estimator or 'oracle'), "
                             f"not {self.variant!r}")
        if not self.is_model_based and int(self.budget) < 1:
            raise ValueError(f"learned agent {self.agent!r} needs a training budget >= 1, got {self.budget!r}")
        if int(self.n_episodes) < 1:
            raise ValueError(f"n_episodes must be >= 1, got {self.n_episodes!r}")

    @property
    def is_model_based(self) -> bool:
        """SDRE or LQR (nothing to train)."""
        return self.agent in MODEL_BASED_AGENTS

    @property
    def name(self) -> str:
        """Short label, e.g. ``"sac/sdre-kf/seed0"`` or ``"sdre/oracle"``."""
        return f"{self.agent}/{self.variant}" if self.is_model_based else f"{self.agent}/{self.variant}/seed{self.seed}"


#: the source files whose content is part of every cache key: the simulator, the models, the estimators
#: and the wrappers (a change to any of them retrains instead of reusing a model trained on other dynamics)
_KEYED_SOURCES: tuple[str, ...] = ("envs", "models", "estimators", "wrappers.py", "vector_wrappers.py",
                                   "kernels.py", "riccati.py")
_source_digest: str | None = None


def code_digest() -> str:
    """``sdre_gym.__version__`` and a SHA-256 over the env, model, estimator and wrapper sources (16 hex digits)."""
    global _source_digest
    if _source_digest is None:
        import sdre_gym

        root = Path(sdre_gym.__file__).resolve().parent
        h = hashlib.sha256(str(getattr(sdre_gym, "__version__", "unknown")).encode())
        for name in _KEYED_SOURCES:
            target = root / name
            files = sorted(target.rglob("*.py")) if target.is_dir() else [target]
            for f in files:
                if f.exists():
                    h.update(str(f.relative_to(root)).encode())
                    h.update(f.read_bytes())
        _source_digest = h.hexdigest()[:16]
    return _source_digest


def cache_key(job: Job) -> dict[str, Any]:
    """Everything a cached model depends on: the library version and source digest (:func:`code_digest`),
    the algorithm, env, variant, seed, budget and every training setting."""
    import sdre_gym

    return {"version": str(getattr(sdre_gym, "__version__", "unknown")), "code": code_digest(),
            "agent": job.agent, "env_id": job.env_id, "variant": job.variant, "seed": int(job.seed),
            "budget": int(job.budget), "hyperparams": job.hyperparams, "env_kwargs": job.env_kwargs,
            "variant_kwargs": job.variant_kwargs, "train_kwargs": job.train_kwargs,
            "curve": [int(job.curve_every), int(job.curve_episodes), int(job.curve_seed), float(job.success_tol)]}


def model_cache_path(job: Job) -> Path | None:
    """Where the trained model of ``job`` is cached:
    ``<cache_dir>/<env_id>/<algo>-<variant>-seed<s>-budget<b>-<hash>.zip``.

    ``<hash>`` is a short hash of :func:`cache_key` (library version, source digest, every
    setting), so a changed setting or changed env/estimator code never reuses a stale model.
    ``None`` for model-based agents or without a ``cache_dir``.
    """
    if job.cache_dir is None or job.is_model_based:
        return None
    name = f"{job.agent}-{job.variant}-seed{int(job.seed)}-budget{int(job.budget)}"
    digest = hashlib.sha1(json.dumps(cache_key(job), sort_keys=True, default=repr).encode()).hexdigest()[:12]
    return Path(job.cache_dir) / job.env_id / f"{name}-{digest}.zip"


class EpisodeRecorder(gym.Wrapper):
    """Keeps the trajectories of the first ``n_keep`` episodes and times ``env.step``.

    Put it outermost. Per kept episode it records the time ``t`` (s), the true state
    ``info["state"]`` ``(T + 1, n)``, the applied physical action ``info["action"]``
    ``(T, m)`` and the observation the agent saw ``(T + 1, d)``. ``step_time`` is the mean
    wall time of one inner ``step`` (simulation, estimator, wrappers), in s.

    :param env: the env to record.
    :param n_keep: episodes to keep (0: only time the steps).
    """

    def __init__(self, env: gym.Env, n_keep: int = 1) -> None:
        super().__init__(env)
        self.n_keep = int(n_keep)
        self.trajectories: list[dict[str, list]] = []
        self._current: dict[str, list] | None = None
        self._step_time = 0.0
        self._steps = 0

    @property
    def step_time(self) -> float:
        """Mean wall time of one inner ``step`` in s (``nan`` before the first step)."""
        return self._step_time / self._steps if self._steps else math.nan

    def _record(self, obs: Any, info: dict[str, Any]) -> None:
        if self._current is None:
            return
        self._current["t"].append(float(info.get("t", math.nan)))
        if "state" in info:
            self._current["state"].append(np.asarray(info["state"], dtype=np.float64).tolist())
        self._current["obs"].append(np.asarray(obs, dtype=np.float64).ravel().tolist())

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._current = None
        if len(self.trajectories) < self.n_keep:
            self._current = {"seed": kwargs.get("seed"), "t": [], "state": [], "action": [], "obs": []}
            self.trajectories.append(self._current)
        self._record(obs, info)
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        t0 = time.perf_counter()
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._step_time += time.perf_counter() - t0
        self._steps += 1
        if self._current is not None:
            self._current["action"].append(np.asarray(info.get("action", action), dtype=np.float64).ravel().tolist())
        self._record(obs, info)
        return obs, reward, terminated, truncated, info


def _make_agent(job: Job) -> tuple[Any, gym.Env, dict[str, Any]]:
    """The agent, its evaluation env and training facts (``train_time``, ``cached``, ``model_path``)."""
    if job.is_model_based:
        from agents.sdre import LQRAgent, SDREAgent

        env = make_variant_env(job.env_id, job.variant, rescale_action=False, **job.variant_kwargs, **job.env_kwargs)
        cls = SDREAgent if job.agent == "sdre" else LQRAgent
        return cls.for_env(env), env, {"train_time": 0.0, "cached": False, "model_path": None, "curve": []}

    from agents.baselines.training import EvalCurveCallback, load_cached, train_agent

    path = model_cache_path(job)
    cached = load_cached(path) if path is not None else None
    if cached is not None:
        model, meta = cached
        facts = {"train_time": float(meta.get("train_time", math.nan)), "cached": True,
                 "curve": meta.get("curve", [])}
    else:
        eval_env = lambda: make_variant_env(  # noqa: E731
            job.env_id, job.variant, rescale_action=True, **job.variant_kwargs, **job.env_kwargs)
        curve = None
        if job.curve_every:
            repeat = int(job.variant_kwargs.get("action_repeat", 1))
            curve = EvalCurveCallback(eval_env, job.curve_every, job.curve_episodes, job.curve_seed,
                                      action_repeat=repeat, success_tol=job.success_tol)
        train_env_kwargs = {k: v for k, v in job.train_kwargs.items() if k not in _VARIANT_KEYS}
        train_variant_kwargs = {k: v for k, v in job.train_kwargs.items() if k in _VARIANT_KEYS}
        result = train_agent(
            job.agent, job.env_id, job.variant, job.budget, seed=job.seed, hyperparams=job.hyperparams,
            env_kwargs={**job.env_kwargs, **train_env_kwargs},
            variant_kwargs={**job.variant_kwargs, **train_variant_kwargs}, progress_bar=job.progress_bar,
            callback=None if curve is None else curve.sb3(),
        )
        model = result.model
        if curve is not None and (not curve.curve or curve.curve[-1]["steps"] < result.total_timesteps):
            curve.evaluate(model, result.total_timesteps)
        facts = {"train_time": result.train_time, "cached": False, "curve": [] if curve is None else curve.curve}
        if path is not None:
            from agents.baselines.training import save_agent

            save_agent(model, path, {**result.metadata(), "curve": facts["curve"], "cache_key": cache_key(job)})
    facts["model_path"] = str(path) if path is not None else None
    env = make_variant_env(job.env_id, job.variant, rescale_action=True, **job.variant_kwargs, **job.env_kwargs)
    return model, env, facts


#: keywords of ``make_variant_env`` itself (the rest of ``train_kwargs`` goes to ``gym.make``)
_VARIANT_KEYS: tuple[str, ...] = ("max_action", "action_repeat", "reward_scale", "estimator_kwargs",
                                  "include_covariance")


def run_job(job: Job | dict[str, Any]) -> dict[str, Any]:
    """Train (or load) and evaluate one job.

    :param job: a :class:`Job` or the dict of its fields.
    :returns: a JSON-able dict: the job's fields, ``name``, ``train_time`` (s; 0 for model-based,
        from the cache's metadata when ``cached``), ``cached``, ``model_path``, ``episodes``
        (:meth:`~agents.evaluation.EpisodeMetrics.as_dict` each), ``step_time`` (mean env
        step incl. the estimator, s), ``eval_time`` (s), ``trajectories``, ``x_target`` (the model's
        target state, ``None`` without a model) and, for SDRE/LQR,
        ``diagnostics`` (e.g. Riccati ``fallback_steps``).
    """
    if isinstance(job, dict):
        job = Job(**job)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        if not job.is_model_based:
            raise
    agent, env, facts = _make_agent(job)
    recorder = EpisodeRecorder(env, n_keep=job.n_trajectories)
    t0 = time.perf_counter()
    metrics = evaluate(agent, recorder, n_episodes=job.n_episodes, seed=job.eval_seed)
    eval_time = time.perf_counter() - t0
    model = getattr(env.unwrapped, "model", None)
    x_target = None if model is None else np.asarray(model.x_target, dtype=np.float64).tolist()
    env.close()
    out: dict[str, Any] = asdict(job)
    out.update(facts)
    out.update({
        "name": job.name,
        "episodes": [m.as_dict() for m in metrics],
        "step_time": recorder.step_time,
        "eval_time": eval_time,
        "trajectories": recorder.trajectories,
        "x_target": x_target,
    })
    if hasattr(agent, "diagnostics"):
        out["diagnostics"] = dict(agent.diagnostics)
    return json.loads(json.dumps(out, default=repr))


def _indexed(index: int, job: Job | dict[str, Any]) -> tuple[int, dict[str, Any]]:
    return index, run_job(job)


def _iter_loky(jobs: list[Job], n_jobs: int) -> Iterator[tuple[int, dict[str, Any]]]:
    from joblib import Parallel, delayed

    parallel = Parallel(n_jobs=n_jobs, backend="loky", return_as="generator_unordered")
    yield from parallel(delayed(_indexed)(i, job) for i, job in enumerate(jobs))


def _iter_ray(jobs: list[Job], n_jobs: int, address: str | None) -> Iterator[tuple[int, dict[str, Any]]]:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError('backend "ray" needs Ray: pip install "sdre-gym[ray]" (core ray, not ray[rllib])') from exc
    started = False
    if not ray.is_initialized():
        init_kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is None:
            init_kwargs["num_cpus"] = int(n_jobs)  # a local instance with n_jobs worker slots
        else:
            init_kwargs["address"] = address
        ray.init(**init_kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_indexed)
        pending = [remote.remote(i, asdict(job)) for i, job in enumerate(jobs)]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


def run_jobs(
    jobs: list[Job],
    *,
    backend: str = "loky",
    n_jobs: int = 2,
    address: str | None = None,
    progress: bool = True,
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run jobs in parallel and return their results in the order of ``jobs``.

    :param jobs: the jobs (longest first gives the best packing; this function keeps the given order).
    :param backend: ``"loky"`` (joblib local processes, default), ``"sequential"`` (this process)
        or ``"ray"`` (a Ray cluster; core ``ray`` only, not ``ray[rllib]``, which pins an older Gymnasium).
    :param n_jobs: parallel local processes (``"loky"``), or the CPUs of a local Ray instance
        started here (``"ray"`` without ``address``). Each job uses one core.
    :param address: Ray cluster address (e.g. ``"ray://head:10001"`` or ``"auto"``); ``None`` starts a
        local Ray instance unless one is already initialised (which is then used and left running).
    :param progress: a tqdm bar over finished jobs (stderr).
    :param on_result: called with each result as it arrives (e.g. to log it).
    :returns: :func:`run_job`'s dicts, in job order.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    if int(n_jobs) < 1:
        raise ValueError(f"n_jobs must be >= 1, got {n_jobs!r}")
    jobs = list(jobs)
    if backend == "sequential" or (backend == "loky" and int(n_jobs) == 1):
        it: Iterator[tuple[int, dict[str, Any]]] = ((i, run_job(job)) for i, job in enumerate(jobs))
    elif backend == "loky":
        it = _iter_loky(jobs, int(n_jobs))
    else:
        it = _iter_ray(jobs, int(n_jobs), address)
    bar = None
    if progress:
        try:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(jobs), desc=f"jobs ({backend})", unit="job", dynamic_ncols=True)
        except ImportError:  # pragma: no cover
            bar = None
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    try:
        for i, res in it:
            results[i] = res
            if on_result is not None:
                on_result(res)
            if bar is not None:
                bar.set_postfix_str(res["name"], refresh=False)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return [r for r in results if r is not None]
