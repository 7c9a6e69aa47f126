"""Wrappers: turn a partially observed env into one whose observation is a state estimate.

:class:`EstimatedObservation` runs an :class:`~sdre_gym.estimators.Estimator` beside any Gymnasium env
whose observation is a measurement ``y (p,)`` and whose action is a Box ``(m,)``::

    env = gym.make("SDREPendulum-v0")                 # obs = noisy angle (1,)
    env = EstimatedObservation(env, "sdre-kf")        # obs = SDRE-KF estimate (2,)

    env = MyEnv()                                     # any env, with a model of it
    env = EstimatedObservation(env, ParticleFilter(model, seed=0), prior_mean=m0, prior_cov=P0)

:func:`make_estimated_env` builds and wraps in one call; it is the entry point behind
``gym.make("SDREPendulum-v0", estimator="sdre-kf")``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sdre_gym.envs.base import psd_factor
from sdre_gym.estimators import Estimator, make_estimator
from sdre_gym.models.base import SDCModel
from sdre_gym.validation import as_finite_array, check_covariance

__all__ = ["EstimatedObservation", "NoisyObservation", "make_estimated", "make_estimated_env", "with_estimator",
           "EstimatorWrapper", "check_flag", "applied_action", "ESTIMATOR_SPAWN_KEY", "NOISE_SPAWN_KEY"]


def check_flag(value: Any, name: str) -> bool:
    """``value`` as a bool: ``True``/``False`` (or numpy bools) only; a string such as ``"no"`` is refused.

    :raises ValueError: naming ``name`` for anything else.
    """
    if isinstance(value, bool | np.bool_):
        return bool(value)
    raise ValueError(f"{name} must be True or False, got {value!r}")


def applied_action(action: Any, info: dict[str, Any], low: np.ndarray, high: np.ndarray, shape: tuple) -> np.ndarray:
    """The action the env applied, ``shape`` float64: ``info["action"]`` where the env reports it (the
    sdre-gym envs do: the clipped action), else ``action`` clipped to ``[low, high]``."""
    applied = info.get("action")
    if applied is not None:
        if type(applied) is np.ndarray and applied.dtype == np.float64 and applied.shape == shape:
            return applied
        return np.asarray(applied, dtype=np.float64).reshape(shape)
    return np.minimum(np.maximum(np.asarray(action, dtype=np.float64).reshape(shape), low), high)


#: spawn key of the estimator's generator, ``SeedSequence(seed, spawn_key=(ESTIMATOR_SPAWN_KEY,))``, apart
#: from ``env.np_random``'s ``SeedSequence(seed)``
ESTIMATOR_SPAWN_KEY = 0x5D7E
#: spawn key of :class:`NoisyObservation`'s own generator: ``SeedSequence(seed, spawn_key=(NOISE_SPAWN_KEY,))``
NOISE_SPAWN_KEY = 0x5D7F


class EstimatorWrapper:
    """What :class:`EstimatedObservation` and :class:`~sdre_gym.vector_wrappers.EstimatedVectorObservation`
    share: the estimator's set-up from a name or an instance, the checks of the env's spaces, the observation."""

    estimator: Estimator
    include_covariance: bool

    def _attach(self, env: Any, estimator: str | Estimator, include_covariance: bool,
                estimator_kwargs: dict[str, Any] | None, model: SDCModel | None = None, vector: bool = False,
                ) -> spaces.Box:
        """Set ``estimator``, ``include_covariance`` and the action bounds, checking ``env``'s spaces (with
        ``vector``, its single spaces; only the single wrapper takes a ``model``); return the observation space."""
        base = env.unwrapped
        if model is not None and not isinstance(model, SDCModel):
            raise ValueError(f"model must be an sdre_gym SDCModel or None, got {type(model).__name__}")
        if isinstance(estimator, str):
            if model is None:  # the nominal model where the env has one (the truth unless nominal= was given)
                model = getattr(base, "nominal_model", None) or getattr(base, "model", None)
            if not isinstance(model, SDCModel):
                how = "" if vector else (", or model=..., e.g. EstimatedObservation(env, 'ukf', model=m, "
                                         "prior_mean=..., prior_cov=...) with m = sdre_gym.models.ODEModel(f, h, ...)")
                raise ValueError(f"estimator={estimator!r} is a name, but {type(base).__name__} has no `.model` (an "
                                 f"sdre_gym SDCModel) to build it with; pass an Estimator instance instead{how}")
            estimator = make_estimator(estimator, model, **(estimator_kwargs or {}))
        elif isinstance(estimator, Estimator):
            if estimator_kwargs or model is not None:
                raise ValueError("estimator_kwargs only apply (and model) when estimator is a name, "
                                 "not an Estimator instance (which has its model)")
        else:
            raise ValueError(f"estimator must be a name or an Estimator instance, got {type(estimator).__name__}")
        self.estimator = estimator
        self.include_covariance = check_flag(include_covariance, "include_covariance")
        if vector:
            obs_space = getattr(env, "single_observation_space", None)
            act_space = getattr(env, "single_action_space", None)
        else:
            obs_space, act_space = env.observation_space, env.action_space
        for kind, space, size, role in (("observation", obs_space, estimator.n_obs, "measurement"),
                                        ("action", act_space, estimator.n_action, "action")):
            if not isinstance(space, spaces.Box) or space.shape != (size,):
                raise ValueError(f"the env's {'single ' if vector else ''}{kind} space must be a Box of shape "
                                 f"({size},) (the estimator's {role}), got {space}")
        self._act_low = np.asarray(act_space.low, dtype=np.float64)
        self._act_high = np.asarray(act_space.high, dtype=np.float64)
        n = estimator.n_state
        return spaces.Box(-np.inf, np.inf, shape=(2 * n if self.include_covariance else n,), dtype=np.float64)

    def _observation(self, mean: np.ndarray) -> np.ndarray:
        if self.include_covariance:
            return np.concatenate((mean, np.diagonal(self.estimator.cov, axis1=-2, axis2=-1)), axis=-1)
        return mean


class EstimatedObservation(gym.Wrapper, gym.utils.RecordConstructorArgs, EstimatorWrapper):
    """Replace an env's measurement observation by a state estimate ``(n,)`` (or ``(2n,)``).

    **Observation**: the estimate's mean ``(n,)``; with ``include_covariance`` the mean followed by the
    variances ``diag(cov)``, ``(2n,)``. The space is a float64 Box with infinite bounds.

    **Step**: ``env.step(action)``, then ``estimator.update(u, y)`` with ``y`` the env's observation (NaN
    where ``info["measurement_missing"]``) and ``u`` the action the env applied (:func:`applied_action`).

    **Reset**: ``env.reset(seed, options)``, then ``estimator.reset(prior_mean, prior_cov, seed=...)``. The
    prior is the one given here, else ``env.unwrapped.prior_mean``/``prior_cov`` read at every reset (the
    sdre-gym envs expose the paper's prior there), else a ValueError at construction asks for it. The
    reset measurement ``y_0`` is *not* used: the first observation is the estimator's mean after its
    reset (the prior mean; the PF's particle mean) and the first ``step`` conditions on ``y_1`` (the
    paper's filters start from ``x_hat(0) = E[x_0]``). A stochastic estimator (the PF) is seeded with
    ``SeedSequence(seed, spawn_key=(ESTIMATOR_SPAWN_KEY,))``, not from ``env.np_random``: for one seed
    every filter sees the same env noise. With ``seed=None`` the estimator keeps its own generator.

    **info** gains ``"estimate_cov"`` ``(n, n)`` and, where the env reports the true ``"state"``,
    ``"estimation_error"`` = state - estimate ``(n,)``.

    :param env: the env to wrap; its observation space must be a Box ``(p,)`` and its action space a Box
        ``(m,)`` matching the estimator's model.
    :param estimator: a registry name (``"sdre-kf"``, ``"ekf"``, ``"pf"``, ``"ukf"``, ``"dekf"``), built
        with ``model`` and ``estimator_kwargs``; or a ready :class:`Estimator` with any model.
    :param include_covariance: append ``diag(cov)`` to the observation.
    :param prior_mean: prior mean ``(n,)`` (overrides the env's).
    :param prior_cov: prior covariance ``(n, n)`` (overrides the env's).
    :param estimator_kwargs: constructor keywords when ``estimator`` is a name.
    :param model: the :class:`~sdre_gym.models.base.SDCModel` to build a named estimator with (default
        ``env.unwrapped.nominal_model``, else ``.model``): how a named filter goes on an env without one.
    :raises ValueError: for an unknown name, an env without a model when a name is given, mismatched
        spaces, or no prior available.
    """

    def __init__(
        self, env: gym.Env, estimator: str | Estimator, *, include_covariance: bool = False,
        prior_mean: Any = None, prior_cov: Any = None, estimator_kwargs: dict[str, Any] | None = None,
        model: SDCModel | None = None,
    ) -> None:
        # recorded so that env.spec can rebuild the wrapper; an instance is copied, never shared
        gym.utils.RecordConstructorArgs.__init__(
            self, estimator=estimator if isinstance(estimator, str) else copy.deepcopy(estimator),
            include_covariance=include_covariance, prior_mean=prior_mean, prior_cov=prior_cov,
            estimator_kwargs=estimator_kwargs, model=model)
        gym.Wrapper.__init__(self, env)
        self.observation_space = self._attach(env, estimator, include_covariance, estimator_kwargs, model)
        n = self.estimator.n_state
        self._prior_mean = None if prior_mean is None else as_finite_array(prior_mean, "prior_mean", (n,))
        self._prior_cov = None if prior_cov is None else check_covariance(prior_cov, "prior_cov", n)
        for name, given in (("prior_mean", self._prior_mean), ("prior_cov", self._prior_cov)):
            if given is None and getattr(env.unwrapped, name, None) is None:
                raise ValueError(f"no {name}: {type(env.unwrapped).__name__} does not define `{name}`; "
                                 f"pass {name}=... to EstimatedObservation")

    # ------------------------------------------------------------------ helpers
    def _prior(self) -> tuple[np.ndarray, np.ndarray]:
        base = self.env.unwrapped
        mean = self._prior_mean if self._prior_mean is not None else base.prior_mean
        cov = self._prior_cov if self._prior_cov is not None else base.prior_cov
        n = self.estimator.n_state
        if np.shape(mean) != (n,) or np.shape(cov) != (n, n):
            raise ValueError(f"the prior must be mean ({n},) and cov ({n}, {n}) for the estimator's model, got "
                             f"{np.shape(mean)} and {np.shape(cov)}; pass prior_mean/prior_cov to EstimatedObservation")
        return mean, cov

    def _augment(self, info: dict[str, Any], mean: np.ndarray) -> dict[str, Any]:
        info["estimate_cov"] = self.estimator.cov
        state = info.get("state")
        if state is not None:
            state = state if type(state) is np.ndarray else np.asarray(state, dtype=np.float64)
            info["estimation_error"] = state - mean
        return info

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Reset the env and the estimator (the prior and the seeding: see the class docstring).

        :returns: ``(observation, info)``, the observation being the estimator's mean after its reset.
        """
        _, info = self.env.reset(seed=seed, options=options)
        est_seed = None if seed is None else np.random.SeedSequence(seed, spawn_key=(ESTIMATOR_SPAWN_KEY,))
        mean = self.estimator.reset(*self._prior(), seed=est_seed)
        return self._observation(mean), self._augment(dict(info), mean)

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        """Step the env, then update the estimator with the applied action and the new measurement."""
        y, reward, terminated, truncated, info = self.env.step(action)
        if info.get("measurement_missing", False):  # a held one (missing_fill="hold") is no measurement
            y = np.full(self.estimator.n_obs, np.nan)
        u = applied_action(action, info, self._act_low, self._act_high, self._act_low.shape)
        mean = self.estimator.update(u, y)  # a fresh copy of the estimate
        return self._observation(mean), reward, terminated, truncated, self._augment(dict(info), mean)


def make_estimated_env(
    env_cls_or_id: str | Callable[..., gym.Env], estimator: str | Estimator | None = None,
    include_covariance: bool = False, estimator_kwargs: dict[str, Any] | None = None, **env_kwargs: Any,
) -> gym.Env:
    """Build an env and, when ``estimator`` is given, wrap it in :class:`EstimatedObservation`.

    :param env_cls_or_id: an env class (or any callable returning an env), or a registered id (built with
        ``gymnasium.make``).
    :param estimator: ``None`` (the bare env), a registry name or an :class:`Estimator`.
    :param include_covariance: see :class:`EstimatedObservation`.
    :param estimator_kwargs: estimator constructor keywords (with a name).
    :param env_kwargs: the env's own keywords (``render_mode``, model keywords, ``prior_mean``/``prior_cov``
        of the sdre-gym envs, ...).
    :raises ValueError: when estimator options are given without an estimator.
    """
    if isinstance(env_cls_or_id, str):
        env = gym.make(env_cls_or_id, **env_kwargs)
    elif callable(env_cls_or_id):
        env = env_cls_or_id(**env_kwargs)
    else:
        raise ValueError(f"env_cls_or_id must be an env class, a callable or an env id, got {env_cls_or_id!r}")
    return with_estimator(env, estimator, EstimatedObservation, estimator_kwargs, include_covariance)


def with_estimator(
    env: Any, estimator: Any, wrapper: Callable[..., Any], estimator_kwargs: dict[str, Any] | None,
    include_covariance: bool,
) -> Any:
    """``env`` itself when ``estimator`` is ``None`` (then no estimator option may be given), else
    ``wrapper(env, estimator, ...)``: the rule of :func:`make_estimated_env` and the vector entry points.

    :raises ValueError: on ``include_covariance``/``estimator_kwargs`` without an estimator, a non-bool
        ``include_covariance`` or a non-dict ``estimator_kwargs``.
    """
    include_covariance = check_flag(include_covariance, "include_covariance")
    if estimator_kwargs is not None and not isinstance(estimator_kwargs, dict):
        raise ValueError(f"estimator_kwargs must be a dict or None, got {type(estimator_kwargs).__name__}")
    if estimator is None:
        if include_covariance or estimator_kwargs:
            raise ValueError("include_covariance/estimator_kwargs need an estimator (e.g. estimator='sdre-kf')")
        return env
    return wrapper(env, estimator, include_covariance=include_covariance, estimator_kwargs=estimator_kwargs)


class NoisyObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Make any env with a Box observation partially observed and noisy: ``y = g(obs) + v``.

    ``g`` selects what is measured (``observe``); ``v ~ N(0, noise_cov)`` is drawn from the wrapper's own
    generator, and with probability ``dropout`` a step's whole measurement is missing (all NaN), which
    every sdre-gym estimator reads as "predict only". Nothing is drawn from the env's generator, so the
    env's own randomness is unchanged. **Seeding**: ``reset(seed=s)`` seeds the wrapper's generator with
    ``SeedSequence(s, spawn_key=(NOISE_SPAWN_KEY,))``, ``reset()`` keeps it; every step draws ``p``
    normals and one uniform (whether or not ``dropout`` is 0), so a seed fixes the noise sequence.
    **info** gains ``"clean_observation"`` (the env's observation, copied) and ``"measurement_missing"``
    (bool). Composes with :class:`EstimatedObservation` given a model of the env::

        env = NoisyObservation(gym.make("Pendulum-v1"), observe=[0, 1], noise_cov=1e-4)
        env = EstimatedObservation(env, "ukf", model=m, prior_mean=m0, prior_cov=P0)

    :param env: an env with a ``Box`` observation space.
    :param observe: indices of the observation to measure (default: all), or a callable ``obs -> (p,)``.
    :param noise_cov: covariance of ``v``: a scalar, a vector of variances or ``(p, p)``, PSD.
    :param dropout: probability in ``[0, 1]`` that a step's measurement is missing.
    :raises ValueError: naming the parameter (bad indices, shapes, covariance, dropout).
    """

    def __init__(self, env: gym.Env, observe: Any = None, noise_cov: Any = 0.0, dropout: float = 0.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, observe=observe, noise_cov=noise_cov, dropout=dropout)
        gym.ObservationWrapper.__init__(self, env)
        space = env.observation_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"env's observation space must be a 1-D Box, got {space}")
        d = space.shape[0]
        if callable(observe):
            self._select = observe
            probe = np.asarray(observe(np.asarray(space.sample(), dtype=np.float64)), dtype=np.float64)
            if probe.ndim != 1 or probe.size < 1:
                raise ValueError(f"observe(obs) must return a 1-D array, got shape {probe.shape}")
            p = probe.shape[0]
        else:
            idx = np.arange(d) if observe is None else np.asarray(observe)
            if idx.ndim != 1 or idx.size < 1 or idx.dtype.kind not in "iu" or idx.min() < -d or idx.max() >= d:
                raise ValueError(f"observe must be a non-empty list of observation indices in [0, {d}), "
                                 f"or a callable, got {observe!r}")
            self._idx = idx % d
            self._select = self._take
            p = idx.size
        self.noise_cov = check_covariance(noise_cov, "noise_cov", p)
        self._factor = psd_factor(self.noise_cov)
        try:
            self.dropout = float(dropout)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"dropout must be a probability in [0, 1], got {dropout!r}") from exc
        if not 0.0 <= self.dropout <= 1.0:
            raise ValueError(f"dropout must be a probability in [0, 1], got {dropout!r}")
        self.n_obs = p
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(p,), dtype=np.float64)
        self.noise_rng = np.random.default_rng()
        self._clean: np.ndarray | None = None
        self._missing = False

    def _take(self, obs: np.ndarray) -> np.ndarray:
        return obs[self._idx]

    def observation(self, observation: Any) -> np.ndarray:
        """The noisy (or missing) measurement of ``observation``, ``(p,)``."""
        obs = np.asarray(observation, dtype=np.float64)
        self._clean = obs.copy()
        y = np.asarray(self._select(obs), dtype=np.float64).reshape(self.n_obs)
        rng = self.noise_rng
        y = y + self._factor @ rng.standard_normal(self.n_obs)
        self._missing = bool(rng.random() < self.dropout)
        if self._missing:
            y = np.full(self.n_obs, np.nan)
        return y

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Reset the env; with ``seed``, seed the noise generator too (see the class docstring)."""
        if seed is not None:
            self.noise_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(NOISE_SPAWN_KEY,)))
        obs, info = self.env.reset(seed=seed, options=options)
        return self.observation(obs), self._info(info)

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        """Step the env and measure its new observation."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.observation(obs), reward, terminated, truncated, self._info(info)

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        info = dict(info)
        info["clean_observation"] = self._clean
        info["measurement_missing"] = self._missing
        return info


#: the one-call recipes of :func:`make_estimated`: env id -> (model factory, {observe name: (the factory's
#: keywords, selector)}, prior mean, prior variances of the env's own start)
_RECIPES: dict[str, tuple[str, dict[str, tuple[dict[str, str], Any]], tuple[float, ...], tuple[float, ...]]] = {
    "Pendulum-v1": ("pendulum_v1", {"angle": ({"measure": "angle"}, "angle_of_pendulum_v1"),
                                    "full": ({"measure": "full"}, None)}, (0.0, 0.0), (np.pi**2 / 3.0, 1.0 / 3.0)),
    "MountainCarContinuous-v0": ("mountain_car_continuous", {"position": ({}, [0])}, (-0.5, 0.0),
                                 (0.2**2 / 12.0, 1e-6)),
}


def make_estimated(
    env_id: str, observe: str = "angle", noise_std: float = 0.05, estimator: str | Estimator = "ukf", *,
    dropout: float = 0.0, prior_mean: Any = None, prior_cov: Any = None,
    estimator_kwargs: dict[str, Any] | None = None, include_covariance: bool = False, **make_kwargs: Any,
) -> EstimatedObservation:
    """A Gymnasium control task, measured noisily and filtered, in one call.

    ``make_estimated("Pendulum-v1", observe="angle", noise_std=0.05, estimator="ukf")`` is
    ``gym.make("Pendulum-v1")`` wrapped in :class:`NoisyObservation` (only the angle, standard deviation
    0.05 rad) and then in :class:`EstimatedObservation` with the matching model of
    :mod:`sdre_gym.models.gymnasium` and a prior that covers the env's own start.
    ``agents.SDREAgent.for_env`` accepts the result (the model comes from the estimator). Reset options
    of the inner env (``Pendulum-v1``'s ``x_init``/``y_init``) pass through.

    :param env_id: ``"Pendulum-v1"`` (``observe`` ``"angle"`` or ``"full"``) or ``"MountainCarContinuous-v0"``
        (``observe="position"``).
    :param noise_std: measurement-noise standard deviation, > 0 (rad for the angle).
    :param estimator: a registry name or an Estimator.
    :param dropout: probability of a missing measurement, in ``[0, 1]``.
    :param prior_mean: override the prior (default: the env's start distribution).
    :param prior_cov: override the prior (default: the env's start distribution).
    :param estimator_kwargs: the estimator's keywords (with a name).
    :param include_covariance: as :class:`EstimatedObservation`.
    :param make_kwargs: keywords of ``gymnasium.make``.
    :raises ValueError: for an env id or an ``observe`` without a recipe.
    """
    from sdre_gym.models import gymnasium as gym_models

    if env_id not in _RECIPES:
        raise ValueError(f"env_id must be one of {sorted(_RECIPES)} (a recipe exists for those), got {env_id!r}")
    factory, observers, mean0, var0 = _RECIPES[env_id]
    if observe not in observers:
        raise ValueError(f"observe must be one of {sorted(observers)} for {env_id}, got {observe!r}")
    model_kwargs, selector = observers[observe]
    noise_std = float(noise_std)
    if not (np.isfinite(noise_std) and noise_std > 0.0):
        raise ValueError(f"noise_std must be finite and in (0, inf), got {noise_std!r}")
    model = getattr(gym_models, factory)(meas_std=noise_std, **model_kwargs)
    if isinstance(selector, str):
        selector = getattr(gym_models, selector)
    env = NoisyObservation(gym.make(env_id, **make_kwargs), observe=selector, noise_cov=noise_std**2,
                           dropout=dropout)
    return EstimatedObservation(env, estimator, model=None if isinstance(estimator, Estimator) else model,
                                prior_mean=np.array(mean0) if prior_mean is None else prior_mean,
                                prior_cov=np.diag(var0) if prior_cov is None else prior_cov,
                                estimator_kwargs=estimator_kwargs, include_covariance=include_covariance)
