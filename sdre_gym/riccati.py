"""Continuous-time algebraic Riccati equations, LQR and Kalman gains, rank tests.

SDRE control solves, at every state,

    A'P + PA - P B R^{-1} B' P + Q = 0,      K = R^{-1} B' P,      u = -K (x - x*)

and the SDRE Kalman filter solves the dual equation with ``(A', C')``:

    A S + S A' - S C' R^{-1} C S + Q = 0,     L = S C' R^{-1}.

Both go through :func:`solve_care`, which picks the fastest method that is exact:

``"companion"``
    closed form for the single-input companion form ``A = [[0, 1], [a, c]]``,
    ``B = [0, b]'`` that both paper systems have (about a microsecond). The
    formulas are written so that the limit ``b -> 0`` is taken explicitly: it is
    the Lyapunov equation, finite when ``A`` is Hurwitz (Van der Pol at
    ``x1 = 0``), and :class:`RiccatiError` when ``A`` is not.
``"observer-companion"``
    the filter equation for companion ``A`` and ``C = [gamma, 0]``: a constant
    similarity transform turns it into the companion case.
``"hamiltonian"``
    for other small systems (n <= 6): stable invariant subspace of the
    Hamiltonian matrix, polished by two Newton-Kleinman steps.
``"scipy"``
    ``scipy.linalg.solve_continuous_are``, the general path.

Every solution is checked: a Riccati equation with no stabilising solution
raises :class:`RiccatiError` (a subclass of ``numpy.linalg.LinAlgError``),
never returns NaN.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_gym._validation import as_finite_array, check_covariance
from sdre_gym.kernels import njit

__all__ = [
    "RiccatiError",
    "solve_care",
    "solve_care_batch",
    "lqr_gain",
    "lqr_gain_batch",
    "kalman_gain",
    "kalman_gain_batch",
    "controllability_matrix",
    "observability_matrix",
    "is_controllable",
    "is_observable",
    "care_residual",
    "companion_care",
    "companion_care_scalar",
    "companion_care_batch",
    "companion_care_ranges",
    "companion_care_row",
    "observer_companion_care_row",
]

_EPS = np.finfo(np.float64).eps
_METHODS = ("auto", "companion", "observer-companion", "hamiltonian", "scipy")


class RiccatiError(np.linalg.LinAlgError):
    """The Riccati equation has no stabilising solution (the pair is not
    stabilisable/detectable, or a closed-loop pole would sit on the imaginary axis)."""


# ---------------------------------------------------------------------------------------------
# rank tests
def controllability_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``[B, AB, ..., A^{n-1} B]``, shape ``(n, n m)``."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    blocks = [B]
    for _ in range(A.shape[0] - 1):
        blocks.append(A @ blocks[-1])
    return np.concatenate(blocks, axis=-1)


def observability_matrix(A: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``[C; CA; ...; C A^{n-1}]``, shape ``(n p, n)``."""
    return controllability_matrix(np.swapaxes(A, -1, -2), np.swapaxes(C, -1, -2)).swapaxes(-1, -2)


def _scaled_rank(A: np.ndarray, B: np.ndarray, rtol: float) -> int:
    # Scale A and B by one common factor so that the test asks "is B small relative
    # to A?", not "is B small in absolute terms?". Vanishing singular values are
    # judged against rtol on the scaled controllability matrix.
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(B, 2), np.finfo(float).tiny)
    W = controllability_matrix(A / scale, B / scale)
    sv = np.linalg.svd(W, compute_uv=False)
    return int(np.sum(sv > rtol))


def is_controllable(A: np.ndarray, B: np.ndarray, rtol: float = 1e-9) -> bool:
    """Rank test of ``[B, AB, ..., A^{n-1}B]`` with a scaled tolerance.

    ``A`` and ``B`` are divided by ``max(||A||, ||B||)`` first; a singular value of
    the scaled controllability matrix counts when it exceeds ``rtol``.

    :param A: ``(n, n)``. :param B: ``(n, m)``. :param rtol: relative tolerance.
    """
    A = as_finite_array(A, "A")
    B = as_finite_array(B, "B")
    return _scaled_rank(A, B, rtol) == A.shape[0]


def is_observable(A: np.ndarray, C: np.ndarray, rtol: float = 1e-9) -> bool:
    """Rank test of the observability matrix (the dual of :func:`is_controllable`)."""
    A = as_finite_array(A, "A")
    C = as_finite_array(C, "C")
    return _scaled_rank(A.T, C.T, rtol) == A.shape[0]


# ---------------------------------------------------------------------------------------------
# closed form, single-input companion form (vectorised over leading axes)
def companion_care(
    a: Any, c: Any, s: Any, q11: Any, q12: Any, q22: Any, *, check: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form stabilising solution for ``A = [[0, 1], [a, c]]``, ``B R^{-1} B' = diag(0, s)``.

    With ``P = [[p1, p2], [p2, p3]]`` the equation splits into three scalar ones::

        s p2^2 - 2 a p2 - q11 = 0                      ->  p2 = (a + d) / s,   d = sqrt(a^2 + s q11)
        s p3^2 - 2 c p3 - (q22 + 2 p2) = 0             ->  p3 = (c + e) / s,   e = sqrt(c^2 + s (q22 + 2 p2))
        p1 = s p2 p3 - a p3 - c p2 - q12 = d p3 - c p2 - q12    (s p2 - a = d on either root form)

    and the closed loop is ``[[0, 1], [-d, -e]]``: stabilising exactly when ``d > 0`` and
    ``e > 0``. ``1/s`` is formed once and multiplied (cheaper than two divisions), and ``p1``
    is evaluated as ``d p3 - c p2 - q12``, free of the cancellation in ``s p2 p3 - a p3``.
    For ``a <= 0`` (``c <= 0``) the roots are evaluated as ``q11 / (d - a)``
    (``(q22 + 2 p2) / (e - c)``), which is exact as ``s -> 0``: the Lyapunov limit.

    All arguments broadcast (scalars or arrays of one shape ``(...)``).

    :param a, c: entries of the companion matrix.
    :param s: ``b^2 / r >= 0`` for ``B = [0, b]'``, ``R = r``.
    :param q11, q12, q22: entries of the symmetric weight ``Q``.
    :param check: raise :class:`RiccatiError` where no stabilising solution exists.
    :returns: ``(p1, p2, p3)`` arrays of the broadcast shape.
    """
    a, c, s, q11, q12, q22 = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (a, c, s, q11, q12, q22))
    )
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_s = 1.0 / s
        d = np.sqrt(a * a + s * q11)
        p2 = np.where(a > 0, (a + d) * inv_s, q11 / (d - a))
        p2 = np.where((a <= 0) & (d - a == 0), 0.0, p2)  # a = 0, s q11 = 0 (checked below)
        r2 = q22 + 2.0 * p2
        e = np.sqrt(c * c + s * r2)
        p3 = np.where(c > 0, (c + e) * inv_s, r2 / (e - c))
        p3 = np.where((c <= 0) & (e - c == 0), 0.0, p3)
        p1 = d * p3 - c * p2 - q12
    if check:
        tol = 1e-13 * (1.0 + np.abs(a) + np.abs(c))
        bad = ~((d > tol) & (e > tol) & np.isfinite(p1) & np.isfinite(p2) & np.isfinite(p3))
        if np.any(bad):
            idx = np.flatnonzero(bad.ravel())[0]
            raise RiccatiError(
                "no stabilising solution: the pair (A, B) is not stabilisable "
                f"(companion a={a.ravel()[idx]:.6g}, c={c.ravel()[idx]:.6g}, b^2/r={s.ravel()[idx]:.6g})"
            )
    return p1, p2, p3


def companion_care_scalar(
    a: float, c: float, s: float, q11: float, q12: float, q22: float
) -> tuple[float, float, float]:
    """Scalar twin of :func:`companion_care` in plain floats (no numpy overhead, ~1 us).

    :raises RiccatiError: when no stabilising solution exists.
    """
    return _companion_care_scalar(a, c, s, q11, q12, q22)[1:]


def _companion_care_scalar(
    a: float, c: float, s: float, q11: float, q12: float, q22: float
) -> tuple[float, float, float, float]:
    """:func:`companion_care_scalar` with ``d = sqrt(a^2 + s q11)`` in front: ``(d, p1, p2, p3)``."""
    d = math.sqrt(a * a + s * q11)
    e_tol = 1e-13 * (1.0 + abs(a) + abs(c))
    if d <= e_tol:
        raise RiccatiError(f"no stabilising solution: the pair is not stabilisable (a={a:.6g}, b^2/r={s:.6g})")
    if (a > 0.0 or c > 0.0) and s <= 0.0:
        raise RiccatiError(f"no stabilising solution: B = 0 with unstable A (a={a:.6g}, c={c:.6g})")
    inv_s = 1.0 / s if s > 0.0 else math.inf  # used only where s > 0
    p2 = (a + d) * inv_s if a > 0.0 else q11 / (d - a)
    r2 = q22 + 2.0 * p2
    e = math.sqrt(c * c + s * r2)
    if e <= e_tol:
        raise RiccatiError(f"no stabilising solution: the pair is not stabilisable (c={c:.6g}, b^2/r={s:.6g})")
    p3 = (c + e) * inv_s if c > 0.0 else r2 / (e - c)
    p1 = d * p3 - c * p2 - q12
    if not (math.isfinite(p1) and math.isfinite(p2) and math.isfinite(p3)):
        raise RiccatiError("no stabilising solution: the closed form overflowed")
    return d, p1, p2, p3


#: Entries within this of the companion pattern count as it (quadrature-built SDC matrices
#: give 0.9999999999999999 for the 1); the closed form then errs by about as much, relatively.
_COMPANION_TOL = 1e-14


def companion_care_batch(
    a: np.ndarray, c: np.ndarray, s: np.ndarray, q11: Any, q12: Any, q22: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`companion_care_scalar` elementwise over arrays, with a mask where the scalar would raise.

    The same floating-point operations in the same order as the scalar twin, so
    entry ``i`` equals ``companion_care_scalar(a[i], ...)`` bit for bit (the
    batched estimators and agents rely on it to match their single twins);
    where the scalar raises :class:`RiccatiError` the mask is ``False`` and the
    values are unspecified. A branch (``a > 0`` or not, ``c > 0`` or not) is
    evaluated for all entries only when the entries disagree, and the scalar's
    tolerance tests run entrywise only when a bound over the batch cannot
    settle them.

    :param a, c: companion entries, arrays of one shape ``(...)``.
    :param s: ``b^2 / r >= 0``, same shape. :param q11, q12, q22: weights (floats or arrays).
    :returns: ``(p1, p2, p3, ok)``; ``ok`` is a boolean array ``(...)``.
    """
    p1, p2, p3, ok, _ = _companion_care_batch(a, c, s, q11, q12, q22)
    return p1, p2, p3, (np.ones(np.shape(p2), dtype=bool) if ok is None else ok)


#: |entries| below it (and ``s`` above its inverse) keep every closed-form value finite:
#: p2 <= 2.5e60, p3 <= 7e75, |p1| <= 2e106 (see :func:`_companion_care_batch`)
_SAFE = 1e30


def _scalar(v: Any) -> float | None:
    """``v`` as a float when it is one number (Python or numpy scalar, 0-d array), else ``None``."""
    if isinstance(v, float | int | np.generic) or (isinstance(v, np.ndarray) and v.ndim == 0):
        return float(v)
    return None


def _value_range(v: Any) -> tuple[float, float]:
    """``(min, max)`` of an array, or ``(v, v)`` for one number (no reduction call)."""
    f = _scalar(v)
    if f is not None:
        return f, f
    return float(v.min()), float(v.max())


def _stable_root(x: Any, root: Any, num: Any, x_range: tuple[float, float], inv_s: Any) -> Any:
    """The stabilising root ``(x + root) / s = num / (root - x)`` of ``s p^2 - 2 x p - num = 0``
    (``root = sqrt(x^2 + s num)``), in the form free of cancellation for the sign of ``x``: both forms
    for every entry and a select only where ``x`` takes both signs in the batch, under an error-state
    guard (the discarded form may divide by 0)."""
    if x_range[0] > 0.0:
        return (x + root) * inv_s
    if not x_range[1] > 0.0:
        return num / (root - x)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return np.where(x > 0.0, (x + root) * inv_s, num / (root - x))


def _companion_roots(
    a: Any, c: Any, s: Any, inv_s: Any, q11: Any, q22: Any,
    a_range: tuple[float, float], c_range: tuple[float, float],
) -> tuple[Any, Any, Any, Any]:
    """``d, p2, e, p3`` of the closed form (see :func:`companion_care`), the scalar's operations entrywise."""
    d = np.sqrt(a * a + s * q11)
    p2 = _stable_root(a, d, q11, a_range, inv_s)
    r2 = q22 + 2.0 * p2
    e = np.sqrt(c * c + s * r2)
    return d, p2, e, _stable_root(c, e, r2, c_range, inv_s)


def _companion_care_batch(
    a: np.ndarray, c: Any, s: Any, q11: Any, q12: Any, q22: Any,
    a_range: tuple[float, float] | None = None, c_range: tuple[float, float] | None = None,
    need_p1: bool = True,
) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """:func:`companion_care_batch` with ``ok = None`` meaning "every entry is valid" (no mask
    built), and ``d = sqrt(a^2 + s q11)`` appended: ``(p1, p2, p3, ok, d)``.

    ``c``, ``s`` and the weights may be numbers (a state-independent coefficient):
    the same values as a constant array, with fewer array operations.

    **The proven path.** When ``s`` and the weights are numbers, the scalar's tests
    are settled from the ranges of ``a`` and ``c`` alone, without a pass over the
    batch: ``d >= sqrt(s q11)`` and ``e >= sqrt(s q22)`` (``p2 >= 0``; rounding is
    monotone), so ``sqrt(s q11), sqrt(s q22) > tol_max = 1e-13 (1 + max|a| + max|c|)``
    passes both tolerance tests for every entry; ``s > 0`` rules out ``B = 0``; and
    ``max|a|, max|c|, s, 1/s, q11, q22, |q12| <= 1e30`` bounds every value far below
    overflow (``p2 <= 2.5e60``, ``p3 <= 7e75``, ``|p1| <= 2e106``), so all are finite.
    No floating-point exception can occur on that path (a branch is selected only
    when ``a`` or ``c`` take both signs, and that case keeps the error-state guard).

    :param a_range, c_range: ``(min, max)`` of ``a`` and ``c`` when the caller has them already.
    :param need_p1: ``False``: return ``p1 = None`` (SDRE control needs only ``p2``, ``p3``; the
        scalar's finiteness test on ``p1`` still applies).
    """
    a_min, a_max = _value_range(a) if a_range is None else a_range
    c_min, c_max = _value_range(c) if c_range is None else c_range
    ma, mc = max(-a_min, a_max), max(-c_min, c_max)
    tol_max = 1e-13 * (1.0 + ma + mc)  # >= every entry's tol = 1e-13 (1 + |a| + |c|): rounding is monotone
    fs, f11, f12, f22 = _scalar(s), _scalar(q11), _scalar(q12), _scalar(q22)
    proven = (
        fs is not None and f11 is not None and f12 is not None and f22 is not None
        and 1.0 / _SAFE <= fs <= _SAFE and ma <= _SAFE and mc <= _SAFE  # NaN fails these
        and 0.0 <= f11 <= _SAFE and 0.0 <= f22 <= _SAFE and abs(f12) <= _SAFE
        and math.sqrt(fs * f11) > tol_max and math.sqrt(fs * f22) > tol_max
    )
    if proven:
        inv_s = 1.0 / fs  # type: ignore[operator]
        d, p2, e, p3 = _companion_roots(a, c, s, inv_s, q11, q22, (a_min, a_max), (c_min, c_max))
        if not need_p1:
            return None, p2, p3, None, d
        p1 = d * p3 - c * p2
        if f12 != 0.0:  # x - 0.0 is x
            p1 = p1 - q12
        return p1, p2, p3, None, d
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # np.divide: a number s = 0 gives inf here (its entries fail the tests below), not ZeroDivisionError
        d, p2, e, p3 = _companion_roots(a, c, s, np.divide(1.0, s), q11, q22, (a_min, a_max), (c_min, c_max))
        # the scalar's tests: d, e > tol; B = 0 with an unstable A; finiteness of p1 (finite only if
        # p2 and p3 are). Bounds over the batch settle them in the common case.
        sure = float(np.min(d)) > tol_max and float(np.min(e)) > tol_max and _value_range(s)[0] > 0.0
        # p1 even when the caller does not need it: its finiteness test (one sum) costs less than
        # bounding it by the extremes of p2, p3 and d (five reductions)
        p1 = d * p3 - c * p2
        if f12 != 0.0:  # x - 0.0 is x (an array q12 is subtracted)
            p1 = p1 - q12
        if sure and math.isfinite(np.sum(p1)):
            return (p1 if need_p1 else None), p2, p3, None, d
        tol = 1e-13 * (1.0 + np.abs(a) + np.abs(c))
        ok = (d > tol) & (e > tol)
        ok &= ~(((a > 0.0) | (c > 0.0)) & (s <= 0.0))
        ok &= np.isfinite(p1) & np.isfinite(p2) & np.isfinite(p3)
    return (p1 if need_p1 else None), p2, p3, ok, d


def companion_care_ranges(
    a_range: tuple[float, float], c_range: tuple[float, float], s: float, q11: float, q12: float, q22: float
) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """Bounds on ``p2`` and ``p3`` over a batch from the ranges of ``a`` and ``c`` alone.

    In the closed form ``p2 = (a + sqrt(a^2 + s q11)) / s`` increases with ``a``, and
    ``p3 = (c + sqrt(c^2 + s (q22 + 2 p2))) / s`` with ``c`` and ``p2`` (both branches
    evaluate the same function without cancellation, so rounding moves an entry by a
    few ulps): the values at the ends of the ranges, widened by ``1e-9`` relatively,
    bound every entry's. For numbers ``s > 0``, ``q11, q22 >= 0`` (then ``p2, p3 >= 0``).

    :returns: ``((p2_lo, p2_hi), (p3_lo, p3_hi))``, or ``None`` where the scalar solve fails
        at an end.
    """
    try:
        _, p2_lo, p3_lo = companion_care_scalar(a_range[0], c_range[0], s, q11, q12, q22)
        _, p2_hi, p3_hi = companion_care_scalar(a_range[1], c_range[1], s, q11, q12, q22)
    except RiccatiError:
        return None
    lo, hi = 1.0 - 1e-9, 1.0 + 1e-9
    return (p2_lo * lo, p2_hi * hi), (p3_lo * lo, p3_hi * hi)


def _is_companion(A: np.ndarray, B: np.ndarray) -> bool:
    tol = _COMPANION_TOL
    if A.ndim == 2:
        return (A.shape == (2, 2) and B.shape == (2, 1) and abs(A[0, 0]) <= tol and abs(A[0, 1] - 1.0) <= tol
                and abs(B[0, 0]) <= tol * max(1.0, abs(B[1, 0])))
    return (
        A.shape[-2:] == (2, 2)
        and B.shape[-2:] == (2, 1)
        and bool(np.all(np.abs(A[..., 0, 0]) <= tol))
        and bool(np.all(np.abs(A[..., 0, 1] - 1.0) <= tol))
        and bool(np.all(np.abs(B[..., 0, 0]) <= tol * np.maximum(1.0, np.abs(B[..., 1, 0]))))
    )


def _pack(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> np.ndarray:
    P = np.empty(p1.shape + (2, 2))
    P[..., 0, 0] = p1
    P[..., 0, 1] = p2
    P[..., 1, 0] = p2
    P[..., 1, 1] = p3
    return P


def _companion_solve(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    if A.ndim == 2:
        p1, p2, p3 = companion_care_scalar(
            float(A[1, 0]), float(A[1, 1]), float(B[1, 0]) ** 2 / float(R[0, 0]),
            float(Q[0, 0]), float(Q[0, 1]), float(Q[1, 1]),
        )
        return np.array([[p1, p2], [p2, p3]])
    s = B[..., 1, 0] ** 2 / R[..., 0, 0]
    p = companion_care(A[..., 1, 0], A[..., 1, 1], s, Q[..., 0, 0], Q[..., 0, 1], Q[..., 1, 1])
    return _pack(*p)


def _is_observer_companion(A: np.ndarray, C: np.ndarray) -> bool:
    # Filter equation A S + S A' - S C' R^-1 C S + Q = 0, i.e. the CARE of (A', C').
    tol = _COMPANION_TOL
    if A.ndim == 2:
        return (A.shape == (2, 2) and C.shape == (1, 2) and abs(A[0, 0]) <= tol and abs(A[0, 1] - 1.0) <= tol
                and abs(C[0, 1]) <= tol * max(1.0, abs(C[0, 0])))
    return (
        A.shape[-2:] == (2, 2)
        and C.shape[-2:] == (1, 2)
        and bool(np.all(np.abs(A[..., 0, 0]) <= tol))
        and bool(np.all(np.abs(A[..., 0, 1] - 1.0) <= tol))
        and bool(np.all(np.abs(C[..., 0, 1]) <= tol * np.maximum(1.0, np.abs(C[..., 0, 0]))))
    )


def _observer_companion_solve(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Stabilising ``S`` of ``A S + S A' - S C' R^{-1} C S + Q = 0`` for companion ``A``, ``C = [g, 0]``.

    With ``T = [[0, 1], [1, c]]``, ``T A' T^{-1} = A`` and ``T C' = [0, g]'``: the
    equation becomes the companion CARE for ``S_hat = T^{-T} S T^{-1}`` with weight
    ``Q_hat = T^{-T} Q T^{-1}``, and ``S = T' S_hat T``. ``(A, C)`` is always observable.
    """
    a, c = A[..., 1, 0], A[..., 1, 1]
    s = C[..., 0, 0] ** 2 / R[..., 0, 0]
    q11, q12, q22 = Q[..., 0, 0], Q[..., 0, 1], Q[..., 1, 1]
    # T^{-1} = [[-c, 1], [1, 0]]; Q_hat = T^{-T} Q T^{-1}
    h11 = c * c * q11 - 2.0 * c * q12 + q22
    h12 = -c * q11 + q12
    h22 = q11
    if A.ndim == 2:
        s1, s2, s3 = companion_care_scalar(float(a), float(c), float(s), float(h11), float(h12), float(h22))
        return np.array([[s3, s2 + c * s3], [s2 + c * s3, s1 + 2.0 * c * s2 + c * c * s3]])
    s1, s2, s3 = companion_care(a, c, s, h11, h12, h22)
    # S = T' S_hat T with T = [[0, 1], [1, c]]
    S = np.empty(np.shape(a) + (2, 2))
    S[..., 0, 0] = s3
    S[..., 0, 1] = s2 + c * s3
    S[..., 1, 0] = S[..., 0, 1]
    S[..., 1, 1] = s1 + 2.0 * c * s2 + c * c * s3
    return S


# ---------------------------------------------------------------------------------------------
# small dense systems: Hamiltonian eigenvectors + Newton-Kleinman polish
def _lyap(Acl: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve ``Acl' X + X Acl + rhs = 0`` for small ``n`` by the Kronecker form."""
    n = Acl.shape[0]
    eye = np.eye(n)
    M = np.kron(eye, Acl.T) + np.kron(Acl.T, eye)
    x = np.linalg.solve(M, -rhs.reshape(-1))
    X = x.reshape(n, n)
    return 0.5 * (X + X.T)


def _hamiltonian_solve(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    n = A.shape[0]
    Rinv_Bt = np.linalg.solve(R, B.T)
    S = B @ Rinv_Bt
    H = np.block([[A, -S], [-Q, -A.T]])
    w, V = np.linalg.eig(H)
    scale = max(np.abs(w).max(), 1.0)
    stable = w.real < -1e-12 * scale
    if int(stable.sum()) != n or np.any(np.abs(w.real) <= 1e-12 * scale):
        raise RiccatiError("no stabilising solution: the Hamiltonian has eigenvalues on the imaginary axis")
    V1, V2 = V[:n, stable], V[n:, stable]
    try:
        P = np.real(np.linalg.solve(V1.T, V2.T).T)
    except np.linalg.LinAlgError as exc:
        raise RiccatiError("no stabilising solution: the stable invariant subspace is singular") from exc
    P = 0.5 * (P + P.T)
    for _ in range(2):  # Newton-Kleinman polish: quadratic convergence from a good start
        K = Rinv_Bt @ P
        Acl = A - B @ K
        P = _lyap(Acl, Q + K.T @ R @ K)
    return P


def _scipy_solve(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    from scipy.linalg import solve_continuous_are

    try:
        P = solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise RiccatiError(f"no stabilising solution: {exc}") from exc
    return 0.5 * (P + P.T)


def care_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``A'P + PA - P B R^{-1} B' P + Q`` (any leading axes)."""
    At = np.swapaxes(A, -1, -2)
    Bt = np.swapaxes(B, -1, -2)
    return At @ P + P @ A - P @ B @ np.linalg.solve(R, Bt @ P) + Q


def _check_stabilising(A: np.ndarray, B: np.ndarray, R: np.ndarray, P: np.ndarray) -> None:
    if not np.all(np.isfinite(P)):
        raise RiccatiError("no stabilising solution: the solver returned non-finite values")
    Acl = A - B @ np.linalg.solve(R, B.T @ P)
    eig = np.linalg.eigvals(Acl)
    if np.any(eig.real >= 0.0):
        raise RiccatiError(
            f"no stabilising solution: closed-loop eigenvalues {eig} are not in the open left half-plane"
        )


def _validate(A: Any, B: Any, Q: Any, R: Any) -> tuple[np.ndarray, ...]:
    A = as_finite_array(A, "A")
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be a square (n, n) matrix, got shape {A.shape}")
    n = A.shape[0]
    B = as_finite_array(B, "B")
    if B.ndim == 1:
        B = B.reshape(n, 1) if B.shape[0] == n else B
    if B.ndim != 2 or B.shape[0] != n:
        raise ValueError(f"B must have shape ({n}, m), got {B.shape}")
    Q = check_covariance(Q, "Q", n)
    R = check_covariance(R, "R", B.shape[1], definite=True)
    return A, B, Q, R


def solve_care(A: Any, B: Any, Q: Any, R: Any, *, method: str = "auto", validate: bool = True) -> np.ndarray:
    """Stabilising solution ``P`` of ``A'P + PA - P B R^{-1} B' P + Q = 0``.

    :param A: ``(n, n)`` state matrix.
    :param B: ``(n, m)`` input matrix.
    :param Q: ``(n, n)`` symmetric PSD weight (scalar/vector: diagonal).
    :param R: ``(m, m)`` symmetric PD weight (scalar/vector: diagonal).
    :param method: ``"auto"`` (companion closed form, else Hamiltonian for
        n <= 6, else scipy), or one of ``"companion"``, ``"hamiltonian"``, ``"scipy"``.
    :param validate: check shapes, finiteness and definiteness (skip only in
        hot loops whose inputs are known good).
    :returns: ``P``, ``(n, n)`` symmetric PSD.
    :raises RiccatiError: when no stabilising solution exists.
    :raises ValueError: on bad input (shapes, NaN/inf, non-PSD ``Q``, non-PD ``R``).
    """
    if method not in _METHODS or method == "observer-companion":
        raise ValueError(f"method must be one of 'auto', 'companion', 'hamiltonian', 'scipy', got {method!r}")
    if validate:
        A, B, Q, R = _validate(A, B, Q, R)
    if method == "companion" or (method == "auto" and _is_companion(A, B)):
        if not _is_companion(A, B):
            raise ValueError("method='companion' needs A = [[0, 1], [a, c]] and B = [0, b]'")
        return _companion_solve(A, B, Q, R)
    if method == "hamiltonian" or (method == "auto" and A.shape[0] <= 6):
        P = _hamiltonian_solve(A, B, Q, R)
    else:
        P = _scipy_solve(A, B, Q, R)
    _check_stabilising(A, B, R, P)
    return P


def solve_care_batch(A: Any, B: Any, Q: Any, R: Any, *, method: str = "auto") -> np.ndarray:
    """:func:`solve_care` over a leading batch axis.

    :param A: ``(N, n, n)``. :param B: ``(N, n, m)``.
    :param Q: ``(n, n)`` or ``(N, n, n)``. :param R: ``(m, m)`` or ``(N, m, m)``.
    :returns: ``(N, n, n)``; the companion case is one vectorised closed form.
    :raises RiccatiError: naming the first batch index with no stabilising solution.
    """
    A = as_finite_array(A, "A")
    B = as_finite_array(B, "B")
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise ValueError(f"A must have shape (N, n, n), got {A.shape}")
    N, n = A.shape[0], A.shape[1]
    if B.ndim != 3 or B.shape[:2] != (N, n):
        raise ValueError(f"B must have shape ({N}, {n}, m), got {B.shape}")
    m = B.shape[2]
    Q = as_finite_array(Q, "Q")
    R = as_finite_array(R, "R")
    Qb = np.broadcast_to(check_covariance(Q, "Q", n) if Q.ndim < 3 else Q, (N, n, n))
    Rb = np.broadcast_to(check_covariance(R, "R", m, definite=True) if R.ndim < 3 else R, (N, m, m))
    if method in ("auto", "companion") and _is_companion(A, B):
        return _companion_solve(A, B, Qb, Rb)
    out = np.empty((N, n, n))
    for i in range(N):
        try:
            out[i] = solve_care(A[i], B[i], Qb[i], Rb[i], method=method, validate=False)
        except RiccatiError as exc:
            raise RiccatiError(f"batch index {i}: {exc}") from exc
    return out


def lqr_gain(
    A: Any, B: Any, Q: Any, R: Any, *, method: str = "auto", validate: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """LQR gain ``K = R^{-1} B' P`` and ``P``; the control law is ``u = -K (x - x*)``.

    :param validate: check the inputs (skip only in hot loops with known-good inputs).
    :returns: ``(K (m, n), P (n, n))``.
    :raises RiccatiError: when ``(A, B)`` is not stabilisable.
    """
    if validate:
        A, B, Q, R = _validate(A, B, Q, R)
    P = solve_care(A, B, Q, R, method=method, validate=False)
    return np.linalg.solve(R, B.T @ P), P


def lqr_gain_batch(A: Any, B: Any, Q: Any, R: Any, *, method: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """:func:`lqr_gain` over a leading axis: ``K (N, m, n)``, ``P (N, n, n)``."""
    P = solve_care_batch(A, B, Q, R, method=method)
    B = np.asarray(B, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    Rb = np.broadcast_to(R.reshape(R.shape if R.ndim >= 2 else (1, 1)), (P.shape[0],) + (B.shape[2],) * 2)
    K = np.linalg.solve(Rb, np.swapaxes(B, -1, -2) @ P)
    return K, P


def _validate_filter(A: Any, C: Any, W: Any, V: Any) -> tuple[np.ndarray, ...]:
    A = as_finite_array(A, "A")
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be a square (n, n) matrix, got shape {A.shape}")
    n = A.shape[0]
    C = as_finite_array(C, "C")
    if C.ndim == 1 and C.shape[0] == n:
        C = C.reshape(1, n)
    if C.ndim != 2 or C.shape[1] != n:
        raise ValueError(f"C must have shape (p, {n}), got {C.shape}")
    W = check_covariance(W, "W", n)
    V = check_covariance(V, "V", C.shape[0], definite=True)
    return A, C, W, V


def kalman_gain(
    A: Any, C: Any, W: Any, V: Any, *, method: str = "auto", validate: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state Kalman-Bucy gain ``L = S C' V^{-1}`` (the dual of :func:`lqr_gain`).

    ``S`` solves ``A S + S A' - S C' V^{-1} C S + W = 0``; the filter is
    ``x_hat' = f(x_hat, u) + L (y - h(x_hat))``.

    :param A: ``(n, n)``. :param C: ``(p, n)``.
    :param W: ``(n, n)`` process-noise intensity (PSD).
    :param V: ``(p, p)`` measurement-noise intensity (PD).
    :param validate: check the inputs (skip only in hot loops with known-good inputs).
    :returns: ``(L (n, p), S (n, n))``.
    :raises RiccatiError: when ``(A, C)`` is not detectable.
    """
    if validate:
        A, C, W, V = _validate_filter(A, C, W, V)
    if method == "auto" and _is_observer_companion(A, C):
        S = _observer_companion_solve(A, C, W, V)
    else:
        S = solve_care(A.T, C.T, W, V, method=method, validate=False)
    return S @ C.T @ np.linalg.inv(V), S


def kalman_gain_batch(A: Any, C: Any, W: Any, V: Any, *, method: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """:func:`kalman_gain` over a leading axis: ``L (N, n, p)``, ``S (N, n, n)``."""
    A = as_finite_array(A, "A")
    C = as_finite_array(C, "C")
    if A.ndim != 3:
        raise ValueError(f"A must have shape (N, n, n), got {A.shape}")
    N, n = A.shape[0], A.shape[1]
    C = np.broadcast_to(C, (N,) + C.shape[-2:])
    p = C.shape[1]
    W = check_covariance(W, "W", n)
    V = check_covariance(V, "V", p, definite=True)
    if method == "auto" and _is_observer_companion(A, C):
        S = _observer_companion_solve(A, C, np.broadcast_to(W, (N, n, n)), np.broadcast_to(V, (N, p, p)))
    else:
        S = solve_care_batch(np.swapaxes(A, -1, -2), np.swapaxes(C, -1, -2), W, V, method=method)
    return S @ np.swapaxes(C, -1, -2) @ np.linalg.inv(V), S


# ------------------------------------------------------------------ compiled closed forms
@njit
def companion_care_row(a: float, c: float, s: float, q11: float, q12: float, q22: float):  # pragma: no cover
    """Closed-form stabilising CARE solution for ``A = [[0, 1], [a, c]]``, ``B R^{-1} B' = diag(0, s)``.

    The compiled row form of :func:`companion_care` (same equations, see there), for kernels:
    returns ``(ok, d, p1, p2, p3)`` with ``ok`` false where no stabilising solution exists
    (then the values are unspecified) instead of raising. ``d = sqrt(a^2 + s q11)``.
    """
    d = math.sqrt(a * a + s * q11)
    tol = 1e-13 * (1.0 + abs(a) + abs(c))
    if not d > tol:
        return False, d, 0.0, 0.0, 0.0
    if (a > 0.0 or c > 0.0) and not s > 0.0:
        return False, d, 0.0, 0.0, 0.0
    inv_s = 1.0 / s if s > 0.0 else 0.0  # used only where s > 0
    p2 = (a + d) * inv_s if a > 0.0 else q11 / (d - a)
    r2 = q22 + 2.0 * p2
    e = math.sqrt(c * c + s * r2)
    if not e > tol:
        return False, d, 0.0, 0.0, 0.0
    p3 = (c + e) * inv_s if c > 0.0 else r2 / (e - c)
    p1 = d * p3 - c * p2 - q12
    ok = math.isfinite(p1) and math.isfinite(p2) and math.isfinite(p3)
    return ok, d, p1, p2, p3


@njit
def observer_companion_care_row(a: float, c: float, g: float, w11: float, w12: float, w22: float, r: float):  # pragma: no cover
    """Closed-form filter ARE ``A S + S A' - S C' r^{-1} C S + W = 0`` for ``A = [[0, 1], [a, c]]``,
    ``C = [g, 0]``, scalar ``r > 0``: the observer dual of :func:`companion_care_row`.

    The constant similarity ``T = [[0, 1], [1, c]]`` maps the filter equation onto the
    companion control ARE with ``s = g^2 / r`` and weights ``h11 = c^2 w11 - 2 c w12 + w22``,
    ``h12 = w12 - c w11``, ``h22 = w11``; then ``S = T' P T``. Returns
    ``(ok, s11, s12, s22)``; ``ok`` is false where ``(A, C)`` is not detectable.
    """
    h11 = c * c * w11 - 2.0 * c * w12 + w22
    h12 = w12 - c * w11
    ok, d, p1, p2, p3 = companion_care_row(a, c, g * g / r, h11, h12, w11)
    s11 = p3
    s12 = p2 + c * p3
    s22 = (d + c * c) * p3 + c * p2 - h12
    return ok, s11, s12, s22
