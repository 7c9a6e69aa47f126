"""SDC models shared by several test modules."""

from __future__ import annotations

import numpy as np

from sdre_gym.models.base import SDCModel


class HalfBlindModel(SDCModel):
    """``A = [[0, 1], [-1, -1]]``, ``h(x) = max(x1, 0) x1``: ``C(x) = [max(x1, 0), 0]`` vanishes for
    ``x1 <= 0``, where ``(A, C)`` is unobservable (and at the target)."""

    n_state, n_action, n_obs = 2, 1, 1

    def __init__(self, companion: bool = True) -> None:
        self.companion_form = companion
        super().__init__(dt=0.01, process_cov=0.01 * np.eye(2), meas_cov=0.01, Q=np.eye(2), R=1.0,
                         x_target=np.zeros(2), state_low=-10, state_high=10, action_low=-5, action_high=5)

    def f(self, x, u):
        x = np.asarray(x)
        return np.stack([x[..., 1], -x[..., 0] - x[..., 1] + np.asarray(u)[..., 0]], axis=-1)

    def h(self, x):
        x1 = np.asarray(x)[..., :1]
        return np.maximum(x1, 0.0) * x1

    def A(self, x):
        return np.broadcast_to(np.array([[0.0, 1.0], [-1.0, -1.0]]), np.shape(x)[:-1] + (2, 2)).copy()

    def B(self, x):
        return np.broadcast_to(np.array([[0.0], [1.0]]), np.shape(x)[:-1] + (2, 1)).copy()

    def C(self, x):
        x1 = np.asarray(x)[..., 0]
        out = np.zeros(x1.shape + (1, 2))
        out[..., 0, 0] = np.maximum(x1, 0.0)
        return out

    def jac_x(self, x, u):
        return self.A(x)

    def jac_u(self, x, u):
        return self.B(x)

    def jac_h(self, x):
        x1 = np.asarray(x)[..., 0]
        out = np.zeros(x1.shape + (1, 2))
        out[..., 0, 0] = 2.0 * np.maximum(x1, 0.0)
        return out
