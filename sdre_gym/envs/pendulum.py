"""The paper's pendulum, to be held upright from a noisy angle measurement."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from sdre_gym.envs.base import SDREEnv
from sdre_gym.models.pendulum import PendulumModel

__all__ = ["SDREPendulumEnv"]


class SDREPendulumEnv(SDREEnv):
    """The paper's pendulum (eq. 17), to be held upright while only its angle is measured, with noise.

    *m l theta'' = -m g sin(theta) - k l theta' + T / l* with `m = 0.5` kg, `l = 1.5` m,
    `k = 0.5` kg/s, `g = 9.81` m/s²; `theta` is the *unwrapped* angle in rad from hanging straight
    down, counter-clockwise positive, so the target `x* = (pi, 0)` is the upright. Simulated at
    `dt = 0.01` s (RK4 under zero-order hold, `Sigma_w = 0.01 I` on the derivative) as
    `sdre_gym.models.PendulumModel`; the estimator's prior (`prior_mean`, `prior_cov`) is the true
    initial state with covariance `I`.

    * **Action** `(1,)` float64: the torque `T` in N m, counter-clockwise positive, Box `[-50, 50]` (clipped).
    * **Observation** `(1,)` float64: `theta + v`, `v ~ N(0, 0.01)` rad², in
      `[-pi - 10 sigma, 3 pi + 10 sigma]` (`sigma = 0.1` rad); the true state is `info["state"]`.
    * **Reward** `-(e' Q e + R T²) dt`, `e = (theta - pi, theta')` the error before the step,
      `T` the applied torque, `Q = diag(10, 10)`, `R = 0.1` (the paper's weights).
    * **Start** `(pi + 0.5, 0)`, randomised by `initial_state_cov`, set by `reset(options={"initial_state": ...})`.
    * **Episode end** terminated outside `|theta - pi| <= 2 pi`, `|theta'| <= 50` rad/s or at a
      non-finite state (`info["termination_reason"]`); truncated at 1000 steps by `gymnasium.make`.

    Keywords: `render_mode`, a ready `model` or the `PendulumModel` keywords (`m`, `l`, `k`, `g`, `dt`, ...),
    and those of `SDREEnv.build_config`; the full card (arguments, `info`, faults, ...) is docs/envs.md.
    """

    model_cls = PendulumModel
    parameter_names = ("m", "l", "k", "g")
    default_initial_state = (np.pi + 0.5, 0.0)
    _torque_img: Any = None

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        """``render_mode`` may be positional, as in Gymnasium's envs; the keywords: docs/envs.md."""
        super().__init__(render_mode=render_mode, **kwargs)

    def _draw(self, surface: Any) -> None:
        """Rod and bob as Gymnasium's classic-control pendulum draws them, upright up."""
        import pygame
        from pygame import gfxdraw

        size = surface.get_width()
        scale = size / (2.2 * 2)  # the picture spans [-2.2, 2.2] rod lengths
        offset, rod_length, half_width, red = size // 2, scale, 0.2 * scale / 2, (204, 77, 77)
        # Drawn with y up (the surface is flipped at the end); theta = 0 hangs down.
        angle = float(self.state[0]) - np.pi / 2

        # the target, upright
        pygame.draw.line(surface, (210, 210, 210), (offset, offset), (offset, int(offset + rod_length)), 1)

        corners = ((0.0, -half_width), (0.0, half_width), (rod_length, half_width), (rod_length, -half_width))
        coords = [(v[0] + offset, v[1] + offset) for v in (pygame.math.Vector2(c).rotate_rad(angle) for c in corners)]
        gfxdraw.aapolygon(surface, coords, red)
        gfxdraw.filled_polygon(surface, coords, red)
        gfxdraw.aacircle(surface, offset, offset, int(half_width), red)
        gfxdraw.filled_circle(surface, offset, offset, int(half_width), red)
        end = pygame.math.Vector2((rod_length, 0.0)).rotate_rad(angle)
        ex, ey = int(end[0] + offset), int(end[1] + offset)
        gfxdraw.aacircle(surface, ex, ey, int(half_width), red)
        gfxdraw.filled_circle(surface, ex, ey, int(half_width), red)

        # torque arrow: full size at a quarter of the torque bound
        u = float(self._urow[0])
        img = self._load_torque_image(pygame)
        if img is not None and u != 0.0:
            frac = min(1.0, abs(u) / (0.25 * float(self.model.action_high[0])))
            side = max(1.0, float(scale * frac))
            arrow = pygame.transform.flip(pygame.transform.smoothscale(img, (side, side)), u > 0, True)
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
