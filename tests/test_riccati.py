"""Riccati solvers: agreement with scipy and python-control, residuals, stability, failure handling."""

from __future__ import annotations

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_continuous_are, solve_discrete_are

from sdre_gym.models import ODEModel, PendulumModel, VanDerPolModel
from sdre_gym.riccati import (
    RiccatiError,
    companion_care,
    companion_care_row,
    discrete_kalman_gain,
    dlqr_gain,
    kalman_gain,
    lqr_gain,
    observer_companion_care,
    observer_companion_care_row,
    solve_care,
    solve_dare,
)

N_CASES = 1000

# A Hamiltonian-path problem whose Newton-Kleinman Lyapunov solve used to raise a bare
# LinAlgError("Singular matrix"): (A, B) is nearly uncontrollable, P is about 1e11.
REPRO_A = np.array([[0.5711078236151383, -0.0454499304884852], [0.10898536525254918, 0.4303134706272618]])
REPRO_B = np.array([[-0.7350520626622209], [-1.1112883288509185]])
REPRO_Q = np.array([[3.3339970848126463, -0.03624887122842504], [-0.03624887122842504, 0.5670684579354917]])
REPRO_R = np.array([[0.6075812024891897]])


def care_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``A'P + PA - P B R^{-1} B' P + Q`` (any leading axes)."""
    At, Bt = np.swapaxes(A, -1, -2), np.swapaxes(B, -1, -2)
    return At @ P + P @ A - P @ B @ np.linalg.solve(R, Bt @ P) + Q


def scaled_care_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> float:
    """Normwise backward error ``||res||_F / (2 ||A|| ||P|| + ||S|| ||P||^2 + ||Q||)``, ``S = B R^{-1} B'``."""
    S = B @ np.linalg.solve(R, B.T)
    nP = np.linalg.norm(P)
    return float(np.linalg.norm(care_residual(A, B, Q, R, P))) / (
        2.0 * np.linalg.norm(A) * nP + np.linalg.norm(S) * nP * nP + np.linalg.norm(Q))


def observable(A: np.ndarray, C: np.ndarray) -> bool:
    """python-control's observability matrix has full rank."""
    return bool(np.linalg.matrix_rank(control.obsv(A, C)) == A.shape[0])


def random_companion(rng):
    a, c = 3.0 * rng.standard_normal(2)
    b = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 3.0)
    M = rng.standard_normal((2, 2))
    Q = M @ M.T + 0.01 * np.eye(2)
    R = np.array([[rng.uniform(0.05, 2.0)]])
    return np.array([[0.0, 1.0], [a, c]]), np.array([[0.0], [b]]), Q, R


def random_dense(rng, n, m):
    A = rng.standard_normal((n, n))
    B = rng.standard_normal((n, m))
    M = rng.standard_normal((n, n))
    return A, B, M @ M.T + 0.1 * np.eye(n), np.eye(m) * rng.uniform(0.1, 2.0)


def rel(a, b):
    return np.abs(a - b).max() / np.abs(b).max()


def is_stabilising(A, B, R, P):
    K = np.linalg.solve(R, B.T @ P)
    return bool(np.all(np.linalg.eigvals(A - B @ K).real < 0))


def scipy_stabilising(A, B, Q, R):
    """scipy's solution where it finds a stabilising one, else None."""
    try:
        P = solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return None
    return P if np.all(np.isfinite(P)) and is_stabilising(A, B, R, P) else None


def test_companion_closed_form_agrees_with_scipy():
    rng = np.random.default_rng(0)
    for _ in range(N_CASES):
        A, B, Q, R = random_companion(rng)
        P = solve_care(A, B, Q, R)
        assert rel(P, solve_continuous_are(A, B, Q, R)) < 1e-9
        assert np.abs(care_residual(A, B, Q, R, P)).max() < 1e-9 * max(1.0, np.abs(P).max())
        assert is_stabilising(A, B, R, P)


def test_companion_closed_form_is_more_accurate_than_scipy_near_uncontrollable():
    # tiny b: scipy's residual grows, the closed form's stays at rounding level
    rng = np.random.default_rng(1)
    for _ in range(200):
        A, B, Q, R = random_companion(rng)
        A[1, 0] = -abs(A[1, 0])
        A[1, 1] = -abs(A[1, 1]) - 0.1  # Hurwitz, so b -> 0 stays stabilisable
        B = B * 10.0 ** rng.uniform(-8, -3)
        P = solve_care(A, B, Q, R)
        assert np.abs(care_residual(A, B, Q, R, P)).max() < 1e-9 * max(1.0, np.abs(P).max())
        assert is_stabilising(A, B, R, P)


def test_observer_closed_form_agrees_with_scipy():
    rng = np.random.default_rng(2)
    for _ in range(N_CASES):
        A, _, W, V = random_companion(rng)
        C = np.array([[rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 3.0), 0.0]])
        L, S = kalman_gain(A, C, W, V)
        S_ref = solve_continuous_are(A.T, C.T, W, V)
        assert rel(S, S_ref) < 1e-9
        np.testing.assert_allclose(L, S_ref @ C.T @ np.linalg.inv(V), rtol=1e-8, atol=1e-12)
        assert np.all(np.linalg.eigvals(A - L @ C).real < 0)


def test_array_closed_forms_equal_scipy_entrywise_and_broadcast():
    rng = np.random.default_rng(5)
    a, c = rng.standard_normal((2, 4, 25)) * 2
    s = rng.uniform(0.1, 5.0, (4, 25))
    p1, p2, p3 = companion_care(a, c, s, 1.0, 0.2, 2.0)  # weights broadcast as scalars
    assert p1.shape == p2.shape == p3.shape == (4, 25)
    Q = np.array([[1.0, 0.2], [0.2, 2.0]])
    for i, j in np.ndindex(a.shape):
        A = np.array([[0.0, 1.0], [a[i, j], c[i, j]]])
        B = np.array([[0.0], [np.sqrt(s[i, j])]])
        ref = solve_continuous_are(A, B, Q, np.eye(1))
        np.testing.assert_allclose([p1[i, j], p2[i, j], p3[i, j]], [ref[0, 0], ref[0, 1], ref[1, 1]], rtol=1e-9)
    # scalars in, floats out, the same values as the array entries
    one = companion_care(a[1, 3], c[1, 3], s[1, 3], 1.0, 0.2, 2.0)
    assert all(isinstance(v, float) for v in one)
    assert one == (p1[1, 3], p2[1, 3], p3[1, 3])
    # the observer dual against scipy's filter ARE
    g, r = rng.uniform(0.2, 2.0, 25), 0.3
    W = np.array([[0.5, 0.1], [0.1, 0.8]])
    s11, s12, s22 = observer_companion_care(a[0], c[0], g, W[0, 0], W[0, 1], W[1, 1], r)
    for j in range(25):
        A = np.array([[0.0, 1.0], [a[0, j], c[0, j]]])
        ref = solve_continuous_are(A.T, np.array([[g[j]], [0.0]]), W, np.array([[r]]))
        np.testing.assert_allclose([s11[j], s12[j], s22[j]], [ref[0, 0], ref[0, 1], ref[1, 1]], rtol=1e-9)


def test_array_closed_form_names_the_first_entry_without_a_solution():
    a = np.array([-1.0, 2.0, 3.0])
    s = np.array([1.0, 0.0, 0.0])  # B = 0 with an unstable A at entries 1 and 2
    with pytest.raises(RiccatiError, match=r"no stabilising solution.*a=2"):
        companion_care(a, -1.0, s, 1.0, 0.0, 1.0)
    with pytest.raises(RiccatiError, match="not detectable"):
        observer_companion_care(1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0)  # C = 0, A unstable


def test_row_forms_report_failure_instead_of_raising():
    ok, d, p1, p2, p3 = companion_care_row(1.0, 0.0, 0.0, 1.0, 0.0, 1.0)
    assert not ok
    ok, d, p1, p2, p3 = companion_care_row(-1.0, -0.5, 2.0, 1.0, 0.1, 1.0)
    ref = solve_continuous_are(np.array([[0.0, 1.0], [-1.0, -0.5]]), np.array([[0.0], [np.sqrt(2.0)]]),
                               np.array([[1.0, 0.1], [0.1, 1.0]]), np.eye(1))
    assert ok and np.allclose([p1, p2, p3], [ref[0, 0], ref[0, 1], ref[1, 1]], rtol=1e-12)
    assert not observer_companion_care_row(1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0)[0]


@pytest.mark.parametrize("n,m", [(2, 1), (3, 1), (3, 2), (4, 2), (6, 3)])
def test_hamiltonian_path_agrees_with_scipy(n, m):
    rng = np.random.default_rng(n * 10 + m)
    for _ in range(N_CASES // 5):
        A, B, Q, R = random_dense(rng, n, m)
        P = solve_care(A, B, Q, R, method="hamiltonian")
        assert rel(P, solve_continuous_are(A, B, Q, R)) < 1e-9
        assert np.abs(care_residual(A, B, Q, R, P)).max() < 1e-9 * max(1.0, np.abs(P).max())
        assert is_stabilising(A, B, R, P)


def test_general_path_for_large_systems():
    rng = np.random.default_rng(3)
    A, B, Q, R = random_dense(rng, 8, 2)
    P = solve_care(A, B, Q, R)
    np.testing.assert_allclose(P, solve_continuous_are(A, B, Q, R), rtol=1e-10)
    assert is_stabilising(A, B, R, P)


def test_gains_equal_python_control_for_linear_model():
    A = np.array([[0.0, 1.0], [2.0, -0.5]])
    B = np.array([[0.0], [1.3]])
    C = np.array([[1.0, 0.0]])
    Q, R = np.diag([10.0, 10.0]), np.array([[0.1]])
    K, P = lqr_gain(A, B, Q, R)
    K_ref, P_ref, _ = control.lqr(A, B, Q, R)
    np.testing.assert_allclose(K, K_ref, rtol=1e-10)
    np.testing.assert_allclose(P, P_ref, rtol=1e-10)
    W, V = 0.1 * np.eye(2), np.array([[0.001]])
    L, S = kalman_gain(A, C, W, V)
    L_ref, S_ref, _ = control.lqe(A, np.eye(2), C, W, V)
    np.testing.assert_allclose(L, L_ref, rtol=1e-10)
    np.testing.assert_allclose(S, S_ref, rtol=1e-10)
    # a dense 3-state system through the Hamiltonian path
    rng = np.random.default_rng(4)
    A3, B3, Q3, R3 = random_dense(rng, 3, 1)
    K3, _ = lqr_gain(A3, B3, Q3, R3)
    np.testing.assert_allclose(K3, control.lqr(A3, B3, Q3, R3)[0], rtol=1e-9)


def test_kalman_gain_accepts_a_detectable_unobservable_pair():
    # Lorenz linearised at the origin, x measured: z is unobservable but stable (-beta)
    sigma, rho, beta = 10.0, 28.0, 8.0 / 3.0
    A = np.array([[-sigma, sigma, 0.0], [rho, -1.0, 0.0], [0.0, 0.0, -beta]])
    C = np.array([[1.0, 0.0, 0.0]])
    assert not observable(A, C)
    for W in (np.eye(3), np.diag([1.0, 1.0, 0.0])):
        V = np.array([[0.01]])
        L, S = kalman_gain(A, C, W, V)
        L_ref, S_ref, _ = control.lqe(A, np.eye(3), C, W, V)
        np.testing.assert_allclose(S, S_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(L, L_ref, rtol=1e-9, atol=1e-12)
        assert np.all(np.linalg.eigvals(A - L @ C).real < 0)
    # measuring z alone leaves the unstable (x, y) mode unseen: not detectable
    with pytest.raises(RiccatiError, match="no stabilising solution"):
        kalman_gain(A, np.array([[0.0, 0.0, 1.0]]), np.eye(3), 0.01)
    # the observer closed form: C = [0, 0] is detectable exactly when A is Hurwitz
    A2 = np.array([[0.0, 1.0], [-1.0, -0.5]])
    L, S = kalman_gain(A2, np.zeros((1, 2)), np.eye(2), 1.0)
    np.testing.assert_array_equal(L, 0.0)
    np.testing.assert_allclose(A2 @ S + S @ A2.T + np.eye(2), 0.0, atol=1e-14)


def test_nearly_uncontrollable_problem_has_no_bare_linalg_error():
    """Regression: a bare ``LinAlgError("Singular matrix")`` escaped the Newton-Kleinman step."""
    P_ref = solve_continuous_are(REPRO_A, REPRO_B, REPRO_Q, REPRO_R)
    P = solve_care(REPRO_A, REPRO_B, REPRO_Q, REPRO_R)
    assert rel(P, P_ref) < 1e-10
    assert is_stabilising(REPRO_A, REPRO_B, REPRO_R, P)
    for method in ("hamiltonian", "scipy"):
        P = solve_care(REPRO_A, REPRO_B, REPRO_Q, REPRO_R, method=method)
        assert is_stabilising(REPRO_A, REPRO_B, REPRO_R, P)
        # the problem is ill-conditioned: scipy's own answer is good to about 1e-4 (a
        # 50-digit reference in test_nearly_uncontrollable_problem_against_high_precision)
        assert rel(P, P_ref) < 2e-4


def test_nearly_uncontrollable_problem_against_high_precision():
    mpmath = pytest.importorskip("mpmath")
    with mpmath.workdps(50):
        A, B, Q = (mpmath.matrix(M.tolist()) for M in (REPRO_A, REPRO_B, REPRO_Q))
        S = B * B.T / mpmath.mpf(REPRO_R[0, 0])
        H = mpmath.matrix(4, 4)
        for i in range(2):
            for j in range(2):
                H[i, j], H[i, j + 2], H[i + 2, j], H[i + 2, j + 2] = A[i, j], -S[i, j], -Q[i, j], -A[j, i]
        E, V = mpmath.eig(H)
        cols = [k for k in range(4) if mpmath.re(E[k]) < 0]
        V1 = mpmath.matrix([[V[i, k] for k in cols] for i in range(2)])
        V2 = mpmath.matrix([[V[i + 2, k] for k in cols] for i in range(2)])
        P_exact = V2 * mpmath.inverse(V1)
        P_ref = np.array([[float(mpmath.re(P_exact[i, j])) for j in range(2)] for i in range(2)])
    # P ~ 1e11 and ill-conditioned: float64 Newton-Kleinman iterates wander at ~1e-5 around P_ref, and
    # scipy's answer, which every path may fall back on, has been off by a few 1e-5 to 1.1e-4 (scipy 1.17), by release
    for method in ("auto", "hamiltonian", "scipy"):
        assert rel(solve_care(REPRO_A, REPRO_B, REPRO_Q, REPRO_R, method=method), P_ref) < 5e-4


def test_nearly_uncontrollable_random_problems_raise_only_riccati_error():
    # B almost along an eigenvector of an unstable A: every solver path either returns a
    # stabilising P or raises RiccatiError, never another LinAlgError
    rng = np.random.default_rng(11)
    for _ in range(150):
        n = int(rng.integers(2, 5))
        A = rng.standard_normal((n, n)) + 0.5 * np.eye(n)
        w, V = np.linalg.eig(A)
        k = int(np.argmax(w.real))
        v = np.real(V[:, k]) if abs(w[k].imag) < 1e-12 else rng.standard_normal(n)
        B = (v + 10.0 ** rng.uniform(-9, -3) * rng.standard_normal(n)).reshape(n, 1)
        M = rng.standard_normal((n, n))
        Q, R = M @ M.T + 0.1 * np.eye(n), np.eye(1) * rng.uniform(0.1, 2.0)
        for method in ("auto", "hamiltonian", "scipy"):
            try:
                P = solve_care(A, B, Q, R, method=method)
            except RiccatiError:
                continue
            assert np.all(np.isfinite(P)) and is_stabilising(A, B, R, P)


def test_badly_scaled_problems_have_no_false_riccati_error():
    """Regression: with entries of scales 1e-6..1e6 the Hamiltonian path raised RiccatiError
    where scipy finds a stabilising solution (about 4% of such problems)."""
    rng = np.random.default_rng(0)
    solved = 0
    for _ in range(400):
        n = int(rng.integers(2, 7))
        m = int(rng.integers(1, n + 1))
        ea, eb, eq, er = 10.0 ** rng.uniform(-6, 6, 4)
        A = ea * rng.standard_normal((n, n))
        B = eb * rng.standard_normal((n, m))
        M = rng.standard_normal((n, n))
        Q = eq * (M @ M.T + 0.1 * np.eye(n))
        R = er * rng.uniform(0.1, 2.0) * np.eye(m)
        P_ref = scipy_stabilising(A, B, Q, R)
        if P_ref is None:
            continue
        P = solve_care(A, B, Q, R)  # no RiccatiError
        assert is_stabilising(A, B, R, P)
        assert scaled_care_residual(A, B, Q, R, P) <= 10.0 * scaled_care_residual(A, B, Q, R, P_ref) + 1e-15
        solved += 1
    assert solved > 300


def test_badly_scaled_hamiltonian_problems_are_as_accurate_as_scipy():
    """Regression: n = 6, |A| ~ 0.03, |B| ~ 1e3, R = 1e-3: the Hamiltonian answer was wrong in the
    third digit (its residual 9e-4 against scipy's 1e-8)."""
    rng = np.random.default_rng(1)
    for _ in range(40):
        n, m = 6, int(rng.integers(1, 4))
        A = 0.03 * rng.standard_normal((n, n))
        B = 1e3 * rng.standard_normal((n, m))
        M = rng.standard_normal((n, n))
        Q, R = M @ M.T + 0.1 * np.eye(n), 1e-3 * np.eye(m)
        P_ref = solve_continuous_are(A, B, Q, R)
        for method in ("auto", "hamiltonian"):
            P = solve_care(A, B, Q, R, method=method)
            assert np.linalg.norm(P - P_ref) <= 1e-8 * np.linalg.norm(P_ref)
            res, res_ref = (np.abs(care_residual(A, B, Q, R, X)).max() for X in (P, P_ref))
            assert res <= 10.0 * res_ref + 1e-12


def test_no_stabilising_solution_raises():
    A_unstable = np.array([[0.0, 1.0], [1.0, 0.0]])
    with pytest.raises(RiccatiError, match="no stabilising solution"):
        solve_care(A_unstable, np.zeros((2, 1)), np.eye(2), 1.0)
    for method in ("auto", "hamiltonian", "scipy"):
        with pytest.raises(RiccatiError, match="no stabilising solution"):
            solve_care(np.diag([1.0, -1.0]), np.array([[0.0], [1.0]]), np.eye(2), 1.0, method=method)
        with pytest.raises(RiccatiError, match="no stabilising solution"):
            solve_care(np.diag([1.0, -1.0, -2.0]), np.array([[0.0], [1.0], [1.0]]), np.eye(3), 1.0, method=method)
    # marginal: a pole on the imaginary axis that Q does not see
    with pytest.raises(RiccatiError):
        solve_care(np.array([[0.0, 1.0], [0.0, -1.0]]), np.zeros((2, 1)), np.zeros((2, 2)), 1.0)
    with pytest.raises(RiccatiError):
        lqr_gain(np.diag([0.0, -1.0, -2.0]), np.array([[0.0], [1.0], [1.0]]), np.zeros((3, 3)), 1.0)
    assert issubclass(RiccatiError, np.linalg.LinAlgError)


def test_b_to_zero_limit_is_the_lyapunov_solution():
    m = VanDerPolModel()
    x = np.array([0.0, 0.4])
    A, B = m.A(x), m.B(x)
    P = solve_care(A, B, m.Q, m.R)
    # B = 0: A'P + PA + Q = 0
    np.testing.assert_allclose(A.T @ P + P @ A + m.Q, 0.0, atol=1e-14)
    for eps in (1e-4, 1e-8, 1e-12):
        P_eps = solve_care(A, B + np.array([[0.0], [eps]]), m.Q, m.R)
        assert np.all(np.isfinite(P_eps))
        np.testing.assert_allclose(P_eps, P, rtol=10 * eps)
    np.testing.assert_allclose(P, solve_continuous_are(A, np.array([[0.0], [1e-9]]), m.Q, m.R), rtol=1e-6)
    K, _ = lqr_gain(A, B, m.Q, m.R)
    np.testing.assert_array_equal(K, 0.0)
    # the array closed form takes the same limit
    p1, p2, p3 = companion_care(A[1, 0], A[1, 1], 0.0, 1.0, 0.0, 1.0)
    np.testing.assert_allclose([[p1, p2], [p2, p3]], P, rtol=1e-14)


def test_paper_models_solve_along_the_state_space():
    rng = np.random.default_rng(7)
    for m in (PendulumModel(), VanDerPolModel()):
        x = m.x_target + rng.uniform(-2, 2, (500, 2))
        x[:5, 0] = m.x_target[0]  # includes the uncontrollable points of Van der Pol
        A, B = m.A(x), m.B(x)
        # B vanishes only at x1 = 0 (Van der Pol), where A is Hurwitz: stabilisable everywhere
        s = B[:, 1, 0] ** 2 / m.R[0, 0]
        p1, p2, p3 = companion_care(A[:, 1, 0], A[:, 1, 1], s, m.Q[0, 0], m.Q[0, 1], m.Q[1, 1])
        P = np.stack([np.stack([p1, p2], -1), np.stack([p2, p3], -1)], -2)
        assert np.abs(care_residual(A, B, m.Q, m.R, P)).max() < 1e-9 * np.abs(P).max()
        for i in range(0, 500, 50):
            np.testing.assert_allclose(P[i], solve_care(A[i], B[i], m.Q, m.R), rtol=1e-14)
            K, _ = lqr_gain(A[i], B[i], m.Q, m.R)
            assert np.all(np.isfinite(K))


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.full((2, 2), np.nan), np.ones((2, 1)), np.eye(2), 1.0), "A must be finite"),
        ((np.eye(2), np.ones((3, 1)), np.eye(2), 1.0), r"B must have shape \(2, m\)"),
        ((np.eye(2), np.ones((2, 1)), -np.eye(2), 1.0), "Q must be positive semi-definite"),
        ((np.eye(2), np.ones((2, 1)), np.eye(2), 0.0), "R must be positive definite"),
        ((np.ones((2, 3)), np.ones((2, 1)), np.eye(2), 1.0), "A must be a square"),
    ],
)
def test_bad_input_is_named(args, match):
    with pytest.raises(ValueError, match=match):
        solve_care(*args)
    with pytest.raises(ValueError, match="method must be one of"):
        solve_care(np.eye(2), np.ones((2, 1)), np.eye(2), 1.0, method="schur")


def test_quadrature_built_companion_models_take_the_closed_form():
    m = ODEModel(lambda x, u: np.array([x[1], -np.sin(x[0]) - 0.3 * x[1] + u[0]]), lambda x: x[:1],
                 n_state=2, n_action=1, n_obs=1)
    x = np.array([1.2, -0.4])
    A, B = m.A(x), m.B(x)
    P = solve_care(A, B, np.eye(2), 0.1, method="companion")  # the pattern is recognised to rounding
    np.testing.assert_allclose(P, solve_continuous_are(A, B, np.eye(2), 0.1), rtol=1e-12)
    np.testing.assert_array_equal(solve_care(A, B, np.eye(2), 0.1), P)
    with pytest.raises(ValueError, match="method='companion' needs"):
        solve_care(A + np.array([[1e-9, 0.0], [0.0, 0.0]]), B, np.eye(2), 0.1, method="companion")


@given(
    a=st.floats(-20, 20), c=st.floats(-20, 20), b=st.floats(0.05, 10), q1=st.floats(0, 50), q2=st.floats(0.01, 50),
    r=st.floats(0.01, 10),
)
@settings(max_examples=300, deadline=None)
def test_closed_form_is_a_stabilising_solution_property(a, c, b, q1, q2, r):
    A, B = np.array([[0.0, 1.0], [a, c]]), np.array([[0.0], [b]])
    Q, R = np.diag([q1, q2]), np.array([[r]])
    try:
        P = solve_care(A, B, Q, R)
    except RiccatiError:
        # only where a closed-loop pole would sit (numerically) on the imaginary axis: the pole is
        # -sqrt(a^2 + q1 b^2 / r), so a ~ 0 and q1 ~ 0
        assert abs(a) < 1e-12 and q1 * b * b / r < 1e-24
        return
    assert np.abs(care_residual(A, B, Q, R, P)).max() <= 1e-9 * max(1.0, np.abs(P).max())
    assert is_stabilising(A, B, R, P)
    assert np.all(np.linalg.eigvalsh(P) >= -1e-9 * np.abs(P).max())


# ------------------------------------------------------------------ discrete-time Riccati
def test_solve_dare_matches_scipy_and_python_control() -> None:
    rng = np.random.default_rng(11)
    for _ in range(50):
        n, m = int(rng.integers(1, 5)), int(rng.integers(1, 3))
        A, B = rng.normal(size=(n, n)), rng.normal(size=(n, m))
        M = rng.normal(size=(n, n))
        Q, R = M @ M.T + 0.1 * np.eye(n), np.diag(rng.uniform(0.1, 2.0, m))
        P = solve_dare(A, B, Q, R)
        np.testing.assert_allclose(P, solve_discrete_are(A, B, Q, R), rtol=1e-9, atol=1e-12)
        K, P2 = dlqr_gain(A, B, Q, R)
        K_ref, P_ref, _ = control.dlqr(A, B, Q, R)
        np.testing.assert_allclose(K, K_ref, rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(P2, P_ref, rtol=1e-7, atol=1e-10)
        assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1.0


def test_discrete_kalman_gain_is_the_dual_dare() -> None:
    A, C = np.array([[1.0, 0.1], [0.3, 1.0]]), np.array([[1.0, 0.0]])
    Q, R = np.diag([1e-4, 1e-3]), np.array([[0.01]])
    K, P = discrete_kalman_gain(A, C, Q, R)
    P_ref = solve_discrete_are(A.T, C.T, Q, R)
    np.testing.assert_allclose(P, P_ref, rtol=1e-10)
    np.testing.assert_allclose(K, P_ref @ C.T @ np.linalg.inv(C @ P_ref @ C.T + R), rtol=1e-10)


def test_solve_dare_raises_without_a_stabilising_solution() -> None:
    A, B = np.diag([2.0, 0.5]), np.array([[0.0], [1.0]])  # the mode at 2 is unstable and not controllable
    with pytest.raises(RiccatiError, match="discrete Riccati"):
        solve_dare(A, B, np.eye(2), 1.0)
    with pytest.raises(RiccatiError):
        dlqr_gain(A, B, np.eye(2), 1.0)
    with pytest.raises(RiccatiError):
        discrete_kalman_gain(A.T, B.T, np.eye(2), 1.0)


@pytest.mark.parametrize(("args", "name"), [
    ((np.ones((2, 3)), np.ones((2, 1)), np.eye(2), 1.0), "A"),
    ((np.eye(2), np.ones((3, 1)), np.eye(2), 1.0), "B"),
    ((np.eye(2), np.ones((2, 1)), -np.eye(2), 1.0), "Q"),
    ((np.eye(2), np.ones((2, 1)), np.eye(2), 0.0), "R"),
    ((np.full((2, 2), np.nan), np.ones((2, 1)), np.eye(2), 1.0), "A"),
])
def test_solve_dare_validates(args: tuple, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        solve_dare(*args)
