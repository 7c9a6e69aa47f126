"""The paper's pendulum, to be held upright from a noisy angle measurement."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from sdre_gym.envs.base import SDREEnv
from sdre_gym.models.pendulum import PendulumModel

__all__ = ["SDREPendulumEnv"]


class SDREPendulumEnv(SDREEnv):
    """
    ## Description

    A simple pendulum with viscous friction, to be held in its upright position
    while only its angle is measured, with noise (the paper's first example):

    *m l theta'' = -m g sin(theta) - k l theta' + T / l*  (paper eq. 17)

    with mass `m = 0.5` kg, length `l = 1.5` m, friction `k = 0.5` kg/s,
    `g = 9.81` m/s<sup>2</sup>. `theta` is the *unwrapped* angle in rad measured
    from hanging straight down, counter-clockwise positive, so the target
    `x* = (pi, 0)` is the upright. The dynamics are those of
    `sdre_gym.models.PendulumModel`, simulated at `dt = 0.01` s with RK4 under
    zero-order hold and noise on the derivative:

    *x<sub>k+1</sub> = Phi<sub>dt</sub>(x<sub>k</sub>, u<sub>k</sub>) + dt w<sub>k</sub>,
    w<sub>k</sub> ~ N(0, Sigma<sub>w</sub>)*,
    *y<sub>k</sub> = theta<sub>k</sub> + v<sub>k</sub>, v<sub>k</sub> ~ N(0, Sigma<sub>v</sub>)*.

    **Noise.** The paper gives its noise levels as "0.1". They are read as
    *standard deviations*: `Sigma_w = 0.01 I` ((rad/s)<sup>2</sup>,
    (rad/s<sup>2</sup>)<sup>2</sup>) and `Sigma_v = 0.01` rad<sup>2</sup>. Read as
    variances, even the optimal filter on the linearised upright pendulum could
    not reach the paper's reported angle-error variance (0.0041 against
    0.00048); read as standard deviations, the paper's pendulum figures are
    reproduced within 1.4x (see docs/design.md, "Reading the paper's numbers").

    The estimator's prior, stored as `env.unwrapped.prior_mean` and
    `env.unwrapped.prior_cov`, is the paper's: the true initial state with
    covariance `I`.

    ## Action Space

    The action is an `ndarray` with shape `(1,)`, float64: the torque `T` in N m,
    counter-clockwise positive. Actions outside the box are clipped.

    | Num | Action | Min   | Max  |
    |-----|--------|-------|------|
    | 0   | Torque | -50.0 | 50.0 |

    The bound is far from active: full-state SDRE control (`u = -R^-1 B' P(x) (x - x*)`,
    `P(x)` from the ARE with `(A(x), B)`, `Q = diag(10, 10)`, `R = 0.1`) over the
    paper's 10 s run with noise peaks at |T| = 9.65 N m, at the first step from
    `(pi + 0.5, 0)` (the same for every seed; at most 9.05 N m afterwards, over 5
    seeds). Driven by an SDRE-KF estimate from the paper's prior it peaks at the
    same 9.65 N m.

    ## Observation Space

    The observation is an `ndarray` with shape `(1,)`, float64: the noisy
    measured angle. The true state is never observed; it is in `info["state"]`.

    | Num | Observation                | Min            | Max             |
    |-----|----------------------------|----------------|-----------------|
    | 0   | theta + v (rad, unwrapped) | -pi - 10 sigma | 3 pi + 10 sigma |

    The bounds are the safe region `|theta - pi| <= 2 pi` padded by ten
    measurement standard deviations (`sigma = 0.1` rad).

    ## Rewards

    *r = -(e' Q e + R T<sup>2</sup>) dt*, with *e = (theta - pi, theta')* the
    error of the state *before* the step and `T` the applied (clipped) torque,
    `Q = diag(10, 10)`, `R = 0.1`: the paper's weights, so the SDRE controller
    and an RL agent optimise the same cost. The reward is 0 at the upright
    at rest; at the start it is about -0.025 per step.

    ## Starting State

    `(theta, theta') = (pi + 0.5, 0)`, the paper's, deterministic by default;
    `initial_state_cov` adds a Gaussian randomisation, and
    `env.reset(options={"initial_state": (theta, theta')})` sets it exactly.

    ## Episode End

    * Termination: the state leaves the safe region `|theta - pi| <= 2 pi`,
      `|theta'| <= 50` rad/s (`info["termination_reason"] == "left_safe_region"`),
      or becomes non-finite (`"non_finite_state"`, e.g. with an absurd `dt`; then the
      observation is the last finite state's measurement, the reward stays finite and
      `reset()` must be called; `step()` never raises for it).
    * Truncation: 1000 steps through `gymnasium.make` (10 s at `dt = 0.01`). With
      another `dt`, pass `max_episode_steps` to `gymnasium.make` as well.

    ## Model mismatch and faults

    Each off by default (docs/robustness.md; `SDREEnv.build_config`):
    `nominal={...}` or a ready model gives the estimator and `SDREAgent.for_env`
    another model than the simulated truth (`env.unwrapped.nominal_model` beside
    `env.unwrapped.model`); `param_dist={name: (kind, a, b)}` draws the truth's
    parameters (`m`, `l`, `k`, `g`) at every reset, `reset(options={"params": {...}})` sets them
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

    | Argument            | Default          | Meaning                                                      |
    |---------------------|------------------|--------------------------------------------------------------|
    | `render_mode`       | `None`           | `"human"` or `"rgb_array"`                                   |
    | `model`             | `None`           | a ready `PendulumModel` (then no model keywords)             |
    | `initial_state`     | `(pi + 0.5, 0)`  | mean initial state (rad, rad/s)                              |
    | `initial_state_cov` | `0.0`            | covariance of the initial-state randomisation                |
    | `prior_mean`        | `initial_state`  | the estimator's initial mean                                 |
    | `prior_cov`         | `I`              | the estimator's initial covariance                           |
    | `integrator`        | `"rk4"`          | or `"euler-maruyama"`                                        |
    | `process_intensity` | `Sigma_w dt`     | white-noise intensity for `"euler-maruyama"`                 |
    | model keywords      | the paper's      | see below                                                    |

    The model keywords go to `PendulumModel`: `m`, `l`, `k`, `g`, `dt`, `process_cov`,
    `meas_cov`, `Q`, `R`, `max_torque`, `max_angle_error`, `max_speed`, `substeps`.

    ```python
    >>> import gymnasium as gym
    >>> import sdre_gym
    >>> env = gym.make("SDREPendulum-v0", m=0.7, render_mode="rgb_array")
    >>> obs, info = env.reset(seed=0)
    >>> sorted(info)
    ['action', 'measurement', 'params', 'state', 't', 'termination_reason']

    ```

    `info` on reset and step: `"state"` (true state, `(2,)`), `"action"` (the
    applied, clipped torque, `(1,)`; zeros on reset), `"measurement"` (equal to
    the observation), `"t"` (s) and `"termination_reason"` (`None`,
    `"left_safe_region"` or `"non_finite_state"`).

    ## Version History

    * v0: Initial release (sdre-gym 0.1). sdre-gym 0.2: the step is the shared simulator
      kernel of the single and the vector env; a state that overflows ends the episode
      (`"non_finite_state"`) instead of raising.
    """

    model_cls = PendulumModel
    parameter_names = ("m", "l", "k", "g")
    default_initial_state = (np.pi + 0.5, 0.0)

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        model: PendulumModel | None = None,
        initial_state: Any = (np.pi + 0.5, 0.0),
        initial_state_cov: Any = 0.0,
        prior_mean: Any = None,
        prior_cov: Any = None,
        integrator: str = "rk4",
        process_intensity: Any = None,
        **model_kwargs: Any,
    ) -> None:
        """:param model_kwargs: keywords of :class:`PendulumModel` (``m``, ``l``, ``k``,
        ``g``, ``dt``, ``process_cov``, ``meas_cov``, ``Q``, ``R``, ``max_torque``,
        ...); not allowed together with ``model``. Other parameters: :class:`SDREEnv`
        and :func:`~sdre_gym.envs.base.sim_config`."""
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
        self._torque_img: Any = None

    def _draw(self, surface: Any) -> None:
        """Rod and bob as Gymnasium's classic-control pendulum draws them, upright up."""
        import pygame
        from pygame import gfxdraw

        size = surface.get_width()
        bound = 2.2
        scale = size / (bound * 2)
        offset = size // 2
        rod_length = 1.0 * scale
        rod_width = 0.2 * scale
        red = (204, 77, 77)
        # Drawn with y up (the surface is flipped at the end); theta = 0 hangs down.
        angle = float(self.state[0]) - np.pi / 2

        # the target, upright
        pygame.draw.line(surface, (210, 210, 210), (offset, offset), (offset, int(offset + rod_length)), 1)

        left, right, top, bottom = 0.0, rod_length, rod_width / 2, -rod_width / 2
        coords = []
        for c in ((left, bottom), (left, top), (right, top), (right, bottom)):
            v = pygame.math.Vector2(c).rotate_rad(angle)
            coords.append((v[0] + offset, v[1] + offset))
        gfxdraw.aapolygon(surface, coords, red)
        gfxdraw.filled_polygon(surface, coords, red)
        gfxdraw.aacircle(surface, offset, offset, int(rod_width / 2), red)
        gfxdraw.filled_circle(surface, offset, offset, int(rod_width / 2), red)
        end = pygame.math.Vector2((rod_length, 0.0)).rotate_rad(angle)
        ex, ey = int(end[0] + offset), int(end[1] + offset)
        gfxdraw.aacircle(surface, ex, ey, int(rod_width / 2), red)
        gfxdraw.filled_circle(surface, ex, ey, int(rod_width / 2), red)

        # torque arrow: full size at a quarter of the torque bound
        u = float(self._last_u[0])
        img = self._load_torque_image(pygame)
        if img is not None and u != 0.0:
            frac = min(1.0, abs(u) / (0.25 * float(self.model.action_high[0])))
            side = max(1.0, float(scale * frac))
            arrow = pygame.transform.smoothscale(img, (side, side))
            arrow = pygame.transform.flip(arrow, u > 0, True)
            surface.blit(arrow, (offset - arrow.get_rect().centerx, offset - arrow.get_rect().centery))

        gfxdraw.aacircle(surface, offset, offset, int(0.05 * scale), (0, 0, 0))
        gfxdraw.filled_circle(surface, offset, offset, int(0.05 * scale), (0, 0, 0))
        surface.blit(pygame.transform.flip(surface, False, True), (0, 0))

    def _load_torque_image(self, pygame: Any) -> Any:
        """Gymnasium's clockwise-arrow asset (``None`` when it cannot be found)."""
        if self._torque_img is None:
            try:
                import gymnasium.envs.classic_control as classic

                fname = os.path.join(os.path.dirname(classic.__file__), "assets", "clockwise.png")
                self._torque_img = pygame.image.load(fname)
            except (ImportError, FileNotFoundError, pygame.error):
                self._torque_img = False
        return self._torque_img or None
