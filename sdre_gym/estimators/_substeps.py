"""Sub-step control shared by the continuous-time filters (explicit Euler over one sample interval)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["check_substep_options", "continuous_noise", "next_step", "next_step_batch"]


def continuous_noise(model: Any, process_cov: Any, meas_cov: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated noise settings of a continuous-time filter (single or batched) on ``model``.

    :param process_cov: intensity ``W`` ``(n, n)``, PSD; default ``model.process_cov * dt``.
    :param meas_cov: measurement covariance ``R`` ``(p, p)``, PD; default ``model.meas_cov``.
    :returns: ``(process_cov, meas_cov, meas_intensity)`` with ``meas_intensity = R dt`` (``R_c``).
    :raises ValueError: naming the bad parameter (wrong shape, NaN/inf, not PSD/PD).
    """
    from sdre_gym.estimators.base import Estimator

    W = Estimator._validated_noise(process_cov, model.process_cov * model.dt, "process_cov", model.n_state,
                                   definite=False)
    R = Estimator._validated_noise(meas_cov, model.meas_cov, "meas_cov", model.n_obs, definite=True)
    return W, R, R * model.dt


def check_substep_options(substeps: Any, max_step: Any, max_substeps: Any) -> tuple[int | None, float, int]:
    """Validate the sub-step options of a continuous-time filter.

    :param substeps: ``None`` (adaptive) or a fixed integer count >= 1.
    :param max_step: bound on ``h * rho`` for adaptive steps, in ``(0, 2)``.
    :param max_substeps: cap on adaptive sub-steps per interval, integer >= 1.
    :raises ValueError: naming the bad parameter.
    """
    if substeps is not None and (isinstance(substeps, bool) or int(substeps) != substeps or substeps < 1):
        raise ValueError(f"substeps must be None (adaptive) or an integer in [1, inf), got {substeps!r}")
    try:
        max_step_f = float(max_step)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"max_step must be a real number in (0, 2), got {max_step!r}") from exc
    if not (0.0 < max_step_f < 2.0):
        raise ValueError(f"max_step must be in (0, 2) (explicit Euler is unstable beyond 2), got {max_step!r}")
    if isinstance(max_substeps, bool) or int(max_substeps) != max_substeps or max_substeps < 1:
        raise ValueError(f"max_substeps must be an integer in [1, inf), got {max_substeps!r}")
    return (None if substeps is None else int(substeps)), max_step_f, int(max_substeps)


def next_step(t_left: float, dt: float, rho: float, max_step: float, max_substeps: int) -> float:
    """Length of the next adaptive Euler sub-step.

    ``h = max_step / rho``, but no shorter than ``dt / max_substeps`` (so an
    interval never takes more than ``max_substeps`` steps) and no longer than
    the time left; a remainder below ``1e-9 dt`` is merged into this step.

    :param t_left: time left in the interval, s.
    :param dt: the sample interval, s.
    :param rho: rate bound of the error dynamics, 1/s (``||A - K C||_inf``).
    :returns: the sub-step in s.
    """
    if not math.isfinite(rho):
        h = dt / max_substeps
    elif rho > 0.0:
        h = max(max_step / rho, dt / max_substeps)
    else:
        h = t_left
    if h >= t_left - 1e-9 * dt:
        return t_left
    return h


def next_step_batch(t_left: Any, dt: float, rho: np.ndarray, max_step: float, max_substeps: int) -> Any:
    """:func:`next_step` elementwise: the same operations, so entry ``i`` equals the scalar's bit for bit.

    :param t_left: time left, s: a float (the first sub-step of every copy) or an array like ``rho``.
    :param rho: rate bounds ``(k,)``, 1/s.
    :returns: the sub-steps ``(k,)`` (a float ``t_left`` when every copy finishes in this one).
    """
    floor = dt / max_substeps
    if (rho > 0.0).all() and np.isfinite(rho).all():  # the common case: two ufuncs and a comparison
        h = np.maximum(max_step / rho, floor)
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.where(rho > 0.0, np.maximum(max_step / rho, floor), t_left)
        h = np.where(np.isfinite(rho), h, floor)
    full = h >= t_left - 1e-9 * dt
    if full.all():
        return t_left
    return np.where(full, t_left, h)
