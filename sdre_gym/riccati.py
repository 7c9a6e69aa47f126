"""Continuous- and discrete-time algebraic Riccati equations, LQR and Kalman gains.

SDRE control (paper eqs. 3-4) and the SDRE Kalman filter (paper eq. 15, the dual with ``(A', C')``) both go
through :func:`solve_care` (:func:`lqr_gain`, :func:`kalman_gain`), which picks the fastest exact method: the
companion form's closed forms (:func:`companion_care`, :func:`observer_companion_care`; kernels call their
compiled rows), else verified Hamiltonian eigenvectors for ``n <= 6``, else scipy (docs/design.md, "One
Riccati solver, two uses"). Discrete-time maps (a :class:`~sdre_gym.models.DiscreteModel`) go through
:func:`solve_dare` (:func:`dlqr_gain`, :func:`discrete_kalman_gain`).

Every solution is checked: an equation with no stabilising solution raises :class:`RiccatiError`
(a subclass of ``numpy.linalg.LinAlgError``); no other ``LinAlgError`` escapes, and no NaN is returned.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from sdre_gym.kernels import njit
from sdre_gym.validation import as_finite_array, check_covariance

__all__ = ["RiccatiError", "solve_care", "lqr_gain", "kalman_gain", "solve_dare", "dlqr_gain",
           "discrete_kalman_gain", "companion_care", "observer_companion_care", "companion_care_row",
           "observer_companion_care_row"]

_METHODS = ("auto", "companion", "hamiltonian", "scipy")

#: Entries within this of the companion pattern count as it (quadrature-built SDC matrices
#: give 0.9999999999999999 for the 1); the closed form then errs by about as much, relatively.
_COMPANION_TOL = 1e-14

#: Newton-Kleinman steps after the Hamiltonian eigenvectors (quadratic convergence).
_NEWTON_STEPS = 3

#: A Hamiltonian answer whose last relative Newton step is below this is accepted; else scipy is asked.
_CONVERGED = 1e-10

#: Where scipy finds no solution, a stabilising Hamiltonian answer with a last step below this is returned.
_USABLE = 1e-6

#: The Hamiltonian path is tried up to this state dimension (beyond it scipy is as fast).
_HAMILTONIAN_MAX_N = 6


class RiccatiError(np.linalg.LinAlgError):
    """The Riccati equation has no stabilising solution (the pair is not
    stabilisable/detectable, or a closed-loop pole would sit on the imaginary axis)."""


# ---------------------------------------------------------------------------------------------
# closed forms over arrays (the compiled row forms are at the bottom of the module)
@njit
def _closed_form_loop(observer, a, c, s, q11, q12, q22, r, out):  # pragma: no cover - compiled
    """The row closed form (``observer``: its dual, else ``r`` unused) over flat arrays into
    ``out (3, N)``; returns the first failing index or -1."""
    for i in range(a.shape[0]):
        if observer:
            ok, v1, v2, v3 = observer_companion_care_row(a[i], c[i], s[i], q11[i], q12[i], q22[i], r[i])
        else:
            ok, _, v1, v2, v3 = companion_care_row(a[i], c[i], s[i], q11[i], q12[i], q22[i])
        if not ok:
            return i
        out[0, i] = v1
        out[1, i] = v2
        out[2, i] = v3
    return -1


def _closed_form(observer: bool, names: str, args: tuple[Any, ...], what: str) -> tuple[Any, Any, Any]:
    """Broadcast ``args``, run the loop over them and reshape; floats for all-scalar input."""
    arrays = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in args))
    shape = arrays[0].shape
    flat = [np.ascontiguousarray(v).reshape(-1) for v in arrays]
    out = np.empty((3, flat[0].shape[0]))
    bad = _closed_form_loop(observer, *flat, *(() if observer else (flat[0],)), out)
    if bad >= 0:
        vals = ", ".join(f"{k}={v[bad]:.6g}" for k, v in zip(names.split(), flat, strict=True))
        raise RiccatiError(f"no stabilising solution: {what} ({vals})")
    return tuple(v.reshape(shape) if shape else float(v[0]) for v in out)


def companion_care(a: Any, c: Any, s: Any, q11: Any, q12: Any, q22: Any) -> tuple[Any, Any, Any]:
    """Closed-form stabilising solution ``P = [[p1, p2], [p2, p3]]`` for ``A = [[0, 1], [a, c]]``,
    ``B R^{-1} B' = diag(0, s)``, exact down to the Lyapunov limit ``s -> 0`` (docs/design.md, "One Riccati
    solver, two uses"); each entry is one call of the compiled :func:`companion_care_row`. The arguments
    broadcast together; ``q11``, ``q12``, ``q22`` are the entries of the symmetric weight ``Q``.

    :param a: entry (2, 1) of ``A``.
    :param c: entry (2, 2) of ``A``.
    :param s: ``b^2 / r >= 0`` for ``B = [0, b]'``, ``R = r``.
    :returns: ``(p1, p2, p3)``: floats for scalar input, else arrays of the broadcast shape.
    :raises RiccatiError: naming the first entry with no stabilising solution (or one whose
        solution overflows).
    """
    return _closed_form(False, "a c s q11 q12 q22", (a, c, s, q11, q12, q22), "the pair (A, B) is not stabilisable")


def observer_companion_care(a: Any, c: Any, g: Any, w11: Any, w12: Any, w22: Any, r: Any) -> tuple[Any, Any, Any]:
    """Closed-form stabilising ``S`` of ``A S + S A' - S C' r^{-1} C S + W = 0`` (the filter ARE,
    paper eq. 15) for ``A = [[0, 1], [a, c]]`` and ``C = [g, 0]``.

    The observer dual of :func:`companion_care` (see :func:`observer_companion_care_row`); ``(A, C)`` is
    observable for every ``g != 0``. Arguments broadcast as there; ``w11``, ``w12``, ``w22``: the symmetric ``W``.

    :param g: the measurement coefficient.
    :param r: the measurement-noise intensity, ``> 0``.
    :returns: ``(s11, s12, s22)``: floats for scalar input, else arrays of the broadcast shape.
    :raises RiccatiError: naming the first entry where ``(A, C)`` is not detectable.
    """
    return _closed_form(True, "a c g w11 w12 w22 r", (a, c, g, w11, w12, w22, r), "the pair (A, C) is not detectable")


def _is_companion(A: np.ndarray, B: np.ndarray, observer: bool = False) -> bool:
    """``A = [[0, 1], [a, c]]`` and ``B = [0, b]'`` (``observer``: ``B`` is ``C = [g, 0]``), to rounding."""
    tol = _COMPANION_TOL
    shape, zero, other = ((1, 2), (0, 1), (0, 0)) if observer else ((2, 1), (0, 0), (1, 0))
    return (A.shape == (2, 2) and B.shape == shape and abs(A[0, 0]) <= tol and abs(A[0, 1] - 1.0) <= tol
            and abs(B[zero]) <= tol * max(1.0, abs(B[other])))


def _companion_solve(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, observer: bool = False) -> np.ndarray:
    """The row closed form for one companion ``(A, B, Q, R)`` (``observer``: the filter's ``(A, C, W, V)``)."""
    a, c, b, r = float(A[1, 0]), float(A[1, 1]), float(B[0, 0] if observer else B[1, 0]), float(R[0, 0])
    q11, q12, q22 = float(Q[0, 0]), float(Q[0, 1]), float(Q[1, 1])
    if observer:
        ok, p1, p2, p3 = observer_companion_care_row(a, c, b, q11, q12, q22, r)
        what = f"the pair (A, C) is not detectable (companion a={a:.6g}, c={c:.6g}, g={b:.6g})"
    else:
        ok, _, p1, p2, p3 = companion_care_row(a, c, b * b / r, q11, q12, q22)
        what = f"the pair (A, B) is not stabilisable (companion a={a:.6g}, c={c:.6g}, b^2/r={b * b / r:.6g})"
    if not ok:
        raise RiccatiError(f"no stabilising solution: {what}")
    return np.array([[p1, p2], [p2, p3]])


# ---------------------------------------------------------------------------------------------
# small dense systems: Hamiltonian eigenvectors + Newton-Kleinman refinement, scipy fallback
def _stabilising(A: np.ndarray, B: np.ndarray, R: np.ndarray, P: np.ndarray) -> bool:
    """``A - B R^{-1} B' P`` is Hurwitz (the gain formed first, as a controller applies it)."""
    if not np.all(np.isfinite(P)):
        return False
    Acl = A - B @ np.linalg.solve(R, B.T @ P)
    return bool(np.all(np.isfinite(Acl))) and bool(np.all(np.linalg.eigvals(Acl).real < 0.0))


def _lyapunov(Acl: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Symmetric ``X`` with ``Acl' X + X Acl + rhs = 0``, by the Kronecker form (small ``n``)."""
    n = Acl.shape[0]
    eye = np.eye(n)
    M = np.kron(eye, Acl.T) + np.kron(Acl.T, eye)
    X = np.linalg.solve(M, -rhs.reshape(-1)).reshape(n, n)
    return 0.5 * (X + X.T)


def _hamiltonian_solve(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, float] | None:
    """``P = V2 V1^{-1}`` from the stable eigenvectors of ``H = [[A, -S], [-Q, -A']]``, refined by Newton-Kleinman
    steps (docs/design.md): ``(P, last relative step)``, or ``None`` (a stable subspace not of size ``n``, or a
    failed step)."""
    n = A.shape[0]
    S = B @ np.linalg.solve(R, B.T)
    w, V = np.linalg.eig(np.block([[A, -S], [-Q, -A.T]]))
    scale = max(float(np.abs(w).max()), np.finfo(float).tiny)
    stable = w.real < 0.0
    if int(stable.sum()) != n or float(np.abs(w.real).min()) <= 1e-13 * scale:
        return None
    P = np.real(np.linalg.solve(V[:n, stable].T, V[n:, stable].T).T)
    P = 0.5 * (P + P.T)
    step = math.inf
    for _ in range(_NEWTON_STEPS):
        K = np.linalg.solve(R, B.T @ P)  # from B and R, not S (which loses accuracy when R is small)
        Pn = _lyapunov(A - B @ K, Q + K.T @ R @ K)
        norm = float(np.linalg.norm(Pn))
        step = float(np.linalg.norm(Pn - P)) / norm if norm > 0.0 else float(np.linalg.norm(Pn - P))
        P = Pn
        if not math.isfinite(step) or step <= 1e-14:
            break
    if not math.isfinite(step):
        return None
    return P, step


def _scipy(name: str, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``scipy.linalg.<name>(A, B, Q, R)`` symmetrised, with its floating-point warnings silenced."""
    import scipy.linalg

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        P = getattr(scipy.linalg, name)(A, B, Q, R)
        return 0.5 * (P + P.T)


def _dense_solve(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, method: str) -> np.ndarray:
    """The Hamiltonian answer if stabilising and converged, else scipy's, else a usable Hamiltonian one (the
    constants above; docs/design.md), else :class:`RiccatiError`."""
    P_h, step = None, math.inf
    if method == "hamiltonian" or (method == "auto" and A.shape[0] <= _HAMILTONIAN_MAX_N):
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # judged by the checks below
                found = _hamiltonian_solve(A, B, Q, R)
        except (np.linalg.LinAlgError, ValueError):
            found = None
        if found is not None and _stabilising(A, B, R, found[0]):
            P_h, step = found
            if step <= _CONVERGED:
                return P_h
    try:
        P_s = _scipy("solve_continuous_are", A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        P_s = None
    if P_s is not None and _stabilising(A, B, R, P_s):
        return P_s
    if P_h is not None and step <= _USABLE:
        return P_h
    if P_s is None:
        raise RiccatiError("no stabilising solution: the Hamiltonian has eigenvalues on (or numerically at) "
                           "the imaginary axis, or its stable subspace is not a graph")
    eig = np.linalg.eigvals(A - B @ np.linalg.solve(R, B.T @ P_s))
    raise RiccatiError(f"no stabilising solution: closed-loop eigenvalues {eig} are not in the open left half-plane")


# ---------------------------------------------------------------------------------------------
# public solvers
def _validate(A: Any, B: Any, Q: Any, R: Any, dual: bool = False) -> tuple[np.ndarray, ...]:
    """Checked ``A (n, n)``, ``B (n, m)``, ``Q`` PSD, ``R`` PD; ``dual``: the filter's ``A``, ``C (p, n)``,
    ``W``, ``V`` (a vector ``B``/``C`` of length ``n`` is one column/row)."""
    A = as_finite_array(A, "A")
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be a square (n, n) matrix, got shape {A.shape}")
    n = A.shape[0]
    B = as_finite_array(B, "C" if dual else "B")
    if B.ndim == 1 and B.shape[0] == n:
        B = B.reshape(1, n) if dual else B.reshape(n, 1)
    if B.ndim != 2 or B.shape[1 if dual else 0] != n:
        raise ValueError(f"C must have shape (p, {n}), got {B.shape}" if dual else
                         f"B must have shape ({n}, m), got {B.shape}")
    Q = check_covariance(Q, "W" if dual else "Q", n)
    R = check_covariance(R, "V" if dual else "R", B.shape[0 if dual else 1], definite=True)
    return A, B, Q, R


def solve_care(A: Any, B: Any, Q: Any, R: Any, *, method: str = "auto", validate: bool = True) -> np.ndarray:
    """Stabilising solution ``P`` of ``A'P + PA - P B R^{-1} B' P + Q = 0`` (paper eq. 4).

    :param A: ``(n, n)`` state matrix.
    :param B: ``(n, m)`` input matrix.
    :param Q: ``(n, n)`` symmetric PSD weight (scalar/vector: diagonal).
    :param R: ``(m, m)`` symmetric PD weight (scalar/vector: diagonal).
    :param method: ``"auto"`` (companion closed form, else the Hamiltonian path for ``n <= 6``, else scipy),
        ``"companion"`` (the closed form; a ``ValueError`` for other shapes), ``"hamiltonian"`` (for any
        ``n``) or ``"scipy"``. The Hamiltonian path falls back on scipy where its answer is not verified.
    :param validate: check shapes, finiteness and definiteness (skip only in hot loops whose inputs are
        known good: shapes ``(n, n)``, ``(n, m)``, ``(n, n)``, ``(m, m)``).
    :returns: ``P``, ``(n, n)`` symmetric PSD.
    :raises RiccatiError: when no stabilising solution exists.
    :raises ValueError: on bad input (shapes, NaN/inf, non-PSD ``Q``, non-PD ``R``, unknown method).
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {', '.join(map(repr, _METHODS))}, got {method!r}")
    if validate:
        A, B, Q, R = _validate(A, B, Q, R)
    if method == "companion" or (method == "auto" and _is_companion(A, B)):
        if not _is_companion(A, B):
            raise ValueError("method='companion' needs A = [[0, 1], [a, c]] and B = [0, b]'")
        return _companion_solve(A, B, Q, R)
    return _dense_solve(A, B, Q, R, method)


def lqr_gain(A: Any, B: Any, Q: Any, R: Any, *, method: str = "auto",
             validate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """LQR gain ``K = R^{-1} B' P`` and ``P`` (paper eq. 3); the control law is ``u = -K (x - x*)``.

    ``A``, ``B``, ``Q``, ``R``, ``method``, ``validate``: as :func:`solve_care`.

    :returns: ``(K (m, n), P (n, n))``.
    :raises RiccatiError: when ``(A, B)`` is not stabilisable.
    """
    if validate:
        A, B, Q, R = _validate(A, B, Q, R)
    P = solve_care(A, B, Q, R, method=method, validate=False)
    return np.linalg.solve(R, B.T @ P), P


def kalman_gain(A: Any, C: Any, W: Any, V: Any, *, method: str = "auto",
                validate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state Kalman-Bucy gain ``L = S C' V^{-1}`` (the dual of :func:`lqr_gain`).

    ``S`` solves ``A S + S A' - S C' V^{-1} C S + W = 0`` (paper eq. 15); the filter is
    ``x_hat' = f(x_hat, u) + L (y - h(x_hat))``. ``(A, C)`` need only be detectable (an unobservable mode
    must be stable), not observable. ``validate``: as :func:`solve_care`.

    :param A: ``(n, n)``.
    :param C: ``(p, n)``.
    :param W: ``(n, n)`` process-noise intensity (PSD).
    :param V: ``(p, p)`` measurement-noise intensity (PD).
    :param method: as :func:`solve_care` (``"auto"`` takes the observer closed form for a companion ``A``
        with ``C = [g, 0]``).
    :returns: ``(L (n, p), S (n, n))``.
    :raises RiccatiError: when ``(A, C)`` is not detectable.
    """
    if validate:
        A, C, W, V = _validate(A, C, W, V, dual=True)
    if method == "auto" and _is_companion(A, C, observer=True):
        S = _companion_solve(A, C, W, V, observer=True)
    else:
        S = solve_care(A.T, C.T, W, V, method=method, validate=False)
    return np.linalg.solve(V, C @ S).T, S


# ---------------------------------------------------------------------------------------------
# discrete-time algebraic Riccati equation
def _dlqr_from(A: np.ndarray, B: np.ndarray, R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``K = (R + B'PB)^{-1} B'PA``."""
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def solve_dare(A: Any, B: Any, Q: Any, R: Any, *, validate: bool = True) -> np.ndarray:
    """Stabilising solution ``P`` of ``P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q`` (discrete time).

    Solved by ``scipy.linalg.solve_discrete_are`` and checked: the closed loop ``A - B K``,
    ``K = (R + B'PB)^{-1} B'PA``, must have spectral radius below 1. ``B``, ``Q``, ``R``,
    ``validate``: as :func:`solve_care`.

    :param A: ``(n, n)`` state-transition matrix of the map.
    :returns: ``P``, ``(n, n)`` symmetric PSD.
    :raises RiccatiError: when no stabilising solution exists (``(A, B)`` not stabilisable,
        or an eigenvalue of the closed loop would sit on the unit circle).
    :raises ValueError: on bad input (shapes, NaN/inf, non-PSD ``Q``, non-PD ``R``).
    """
    if validate:
        A, B, Q, R = _validate(A, B, Q, R)
    try:
        P = _scipy("solve_discrete_are", A, B, Q, R)
        with np.errstate(all="ignore"):
            ok = bool(np.all(np.isfinite(P)))
            if ok:
                Acl = A - B @ _dlqr_from(A, B, R, P)
                ok = bool(np.all(np.isfinite(Acl)))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise RiccatiError(f"no stabilising solution of the discrete Riccati equation: {exc}") from None
    if not ok:
        raise RiccatiError("no stabilising solution of the discrete Riccati equation: the solution is not finite")
    rho = float(np.max(np.abs(np.linalg.eigvals(Acl))))
    if not rho < 1.0:
        raise RiccatiError(f"no stabilising solution of the discrete Riccati equation: the closed loop's "
                           f"spectral radius {rho:.6g} is not below 1")
    return P


def dlqr_gain(A: Any, B: Any, Q: Any, R: Any, *, validate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Discrete LQR gain ``K = (R + B'PB)^{-1} B'PA`` and ``P`` (:func:`solve_dare`); ``u = -K (x - x*)``.

    ``A``, ``B``, ``Q``, ``R``, ``validate``: as :func:`solve_dare`.

    :returns: ``(K (m, n), P (n, n))``.
    :raises RiccatiError: when ``(A, B)`` is not stabilisable.
    """
    if validate:
        A, B, Q, R = _validate(A, B, Q, R)
    P = solve_dare(A, B, Q, R, validate=False)
    return _dlqr_from(A, B, R, P), P


def discrete_kalman_gain(A: Any, C: Any, Q: Any, R: Any, *, validate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state discrete Kalman gain ``K = P C' (C P C' + R)^{-1}`` and the predicted covariance ``P``.

    ``P`` solves the filter's discrete Riccati equation, :func:`solve_dare` with ``(A', C')``:
    the steady state of ``P^- = A (P^- - K C P^-) A' + Q``. The correction of a prediction
    ``x^-`` is ``x^+ = x^- + K (y - h(x^-))``. ``(A, C)`` need only be detectable.
    ``validate``: as :func:`solve_care`.

    :param A: ``(n, n)`` state-transition matrix.
    :param C: ``(p, n)``.
    :param Q: ``(n, n)`` per-step process covariance (PSD).
    :param R: ``(p, p)`` measurement covariance (PD).
    :returns: ``(K (n, p), P (n, n))``.
    :raises RiccatiError: when ``(A, C)`` is not detectable.
    """
    if validate:
        A, C, Q, R = _validate(A, C, Q, R, dual=True)
    P = solve_dare(A.T, C.T, Q, R, validate=False)
    return np.linalg.solve(C @ P @ C.T + R, C @ P).T, P


# ------------------------------------------------------------------ compiled closed forms
@njit
def companion_care_row(a: float, c: float, s: float, q11: float, q12: float, q22: float):  # pragma: no cover
    """The compiled row form of :func:`companion_care` (the same equations), for kernels: returns
    ``(ok, d, p1, p2, p3)``, ``d = sqrt(a^2 + s q11)``, with ``ok`` false where no stabilising
    solution exists (then the values are unspecified) instead of raising."""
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
def observer_companion_care_row(  # pragma: no cover - compiled
    a: float, c: float, g: float, w11: float, w12: float, w22: float, r: float
):
    """Closed-form filter ARE ``A S + S A' - S C' r^{-1} C S + W = 0`` for ``A = [[0, 1], [a, c]]``,
    ``C = [g, 0]``, scalar ``r > 0``: :func:`companion_care_row` after the similarity
    ``T = [[0, 1], [1, c]]`` (docs/design.md, "One Riccati solver, two uses"). Returns
    ``(ok, s11, s12, s22)``; ``ok`` is false where ``(A, C)`` is not detectable.
    """
    h11 = c * c * w11 - 2.0 * c * w12 + w22
    h12 = w12 - c * w11
    ok, d, p1, p2, p3 = companion_care_row(a, c, g * g / r, h11, h12, w11)
    return ok, p3, p2 + c * p3, (d + c * c) * p3 + c * p2 - h12
