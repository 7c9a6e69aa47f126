"""How the one implementation of each algorithm runs: compiled kernels that loop over a batch.

Every algorithm (the simulator's step, each filter's update, the SDRE gain) is written once, as a plain
Python function over a leading batch axis ``(N, ...)`` that calls a model's *row functions* on one state
at a time; one env is a batch of one. It is compiled by numba's ``@njit`` where the rows are
(:class:`ModelRows` with ``jit=True``: both paper systems), once per process and model class, and runs as
ordinary Python on the rows of any other model (docs/design.md, "How the code runs").

The row-function protocol (``x (n,)``, ``u (m,)``, ``p (k,)`` the model's parameter vector; results are
written into the trailing ``out`` arrays)::

    f(x, u, p, dx)               drift dx/dt = f(x, u), (n,)
    h(x, p, y)                   measurement y = h(x), (p,)
    sdc(x, p, A, B, C)           SDC matrices A(x) (n, n), B(x) (n, m), C(x) (p, n) about the target
    jac(x, u, p, Fx, Fu, H)      Jacobians df/dx (n, n), df/du (n, m), dh/dx (p, n)

and, optional (``None``: the defaults below)::

    step(x, u, p, out)           a discrete-time model's map x' = F(x, u) (default: the RK4 flow of f)
    res_y(y, y_hat, p, out)      measurement residual (default y - y_hat; angles wrapped on user models)
    res_x(x, x_ref, p, out)      state residual (default x - x_ref)
    mean_x(points, w, p, out)    weighted mean of states points (K, n), weights (K,) (default w @ points)

Kernels are built by memoised factories (:func:`kernel_factory`). This module imports nothing from the
rest of the project.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np

__all__ = ["ModelRows", "jit_if", "quiet_if_python", "kernel_factory", "flow_kernel", "rows_kernels", "njit",
           "all_finite", "chol_psd", "chol_shifted", "PIVOT_RTOL", "chol_solve_rows", "matmul", "model_params",
           "residual_rows"]

#: a Cholesky pivot at or below this fraction of its diagonal entry counts as lost definiteness
PIVOT_RTOL = 1e-14
#: numba's ``@njit`` with the project's settings (no fastmath: results are bit-reproducible)
njit = functools.partial(numba.njit, cache=False, fastmath=False, nogil=True)


def jit_if(fn: Callable[..., Any], jit: bool, *, inline: bool = False) -> Callable[..., Any]:
    """``njit(fn)`` when ``jit`` is true, else ``fn`` itself (the same code, run as Python).

    :param inline: compiled, ``fn`` is inlined into every compiled caller (for the small building blocks
        of a kernel: no call overhead, and the caller's constant sizes reach its loops).
    """
    if not jit:
        return fn
    return njit(fn, inline="always") if inline else njit(fn)


def quiet_if_python(fn: Callable[..., Any], jit: bool) -> Callable[..., Any]:
    """A kernel as :func:`jit_if` builds it; run as Python, numpy's floating-point warnings are off (kernels
    detect overflow and NaN themselves, and the compiled code does not warn either)."""
    if jit:
        return njit(fn)

    @functools.wraps(fn)
    def quiet(*args: Any) -> Any:
        with np.errstate(all="ignore"):
            return fn(*args)

    return quiet


@dataclass(frozen=True, eq=False)
class ModelRows:
    """A model's row functions (the protocol in the module docstring) and how to run them.

    ``f``, ``h``, ``sdc``, ``jac`` are the four row functions; ``step``, ``res_y``, ``res_x``, ``mean_x`` the
    optional ones (``None``: the defaults there; read the last three through :func:`residual_rows`). With
    ``step`` the model is a discrete-time map, which ``flow_kernel`` applies once, whatever the step length.

    :param params: the parameter vector ``p`` ``(k,)`` handed to every row function.
    :param jit: the row functions are numba-compiled; kernels built on them are compiled too.
    :param companion: for every state, ``A = [[0, 1], [a, c]]``, ``B = [0, b]'`` and ``C = [g, 0]``
        (single input and output, two states): the Riccati equations of SDRE control and of the SDRE-KF
        then have a closed form (:func:`sdre_gym.riccati.companion_care`).
    :param key: identifies the row functions for memoising kernels (same key, same functions);
        ``params`` is not part of it, so models that differ only in their parameters share kernels.
    :param dims: ``(n, m, p)``, the state, action and measurement sizes (``None``: not declared).
        Kernels may close over them, so compiled loops have constant bounds.
    """

    f: Callable[..., Any]
    h: Callable[..., Any]
    sdc: Callable[..., Any]
    jac: Callable[..., Any]
    params: np.ndarray
    jit: bool = False
    companion: bool = False
    key: Any = field(default=None)
    dims: tuple[int, int, int] | None = None
    step: Callable[..., Any] | None = None
    res_y: Callable[..., Any] | None = None
    res_x: Callable[..., Any] | None = None
    mean_x: Callable[..., Any] | None = None

    @property
    def discrete(self) -> bool:
        """The model is a discrete-time map (:attr:`step` is set)."""
        return self.step is not None

    def kernel_key(self) -> Any:
        """The memoisation key of kernels built on these rows."""
        base = self.key if self.key is not None else (self.f, self.h, self.sdc, self.jac, self.jit)
        return (base, self.dims)


_FACTORY_CACHE: dict[tuple[str, Any, tuple[Any, ...]], Any] = {}


def kernel_factory(build: Callable[..., Any]) -> Callable[..., Any]:
    """Memoise a kernel factory ``build(rows, *options)`` on the rows' key and the options.

    The factory receives the :class:`ModelRows` of the first model it is built for; its kernel must take
    the parameter vector as an argument (never close over ``rows.params``).
    """

    @functools.wraps(build)
    def get(rows: ModelRows, *options: Any) -> Any:
        if not rows.jit:  # Python rows close over one model: nothing to share, nothing to compile
            return build(rows, *options)
        key = (build.__qualname__, rows.kernel_key(), options)
        if key not in _FACTORY_CACHE:
            _FACTORY_CACHE[key] = build(rows, *options)
        return _FACTORY_CACHE[key]

    return get


# ------------------------------------------------------------------------------ the flow
@njit(inline="always")
def _stage_tangent(J: np.ndarray, Dprev: np.ndarray, c: float, out: np.ndarray) -> None:  # pragma: no cover
    """``out = J (I + c Dprev)``: the tangent of an RK4 stage."""
    n = J.shape[0]
    for a in range(n):
        for b in range(n):
            s = J[a, b]
            for q in range(n):
                s += c * (J[a, q] * Dprev[q, b])
            out[a, b] = s


@kernel_factory
def flow_kernel(rows: ModelRows, tangent: bool = False) -> Callable[..., None]:
    """The RK4 flow of one state under zero-order hold, ``k`` steps of ``h`` seconds, and with ``tangent``
    its exact Jacobian: the one RK4 of the library.

    ``flow(x (n,), u (m,), p, h, k, out (n,), work (5, n))``: ``out`` (may be ``x`` itself) receives
    ``Phi(x, u)``; ``work`` is scratch space. With ``tangent``,
    ``flowjac(x, u, p, h, k, out, F (n, n), work, D (6, n, n), Fu (n, m), H (p, n))`` also writes
    ``F = d Phi / dx``, each RK4 stage differentiated with the model's ``jac`` row (docs/design.md, "How the
    code runs"; ``D``, ``Fu``, ``H`` scratch); ``out`` is the same value either way. For a discrete-time
    model (``rows.step``) the flow is its map, applied once (``h``, ``k`` ignored), and ``F = dF/dx`` its ``jac``.
    """
    f, jac, step = rows.f, rows.jac, rows.step
    n_const = rows.dims[0] if rows.dims is not None else 0

    def flow_map(x, u, p, h, k, out, F, work, D, Fu, H):  # pragma: no cover - run as is
        if tangent:
            jac(x, u, p, F, Fu, H)  # dF/dx at x, before out (possibly x itself) is written
        step(x, u, p, work[4])
        for j in range(x.shape[0]):
            out[j] = work[4, j]

    def rk4(x, u, p, h, k, out, F, work, D, Fu, H):  # pragma: no cover - compiled or run as is
        n = n_const if n_const else x.shape[0]  # a constant where the rows declare it: loops unroll
        k1, k2, k3, k4, z = work[0], work[1], work[2], work[3], work[4]
        for j in range(n):
            out[j] = x[j]
        if tangent:
            D1, D2, D3, D4, J, T = D[0], D[1], D[2], D[3], D[4], D[5]
            for j in range(n):
                for c in range(n):
                    F[j, c] = 1.0 if j == c else 0.0
        h2 = 0.5 * h
        h6 = h / 6.0
        for _ in range(k):
            f(out, u, p, k1)
            if tangent:
                jac(out, u, p, D1, Fu, H)
            for s in range(1, 4):  # stage s + 1: k_s = f(x + hs k_{s-1}), D_s = J(x + hs k_{s-1}) (I + hs D_{s-1})
                hs = h if s == 3 else h2
                for j in range(n):
                    z[j] = out[j] + hs * work[s - 1, j]
                f(z, u, p, work[s])
                if tangent:
                    jac(z, u, p, J, Fu, H)
                    _stage_tangent(J, D[s - 1], hs, D[s])
            for j in range(n):
                out[j] = out[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
            if tangent:
                for a in range(n):  # J = I + h/6 (D1 + 2 D2 + 2 D3 + D4): this step's Jacobian
                    for c in range(n):
                        J[a, c] = (1.0 if a == c else 0.0) + h6 * (D1[a, c] + 2.0 * D2[a, c] + 2.0 * D3[a, c]
                                                                   + D4[a, c])
                matmul(J, F, T)
                for a in range(n):
                    for c in range(n):
                        F[a, c] = T[a, c]

    body = jit_if(rk4 if step is None else flow_map, rows.jit, inline=True)
    if tangent:
        return body

    def flow(x, u, p, h, k, out, work):  # pragma: no cover - compiled or run as is
        body(x, u, p, h, k, out, work, work, work, work, work)  # the tangent's arguments: unused

    return jit_if(flow, rows.jit, inline=True)


@kernel_factory
def rows_kernels(rows: ModelRows) -> tuple[Callable[..., None], ...]:
    """Batch evaluators of the row functions, for a model's numpy methods.

    Returns ``(f, h, sdc, jac, flow)``, each looping over a leading batch axis of broadcast inputs
    ``X (N, n)``, ``U (N, m)`` and parameters ``P (Np, k)`` with ``Np`` 1 or ``N``::

        f(X, U, P, out (N, n))    h(X, P, out (N, p))    sdc(X, P, A, B, C)
        jac(X, U, P, Fx, Fu, H)   flow(X, U, P, h, k, out (N, n))
    """
    f, hrow, sdc, jac = rows.f, rows.h, rows.sdc, rows.jac
    flow1 = flow_kernel(rows)

    def f_b(X, U, P, out):  # pragma: no cover
        for i in range(X.shape[0]):
            f(X[i], U[i], P[min(i, P.shape[0] - 1)], out[i])

    def h_b(X, P, out):  # pragma: no cover
        for i in range(X.shape[0]):
            hrow(X[i], P[min(i, P.shape[0] - 1)], out[i])

    def sdc_b(X, P, A, B, C):  # pragma: no cover
        for i in range(X.shape[0]):
            sdc(X[i], P[min(i, P.shape[0] - 1)], A[i], B[i], C[i])

    def jac_b(X, U, P, Fx, Fu, H):  # pragma: no cover
        for i in range(X.shape[0]):
            jac(X[i], U[i], P[min(i, P.shape[0] - 1)], Fx[i], Fu[i], H[i])

    def flow_b(X, U, P, h, k, out):  # pragma: no cover
        work = np.empty((5, X.shape[1]))
        for i in range(X.shape[0]):
            flow1(X[i], U[i], P[min(i, P.shape[0] - 1)], h, k, out[i], work)

    return tuple(jit_if(fn, rows.jit) for fn in (f_b, h_b, sdc_b, jac_b, flow_b))


# ------------------------------------------------------------------- residuals and means
def _sub(a, b, p, out):  # pragma: no cover - compiled
    for j in range(a.shape[0]):
        out[j] = a[j] - b[j]


def _wmean(points, w, p, out):  # pragma: no cover - compiled
    for j in range(points.shape[1]):
        s = 0.0
        for i in range(points.shape[0]):
            s += w[i] * points[i, j]
        out[j] = s


_sub_jit = njit(_sub, inline="always")
_wmean_jit = njit(_wmean, inline="always")


def residual_rows(rows: ModelRows) -> tuple[Callable[..., None], Callable[..., None], Callable[..., None]]:
    """``(res_y, res_x, mean_x)`` of ``rows``: the model's own, or the plain difference and mean (compiled
    where the rows are). Every filter forms its innovations, state residuals and weighted means so."""
    sub, wmean = (_sub_jit, _wmean_jit) if rows.jit else (_sub, _wmean)
    return (rows.res_y or sub, rows.res_x or sub, rows.mean_x or wmean)


# ----------------------------------------------------------------- model-independent helpers
@njit(inline="always")
def chol_solve_rows(L: np.ndarray, B: np.ndarray, K: np.ndarray) -> None:  # pragma: no cover - compiled
    """``K = B S^{-1}`` for ``S = L L'`` (``L (p, p)`` lower Cholesky factor, ``B, K (n, p)``): each row ``a``
    solves ``S K[a]' = B[a]'`` by forward, then backward substitution (a Kalman gain from a
    cross-covariance and a factored innovation covariance)."""
    n, p = B.shape[0], L.shape[0]
    for a in range(n):
        for i in range(p):
            s = B[a, i]
            for q in range(i):
                s -= L[i, q] * K[a, q]
            K[a, i] = s / L[i, i]
        for i in range(p - 1, -1, -1):
            s = K[a, i]
            for q in range(i + 1, p):
                s -= L[q, i] * K[a, q]
            K[a, i] = s / L[i, i]


@njit
def chol_shifted(M: np.ndarray, L: np.ndarray, shift: float) -> bool:  # pragma: no cover - compiled
    """Lower Cholesky factor of ``M + shift I`` (``M (n, n)`` symmetric) into ``L``; ``False`` at a pivot not
    above :data:`PIVOT_RTOL` times its diagonal entry (an exactly zero row gives a zero column)."""
    n = M.shape[0]
    for j in range(n):
        djj = M[j, j] + shift
        s = djj
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s > PIVOT_RTOL * abs(djj) and s > 0.0:
            d = math.sqrt(s)
        elif s == 0.0 and djj == 0.0:  # an exactly zero row: a direction known exactly
            d = 0.0
        else:
            return False
        for i in range(j + 1, n):
            t = M[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            if d == 0.0 and t != 0.0:
                return False
            L[i, j] = t / d if d != 0.0 else 0.0
        L[j, j] = d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit
def chol_psd(M: np.ndarray, L: np.ndarray) -> bool:  # pragma: no cover - compiled
    """Lower Cholesky factor of a symmetric PSD ``M (n, n)`` into ``L``; zero pivots allowed.

    A pivot below ``1e-14`` of the diagonal's scale counts as zero (a semi-definite direction); a clearly
    negative one returns ``False`` (``L`` then unspecified).
    """
    n = M.shape[0]
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(M[i, i]))
    tol = 1e-14 * scale
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s < -1e-10 * (scale + 1e-300) or not math.isfinite(s):
            return False
        d = math.sqrt(s) if s > tol else 0.0
        L[j, j] = d
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d if d > 0.0 else 0.0
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit
def all_finite(X: np.ndarray) -> bool:  # pragma: no cover - compiled
    """Every entry of the 2-D array ``X`` is finite."""
    for i in range(X.shape[0]):
        for j in range(X.shape[1]):
            if not math.isfinite(X[i, j]):
                return False
    return True


@njit(inline="always")
def matmul(A: np.ndarray, B: np.ndarray, out: np.ndarray, bt: bool = False) -> None:  # pragma: no cover
    """``out = A B`` (``A B'`` where ``bt``) for the small matrices of a kernel, in plain loops."""
    for a in range(out.shape[0]):
        for c in range(out.shape[1]):
            s = 0.0
            for b in range(A.shape[1]):
                s += A[a, b] * (B[c, b] if bt else B[b, c])
            out[a, c] = s


def model_params(*values: float) -> np.ndarray:
    """A read-only parameter vector ``(k,)`` from floats."""
    arr = np.array(values, dtype=np.float64)
    arr.flags.writeable = False
    return arr
