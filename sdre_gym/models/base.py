"""The model interface: a controlled stochastic system in state-dependent-coefficient form.

A model is the single source of truth that the simulator integrates, that every estimator filters with and
that the SDRE agent controls with; its convention (the RK4 flow ``Phi_dt`` with noise ``dt w_k`` on the
derivative, the SDC form about the target ``x*``) is in docs/design.md, 'Model convention'.

Every method accepts one state ``(n,)`` or a batch with any leading axes ``(..., n)`` and returns arrays with
the same leading axes (the shapes are in each method's docstring); actions ``u (..., m)`` broadcast against them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sdre_gym.kernels import ModelRows, model_params, njit, rows_kernels
from sdre_gym.validation import as_finite_array, check_covariance, check_int, check_positive

__all__ = ["MAX_SUBSTEPS", "SDCModel", "wrap_angles"]

#: the most RK4 sub-steps per sample interval a model accepts (a larger count would stall every step)
MAX_SUBSTEPS = 1_000_000


class SDCModel:
    """Abstract base of every sdre-gym model.

    :param dt: sample time in seconds, in ``(0, inf)``.
    :param process_cov: ``Sigma_w``, covariance of the per-step noise on the derivative, ``(n, n)`` symmetric
        positive semi-definite, in (state units / s)^2 (here and below a scalar or a vector means a diagonal matrix).
    :param meas_cov: ``Sigma_v``, measurement-noise covariance ``(p, p)``, symmetric positive definite.
    :param Q: state cost weight ``(n, n)``, symmetric PSD.
    :param R: action cost weight ``(m, m)``, symmetric PD.
    :param x_target: target (equilibrium) state ``(n,)``.
    :param state_low: lower corner ``(n,)`` of the safe region (may be infinite).
    :param state_high: upper corner ``(n,)`` of the safe region (may be infinite).
    :param action_low: lower corner ``(m,)`` of the action box (finite).
    :param action_high: upper corner ``(m,)`` of the action box (finite).
    :param substeps: RK4 sub-steps per sample interval, an integer in ``[1, MAX_SUBSTEPS]``.
    :raises ValueError: naming the parameter that is out of its range.
    """

    n_state: int = 0
    n_action: int = 0
    n_obs: int = 0
    state_names: tuple[str, ...] = ()
    action_names: tuple[str, ...] = ()

    def __init__(self, *, dt: float, process_cov: Any, meas_cov: Any, Q: Any, R: Any, x_target: Any,
                 state_low: Any, state_high: Any, action_low: Any, action_high: Any, substeps: int = 1) -> None:
        n, m, p = self.n_state, self.n_action, self.n_obs
        self.dt = check_positive(dt, "dt")
        self.substeps = check_int(substeps, "substeps", 1, MAX_SUBSTEPS)
        self.process_cov = check_covariance(process_cov, "process_cov", n)
        self.meas_cov = check_covariance(meas_cov, "meas_cov", p, definite=True)
        self.Q = check_covariance(Q, "Q", n)
        self.R = check_covariance(R, "R", m, definite=True)
        self.x_target = as_finite_array(x_target, "x_target", (n,))
        self.state_low = self._bound(state_low, "state_low", n)
        self.state_high = self._bound(state_high, "state_high", n)
        _check_box("state", self.state_low, self.state_high, "where both are finite (a wider box cannot be sampled)")
        self.action_low = as_finite_array(np.broadcast_to(action_low, (m,)), "action_low", (m,))
        self.action_high = as_finite_array(np.broadcast_to(action_high, (m,)), "action_high", (m,))
        _check_box("action", self.action_low, self.action_high,
                   f"in every component (an action box wider than {float(np.finfo(np.float64).max):.3g} "
                   "cannot be sampled)")
        if np.any((self.x_target < self.state_low) | (self.x_target > self.state_high)):
            raise ValueError("x_target must lie inside [state_low, state_high]")
        self.u_target = np.zeros(m)

    @staticmethod
    def _bound(value: Any, name: str, n: int) -> np.ndarray:
        arr = np.array(np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)))
        if np.any(np.isnan(arr)):
            raise ValueError(f"{name} must not contain NaN, got {arr!r}")
        return arr

    # ------------------------------------------------------------------ dynamics
    #: the row functions ``(f, h, sdc, jac)``, numba-compiled (:mod:`sdre_gym.kernels`), with
    #: :meth:`_row_params` their parameter vector: a model that sets them gets every numpy method
    #: below from them and compiled kernels in every algorithm; any other model overrides the numpy methods.
    _jit_rows: tuple[Any, Any, Any, Any] | None = None
    #: with :attr:`_jit_rows`: ``A = [[0, 1], [a, c]]``, ``B = [0, b]'``, ``C = [g, 0]`` everywhere
    _companion: bool = False

    def _row_params(self) -> tuple[float, ...]:
        """The parameter vector of :attr:`_jit_rows` (models that set them override this)."""
        return ()

    def rows(self) -> ModelRows:
        """The model's row functions (:class:`~sdre_gym.kernels.ModelRows`), built once per model:
        its compiled rows with their parameters, or else plain Python rows that call its numpy
        methods one state at a time."""
        if self.__dict__.get("_rows") is None:
            compiled = self._jit_rows is not None and not _overrides_numpy_methods(type(self))
            self.__dict__["_rows"] = self._compiled_rows() if compiled else _python_rows(self)
        return self.__dict__["_rows"]

    def _compiled_rows(self) -> ModelRows:
        """The compiled rows of :attr:`_jit_rows` with this model's parameters (what the numpy methods run)."""
        if self.__dict__.get("_jit_rows_obj") is None:
            self.__dict__["_jit_rows_obj"] = ModelRows(
                *self._jit_rows, model_params(*self._row_params()), jit=True, companion=self._companion,
                key=type(self), dims=(self.n_state, self.n_action, self.n_obs))
        return self.__dict__["_jit_rows_obj"]

    def _batch(self, x: Any, u: Any | None = None) -> tuple[tuple[int, ...], np.ndarray, np.ndarray | None]:
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1:] != (self.n_state,):
            raise ValueError(f"x must have shape (..., {self.n_state}), got {x.shape}")
        if u is None:
            return x.shape[:-1], np.ascontiguousarray(x.reshape(-1, self.n_state)), None
        u = np.asarray(u, dtype=np.float64)
        if u.shape[-1:] != (self.n_action,):
            raise ValueError(f"u must have shape (..., {self.n_action}), got {u.shape}")
        lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        X = np.ascontiguousarray(np.broadcast_to(x, lead + (self.n_state,)).reshape(-1, self.n_state))
        U = np.ascontiguousarray(np.broadcast_to(u, lead + (self.n_action,)).reshape(-1, self.n_action))
        return lead, X, U

    def _run(self, j: int, x: Any, u: Any | None, shapes: tuple[tuple[int, ...], ...], *args: Any,
             rows: ModelRows | None = None) -> tuple[np.ndarray, ...]:
        """Batch evaluator ``j`` (:func:`~sdre_gym.kernels.rows_kernels`) of ``rows`` (default: the compiled rows)
        into zeroed rows of ``shapes`` (after the parameters, ``args``), returned with the inputs' leading axes."""
        lead, X, U = self._batch(x, u)
        outs = [np.zeros((X.shape[0],) + shape) for shape in shapes]
        if rows is None:
            if self._jit_rows is None:
                raise NotImplementedError(f"{type(self).__name__} must implement f, h, A, B, C and the Jacobians")
            rows = self._compiled_rows()
        inputs = (X,) if U is None else (X, U)
        rows_kernels(rows)[j](*inputs, rows.params.reshape(1, -1), *args, *outs)
        return tuple(out.reshape(lead + out.shape[1:]) for out in outs)

    def _matrices(self, j: int, x: Any, u: Any | None = None) -> tuple[np.ndarray, ...]:
        """``(A, B, C)`` (``j = 2``) or ``(jac_x, jac_u, jac_h)`` (``j = 3``) at ``x`` (and ``u``)."""
        n, m, p = self.n_state, self.n_action, self.n_obs
        return self._run(j, x, u, ((n, n), (n, m), (p, n)))

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Drift ``dx/dt = f(x, u)``; ``x (..., n)``, ``u (..., m)`` -> ``(..., n)``."""
        return self._run(0, x, u, ((self.n_state,),))[0]

    def h(self, x: np.ndarray) -> np.ndarray:
        """Noise-free measurement ``y = h(x)``; ``(..., n)`` -> ``(..., p)``."""
        return self._run(1, x, None, ((self.n_obs,),))[0]

    def A(self, x: np.ndarray) -> np.ndarray:
        """SDC state matrix at ``x``: ``f(x, u) = A(x)(x - x*) + B(x) u``; ``(..., n, n)``."""
        return self._matrices(2, x)[0]

    def B(self, x: np.ndarray) -> np.ndarray:
        """SDC input matrix at ``x``; ``(..., n, m)``."""
        return self._matrices(2, x)[1]

    def C(self, x: np.ndarray) -> np.ndarray:
        """SDC output matrix: ``h(x) = h(x*) + C(x)(x - x*)``; ``(..., p, n)``."""
        return self._matrices(2, x)[2]

    def jac_x(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Jacobian ``df/dx`` at ``(x, u)``; ``(..., n, n)``."""
        return self._matrices(3, x, u)[0]

    def jac_u(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Jacobian ``df/du`` at ``(x, u)``; ``(..., n, m)``."""
        return self._matrices(3, x, u)[1]

    def jac_h(self, x: np.ndarray) -> np.ndarray:
        """Jacobian ``dh/dx`` at ``x``; ``(..., p, n)``."""
        return self._matrices(3, x, np.zeros(self.n_action))[2]

    def __getstate__(self) -> dict[str, Any]:
        # the rows are rebuilt on demand (Python rows close over the model)
        return {key: val for key, val in self.__dict__.items() if key not in ("_rows", "_jit_rows_obj")}

    # ------------------------------------------------------------ residuals and means
    #: indices of state components that are angles (wrapped to (-pi, pi] in residuals, averaged
    #: on the circle); set with ``angle_states=`` on user models
    angle_states: tuple[int, ...] = ()
    #: indices of measured components that are angles (wrapped in innovations)
    angle_outputs: tuple[int, ...] = ()
    #: model time convention: ``"continuous"`` (an ODE integrated by RK4) or ``"discrete"`` (a map)
    time_model: str = "continuous"

    def _set_angles(self, angle_states: Any, angle_outputs: Any) -> None:
        """Validate and store the ``angle_states`` / ``angle_outputs`` shortcuts."""
        for name, value, size in (("angle_states", angle_states, self.n_state),
                                  ("angle_outputs", angle_outputs, self.n_obs)):
            items = list(np.ravel(np.asarray(value, dtype=object))) if value is not None else [None]
            try:
                idx = tuple(check_int(i, name, 0, size - 1) for i in items)
            except ValueError:
                idx = ()
            if len(idx) != len(items) or len(set(idx)) != len(idx):
                raise ValueError(f"{name} must be distinct integer indices in [0, {size}), got {value!r}")
            setattr(self, name, idx)

    def residual_y(self, y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
        """Measurement residual ``y - y_hat`` (``(..., p)``), angle outputs wrapped to ``(-pi, pi]``."""
        return wrap_angles(np.asarray(y, dtype=np.float64) - np.asarray(y_hat, dtype=np.float64), self.angle_outputs)

    def residual_x(self, x: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
        """State residual ``x - x_ref`` (``(..., n)``), angle states wrapped to ``(-pi, pi]``."""
        return wrap_angles(np.asarray(x, dtype=np.float64) - np.asarray(x_ref, dtype=np.float64), self.angle_states)

    def mean_x(self, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Weighted mean of states ``points (K, n)`` with ``weights (K,)`` (summing to 1): the plain
        mean, and for angle states the circular mean ``atan2(sum w sin, sum w cos)``."""
        points = np.asarray(points, dtype=np.float64)
        weights = np.asarray(weights, dtype=np.float64)
        out = weights @ points
        for i in self.angle_states:
            out[i] = np.arctan2(weights @ np.sin(points[:, i]), weights @ np.cos(points[:, i]))
        return out

    # ------------------------------------------------------------ derived tools
    def error(self, x: np.ndarray) -> np.ndarray:
        """State error ``x - x*`` (``(..., n)``), angle states wrapped (:meth:`residual_x`)."""
        return self.residual_x(x, self.x_target)

    def flow(self, x: np.ndarray, u: np.ndarray, dt: float | None = None, substeps: int | None = None) -> np.ndarray:
        """Noise-free RK4 flow ``Phi_dt(x, u)`` of states ``x (..., n)`` under actions ``u (..., m)`` held over
        the interval: the one RK4 of the library (:func:`sdre_gym.kernels.flow_kernel`), as the simulator and
        the filters run it.

        :param dt: interval in seconds (default: the model's ``dt``).
        :param substeps: RK4 sub-steps in ``[1, MAX_SUBSTEPS]`` (default: the model's ``substeps``).
        :returns: state after ``dt``, ``(..., n)``.
        """
        dt = self.dt if dt is None else check_positive(dt, "dt")
        k = self.substeps if substeps is None else check_int(substeps, "substeps", 1, MAX_SUBSTEPS)
        return self._run(4, x, u, ((self.n_state,),), dt / k, k, rows=self.rows())[0]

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
        return {key: val.tolist() if isinstance(val, np.ndarray) else val
                for key, val in vars(self).items() if not key.startswith("_")}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dt={self.dt}, n_state={self.n_state})"


def _check_box(kind: str, low: np.ndarray, high: np.ndarray, why: str) -> None:
    """``low < high`` in every component, and a finite width where both are finite (to be sampled)."""
    if np.any(low >= high):
        raise ValueError(f"{kind}_low must be below {kind}_high in every component")
    with np.errstate(over="ignore"):
        width = high - low
    if not np.all(np.isfinite(width)[np.isfinite(low) & np.isfinite(high)]):
        raise ValueError(f"{kind}_high - {kind}_low must be finite {why}, "
                         f"got {kind}_low={low.tolist()}, {kind}_high={high.tolist()}")


_NUMPY_METHODS = ("f", "h", "A", "B", "C", "jac_x", "jac_u", "jac_h")


def _overrides_numpy_methods(cls: type) -> bool:
    """A subclass below the class that set ``_jit_rows`` redefines a numpy method: its compiled rows
    would be stale, so the model runs on Python rows that call the redefined methods."""
    for klass in cls.__mro__:
        if "_jit_rows" in vars(klass):
            return False
        if any(name in vars(klass) for name in _NUMPY_METHODS):
            return True
    return False


def wrap_angles(r: np.ndarray, indices: tuple[int, ...]) -> np.ndarray:
    """``r`` with the components ``indices`` (last axis) wrapped to ``(-pi, pi]``."""
    if not indices:
        return r
    r = np.array(r, dtype=np.float64)
    idx = list(indices)
    w = np.mod(r[..., idx] + np.pi, 2.0 * np.pi) - np.pi
    r[..., idx] = np.where(w == -np.pi, np.pi, w)
    return r


def _python_rows(model: SDCModel) -> ModelRows:
    """Row functions that call ``model``'s numpy methods one state at a time (no compilation)."""

    def calls(name: str) -> Callable[..., None]:
        """The row ``(*inputs, p, out)`` that writes ``model.<name>(*inputs)`` into ``out``."""

        def row(*args: np.ndarray) -> None:
            args[-1][:] = getattr(model, name)(*args[:-2])

        return row

    def sdc(x: np.ndarray, p: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
        A[:], B[:], C[:] = model.A(x), model.B(x), model.C(x)

    def jac(x: np.ndarray, u: np.ndarray, p: np.ndarray, Fx: np.ndarray, Fu: np.ndarray, H: np.ndarray) -> None:
        Fx[:], Fu[:], H[:] = model.jac_x(x, u), model.jac_u(x, u), model.jac_h(x)

    extra: dict[str, Any] = {}
    if model.time_model == "discrete":  # jac gives dF/dx and dF/du: a discrete model's f is F - x*, same Jacobians
        extra["step"] = calls("flow")
    if model.angle_outputs:
        extra["res_y"] = calls("residual_y")
    if model.angle_states:
        extra.update(res_x=calls("residual_x"), mean_x=calls("mean_x"))
    return ModelRows(calls("f"), calls("h"), sdc, jac, np.zeros(0), jit=False, companion=False,
                     dims=(model.n_state, model.n_action, model.n_obs), **extra)


# ------------------------------------------------------------ the paper's two-state models
@njit
def measure_first(x, p, out):  # pragma: no cover - compiled
    """The measurement row ``y = x[0]`` of both paper models."""
    out[0] = x[0]


@njit
def set_companion(A, B, C, a, c, b):  # pragma: no cover - compiled
    """``A = [[0, 1], [a, c]]``, ``B = [0, b]'``, ``C = [1, 0]``: a paper model's SDC matrices or Jacobians."""
    A[0, 0] = 0.0
    A[0, 1] = 1.0
    A[1, 0] = a
    A[1, 1] = c
    B[0, 0] = 0.0
    B[1, 0] = b
    C[0, 0] = 1.0
    C[0, 1] = 0.0


class CompanionModel(SDCModel):
    """Base of the paper's models: states ``(q, q')``, one action, ``q`` measured (:func:`measure_first`),
    compiled rows whose SDC matrices and Jacobians are in companion form (:func:`set_companion`)."""

    n_state = 2
    n_action = 1
    n_obs = 1
    _companion = True
