"""Options shared by the continuous-time filters (SDRE-KF, EKF): noise intensities and sub-steps.

A continuous-time filter reads ``process_cov`` as the process-noise intensity ``W`` and
the sampled-measurement covariance ``R`` as the intensity ``R_c = R dt`` (see
:mod:`sdre_gym.estimators`); each sample interval is integrated in ``substeps`` equal
sub-steps of ``dt / substeps`` seconds. These options apply to continuous-time models; on a
:class:`~sdre_gym.models.DiscreteModel` the SDRE-KF reads its noise as the discrete filters do
(see :mod:`sdre_gym.estimators.sdre_kf`) and the continuous EKF refuses the model.
"""

from __future__ import annotations

import contextlib
import operator
from typing import Any

import numpy as np

from sdre_gym.models.base import SDCModel
from sdre_gym.validation import check_covariance

__all__ = ["MAX_SUBSTEPS", "check_substeps", "continuous_noise"]

#: the largest accepted ``substeps``: beyond it a sub-step is far below any time scale a
#: model at a sample time of ``dt`` resolves, and an update would take seconds
MAX_SUBSTEPS = 10_000


def check_substeps(value: Any, name: str = "substeps") -> int:
    """``value`` as an ``int`` in ``[1, MAX_SUBSTEPS]``: a Python or numpy integer.

    :raises ValueError: naming ``name`` and the range for anything else (``bool``, floats
        such as ``1.5`` or ``4.0``, NaN, inf, strings, ``None``, a value out of range).
    """
    if not isinstance(value, bool | np.bool_):
        with contextlib.suppress(TypeError):
            k = operator.index(value)
            if 1 <= k <= MAX_SUBSTEPS:
                return int(k)
    raise ValueError(f"{name} must be an integer in [1, {MAX_SUBSTEPS}], got {value!r}")


def continuous_noise(model: SDCModel, process_cov: Any, meas_cov: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated noise settings of a continuous-time filter on ``model``.

    :param process_cov: intensity ``W`` ``(n, n)`` in (state units)^2 / s, symmetric PSD (a
        scalar or a vector means a diagonal); default ``model.process_cov * dt`` (matched to
        the env's per-step noise ``dt w``, increment covariance ``Sigma_w dt^2``).
    :param meas_cov: sampled-measurement covariance ``R`` ``(p, p)``, symmetric PD; default
        ``model.meas_cov``.
    :returns: ``(W, R, R_c)`` with ``R_c = R dt`` the measurement-noise intensity.
    :raises ValueError: naming the bad parameter (wrong shape, NaN/inf, not PSD/PD).
    """
    W = check_covariance(model.process_cov * model.dt if process_cov is None else process_cov,
                         "process_cov", model.n_state)
    R = check_covariance(model.meas_cov if meas_cov is None else meas_cov, "meas_cov", model.n_obs, definite=True)
    Rc = R * model.dt
    if not np.all(np.isfinite(Rc)) or np.linalg.eigvalsh(Rc).min() <= 0.0:
        raise ValueError(f"meas_cov * dt must be positive definite and finite, got {Rc.tolist()}")
    return W, R, Rc
