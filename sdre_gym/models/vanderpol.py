"""The paper's Van der Pol oscillator with multiplicative control.

``x1' = x2``, ``x2' = -x1 - mu (1 - x1^2) x2 + x1 u``, target ``x* = 0``, ``C = [1, 0]``; its SDC form, the
paper's sign and the stabilisable-only pair at ``x1 = 0`` are in docs/design.md, 'Model convention'.
"""

from __future__ import annotations

from typing import Any

from sdre_gym.kernels import njit
from sdre_gym.models.base import CompanionModel, measure_first, set_companion
from sdre_gym.validation import HALF_MAX, check_positive

__all__ = ["VanDerPolModel"]


@njit
def _f(x, u, p, out):  # pragma: no cover - compiled
    """``(x2, -x1 - mu (1 - x1^2) x2 + x1 u)``; ``p = (mu,)``."""
    out[0] = x[1]
    out[1] = -x[0] - p[0] * (1.0 - x[0] * x[0]) * x[1] + x[0] * u[0]


@njit
def _sdc(x, p, A, B, C):  # pragma: no cover
    set_companion(A, B, C, -1.0, -p[0] * (1.0 - x[0] * x[0]), x[0])


@njit
def _jac(x, u, p, Fx, Fu, H):  # pragma: no cover
    set_companion(Fx, Fu, H, -1.0 + 2.0 * p[0] * x[0] * x[1] + u[0], -p[0] * (1.0 - x[0] * x[0]), x[0])


class VanDerPolModel(CompanionModel):
    """Van der Pol oscillator ``x2' = -x1 - mu (1 - x1^2) x2 + x1 u``.

    :param mu: nonlinearity coefficient, in ``[0, inf)`` (paper: 0.7).
    :param dt: sample time in s (paper: 0.01).
    :param process_cov: ``Sigma_w`` (default ``0.01 I``, as the pendulum's).
    :param meas_cov: ``Sigma_v`` (default ``0.01``).
    :param Q: state weight (paper: ``I``).
    :param R: action weight (paper: ``0.1``).
    :param max_action: symmetric action bound, in ``(0, HALF_MAX]`` (default 20; the full-state SDRE controller
        peaks at 6.1 on the first step in the paper's scenario, about 2.9 on the SDRE-KF estimate).
    :param max_state: safe region ``|x_i| <= max_state``, in ``(0, HALF_MAX]``
        (:data:`sdre_gym.validation.HALF_MAX`: every box keeps a finite width).
    :param substeps: RK4 sub-steps per sample interval.
    """

    state_names = ("x1", "x2")
    action_names = ("u",)

    def __init__(
        self, *, mu: float = 0.7, dt: float = 0.01, process_cov: Any = (0.01, 0.01), meas_cov: Any = 0.01,
        Q: Any = (1.0, 1.0), R: Any = 0.1, max_action: float = 20.0, max_state: float = 10.0, substeps: int = 1,
    ) -> None:
        self.mu = check_positive(mu, "mu", allow_zero=True)
        max_action = check_positive(max_action, "max_action", high=HALF_MAX)
        max_state = check_positive(max_state, "max_state", high=HALF_MAX)
        super().__init__(dt=dt, process_cov=process_cov, meas_cov=meas_cov, Q=Q, R=R, x_target=(0.0, 0.0),
                         state_low=-max_state, state_high=max_state, action_low=-max_action,
                         action_high=max_action, substeps=substeps)

    _jit_rows = (_f, measure_first, _sdc, _jac)

    def _row_params(self) -> tuple[float, ...]:
        return (self.mu,)
