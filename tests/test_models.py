"""Models: SDC factorisation exactness, Jacobians, batching, validation."""

from __future__ import annotations

import numpy as np
import pytest

from sdre_gym.models import ConvexCombinationModel, ODEModel, PendulumModel, VanDerPolModel, numerical_jacobian


def pendulum_f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The paper's pendulum written out independently of PendulumModel."""
    m, l, k, g = 0.5, 1.5, 0.5, 9.81
    return np.array([x[1], (-m * g * np.sin(x[0]) - k * l * x[1] + u[0] / l) / (m * l)])


def duffing_f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return np.array([x[1], -x[0] - 0.3 * x[0] ** 3 - 0.2 * x[1] + (1.0 + 0.5 * x[0] ** 2) * u[0]])


def make_ode_pendulum(**kw) -> ODEModel:
    return ODEModel(pendulum_f, lambda x: x[:1], n_state=2, n_action=1, n_obs=1, x_target=[np.pi, 0.0], **kw)


def make_ode_duffing(**kw) -> ODEModel:
    return ODEModel(duffing_f, lambda x: np.array([x[0] + 0.1 * x[0] ** 3]), n_state=2, n_action=1, n_obs=1, **kw)


MODELS = {
    "pendulum": PendulumModel,
    "vanderpol": VanDerPolModel,
    "ode-pendulum": make_ode_pendulum,
    "ode-duffing": make_ode_duffing,
    "ode-duffing-central": lambda: make_ode_duffing(diff="central"),
    "convex": lambda: ConvexCombinationModel(PendulumModel(), make_ode_pendulum(), 0.3),
}


@pytest.fixture(params=sorted(MODELS))
def model(request):
    return MODELS[request.param]()


def random_states(model, rng, n=200, scale=2.0):
    return model.x_target + scale * rng.standard_normal((n, model.n_state))


def test_sdc_factorisation_is_exact(model):
    rng = np.random.default_rng(0)
    x = random_states(model, rng)
    u = rng.standard_normal((x.shape[0], model.n_action))
    lhs = np.einsum("nij,nj->ni", model.A(x), x - model.x_target) + np.einsum("nij,nj->ni", model.B(x), u)
    rhs = model.f(x, u)
    tol = 1e-7 if getattr(model, "diff", "") == "central" else 1e-10
    np.testing.assert_allclose(lhs, rhs, atol=tol * (1 + np.abs(rhs).max()))
    np.testing.assert_allclose(model.sdc_residual(x, u), 0.0, atol=tol * (1 + np.abs(rhs).max()))


def test_output_factorisation_is_exact(model):
    rng = np.random.default_rng(1)
    x = random_states(model, rng)
    lhs = model.h(model.x_target)[None] + np.einsum("npi,ni->np", model.C(x), x - model.x_target)
    tol = 1e-7 if getattr(model, "diff", "") == "central" else 1e-10
    np.testing.assert_allclose(lhs, model.h(x), atol=tol)


def test_jacobians_match_finite_differences(model):
    rng = np.random.default_rng(2)
    for x in random_states(model, rng, n=10):
        u = rng.standard_normal(model.n_action)
        jx = numerical_jacobian(lambda z, u=u: model.f(z, u), x, method="central")
        ju = numerical_jacobian(lambda v, x=x: model.f(x, v), u, method="central")
        jh = numerical_jacobian(model.h, x, method="central")
        np.testing.assert_allclose(model.jac_x(x, u), jx, atol=1e-6)
        np.testing.assert_allclose(model.jac_u(x, u), ju, atol=1e-6)
        np.testing.assert_allclose(model.jac_h(x), jh, atol=1e-6)


def test_batch_equals_single(model):
    rng = np.random.default_rng(3)
    x = random_states(model, rng, n=7)
    u = rng.standard_normal((7, model.n_action))
    for name, args_b in {
        "f": (x, u), "h": (x,), "A": (x,), "B": (x,), "C": (x,), "jac_x": (x, u), "jac_u": (x, u),
        "jac_h": (x,), "flow": (x, u),
    }.items():
        fn = getattr(model, name)
        batch = fn(*args_b)
        single = np.stack([fn(*(a[i] for a in args_b)) for i in range(7)])
        np.testing.assert_allclose(batch, single, rtol=1e-13, atol=1e-13, err_msg=name)


def test_builtin_models_agree_with_constructed_ones():
    rng = np.random.default_rng(4)
    builtin, built = PendulumModel(), make_ode_pendulum()
    x = random_states(builtin, rng, n=50)
    u = rng.standard_normal((50, 1))
    np.testing.assert_allclose(built.f(x, u), builtin.f(x, u), atol=1e-12)
    np.testing.assert_allclose(built.A(x), builtin.A(x), atol=1e-10)  # same integral factorisation
    np.testing.assert_allclose(built.jac_x(x, u), builtin.jac_x(x, u), atol=1e-12)  # complex step


def test_pendulum_sdc_is_smooth_at_target():
    m = PendulumModel()
    A0 = m.A(m.x_target)
    np.testing.assert_allclose(A0, m.jac_x(m.x_target, np.zeros(1)), atol=1e-15)
    assert np.all(np.isfinite(m.A(np.array([np.pi + 1e-300, 0.0]))))


def test_vanderpol_input_vanishes_at_x1_zero():
    m = VanDerPolModel()
    assert np.all(m.B(np.array([0.0, 0.7])) == 0.0)
    assert np.all(np.linalg.eigvals(m.A(np.array([0.0, 0.7]))).real < 0)  # Hurwitz for |x1| < 1


def test_rk4_flow_is_fourth_order():
    m = VanDerPolModel()
    x0, u = np.array([1.0, 1.0]), np.array([0.3])
    ref = m.flow(x0, u, dt=0.2, substeps=256)
    errs = [np.abs(m.flow(x0, u, dt=0.2, substeps=k) - ref).max() for k in (2, 4)]
    assert 12 < errs[0] / errs[1] < 20  # ~2^4


def test_convex_combination_weights():
    base, other = PendulumModel(), make_ode_pendulum()
    x = np.array([[np.pi + 0.8, 0.3]])
    A_mix = ConvexCombinationModel(base, lambda z: 2.0 * base.A(z), 0.25).A(x)
    np.testing.assert_allclose(A_mix, 0.25 * base.A(x) + 0.75 * 2.0 * base.A(x))
    with pytest.raises(ValueError, match="alpha"):
        ConvexCombinationModel(base, other, 1.5)


@pytest.mark.parametrize(
    ("cls", "kwargs", "match"),
    [
        (PendulumModel, {"m": -1.0}, "m must be"),
        (PendulumModel, {"l": 0.0}, "l must be"),
        (PendulumModel, {"dt": -0.01}, r"dt must be finite and in \(0, inf\)"),
        (PendulumModel, {"dt": float("nan")}, "dt"),
        (PendulumModel, {"k": float("inf")}, "k must be"),
        (PendulumModel, {"process_cov": [[1.0, 0.0], [0.0, -1.0]]}, "process_cov must be positive semi-definite"),
        (PendulumModel, {"process_cov": [[1.0, 0.5], [0.0, 1.0]]}, "process_cov must be symmetric"),
        (PendulumModel, {"meas_cov": 0.0}, "meas_cov must be positive definite"),
        (PendulumModel, {"meas_cov": [[1.0, 0.0], [0.0, 1.0]]}, r"meas_cov must have shape \(1, 1\)"),
        (PendulumModel, {"R": -0.1}, "R must be positive definite"),
        (PendulumModel, {"Q": [1.0, np.nan]}, "Q must be finite"),
        (VanDerPolModel, {"mu": -0.7}, "mu must be"),
        (VanDerPolModel, {"substeps": 0}, "substeps"),
        (VanDerPolModel, {"max_action": 0.0}, "max_action"),
    ],
)
def test_bad_parameters_are_named(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls(**kwargs)


def test_every_parameter_is_overridable():
    m = PendulumModel(m=0.7, l=1.2, k=0.1, g=9.0, dt=0.02, Q=[1.0, 2.0], R=0.5, process_cov=0.04, meas_cov=0.02)
    assert (m.m, m.l, m.k, m.g, m.dt) == (0.7, 1.2, 0.1, 9.0, 0.02)
    np.testing.assert_array_equal(m.Q, np.diag([1.0, 2.0]))
    np.testing.assert_array_equal(m.process_cov, [[0.04, 0.0], [0.0, 0.04]])
    np.testing.assert_array_equal(m.meas_cov, [[0.02]])


def test_paper_noise_defaults_are_standard_deviations():
    for m in (PendulumModel(), VanDerPolModel()):
        np.testing.assert_array_equal(m.process_cov, 0.01 * np.eye(2))
        np.testing.assert_array_equal(m.meas_cov, [[0.01]])


def test_ode_model_rejects_non_equilibrium_target():
    with pytest.raises(ValueError, match="f\\(x_target, 0\\) must be 0"):
        ODEModel(pendulum_f, lambda x: x[:1], n_state=2, n_action=1, n_obs=1, x_target=[1.0, 0.0])
    with pytest.raises(ValueError, match="n_quad"):
        make_ode_pendulum(n_quad=0)
    with pytest.raises(ValueError, match=r"f\(x, u\) must return shape"):
        ODEModel(lambda x, u: x[:1] * 0, lambda x: x[:1], n_state=2, n_action=1, n_obs=1)


def test_complex_step_falls_back_to_central_differences():
    def real_only(x, u):
        x = np.asarray(x, dtype=np.float64)  # drops the imaginary part
        return np.array([x[1], -np.sin(x[0]) + u[0]])

    m = ODEModel(real_only, lambda x: x[:1], n_state=2, n_action=1, n_obs=1)
    x = np.array([0.4, -0.2])
    np.testing.assert_allclose(m.jac_x(x, np.zeros(1)), [[0, 1], [-np.cos(0.4), 0]], atol=1e-8)


@pytest.mark.parametrize("cls", [PendulumModel, VanDerPolModel])
def test_declared_companion_form_holds_for_every_state(cls):
    m = cls()
    rows = m.rows()
    assert rows.jit and rows.companion
    rng = np.random.default_rng(8)
    x = random_states(m, rng, n=50)
    x[0, 0] = m.x_target[0]
    A, B, C = m.A(x), m.B(x), m.C(x)
    np.testing.assert_array_equal(A[:, 0, 0], 0.0)
    np.testing.assert_array_equal(A[:, 0, 1], 1.0)
    np.testing.assert_array_equal(B[:, 0, 0], 0.0)
    np.testing.assert_array_equal(C[:, 0, 1], 0.0)


@pytest.mark.parametrize("cls", [PendulumModel, VanDerPolModel])
def test_compiled_rows_and_the_same_rows_run_as_python_agree(cls):
    """One implementation, two ways to run it: the compiled kernels and the plain-Python run of the
    very same row functions and flow give the same numbers."""
    from sdre_gym.kernels import ModelRows, rows_kernels

    m = cls()
    rows = m.rows()
    py = ModelRows(*(fn.py_func for fn in (rows.f, rows.h, rows.sdc, rows.jac)), rows.params, jit=False)
    rng = np.random.default_rng(2)
    X = random_states(m, rng, n=20)
    U = rng.normal(size=(20, 1))
    P = rows.params.reshape(1, -1)
    out_jit, out_py = np.empty_like(X), np.empty_like(X)
    rows_kernels(rows)[4](X, U, P, m.dt / 3, 3, out_jit)
    rows_kernels(py)[4](X, U, P, m.dt / 3, 3, out_py)
    for j in range(4):  # f, h, sdc, jac: the numpy methods come from the compiled rows
        assert rows_kernels(py)[j] is not rows_kernels(rows)[j]
    np.testing.assert_allclose(out_jit, out_py, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(m.flow(X, U, substeps=3), out_jit, rtol=0, atol=0)


def test_models_pickle_without_their_compiled_rows():
    import pickle

    m = PendulumModel(m=0.7)
    x = np.array([np.pi + 0.3, 0.1])
    before = m.f(x, np.array([0.5]))
    clone = pickle.loads(pickle.dumps(m))
    assert "_rows" not in vars(clone)
    np.testing.assert_array_equal(clone.f(x, np.array([0.5])), before)
    assert clone.rows().params.tolist() == m.rows().params.tolist()


def test_pendulum_sdc_at_the_upright_is_exactly_g_over_l():
    m = PendulumModel()
    x = np.array([[np.pi, 0.3], [np.pi + 1e-300, 0.0], [np.pi + 0.7, 1.0]])
    A = m.A(x)
    assert A[0, 1, 0] == A[1, 1, 0] == m.g / m.l
    assert A[2, 1, 0] == pytest.approx(m.g / m.l * np.sin(0.7) / 0.7, rel=1e-15)
    assert np.isnan(m.A(np.array([[np.nan, 0.0]]))[0, 1, 0])  # a NaN state stays NaN


def test_a_subclass_that_redefines_a_numpy_method_runs_on_it():
    """Compiled rows describe the class that defined them; a subclass with its own ``A`` (or ``f``, ...)
    gets rows that call its methods, so the simulator and the filters see what the user wrote."""

    class Stiffer(PendulumModel):
        def A(self, x):
            out = PendulumModel().A(x)
            out[..., 1, 0] *= 2.0
            return out

    s, m = Stiffer(), PendulumModel()
    assert not s.rows().jit and m.rows().jit
    x = np.array([np.pi + 0.3, 0.2])
    assert s.A(x)[1, 0] == pytest.approx(2.0 * m.A(x)[1, 0])
    A = np.empty((2, 2))
    s.rows().sdc(x, s.rows().params, A, np.empty((2, 1)), np.empty((1, 2)))
    assert A[1, 0] == pytest.approx(2.0 * m.A(x)[1, 0])
    np.testing.assert_allclose(s.flow(x, np.zeros(1)), m.flow(x, np.zeros(1)), rtol=1e-15)


def test_angle_residuals_wrap_and_means_are_circular():
    m = ODEModel(lambda x, u: np.array([x[1], -np.sin(x[0]) + u[0]]), lambda x: x[:1], n_state=2, n_action=1,
                 n_obs=1, angle_states=(0,), angle_outputs=[0])
    assert m.angle_states == (0,) and m.angle_outputs == (0,)
    np.testing.assert_allclose(m.residual_y(np.array([3.1]), np.array([-3.1])), [6.2 - 2 * np.pi])
    np.testing.assert_allclose(m.residual_x(np.array([-3.0, 1.0]), np.array([3.0, 0.5])), [2 * np.pi - 6.0, 0.5])
    assert m.residual_y(np.array([np.pi]), np.array([-np.pi]))[0] == pytest.approx(0.0)
    assert m.residual_y(np.array([0.0]), np.array([np.pi]))[0] == pytest.approx(np.pi)  # (-pi, pi]: +pi
    mean = m.mean_x(np.array([[3.1, 0.0], [-3.1, 1.0]]), np.array([0.5, 0.5]))
    np.testing.assert_allclose(mean, [np.pi, 0.5], atol=1e-12)
    plain = PendulumModel()
    np.testing.assert_array_equal(plain.residual_y(np.array([3.1]), np.array([-3.1])), [6.2])
    with pytest.raises(ValueError, match="angle_states"):
        ODEModel(lambda x, u: x * 0.0, lambda x: x[:1], n_state=2, n_action=1, n_obs=1, angle_states=(2,))


def test_a_nan_drift_at_the_target_is_an_error():
    with pytest.raises(ValueError, match="finite"):
        ODEModel(lambda x, u: np.array([np.nan, 0.0]), lambda x: x[:1], n_state=2, n_action=1, n_obs=1)
    with pytest.raises(ValueError, match="finite"):
        ODEModel(lambda x, u: np.zeros(2), lambda x: np.array([np.nan]), n_state=2, n_action=1, n_obs=1)


def test_user_model_mistakes_name_the_argument():
    with pytest.raises(ValueError, match=r"state_low must be a number or have shape \(2,\)"):
        ODEModel(lambda x, u: np.array([x[1], -x[0] + u[0]]), lambda x: x[:1], n_state=2, n_action=1, n_obs=1,
                 state_low=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="f must be control-affine"):
        ODEModel(lambda x, u: np.array([x[1], -x[0] + u[0] ** 2]), lambda x: x[:1], n_state=2, n_action=1, n_obs=1)
    with pytest.raises(ValueError, match=r"h\(x\) must return shape \(1,\)"):
        ODEModel(lambda x, u: np.array([x[1], -x[0] + u[0]]), lambda x: x, n_state=2, n_action=1, n_obs=1)


# ------------------------------------------------------- what a user passing bad numbers sees, through gym.make
def make(env_id: str, **kwargs):
    import gymnasium as gym

    import sdre_gym  # noqa: F401  (registers the envs)

    return gym.make(env_id, **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"m": 1e-300, "l": 1e-300}, ("m", "l")),  # 1/(m l^2) overflows: was ZeroDivisionError
        ({"l": 1e-300}, ("m", "l")),
        ({"m": 1e308}, ("m", "l")),  # m l^2 overflows: was OverflowError
        ({"m": 1e308, "l": 1e308}, ("m", "l")),
        ({"k": 1e308}, ("k", "m")),
        # the width of the action box or of the safe region overflows (was OverflowError on sample)
        ({"max_torque": 1e308}, ("max_torque",)),
        ({"max_angle_error": 1e308}, ("max_angle_error",)),
        ({"max_speed": 1e308}, ("max_speed",)),
        ({"env": "SDREVanDerPol-v0", "max_action": 1e308}, ("max_action",)),
        ({"env": "SDREVanDerPol-v0", "max_state": 1e308}, ("max_state",)),
        ({"env": "SDREVanDerPol-v0", "mu": 1e309}, ("mu",)),
    ],
)
def test_extreme_model_parameters_are_value_errors_that_name_them(kwargs, named):
    kwargs = dict(kwargs)
    with pytest.raises(ValueError) as exc:
        make(kwargs.pop("env", "SDREPendulum-v0"), **kwargs)
    for name in named:
        assert f"{name}=" in str(exc.value) or f"{name} must" in str(exc.value), str(exc.value)


def test_a_tiny_max_angle_error_blames_itself_not_state_low():
    with pytest.raises(ValueError, match="max_angle_error") as exc:
        make("SDREPendulum-v0", max_angle_error=1e-300)
    assert "state_low" not in str(exc.value)


def test_the_largest_finite_parameters_that_make_sense_still_build():
    env = make("SDREPendulum-v0", m=1e-300)  # 1/(m l^2) = 4e299 is finite: a valid (if extreme) model
    assert env.unwrapped.model.m == 1e-300
    from sdre_gym.validation import HALF_MAX

    for env in (make("SDREPendulum-v0", max_torque=HALF_MAX, max_angle_error=HALF_MAX, max_speed=HALF_MAX),
                make("SDREVanDerPol-v0", max_action=HALF_MAX, max_state=HALF_MAX)):
        env.reset(seed=0)
        for space in (env.action_space, env.observation_space):
            assert space.contains(space.sample())
    # a user model's bounds: a box too wide to sample names them; an infinite bound is unbounded, allowed
    with pytest.raises(ValueError, match="state_high - state_low must be finite"):
        ODEModel(lambda x, u: np.array([x[1], -x[0] + u[0]]), lambda x: x[:1], n_state=2, n_action=1, n_obs=1,
                 state_low=-1e308, state_high=1e308)
    with pytest.raises(ValueError, match="action_high - action_low must be finite"):
        ODEModel(lambda x, u: np.array([x[1], -x[0] + u[0]]), lambda x: x[:1], n_state=2, n_action=1, n_obs=1,
                 action_low=-1e308, action_high=1e308)
    ODEModel(lambda x, u: np.array([x[1], -x[0] + u[0]]), lambda x: x[:1], n_state=2, n_action=1, n_obs=1,
             state_low=-np.inf, state_high=np.inf)


@pytest.mark.parametrize("env_id", ["SDREPendulum-v0", "SDREVanDerPol-v0"])
@pytest.mark.parametrize("value", ["a", "2", float("nan"), float("inf"), None, 1.5, 1e300, True, 0, -1, [2]])
def test_an_integer_parameter_that_is_not_one_is_named(env_id, value):
    """substeps as a string, NaN, inf, None, a fraction, a bool or out of range: a ValueError naming it
    (``substeps=1e300`` was accepted as an integer and stalled ``step()``)."""
    with pytest.raises(ValueError, match=r"substeps must be an integer in \[1, 1000000\]"):
        make(env_id, substeps=value)
    model_cls = PendulumModel if env_id == "SDREPendulum-v0" else VanDerPolModel
    with pytest.raises(ValueError, match=r"substeps must be an integer in \[1, 1000000\]"):
        model_cls(substeps=value)  # the model checks it too, for users who build models directly


def test_integral_substeps_of_any_numeric_type_are_accepted():
    for value in (3, 3.0, np.int64(3), np.float64(3.0)):
        env = make("SDREPendulum-v0", substeps=value)
        assert env.unwrapped.model.substeps == 3 and type(env.unwrapped.model.substeps) is int
    model = PendulumModel()
    with pytest.raises(ValueError, match="substeps must be an integer"):
        model.flow(np.array([3.0, 0.0]), np.zeros(1), substeps=1e300)
    with pytest.raises(ValueError, match="dt must be finite"):
        model.flow(np.array([3.0, 0.0]), np.zeros(1), dt=float("nan"))
    np.testing.assert_array_equal(model.flow(np.array([3.0, 0.0]), np.zeros(1), substeps=2.0),
                                  model.flow(np.array([3.0, 0.0]), np.zeros(1), substeps=2))


@pytest.mark.parametrize("value", ["a", float("nan"), float("inf"), None, 1.5, 1e300])
def test_user_model_integer_arguments_are_named(value):
    from sdre_gym.models import DiscreteModel

    def f(x, u):
        return np.array([x[1], -x[0] + u[0]])

    def h(x):
        return x[:1]

    for name in ("n_state", "n_action", "n_obs", "n_quad"):
        kwargs = {"n_state": 2, "n_action": 1, "n_obs": 1, name: value}
        with pytest.raises(ValueError, match=f"{name} must be an integer in"):
            ODEModel(f, h, **kwargs)
    for name in ("n_state", "n_action", "n_obs"):
        kwargs = {"n_state": 2, "n_action": 1, "n_obs": 1, name: value}
        with pytest.raises(ValueError, match=f"{name} must be an integer in"):
            DiscreteModel(lambda x, u: x + 0.1 * f(x, u), h, **kwargs)
    with pytest.raises(ValueError, match="angle_states must be distinct integer indices"):
        ODEModel(f, h, n_state=2, n_action=1, n_obs=1, angle_states=(value,))
    assert ODEModel(f, h, n_state=2.0, n_action=1, n_obs=1, angle_states=(1.0,)).angle_states == (1,)
