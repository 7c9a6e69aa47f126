"""Vector wrappers: :class:`EstimatedVectorObservation`, a vector env whose observation is the state
estimate of every copy, from the same estimator classes run as one batch::

    venv = gym.make_vec("SDREPendulum-v0", num_envs=1024)          # obs (1024, 1)
    venv = EstimatedVectorObservation(venv, "sdre-kf")              # obs (1024, 2)
    venv = gym.make_vec("SDREPendulum-v0", num_envs=1024, estimator="sdre-kf")   # the same, one call

    agent = SDREAgent.for_env(venv)                                 # acts on the (N, n) batch
    obs, info = venv.reset(seed=0)
    obs, reward, terminated, truncated, info = venv.step(agent.predict(obs)[0])
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space

from sdre_gym.estimators import Estimator
from sdre_gym.validation import as_finite_array, check_covariance
from sdre_gym.wrappers import ESTIMATOR_SPAWN_KEY, EstimatorWrapper, applied_action

__all__ = ["EstimatedVectorObservation"]


class EstimatedVectorObservation(VectorWrapper, EstimatorWrapper):
    """Replace a vector env's measurements ``(N, p)`` by state estimates ``(N, n)`` (or ``(N, 2n)``).

    Per copy, exactly what :class:`~sdre_gym.wrappers.EstimatedObservation` does for a single env (step,
    reset, prior, observation, seeding), with one batched estimator over all copies.

    **Autoreset** (Gymnasium's ``NEXT_STEP`` mode, the sdre-gym vector envs'): a copy that ended at
    step ``t`` is reset by the env at step ``t + 1``; its estimator is then reset to the prior too
    (without a seed: a particle filter keeps its generator, as the single wrapper's ``reset()`` does)
    and is not updated with that step's reset measurement.

    **Seeding**: with the env's ``rng="per-env"`` layout (copy ``i`` seeded ``seed + i``) copy ``i``'s
    estimator is seeded as the single wrapper's with ``seed + i``, so copy ``i`` equals the single wrapper
    reset with ``seed + i``, bit for bit for the SDRE-KF, EKF, UKF and PF (tests/test_vector_wrappers.py);
    with ``rng="shared"`` the batch is seeded as one, from ``seed``; a list seeds copy ``i`` from ``seed[i]``.

    **info** gains ``"measurement" (N, p)`` (the env's observation, which the estimate replaces),
    ``"estimate_cov" (N, n, n)`` and, where the env reports ``"state" (N, n)``, ``"estimation_error" (N, n)``
    = state - estimate.

    :param env: a vector env with Box observations ``(N, p)`` and actions ``(N, m)``, autoreset mode
        ``NEXT_STEP``.
    :param estimator: a registry name, built with the env's ``nominal_model`` (else ``model``) and
        ``estimator_kwargs``; or a ready :class:`~sdre_gym.estimators.Estimator`.
    :param include_covariance: append each copy's ``diag(cov)`` to its observation.
    :param prior_mean: every copy's prior mean ``(n,)`` (default ``env.unwrapped.prior_mean``, read here once).
    :param prior_cov: prior covariance ``(n, n)`` (default ``env.unwrapped.prior_cov``, read here once).
    :param estimator_kwargs: constructor keywords when ``estimator`` is a name.
    :raises ValueError: on mismatched spaces, an unsupported autoreset mode, or no prior.
    """

    def __init__(
        self, env: VectorEnv, estimator: str | Estimator, *, include_covariance: bool = False,
        prior_mean: Any = None, prior_cov: Any = None, estimator_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(env)
        N = env.num_envs
        base = env.unwrapped
        mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        if mode != AutoresetMode.NEXT_STEP:
            raise ValueError(f"the env's autoreset mode must be NEXT_STEP, got {mode}")
        self.single_observation_space = self._attach(env, estimator, include_covariance, estimator_kwargs, vector=True)
        n = self.estimator.n_state
        prior_mean = getattr(base, "prior_mean", None) if prior_mean is None else prior_mean
        prior_cov = getattr(base, "prior_cov", None) if prior_cov is None else prior_cov
        if prior_mean is None or prior_cov is None:
            raise ValueError(f"no prior: {type(base).__name__} has no prior_mean/prior_cov; pass them")
        self._prior_mean = as_finite_array(prior_mean, "prior_mean", (n,))
        self._prior_cov = check_covariance(prior_cov, "prior_cov", n)
        self._prior_means = np.tile(self._prior_mean, (N, 1))
        self.observation_space = batch_space(self.single_observation_space, N)
        self._prev_done = np.zeros(N, dtype=bool)

    # ------------------------------------------------------------------ helpers
    def _estimator_seeds(self, seed: int | list[int] | None) -> Any:
        if seed is None:
            return None
        if isinstance(seed, int | np.integer):
            if getattr(self.env.unwrapped, "rng_layout", "per-env") != "per-env":
                return np.random.SeedSequence(int(seed), spawn_key=(ESTIMATOR_SPAWN_KEY,))
            seed = [int(seed) + i for i in range(self.num_envs)]
        return [np.random.SeedSequence(int(s), spawn_key=(ESTIMATOR_SPAWN_KEY,)) for s in seed]

    def _augment(self, info: dict[str, Any], mean: np.ndarray, y: np.ndarray) -> dict[str, Any]:
        info = dict(info)
        info["measurement"] = y
        info["estimate_cov"] = self.estimator.cov
        state = info.get("state")
        if state is not None and np.shape(state) == mean.shape:
            info["estimation_error"] = np.asarray(state, dtype=np.float64) - mean
        return info

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the env and every copy's estimator (see the class docstring for the seeding).

        :param options: passed to the env; with ``{"reset_mask": (N,) bool}`` (a partial reset) only those
            copies' estimators restart from the prior, the others keep their estimates.
        :returns: ``(estimates (N, n) or (N, 2n), info)``.
        """
        y, info = self.env.reset(seed=seed, options=options)
        mask = None if not options or options.get("reset_mask") is None else np.asarray(options["reset_mask"])
        if mask is None:
            mean = self.estimator.reset(self._prior_means, self._prior_cov, seed=self._estimator_seeds(seed))
            self._prev_done[:] = False
        else:
            mean = self.estimator.reset(self._prior_means, self._prior_cov, mask=mask.copy())
            self._prev_done[mask] = False
        return self._observation(mean), self._augment(info, mean, y)

    def step(self, actions: Any) -> tuple[np.ndarray, Any, Any, Any, dict[str, Any]]:
        """Step the env, update the estimators of the copies that were not reset, reset the others."""
        y, reward, terminated, truncated, info = self.env.step(actions)
        u = applied_action(actions, info, self._act_low, self._act_high, (self.num_envs, self._act_low.shape[0]))
        missing = info.get("measurement_missing")
        y_est = y  # held measurements (missing_fill="hold") are none
        if missing is not None and missing.any():
            y_est = np.where(missing[:, None], np.nan, y)
        done = self._prev_done
        if done.any():
            self.estimator.update(u, y_est, active=~done)
            mean = self.estimator.reset(self._prior_means, self._prior_cov, mask=done.copy())
        else:
            mean = self.estimator.update(u, y_est)
        self._prev_done = np.logical_or(terminated, truncated)
        return self._observation(mean), reward, terminated, truncated, self._augment(info, mean, y)
