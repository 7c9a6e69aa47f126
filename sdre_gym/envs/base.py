"""The simulator of every sdre-gym env: one step kernel, one configuration, one generic env.

Simulation (``docs/design.md``, "Models"), one sample interval ``dt`` per step::

    "rk4" (default):   x_{k+1} = Phi_dt(x_k, u_k) + dt * Lw z_k,            Lw Lw' = Sigma_w
    "euler-maruyama":  x_{k+1} = x_k + f(x_k, u_k) dt + sqrt(dt) G z_k,     G G' = intensity
    measurement:       y_{k+1} = h(x_{k+1}) + Lv z'_k,                       Lv Lv' = Sigma_v
    reward:            r_k     = -(e_k' Q e_k + u_k' R u_k) dt,              e_k = x_k - x*

``Phi_dt`` is the model's RK4 flow under zero-order hold (:func:`sdre_gym.kernels.flow_kernel`,
``model.substeps`` sub-steps), ``Sigma_w = model.process_cov`` the covariance of the noise
on the derivative (white noise of intensity ``Sigma_w dt``), ``Sigma_v = model.meas_cov``,
``z, z'`` standard normals. The reward is the integrand of the paper's quadratic cost
(eq. 2, without its factor 1/2) over one interval, so an RL agent and the SDRE controller
(eqs. 3-4) optimise the same cost; the dynamics are the paper's eq. 17 (pendulum) and
eq. 19 (Van der Pol) through the models' row functions.

**One step for one env and for N.** :func:`simulator_kernel` builds the step (and the
reset) of a batch of copies ``(N, n)`` from the model's row functions; it is compiled by
numba for the paper's models and runs as plain Python for a user's numpy model.
:class:`SDREEnv` runs it on a batch of one, :class:`~sdre_gym.envs.vector.SDREVectorEnv`
on ``N`` copies. Both take everything the step needs from one :class:`SimConfig`, built
and validated by :func:`sim_config` (through :meth:`SDREEnv.build_config` from an env's
keywords).

**Noise stream.** Every reset and every step of a copy uses exactly ``n + p`` standard
normals, the first ``n`` for the state (initial-state randomisation on reset, process
noise on step), the last ``p`` for the measurement. :class:`SDREEnv` draws them as one
``self.np_random.standard_normal(n + p)`` (the same stream as ``standard_normal(n)``
followed by ``standard_normal(p)``). The draws do not depend on the actions, on the
options or on whether a covariance is zero, so one seed gives one noise realisation
whatever the policy: common random numbers for paired comparisons.

**Numerical trouble.** A state that overflows or becomes NaN ends the episode with
``termination_reason="non_finite_state"``; the step never raises for it. Then the
observation is the measurement of the last finite state with the step's noise, and every
observation is finite: a NaN entry of ``h`` reads as 0, and values are clipped to the
observation space (``+-`` the largest float where it is unbounded). The cost of a step is
capped at the largest float, so the reward is always finite.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sdre_gym._validation import as_finite_array, check_covariance
from sdre_gym.kernels import ModelRows, flow_kernel, jit_if, kernel_factory, njit
from sdre_gym.models.base import SDCModel

__all__ = [
    "SDREEnv",
    "SimConfig",
    "sim_config",
    "simulator_kernel",
    "observation_bounds",
    "psd_factor",
    "check_int",
    "check_state",
    "constants_layout",
    "TERMINATION_REASONS",
    "MAX_SUBSTEPS",
    "STEP",
    "RESET",
    "RESET_EXACT",
    "SKIP",
]

#: modes of :func:`simulator_kernel`, per copy
SKIP, STEP, RESET, RESET_EXACT = -1, 0, 1, 2
#: ``termination_reason`` of the kernel's codes 0, 1, 2
TERMINATION_REASONS: tuple[str | None, ...] = (None, "left_safe_region", "non_finite_state")
#: the largest number of RK4 sub-steps per sample interval an env accepts
MAX_SUBSTEPS = 1_000_000
#: observation bounds are the measured safe region padded by this many measurement standard deviations
OBS_PAD_SIGMAS = 10.0
INTEGRATORS = ("rk4", "euler-maruyama")
_DBL_MAX = float(np.finfo(np.float64).max)


# ---------------------------------------------------------------------- validation helpers
def check_int(value: Any, name: str, low: int = 1, high: int = 2**62) -> int:
    """``value`` as an int in ``[low, high]``: an integer, or a float with an integral value.

    :raises ValueError: naming ``name`` and the range for anything else (a string, ``None``,
        NaN, inf, ``1.5``, a bool, a value out of range).
    """
    ok = not isinstance(value, bool | np.bool_) and isinstance(value, int | np.integer | float | np.floating)
    if ok and isinstance(value, float | np.floating):
        ok = math.isfinite(value) and float(value).is_integer()
    if ok:
        iv = int(value)
        if low <= iv <= high:
            return iv
    raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")


def psd_factor(cov: np.ndarray) -> np.ndarray:
    """A square factor ``G`` with ``G G' = cov`` for a symmetric PSD ``cov (n, n)``.

    Unlike a Cholesky factor it exists for singular covariances (e.g. zero
    process noise on some states): ``G = V diag(sqrt(max(lambda, 0)))`` from the
    eigendecomposition ``cov = V diag(lambda) V'``.

    :param cov: symmetric positive semi-definite matrix ``(n, n)``.
    :returns: ``(n, n)`` float64 factor; ``G @ z`` with ``z ~ N(0, I)`` has covariance ``cov``.
    """
    lam, vec = np.linalg.eigh(np.asarray(cov, dtype=np.float64))
    return vec * np.sqrt(np.clip(lam, 0.0, None))


def _as_cov(value: Any, name: str, n: int) -> np.ndarray:
    """Covariance ``(n, n)`` from a scalar ``s`` (``s I``), a vector (diagonal) or a PSD matrix."""
    if np.ndim(value) == 0:
        s = float(as_finite_array(value, name, ()))
        if s < 0.0:
            raise ValueError(f"{name} must be positive semi-definite (a scalar in [0, inf)), got {value!r}")
        return s * np.eye(n)
    return check_covariance(value, name, n)


def check_state(model: SDCModel, value: Any, name: str) -> np.ndarray:
    """``value`` as a finite state ``(n,)`` inside ``model``'s safe region (a fresh array).

    :raises ValueError: naming ``name``.
    """
    x = np.array(as_finite_array(value, name, (model.n_state,)))
    if not bool(model.in_safe_region(x)):
        raise ValueError(
            f"{name} must lie inside the model's safe region "
            f"[{model.state_low.tolist()}, {model.state_high.tolist()}], got {x.tolist()}"
        )
    return x


def _frozen(a: Any) -> np.ndarray:
    arr = np.array(a, dtype=np.float64)
    arr.flags.writeable = False
    return arr


def observation_bounds(model: SDCModel) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``(low (p,), high (p,))`` of the observation space of an env over ``model``.

    When the safe region is a finite box and ``h`` is affine (``C(x)`` constant over the
    box), the image of the box under ``h`` padded by ``OBS_PAD_SIGMAS`` measurement standard
    deviations; otherwise ``(-inf, inf)``. Observations are clipped to these bounds, which
    only ever acts on the last step of an episode that leaves the safe region.
    """
    n, p = model.n_state, model.n_obs
    unbounded = (np.full(p, -np.inf), np.full(p, np.inf))
    finite = bool(np.all(np.isfinite(model.state_low)) and np.all(np.isfinite(model.state_high)))
    if not finite or n > 12:
        return unbounded
    corners = np.array(list(itertools.product(*zip(model.state_low, model.state_high, strict=True))))
    with np.errstate(all="ignore"):
        c_corners = np.asarray(model.C(corners))
        c_target = np.asarray(model.C(model.x_target))
        if not np.allclose(c_corners, c_target, rtol=1e-12, atol=1e-12):
            return unbounded
        y = np.asarray(model.h(corners), dtype=np.float64).reshape(len(corners), p)
        pad = OBS_PAD_SIGMAS * np.sqrt(np.diag(model.meas_cov))
        low, high = y.min(axis=0) - pad, y.max(axis=0) + pad
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        return unbounded
    return low, high


# ------------------------------------------------------------------------ the configuration
@njit
def constants_layout(n: int, m: int, p: int) -> tuple[int, ...]:  # pragma: no cover - compiled
    """Offsets into the packed constants of :func:`simulator_kernel` (see :attr:`SimConfig.constants`).

    Returns ``(ulo, uhi, xt, Q, R, W, V, slo, shi, olo, ohi, x0, L0, size)``.
    """
    o_ulo = 4
    o_uhi = o_ulo + m
    o_xt = o_uhi + m
    o_q = o_xt + n
    o_r = o_q + n * n
    o_w = o_r + m * m
    o_v = o_w + n * n
    o_slo = o_v + p * p
    o_shi = o_slo + n
    o_olo = o_shi + n
    o_ohi = o_olo + p
    o_x0 = o_ohi + p
    o_l0 = o_x0 + n
    return (o_ulo, o_uhi, o_xt, o_q, o_r, o_w, o_v, o_slo, o_shi, o_olo, o_ohi, o_x0, o_l0, o_l0 + n * n)


@dataclass(frozen=True, eq=False)
class SimConfig:
    """Everything the simulator needs, validated once (build it with :func:`sim_config`).

    Arrays are read-only float64.

    :param model: the simulated :class:`SDCModel`.
    :param integrator: ``"rk4"`` or ``"euler-maruyama"``.
    :param process_intensity: Euler-Maruyama white-noise intensity ``(n, n)`` ((state units)^2 / s).
    :param initial_state: mean initial state ``(n,)``.
    :param initial_state_cov: covariance ``(n, n)`` of the initial-state randomisation.
    :param prior_mean: an estimator's documented initial mean ``(n,)``.
    :param prior_cov: its covariance ``(n, n)``.
    :param prior_follows_initial: ``prior_mean`` was not given: a single env moves it to the
        state set by ``reset(options={"initial_state": ...})``.
    :param noise_factor: ``(n, n)`` factor of the per-step state noise: ``dt Lw`` (RK4) or
        ``sqrt(dt) G`` (Euler-Maruyama).
    :param meas_factor: ``Lv (p, p)``, ``Lv Lv' = model.meas_cov``.
    :param initial_factor: ``L0 (n, n)``, ``L0 L0' = initial_state_cov``.
    :param obs_low, obs_high: observation bounds ``(p,)`` (:func:`observation_bounds`).
    :param custom_region: the model overrides :meth:`SDCModel.in_safe_region` (then the
        envs check that too, after the box ``[state_low, state_high]``).
    :param constants: the packed constants of :func:`simulator_kernel` ``(size,)``: ``dt``,
        RK4 step ``dt / substeps``, ``substeps``, Euler-Maruyama flag, then action bounds,
        ``x*``, ``Q``, ``R``, noise factor, ``Lv``, state box, observation bounds, initial
        mean and ``L0`` (offsets: :func:`constants_layout`).
    :param params: the model's parameter rows ``(1, k)``.
    """

    model: SDCModel
    integrator: str
    process_intensity: np.ndarray
    initial_state: np.ndarray
    initial_state_cov: np.ndarray
    prior_mean: np.ndarray
    prior_cov: np.ndarray
    prior_follows_initial: bool
    noise_factor: np.ndarray
    meas_factor: np.ndarray
    initial_factor: np.ndarray
    obs_low: np.ndarray
    obs_high: np.ndarray
    custom_region: bool
    constants: np.ndarray
    params: np.ndarray

    @property
    def dt(self) -> float:
        """Sample time in s."""
        return float(self.model.dt)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(n, m, p)``: state, action and measurement dimensions."""
        m = self.model
        return m.n_state, m.n_action, m.n_obs

    def spaces(self) -> tuple[spaces.Box, spaces.Box]:
        """``(action_space, observation_space)`` of one copy: float64 Boxes ``(m,)`` and ``(p,)``."""
        model = self.model
        act = spaces.Box(model.action_low, model.action_high, shape=(model.n_action,), dtype=np.float64)
        obs = spaces.Box(self.obs_low, self.obs_high, shape=(model.n_obs,), dtype=np.float64)
        return act, obs

    def check_state(self, value: Any, name: str) -> np.ndarray:
        """``value`` as a finite state ``(n,)`` inside the model's safe region (:func:`check_state`)."""
        return check_state(self.model, value, name)

    def kernel(self) -> Callable[..., int]:
        """The step kernel of this model (:func:`simulator_kernel`)."""
        return simulator_kernel(self.model.rows())


def sim_config(
    model: SDCModel,
    *,
    initial_state: Any = None,
    initial_state_cov: Any = 0.0,
    prior_mean: Any = None,
    prior_cov: Any = None,
    integrator: str = "rk4",
    process_intensity: Any = None,
) -> SimConfig:
    """Validate an env's arguments and build its :class:`SimConfig` (the single env's and the vector env's).

    :param model: the :class:`SDCModel` to simulate. Its parameters are read once, here.
    :param initial_state: mean initial state ``(n,)`` (default ``model.x_target``); finite and
        in the model's safe region.
    :param initial_state_cov: covariance ``(n, n)`` (scalar ``s``: ``s I``; a vector: a
        diagonal) of a Gaussian randomisation of the initial state; symmetric PSD.
    :param prior_mean: an estimator's initial mean ``(n,)`` (default: ``initial_state``,
        following ``reset(options={"initial_state": ...})``).
    :param prior_cov: its covariance ``(n, n)`` (default ``I``).
    :param integrator: ``"rk4"`` or ``"euler-maruyama"``.
    :param process_intensity: white-noise intensity ``(n, n)`` for ``"euler-maruyama"``
        ((state units)^2 / s; increment covariance ``intensity dt``), default
        ``model.process_cov * dt`` (the RK4 convention's increment covariance). A ValueError
        with ``"rk4"``, which does not use it.
    :raises TypeError: when ``model`` is not an :class:`SDCModel`.
    :raises ValueError: naming the offending argument.
    """
    if not isinstance(model, SDCModel):
        raise TypeError(f"model must be an SDCModel, got {type(model).__name__}")
    if not isinstance(integrator, str) or integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    if process_intensity is not None and integrator != "euler-maruyama":
        raise ValueError("process_intensity is only used with integrator='euler-maruyama'")
    n, m, p = model.n_state, model.n_action, model.n_obs
    dt = float(model.dt)
    substeps = check_int(model.substeps, "substeps", 1, MAX_SUBSTEPS)
    rows = model.rows()  # validates derived parameters of compiled models

    x0 = check_state(model, model.x_target if initial_state is None else initial_state, "initial_state")
    x0_cov = _as_cov(initial_state_cov, "initial_state_cov", n)
    follows = prior_mean is None
    mean = x0.copy() if follows else as_finite_array(prior_mean, "prior_mean", (n,))
    cov = np.eye(n) if prior_cov is None else _as_cov(prior_cov, "prior_cov", n)
    em = integrator == "euler-maruyama"
    intensity = (
        model.process_cov * dt if process_intensity is None else _as_cov(process_intensity, "process_intensity", n)
    )
    w = psd_factor(intensity) * math.sqrt(dt) if em else psd_factor(model.process_cov) * dt
    v = psd_factor(model.meas_cov)
    l0 = psd_factor(x0_cov)
    olo, ohi = observation_bounds(model)

    consts = np.concatenate([
        [dt, dt / substeps, float(substeps), 1.0 if em else 0.0],
        model.action_low, model.action_high, model.x_target, model.Q.ravel(), model.R.ravel(),
        w.ravel(), v.ravel(), model.state_low, model.state_high, olo, ohi, x0, l0.ravel(),
    ])
    assert consts.shape == (constants_layout(n, m, p)[-1],)
    return SimConfig(
        model=model, integrator=integrator, process_intensity=_frozen(intensity),
        initial_state=_frozen(x0), initial_state_cov=_frozen(x0_cov), prior_mean=_frozen(mean),
        prior_cov=_frozen(cov), prior_follows_initial=follows, noise_factor=_frozen(w),
        meas_factor=_frozen(v), initial_factor=_frozen(l0), obs_low=_frozen(olo), obs_high=_frozen(ohi),
        custom_region=type(model).in_safe_region is not SDCModel.in_safe_region,
        constants=_frozen(consts), params=_frozen(np.asarray(rows.params).reshape(1, -1)),
    )


# ---------------------------------------------------------------------------- the kernel
@njit
def _measurement_noise(y: np.ndarray, Z: np.ndarray, i: int, n: int, C: np.ndarray, o_v: int, o_lo: int,
                       o_hi: int) -> None:  # pragma: no cover - compiled
    """``y += Lv Z[i, n:]`` in place, then made finite (NaN -> 0) and clipped to the observation box."""
    p = y.shape[0]
    for a in range(p):
        s = 0.0
        for b in range(p):
            s += C[o_v + a * p + b] * Z[i, n + b]
        v = y[a] + s
        if v != v:
            v = 0.0
        lo, hi = C[o_lo + a], C[o_hi + a]
        if v < lo:
            v = lo
        elif v > hi:
            v = hi
        if v > _DBL_MAX:
            v = _DBL_MAX
        elif v < -_DBL_MAX:
            v = -_DBL_MAX
        y[a] = v


@njit
def _step_cost(x: np.ndarray, u: np.ndarray, C: np.ndarray, o_xt: int, o_q: int,
               o_r: int) -> float:  # pragma: no cover - compiled
    """``e' Q e + u' R u`` with ``e = x - x*``."""
    n, m = x.shape[0], u.shape[0]
    c = 0.0
    for a in range(n):
        s = 0.0
        for b in range(n):
            s += C[o_q + a * n + b] * (x[b] - C[o_xt + b])
        c += (x[a] - C[o_xt + a]) * s
    for a in range(m):
        s = 0.0
        for b in range(m):
            s += C[o_r + a * m + b] * u[b]
        c += u[a] * s
    return c


@kernel_factory
def simulator_kernel(rows: ModelRows) -> Callable[..., int]:
    """The simulator's reset and step of a batch of copies, on a model's rows.

    ``simulate(mode (N,) int8, X (N, n), U (N, m), Z (N, n + p), P (Np, k), C, Ua (N, m),
    Y (N, p), reward (N,), code (N,) int8) -> int`` (the number of copies whose episode
    ended), for copy ``i`` with parameters ``P[min(i, Np - 1)]`` and ``C`` the packed
    constants (:attr:`SimConfig.constants`):

    * ``mode[i] == STEP``: clip ``U[i]`` to the action box into ``Ua[i]``; ``reward[i] =
      -(e'Qe + u'Ru) dt`` at the state before the step (cost capped at the largest float);
      ``X[i]`` <- ``Phi(X[i], u) + W Z[i, :n]`` (RK4, or the Euler-Maruyama step); ``Y[i]``
      <- ``h(X[i]) + Lv Z[i, n:]`` (of the previous state when the new one is not finite),
      finite and clipped to the observation box; ``code[i]`` 0 (inside the safe region),
      1 (left it) or 2 (non-finite state).
    * ``RESET``: ``X[i] = x0 + L0 Z[i, :n]``; ``RESET_EXACT``: ``X[i]`` is kept (set by the
      caller). Both measure ``Y[i]`` as above and zero ``Ua[i]``, ``reward[i]``, ``code[i]``.
    * ``SKIP``: nothing.

    Each copy is worked on in scratch rows allocated once per call (no per-copy views).
    """
    frow, hrow = rows.f, rows.h
    flow = flow_kernel(rows)

    def simulate(mode, X, U, Z, P, C, Ua, Y, reward, code):  # pragma: no cover - compiled or run as is
        N, n = X.shape
        m = Ua.shape[1]
        p = Y.shape[1]
        (o_ulo, o_uhi, o_xt, o_q, o_r, o_w, o_v, o_slo, o_shi, o_olo, o_ohi, o_x0, o_l0,
         _) = constants_layout(n, m, p)
        dt, h, k, em = C[0], C[1], int(C[2]), C[3] != 0.0
        work = np.empty((5, n))
        x = np.empty(n)  # the state before the step
        xn = np.empty(n)  # the state after it
        u = np.empty(m)
        y = np.empty(p)
        per_copy = P.shape[0] > 1
        prm = P[0]
        ended = 0
        for i in range(N):
            mi = mode[i]
            if mi == SKIP:
                continue
            if per_copy:
                prm = P[i]
            if mi != STEP:  # a reset: the initial state and its measurement
                if mi == RESET:
                    for a in range(n):
                        s = 0.0
                        for b in range(n):
                            s += C[o_l0 + a * n + b] * Z[i, b]
                        X[i, a] = C[o_x0 + a] + s
                for a in range(n):
                    x[a] = X[i, a]
                for j in range(m):
                    Ua[i, j] = 0.0
                reward[i] = 0.0
                code[i] = 0
                hrow(x, prm, y)
                _measurement_noise(y, Z, i, n, C, o_v, o_olo, o_ohi)
                for a in range(p):
                    Y[i, a] = y[a]
                continue
            for j in range(m):  # the applied action
                v, lo, hi = U[i, j], C[o_ulo + j], C[o_uhi + j]
                v = lo if v < lo else (hi if v > hi else v)
                u[j] = v
                Ua[i, j] = v
            for a in range(n):
                x[a] = X[i, a]
            cost = _step_cost(x, u, C, o_xt, o_q, o_r) * dt
            reward[i] = -cost if cost <= _DBL_MAX else -_DBL_MAX  # NaN counts as the cap too
            if em:
                frow(x, u, prm, xn)
                for a in range(n):
                    xn[a] = x[a] + xn[a] * dt
            else:
                flow(x, u, prm, h, k, xn, work)
            finite = True
            inside = True
            for a in range(n):  # process noise, safe region
                s = 0.0
                for b in range(n):
                    s += C[o_w + a * n + b] * Z[i, b]
                v = xn[a] + s
                xn[a] = v
                X[i, a] = v
                if not math.isfinite(v):
                    finite = False
                elif v < C[o_slo + a] or v > C[o_shi + a]:
                    inside = False
            if finite:
                hrow(xn, prm, y)
                c = 0 if inside else 1
            else:  # measured at the last finite state
                hrow(x, prm, y)
                c = 2
            code[i] = c
            if c != 0:
                ended += 1
            _measurement_noise(y, Z, i, n, C, o_v, o_olo, o_ohi)
            for a in range(p):
                Y[i, a] = y[a]
        return ended

    if rows.jit:
        return jit_if(simulate, True)

    def simulate_python(*args: Any) -> int:  # numpy rows: overflow is handled, not warned about
        with np.errstate(all="ignore"):
            return simulate(*args)

    return simulate_python


# ------------------------------------------------------------------------------ the env
class SDREEnv(gym.Env[np.ndarray, np.ndarray]):
    """Gymnasium env simulating an SDC model with process and measurement noise.

    The observation is the noisy measurement ``y = h(x) + v`` (shape ``(p,)``);
    the true state is never observed but is reported in ``info["state"]``. The step is
    :func:`simulator_kernel` on a batch of one (module docstring).

    :param model: the :class:`SDCModel` to simulate (the single truth shared with
        estimators and controllers); read once, at construction. Subclasses that set
        :attr:`model_cls` build it from model keywords instead.
    :param render_mode: ``None``, ``"human"`` or ``"rgb_array"``.
    :param kwargs: ``initial_state``, ``initial_state_cov``, ``prior_mean``, ``prior_cov``,
        ``integrator``, ``process_intensity`` (see :func:`sim_config`) and, with
        :attr:`model_cls`, the model's keywords (see :meth:`build_config`).

    Attributes: ``model``, ``config`` (the :class:`SimConfig`), ``state`` (true state,
    float64 ``(n,)``; reading gives a copy, assigning sets it), ``t`` (time of ``state``
    in s), ``dt`` (s), ``initial_state``, ``initial_state_cov``, ``prior_mean``,
    ``prior_cov``, ``integrator``, ``process_intensity``.

    ``info`` (on reset and step): ``"state"`` (true state ``(n,)``, a copy),
    ``"action"`` (applied, clipped action ``(m,)``; zeros on reset),
    ``"measurement"`` (``(p,)``, equal to the observation, a separate array), ``"t"`` (s)
    and ``"termination_reason"`` (``None``, ``"left_safe_region"`` or ``"non_finite_state"``).

    Subclasses set :attr:`model_cls`, :attr:`default_initial_state` and may override
    :meth:`_draw` (the picture).
    """

    metadata: dict[str, Any] = {"render_modes": ["human", "rgb_array"], "render_fps": 100}

    #: the model class built from model keywords (``None``: a ready ``model`` is required)
    model_cls: ClassVar[type[SDCModel] | None] = None
    #: mean initial state ``(n,)`` used when ``initial_state`` is not given (``None``: the target)
    default_initial_state: ClassVar[tuple[float, ...] | None] = None
    #: without ``prior_mean``, the prior mean is the target rather than the initial state
    prior_at_target: ClassVar[bool] = False
    #: side of the square picture in pixels
    screen_size: ClassVar[int] = 500
    #: states kept for the fading trail of the phase-plane picture
    trail_length: ClassVar[int] = 300
    #: phase-plane view ``((x0_min, x0_max), (x1_min, x1_max))`` (``None``: from the safe region)
    phase_extent: ClassVar[tuple[tuple[float, float], tuple[float, float]] | None] = None

    @classmethod
    def build_config(
        cls,
        model: SDCModel | None = None,
        *,
        initial_state: Any = None,
        initial_state_cov: Any = 0.0,
        prior_mean: Any = None,
        prior_cov: Any = None,
        integrator: str = "rk4",
        process_intensity: Any = None,
        **model_kwargs: Any,
    ) -> SimConfig:
        """The :class:`SimConfig` of this env class from its keywords (what the single and the vector env use).

        :param model: a ready model, or ``None`` to build ``model_cls(**model_kwargs)``.
        :param model_kwargs: the model's keywords (not together with ``model``).
        :param initial_state: default :attr:`default_initial_state`, else the target.
        :param prior_mean: default the target when :attr:`prior_at_target`, else the initial state.
        Other parameters: :func:`sim_config`.
        :raises ValueError: naming the offending argument.
        """
        if model is not None and model_kwargs:
            raise ValueError(
                f"pass either model or model keywords, not both (got model and {sorted(model_kwargs)})"
            )
        if model is None:
            if cls.model_cls is None:
                raise TypeError(f"model must be an SDCModel, got None ({cls.__name__} has no model_cls)")
            if "substeps" in model_kwargs:
                model_kwargs["substeps"] = check_int(model_kwargs["substeps"], "substeps", 1, MAX_SUBSTEPS)
            model = cls.model_cls(**model_kwargs)
        if initial_state is None and cls.default_initial_state is not None:
            initial_state = cls.default_initial_state
        if prior_mean is None and cls.prior_at_target and isinstance(model, SDCModel):
            prior_mean = model.x_target
        return sim_config(
            model, initial_state=initial_state, initial_state_cov=initial_state_cov, prior_mean=prior_mean,
            prior_cov=prior_cov, integrator=integrator, process_intensity=process_intensity,
        )

    def __init__(self, model: SDCModel | None = None, *, render_mode: str | None = None, **kwargs: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        cfg = type(self).build_config(model, **kwargs)
        model = cfg.model
        n, m, p = cfg.shape
        self.config = cfg
        self.model = model
        self.dt = cfg.dt
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self.dt))}
        self.initial_state = cfg.initial_state.copy()
        self.initial_state_cov = cfg.initial_state_cov.copy()
        self.prior_mean = cfg.prior_mean.copy()
        self.prior_cov = cfg.prior_cov.copy()
        self.integrator = cfg.integrator
        self.process_intensity = cfg.process_intensity.copy()
        self.action_space, self.observation_space = cfg.spaces()

        # the batch of one the kernel works on
        self._X = np.array([cfg.initial_state])
        self._Z = np.zeros((1, n + p))
        self._Ua = np.zeros((1, m))
        self._Y = np.zeros((1, p))
        self._reward = np.zeros(1)
        self._code = np.zeros(1, dtype=np.int8)
        self._modes = tuple(np.array([mode], dtype=np.int8) for mode in (STEP, RESET, RESET_EXACT))
        # writable copies: the kernel sees one array type, also after a deep copy or unpickling
        self._consts, self._params = np.array(cfg.constants), np.array(cfg.params)
        self._ashape = (m,)
        self._k = 0
        self._needs_reset = True
        self._trail: deque[tuple[float, ...]] | None = deque(maxlen=self.trail_length) if render_mode else None
        self._screen: Any = None
        self._clock: Any = None
        self._bind()

    def _bind(self) -> None:
        """The kernel and the row views of the buffers (rebuilt after unpickling)."""
        self._kernel = self.config.kernel()
        self._xrow, self._yrow, self._urow = self._X[0], self._Y[0], self._Ua[0]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for key in ("_kernel", "_xrow", "_yrow", "_urow"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind()

    # ----------------------------------------------------------------- helpers
    @property
    def t(self) -> float:
        """Time of ``self.state`` in seconds since the last reset."""
        return self._k * self.dt

    @property
    def state(self) -> np.ndarray:
        """The true state ``(n,)`` (a copy); assigning an ``(n,)`` array sets it."""
        return self._xrow.copy()

    @state.setter
    def state(self, value: Any) -> None:
        x = np.asarray(value, dtype=np.float64)
        if x.shape != self._xrow.shape:
            raise ValueError(f"state must have shape {self._xrow.shape}, got {x.shape}")
        self._xrow[:] = x

    def _coerce_action(self, action: Any) -> np.ndarray:
        """Slow path of :meth:`step`: lists, scalars, other dtypes (complex is refused, not cast)."""
        m = self._ashape[0]
        try:
            raw = np.asarray(action)
            if raw.dtype.kind not in "biuf":
                raise TypeError(f"dtype {raw.dtype}")
            a = np.ascontiguousarray(raw, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be a real array of shape ({m},), got {action!r}") from exc
        if a.shape != self._ashape:
            if a.ndim == 0 and m == 1:
                return a.reshape(1)
            scalar = " (or a scalar)" if m == 1 else ""
            raise ValueError(f"action must have shape ({m},){scalar}, got shape {a.shape}")
        return a

    def _info(self, reason: str | None) -> dict[str, Any]:
        return {
            "state": self._xrow.copy(),
            "action": self._urow.copy(),
            "measurement": self._yrow.copy(),
            "t": self._k * self.dt,
            "termination_reason": reason,
        }

    # --------------------------------------------------------------- gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        :param seed: seeds ``self.np_random`` (and with it every noise draw); a Python or numpy integer.
        :param options: ``{"initial_state": (n,)}`` sets the initial state exactly (no
            randomisation; it must be finite and in the safe region).
        :returns: ``(observation (p,), info)``; the observation is ``h(x0) + v0``.
        """
        x_fixed = None
        if options:
            unknown = set(options) - {"initial_state"}
            if unknown:
                raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: ['initial_state']")
            if options.get("initial_state") is not None:
                x_fixed = self.config.check_state(options["initial_state"], "initial_state")
        if isinstance(seed, np.integer):
            seed = int(seed)
        super().reset(seed=seed)
        if x_fixed is not None:
            self._xrow[:] = x_fixed
        mode = self._modes[1] if x_fixed is None else self._modes[2]
        self.np_random.standard_normal(out=self._Z)
        self._kernel(mode, self._X, self._Ua, self._Z, self._params, self._consts, self._Ua, self._Y,
                     self._reward, self._code)
        if self.config.prior_follows_initial:
            self.prior_mean = (x_fixed if x_fixed is not None else self.initial_state).copy()
        self._k = 0
        self._needs_reset = False
        if self._trail is not None:
            self._trail.clear()
            self._trail.append(tuple(self._xrow.tolist()))
        if self.render_mode == "human":
            self.render()
        return self._yrow.copy(), self._info(None)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` over one sample interval ``dt``.

        :param action: ``(m,)`` in the model's action units (a scalar when ``m == 1``);
            values outside the action box are clipped; NaN, inf or complex values raise ValueError.
        :returns: ``(observation (p,), reward, terminated, truncated=False, info)``.
            ``reward = -(e'Qe + u'Ru) dt`` with the state before the step and the
            clipped action. ``terminated`` when the new state leaves the safe region or is not
            finite (then the observation is the measurement of the last finite state and
            :meth:`reset` must be called); see the module docstring.
        """
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and again after a non-finite state ended the episode)")
        a = action
        if type(a) is not np.ndarray or a.dtype != np.float64 or a.shape != self._ashape:
            a = self._coerce_action(a)
        s = sum(a.tolist())
        if s - s != 0.0 and not np.all(np.isfinite(a)):  # the sum: one pass; exact check if it overflowed
            raise ValueError(f"action must be finite (no NaN or inf) with shape {self._ashape}, got {a!r}")
        self.np_random.standard_normal(out=self._Z)
        ended = self._kernel(self._modes[0], self._X, a.reshape(1, -1), self._Z,
                             self._params, self._consts, self._Ua, self._Y, self._reward, self._code)
        self._k += 1
        reason = None
        if ended:
            reason = TERMINATION_REASONS[self._code[0]]
            if reason == "non_finite_state":
                self._needs_reset = True
        elif self.config.custom_region and not bool(self.model.in_safe_region(self._xrow)):
            reason = "left_safe_region"
        if self._trail is not None:
            self._trail.append(tuple(self._xrow.tolist()))
            if self.render_mode == "human":
                self.render()
        return self._yrow.copy(), self._reward.item(), reason is not None, False, self._info(reason)

    # -------------------------------------------------------------- rendering
    def render(self) -> np.ndarray | None:
        """Draw the current state: an ``(H, W, 3)`` uint8 frame in ``"rgb_array"`` mode,
        a window in ``"human"`` mode (``None`` returned)."""
        if self.render_mode is None:
            gym.logger.warn(
                "You are calling render method without specifying any render mode. "
                "You can specify the render_mode at initialization, "
                f'e.g. gym.make("{self.spec.id if self.spec else "..."}", render_mode="rgb_array")'
            )
            return None
        pygame = self._import_pygame()
        size = self.screen_size
        if self._screen is None:
            pygame.display.init()
            if self.render_mode == "human":
                self._screen = pygame.display.set_mode((size, size))
            else:
                self._screen = pygame.Surface((size, size))
            self._clock = pygame.time.Clock()
        surf = pygame.Surface((size, size))
        surf.fill((255, 255, 255))
        self._draw(surf)
        self._screen.blit(surf, (0, 0))
        if self.render_mode == "human":
            pygame.event.pump()
            self._clock.tick(self.metadata["render_fps"])
            pygame.display.flip()
            return None
        return np.transpose(np.array(pygame.surfarray.pixels3d(self._screen)), axes=(1, 0, 2))

    @staticmethod
    def _import_pygame() -> Any:
        import os

        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        try:
            import pygame
        except ImportError as exc:
            raise gym.error.DependencyNotInstalled(
                'pygame is not installed, run `pip install "gymnasium[classic_control]"`'
            ) from exc
        return pygame

    @property
    def _last_u(self) -> np.ndarray:
        """The last applied action ``(m,)`` (zeros after a reset), for the pictures."""
        return self._urow

    def _phase_view(self) -> tuple[tuple[float, float], tuple[float, float]]:
        if self.phase_extent is not None:
            return self.phase_extent
        model = self.model
        x_star = model.x_target
        n = model.n_state
        half = 3.0 * max(1.0, float(np.max(np.abs(self.initial_state - x_star))))
        view = []
        for i in range(2):
            c = float(x_star[i]) if i < n else 0.0
            lo, hi = c - half, c + half
            if i < n:
                lo, hi = max(lo, float(model.state_low[i])), min(hi, float(model.state_high[i]))
            view.append((lo, hi))
        return view[0], view[1]

    def _draw(self, surface: Any) -> None:
        """Subclass hook: draw the current state on the pygame ``surface`` (y axis down).

        Default: the phase plane of the first two state components (the second
        is 0 when ``n == 1``) with the target as a cross and a fading trail of
        the last ``trail_length`` states.
        """
        import pygame

        size = surface.get_width()
        (a0, a1), (b0, b1) = self._phase_view()

        def pix(state: tuple[float, ...]) -> tuple[int, int]:
            px = (state[0] - a0) / (a1 - a0) * size
            py = size - ((state[1] if len(state) > 1 else 0.0) - b0) / (b1 - b0) * size
            return int(np.clip(np.nan_to_num(px), -1e4, 1e4)), int(np.clip(np.nan_to_num(py), -1e4, 1e4))

        grey, point = (200, 200, 200), (204, 77, 77)
        tx, ty = pix(tuple(self.model.x_target.tolist()))
        pygame.draw.line(surface, grey, (0, ty), (size, ty))
        pygame.draw.line(surface, grey, (tx, 0), (tx, size))
        pygame.draw.line(surface, (0, 0, 0), (tx - 6, ty - 6), (tx + 6, ty + 6), 2)
        pygame.draw.line(surface, (0, 0, 0), (tx - 6, ty + 6), (tx + 6, ty - 6), 2)
        trail = list(self._trail) if self._trail is not None else [tuple(self._xrow.tolist())]
        pts = [pix(s) for s in trail]
        k = len(pts)
        for i in range(1, k):
            w = i / k  # 0: oldest (faded to white), 1: newest
            colour = tuple(int(255 + (c - 255) * w) for c in (51, 102, 204))
            pygame.draw.line(surface, colour, pts[i - 1], pts[i], 2)
        if pts:
            pygame.draw.circle(surface, point, pts[-1], 7)

    def close(self) -> None:
        """Close the pygame window or surface (safe to call more than once)."""
        if self._screen is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self._screen = None
            self._clock = None
