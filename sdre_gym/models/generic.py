"""SDRE-ready models built from a user's ODE, and convex combinations of factorisations.

:class:`ODEModel` turns any control-affine ``f(x, u)`` and ``h(x)`` into an :class:`~sdre_gym.models.base.SDCModel`:

* ``A(x) = int_0^1 df/dx(x* + s (x - x*), 0) ds`` by Gauss-Legendre quadrature over ``s`` (docs/design.md,
  'Model convention'): ``f(x, 0) = A(x)(x - x*)`` to quadrature error, none for polynomial ``f`` of degree
  below ``2 * n_quad``;
* ``B(x) = df/du(x, 0)``, so ``f(x, u) = A(x)(x - x*) + B(x) u`` for control-affine ``f``;
* ``C(x) = int_0^1 dh/dx(x* + s (x - x*)) ds`` likewise;
* Jacobians by complex-step differentiation (exact to rounding) when ``f`` accepts complex input, else by
  central differences, unless the user gives them.

:class:`ConvexCombinationModel` is the paper's eq. (6): ``A(x, alpha) = alpha A1(x) + (1 - alpha) A2(x)``.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from sdre_gym.models.base import SDCModel
from sdre_gym.validation import as_finite_array, check_int

__all__ = ["ODEModel", "ConvexCombinationModel", "numerical_jacobian", "MAX_DIM", "MAX_QUAD"]

#: the largest state, action or measurement dimension a user model accepts
MAX_DIM = 10_000
#: the most Gauss-Legendre nodes of the integral factorisation
MAX_QUAD = 1_000

Array = np.ndarray


def numerical_jacobian(fun: Callable[[Array], Array], x: Array, method: str = "auto",
                       eps: float | None = None) -> Array:
    """Jacobian of ``fun: (n,) -> (k,)`` at ``x (n,)``, shape ``(k, n)``.

    :param method: ``"complex-step"`` (step ``1e-30 i``, exact to rounding, needs
        ``fun`` to accept complex input), ``"central"`` (step ``eps``, default
        ``cbrt(machine eps) * max(1, |x_j|)``) or ``"auto"`` (complex step, falling
        back on central differences when ``fun`` rejects complex numbers).
    """
    x = np.asarray(x, dtype=np.float64)
    if method in ("auto", "complex-step"):
        try:
            h = 1e-30
            cols = []
            for j in range(x.shape[0]):
                xc = x.astype(np.complex128)
                xc[j] += 1j * h
                with warnings.catch_warnings():
                    warnings.simplefilter("error", np.exceptions.ComplexWarning)
                    val = np.asarray(fun(xc))
                if not np.iscomplexobj(val):
                    raise TypeError("function dropped the imaginary part")
                cols.append(val.imag / h)
            return np.stack(cols, axis=-1)
        except (TypeError, ValueError, np.exceptions.ComplexWarning):
            if method == "complex-step":
                raise
    if method not in ("auto", "central", "complex-step"):
        raise ValueError(f"method must be 'auto', 'complex-step' or 'central', got {method!r}")
    cols = []
    for j in range(x.shape[0]):
        step = eps if eps is not None else np.cbrt(np.finfo(float).eps) * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += step
        xm[j] -= step
        cols.append((np.asarray(fun(xp), dtype=np.float64) - np.asarray(fun(xm), dtype=np.float64)) / (2 * step))
    return np.stack(cols, axis=-1)


def check_dims(n_state: Any, n_action: Any, n_obs: Any) -> tuple[int, int, int]:
    """The dimensions ``(n, m, p)`` of a user model, each an integer in ``[1, MAX_DIM]``."""
    return tuple(check_int(v, k, 1, MAX_DIM) for v, k in ((n_state, "n_state"), (n_action, "n_action"),
                                                          (n_obs, "n_obs")))


def _batched(single: Callable[..., Array], name: str | None = None, user: str | None = None) -> Callable[..., Array]:
    """Lift a method of one state ``(n,)`` to any leading axes by looping (named ``name``, default its own);
    with ``user``, a model built ``vectorized`` calls its attribute ``user`` on the whole batch instead."""

    def wrapper(self: ODEModel, x: Array, *args: Array) -> Array:
        x = np.asarray(x, dtype=np.float64)
        args = tuple(np.asarray(a, dtype=np.float64) for a in args)
        if user is not None and self.vectorized:
            return np.asarray(getattr(self, user)(x, *args))
        if x.ndim == 1:
            return single(self, x, *args)
        lead = x.shape[:-1]
        flat_x = x.reshape(-1, x.shape[-1])
        flat_args = [np.broadcast_to(a, lead + a.shape[-1:]).reshape(-1, a.shape[-1]) for a in args]
        out = np.stack([single(self, flat_x[i], *(a[i] for a in flat_args)) for i in range(flat_x.shape[0])])
        return out.reshape(lead + out.shape[1:])

    wrapper.__doc__ = single.__doc__
    wrapper.__name__ = name or single.__name__
    return wrapper


class ODEModel(SDCModel):
    """An SDRE-ready model from a user's control-affine ODE ``x' = f(x, u)`` and ``y = h(x)``.

    :param f: ``f(x (n,), u (m,)) -> (n,)``, the drift; must be control-affine and satisfy ``f(x*, 0) = 0``.
        Vectorised ``f`` (any leading axes) is used directly when ``vectorized=True``.
    :param h: ``h(x (n,)) -> (p,)``, the noise-free measurement.
    :param n_state: ``n``, an integer in ``[1, MAX_DIM]``.
    :param n_action: ``m``, an integer in ``[1, MAX_DIM]``.
    :param n_obs: ``p``, an integer in ``[1, MAX_DIM]``.
    :param x_target: the equilibrium ``x* (n,)`` (default 0).
    :param jac_x: optional analytic Jacobian ``df/dx (n, n)`` of one state.
    :param jac_u: optional analytic Jacobian ``df/du (n, m)``.
    :param jac_h: optional analytic Jacobian ``dh/dx (p, n)``.
    :param n_quad: Gauss-Legendre nodes for the integral factorisation, in ``[1, MAX_QUAD]``.
    :param diff: ``"auto"``, ``"complex-step"`` or ``"central"`` (see :func:`numerical_jacobian`).
    :param vectorized: ``f`` and ``h`` accept batches ``(..., n)``.
    :param angle_states: indices of state components that are angles: every filter wraps their
        residuals to ``(-pi, pi]`` and averages them on the circle.
    :param angle_outputs: indices of measured components that are angles (innovations wrapped).
    :param dt: the sample interval in s.
    :param substeps: RK4 sub-steps per interval.
    :param process_cov: ``Sigma_w (n, n)``, the noise on the derivative (default ``0.01 I``).
    :param meas_cov: ``Sigma_v (p, p)`` (default ``0.01 I``).
    :param Q: state weight ``(n, n)`` (default ``I``).
    :param R: action weight ``(m, m)`` (default ``I``).
    :param state_low: lower state bound ``(n,)`` (default ``-inf``, stored as ``-1e300``).
    :param state_high: upper state bound ``(n,)`` (default ``inf``, stored as ``1e300``).
    :param action_low: lower action bound ``(m,)`` (default ``-inf``, stored as ``-1e300``).
    :param action_high: upper action bound ``(m,)`` (default ``inf``, stored as ``1e300``).
    :param state_names: names of the state components (default ``x1, x2, ...``).
    :raises ValueError: when ``f(x*, 0)`` is not zero (no SDC form around x*).
    """

    def __init__(
        self, f: Callable[[Array, Array], Array], h: Callable[[Array], Array], *, n_state: int, n_action: int,
        n_obs: int, x_target: Any = None, jac_x: Callable[[Array, Array], Array] | None = None,
        jac_u: Callable[[Array, Array], Array] | None = None, jac_h: Callable[[Array], Array] | None = None,
        n_quad: int = 12, diff: str = "auto", vectorized: bool = False, dt: float = 0.01, process_cov: Any = None,
        meas_cov: Any = None, Q: Any = None, R: Any = None, state_low: Any = -np.inf, state_high: Any = np.inf,
        action_low: Any = -np.inf, action_high: Any = np.inf, substeps: int = 1,
        state_names: tuple[str, ...] | None = None, angle_states: Any = (), angle_outputs: Any = (),
    ) -> None:
        self.n_state, self.n_action, self.n_obs = n, m, p = check_dims(n_state, n_action, n_obs)
        n_quad = check_int(n_quad, "n_quad", 1, MAX_QUAD)
        if diff not in ("auto", "complex-step", "central"):
            raise ValueError(f"diff must be 'auto', 'complex-step' or 'central', got {diff!r}")
        self.state_names = state_names or tuple(f"x{i + 1}" for i in range(self.n_state))
        self.action_names = tuple(f"u{i + 1}" for i in range(self.n_action))
        self._f, self._h = f, h
        self._jac_x, self._jac_u, self._jac_h = jac_x, jac_u, jac_h
        self.diff = diff
        self.vectorized = bool(vectorized)
        self.n_quad = n_quad
        nodes, weights = np.polynomial.legendre.leggauss(self.n_quad)
        self._s = 0.5 * (nodes + 1.0)  # nodes on [0, 1]
        self._w = 0.5 * weights
        bounds = {}
        for name, value, size, fill in (("state_low", state_low, n, -1e300), ("state_high", state_high, n, 1e300),
                                        ("action_low", action_low, m, -1e300), ("action_high", action_high, m, 1e300)):
            arr = np.asarray(value, dtype=np.float64)
            if arr.ndim > 1 or arr.size not in (1, size):
                raise ValueError(f"{name} must be a number or have shape ({size},), got shape {arr.shape}")
            arr = np.broadcast_to(arr, (size,))
            bounds[name] = np.where(np.isfinite(arr), arr, fill)
        super().__init__(
            dt=dt, process_cov=np.eye(n) * 0.01 if process_cov is None else process_cov,
            meas_cov=np.eye(p) * 0.01 if meas_cov is None else meas_cov, Q=np.eye(n) if Q is None else Q,
            R=np.eye(m) if R is None else R, x_target=np.zeros(n) if x_target is None else x_target,
            substeps=substeps, **bounds,
        )
        f0 = np.asarray(f(self.x_target.copy(), np.zeros(m)), dtype=np.float64)
        if f0.shape != (n,):
            raise ValueError(f"f(x, u) must return shape ({n},), got {f0.shape}")
        if np.max(np.abs(f0)) > 1e-9 * (1.0 + np.max(np.abs(self.x_target))):
            raise ValueError(f"f(x_target, 0) must be 0 for an SDC factorisation around x_target, got {f0}")
        h0 = np.asarray(h(self.x_target.copy()), dtype=np.float64)
        if h0.shape != (p,):
            raise ValueError(f"h(x) must return shape ({p},), got {h0.shape}")
        if not (np.isfinite(f0).all() and np.isfinite(h0).all()):
            raise ValueError(f"f(x_target, 0) and h(x_target) must be finite, got {f0} and {h0}")
        self._check_control_affine()
        self._set_angles(angle_states, angle_outputs)

    def _check_control_affine(self) -> None:
        """``f`` must be affine in ``u`` (the SDC form ``A(x)(x - x*) + B(x) u``), checked as
        ``f(x, 2u) - 2 f(x, u) + f(x, 0) = 0`` at a few seeded points near the target with small actions
        (inside any clipping a map may do).

        :raises ValueError: naming ``f`` when it is not.
        """
        rng = np.random.default_rng(0)
        for _ in range(3):
            x = self.x_target + 0.01 * rng.standard_normal(self.n_state)
            u = 0.05 * rng.standard_normal(self.n_action)
            f0, f1, f2 = (np.asarray(self._f(x.copy(), c * u), dtype=np.float64) for c in (0.0, 1.0, 2.0))
            second = f2 - 2.0 * f1 + f0
            scale = 1e-7 * (1.0 + np.abs(f0).max() + np.abs(f1).max() + np.abs(f2).max())
            if np.isfinite(second).all() and np.abs(second).max() > scale:
                raise ValueError("f must be control-affine, f(x, u) = a(x) + B(x) u, for the SDC form; "
                                 f"f(x, 2u) - 2 f(x, u) + f(x, 0) = {second} at x = {x}, u = {u}")

    # -- user functions, batched
    f = _batched(lambda self, x, u: np.asarray(self._f(x, u), dtype=np.float64), "f", "_f")
    h = _batched(lambda self, x: np.asarray(self._h(x), dtype=np.float64), "h", "_h")

    # -- Jacobians of one state
    def _jx1(self, x: Array, u: Array) -> Array:
        if self._jac_x is not None:
            return np.asarray(self._jac_x(x, u), dtype=np.float64).reshape(self.n_state, self.n_state)
        return numerical_jacobian(lambda z: self._f(z, u), x, self.diff)

    def _ju1(self, x: Array, u: Array) -> Array:
        if self._jac_u is not None:
            return np.asarray(self._jac_u(x, u), dtype=np.float64).reshape(self.n_state, self.n_action)
        return numerical_jacobian(lambda v: self._f(x, v), u, self.diff)

    def _jh1(self, x: Array) -> Array:
        if self._jac_h is not None:
            return np.asarray(self._jac_h(x), dtype=np.float64).reshape(self.n_obs, self.n_state)
        return numerical_jacobian(lambda z: np.asarray(self._h(z)), x, self.diff)

    jac_x = _batched(_jx1, "jac_x")
    jac_u = _batched(_ju1, "jac_u")
    jac_h = _batched(_jh1, "jac_h")

    # -- SDC matrices by the integral factorisation
    def _integral(self, jac1: Callable[[Array], Array], x: Array, rows: int) -> Array:
        """``int_0^1 jac1(x* + s (x - x*)) ds`` ``(rows, n)`` by the Gauss-Legendre nodes."""
        e = self.residual_x(x, self.x_target)  # an angle state's whole turns do not count
        out = np.zeros((rows, self.n_state))
        for s, w in zip(self._s, self._w, strict=True):
            out += w * jac1(self.x_target + s * e)
        return out

    @_batched
    def A(self, x: Array) -> Array:
        u0 = np.zeros(self.n_action)
        return self._integral(lambda z: self._jx1(z, u0), x, self.n_state)

    @_batched
    def B(self, x: Array) -> Array:
        return self._ju1(x, np.zeros(self.n_action))

    @_batched
    def C(self, x: Array) -> Array:
        return self._integral(self._jh1, x, self.n_obs)


def _of_base(name: str) -> Callable[..., Array]:
    """The method ``name`` of :class:`SDCModel` (its signature and docstring), run on ``self.base``."""

    @functools.wraps(getattr(SDCModel, name))
    def method(self: ConvexCombinationModel, *args: Any, **kwargs: Any) -> Array:
        return getattr(self.base, name)(*args, **kwargs)

    return method


class ConvexCombinationModel(SDCModel):
    """``A(x, alpha) = alpha A1(x) + (1 - alpha) A2(x)`` (paper eq. 6) of two factorisations of the same drift;
    every other part (``f``, ``h``, ``B``, ``C``, Jacobians, noise, bounds) is the first model's.

    :param model: the model providing ``A1`` and everything else.
    :param other: a second factorisation: an :class:`SDCModel` (its ``A`` is used) or a callable
        ``A2(x (..., n)) -> (..., n, n)``.
    :param alpha: weight of ``A1``, in ``[0, 1]``.
    """

    def __init__(self, model: SDCModel, other: SDCModel | Callable[[Array], Array], alpha: float) -> None:
        alpha = float(as_finite_array(alpha, "alpha", ()))
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {alpha!r}")
        self.alpha = alpha
        self.base = model
        self._A2 = other.A if isinstance(other, SDCModel) else other
        self.n_state, self.n_action, self.n_obs = model.n_state, model.n_action, model.n_obs
        self.state_names, self.action_names = model.state_names, model.action_names
        # share the validated parameters of the base model
        for key in ("dt", "substeps", "process_cov", "meas_cov", "Q", "R", "x_target", "u_target", "state_low",
                    "state_high", "action_low", "action_high"):
            setattr(self, key, getattr(model, key))

    def A(self, x: Array) -> Array:
        return self.alpha * self.base.A(x) + (1.0 - self.alpha) * np.asarray(self._A2(x))

    f = _of_base("f")
    h = _of_base("h")
    B = _of_base("B")
    C = _of_base("C")
    jac_x = _of_base("jac_x")
    jac_u = _of_base("jac_u")
    jac_h = _of_base("jac_h")

