"""State estimators behind one interface: SDRE-KF, EKF, PF, UKF (and a discrete EKF cross-check).

Every estimator is an :class:`Estimator`: ``reset(mean, cov, seed=None)``, then ``update(u, y) ->
mean`` once per sample interval, for one env (a prior mean ``(n,)``) or a batch (``(N, n)``). Build
one by name with :func:`make_estimator`. How each filter reads ``process_cov`` and ``meas_cov``:
``docs/estimators.md``, "The noise reading"; :func:`paper_tuning` is the paper's tuning.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from sdre_gym.estimators.base import Estimator, SeedLike
from sdre_gym.estimators.ekf import DiscreteExtendedKalmanFilter, ExtendedKalmanFilter
from sdre_gym.estimators.pf import ParticleFilter
from sdre_gym.estimators.sdre_kf import SDREKalmanFilter
from sdre_gym.estimators.ukf import UnscentedKalmanFilter
from sdre_gym.models.base import SDCModel

__all__ = [
    "Estimator",
    "SeedLike",
    "SDREKalmanFilter",
    "ExtendedKalmanFilter",
    "DiscreteExtendedKalmanFilter",
    "ParticleFilter",
    "UnscentedKalmanFilter",
    "ESTIMATORS",
    "PAPER_ESTIMATORS",
    "make_estimator",
    "estimator_key",
    "paper_tuning",
    "PAPER_PROCESS_COV",
    "PAPER_MEAS_COV",
    "PAPER_N_PARTICLES",
    "PAPER_PRIOR_COV",
]

#: every estimator by registry name (its class's ``name``)
ESTIMATORS: dict[str, type[Estimator]] = {cls.name: cls for cls in (
    SDREKalmanFilter, ExtendedKalmanFilter, ParticleFilter, UnscentedKalmanFilter, DiscreteExtendedKalmanFilter)}

#: the three filters the paper compares
PAPER_ESTIMATORS: tuple[str, ...] = ("sdre-kf", "ekf", "pf")

#: the paper's "Q_disturbance = diag(0.1, 0.1)", given to every filter as its process_cov
PAPER_PROCESS_COV = 0.1
#: the paper's "R_noise = 0.1", given to every filter as its meas_cov
PAPER_MEAS_COV = 0.1
#: the paper's particle count
PAPER_N_PARTICLES = 500
#: prior covariance ``P0 = PAPER_PRIOR_COV * I`` that reproduces the paper's figures (docs/design.md)
PAPER_PRIOR_COV = 1.0

_SYSTEMS = ("pendulum", "vanderpol", "vdp")


def make_estimator(name: str, model: SDCModel, **kwargs: Any) -> Estimator:
    """Build an estimator by registry name.

    :param name: one of :data:`ESTIMATORS`, as :func:`estimator_key` reads it.
    :param model: the SDC model the filter uses.
    :param kwargs: the estimator's own keyword arguments (``process_cov``, ``meas_cov``, ``n_particles``, ...).
    :raises ValueError: for an unknown name.
    """
    return ESTIMATORS[estimator_key(name)](model, **kwargs)


def estimator_key(name: Any) -> str:
    """The registry key of an estimator ``name``: case-insensitive, ``_`` and ``-`` alike, ``"sdrekf"`` too.

    :raises ValueError: for a non-string or an unknown name.
    """
    if not isinstance(name, str):
        raise ValueError(f"name must be a string, one of {sorted(ESTIMATORS)}, got {name!r}")
    key = name.strip().lower().replace("_", "-")
    if key == "sdrekf":
        key = "sdre-kf"
    if key not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; choose one of {sorted(ESTIMATORS)}")
    return key


def paper_tuning(
    system: str = "pendulum", estimator: str | None = None, *, n_particles: int = PAPER_N_PARTICLES
) -> dict[str, Any]:
    """The filter tuning that reproduces the paper (``docs/design.md``, "Reading the paper's numbers").

    ``process_cov = 0.1 I`` and ``meas_cov = 0.1`` for every filter, each read as the filter reads
    its noise (``docs/estimators.md``, "The noise reading"), plus 500 particles for the PF; the prior
    that goes with it is ``P0 = I`` around the env's ``prior_mean``/``prior_cov``.

    :param system: ``"pendulum"`` or ``"vanderpol"`` (or an env id such as ``"SDREPendulum-v0"``).
    :param estimator: a registry name; ``"pf"`` adds ``n_particles``.
    :param n_particles: the PF's particle count (default the paper's 500).
    :returns: keyword arguments for the estimator's constructor (fresh arrays).
    :raises ValueError: for an unknown system or estimator.
    """
    key = re.sub(r"[^a-z]", "", str(system).lower().removeprefix("sdre").split("-v")[0])
    key = key.removeprefix("sdre")
    if key not in _SYSTEMS:
        raise ValueError(f"system must be 'pendulum' or 'vanderpol', got {system!r}")
    out: dict[str, Any] = {"process_cov": PAPER_PROCESS_COV * np.eye(2), "meas_cov": np.array([[PAPER_MEAS_COV]])}
    if estimator is not None and estimator_key(estimator) == "pf":
        out["n_particles"] = int(n_particles)
    return out
