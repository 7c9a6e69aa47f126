"""Default hyperparameters of the learned baselines: rl-baselines3-zoo's tuned ``Pendulum-v1`` settings.

Source: DLR-RM/rl-baselines3-zoo, ``hyperparams/sac.yml``, ``hyperparams/td3.yml``,
``hyperparams/ppo.yml`` (entry ``Pendulum-v1``) and ``hyperparams/ppo_lstm.yml``
(entry ``PendulumNoVel-v1``, the velocity-free pendulum, for RecurrentPPO). The TD3
entry is the one the zoo trained the published ``sb3/td3-Pendulum-v1`` model with
(its model card lists the same values). Keys the zoo leaves out take
stable-baselines3's own defaults (e.g. SAC: ``buffer_size=1e6``, ``batch_size=256``,
``gamma=0.99``, ``tau=0.005``, ``learning_starts=100``, ``ent_coef="auto"``,
``net_arch=[256, 256]``).

The zoo's ``n_timesteps`` are kept for reference only (the budget is the caller's),
``noise_type``/``noise_std`` become a :class:`~stable_baselines3.common.noise.NormalActionNoise`
and ``n_envs`` the number of training envs. The zoo tuned these for Gymnasium's
``Pendulum-v1`` (``dt = 0.05`` s, 200 steps, action box +-2 N m, swing-up); the
sdre-gym envs run at ``dt = 0.01`` s for 1000 steps and learned agents act in
``[-1, 1]`` (:func:`agents.variants.make_variant_env` rescales), so a per-step
discount of ``0.98`` (TD3) or ``0.9`` (PPO) spans a shorter physical horizon here
(0.5 s and 0.1 s). They are kept as the zoo's on purpose, as the baseline a reader
can look up; override any of them with ``hyperparams={...}``.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

__all__ = [
    "ALGOS",
    "HYPERPARAMS_DIR",
    "ZOO_PENDULUM_V1",
    "ZOO_ONLY_KEYS",
    "default_hyperparams",
    "fit_to_budget",
    "load_zoo_hyperparams",
    "task_hyperparams",
    "zoo_file",
]

#: learned algorithms this module knows, by their lower-case names
ALGOS: tuple[str, ...] = ("sac", "td3", "ppo", "recurrent-ppo")

_PPO_PENDULUM: dict[str, Any] = {
    "n_envs": 4,
    "n_timesteps": 100_000,
    "policy": "MlpPolicy",
    "n_steps": 1024,
    "gae_lambda": 0.95,
    "gamma": 0.9,
    "n_epochs": 10,
    "ent_coef": 0.0,
    "learning_rate": 1e-3,
    "clip_range": 0.2,
    "use_sde": True,
    "sde_sample_freq": 4,
}

#: rl-baselines3-zoo's hyperparameters, per algorithm (see the module docstring for the source)
ZOO_PENDULUM_V1: dict[str, dict[str, Any]] = {
    # sac.yml, Pendulum-v1
    "sac": {"n_timesteps": 20_000, "policy": "MlpPolicy", "learning_rate": 1e-3},
    # td3.yml, Pendulum-v1 (as in the sb3/td3-Pendulum-v1 model card)
    "td3": {
        "n_timesteps": 20_000,
        "policy": "MlpPolicy",
        "gamma": 0.98,
        "buffer_size": 200_000,
        "learning_starts": 10_000,
        "noise_type": "normal",
        "noise_std": 0.1,
        "gradient_steps": -1,
        "train_freq": (1, "episode"),
        "learning_rate": 1e-3,
        "policy_kwargs": {"net_arch": [400, 300]},
    },
    # ppo.yml, Pendulum-v1
    "ppo": dict(_PPO_PENDULUM),
    # ppo_lstm.yml, PendulumNoVel-v1 (sb3-contrib's RecurrentPPO)
    "recurrent-ppo": {**_PPO_PENDULUM, "policy": "MlpLstmPolicy"},
}

#: keys that are not constructor arguments of the algorithm
META_KEYS: tuple[str, ...] = ("n_timesteps", "n_envs", "policy", "noise_type", "noise_std")


def default_hyperparams(algo: str) -> dict[str, Any]:
    """A fresh copy of the zoo's hyperparameters for ``algo`` (``"sac"``, ``"td3"``, ``"ppo"``, ``"recurrent-ppo"``)."""
    key = algo.lower()
    if key not in ZOO_PENDULUM_V1:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {list(ALGOS)}")
    return copy.deepcopy(ZOO_PENDULUM_V1[key])


def fit_to_budget(algo: str, hyperparams: dict[str, Any], total_timesteps: int) -> dict[str, Any]:
    """Adapt hyperparameters to a (small) budget of ``total_timesteps`` env steps; returns a new dict.

    Only what a budget smaller than the zoo's ``n_timesteps`` would break is changed:

    - ``learning_starts`` at most half the budget (TD3's 10 000 random steps would
      otherwise leave nothing to learn from under a 20 000-step budget);
    - ``buffer_size`` at most the budget (it can never hold more, so this only saves memory);
    - PPO: when one rollout (``n_steps * n_envs``) exceeds the budget, ``n_steps`` becomes
      ``budget // n_envs`` rounded down to a multiple of 16 (at least 16); ``batch_size``
      (default 64; RecurrentPPO 128) at most one rollout, and a divisor of it where one >= 8 exists.
      (PPO collects whole rollouts, so it may run up to one rollout past the budget.)

    :param algo: algorithm name.
    :param hyperparams: the full hyperparameter dict (zoo defaults merged with overrides).
    :param total_timesteps: training budget in env steps (summed over the ``n_envs`` envs), >= 1.
    """
    budget = int(total_timesteps)
    if budget < 1:
        raise ValueError(f"total_timesteps must be >= 1, got {total_timesteps!r}")
    hp = copy.deepcopy(hyperparams)
    key = algo.lower()
    if key in ("sac", "td3"):
        if "learning_starts" in hp:
            hp["learning_starts"] = min(int(hp["learning_starts"]), budget // 2)
        else:
            hp["learning_starts"] = min(100, budget // 2)  # SB3's default, capped
        hp["buffer_size"] = min(int(hp.get("buffer_size", 1_000_000)), max(budget, 1))
    elif key in ("ppo", "recurrent-ppo"):
        n_envs = int(hp.get("n_envs", 1))
        n_steps = int(hp.get("n_steps", 2048))
        if n_steps * n_envs > budget:
            n_steps = max(16, (budget // n_envs) // 16 * 16)
        hp["n_steps"] = n_steps
        rollout = n_steps * n_envs
        default_batch = 128 if key == "recurrent-ppo" else 64  # the libraries' defaults
        batch = min(int(hp.get("batch_size", default_batch)), rollout)
        if rollout % batch and math.gcd(batch, rollout) >= 8:
            batch = math.gcd(batch, rollout)  # a divisor of the rollout: no truncated mini-batch
        hp["batch_size"] = batch
    return hp


#: the rl-baselines3-zoo-style YAML files of the tuned settings (one per algorithm)
HYPERPARAMS_DIR: Path = Path(__file__).resolve().parent / "hyperparams"
#: keys of a zoo entry that describe the env, not the algorithm (dropped by :func:`load_zoo_hyperparams`)
ZOO_ONLY_KEYS: tuple[str, ...] = ("env_wrapper", "env_kwargs", "normalize", "callback", "frame_stack",
                                  "vec_env_wrapper", "eval_env_kwargs", "monitor_kwargs")
_ZOO_NAMES = {"sac": "sac", "td3": "td3", "ppo": "ppo", "recurrent-ppo": "ppo_lstm"}


def zoo_file(algo: str, folder: str | Path | None = None) -> Path:
    """The zoo YAML file of ``algo`` (``<folder>/<algo>.yml``; RecurrentPPO: ``ppo_lstm.yml``, the zoo's name)."""
    key = algo.lower()
    if key not in _ZOO_NAMES:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {list(ALGOS)}")
    return Path(folder if folder is not None else HYPERPARAMS_DIR) / f"{_ZOO_NAMES[key]}.yml"


def load_zoo_hyperparams(algo: str, env_id: str, path: str | Path | None = None) -> dict[str, Any]:
    """The hyperparameters of ``env_id`` in a zoo-style YAML file, as :func:`make_model` takes them.

    The env keys (:data:`ZOO_ONLY_KEYS`) are dropped; ``train_freq`` lists become tuples.

    :param algo: ``"sac"``, ``"td3"``, ``"ppo"`` or ``"recurrent-ppo"``.
    :param env_id: the entry.
    :param path: the YAML file (default :func:`zoo_file`).
    :raises ValueError: when the file is missing, not a mapping of mappings, or has no ``env_id`` entry.
    """
    import yaml

    file = Path(path) if path is not None else zoo_file(algo)
    try:
        data = yaml.safe_load(file.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"cannot read hyperparameters from {file}: {exc}") from exc
    if not isinstance(data, dict) or env_id not in data or not isinstance(data[env_id], dict):
        raise ValueError(f"{file} has no mapping entry {env_id!r}")
    hp = {k: copy.deepcopy(v) for k, v in data[env_id].items() if k not in ZOO_ONLY_KEYS}
    if isinstance(hp.get("train_freq"), list):
        hp["train_freq"] = tuple(hp["train_freq"])
    return hp


def task_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """The shipped settings of ``algo`` on ``env_id``: the entry of :func:`zoo_file` (the tuned ones,
    :mod:`scripts.tune_baselines`), or, for an algorithm or env without one, the zoo's ``Pendulum-v1``
    defaults with the task's discount (:mod:`agents.baselines.tasks`)."""
    import yaml

    from agents.baselines.tasks import task_settings

    file = zoo_file(algo)
    if file.exists() and env_id in (yaml.safe_load(file.read_text()) or {}):
        return load_zoo_hyperparams(algo, env_id, file)
    hp = default_hyperparams(algo)
    hp["gamma"] = task_settings(env_id).gamma
    return hp
