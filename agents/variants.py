"""Observation variants: one env-building function for every agent and every kind of observation.

:func:`make_variant_env` builds an sdre-gym env and wraps its observation so that
model-based agents (SDRE, LQR) and learned agents (stable-baselines3) can be run
and compared on exactly the same information:

================  ==========================================================================  ==========
variant           observation                                                                 shape
================  ==========================================================================  ==========
``"raw"``         the env's noisy measurement ``y_k`` (first state only)                     ``(p,)``
``"stack-k"``     the last ``k`` measurements, oldest first (``k`` an integer >= 1; the      ``(k p,)``
                  first observation of an episode is repeated to fill the stack)
``"sdre-kf"``,    the state estimate of :class:`sdre_gym.wrappers.EstimatedObservation`      ``(n,)``
``"ekf"``,        with that estimator (``include_covariance=True`` appends the variances;
``"pf"``,         ``info`` gains ``"estimation_error"`` and ``"estimate_cov"``)
``"ukf"``,
``"dekf"``
``"oracle"``      the **true** state ``info["state"]``: not available to a real controller,   ``(n,)``
                  an upper bound on what any estimator can give
================  ==========================================================================  ==========

The SDRE and LQR agents need a state, so they run on the estimator variants and on
``"oracle"``; learned agents run on all of them (:func:`variants_for`).

**Action scaling.** The env's action bounds are physical (+-50 N m for the
pendulum, +-20 for Van der Pol). With ``rescale_action=True`` (the default, for
learned agents) the outermost wrapper is Gymnasium's
:class:`~gymnasium.wrappers.RescaleAction` to ``[-1, 1]``, the symmetric
well-scaled box stable-baselines3's SAC/TD3/PPO expect; the estimator inside
still sees the applied physical action (``info["action"]``), and
:func:`agents.evaluate` still reports control effort in physical units.
Model-based agents compute physical actions: build their env with
``rescale_action=False`` (``SDREAgent.for_env`` reads its action bounds from the
env, so on a rescaled env it would clip its torque to +-1 and the wrapper would
then multiply it by 50).

**Task settings.** ``max_action`` sets the env's physical action bound through the
model keyword of the system (:data:`MAX_ACTION_KEYWORDS`: the pendulum's
``max_torque``, Van der Pol's ``max_action``), for every agent alike, model-based
ones included. ``action_repeat=k`` (:class:`ActionRepeat`) holds each action for
``k`` env steps (the agent acts every ``k dt``; an estimator inside still updates at
every env step), and ``reward_scale`` (:class:`ScaleReward`) multiplies the rewards
the agent learns from. Evaluation envs keep ``reward_scale=1``: their return is the
unscaled ``-J`` (``J`` the quadratic cost of the episode), with or without action repeat.
"""

from __future__ import annotations

import re
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation, FrameStackObservation, RescaleAction

__all__ = [
    "ESTIMATOR_VARIANTS",
    "MAX_ACTION_KEYWORDS",
    "ActionRepeat",
    "ScaleReward",
    "VARIANTS",
    "OracleObservation",
    "StackedMeasurements",
    "is_state_variant",
    "make_variant_env",
    "max_action_kwargs",
    "parse_variant",
    "variants_for",
]

#: variants whose observation is a state estimate from :class:`sdre_gym.wrappers.EstimatedObservation`
ESTIMATOR_VARIANTS: tuple[str, ...] = ("sdre-kf", "ekf", "pf", "ukf", "dekf")
#: the canonical variant names (``"stack-4"`` stands for any ``"stack-k"``)
VARIANTS: tuple[str, ...] = ("raw", "stack-4", "sdre-kf", "ekf", "pf", "ukf", "oracle")
#: agents that need a state observation (estimate or true state)
MODEL_BASED_AGENTS: tuple[str, ...] = ("sdre", "lqr")
#: the model keyword of each registered system that sets its symmetric physical action bound
MAX_ACTION_KEYWORDS: dict[str, str] = {"SDREPendulum-v0": "max_torque", "SDREVanDerPol-v0": "max_action"}

_STACK = re.compile(r"^stack-([0-9]+)$")


def parse_variant(variant: str) -> tuple[str, int | None]:
    """Split a variant name into its kind and parameter.

    :param variant: ``"raw"``, ``"stack-k"``, one of :data:`ESTIMATOR_VARIANTS` or ``"oracle"``.
    :returns: ``(kind, k)``: ``("stack", k)`` for ``"stack-k"``, ``(variant, None)`` otherwise.
    :raises ValueError: for an unknown name or ``k < 1``.
    """
    if not isinstance(variant, str):
        raise ValueError(f"variant must be a string, got {variant!r}")
    match = _STACK.match(variant)
    if match:
        k = int(match.group(1))
        if k < 1:
            raise ValueError(f"stack size must be an integer >= 1, got {variant!r}")
        return "stack", k
    if variant in ("raw", "oracle", *ESTIMATOR_VARIANTS):
        return variant, None
    raise ValueError(
        f"unknown observation variant {variant!r}; expected 'raw', 'stack-k' (k >= 1), "
        f"one of {list(ESTIMATOR_VARIANTS)} or 'oracle'"
    )


def is_state_variant(variant: str) -> bool:
    """Whether the variant observes a state (an estimate or the true state), as SDRE/LQR need."""
    kind, _ = parse_variant(variant)
    return kind in ESTIMATOR_VARIANTS or kind == "oracle"


def variants_for(agent: str, variants: list[str] | tuple[str, ...]) -> list[str]:
    """The variants of ``variants`` an agent can run on (SDRE/LQR: state variants only).

    :param agent: ``"sdre"``, ``"lqr"`` or a learned algorithm name.
    :param variants: candidate variant names.
    """
    for v in variants:
        parse_variant(v)  # validates every name
    if agent.lower() in MODEL_BASED_AGENTS:
        return [v for v in variants if is_state_variant(v)]
    return list(variants)


class OracleObservation(gym.Wrapper):
    """Observation = the true state ``info["state"]`` ``(n,)``: an upper bound, not a real sensor.

    The env's ``info`` is passed through unchanged (it has no ``"estimation_error"``:
    there is no estimator). The observation space is the model's safe-region box
    ``[state_low, state_high]`` (``env.unwrapped.model``), or unbounded without a model.

    :param env: an env whose ``reset`` and ``step`` report the true state in ``info["state"]``.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        model = getattr(env.unwrapped, "model", None)
        if model is not None:
            low = np.asarray(model.state_low, dtype=np.float64)
            high = np.asarray(model.state_high, dtype=np.float64)
        else:
            n = int(np.asarray(env.unwrapped.state).shape[0])
            low, high = np.full(n, -np.inf), np.full(n, np.inf)
        self.observation_space = spaces.Box(low, high, shape=low.shape, dtype=np.float64)

    @staticmethod
    def _state(info: dict[str, Any]) -> np.ndarray:
        if "state" not in info:
            raise KeyError("OracleObservation needs the true state in info['state']")
        return np.array(info["state"], dtype=np.float64)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        _, info = self.env.reset(**kwargs)
        return self._state(info), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        _, reward, terminated, truncated, info = self.env.step(action)
        return self._state(info), reward, terminated, truncated, info


def StackedMeasurements(env: gym.Env, k: int) -> gym.Env:
    """The last ``k`` observations, flattened to ``(k * p,)``, oldest first.

    Gymnasium's :class:`~gymnasium.wrappers.FrameStackObservation` (the stack is
    filled with the first observation of each episode) followed by
    :class:`~gymnasium.wrappers.FlattenObservation`.

    :param env: env with a ``Box`` observation space ``(p,)``.
    :param k: stack size, >= 1.
    """
    if int(k) != k or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    return FlattenObservation(FrameStackObservation(env, int(k), padding_type="reset"))


class ActionRepeat(gym.Wrapper):
    """Hold each action for ``k`` env steps: one agent step = ``k`` env steps (``k dt`` s).

    The reward of an agent step is the sum of its env steps' rewards (so the return is the
    env's); the episode ends at the first env step that terminates or truncates (the rest of
    the repeat is not run). The observation and ``info`` are those of the last env step run.
    ``info["repeat_steps"]`` is the number of env steps run.

    :param env: the env.
    :param k: repeat count, an integer >= 1 (1: a plain pass-through).
    """

    def __init__(self, env: gym.Env, k: int) -> None:
        super().__init__(env)
        if isinstance(k, bool) or int(k) != k or k < 1:
            raise ValueError(f"action_repeat must be an integer >= 1, got {k!r}")
        self.k = int(k)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        total, steps = 0.0, 0
        while True:
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            steps += 1
            if terminated or truncated or steps == self.k:
                break
        info = dict(info)
        info["repeat_steps"] = steps
        return obs, total, terminated, truncated, info


class ScaleReward(gym.RewardWrapper):
    """Multiply every reward by ``scale`` (a finite number > 0): what the agent learns from, not what is reported.

    :param env: the env.
    :param scale: the factor.
    """

    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        if isinstance(scale, bool) or not isinstance(scale, int | float) or not (0 < scale < float("inf")):
            raise ValueError(f"reward_scale must be a finite number > 0, got {scale!r}")
        self.scale = float(scale)

    def reward(self, reward: Any) -> float:
        return float(reward) * self.scale


def max_action_kwargs(env_id: str, max_action: float | None) -> dict[str, float]:
    """The env keyword that sets the physical action bound ``max_action`` of ``env_id`` (``{}`` for ``None``).

    :raises ValueError: for an env id without a known bound keyword (:data:`MAX_ACTION_KEYWORDS`),
        or a bound that is not a finite number > 0.
    """
    if max_action is None:
        return {}
    if env_id not in MAX_ACTION_KEYWORDS:
        raise ValueError(f"max_action: no action-bound keyword known for {env_id!r}; "
                         f"known: {sorted(MAX_ACTION_KEYWORDS)} (pass the model keyword in env_kwargs instead)")
    value = float(max_action)
    if not (0 < value < float("inf")):
        raise ValueError(f"max_action must be a finite number > 0, got {max_action!r}")
    return {MAX_ACTION_KEYWORDS[env_id]: value}


def make_variant_env(
    env_id: str,
    variant: str,
    *,
    rescale_action: bool = True,
    estimator_kwargs: dict[str, Any] | None = None,
    include_covariance: bool = False,
    max_action: float | None = None,
    action_repeat: int = 1,
    reward_scale: float = 1.0,
    **env_kwargs: Any,
) -> gym.Env:
    """Build ``gym.make(env_id, **env_kwargs)`` with the observation variant ``variant``.

    Wrapper order, inside out: the env (with ``gym.make``'s ``TimeLimit``), the
    observation wrapper of the variant, :class:`ActionRepeat` (``action_repeat > 1``),
    :class:`ScaleReward` (``reward_scale != 1``), then ``RescaleAction(-1, 1)`` when
    ``rescale_action``.

    :param env_id: a registered id, e.g. ``"SDREPendulum-v0"`` (``import sdre_gym`` registers them).
    :param variant: ``"raw"``, ``"stack-k"``, ``"sdre-kf"``, ``"ekf"``, ``"pf"``, ``"ukf"``, ``"dekf"`` or ``"oracle"``
        (see the module docstring).
    :param rescale_action: map the action box to ``[-1, 1]`` (for learned agents; model-based
        agents need ``False``, they compute physical actions).
    :param estimator_kwargs: keywords of the estimator (estimator variants only).
    :param include_covariance: append the estimate's variances to the observation (estimator variants only).
    :param max_action: the symmetric physical action bound (the system's model keyword of
        :data:`MAX_ACTION_KEYWORDS`); ``None``: the env's default.
    :param action_repeat: env steps per agent step (:class:`ActionRepeat`), >= 1.
    :param reward_scale: factor on the rewards (:class:`ScaleReward`), > 0 (evaluation: 1).
    :param env_kwargs: forwarded to ``gym.make`` (env and model keywords, ``max_episode_steps``,
        ``initial_state_cov``, ...).
    :returns: the wrapped env.
    """
    kind, k = parse_variant(variant)
    bound = max_action_kwargs(env_id, max_action)
    clash = sorted(set(bound) & set(env_kwargs))
    if clash:
        raise ValueError(f"max_action and env keyword {clash[0]!r} both set the action bound; give one")
    env_kwargs = {**env_kwargs, **bound}
    if isinstance(action_repeat, bool) or int(action_repeat) != action_repeat or action_repeat < 1:
        raise ValueError(f"action_repeat must be an integer >= 1, got {action_repeat!r}")
    if kind not in ESTIMATOR_VARIANTS and (estimator_kwargs or include_covariance):
        raise ValueError(f"estimator_kwargs and include_covariance apply to estimator variants only, not {variant!r}")
    import sdre_gym  # noqa: F401  (registers the env ids)

    env = gym.make(env_id, **env_kwargs)
    if kind == "stack":
        env = StackedMeasurements(env, int(k))  # type: ignore[arg-type]
    elif kind == "oracle":
        env = OracleObservation(env)
    elif kind in ESTIMATOR_VARIANTS:
        from sdre_gym.wrappers import EstimatedObservation

        env = EstimatedObservation(
            env, kind, include_covariance=include_covariance, estimator_kwargs=estimator_kwargs
        )
    if action_repeat > 1:
        env = ActionRepeat(env, int(action_repeat))
    if reward_scale != 1.0:
        env = ScaleReward(env, reward_scale)
    if rescale_action:
        space = env.action_space
        bounded = isinstance(space, spaces.Box) and bool(np.all(np.isfinite(space.low) & np.isfinite(space.high)))
        if not bounded:
            raise ValueError(f"rescale_action needs a bounded Box action space, got {space}")
        env = RescaleAction(env, -np.ones(space.shape), np.ones(space.shape))
    return env
