"""Riccati solvers: agreement with scipy and python-control, residuals, stability, failure handling."""

from __future__ import annotations

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_continuous_are

from sdre_gym.models import PendulumModel, VanDerPolModel
from sdre_gym.riccati import (
    RiccatiError,
    care_residual,
    companion_care,
    companion_care_scalar,
    is_controllable,
    is_observable,
    kalman_gain,
    kalman_gain_batch,
    lqr_gain,
    lqr_gain_batch,
    solve_care,
    solve_care_batch,
)

N_CASES = 1000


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


def assert_stabilising(A, B, R, P):
    K = np.linalg.solve(R, B.T @ P)
    assert np.all(np.linalg.eigvals(A - B @ K).real < 0)


def test_companion_closed_form_agrees_with_scipy():
    rng = np.random.default_rng(0)
    for _ in range(N_CASES):
        A, B, Q, R = random_companion(rng)
        P = solve_care(A, B, Q, R)
        assert rel(P, solve_continuous_are(A, B, Q, R)) < 1e-9
        assert np.abs(care_residual(A, B, Q, R, P)).max() < 1e-9 * max(1.0, np.abs(P).max())
        assert_stabilising(A, B, R, P)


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
        assert_stabilising(A, B, R, P)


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


@pytest.mark.parametrize("n,m", [(2, 1), (3, 1), (3, 2), (4, 2), (6, 3)])
def test_hamiltonian_path_agrees_with_scipy(n, m):
    rng = np.random.default_rng(n * 10 + m)
    for _ in range(N_CASES // 5):
        A, B, Q, R = random_dense(rng, n, m)
        P = solve_care(A, B, Q, R, method="hamiltonian")
        assert rel(P, solve_continuous_are(A, B, Q, R)) < 1e-9
        assert np.abs(care_residual(A, B, Q, R, P)).max() < 1e-9 * max(1.0, np.abs(P).max())
        assert_stabilising(A, B, R, P)


def test_general_path_for_large_systems():
    rng = np.random.default_rng(3)
    A, B, Q, R = random_dense(rng, 8, 2)
    P = solve_care(A, B, Q, R)
    np.testing.assert_allclose(P, solve_continuous_are(A, B, Q, R), rtol=1e-10)
    assert_stabilising(A, B, R, P)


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


def test_no_stabilising_solution_raises():
    A_unstable = np.array([[0.0, 1.0], [1.0, 0.0]])
    with pytest.raises(RiccatiError, match="no stabilising solution"):
        solve_care(A_unstable, np.zeros((2, 1)), np.eye(2), 1.0)
    for method in ("hamiltonian", "scipy"):
        with pytest.raises(RiccatiError, match="no stabilising solution"):
            solve_care(np.diag([1.0, -1.0]), np.array([[0.0], [1.0]]), np.eye(2), 1.0, method=method)
    # marginal: a pole on the imaginary axis that Q does not see
    with pytest.raises(RiccatiError):
        solve_care(np.array([[0.0, 1.0], [0.0, -1.0]]), np.zeros((2, 1)), np.zeros((2, 2)), 1.0)
    with pytest.raises(RiccatiError, match="batch index 1"):
        solve_care_batch(np.stack([np.diag([-1.0, -2.0]), np.diag([1.0, -1.0])]),
                         np.tile([[0.0], [1.0]], (2, 1, 1)), np.eye(2), 1.0)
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
    # vectorised closed form takes the same limit
    p1, p2, p3 = companion_care(A[1, 0], A[1, 1], 0.0, 1.0, 0.0, 1.0)
    np.testing.assert_allclose([[p1, p2], [p2, p3]], P, rtol=1e-14)


def test_scalar_and_vector_closed_forms_agree():
    rng = np.random.default_rng(5)
    a, c = rng.standard_normal((2, 100)) * 2
    s = rng.uniform(0.0, 5.0, 100)
    s[a > 0] += 0.1
    s[c > 0] += 0.1
    vec = np.stack(companion_care(a, c, s, 1.0, 0.2, 2.0))
    sca = np.array([companion_care_scalar(a[i], c[i], s[i], 1.0, 0.2, 2.0) for i in range(100)]).T
    np.testing.assert_allclose(vec, sca, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("method", ["auto", "hamiltonian", "scipy"])
def test_batched_equals_single(method):
    rng = np.random.default_rng(6)
    cases = [random_companion(rng) for _ in range(20)]
    A = np.stack([c[0] for c in cases])
    B = np.stack([c[1] for c in cases])
    Q, R = cases[0][2], cases[0][3]
    P = solve_care_batch(A, B, Q, R, method=method)
    K, _ = lqr_gain_batch(A, B, Q, R, method=method)
    for i in range(20):
        np.testing.assert_allclose(P[i], solve_care(A[i], B[i], Q, R), rtol=1e-9)
        np.testing.assert_allclose(K[i], lqr_gain(A[i], B[i], Q, R)[0], rtol=1e-9)
    C = np.array([[1.0, 0.0]])
    L, S = kalman_gain_batch(A, C, Q, R)
    for i in range(20):
        np.testing.assert_allclose(L[i], kalman_gain(A[i], C, Q, R)[0], rtol=1e-12)


def test_paper_models_solve_along_the_state_space():
    rng = np.random.default_rng(7)
    for m in (PendulumModel(), VanDerPolModel()):
        x = m.x_target + rng.uniform(-2, 2, (500, 2))
        x[:5, 0] = m.x_target[0]  # includes the uncontrollable points of Van der Pol
        A, B = m.A(x), m.B(x)
        # B vanishes only at x1 = 0 (Van der Pol), where A is Hurwitz: stabilisable everywhere
        K, P = lqr_gain_batch(A, B, m.Q, m.R)
        assert np.all(np.isfinite(K))
        assert np.abs(care_residual(A, B, m.Q, m.R, P)).max() < 1e-9 * np.abs(P).max()


def test_rank_tests_use_a_scaled_tolerance():
    m = VanDerPolModel()
    A = m.A(np.array([0.0, 0.0]))
    assert not is_controllable(A, m.B(np.array([0.0, 0.0])))
    assert not is_controllable(A, m.B(np.array([1e-12, 0.0])))
    assert is_controllable(A, m.B(np.array([1e-3, 0.0])))
    # the same pair scaled by 1e6 keeps its answer
    assert is_controllable(1e6 * A, 1e6 * m.B(np.array([0.5, 0.0])))
    assert is_observable(A, m.C(np.zeros(2)))
    assert not is_observable(np.diag([-1.0, -2.0]), np.array([[1.0, 0.0]]))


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


def test_quadrature_built_companion_models_take_the_closed_form():
    from sdre_gym.models import ODEModel
    from sdre_gym.riccati import _is_companion

    m = ODEModel(lambda x, u: np.array([x[1], -np.sin(x[0]) - 0.3 * x[1] + u[0]]), lambda x: x[:1],
                 n_state=2, n_action=1, n_obs=1)
    x = np.array([1.2, -0.4])
    A, B = m.A(x), m.B(x)
    assert _is_companion(A, B)
    P = solve_care(A, B, np.eye(2), 0.1)
    np.testing.assert_allclose(P, solve_continuous_are(A, B, np.eye(2), 0.1), rtol=1e-12)
    assert not _is_companion(A + np.array([[1e-9, 0.0], [0.0, 0.0]]), B)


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
    assert_stabilising(A, B, R, P)
    assert np.all(np.linalg.eigvalsh(P) >= -1e-9 * np.abs(P).max())
