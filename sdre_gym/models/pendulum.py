"""The paper's simple pendulum, held upright.

``m l theta'' = -m g sin(theta) - k l theta' + T / l``; state ``x = (theta, omega)`` in rad and rad/s (the
*unwrapped* angle, measured from hanging straight down), action ``u = (T,)`` in N m, target the upright
``x* = (pi, 0)``; its SDC form in error coordinates is in docs/design.md, 'Model convention'.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_gym.kernels import njit
from sdre_gym.models.base import CompanionModel, measure_first, set_companion
from sdre_gym.validation import HALF_MAX, check_positive

__all__ = ["PendulumModel"]


@njit
def _f(x, u, p, out):  # pragma: no cover - compiled
    """``(omega, -(g/l) sin(theta) - (k/m) omega + T / (m l^2))``; ``p = (g/l, k/m, 1/(m l^2), pi)``."""
    out[0] = x[1]
    out[1] = -p[0] * math.sin(x[0]) - p[1] * x[1] + p[2] * u[0]


@njit
def _sdc(x, p, A, B, C):  # pragma: no cover
    e = x[0] - p[3]
    set_companion(A, B, C, p[0] * (math.sin(e) / e) if e != 0.0 else p[0], -p[1], p[2])


@njit
def _jac(x, u, p, Fx, Fu, H):  # pragma: no cover
    set_companion(Fx, Fu, H, -p[0] * math.cos(x[0]), -p[1], p[2])


class PendulumModel(CompanionModel):
    """Simple pendulum with viscous friction, regulated to the upright.

    :param m: bob mass in kg, in ``(0, inf)`` (paper: 0.5).
    :param l: rod length in m, in ``(0, inf)`` (paper: 1.5).
    :param k: friction coefficient in kg/s, in ``[0, inf)`` (paper: 0.5).
    :param g: gravity in m/s^2, in ``[0, inf)`` (9.81).
    :param dt: sample time in s (paper: 0.01).
    :param process_cov: ``Sigma_w`` (default ``0.01 I``: the paper's "0.1" read as a standard deviation,
        docs/design.md, 'Reading the paper's numbers').
    :param meas_cov: ``Sigma_v`` in rad^2 (default ``0.01``, read the same way).
    :param Q: state weight (paper: ``diag(10, 10)``).
    :param R: action weight (paper: ``0.1``).
    :param max_torque: symmetric action bound in N m (default 50: the SDRE controller peaks at
        9.7 N m, on the first step, in the paper's scenario).
    :param max_angle_error: safe region ``|theta - pi| <= max_angle_error`` rad.
    :param max_speed: safe region ``|omega| <= max_speed`` rad/s. The three bounds lie in ``(0, HALF_MAX]``
        (:data:`sdre_gym.validation.HALF_MAX`: every box keeps a finite width).
    :param substeps: RK4 sub-steps per sample interval.
    """

    state_names = ("theta", "theta_dot")
    action_names = ("torque",)

    def __init__(
        self, *, m: float = 0.5, l: float = 1.5, k: float = 0.5, g: float = 9.81,  # noqa: E741 - the paper's symbol
        dt: float = 0.01, process_cov: Any = (0.01, 0.01), meas_cov: Any = 0.01, Q: Any = (10.0, 10.0),
        R: Any = 0.1, max_torque: float = 50.0, max_angle_error: float = 2.0 * np.pi, max_speed: float = 50.0,
        substeps: int = 1,
    ) -> None:
        self.m = check_positive(m, "m")
        self.l = check_positive(l, "l")
        self.k = check_positive(k, "k", allow_zero=True)
        self.g = check_positive(g, "g", allow_zero=True)
        max_torque = check_positive(max_torque, "max_torque", high=HALF_MAX)
        max_angle_error = check_positive(max_angle_error, "max_angle_error", high=HALF_MAX)
        max_speed = check_positive(max_speed, "max_speed", high=HALF_MAX)
        # the derived coefficients of the dynamics must be finite (and 1/(m l^2) positive)
        l2 = self.l * self.l
        ml2 = self.m * l2
        if not (0.0 < l2 < math.inf and 0.0 < ml2 < math.inf and 0.0 < 1.0 / ml2 < math.inf):
            raise ValueError(f"m and l must give a finite, positive 1/(m l^2) (and a finite l^2), got m={m!r}, l={l!r}")
        if not math.isfinite(self.g / self.l):
            raise ValueError(f"g and l must give a finite g/l, got g={g!r}, l={l!r}")
        if not math.isfinite(self.k / self.m):
            raise ValueError(f"k and m must give a finite k/m, got k={k!r}, m={m!r}")
        if not np.pi - max_angle_error < np.pi < np.pi + max_angle_error:
            raise ValueError(f"max_angle_error must be large enough that pi -/+ max_angle_error differ from pi "
                             f"(at least {float(np.spacing(np.pi)):.3g} rad), got {max_angle_error!r}")
        super().__init__(dt=dt, process_cov=process_cov, meas_cov=meas_cov, Q=Q, R=R, x_target=(np.pi, 0.0),
                         state_low=(np.pi - max_angle_error, -max_speed),
                         state_high=(np.pi + max_angle_error, max_speed),
                         action_low=-max_torque, action_high=max_torque, substeps=substeps)

    _jit_rows = (_f, measure_first, _sdc, _jac)

    def _row_params(self) -> tuple[float, ...]:
        return (self.g / self.l, self.k / self.m, 1.0 / (self.m * self.l**2), math.pi)
