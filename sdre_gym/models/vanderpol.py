"""The paper's Van der Pol oscillator with multiplicative control.

``x1' = x2``, ``x2' = -x1 - mu (1 - x1^2) x2 + x1 u``, target ``x* = 0``::

    A(x) = [[0, 1], [-1, -mu (1 - x1^2)]],   B(x) = [0, x1]',   C = [1, 0]

Note the paper's sign: the origin is *stable* without control for ``|x1| < 1``
(and the trajectory escapes for large ``|x1|``). ``B`` vanishes at ``x1 = 0``,
where ``(A, B)`` is not controllable but is stabilisable (``A`` is Hurwitz
there), so the Riccati solution stays finite and the gain goes smoothly to 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sdre_gym._validation import check_positive
from sdre_gym.models.base import SDCModel

__all__ = ["VanDerPolModel"]

_ONE = np.array(1.0)


class VanDerPolModel(SDCModel):
    """Van der Pol oscillator ``x2' = -x1 - mu (1 - x1^2) x2 + x1 u``.

    :param mu: nonlinearity coefficient, in ``[0, inf)`` (paper: 0.7).
    :param dt: sample time in s (paper: 0.01).
    :param process_cov: ``Sigma_w`` (default ``0.01 I``, see DESIGN.md).
    :param meas_cov: ``Sigma_v`` (default ``0.01``).
    :param Q: state weight (paper: ``I``).
    :param R: action weight (paper: ``0.1``).
    :param max_action: symmetric action bound (default 20; the full-state SDRE controller
        peaks at 6.1 on the first step in the paper's scenario, about 2.9 on the SDRE-KF estimate).
    :param max_state: safe region ``|x_i| <= max_state``.
    :param substeps: RK4 sub-steps per sample interval.
    """

    n_state = 2
    n_action = 1
    n_obs = 1
    state_names = ("x1", "x2")
    action_names = ("u",)
    companion_form = True

    def __init__(
        self,
        *,
        mu: float = 0.7,
        dt: float = 0.01,
        process_cov: Any = (0.01, 0.01),
        meas_cov: Any = 0.01,
        Q: Any = (1.0, 1.0),
        R: Any = 0.1,
        max_action: float = 20.0,
        max_state: float = 10.0,
        substeps: int = 1,
    ) -> None:
        self.mu = check_positive(mu, "mu", allow_zero=True)
        max_action = check_positive(max_action, "max_action")
        max_state = check_positive(max_state, "max_state")
        super().__init__(
            dt=dt,
            process_cov=process_cov,
            meas_cov=meas_cov,
            Q=Q,
            R=R,
            x_target=(0.0, 0.0),
            state_low=-max_state,
            state_high=max_state,
            action_low=-max_action,
            action_high=max_action,
            substeps=substeps,
        )
        self._mu0 = np.array(self.mu)

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        x1, x2 = x[..., 0], x[..., 1]
        out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (2,)))
        out[..., 0] = x2
        out[..., 1] = -x1 - self.mu * (1.0 - x1 * x1) * x2 + x1 * u[..., 0]
        return out

    def f_scalar(self, x0: float, x1: float, u0: float) -> tuple[float, float]:
        """:meth:`f` of one state in plain floats."""
        return x1, -x0 - self.mu * (1.0 - x0 * x0) * x1 + x0 * u0

    def f_columns(self, x0: np.ndarray, x1: np.ndarray, u0: Any) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`f` on columns (arrays of one shape), the same operations elementwise."""
        return x1, -x0 - self._mu0 * (_ONE - x0 * x0) * x1 + x0 * u0

    heun_n_features = 2

    def heun_features(self, yx: np.ndarray, x1: np.ndarray, u0: Any, h: float, out: np.ndarray) -> None:
        """``[y0^2 y1, x0^2 x1]`` into ``out (..., 2, N)`` from ``yx = [y0, x0]`` ``(..., 2, N)``, with Heun's
        predictor ``y = x + h f(x)`` (``y0 = x0 + h x1`` given).

        The drift is ``x1' = (u - 1) x0 - mu x1 + mu x0^2 x1``: linear in ``x0``, ``x1`` and
        ``x0^2 x1`` (with ``u``-dependent coefficients), so Heun's step is linear in ``x0``, ``x1``
        and these two features (:meth:`heun_matrix`). ``y1 = h (u - 1) x0 + (1 - h mu) x1 + h mu x0^2 x1``.
        """
        u = u0 if isinstance(u0, float) else u0[..., None]
        np.multiply(yx, yx, out=out)  # [y0^2, x0^2]
        p2, p1 = out[..., 0, :], out[..., 1, :]
        np.multiply(p1, x1, out=p1)
        y1 = (h * (u - 1.0)) * yx[..., 1, :] + (1.0 - h * self.mu) * x1 + (h * self.mu) * p1
        np.multiply(p2, y1, out=p2)

    def heun_matrix(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """``(A0, A1)`` ``(2, 5)`` of Heun's step ``x' = (A0 + u A1) [x0, x1, y0^2 y1, x0^2 x1, 1]`` (see
        :meth:`heun_features`). With ``al = u - 1``::

            x0' = (1 + h^2 al/2) x0 + (h - h^2 mu/2) x1 + h^2 mu/2 x0^2 x1
            x1' = h al (1 - h mu/2) x0 + (1 + h/2 (h al - 2 mu + h mu^2)) x1 + h/2 mu (1 - h mu) x0^2 x1
                  + h mu/2 y0^2 y1
        """
        mu = self.mu
        k = h * (1.0 - 0.5 * mu * h)
        A0 = np.array([[1.0 - 0.5 * h * h, h - 0.5 * h * h * mu, 0.0, 0.5 * h * h * mu, 0.0],
                       [-k, 1.0 + 0.5 * h * (h * mu * mu - 2.0 * mu - h), 0.5 * h * mu,
                        0.5 * h * mu * (1.0 - h * mu), 0.0]])
        A1 = np.zeros((2, 5))
        A1[0, 0] = 0.5 * h * h
        A1[1, 0] = k
        A1[1, 1] = 0.5 * h * h
        return A0, A1

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64)[..., :1].copy()

    def h_columns(self, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
        """:meth:`h` on columns: the ``x1`` column itself (not a copy)."""
        return x0

    def A(self, x: np.ndarray) -> np.ndarray:
        x1 = np.asarray(x, dtype=np.float64)[..., 0]
        out = np.zeros(x1.shape + (2, 2))
        out[..., 0, 1] = 1.0
        out[..., 1, 0] = -1.0
        out[..., 1, 1] = -self.mu * (1.0 - x1 * x1)
        return out

    def companion_coeffs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(a, c, b) = (-1, -mu (1 - x1^2), x1)``; ``a`` is a cached read-only array."""
        x1 = np.asarray(x, dtype=np.float64)[..., 0]
        return self._constant_array("a", x1.shape, -1.0), -self.mu * (1.0 - x1 * x1), x1.copy()

    def companion_coeffs_scalar(self, x0: float, x1: float) -> tuple[float, float, float]:
        return -1.0, -self.mu * (1.0 - x0 * x0), x0

    def companion_output(self, x: np.ndarray) -> np.ndarray:
        """``g = 1`` (``C = [1, 0]``), shape ``(...)`` (a cached read-only array)."""
        return self._constant_array("g", np.shape(x)[:-1], 1.0)

    def companion_constants(self) -> dict[str, float]:
        """``a = -1`` and ``g = 1`` do not depend on the state."""
        return {"a": -1.0, "g": 1.0}

    def companion_output_scalar(self, x0: float, x1: float) -> float:
        return 1.0

    def h_scalar(self, x0: float, x1: float) -> float:
        """:meth:`h` of one state in plain floats: ``x1``."""
        return x0

    def B(self, x: np.ndarray) -> np.ndarray:
        x1 = np.asarray(x, dtype=np.float64)[..., 0]
        out = np.zeros(x1.shape + (2, 1))
        out[..., 1, 0] = x1
        return out

    def C(self, x: np.ndarray) -> np.ndarray:
        lead = np.asarray(x).shape[:-1]
        out = np.zeros(lead + (1, 2))
        out[..., 0, 0] = 1.0
        return out

    def jac_x(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        x1, x2 = x[..., 0], x[..., 1]
        lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        out = np.zeros(lead + (2, 2))
        out[..., 0, 1] = 1.0
        out[..., 1, 0] = -1.0 + 2.0 * self.mu * x1 * x2 + u[..., 0]
        out[..., 1, 1] = -self.mu * (1.0 - x1 * x1)
        return out

    def jac_u(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x1 = np.asarray(x, dtype=np.float64)[..., 0]
        lead = np.broadcast_shapes(x1.shape, np.asarray(u).shape[:-1])
        out = np.zeros(lead + (2, 1))
        out[..., 1, 0] = x1
        return out

    def jac_h(self, x: np.ndarray) -> np.ndarray:
        return self.C(x)
