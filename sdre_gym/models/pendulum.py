"""The paper's simple pendulum, held upright.

``m l theta'' = -m g sin(theta) - k l theta' + T / l``; state ``x = (theta, omega)``
in rad and rad/s (the *unwrapped* angle, measured from hanging straight down),
action ``u = (T,)`` in N m. The target is the upright ``x* = (pi, 0)``.

In error coordinates ``e = theta - pi`` (``sin(theta) = -sin(e)``)::

    A(x) = [[0, 1], [(g/l) sin(e)/e, -k/m]],   B = [0, 1/(m l^2)]',   C = [1, 0]

``sin(e)/e`` is evaluated as written, and as exactly 1 at ``e = 0``. With this
factorisation ``(A(x), B)`` is controllable everywhere. The paper prints the
factorisation around ``theta = 0`` (``-(g/l) sin(theta)/theta``), which regulates
to the hanging position; error coordinates are needed to hold it upright.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_gym._validation import check_positive
from sdre_gym.models.base import SDCModel

__all__ = ["PendulumModel"]



def _sin_ratio(e: np.ndarray) -> np.ndarray:
    """``sin(e)/e`` elementwise, exactly 1 where ``e == 0`` (NaN stays NaN)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.sin(e) / e
    if not math.isfinite(r.sum()):  # 0/0 where e == 0 exactly (or a non-finite e)
        r = np.where(e == 0.0, 1.0, r)
    return r


class PendulumModel(SDCModel):
    """Simple pendulum with viscous friction, regulated to the upright.

    :param m: bob mass in kg, in ``(0, inf)`` (paper: 0.5).
    :param l: rod length in m, in ``(0, inf)`` (paper: 1.5).
    :param k: friction coefficient in kg/s, in ``[0, inf)`` (paper: 0.5).
    :param g: gravity in m/s^2, in ``[0, inf)`` (9.81).
    :param dt: sample time in s (paper: 0.01).
    :param process_cov: ``Sigma_w`` (default ``0.01 I``: the paper's "0.1" read
        as a standard deviation, see DESIGN.md).
    :param meas_cov: ``Sigma_v`` in rad^2 (default ``0.01``).
    :param Q: state weight (paper: ``diag(10, 10)``).
    :param R: action weight (paper: ``0.1``).
    :param max_torque: symmetric action bound in N m (default 50: the SDRE
        controller peaks at 9.7 N m, on the first step, in the paper's scenario).
    :param max_angle_error: safe region ``|theta - pi| <= max_angle_error`` rad.
    :param max_speed: safe region ``|omega| <= max_speed`` rad/s.
    :param substeps: RK4 sub-steps per sample interval.
    """

    n_state = 2
    n_action = 1
    n_obs = 1
    state_names = ("theta", "theta_dot")
    action_names = ("torque",)
    companion_form = True

    def __init__(
        self,
        *,
        m: float = 0.5,
        l: float = 1.5,  # noqa: E741 - the paper's symbol
        k: float = 0.5,
        g: float = 9.81,
        dt: float = 0.01,
        process_cov: Any = (0.01, 0.01),
        meas_cov: Any = 0.01,
        Q: Any = (10.0, 10.0),
        R: Any = 0.1,
        max_torque: float = 50.0,
        max_angle_error: float = 2.0 * np.pi,
        max_speed: float = 50.0,
        substeps: int = 1,
    ) -> None:
        self.m = check_positive(m, "m")
        self.l = check_positive(l, "l")
        self.k = check_positive(k, "k", allow_zero=True)
        self.g = check_positive(g, "g", allow_zero=True)
        max_torque = check_positive(max_torque, "max_torque")
        max_angle_error = check_positive(max_angle_error, "max_angle_error")
        max_speed = check_positive(max_speed, "max_speed")
        super().__init__(
            dt=dt,
            process_cov=process_cov,
            meas_cov=meas_cov,
            Q=Q,
            R=R,
            x_target=(np.pi, 0.0),
            state_low=(np.pi - max_angle_error, -max_speed),
            state_high=(np.pi + max_angle_error, max_speed),
            action_low=-max_torque,
            action_high=max_torque,
            substeps=substeps,
        )
        self._g_l = self.g / self.l
        self._k_m = self.k / self.m
        self._b = 1.0 / (self.m * self.l**2)
        self._ngl0, self._km0, self._b0 = np.array(-self._g_l), np.array(self._k_m), np.array(self._b)

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        theta, omega = x[..., 0], x[..., 1]
        out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (2,)))
        out[..., 0] = omega
        out[..., 1] = -self._g_l * np.sin(theta) - self._k_m * omega + self._b * u[..., 0]
        return out

    def f_scalar(self, x0: float, x1: float, u0: float) -> tuple[float, float]:
        """:meth:`f` of one state in plain floats (``(theta, omega, T) -> (omega, omega')``)."""
        return x1, -self._g_l * math.sin(x0) - self._k_m * x1 + self._b * u0

    def f_columns(self, x0: np.ndarray, x1: np.ndarray, u0: Any) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`f` on columns (arrays of one shape), the same operations elementwise."""
        # 0-d array constants: the values of -g/l, k/m, b as in f, without numpy's per-call float conversion
        return x1, self._ngl0 * np.sin(x0) - self._km0 * x1 + self._b0 * u0

    heun_n_features = 2

    def heun_features(self, yx: np.ndarray, x1: np.ndarray, u0: Any, h: float, out: np.ndarray) -> None:
        """``[sin(y0), sin(x0)]`` into ``out (..., 2, N)`` from ``yx = [y0, x0]`` ``(..., 2, N)``, with Heun's
        predictor ``y0 = x0 + h x1``: one ``sin`` call. The drift is ``x1' = -(g/l) sin(x0) - (k/m) x1 +
        b T``, so Heun's step is linear in ``x0``, ``x1``, these two and ``T`` (:meth:`heun_matrix`)."""
        np.sin(yx, out=out)

    def heun_matrix(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """``(A0, A1)`` ``(2, 5)`` of Heun's step ``x' = (A0 + T A1) [x0, x1, sin(y0), sin(x0), 1]`` (see
        :meth:`heun_features`). With ``F = -(g/l) sin``, ``c = -k/m``, ``a1 = F(x0) + c x1 + b T``, the
        predictor ``y = x + h f(x)`` and ``b1 = F(y0) + c y1 + b T``::

            x0' = x0 + (h + h^2 c/2) x1 + h^2/2 F(x0)                       + h^2 b/2 T
            x1' = (1 + h c + (h c)^2/2) x1 + h/2 (1 + h c) F(x0) + h/2 F(y0) + h b (1 + h c/2) T
        """
        c, b, G = -self._k_m, self._b, -self._g_l
        hc = h * c
        A0 = np.array([[1.0, h + 0.5 * h * hc, 0.0, 0.5 * h * h * G, 0.0],
                       [0.0, 1.0 + hc + 0.5 * hc * hc, 0.5 * h * G, 0.5 * h * (1.0 + hc) * G, 0.0]])
        A1 = np.zeros((2, 5))
        A1[:, 4] = 0.5 * h * h * b, h * b * (1.0 + 0.5 * hc)
        return A0, A1

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64)[..., :1].copy()

    def h_columns(self, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
        """:meth:`h` on columns: the angle column itself (not a copy)."""
        return x0

    def A(self, x: np.ndarray) -> np.ndarray:
        e = np.asarray(x, dtype=np.float64)[..., 0] - np.pi
        out = np.zeros(e.shape + (2, 2))
        out[..., 0, 1] = 1.0
        out[..., 1, 0] = self._g_l * _sin_ratio(e)
        out[..., 1, 1] = -self._k_m
        return out

    def companion_coeffs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(a, c, b)`` of ``A(x)``, ``B``: ``a = (g/l) sin(e)/e`` as in :meth:`A`; ``c``, ``b`` are
        constant (cached read-only arrays)."""
        e = np.asarray(x, dtype=np.float64)[..., 0] - np.pi
        a = self._g_l * _sin_ratio(e)
        shape = a.shape
        return a, self._constant_array("c", shape, -self._k_m), self._constant_array("b", shape, self._b)

    def companion_coeffs_scalar(self, x0: float, x1: float) -> tuple[float, float, float]:
        """:meth:`companion_coeffs` of one state in plain floats (the same operations, so the
        scalar, the vectorised and the matrix forms agree bit for bit wherever ``math.sin`` and
        ``np.sin`` do)."""
        e = x0 - math.pi
        a = self._g_l * (math.sin(e) / e) if e != 0.0 else self._g_l
        return a, -self._k_m, self._b

    def companion_output(self, x: np.ndarray) -> np.ndarray:
        """``g = 1`` (``C = [1, 0]``), shape ``(...)`` (a cached read-only array)."""
        return self._constant_array("g", np.shape(x)[:-1], 1.0)

    def companion_constants(self) -> dict[str, float]:
        """``c = -k/m``, ``b = 1/(m l^2)`` and ``g = 1`` do not depend on the state."""
        return {"c": -self._k_m, "b": self._b, "g": 1.0}

    def companion_output_scalar(self, x0: float, x1: float) -> float:
        return 1.0

    def h_scalar(self, x0: float, x1: float) -> float:
        """:meth:`h` of one state in plain floats: the angle."""
        return x0

    def B(self, x: np.ndarray) -> np.ndarray:
        lead = np.asarray(x).shape[:-1]
        out = np.zeros(lead + (2, 1))
        out[..., 1, 0] = self._b
        return out

    def C(self, x: np.ndarray) -> np.ndarray:
        lead = np.asarray(x).shape[:-1]
        out = np.zeros(lead + (1, 2))
        out[..., 0, 0] = 1.0
        return out

    def jac_x(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        lead = np.broadcast_shapes(x.shape[:-1], np.asarray(u).shape[:-1])
        out = np.zeros(lead + (2, 2))
        out[..., 0, 1] = 1.0
        out[..., 1, 0] = -self._g_l * np.cos(x[..., 0])
        out[..., 1, 1] = -self._k_m
        return out

    def jac_u(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        lead = np.broadcast_shapes(np.asarray(x).shape[:-1], np.asarray(u).shape[:-1])
        out = np.zeros(lead + (2, 1))
        out[..., 1, 0] = self._b
        return out

    def jac_h(self, x: np.ndarray) -> np.ndarray:
        return self.C(x)
