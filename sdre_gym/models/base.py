"""The model interface: a controlled stochastic system in state-dependent-coefficient form.

A model is the single source of truth that the simulator integrates, that every
estimator filters with and that the SDRE agent controls with::

    x_{k+1} = Phi_dt(x_k, u_k) + dt * w_k,    w_k ~ N(0, Sigma_w)   (RK4 flow, zero-order hold)
    y_k     = h(x_k) + v_k,                   v_k ~ N(0, Sigma_v)
    f(x, u) = A(x) (x - x*) + B(x) u                                 (SDC form around x*)
    h(x)    = h(x*) + C(x) (x - x*)

``Sigma_w`` is the covariance of the noise *on the derivative*, drawn once per
sample interval; it is the same as continuous-time white noise of intensity
``Sigma_w * dt`` (increment covariance ``Sigma_w * dt**2``).

Shapes: every function accepts one state ``(n,)`` or a batch ``(N, n)`` (any
leading axes, in fact) and returns arrays with the same leading axes:
``f -> (..., n)``, ``h -> (..., p)``, ``A -> (..., n, n)``, ``B -> (..., n, m)``,
``C -> (..., p, n)``, ``jac_x -> (..., n, n)``, ``jac_u -> (..., n, m)``,
``jac_h -> (..., p, n)``. Actions ``u`` have shape ``(..., m)`` and broadcast
against the state's leading axes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from sdre_gym._validation import as_finite_array, check_covariance, check_positive

__all__ = ["SDCModel", "scalar_twin", "companion_functions", "companion_constants", "batch_companion_functions"]

_TWO = np.array(2.0)


class SDCModel(ABC):
    """Abstract base of every sdre-gym model.

    :param dt: sample time in seconds, in ``(0, inf)``.
    :param process_cov: ``Sigma_w``, covariance of the per-step noise on the
        derivative, ``(n, n)`` symmetric positive semi-definite (a scalar or a
        vector means a diagonal matrix). Units: (state units / s)^2.
    :param meas_cov: ``Sigma_v``, measurement-noise covariance ``(p, p)``,
        symmetric positive definite.
    :param Q: state cost weight ``(n, n)``, symmetric PSD.
    :param R: action cost weight ``(m, m)``, symmetric PD.
    :param x_target: target (equilibrium) state ``(n,)``.
    :param state_low: lower corner ``(n,)`` of the safe region (may be ``-inf``).
    :param state_high: upper corner ``(n,)`` of the safe region (may be ``inf``).
    :param action_low: lower action bound ``(m,)``.
    :param action_high: upper action bound ``(m,)``.
    :param substeps: RK4 sub-steps per sample interval, an integer >= 1.
    """

    n_state: int = 0
    n_action: int = 0
    n_obs: int = 0
    state_names: tuple[str, ...] = ()
    action_names: tuple[str, ...] = ()
    #: True when ``A``/``B`` have the single-input companion form
    #: ``A = [[0, 1], [a, c]]``, ``B = [0, b]'`` and ``C = [gamma, 0]``; the
    #: Riccati fast paths use it.
    companion_form: bool = False

    def __init__(
        self,
        *,
        dt: float,
        process_cov: Any,
        meas_cov: Any,
        Q: Any,
        R: Any,
        x_target: Any,
        state_low: Any,
        state_high: Any,
        action_low: Any,
        action_high: Any,
        substeps: int = 1,
    ) -> None:
        n, m, p = self.n_state, self.n_action, self.n_obs
        self.dt = check_positive(dt, "dt")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be an integer in [1, inf), got {substeps!r}")
        self.substeps = int(substeps)
        self.process_cov = check_covariance(process_cov, "process_cov", n)
        self.meas_cov = check_covariance(meas_cov, "meas_cov", p, definite=True)
        self.Q = check_covariance(Q, "Q", n)
        self.R = check_covariance(R, "R", m, definite=True)
        self.x_target = as_finite_array(x_target, "x_target", (n,))
        self.state_low = self._bound(state_low, "state_low", n)
        self.state_high = self._bound(state_high, "state_high", n)
        if np.any(self.state_low >= self.state_high):
            raise ValueError("state_low must be below state_high in every component")
        self.action_low = as_finite_array(np.broadcast_to(action_low, (m,)), "action_low", (m,))
        self.action_high = as_finite_array(np.broadcast_to(action_high, (m,)), "action_high", (m,))
        if np.any(self.action_low >= self.action_high):
            raise ValueError("action_low must be below action_high in every component")
        if np.any((self.x_target < self.state_low) | (self.x_target > self.state_high)):
            raise ValueError("x_target must lie inside [state_low, state_high]")
        self.u_target = np.zeros(m)
        #: the trusted plain-float drift (see :func:`scalar_twin`), or None
        self._f2 = scalar_twin(self, "f_scalar", "f")

    @staticmethod
    def _bound(value: Any, name: str, n: int) -> np.ndarray:
        arr = np.array(np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)))
        if np.any(np.isnan(arr)):
            raise ValueError(f"{name} must not contain NaN, got {arr!r}")
        return arr

    # ------------------------------------------------------------------ dynamics
    @abstractmethod
    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Drift ``dx/dt = f(x, u)``; ``x (..., n)``, ``u (..., m)`` -> ``(..., n)``."""

    @abstractmethod
    def h(self, x: np.ndarray) -> np.ndarray:
        """Noise-free measurement ``y = h(x)``; ``(..., n)`` -> ``(..., p)``."""

    @abstractmethod
    def A(self, x: np.ndarray) -> np.ndarray:
        """SDC state matrix at ``x``: ``f(x, u) = A(x)(x - x*) + B(x) u``; ``(..., n, n)``."""

    @abstractmethod
    def B(self, x: np.ndarray) -> np.ndarray:
        """SDC input matrix at ``x``; ``(..., n, m)``."""

    @abstractmethod
    def C(self, x: np.ndarray) -> np.ndarray:
        """SDC output matrix: ``h(x) = h(x*) + C(x)(x - x*)``; ``(..., p, n)``."""

    @abstractmethod
    def jac_x(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Jacobian ``df/dx`` at ``(x, u)``; ``(..., n, n)``."""

    @abstractmethod
    def jac_u(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Jacobian ``df/du`` at ``(x, u)``; ``(..., n, m)``."""

    @abstractmethod
    def jac_h(self, x: np.ndarray) -> np.ndarray:
        """Jacobian ``dh/dx`` at ``x``; ``(..., p, n)``."""

    def companion_coeffs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(a, c, b)`` with ``A(x) = [[0, 1], [a, c]]``, ``B(x) = [0, b]'`` (companion models only).

        Vectorised over leading axes; each output has shape ``(...)``. The Riccati
        fast paths use it to skip building 2x2 arrays.
        """
        if not self.companion_form:
            raise NotImplementedError(f"{type(self).__name__} is not in companion form")
        A, B = self.A(x), self.B(x)
        return A[..., 1, 0], A[..., 1, 1], B[..., 1, 0]

    def companion_coeffs_scalar(self, x0: float, x1: float) -> tuple[float, float, float]:
        """Plain-float twin of :meth:`companion_coeffs` for one state ``(x0, x1)``."""
        a, c, b = self.companion_coeffs(np.array([x0, x1]))
        return float(a), float(c), float(b)

    def companion_output(self, x: np.ndarray) -> np.ndarray:
        """``g`` with ``C(x) = [g, 0]`` (companion models with one output only), shape ``(...)``.

        Vectorised over leading axes, like :meth:`companion_coeffs`; the SDRE-KF
        fast paths use it to skip building ``(..., 1, 2)`` arrays.
        """
        if not self.companion_form:
            raise NotImplementedError(f"{type(self).__name__} is not in companion form")
        return np.asarray(self.C(x))[..., 0, 0]

    def companion_output_scalar(self, x0: float, x1: float) -> float:
        """Plain-float twin of :meth:`companion_output` for one state ``(x0, x1)``."""
        return float(self.companion_output(np.array([x0, x1])))

    def companion_constants(self) -> dict[str, float]:
        """The companion coefficients that do not depend on the state, as plain floats.

        Keys among ``"a"``, ``"c"``, ``"b"`` (:meth:`companion_coeffs`) and ``"g"``
        (:meth:`companion_output`); each value must equal what those methods return
        everywhere. The batched SDRE-KF and :class:`~agents.SDREAgent` then use
        scalars in place of constant arrays, which saves array operations (read
        through :func:`companion_constants`, which trusts a model's own version only
        where it mirrors the model's ``A``, ``B``, ``C``). Default: none.
        """
        return {}

    def _constant_array(self, name: str, shape: tuple[int, ...], value: float) -> np.ndarray:
        """A read-only array of ``shape`` filled with ``value``, cached per ``(name, shape)``.

        For the constant outputs of :meth:`companion_coeffs` / :meth:`companion_output`:
        building them anew on every call costs as much as a small array operation.
        """
        cache = self.__dict__.setdefault("_constant_arrays", {})
        key = (name, shape)
        arr = cache.get(key)
        if arr is None:
            if len(cache) >= 32:
                cache.clear()
            arr = np.full(shape, value)
            arr.flags.writeable = False
            cache[key] = arr
        return arr

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_constant_arrays", None)  # a cache: rebuilt on demand
        return state

    # ------------------------------------------------------------ derived tools
    def error(self, x: np.ndarray) -> np.ndarray:
        """State error ``x - x*`` (``(..., n)``)."""
        return np.asarray(x, dtype=np.float64) - self.x_target

    def flow(
        self,
        x: np.ndarray,
        u: np.ndarray,
        dt: float | None = None,
        substeps: int | None = None,
    ) -> np.ndarray:
        """Noise-free RK4 flow ``Phi_dt(x, u)`` under zero-order hold.

        :param x: state ``(..., n)``.
        :param u: action ``(..., m)``, held constant over the interval.
        :param dt: interval in seconds (default: the model's ``dt``).
        :param substeps: RK4 sub-steps (default: the model's ``substeps``).
        :returns: state after ``dt``, ``(..., n)``.
        """
        dt = self.dt if dt is None else dt
        k = self.substeps if substeps is None else substeps
        h = dt / k
        x = np.asarray(x, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        f2 = self._f2 if "_f2" in self.__dict__ else scalar_twin(self, "f_scalar", "f")
        if f2 is not None and x.shape == (2,) and u.shape == (1,):
            return np.array(self._rk4_scalar(f2, float(x[0]), float(x[1]), float(u[0]), h, k))
        f = self.f
        for _ in range(k):
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    #: Optional plain-float drift ``f_scalar(x0, x1, u0) -> (dx0, dx1)`` of a 2-state,
    #: 1-input model. When set, :meth:`flow` of one state runs in Python floats
    #: (about 10x faster than numpy on 2-vectors); the results agree with the
    #: array path to rounding (``math.sin`` and ``np.sin`` may differ in the last bit).
    f_scalar: Any = None

    #: Optional plain-float measurement ``h_scalar(x0, x1) -> y0`` of a 2-state,
    #: 1-output model (the env's and the filters' scalar fast paths use it).
    h_scalar: Any = None

    #: Optional *column* twins of a 2-state, 1-input (1-output) model:
    #: ``f_columns(x0, x1, u0) -> (dx0, dx1)`` and ``h_columns(x0, x1) -> y0`` on
    #: arrays of one shape (columns of a batch, e.g. ``(N,)`` or ``(N, particles)``),
    #: performing elementwise exactly the floating-point operations of :meth:`f` /
    #: :meth:`h` (and of ``f_scalar``/``h_scalar``). The vector env, the batched
    #: estimators and the particle filter use them on contiguous columns instead of
    #: ``(N, 2)`` arrays (about 2x fewer memory passes).
    f_columns: Any = None
    h_columns: Any = None

    #: Optional *linear-feature form* of Heun's method (the particle filter's default
    #: propagation) for 2-state, 1-input companion models: ``heun_features(yx, x1, u0, h, out)``
    #: writes ``heun_n_features`` feature rows into ``out`` ``(..., heun_n_features, N)`` from
    #: ``yx = [y0, x0]`` ``(..., 2, N)`` (Heun's predictor ``y0 = x0 + h x1`` stacked on ``x0``, so
    #: one call can treat both) and ``x1`` ``(..., N)``; ``u0`` a float, or ``(E,)`` for ``E``
    #: copies (``(E, 2, N)`` blocks), with the same floating-point operations per entry. And
    #: ``heun_matrix(h) -> (A0, A1)``, each ``(2, 3 + heun_n_features)``, such
    #: that one Heun step of ``h`` seconds is ``[x0', x1'] = (A0 + u A1) [x0, x1, features, 1]``,
    #: exactly in real arithmetic. The particle filter then moves all particles, with their
    #: process noise, in one matrix product.
    heun_features: Any = None
    heun_matrix: Any = None
    heun_n_features: int = 0

    @staticmethod
    def _rk4_scalar(f2: Any, x0: Any, x1: Any, u0: Any, h: float, k: int) -> tuple[Any, Any]:
        """RK4 of a 2-state drift ``f2(x0, x1, u0)``; plain floats, or arrays with a column twin.

        The operation order is that of :meth:`flow`, so floats and arrays give the same bits.
        """
        h2, h6 = 0.5 * h, h / 6.0
        for _ in range(k):
            a0, a1 = f2(x0, x1, u0)
            b0, b1 = f2(x0 + h2 * a0, x1 + h2 * a1, u0)
            c0, c1 = f2(x0 + h2 * b0, x1 + h2 * b1, u0)
            d0, d1 = f2(x0 + h * c0, x1 + h * c1, u0)
            x0 = x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            x1 = x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        return x0, x1

    @staticmethod
    def _rk4_columns(f2: Any, x0: np.ndarray, x1: np.ndarray, u0: Any, h: float, k: int) -> tuple[Any, Any]:
        """:meth:`_rk4_scalar` on columns (arrays, e.g. ``(N,)``) with a column twin ``f2 = f_columns``.

        The same operations in the same order, so each entry equals the plain-float
        result bit for bit; the constants are 0-d arrays (numpy converts a Python
        float operand on every call, which costs a third of a small array operation).
        """
        hh, h2, h6 = np.array(h), np.array(0.5 * h), np.array(h / 6.0)
        two = _TWO
        for _ in range(k):
            a0, a1 = f2(x0, x1, u0)
            b0, b1 = f2(x0 + h2 * a0, x1 + h2 * a1, u0)
            c0, c1 = f2(x0 + h2 * b0, x1 + h2 * b1, u0)
            d0, d1 = f2(x0 + hh * c0, x1 + hh * c1, u0)
            x0 = x0 + h6 * (a0 + two * b0 + two * c0 + d0)
            x1 = x1 + h6 * (a1 + two * b1 + two * c1 + d1)
        return x0, x1

    def sdc_residual(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``A(x)(x - x*) + B(x) u - f(x, u)``: zero for a valid factorisation."""
        e = self.error(x)
        u = np.asarray(u, dtype=np.float64)
        lhs = np.einsum("...ij,...j->...i", self.A(x), e) + np.einsum(
            "...ij,...j->...i", self.B(x), np.broadcast_to(u, e.shape[:-1] + (self.n_action,))
        )
        return lhs - self.f(x, u)

    def in_safe_region(self, x: np.ndarray) -> np.ndarray:
        """Boolean ``(...)``: the state lies inside ``[state_low, state_high]``."""
        x = np.asarray(x)
        return np.all((x >= self.state_low) & (x <= self.state_high), axis=-1)

    def params(self) -> dict[str, Any]:
        """The model's parameters as plain Python values (for logs and JSON)."""
        out: dict[str, Any] = {}
        for key, val in vars(self).items():
            if key.startswith("_"):
                continue
            out[key] = val.tolist() if isinstance(val, np.ndarray) else val
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dt={self.dt}, n_state={self.n_state})"


def _defining_class(cls: type, name: str) -> type | None:
    for klass in cls.__mro__:
        if name in vars(klass):
            return klass
    return None


def scalar_twin(model: SDCModel, twin: str, *array_methods: str) -> Any:
    """The model's fast twin ``twin`` (e.g. ``"h_scalar"``) when it can be trusted, else ``None``.

    A twin is trusted when the class that defines it is the class, or a subclass
    of every class, that defines the array methods it mirrors: a user's
    subclass of :class:`~sdre_gym.models.PendulumModel` that overrides ``h``
    but not ``h_scalar`` gets ``None`` (and the callers take the array path),
    never a stale twin. The base-class defaults of the companion twins (which go
    through the array methods) are always trusted.

    :param model: the model.
    :param twin: attribute name of the fast twin.
    :param array_methods: names of the methods the twin must agree with.
    :returns: the bound twin, or ``None``.
    """
    fn = getattr(model, twin, None)
    if fn is None:
        return None
    cls = type(model)
    owner = _defining_class(cls, twin)
    if owner is None or owner is SDCModel:
        return fn
    for name in array_methods:
        defined = _defining_class(cls, name)
        if defined is not None and not issubclass(owner, defined):
            return None
    return fn


def companion_constants(model: SDCModel) -> dict[str, np.float64]:
    """:meth:`SDCModel.companion_constants` of ``model`` where it can be trusted, as numpy scalars.

    Trusted as :func:`scalar_twin` trusts a twin: a subclass that overrides ``A``,
    ``B``, ``C``, ``companion_coeffs`` or ``companion_output`` but not
    ``companion_constants`` gets ``{}``. Numpy scalars (not floats) so that the
    array code that takes them can call ``.min()`` on any coefficient.
    """
    fn = scalar_twin(model, "companion_constants", "A", "B", "C", "companion_coeffs", "companion_output")
    if fn is None:
        return {}
    out = {k: np.float64(v) for k, v in fn().items()}
    unknown = set(out) - {"a", "c", "b", "g"}
    if unknown:
        raise ValueError(f"{type(model).__name__}.companion_constants: unknown keys {sorted(unknown)}; "
                         "allowed: 'a', 'c', 'b', 'g'")
    return out


def companion_functions(model: SDCModel) -> tuple[Any, Any, Any, Any]:
    """The companion-form coefficient functions of ``model`` that agree with its ``A``, ``B``, ``C``.

    :returns: ``(coeffs, coeffs_scalar, output, output_scalar)``:
        ``coeffs(x (..., 2)) -> (a, c, b)`` arrays ``(...)``,
        ``coeffs_scalar(x0, x1) -> (a, c, b)`` floats, ``output(x) -> g (...)`` and
        ``output_scalar(x0, x1) -> g`` with ``A = [[0, 1], [a, c]]``, ``B = [0, b]'``,
        ``C = [g, 0]``. The model's own (fast) versions where :func:`scalar_twin`
        trusts them, else generic ones that read ``A``, ``B``, ``C``.
    """
    coeffs = scalar_twin(model, "companion_coeffs", "A", "B")
    if coeffs is None:
        def coeffs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return SDCModel.companion_coeffs(model, x)
    coeffs_scalar = scalar_twin(model, "companion_coeffs_scalar", "A", "B", "companion_coeffs")
    if coeffs_scalar is None:
        def coeffs_scalar(x0: float, x1: float) -> tuple[float, float, float]:
            a, c, b = coeffs(np.array([x0, x1]))
            return float(a), float(c), float(b)
    output = scalar_twin(model, "companion_output", "C")
    if output is None:
        def output(x: np.ndarray) -> np.ndarray:
            return SDCModel.companion_output(model, x)
    output_scalar = scalar_twin(model, "companion_output_scalar", "C", "companion_output")
    if output_scalar is None:
        def output_scalar(x0: float, x1: float) -> float:
            return float(output(np.array([x0, x1])))
    return coeffs, coeffs_scalar, output, output_scalar


def batch_companion_functions(model: SDCModel) -> tuple[Any, Any]:
    """:func:`companion_functions`' ``coeffs`` and ``output`` for the batched fast paths.

    The same values, but each coefficient that :func:`companion_constants` vouches
    for comes back as a numpy scalar instead of a constant array, so the array
    code that takes it does fewer array operations.

    :returns: ``(coeffs(x (..., 2)) -> (a, c, b), output(x) -> g)``.
    """
    coeffs, _, output, _ = companion_functions(model)
    k = companion_constants(model)
    if k.keys() & {"a", "c", "b"}:
        array_coeffs = coeffs

        def coeffs(x: np.ndarray) -> tuple[Any, Any, Any]:
            a, c, b = array_coeffs(x)
            return k.get("a", a), k.get("c", c), k.get("b", b)

    if "g" in k:
        g = k["g"]

        def output(x: np.ndarray) -> np.float64:
            return g

    return coeffs, output
