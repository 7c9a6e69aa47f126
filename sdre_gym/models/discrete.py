"""Discrete-time models: a user's map ``x_{k+1} = F(x_k, u_k) + w_k``, ``w_k ~ N(0, step_cov)``, in SDC form.

How a map fits the library's one convention is in docs/design.md, 'Model convention': the ``process_cov``
keyword is the per-step covariance, stored as ``Sigma_w = step_cov / dt^2`` (:attr:`step_cov` gives it back);
:meth:`flow` is ``F`` itself; ``F(x, u) - x* = A(x)(x - x*) + B(x) u`` with the integral factorisation of
``dF/dx`` (as :class:`~sdre_gym.models.ODEModel` builds it) and ``B(x) = dF/du(x, 0)`` for a map affine in
``u``. :meth:`f` is that increment ``F(x, u) - x*``, not a time derivative: the continuous-time filters refuse
discrete models.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sdre_gym.models.generic import ODEModel, check_dims
from sdre_gym.validation import as_finite_array, check_covariance, check_positive

__all__ = ["DiscreteModel"]

Array = np.ndarray


class DiscreteModel(ODEModel):
    """A discrete-time model from a user's map ``F(x, u)`` and measurement ``h(x)``.

    :param F: ``F(x (n,), u (m,)) -> (n,)``, the next state; ``F(x_target, 0)`` must equal
        ``x_target``.
    :param h: ``h(x (n,)) -> (p,)``.
    :param n_state: ``n``, an integer in ``[1, MAX_DIM]``.
    :param n_action: ``m``, an integer in ``[1, MAX_DIM]``.
    :param n_obs: ``p``, an integer in ``[1, MAX_DIM]``.
    :param x_target: the fixed point ``x* (n,)`` (default 0).
    :param dt: the step in seconds (default 1: a map without a physical step).
    :param process_cov: per-step covariance of ``w_k``, ``(n, n)`` PSD (default ``1e-4 I``).
    :param meas_cov: ``(p, p)`` PD (default ``1e-2 I``).
    :param jac_x: optional Jacobian ``dF/dx (n, n)`` of one state.
    :param jac_u: optional Jacobian ``dF/du (n, m)``.
    :param jac_h: optional Jacobian ``dh/dx (p, n)``.
    :param kwargs: the other :class:`~sdre_gym.models.ODEModel` keywords (``Q``, ``R``, ``state_low``/``state_high``,
        ``action_low``/``action_high``, ``n_quad``, ``diff``, ``state_names``, ``angle_states``, ``angle_outputs``).
    :raises ValueError: naming the argument when ``F`` has the wrong shape, is not finite at the target or does
        not fix it.
    """

    time_model = "discrete"

    def __init__(
        self, F: Callable[[Array, Array], Array], h: Callable[[Array], Array], *, n_state: int, n_action: int,
        n_obs: int, x_target: Any = None, dt: float = 1.0, process_cov: Any = None, meas_cov: Any = None,
        jac_x: Callable[[Array, Array], Array] | None = None, jac_u: Callable[[Array, Array], Array] | None = None,
        jac_h: Callable[[Array], Array] | None = None, **kwargs: Any,
    ) -> None:
        if not callable(F):
            raise ValueError(f"F must be a callable F(x, u) -> (n,), got {F!r}")
        dt = check_positive(dt, "dt")
        n, m, p = check_dims(n_state, n_action, n_obs)
        target = np.zeros(n) if x_target is None else as_finite_array(x_target, "x_target")
        if target.shape != (n,):
            raise ValueError(f"x_target must have shape ({n},), got {target.shape}")
        try:
            F0 = np.asarray(F(target.copy(), np.zeros(m)), dtype=np.float64)
        except Exception as exc:  # the user's function: report which argument failed
            raise ValueError(f"F(x_target, 0) failed: {exc!r}") from exc
        if F0.shape != (n,):
            raise ValueError(f"F(x, u) must return shape ({n},), got {F0.shape}")
        if not np.isfinite(F0).all():
            raise ValueError(f"F(x_target, 0) must be finite, got {F0}")
        if np.max(np.abs(F0 - target)) > 1e-9 * (1.0 + np.max(np.abs(target))):
            raise ValueError(f"F(x_target, 0) must equal x_target (a fixed point), got {F0} for {target}")
        step_cov = check_covariance(1e-4 * np.eye(n) if process_cov is None else process_cov, "process_cov", n)
        self._F = F
        self._target_copy = target.copy()
        super().__init__(
            lambda x, u: F(x, u) - self._target_copy, h, n_state=n, n_action=m, n_obs=p,
            x_target=target, jac_x=jac_x, jac_u=jac_u, jac_h=jac_h, dt=dt, process_cov=step_cov / dt**2,
            meas_cov=meas_cov, **kwargs,
        )

    @property
    def step_cov(self) -> np.ndarray:
        """The per-step process covariance ``dt^2 Sigma_w``, ``(n, n)``."""
        return self.process_cov * self.dt**2

    def flow(self, x: np.ndarray, u: np.ndarray, dt: float | None = None, substeps: int | None = None) -> np.ndarray:
        """One step of the map, ``F(x, u)``; ``x (..., n)``, ``u (..., m)`` -> ``(..., n)``.

        :param dt: ``None`` or the model's ``dt`` (a map has one step).
        :param substeps: ``None`` or 1.
        """
        if dt is not None and dt != self.dt:
            raise ValueError(f"dt must be the model's step {self.dt} for a discrete model, got {dt!r}")
        if substeps not in (None, 1):
            raise ValueError(f"substeps must be 1 for a discrete model, got {substeps!r}")
        lead, X, U = self._batch(x, u)
        out = np.stack([np.asarray(self._F(X[i], U[i]), dtype=np.float64) for i in range(X.shape[0])]) \
            if X.shape[0] else np.empty((0, self.n_state))
        return out.reshape(lead + (self.n_state,))
