"""Train, save and load stable-baselines3 agents on any sdre-gym env and observation variant.

torch, stable-baselines3 and sb3-contrib are imported inside the functions, so
``import agents`` stays cheap and works without them (``pip install "sdre-gym[rl]"``).

Example::

    from agents.baselines import train_agent, load_agent
    from agents.variants import make_variant_env
    from agents import evaluate

    result = train_agent("sac", "SDREPendulum-v0", "sdre-kf", total_timesteps=20_000, seed=0,
                         save_path="results/sac-sdre-kf.zip")
    env = make_variant_env("SDREPendulum-v0", "sdre-kf")        # rescaled actions, as in training
    metrics = evaluate(result.model, env, n_episodes=30, seed=1000)
    same = load_agent("results/sac-sdre-kf.zip")                  # a pickle: trusted files only
"""

from __future__ import annotations

import contextlib
import json
import math
import platform
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.baselines.hyperparams import ALGOS, META_KEYS, default_hyperparams, fit_to_budget
from agents.variants import make_variant_env

__all__ = [
    "EvalCurveCallback",
    "TrainResult",
    "algo_class",
    "load_agent",
    "load_cached",
    "load_metadata",
    "make_model",
    "save_agent",
    "torch_threads",
    "train_agent",
]

_PICKLE_WARNING = (
    "stable-baselines3 model files are Python pickles (inside a zip): loading one can run arbitrary code. "
    "Open only files you trust, e.g. ones you trained yourself."
)
_pickle_warned = False


@dataclass
class TrainResult:
    """A trained agent and how it was trained.

    :ivar model: the stable-baselines3 model (``predict()`` interface).
    :ivar algo: ``"sac"``, ``"td3"``, ``"ppo"`` or ``"recurrent-ppo"``.
    :ivar env_id: the env it was trained on.
    :ivar variant: the observation variant (:func:`agents.variants.make_variant_env`).
    :ivar seed: the training seed.
    :ivar total_timesteps: the budget in env steps.
    :ivar train_time: wall time of ``learn`` in s.
    :ivar hyperparams: the hyperparameters used (zoo defaults, overrides, budget fit).
    :ivar path: where it was saved, or ``None``.
    """

    model: Any
    algo: str
    env_id: str
    variant: str
    seed: int
    total_timesteps: int
    train_time: float
    hyperparams: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def steps_per_second(self) -> float:
        """Training throughput in env steps per wall-clock second."""
        return self.total_timesteps / self.train_time if self.train_time > 0 else math.inf

    def metadata(self) -> dict[str, Any]:
        """JSON-able description (everything but the model)."""
        return {
            "algo": self.algo,
            "env_id": self.env_id,
            "variant": self.variant,
            "seed": self.seed,
            "total_timesteps": self.total_timesteps,
            "train_time": self.train_time,
            "steps_per_second": self.steps_per_second,
            "hyperparams": _jsonable(self.hyperparams),
        }


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=repr))


def algo_class(algo: str) -> type:
    """The stable-baselines3 (or sb3-contrib) class of ``algo``; imports it.

    :param algo: ``"sac"``, ``"td3"``, ``"ppo"`` or ``"recurrent-ppo"`` (needs ``sb3-contrib``).
    """
    key = algo.lower()
    if key not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {list(ALGOS)}")
    if key == "recurrent-ppo":
        try:
            from sb3_contrib import RecurrentPPO
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise ImportError("algo 'recurrent-ppo' needs sb3-contrib: pip install sb3-contrib") from exc
        return RecurrentPPO
    import stable_baselines3 as sb3

    return {"sac": sb3.SAC, "td3": sb3.TD3, "ppo": sb3.PPO}[key]


@contextlib.contextmanager
def torch_threads(n_threads: int) -> Iterator[None]:
    """Run the ``with`` block on ``n_threads`` torch threads and restore the earlier count after it.

    A policy's float32 sums are taken in an order that depends on the thread count, so a model evaluated
    again gives the same J to the last digit only on the thread count it was first evaluated on (the
    comparison's jobs use 1).
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(int(n_threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _set_threads(n_threads: int | None) -> None:
    if n_threads is not None:
        import torch

        torch.set_num_threads(int(n_threads))


def _progress_callback(total: int, desc: str) -> Any:
    """A tqdm progress bar over env steps as a stable-baselines3 callback (``None`` without tqdm)."""
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm is in the rl extra
        return None
    from stable_baselines3.common.callbacks import BaseCallback

    class _TqdmCallback(BaseCallback):
        def _on_training_start(self) -> None:
            self._bar = tqdm(total=total, desc=desc, unit="step", leave=False, dynamic_ncols=True)
            self._seen = 0

        def _on_step(self) -> bool:
            self._bar.update(self.num_timesteps - self._seen)
            self._seen = self.num_timesteps
            return True

        def _on_training_end(self) -> None:
            self._bar.close()

    return _TqdmCallback()


class EvalCurveCallback:
    """Evaluate the model every ``every`` training steps: a learning curve, and a hook to stop early.

    A factory of a stable-baselines3 callback (:meth:`sb3`), kept free of SB3 at import time.
    At every ``every``-th agent step (summed over the training envs) and at the end, the model is
    run deterministically on ``n_episodes`` episodes of ``env_fn()`` seeded ``seed, seed + 1, ...``
    (:func:`agents.evaluate`); the point ``{"steps", "env_steps", "J", "J_se", "success"}`` is
    appended to :attr:`curve`, with ``J = -return`` (the evaluation env's unscaled cost) and
    ``env_steps = steps * action_repeat``. ``on_eval(point)`` returning ``False`` stops training
    (``stopped`` becomes true), e.g. a pruned tuning trial.

    :param env_fn: builds the evaluation env (unscaled rewards).
    :param every: evaluation period in agent steps, >= 1.
    :param n_episodes: episodes per evaluation, >= 1.
    :param seed: first evaluation seed.
    :param action_repeat: env steps per agent step (for ``env_steps``).
    :param success_tol: an episode succeeds when not terminated with ``final_error <= success_tol``.
    :param on_eval: optional hook, called with each point.
    """

    def __init__(self, env_fn: Callable[[], Any], every: int, n_episodes: int, seed: int, *,
                 action_repeat: int = 1, success_tol: float = 0.2,
                 on_eval: Callable[[dict[str, Any]], bool | None] | None = None) -> None:
        if int(every) < 1 or int(n_episodes) < 1:
            raise ValueError(f"every and n_episodes must be >= 1, got {every!r}, {n_episodes!r}")
        self.env_fn, self.every, self.n_episodes, self.seed = env_fn, int(every), int(n_episodes), int(seed)
        self.action_repeat, self.success_tol, self.on_eval = int(action_repeat), float(success_tol), on_eval
        self.curve: list[dict[str, Any]] = []
        self.stopped = False

    def evaluate(self, model: Any, steps: int) -> dict[str, Any]:
        """Evaluate ``model`` now and append the point to :attr:`curve`."""
        from agents.evaluation import evaluate

        env = self.env_fn()
        metrics = evaluate(model, env, n_episodes=self.n_episodes, seed=self.seed)
        env.close()
        J = np.array([-m.episode_return for m in metrics])
        ok = [not m.terminated and m.final_error <= self.success_tol for m in metrics]
        point = {"steps": int(steps), "env_steps": int(steps) * self.action_repeat, "J": float(J.mean()),
                 "J_se": float(J.std(ddof=1) / math.sqrt(len(J))) if len(J) > 1 else math.nan,
                 "success": float(np.mean(ok))}
        self.curve.append(point)
        return point

    def sb3(self) -> Any:
        """The stable-baselines3 ``BaseCallback`` that calls :meth:`evaluate`."""
        from stable_baselines3.common.callbacks import BaseCallback

        outer = self

        class _Callback(BaseCallback):
            def _on_training_start(self) -> None:
                self._next = outer.every

            def _on_step(self) -> bool:
                if self.num_timesteps < self._next:
                    return True
                self._next += outer.every
                point = outer.evaluate(self.model, self.num_timesteps)
                if outer.on_eval is not None and outer.on_eval(point) is False:
                    outer.stopped = True
                    return False
                return True

        return _Callback()


def make_model(
    algo: str,
    env: Any,
    *,
    seed: int = 0,
    hyperparams: dict[str, Any] | None = None,
    verbose: int = 0,
    device: str = "cpu",
) -> Any:
    """Build an untrained stable-baselines3 model with the zoo's defaults.

    :param algo: ``"sac"``, ``"td3"``, ``"ppo"`` or ``"recurrent-ppo"``.
    :param env: a Gymnasium env or stable-baselines3 VecEnv (actions best in ``[-1, 1]``).
    :param seed: seeds Python, numpy, torch and the env through stable-baselines3.
    :param hyperparams: the complete hyperparameters (as from :func:`default_hyperparams`, possibly
        fitted with :func:`fit_to_budget`); ``None``: the zoo's, unfitted. Meta keys (``policy``,
        ``n_envs``, ``n_timesteps``, ``noise_type``, ``noise_std``) are interpreted, the rest
        go to the algorithm's constructor.
    :param verbose: stable-baselines3's verbosity.
    :param device: torch device (``"cpu"``: these small MLPs gain nothing from a GPU).
    """
    hp = default_hyperparams(algo) if hyperparams is None else dict(hyperparams)
    policy = hp.get("policy", "MlpPolicy")
    kwargs = {k: v for k, v in hp.items() if k not in META_KEYS}
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    noise_type = hp.get("noise_type")
    if noise_type is not None:
        from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

        m = int(np.prod(env.action_space.shape))
        sigma = float(hp.get("noise_std", 0.1)) * np.ones(m)
        if noise_type == "normal":
            kwargs["action_noise"] = NormalActionNoise(mean=np.zeros(m), sigma=sigma)
        elif noise_type == "ornstein-uhlenbeck":
            kwargs["action_noise"] = OrnsteinUhlenbeckActionNoise(mean=np.zeros(m), sigma=sigma)
        else:
            raise ValueError(f"noise_type must be 'normal' or 'ornstein-uhlenbeck', got {noise_type!r}")
    cls = algo_class(algo)
    return cls(policy, env, seed=int(seed), verbose=verbose, device=device, **kwargs)


def train_agent(
    algo: str,
    env_id: str,
    variant: str,
    total_timesteps: int,
    *,
    seed: int = 0,
    hyperparams: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    variant_kwargs: dict[str, Any] | None = None,
    progress_bar: bool = True,
    save_path: str | Path | None = None,
    n_threads: int | None = 1,
    verbose: int = 0,
    device: str = "cpu",
    callback: Any = None,
) -> TrainResult:
    """Train a stable-baselines3 agent on ``make_variant_env(env_id, variant)`` (actions rescaled to ``[-1, 1]``).

    :param algo: ``"sac"``, ``"td3"``, ``"ppo"`` or ``"recurrent-ppo"`` (sb3-contrib).
    :param env_id: registered env id, e.g. ``"SDREPendulum-v0"``.
    :param variant: observation variant (``"raw"``, ``"stack-4"``, ``"sdre-kf"``, ``"ekf"``, ``"pf"``,
        ``"ukf"``, ``"oracle"``).
    :param total_timesteps: training budget in env steps (summed over the training envs), >= 1.
    :param seed: training seed; env ``i`` of ``n_envs`` is reset with ``seed + i`` (stable-baselines3's
        ``make_vec_env``), network initialisation and exploration noise are seeded with ``seed``.
    :param hyperparams: overrides of the zoo defaults (:data:`~agents.baselines.hyperparams.ZOO_PENDULUM_V1`),
        merged key by key; then :func:`~agents.baselines.hyperparams.fit_to_budget` applies.
    :param env_kwargs: forwarded to ``gym.make`` (env and model keywords).
    :param variant_kwargs: forwarded to :func:`~agents.variants.make_variant_env`
        (``estimator_kwargs``, ``include_covariance``).
    :param progress_bar: show a tqdm bar over env steps (stderr).
    :param save_path: save the model there (``.zip``) with a ``.json`` sidecar of :meth:`TrainResult.metadata`.
    :param n_threads: ``torch.set_num_threads`` for this process (1: small MLPs train faster on one
        thread, and parallel jobs do not oversubscribe the cores); ``None`` leaves it alone.
    :param verbose: stable-baselines3's verbosity.
    :param device: torch device.
    :param callback: a stable-baselines3 callback (or list) run during ``learn`` besides the progress bar,
        e.g. :meth:`EvalCurveCallback.sb3`.
    :returns: a :class:`TrainResult`.
    """
    from stable_baselines3.common.env_util import make_vec_env

    key = algo.lower()
    budget = int(total_timesteps)
    if budget < 1:
        raise ValueError(f"total_timesteps must be >= 1, got {total_timesteps!r}")
    _set_threads(n_threads)
    hp = default_hyperparams(key)
    hp.update(hyperparams or {})
    hp = fit_to_budget(key, hp, budget)
    env_kwargs = dict(env_kwargs or {})
    variant_kwargs = dict(variant_kwargs or {})
    env_fn: Callable[[], Any] = lambda: make_variant_env(  # noqa: E731
        env_id, variant, rescale_action=True, **variant_kwargs, **env_kwargs
    )
    vec_env = make_vec_env(env_fn, n_envs=int(hp.get("n_envs", 1)), seed=int(seed))
    model = make_model(key, vec_env, seed=seed, hyperparams=hp, verbose=verbose, device=device)
    bar = _progress_callback(budget, f"{key}/{variant}/seed{seed}") if progress_bar else None
    extra = [] if callback is None else (list(callback) if isinstance(callback, list | tuple) else [callback])
    callbacks = [c for c in (bar, *extra) if c is not None]
    t0 = time.perf_counter()
    model.learn(total_timesteps=budget, callback=callbacks or None)
    train_time = time.perf_counter() - t0
    vec_env.close()
    result = TrainResult(
        model=model, algo=key, env_id=env_id, variant=variant, seed=int(seed), total_timesteps=budget,
        train_time=train_time, hyperparams=hp,
    )
    if save_path is not None:
        result.path = save_agent(model, save_path, result.metadata())
    return result


def _zip_path(path: str | Path) -> Path:
    p = Path(path)
    return p if p.suffix == ".zip" else p.with_name(p.name + ".zip")


def save_agent(model: Any, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
    """Save a stable-baselines3 model to ``path`` (``.zip`` added if missing) and its metadata beside it.

    :param model: the model.
    :param path: target file; parent folders are created.
    :param metadata: JSON-able dict written to ``<path without .zip>.json`` (``algo`` is needed by
        :func:`load_agent` to pick the class; it is filled in from the model when missing).
    :returns: the ``.zip`` path written.
    """
    import hashlib
    import os

    zpath = _zip_path(path)
    zpath.parent.mkdir(parents=True, exist_ok=True)
    tmp = zpath.with_name(f".{zpath.stem}.tmp{os.getpid()}.zip")
    model.save(tmp)
    meta = dict(metadata or {})
    meta["zip_sha256"] = hashlib.sha256(tmp.read_bytes()).hexdigest()
    if "algo" not in meta:
        name = type(model).__name__.lower()
        meta["algo"] = "recurrent-ppo" if name == "recurrentppo" else name
    import stable_baselines3

    versions = {"stable_baselines3": stable_baselines3.__version__, "python": platform.python_version()}
    meta.setdefault("versions", versions)
    # the model first, then its sidecar: a sidecar exists only beside the complete model it describes
    os.replace(tmp, zpath)
    side = zpath.with_suffix(".json")
    side_tmp = side.with_name(f".{side.name}.tmp{os.getpid()}")
    side_tmp.write_text(json.dumps(_jsonable(meta), indent=2))
    os.replace(side_tmp, side)
    return zpath


def load_cached(path: str | Path) -> tuple[Any, dict[str, Any]] | None:
    """A model saved by :func:`save_agent` and its metadata, or ``None`` when it cannot be trusted.

    ``None`` (with a warning that names the file and the reason) when the zip or its sidecar is
    missing, unreadable, truncated or damaged: the sidecar must be valid JSON with ``algo`` and
    the zip's SHA-256, and the zip must match that hash and load. The caller then retrains.
    """
    import hashlib
    import zipfile

    zpath = _zip_path(path)
    side = zpath.with_suffix(".json")
    if not zpath.exists() and not side.exists():
        return None
    try:
        meta = json.loads(side.read_text())
        if not isinstance(meta, dict) or "algo" not in meta or "zip_sha256" not in meta:
            raise ValueError("sidecar lacks 'algo' or 'zip_sha256'")
        if hashlib.sha256(zpath.read_bytes()).hexdigest() != meta["zip_sha256"]:
            raise ValueError("the zip does not match the SHA-256 in its sidecar (truncated or changed)")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = algo_class(str(meta["algo"])).load(zpath, device="cpu")
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, RuntimeError) as exc:
        warnings.warn(f"cached model {zpath} is unusable ({type(exc).__name__}: {exc}); retraining it",
                      UserWarning, stacklevel=2)
        return None
    return model, meta


def load_metadata(path: str | Path) -> dict[str, Any]:
    """The JSON sidecar written by :func:`save_agent` (a plain JSON file: safe to read)."""
    return json.loads(_zip_path(path).with_suffix(".json").read_text())


def load_agent(path: str | Path, *, algo: str | None = None, env: Any = None, device: str = "cpu") -> Any:
    """Load a stable-baselines3 model saved by :func:`save_agent` (or any SB3 ``.zip`` with ``algo`` given).

    **Security: stable-baselines3 files are pickles.** Loading one can execute
    arbitrary code; open trusted files only (a one-time warning says so too).

    :param path: the ``.zip`` file (the suffix may be left out).
    :param algo: the algorithm; default: read from the ``.json`` sidecar.
    :param env: optional env to attach (needed only to continue training).
    :param device: torch device.
    :returns: the model, ready for ``predict``.
    """
    global _pickle_warned
    if not _pickle_warned:
        warnings.warn(_PICKLE_WARNING, UserWarning, stacklevel=2)
        _pickle_warned = True
    zpath = _zip_path(path)
    if algo is None:
        try:
            algo = load_metadata(zpath)["algo"]
        except (FileNotFoundError, KeyError) as exc:
            raise ValueError(f"no algo given and no readable metadata beside {zpath}; pass algo=...") from exc
    return algo_class(str(algo)).load(zpath, env=env, device=device)
