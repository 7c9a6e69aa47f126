"""Model-based policies on the stable-baselines3 ``predict()`` interface: SDRE and LQR.

Both act on a *state estimate* (or the true state): the observation's first
``n`` components are read as the state, so an :class:`~sdre_gym.wrappers.EstimatedObservation`
observation with variances appended works too. SDRE control fed by the SDRE-KF
is the paper's nonlinear LQG.

The policy is computed once, by one kernel over a batch of states ``(N, n)`` (one
observation is a batch of one): :func:`sdre_policy_kernel` for SDRE control,
:func:`linear_policy` for LQR. For the paper systems (compiled companion-form rows)
the SDRE kernel is compiled and solves each state's Riccati equation in closed form
(:func:`sdre_gym.riccati.companion_care_row`); for any other model the same kernel
runs as Python and solves it with :func:`sdre_gym.riccati.lqr_gain`.

**Discrete-time models** (a :class:`~sdre_gym.models.DiscreteModel`, ``x_{k+1} = F(x_k, u_k)``
with ``F(x, u) - x* = A(x)(x - x*) + B(x) u``): the policies are the discrete SDRE and the
discrete LQR, ``u = -K (x - x*)`` with ``K = (R + B'PB)^{-1} B'PA`` and ``P`` the stabilising
solution of the discrete algebraic Riccati equation (:func:`sdre_gym.riccati.dlqr_gain`), at
the state's ``A(x), B(x)`` (SDRE) or at the map's Jacobians at the target (LQR and the
fallback gain). The same kernel runs, as Python.

Numerical trouble is handled on purpose and counted in ``diagnostics``:

``fallback_steps`` (SDRE)
    states where the Riccati equation has no stabilising solution (or its solution
    overflows): the policy applies the *fallback gain* there, the LQR gain of the
    linearisation at the target, or zero where that linearisation is not
    stabilisable either (Van der Pol with ``mu = 0``: ``B(x*) = 0`` and ``A(x*)`` has
    poles on the imaginary axis).
``overflow_steps``
    states so far from the target that ``-K (x - x*)`` overflows: the action is the
    bound on the side of the feedback's sign (computed in scaled arithmetic),
    whether or not ``clip`` is set.

No finite observation gives a non-finite action; a non-finite observation raises
``ValueError``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from sdre_gym.kernels import ModelRows, jit_if, kernel_factory, njit
from sdre_gym.models import SDCModel
from sdre_gym.riccati import RiccatiError, companion_care_row, dlqr_gain, lqr_gain
from sdre_gym.validation import check_covariance

__all__ = ["SDREAgent", "LQRAgent", "sdre_policy_kernel", "linear_policy", "feedback_row"]

#: the largest finite float: the saturated action where an action bound is infinite
_BIG = 1.7976931348623157e308


#: helpers called inside kernels' loops are inlined there (a call with array arguments
#: costs more than their arithmetic); they stay callable from Python
_inline = njit(inline="always")


# ------------------------------------------------------------------ model-independent helpers
@_inline
def _saturated(K, j, x, xt, lo, hi):  # pragma: no cover - compiled
    """The bound on the side of ``-K[j] (x - xt)`` where that product overflows.

    The sign is taken in scaled arithmetic: ``K[j] / max|K[j]|`` times
    ``(x/2 - xt/2) / max|x/2 - xt/2|`` cannot overflow. Exact cancellation gives ``0``
    (clipped to the bounds); an infinite bound gives the largest finite float.
    """
    n = xt.shape[0]
    sk = 0.0
    se = 0.0
    for k in range(n):
        sk = max(sk, abs(K[j, k]))
        se = max(se, abs(0.5 * x[k] - 0.5 * xt[k]))
    t = 0.0
    if sk > 0.0 and se > 0.0:
        for k in range(n):
            t -= (K[j, k] / sk) * ((0.5 * x[k] - 0.5 * xt[k]) / se)
    if t > 0.0:
        v = hi
    elif t < 0.0:
        v = lo
    else:
        v = min(max(0.0, lo), hi)
    if not math.isfinite(v):
        v = _BIG if v > 0.0 else -_BIG
    return v


@_inline
def feedback_row(K, x, xt, lo, hi, clip, u):  # pragma: no cover - compiled
    """State feedback ``u = -K (x - xt)`` of one state (paper eq. 3), clipped to ``[lo, hi]``.

    :param K: gain ``(m, n)``.
    :param x: state ``(n,)`` (finite).
    :param xt: target ``(n,)``.
    :param lo: action bounds ``(m,)``.
    :param hi: action bounds ``(m,)``.
    :param clip: clip to the bounds.
    :param u: output ``(m,)``.
    :returns: ``True`` where the product overflowed (then ``u`` is the bound on the side of
        its sign, see :func:`_saturated`).
    """
    n = xt.shape[0]
    over = False
    for j in range(K.shape[0]):
        v = 0.0
        for k in range(n):
            v -= K[j, k] * (x[k] - xt[k])
        if not math.isfinite(v):
            v = _saturated(K, j, x, xt, lo[j], hi[j])
            over = True
        elif clip:
            v = min(max(v, lo[j]), hi[j])
        u[j] = v
    return over


@njit
def _first_nonfinite(X, n):  # pragma: no cover - compiled
    """``1 + `` the first row of ``X[:, :n]`` with a NaN or inf, or 0."""
    for i in range(X.shape[0]):
        for k in range(n):
            if not math.isfinite(X[i, k]):
                return i + 1
    return 0


@njit
def linear_policy(X, K, xt, lo, hi, clip, U, counts):  # pragma: no cover - compiled
    """Fixed-gain feedback ``U[i] = -K (X[i, :n] - xt)`` over a batch ``X (N, >= n)``.

    :param counts: int64 ``(1,)``; ``counts[0]`` counts overflowed rows (see :func:`feedback_row`).
    :returns: ``1 +`` the first non-finite row (nothing written), or 0.
    """
    n = xt.shape[0]
    bad = _first_nonfinite(X, n)
    if bad:
        return bad
    for i in range(X.shape[0]):
        if feedback_row(K, X[i, :n], xt, lo, hi, clip, U[i]):
            counts[0] += 1
    return 0


@_inline
def _companion_gain(A, B, Q, R, K):  # pragma: no cover - compiled
    """SDRE gain ``K = r^{-1} b [p2, p3]`` of a companion-form state by the closed form.

    :returns: ``False`` where the Riccati equation has no stabilising solution or the gain
        is not finite (``K`` then untouched).
    """
    b = B[1, 0]
    r = R[0, 0]
    ok, _, _, p2, p3 = companion_care_row(A[1, 0], A[1, 1], b * b / r, Q[0, 0], Q[0, 1], Q[1, 1])
    if not ok:
        return False
    g = b / r
    k0 = g * p2
    k1 = g * p3
    if not (math.isfinite(k0) and math.isfinite(k1)):
        return False
    K[0, 0] = k0
    K[0, 1] = k1
    return True


def _general_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, K: np.ndarray) -> bool:
    """SDRE gain ``K = R^{-1} B' P`` of any model by :func:`~sdre_gym.riccati.lqr_gain` (Python).

    :returns: ``False`` where the SDC matrices are not finite or the Riccati equation has
        no stabilising solution (``K`` then untouched).
    """
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        return False
    try:
        gain, _ = lqr_gain(A, B, Q, R, validate=False)
    except RiccatiError:
        return False
    if not np.all(np.isfinite(gain)):
        return False
    K[:, :] = gain
    return True


def _discrete_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, K: np.ndarray) -> bool:
    """Discrete SDRE gain ``K = (R + B'PB)^{-1} B'PA`` of a map's SDC matrices by
    :func:`~sdre_gym.riccati.dlqr_gain` (Python).

    :returns: ``False`` where the SDC matrices are not finite or the discrete Riccati equation
        has no stabilising solution (``K`` then untouched).
    """
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        return False
    try:
        gain, _ = dlqr_gain(A, B, Q, R, validate=False)
    except (RiccatiError, ValueError):
        return False
    if not np.all(np.isfinite(gain)):
        return False
    K[:, :] = gain
    return True


@kernel_factory
def sdre_policy_kernel(rows: ModelRows, n: int, m: int, n_obs: int) -> Callable[..., int]:
    """The SDRE policy over a batch, for a model's rows.

    ``policy(X (N, >= n), P (Np, k), Q (n, n), R (m, m), xt (n,), Kfb (m, n), lo (m,), hi (m,),
    clip, U (N, m), Kout (N or 0, m, n), counts int64 (2,)) -> int``: for each state
    ``x = X[i, :n]`` the SDC matrices ``A(x), B(x)`` (paper eq. 1), the stabilising solution
    of ``A'P + PA - P B R^{-1} B' P + Q = 0`` (paper eq. 4) and
    ``U[i] = -R^{-1} B' P (x - xt)`` (paper eq. 3); the gain goes to ``Kout[i]`` when
    ``Kout`` has ``N`` rows. Where the equation has no stabilising solution the fallback gain
    ``Kfb`` is used (``counts[0] += 1``); an overflowed product counts in ``counts[1]``
    (see :func:`feedback_row`). Returns ``1 +`` the first row with a non-finite state
    (nothing written, nothing counted), else 0.

    Compiled for compiled companion-form rows (closed form :func:`_companion_gain`); plain
    Python otherwise (:func:`_general_gain`, which can call scipy). For a discrete-time model
    (``rows.discrete``) the discrete SDRE: ``P`` solves the discrete algebraic Riccati
    equation at ``A(x), B(x)`` and ``U[i] = -(R + B'PB)^{-1} B'PA (x - xt)``
    (:func:`_discrete_gain`, Python). The model's dimensions
    ``n``, ``m``, ``n_obs`` are options of the factory: compile-time constants of the kernel.
    """
    sdc = rows.sdc
    compiled = rows.jit and rows.companion and not rows.discrete
    if rows.discrete:
        gain = _discrete_gain
    else:
        gain = _companion_gain if rows.companion else _general_gain

    def policy(X, P, Q, R, xt, Kfb, lo, hi, clip, U, Kout, counts):  # pragma: no cover - compiled or run as is
        N = X.shape[0]
        bad = _first_nonfinite(X, n)
        if bad:
            return bad
        A = np.zeros((n, n))
        B = np.zeros((n, m))
        C = np.zeros((n_obs, n))
        K = np.zeros((m, n))
        x, u = np.empty(n), np.empty(m)  # each copy in local arrays (faster, compiled, than views of X and U)
        keep = Kout.shape[0] == N
        per_copy = P.shape[0] > 1
        prm = P[0]
        for i in range(N):
            if per_copy:
                prm = P[i]
            for k in range(n):
                x[k] = X[i, k]
            sdc(x, prm, A, B, C)
            if not gain(A, B, Q, R, K):
                K[:, :] = Kfb
                counts[0] += 1
            if keep:
                Kout[i, :, :] = K
            if feedback_row(K, x, xt, lo, hi, clip, u):
                counts[1] += 1
            for j in range(m):
                U[i, j] = u[j]
        return 0

    return jit_if(policy, compiled)


# ------------------------------------------------------------------------------ the policies
def _is_sb3_vec_env(env: Any) -> bool:
    """Whether ``env`` is a stable-baselines3 ``VecEnv`` (duck-typed: SB3 need not be installed)."""
    return all(hasattr(env, name) for name in ("step_async", "step_wait", "get_attr", "env_method"))


def _first_env(venv: Any) -> Any:
    """What carries the model of an SB3 ``VecEnv``: its innermost vec env when that exposes ``model``
    (:class:`agents.baselines.NativeVecEnv`), else its first env (``get_attr("unwrapped")``'s
    first answer, with that env's estimator wrapper found through ``get_attr("estimator")``)."""
    base = venv.unwrapped
    if getattr(base, "nominal_model", None) is not None or getattr(base, "model", None) is not None:
        return base
    first = base.get_attr("unwrapped", [0])[0]
    if isinstance(getattr(first, "model", None), SDCModel):
        return first
    try:
        estimator = base.get_attr("estimator", [0])[0]
    except AttributeError:
        estimator = None
    return _Holder(estimator)


class _Holder:
    """An object with an ``estimator`` attribute (for :func:`_model_of`)."""

    def __init__(self, estimator: Any) -> None:
        self.estimator = estimator


def _model_of(env: Any) -> SDCModel:
    """The model of ``env`` that a controller may know: ``env.unwrapped.nominal_model`` (the sdre-gym
    envs' nominal model, which is the truth unless ``nominal=`` was given), else ``env.unwrapped.model``,
    else the model of an estimator wrapper on it (``EstimatedObservation(env, "ukf", model=m)``,
    ``sdre_gym.make_estimated``), also through an SB3 VecEnv's first env."""
    base = getattr(env, "unwrapped", None)
    for name in ("nominal_model", "model"):
        model = getattr(base, name, None)
        if isinstance(model, SDCModel):
            return model
    estimator = getattr(env, "estimator", None)
    if estimator is None and hasattr(env, "get_wrapper_attr"):
        try:
            estimator = env.get_wrapper_attr("estimator")
        except AttributeError:
            estimator = None
    model = getattr(estimator, "model", None)
    if not isinstance(model, SDCModel):
        raise ValueError("env has no SDCModel: neither env.unwrapped.model nor an estimator wrapper's model; "
                         "pass model=... explicitly")
    return model


def _target_lqr(model: SDCModel, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LQR gain and Riccati solution of the linearisation ``(df/dx, df/du)`` at ``(x*, 0)``; for a
    discrete-time model the discrete LQR of the map's Jacobians ``(dF/dx, dF/du)`` there.

    :raises RiccatiError: when that linearisation is not stabilisable.
    """
    u0 = np.zeros(model.n_action)
    x0 = model.x_target
    solve = dlqr_gain if model.rows().discrete else lqr_gain
    return solve(model.jac_x(x0, u0), model.jac_u(x0, u0), Q, R)


class _ModelPolicy:
    """Shared plumbing: weights, bounds, observation parsing, the predict() protocol, counters.

    :param model: the SDC model to control with.
    :param Q: state weight ``(n, n)`` (default: the model's, the paper's).
    :param R: action weight ``(m, m)`` (default: the model's).
    :param clip: clip actions to ``[action_low, action_high]``.
    :param action_low: bounds ``(m,)`` (default: the model's; ``for_env`` uses
        the env's action space).
    :param action_high: bounds ``(m,)`` (default: the model's; ``for_env`` uses
        the env's action space).
    """

    #: names of ``diagnostics``' counters, in the order of the kernel's ``counts``
    counters: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self,
        model: SDCModel,
        Q: Any = None,
        R: Any = None,
        *,
        clip: bool = True,
        action_low: Any = None,
        action_high: Any = None,
    ) -> None:
        if not isinstance(model, SDCModel):
            raise ValueError(f"model must be an SDCModel, got {type(model).__name__}")
        self.model = model
        n, m = model.n_state, model.n_action
        self.Q = model.Q.copy() if Q is None else check_covariance(Q, "Q", n)
        self.R = model.R.copy() if R is None else check_covariance(R, "R", m, definite=True)
        self.clip = bool(clip)
        self.action_low = self._bound(model.action_low if action_low is None else action_low, "action_low")
        self.action_high = self._bound(model.action_high if action_high is None else action_high, "action_high")
        if np.any(self.action_low > self.action_high):
            raise ValueError("action_low must not exceed action_high in any component")
        self._xt = np.array(model.x_target, dtype=np.float64)
        self._n, self._m = n, m
        self._counts = np.zeros(len(self.counters), dtype=np.int64)

    def _bound(self, value: Any, name: str) -> np.ndarray:
        arr = np.array(np.broadcast_to(np.asarray(value, dtype=np.float64), (self.model.n_action,)))
        if np.any(np.isnan(arr)):
            raise ValueError(f"{name} must not contain NaN, got {arr!r}")
        return arr

    @classmethod
    def for_env(cls, env: gym.Env, **kwargs: Any) -> Any:
        """Build the policy from the env's nominal model (``env.unwrapped.nominal_model``) and the env's action space.

        :param env: any env whose ``unwrapped`` carries an :class:`SDCModel` (wrappers
            allowed), a vector env (its ``single_action_space`` gives one copy's bounds), or a
            stable-baselines3 ``VecEnv`` (e.g. ``DummyVecEnv``, ``VecNormalize``, or
            :class:`agents.baselines.NativeVecEnv`; its ``action_space`` is one copy's, the model
            is its first env's).
        :param kwargs: forwarded to the constructor (``Q``, ``R``, ``clip``, ``model``, ...).
        """
        if kwargs.get("model") is None and _is_sb3_vec_env(env):
            kwargs["model"] = _model_of(_first_env(env))
        model = kwargs.pop("model", None) or _model_of(env)
        space = getattr(env, "single_action_space", None)  # a vector env: one copy's bounds
        if space is None:
            space = env.action_space
        if isinstance(space, gym.spaces.Box):
            kwargs.setdefault("action_low", space.low)
            kwargs.setdefault("action_high", space.high)
        return cls(model, **kwargs)

    @property
    def diagnostics(self) -> dict[str, int]:
        """Counts of the numerical fallbacks since construction (see the module docstring)."""
        return {name: int(v) for name, v in zip(self.counters, self._counts, strict=True)}

    def _states(self, observation: Any) -> tuple[np.ndarray, bool]:
        """``observation`` as a C-contiguous writeable float64 batch ``(N, >= n)`` (the array itself or
        a view where it is one already: one compiled signature), and whether it was one state."""
        obs = observation
        if type(obs) is not np.ndarray or obs.dtype != np.float64:
            obs = np.asarray(obs, dtype=np.float64)
        flags = obs.flags
        if not (flags.c_contiguous and flags.writeable):
            obs = np.array(obs)
        ndim = obs.ndim
        n = self._n
        if (ndim == 1 and obs.shape[0] >= n) or (ndim == 2 and obs.shape[1] >= n):
            X = obs.reshape(1, -1) if ndim == 1 else obs
            if self.model.angle_states:  # whole turns of an angle state are no error, nor a new SDC point
                X = np.ascontiguousarray(self._xt + self.model.residual_x(X[:, :n], self._xt))
            return X, ndim == 1
        raise ValueError(f"observation must have shape ({n},) or (N, {n}) (extra columns ignored), got {obs.shape}")

    def _act(self, X: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """stable-baselines3's ``predict``: ``(action, state)`` for one ``(n,)`` or a batch ``(N, n)``.

        :param observation: the state estimate (extra trailing columns are ignored).
        :param state: recurrent state, passed through unchanged (the policy is memoryless).
        :param episode_start: ignored.
        :param deterministic: ignored (the policy is deterministic).
        :returns: ``(action (m,) or (N, m), state)``.
        :raises ValueError: on a wrong shape or a non-finite state.
        """
        X, single = self._states(observation)
        U = self._act(X)
        return (U[0] if single else U), state


class SDREAgent(_ModelPolicy):
    """SDRE state feedback ``u = -K(x_hat)(x_hat - x*)``, ``K = R^{-1} B(x_hat)' P(x_hat)`` (paper eq. 3).

    ``P(x_hat)`` is the stabilising solution of the state-dependent Riccati equation
    ``A'P + PA - P B R^{-1} B' P + Q = 0`` (paper eq. 4) with the model's SDC matrices at
    the estimate: in closed form for the companion-form paper systems (compiled), by
    :func:`sdre_gym.riccati.lqr_gain` for any other model. For a discrete-time model the
    discrete SDRE, ``K = (R + B'PB)^{-1} B'PA`` with ``P`` from the discrete algebraic Riccati
    equation at ``A(x), B(x)`` (:func:`sdre_gym.riccati.dlqr_gain`).

    **Uncontrollable states.** Where ``(A(x), B(x))`` loses controllability but stays
    stabilisable (Van der Pol at ``x1 = 0`` with ``mu > 0``: ``B = 0``, ``A`` Hurwitz) the
    Riccati solution is the Lyapunov limit and the gain goes continuously to 0: the
    policy applies no control there, which is the correct SDRE answer. Where the
    equation has no stabilising solution at all, the policy applies the fallback gain:
    the LQR gain of the linearisation at the target, or zero where that is not
    stabilisable either (Van der Pol with ``mu = 0`` at ``x1 = 0``); each such state counts
    in ``diagnostics["fallback_steps"]``. Overflowed feedback counts in
    ``diagnostics["overflow_steps"]`` (see the module docstring).

    :param model: the SDC model to control with.
    :param Q: state weight ``(n, n)`` (default: the model's, the paper's).
    :param R: action weight ``(m, m)`` (default: the model's).
    :param kwargs: ``clip`` (clip actions to ``[action_low, action_high]``, default ``True``),
        ``action_low`` and ``action_high`` (bounds; default: the model's; ``for_env`` uses the env's
        action space).
    """

    counters: ClassVar[tuple[str, ...]] = ("fallback_steps", "overflow_steps")

    def __init__(self, model: SDCModel, Q: Any = None, R: Any = None, **kwargs: Any) -> None:
        super().__init__(model, Q, R, **kwargs)
        n, m = model.n_state, model.n_action
        try:
            K_target, _ = _target_lqr(model, self.Q, self.R)
        except RiccatiError:
            K_target = np.zeros((m, n))
        #: the gain applied where the state's Riccati equation has no stabilising solution
        self.fallback_gain = np.ascontiguousarray(K_target, dtype=np.float64)
        self._no_gain = np.empty((0, m, n))
        self._params = np.array(model.rows().params, dtype=np.float64).reshape(1, -1)
        self._kern: Callable[..., int] | None = None

    def _kernel(self) -> Callable[..., int]:
        kern = self._kern
        if kern is None:
            kern = self._kern = sdre_policy_kernel(self.model.rows(), self._n, self._m, self.model.n_obs)
        return kern

    def _run(self, X: np.ndarray, Kout: np.ndarray) -> np.ndarray:
        U = np.empty((X.shape[0], self._m))
        kern = self._kern if self._kern is not None else self._kernel()
        bad = kern(X, self._params, self.Q, self.R, self._xt, self.fallback_gain, self.action_low,
                             self.action_high, self.clip, U, Kout, self._counts)
        if bad:
            raise ValueError(f"observation must be finite (no NaN or inf), row {bad - 1} is not")
        return U

    def _act(self, X: np.ndarray) -> np.ndarray:
        return self._run(X, self._no_gain)

    def gain(self, x: Any) -> np.ndarray:
        """SDRE gain ``K(x)`` (the fallback gain where there is no stabilising solution, counted).

        :param x: one state ``(n,)`` or a batch ``(N, n)`` (extra columns ignored).
        :returns: ``(m, n)`` or ``(N, m, n)``.
        """
        X, single = self._states(x)
        K = np.empty((X.shape[0], self._m, self._n))
        self._run(X, K)
        return K[0] if single else K

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_kern"] = None  # rebuilt on demand
        return state


class LQRAgent(_ModelPolicy):
    """Fixed-gain LQR ``u = -K0 (x_hat - x*)`` from the linearisation at the target: the linear baseline.

    ``K0`` solves the Riccati equation with the Jacobians ``df/dx``, ``df/du`` at
    ``(x*, 0)`` (for a discrete-time model the discrete one, :func:`sdre_gym.riccati.dlqr_gain`,
    with the map's Jacobians: ``K0 = (R + B'PB)^{-1} B'PA``). Parameters as :class:`SDREAgent`;
    overflowed feedback counts in ``diagnostics["overflow_steps"]``.

    :raises RiccatiError: when the linearisation at the target is not stabilisable.
    """

    counters: ClassVar[tuple[str, ...]] = ("overflow_steps",)

    def __init__(self, model: SDCModel, Q: Any = None, R: Any = None, **kwargs: Any) -> None:
        super().__init__(model, Q, R, **kwargs)
        K, P = _target_lqr(model, self.Q, self.R)
        self.K = np.ascontiguousarray(K, dtype=np.float64)
        self.P = P

    def gain(self, x: Any = None) -> np.ndarray:
        """The constant gain ``K0 (m, n)``."""
        return self.K

    def _act(self, X: np.ndarray) -> np.ndarray:
        U = np.empty((X.shape[0], self._m))
        bad = linear_policy(X, self.K, self._xt, self.action_low, self.action_high, self.clip, U, self._counts)
        if bad:
            raise ValueError(f"observation must be finite (no NaN or inf), row {bad - 1} is not")
        return U
