"""The paper's Van der Pol oscillator with multiplicative control, observed through x1."""

from __future__ import annotations

from typing import Any

from sdre_gym.envs.base import SDREEnv
from sdre_gym.models.vanderpol import VanDerPolModel

__all__ = ["SDREVanDerPolEnv"]


class SDREVanDerPolEnv(SDREEnv):
    """
    ## Description

    The paper's Van der Pol oscillator, regulated to the origin while only `x1`
    is measured, with noise:

    *x1' = x2*, *x2' = -x1 - mu (1 - x1<sup>2</sup>) x2 + x1 u*, `mu = 0.7` (paper eq. 19).

    Note the paper's sign: the origin is stable without control for `|x1| < 1`
    (negative damping, hence escape, for large `|x1|`). The control enters
    multiplied by `x1`, so it has no effect at `x1 = 0`. The dynamics are those
    of `sdre_gym.models.VanDerPolModel`, simulated at `dt = 0.01` s with RK4
    under zero-order hold and noise on the derivative:

    *x<sub>k+1</sub> = Phi<sub>dt</sub>(x<sub>k</sub>, u<sub>k</sub>) + dt w<sub>k</sub>,
    w<sub>k</sub> ~ N(0, Sigma<sub>w</sub>)*,
    *y<sub>k</sub> = x1<sub>k</sub> + v<sub>k</sub>, v<sub>k</sub> ~ N(0, Sigma<sub>v</sub>)*.

    **Noise.** The paper's "0.1" is read as a *standard deviation*:
    `Sigma_w = 0.01 I` and `Sigma_v = 0.01` (see docs/design.md, "Reading the paper's
    numbers", where that reading reproduces the paper's figures and reading it
    as a variance does not).

    The estimator's prior, stored as `env.unwrapped.prior_mean` and
    `env.unwrapped.prior_cov`, is the reading that reproduces the paper: the
    target `(0, 0)` (not the true start) with covariance `I`.

    ## Action Space

    The action is an `ndarray` with shape `(1,)`, float64: the control `u`
    (multiplying `x1`). Actions outside the box are clipped.

    | Num | Action | Min   | Max  |
    |-----|--------|-------|------|
    | 0   | u      | -20.0 | 20.0 |

    The bound is far from active: full-state SDRE control (`u = -R^-1 B(x)' P(x) x`,
    `P(x)` from the ARE with `(A(x), B(x))`, `Q = I`, `R = 0.1`) over the paper's
    10 s run with noise peaks at |u| = 6.14, at the first step from `(1, 1)` (the
    same for every seed; at most 5.90 afterwards, over 5 seeds). Driven by an
    SDRE-KF estimate that starts at the target (the paper's prior), where `B = 0`,
    it peaks later and lower: 2.6-2.9 over 10 seeds, about 0.2 s into the run.

    ## Observation Space

    The observation is an `ndarray` with shape `(1,)`, float64: the noisy
    measured `x1`. The true state is never observed; it is in `info["state"]`.

    | Num | Observation | Min            | Max           |
    |-----|-------------|----------------|---------------|
    | 0   | x1 + v      | -10 - 10 sigma | 10 + 10 sigma |

    The bounds are the safe region `|x1| <= 10` padded by ten measurement
    standard deviations (`sigma = 0.1`).

    ## Rewards

    *r = -(x' Q x + R u<sup>2</sup>) dt* with the state *before* the step and the
    applied (clipped) `u`, `Q = I`, `R = 0.1`: the paper's weights, so the SDRE
    controller and an RL agent optimise the same cost.

    ## Starting State

    `(x1, x2) = (1, 1)`, the paper's, deterministic by default;
    `initial_state_cov` adds a Gaussian randomisation, and
    `env.reset(options={"initial_state": (x1, x2)})` sets it exactly.

    ## Episode End

    * Termination: the state leaves the safe region `|x1|, |x2| <= 10`
      (`info["termination_reason"] == "left_safe_region"`) or becomes
      non-finite (`"non_finite_state"`; then the observation is the last finite
      state's measurement, the reward stays finite and `reset()` must be called;
      `step()` never raises for it).
    * Truncation: 1000 steps through `gymnasium.make` (10 s at `dt = 0.01`). With
      another `dt`, pass `max_episode_steps` to `gymnasium.make` as well.

    ## Model mismatch and faults

    Each off by default (docs/robustness.md; `SDREEnv.build_config`):
    `nominal={...}` or a ready model gives the estimator and `SDREAgent.for_env`
    another model than the simulated truth (`env.unwrapped.nominal_model` beside
    `env.unwrapped.model`); `param_dist={name: (kind, a, b)}` draws the truth's
    parameters (`mu`) at every reset, `reset(options={"params": {...}})` sets them
    for one episode, and `info["params"]` reports those in force; `input_disturbance`
    adds a constant, step, impulse, sinusoid or callable `d(t, x)` to the applied action
    (`info["disturbance"]`); `dropout=p` and `delay=k` make measurements missing or late,
    `outliers=(rate, scale)` makes some noisier (`info["outlier"]`), and
    `process_noise_scale`/`meas_noise_scale` scale the truth's noise standard deviations
    away from what the filters assume.

    **What an agent sees when a measurement is missing.** The observation is NaN
    (`missing_fill="nan"`, the default; it is then outside the observation space, and
    Gymnasium's env checker says so), or the last measurement received
    (`missing_fill="hold"`); `info["measurement_missing"]` is True either way. Every
    estimator wrapper reads a missing measurement as none: it predicts without
    correcting and counts the step (`diagnostics["missing_measurements"]`), so its
    estimate, the observation of the estimator variants, is never NaN. A learned agent
    on the raw observation needs `missing_fill="hold"` (or an estimator).

    ## Arguments

    | Argument            | Default         | Meaning                                                   |
    |---------------------|-----------------|-----------------------------------------------------------|
    | `render_mode`       | `None`          | `"human"` or `"rgb_array"` (phase plane with a trail)     |
    | `model`             | `None`          | a ready `VanDerPolModel` (then no model keywords)         |
    | `initial_state`     | `(1, 1)`        | mean initial state                                        |
    | `initial_state_cov` | `0.0`           | covariance of the initial-state randomisation             |
    | `prior_mean`        | `(0, 0)`        | the estimator's initial mean (the target)                 |
    | `prior_cov`         | `I`             | the estimator's initial covariance                        |
    | `integrator`        | `"rk4"`         | or `"euler-maruyama"`                                     |
    | `process_intensity` | `Sigma_w dt`    | white-noise intensity for `"euler-maruyama"`              |
    | model keywords      | the paper's     | see below                                                 |

    The model keywords go to `VanDerPolModel`: `mu`, `dt`, `process_cov`, `meas_cov`,
    `Q`, `R`, `max_action`, `max_state`, `substeps`.

    ```python
    >>> import gymnasium as gym
    >>> import sdre_gym
    >>> env = gym.make("SDREVanDerPol-v0", mu=1.0)
    >>> obs, info = env.reset(seed=0)
    >>> env.unwrapped.prior_mean
    array([0., 0.])

    ```

    `info` on reset and step: `"state"` (true state, `(2,)`), `"action"` (the
    applied, clipped `u`, `(1,)`; zeros on reset), `"measurement"` (equal to the
    observation), `"t"` (s) and `"termination_reason"` (`None`,
    `"left_safe_region"` or `"non_finite_state"`).

    ## Version History

    * v0: Initial release (sdre-gym 0.1). sdre-gym 0.2: the step is the shared simulator
      kernel of the single and the vector env; a state that overflows ends the episode
      (`"non_finite_state"`) instead of raising.
    """

    model_cls = VanDerPolModel
    parameter_names = ("mu",)
    default_initial_state = (1.0, 1.0)
    prior_at_target = True
    phase_extent = ((-2.5, 2.5), (-2.5, 2.5))

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        model: VanDerPolModel | None = None,
        initial_state: Any = (1.0, 1.0),
        initial_state_cov: Any = 0.0,
        prior_mean: Any = None,
        prior_cov: Any = None,
        integrator: str = "rk4",
        process_intensity: Any = None,
        **model_kwargs: Any,
    ) -> None:
        """:param model_kwargs: keywords of :class:`VanDerPolModel` (``mu``, ``dt``,
        ``process_cov``, ``meas_cov``, ``Q``, ``R``, ``max_action``, ...); not
        allowed together with ``model``. ``prior_mean`` defaults to the target
        ``model.x_target``. Other parameters: :class:`SDREEnv` and
        :func:`~sdre_gym.envs.base.sim_config`."""
        super().__init__(
            model,
            render_mode=render_mode,
            initial_state=initial_state,
            initial_state_cov=initial_state_cov,
            prior_mean=prior_mean,
            prior_cov=prior_cov,
            integrator=integrator,
            process_intensity=process_intensity,
            **model_kwargs,
        )
