"""Input validation shared by every layer of sdre-gym.

Every check raises :class:`ValueError` whose message names the parameter and
the allowed range, so a user who passes a bad number learns at once which one.
This module imports nothing from the rest of the project.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["HALF_MAX", "as_finite_array", "check_int", "check_real", "check_positive", "check_covariance",
           "check_square"]


def as_finite_array(value: Any, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Return ``value`` (anything ``np.asarray`` accepts) as a float64 array, checking finiteness and shape.

    :param name: the parameter's name, for the error message (here and in every check below).
    :param shape: required shape; ``None`` accepts any shape.
    :raises ValueError: if it is not numeric, the shape differs or an entry is NaN or infinite.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real numeric array, got {value!r}") from exc
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf), got {arr!r}")
    return arr


#: half the largest float: a bound ``b`` up to this keeps the width ``2 b`` of a box ``[-b, b]`` finite
HALF_MAX = 0.5 * float(np.finfo(np.float64).max)


def check_positive(value: Any, name: str, *, allow_zero: bool = False, high: float = math.inf) -> float:
    """Return ``value`` as a float, checking that it is finite and > 0 (or >= 0), and at most ``high``.

    :param high: the largest allowed value (e.g. :data:`HALF_MAX` for the half-width of a box).
    :raises ValueError: naming ``name`` and the allowed range.
    """
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real number, got {value!r}") from exc
    bound = ("[0, " if allow_zero else "(0, ") + ("inf)" if high == math.inf else f"{high:.4g}]")
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero) or v > high:
        raise ValueError(f"{name} must be finite and in {bound}, got {value!r}")
    return v


def check_int(value: Any, name: str, low: int = 1, high: int = 2**62, *, integral_float: bool = True) -> int:
    """Return ``value`` as an ``int`` in ``[low, high]``: a Python or numpy integer, or (``integral_float``) a
    float with an integral value (``2.0``).

    :raises ValueError: naming ``name`` and the range for anything else: a string, ``None``, a bool, NaN, inf,
        a fraction such as ``1.5``, or a value out of range (``1e300`` with the default ``high``).
    """
    kinds = int | np.integer | float | np.floating if integral_float else int | np.integer
    ok = not isinstance(value, bool | np.bool_) and isinstance(value, kinds)
    if ok and isinstance(value, float | np.floating):
        ok = math.isfinite(value) and float(value).is_integer()
    if ok and low <= int(value) <= high:
        return int(value)
    raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")


def check_real(value: Any, name: str, bound: str, ok: Callable[[float], bool], *, finite: bool = False) -> float:
    """``value`` as a float for which ``ok(value)`` holds (NaN never passes a bound written as a comparison).

    :param bound: the allowed range as the message states it, e.g. ``"[1, inf)"``.
    :param finite: read ``value`` as :func:`as_finite_array` does (NaN and inf are rejected as not finite,
        complex numbers as not real).
    :raises ValueError: naming ``name`` and ``bound``; ``bool`` and strings are no real numbers.
    """
    try:
        if isinstance(value, bool | np.bool_ | str) or np.iscomplexobj(value):
            raise TypeError
        v = float(as_finite_array(value, name, ())) if finite else float(value)
    except (TypeError, ValueError) as exc:
        if finite and isinstance(exc, ValueError):
            raise
        raise ValueError(f"{name} must be a real number, got {value!r}") from exc
    if not ok(v):
        raise ValueError(f"{name} must be in {bound}, got {value!r}")
    return v


def check_square(value: Any, name: str, n: int | None = None) -> np.ndarray:
    """Return a finite square float64 matrix; a scalar becomes ``[[value]]``."""
    arr = as_finite_array(value, name)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ValueError(f"{name} must be a square matrix, got shape {arr.shape}")
    if n is not None and arr.shape != (n, n):
        raise ValueError(f"{name} must have shape ({n}, {n}), got {arr.shape}")
    return arr


def check_covariance(value: Any, name: str, n: int | None = None, *, definite: bool = False,
                     rtol: float = 1e-10) -> np.ndarray:
    """Validate a covariance or weight matrix ``value`` (a scalar, a vector of variances or a matrix).

    A scalar ``s`` becomes ``s * I`` (``n x n``, or ``1 x 1`` when ``n`` is ``None``), a 1-D
    array of length ``n`` a diagonal matrix. The matrix must be ``(n, n)`` (any square size when
    ``n`` is ``None``), symmetric (to ``rtol`` relative) and positive semi-definite, or positive
    definite (strictly positive eigenvalues) when ``definite`` is true; it is returned symmetrised.

    :raises ValueError: naming ``name`` and the requirement that failed.
    """
    arr = as_finite_array(value, name)
    if arr.ndim == 0 and n is not None:
        arr = arr * np.eye(n)
    elif arr.ndim == 1 and (n is None or arr.shape[0] == n):
        arr = np.diag(arr)
    arr = check_square(arr, name, n)
    scale = max(float(np.max(np.abs(arr))), np.finfo(float).tiny)
    if np.max(np.abs(arr - arr.T)) > rtol * scale:
        raise ValueError(f"{name} must be symmetric, got {arr.tolist()}")
    arr = 0.5 * (arr + arr.T)
    eig_min = float(np.min(np.linalg.eigvalsh(arr)))
    if (eig_min <= 0.0) if definite else (eig_min < -rtol * scale):
        kind = ("positive definite (all eigenvalues in (0, inf))" if definite
                else "positive semi-definite (all eigenvalues in [0, inf))")
        raise ValueError(f"{name} must be {kind}, smallest eigenvalue is {eig_min:.3g}")
    return arr
