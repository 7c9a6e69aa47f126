"""The paper's Van der Pol oscillator with multiplicative control, observed through x1."""

from __future__ import annotations

from typing import Any

from sdre_gym.envs.base import SDREEnv
from sdre_gym.models.vanderpol import VanDerPolModel

__all__ = ["SDREVanDerPolEnv"]


class SDREVanDerPolEnv(SDREEnv):
    """The paper's Van der Pol oscillator (eq. 19), regulated to the origin while only `x1` is measured.

    *x1' = x2*, *x2' = -x1 - mu (1 - x1²) x2 + x1 u*, `mu = 0.7`: the paper's sign, so the origin
    is stable without control for `|x1| < 1`; the control, multiplied by `x1`, has no effect at
    `x1 = 0`. Simulated at `dt = 0.01` s (RK4 under zero-order hold, `Sigma_w = 0.01 I` on the
    derivative) as `sdre_gym.models.VanDerPolModel`; the estimator's prior (`prior_mean`,
    `prior_cov`) is the target `(0, 0)`, not the true start, with covariance `I`.

    * **Action** `(1,)` float64: the control `u`, Box `[-20, 20]` (clipped).
    * **Observation** `(1,)` float64: `x1 + v`, `v ~ N(0, 0.01)`, in `[-10 - 10 sigma, 10 + 10 sigma]`
      (`sigma = 0.1`); the true state is `info["state"]`.
    * **Reward** `-(x' Q x + R u²) dt` with the state before the step and the applied `u`, `Q = I`,
      `R = 0.1` (the paper's weights).
    * **Start** `(1, 1)`, randomised by `initial_state_cov`, set by `reset(options={"initial_state": ...})`.
    * **Episode end** terminated outside `|x1|, |x2| <= 10` or at a non-finite state
      (`info["termination_reason"]`); truncated at 1000 steps by `gymnasium.make`.

    Keywords: `render_mode` (`"rgb_array"` draws the phase plane), a ready `model` or the `VanDerPolModel`
    keywords (`mu`, `dt`, ...), and those of `SDREEnv.build_config`; the full card is docs/envs.md.
    """

    model_cls = VanDerPolModel
    parameter_names = ("mu",)
    default_initial_state = (1.0, 1.0)
    prior_at_target = True
    phase_extent = ((-2.5, 2.5), (-2.5, 2.5))

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        """``render_mode`` may be positional, as in Gymnasium's envs; the keywords: docs/envs.md."""
        super().__init__(render_mode=render_mode, **kwargs)
