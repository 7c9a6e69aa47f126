"""The simulator of every sdre-gym env: one step kernel, one configuration, one generic env.

One sample interval ``dt`` per step, by the equations of docs/envs.md, "Simulation" (``Lw``,
``G``, ``Lv``, ``L0`` below are the :func:`psd_factor` of ``Sigma_w``, the Euler-Maruyama
intensity, ``Sigma_v`` and ``initial_state_cov``).

:func:`simulator_kernel` steps and resets a batch of copies ``(N, n)``; :class:`SDREEnv` runs it
on a batch of one, :class:`~sdre_gym.envs.vector.SDREVectorEnv` on ``N`` copies, both from one
:class:`SimConfig`. Every reset and step of a copy draws exactly ``n + p`` standard normals as
one ``standard_normal(n + p)`` (the state's first, then the measurement's), whatever the actions,
options or covariances: one seed gives one noise realisation (common random numbers).
"""

from __future__ import annotations

import itertools
import math
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sdre_gym.envs.faults import Faults, ParamSpace, Perturbations, build_nominal, check_number
from sdre_gym.kernels import ModelRows, flow_kernel, kernel_factory, quiet_if_python
from sdre_gym.models.base import MAX_SUBSTEPS, SDCModel
from sdre_gym.validation import as_finite_array, check_covariance, check_int

__all__ = ["SDREEnv", "SimConfig", "sim_config", "simulator_kernel", "observation_bounds", "psd_factor",
           "check_int", "check_state", "check_actions", "initial_states", "state_property", "TERMINATION_REASONS",
           "MAX_SUBSTEPS", "STEP", "RESET", "RESET_EXACT", "SKIP"]

#: modes of :func:`simulator_kernel`, per copy
SKIP, STEP, RESET, RESET_EXACT = -1, 0, 1, 2
#: ``termination_reason`` of the kernel's codes 0, 1, 2
TERMINATION_REASONS: tuple[str | None, ...] = (None, "left_safe_region", "non_finite_state")
#: the keys of ``reset(options=...)`` (``"reset_mask"``: the vector env only)
RESET_OPTIONS = ("initial_state", "params", "reset_mask")
#: observation bounds are the measured safe region padded by this many measurement standard deviations
OBS_PAD_SIGMAS = 10.0
INTEGRATORS = ("rk4", "euler-maruyama")
_DBL_MAX = float(np.finfo(np.float64).max)
_F64 = np.dtype(np.float64)
# the slices of SimConfig.constants (its docstring)
_SCALARS, _ULO, _UHI, _XT, _Q, _R, _W, _V, _SLO, _SHI, _OLO, _OHI, _X0, _L0 = range(14)
_RESETTING, _ZERO_STEPS = np.ones(1, dtype=bool), np.zeros(1, dtype=np.int64)
_RESETTING.flags.writeable = _ZERO_STEPS.flags.writeable = False


# ---------------------------------------------------------------------- validation helpers
def psd_factor(cov: np.ndarray) -> np.ndarray:
    """A square factor ``G (n, n)`` with ``G G' = cov`` for a symmetric PSD ``cov (n, n)``:
    ``G = V diag(sqrt(max(lambda, 0)))`` from ``cov = V diag(lambda) V'``, which, unlike a Cholesky
    factor, exists for singular covariances (zero noise on some states)."""
    lam, vec = np.linalg.eigh(np.asarray(cov, dtype=np.float64))
    return vec * np.sqrt(np.clip(lam, 0.0, None))


def check_state(model: SDCModel, value: Any, name: str) -> np.ndarray:
    """``value`` as a finite state ``(n,)`` inside ``model``'s safe region (a fresh array).
    :raises ValueError: naming ``name``."""
    x = np.array(as_finite_array(value, name, (model.n_state,)))
    if not bool(model.in_safe_region(x)):
        raise ValueError(f"{name} must lie inside the model's safe region "
                         f"[{model.state_low.tolist()}, {model.state_high.tolist()}], got {x.tolist()}")
    return x


def check_actions(a: Any, shape: tuple[int, ...], name: str = "action") -> np.ndarray:
    """``a`` as a C-contiguous float64 array of ``shape`` (``(m,)`` or ``(N, m)``) with finite entries,
    not clipped (the simulator clips). With ``m == 1`` the last axis may be missing (a scalar, or ``(N,)``).

    :raises ValueError: naming ``name``, for a complex, non-numeric or non-finite ``a`` or a wrong shape.
    """
    if type(a) is not np.ndarray or a.dtype is not _F64 or a.shape != shape or not a.flags.c_contiguous:
        try:
            raw = np.asarray(a)
        except ValueError:  # a ragged sequence
            raw = np.asarray(None)
        if raw.dtype.kind not in "biuf":
            raise ValueError(f"{name} must be a real array of shape {shape}, got {a!r}")
        a = np.ascontiguousarray(raw, dtype=np.float64)
        if a.shape != shape:
            if shape[-1] != 1 or a.shape != shape[:-1]:
                one = " (or a scalar)" if shape == (1,) else ""
                raise ValueError(f"{name} must have shape {shape}{one}, got shape {a.shape}")
            a = a.reshape(shape)
    s = sum(a.tolist()) if a.ndim == 1 else float(a.sum())  # one pass; the exact check only on overflow
    if s - s != 0.0 and not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite (no NaN or inf) with shape {shape}, got {a!r}")
    return a


def initial_states(model: SDCModel, options: dict[str, Any] | None, shape: tuple[int, ...]) -> np.ndarray | None:
    """The exact initial states that ``reset(options=...)`` asks for, validated: ``None`` (no
    ``"initial_state"``), or an array of ``shape`` (``(n,)``, or ``(N, n)`` where a state ``(n,)``
    is given to every copy), each state finite and inside the safe region.

    :raises ValueError: for an unknown option, a wrong shape or a state outside the safe region.
    """
    if not options:
        return None
    unknown = set(options) - set(RESET_OPTIONS)
    if unknown:
        raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: {list(RESET_OPTIONS)}")
    given = options.get("initial_state")
    if given is None:
        return None
    if len(shape) == 1:
        return check_state(model, given, "initial_state")
    try:
        states = np.broadcast_to(np.asarray(given, dtype=np.float64), shape)
    except ValueError as exc:
        raise ValueError(f"initial_state must have shape {shape[1:]} or {shape}") from exc
    return np.array([check_state(model, x, "initial_state") for x in states])


def observation_bounds(model: SDCModel) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``(low (p,), high (p,))`` of the observation space of an env over ``model``.

    When the safe region is a finite box and ``h`` is affine (``C(x)`` constant over the box),
    the image of the box under ``h`` padded by ``OBS_PAD_SIGMAS`` measurement standard
    deviations; otherwise ``(-inf, inf)``. Observations are clipped to these bounds, which only
    ever acts on the last step of an episode that leaves the safe region.
    """
    n, p = model.n_state, model.n_obs
    unbounded = (np.full(p, -np.inf), np.full(p, np.inf))
    if not (np.all(np.isfinite(model.state_low)) and np.all(np.isfinite(model.state_high))) or n > 12:
        return unbounded
    corners = np.array(list(itertools.product(*zip(model.state_low, model.state_high, strict=True))))
    with np.errstate(all="ignore"):
        if not np.allclose(np.asarray(model.C(corners)), np.asarray(model.C(model.x_target)), rtol=1e-12,
                           atol=1e-12):
            return unbounded
        y = np.asarray(model.h(corners), dtype=np.float64).reshape(len(corners), p)
        pad = OBS_PAD_SIGMAS * np.sqrt(np.diag(model.meas_cov))
        low, high = y.min(axis=0) - pad, y.max(axis=0) + pad
    return (low, high) if np.all(np.isfinite(low)) and np.all(np.isfinite(high)) else unbounded


# ------------------------------------------------------------------------ the configuration
def _frozen(a: Any) -> np.ndarray:
    arr = np.array(a, dtype=np.float64)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class SimConfig:
    """Everything the simulator needs, validated once by :func:`sim_config` (whose arguments the
    other fields are); arrays are read-only float64.

    :param prior_follows_initial: ``prior_mean`` was not given: a single env moves it to the
        state set by ``reset(options={"initial_state": ...})``.
    :param obs_low: lower observation bound ``(p,)`` (:func:`observation_bounds`).
    :param obs_high: upper observation bound ``(p,)``.
    :param custom_region: the model overrides :meth:`SDCModel.in_safe_region` (the envs then
        check that too, after the box ``[state_low, state_high]``).
    :param constants: the kernel's constants ``(14, q, q)``, ``q = max(n, m, p, 4)``, one slice
        each (vectors in row 0, matrices top left): ``(dt, RK4 step, substeps, Euler-Maruyama
        flag)``, action box low and high, ``x*``, ``Q``, ``R``, state-noise factor (``dt Lw`` or
        ``sqrt(dt) G``), ``Lv``, state box low and high, observation box low and high, initial
        mean, ``L0``.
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
    obs_low: np.ndarray
    obs_high: np.ndarray
    custom_region: bool
    constants: np.ndarray
    params: np.ndarray
    nominal_model: SDCModel
    param_space: ParamSpace
    faults: Faults
    process_noise_scale: float = 1.0
    meas_noise_scale: float = 1.0

    @property
    def dt(self) -> float:
        """Sample time in s."""
        return float(self.model.dt)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(n, m, p)``: state, action and measurement dimensions."""
        return self.model.n_state, self.model.n_action, self.model.n_obs

    def spaces(self) -> tuple[spaces.Box, spaces.Box]:
        """``(action_space, observation_space)`` of one copy: float64 Boxes ``(m,)`` and ``(p,)``."""
        model = self.model
        act = spaces.Box(model.action_low, model.action_high, shape=(model.n_action,), dtype=np.float64)
        return act, spaces.Box(self.obs_low, self.obs_high, shape=(model.n_obs,), dtype=np.float64)

    def kernel(self) -> Callable[..., int]:
        """The step kernel of this model (:func:`simulator_kernel`)."""
        return simulator_kernel(self.model.rows())


def sim_config(model: SDCModel, *, initial_state: Any = None, initial_state_cov: Any = 0.0, prior_mean: Any = None,
               prior_cov: Any = None, integrator: str = "rk4", process_intensity: Any = None,
               nominal_model: SDCModel | None = None, param_space: ParamSpace | None = None,
               faults: Faults | None = None, process_noise_scale: Any = 1.0, meas_noise_scale: Any = 1.0) -> SimConfig:
    """Validate an env's arguments and build its :class:`SimConfig` (the single env's and the vector env's).

    :param model: the :class:`SDCModel` to simulate. Its parameters are read once, here.
    :param initial_state: mean initial state ``(n,)``, finite, in the safe region (default ``x*``).
    :param initial_state_cov: covariance ``(n, n)`` (a scalar ``s``: ``s I``; a vector: a
        diagonal) of a Gaussian randomisation of the initial state; symmetric PSD.
    :param prior_mean: an estimator's initial mean ``(n,)`` (default: the initial state).
    :param prior_cov: its covariance ``(n, n)`` (default ``I``).
    :param integrator: ``"rk4"`` or ``"euler-maruyama"``.
    :param process_intensity: white-noise intensity ``(n, n)`` of ``"euler-maruyama"`` ((state
        units)^2 / s), default ``model.process_cov * dt``; not accepted with ``"rk4"``.
    :param nominal_model: the model given to estimators and controllers (default: ``model``).
    :param param_space: the truth's parameters and their per-episode distribution (default: none drawn).
    :param faults: the measurement and input faults (:class:`~sdre_gym.envs.faults.Faults`; default: none).
    :param process_noise_scale: factor ``>= 0`` on the truth's process-noise standard deviation
        (the nominal covariances stay what the filters assume).
    :param meas_noise_scale: the same on the measurement noise.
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
    x0_cov = check_covariance(initial_state_cov, "initial_state_cov", n)
    follows = prior_mean is None
    mean = x0.copy() if follows else as_finite_array(prior_mean, "prior_mean", (n,))
    cov = np.eye(n) if prior_cov is None else check_covariance(prior_cov, "prior_cov", n)
    em = integrator == "euler-maruyama"
    intensity = model.process_cov * dt if process_intensity is None else check_covariance(
        process_intensity, "process_intensity", n)
    scale_w = check_number(process_noise_scale, "process_noise_scale", 0.0)
    scale_v = check_number(meas_noise_scale, "meas_noise_scale", 0.0)
    olo, ohi = observation_bounds(model)
    q = max(n, m, p, 4)
    consts = np.zeros((14, q, q))
    consts[_SCALARS, 0, :4] = dt, dt / substeps, float(substeps), 1.0 if em else 0.0
    for j, vec in ((_ULO, model.action_low), (_UHI, model.action_high), (_XT, model.x_target),
                   (_SLO, model.state_low), (_SHI, model.state_high), (_OLO, olo), (_OHI, ohi), (_X0, x0)):
        consts[j, 0, :len(vec)] = vec
    noise = (psd_factor(intensity) * math.sqrt(dt) if em else psd_factor(model.process_cov) * dt) * scale_w
    for j, mat in ((_Q, model.Q), (_R, model.R), (_W, noise), (_V, psd_factor(model.meas_cov) * scale_v),
                   (_L0, psd_factor(x0_cov))):
        consts[j, :len(mat), :len(mat)] = mat
    return SimConfig(
        model=model, integrator=integrator, process_intensity=_frozen(intensity), initial_state=_frozen(x0),
        initial_state_cov=_frozen(x0_cov), prior_mean=_frozen(mean), prior_cov=_frozen(cov),
        prior_follows_initial=follows, obs_low=_frozen(olo), obs_high=_frozen(ohi),
        custom_region=type(model).in_safe_region is not SDCModel.in_safe_region,
        constants=_frozen(consts), params=_frozen(np.asarray(rows.params).reshape(1, -1)),
        nominal_model=model if nominal_model is None else nominal_model,
        param_space=ParamSpace.build(model, (), None, None, {}) if param_space is None else param_space,
        faults=Faults() if faults is None else faults, process_noise_scale=scale_w, meas_noise_scale=scale_v,
    )


# ---------------------------------------------------------------------------- the kernel
@kernel_factory
def simulator_kernel(rows: ModelRows) -> Callable[..., int]:
    """The simulator's reset and step of a batch of copies, on a model's rows.

    ``simulate(mode (N,) int8, X (N, n), U (N, m), D (Nd, m), Z (N, n + p), P (Np, k), C, Ua (N, m),
    Y (N, p), reward (N,), code (N,) int8) -> int`` (the number of copies whose episode ended),
    copy ``i`` with parameters ``P[min(i, Np - 1)]`` and input disturbance ``D[min(i, Nd - 1)]``,
    ``C`` the constants of :class:`SimConfig`. ``mode[i] == STEP``: ``Ua[i]`` = ``U[i]`` clipped,
    ``reward[i]`` at the state before the step and ``Ua[i]``, ``X[i]`` <- ``Phi(X[i], Ua[i] + D[i]) +
    W Z[i, :n]``, ``code[i]`` 0 (inside the safe region), 1 (left it) or 2 (non-finite state).
    ``RESET``: ``X[i] = x0 + L0 Z[i, :n]``, ``RESET_EXACT``: ``X[i]`` kept; both zero ``Ua[i]``,
    ``reward[i]``, ``code[i]``. Either way ``Y[i] = h(X[i]) + Lv Z[i, n:]`` (docs/envs.md, "Simulation").
    ``SKIP``: nothing.
    """
    frow, hrow = rows.f, rows.h
    flow = flow_kernel(rows)
    n_c, m_c, p_c = rows.dims or (0, 0, 0)  # constants where declared: the compiled loops unroll

    def simulate(mode, X, U, D, Z, P, C, Ua, Y, reward, code):  # pragma: no cover - compiled or run as is
        N = X.shape[0]
        n, m, p = n_c or X.shape[1], m_c or Ua.shape[1], p_c or Y.shape[1]
        dt, h, k, em = C[_SCALARS, 0, 0], C[_SCALARS, 0, 1], int(C[_SCALARS, 0, 2]), C[_SCALARS, 0, 3] != 0.0
        ulo, uhi, xt, x0 = C[_ULO, 0, :m], C[_UHI, 0, :m], C[_XT, 0, :n], C[_X0, 0, :n]
        slo, shi, olo, ohi = C[_SLO, 0, :n], C[_SHI, 0, :n], C[_OLO, 0, :p], C[_OHI, 0, :p]
        Q, R, W, V, L0 = C[_Q, :n, :n], C[_R, :m, :m], C[_W, :n, :n], C[_V, :p, :p], C[_L0, :n, :n]
        work = np.empty((5, n))
        x, xn, u, y = np.empty(n), np.empty(n), np.empty(m), np.empty(p)  # xn: the state after the step
        ud = np.empty(m)  # the action the dynamics see: applied plus disturbance
        per_copy, per_copy_d = P.shape[0] > 1, D.shape[0] > 1
        prm, d = P[0], D[0]
        ended = 0
        for i in range(N):
            mi = mode[i]
            if mi == SKIP:
                continue
            if per_copy:
                prm = P[i]
            if per_copy_d:
                d = D[i]
            if mi == STEP:
                for j in range(m):  # the applied action
                    v = U[i, j]
                    u[j] = ulo[j] if v < ulo[j] else (uhi[j] if v > uhi[j] else v)
                    Ua[i, j] = u[j]
                    ud[j] = u[j] + d[j]
                for a in range(n):
                    x[a] = X[i, a]
                cost = 0.0  # e'Qe + u'Ru, e = x - x*
                for a in range(n):
                    s = 0.0
                    for b in range(n):
                        s += Q[a, b] * (x[b] - xt[b])
                    cost += (x[a] - xt[a]) * s
                for a in range(m):
                    s = 0.0
                    for b in range(m):
                        s += R[a, b] * u[b]
                    cost += u[a] * s
                cost *= dt
                reward[i] = -cost if cost <= _DBL_MAX else -_DBL_MAX  # NaN counts as the cap too
                if em:
                    frow(x, ud, prm, xn)
                    for a in range(n):
                        xn[a] = x[a] + xn[a] * dt
                else:
                    flow(x, ud, prm, h, k, xn, work)
                c = 0
                for a in range(n):  # process noise, safe region
                    s = 0.0
                    for b in range(n):
                        s += W[a, b] * Z[i, b]
                    v = xn[a] + s
                    xn[a] = v
                    X[i, a] = v
                    if not math.isfinite(v):
                        c = 2
                    elif c == 0 and (v < slo[a] or v > shi[a]):
                        c = 1
                hrow(xn if c != 2 else x, prm, y)  # a non-finite state is measured at the last finite one
                code[i] = c
                ended += c != 0
            else:  # a reset: the initial state and its measurement
                for a in range(n):
                    if mi == RESET:
                        s = 0.0
                        for b in range(n):
                            s += L0[a, b] * Z[i, b]
                        X[i, a] = x0[a] + s
                    x[a] = X[i, a]
                for j in range(m):
                    Ua[i, j] = 0.0
                reward[i] = 0.0
                code[i] = 0
                hrow(x, prm, y)
            for a in range(p):  # measurement noise; the observation finite and in its box
                s = 0.0
                for b in range(p):
                    s += V[a, b] * Z[i, n + b]
                v = y[a] + s
                v = min(max(0.0 if v != v else v, olo[a]), ohi[a])
                Y[i, a] = min(max(v, -_DBL_MAX), _DBL_MAX)
        return ended

    return quiet_if_python(simulate, rows.jit)


# ------------------------------------------------------------------------------ the env
def state_property(buffer: str, doc: str) -> property:
    """The ``state`` of an env whose true states are the array attribute ``buffer``: reading gives a
    copy, assigning an array of the same shape sets it.

    :raises ValueError: on assigning another shape."""

    def get(self: Any) -> np.ndarray:
        return getattr(self, buffer).copy()

    def put(self: Any, value: Any) -> None:
        x, buf = np.asarray(value, dtype=np.float64), getattr(self, buffer)
        if x.shape != buf.shape:
            raise ValueError(f"state must have shape {buf.shape}, got {x.shape}")
        buf[:] = x

    return property(get, put, doc=doc)


class BatchSetup:
    """What the single and the vector env set up alike from a :class:`SimConfig`: the attributes
    read from it and the kernel's buffers of ``N`` copies (``_X (N, n)``, ``_Z (N, n + p)``), kept
    through pickling and deep copies without the compiled kernel (rebuilt by :meth:`_bind`)."""

    _unpickled: ClassVar[tuple[str, ...]] = ("_kernel",)

    def _setup(self, cfg: SimConfig, N: int) -> None:
        n, _, p = cfg.shape
        self.config, self.model, self.dt, self.nominal_model = cfg, cfg.model, cfg.dt, cfg.nominal_model
        for name in ("initial_state", "prior_mean", "prior_cov"):
            setattr(self, name, getattr(cfg, name).copy())
        # writable copies of the constants: the kernel sees one array type, also after a deep copy or unpickling
        self._consts = np.array(cfg.constants)
        self._pert = Perturbations(cfg.param_space, cfg.faults, cfg.params, N, cfg.shape,
                                   cfg.model.h(cfg.initial_state))
        self._X, self._Z = np.tile(cfg.initial_state, (N, 1)), np.zeros((N, n + p))

    def _bind(self) -> None:
        self._kernel = self.config.kernel()

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._unpickled}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind()


class SDREEnv(BatchSetup, gym.Env[np.ndarray, np.ndarray]):
    """Gymnasium env simulating an SDC model with process and measurement noise: the observation
    is the measurement ``y = h(x) + v`` ``(p,)``, the step :func:`simulator_kernel` on a batch of one.

    :param model: the :class:`SDCModel` to simulate, read once; subclasses that set
        :attr:`model_cls` build it from model keywords instead.
    :param render_mode: ``None``, ``"human"`` or ``"rgb_array"``.
    :param kwargs: the keywords of :func:`sim_config` and, with :attr:`model_cls`, the model's.

    Attributes: ``model``, ``nominal_model``, ``config`` (the :class:`SimConfig`), ``state``,
    ``t``, ``dt`` (s), and the configuration's ``initial_state``, ``initial_state_cov``,
    ``prior_mean``, ``prior_cov``, ``integrator``, ``process_intensity``. The ``info`` keys are
    in docs/envs.md ("What both share"). Subclasses may override :meth:`_draw`.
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
    #: the model's physical parameters: reported in ``info["params"]``, drawn by ``param_dist``
    parameter_names: ClassVar[tuple[str, ...]] = ()
    #: phase-plane view ``((x0_min, x0_max), (x1_min, x1_max))`` (``None``: from the safe region)
    phase_extent: ClassVar[tuple[tuple[float, float], tuple[float, float]] | None] = None

    @classmethod
    def build_config(cls, model: SDCModel | None = None, *, initial_state: Any = None, prior_mean: Any = None,
                     nominal: Any = None, param_dist: Any = None, input_disturbance: Any = None,
                     dropout: Any = 0.0, delay: Any = 0, outliers: Any = None, missing_fill: str = "nan",
                     process_noise_scale: Any = 1.0, meas_noise_scale: Any = 1.0, **kwargs: Any) -> SimConfig:
        """The :class:`SimConfig` of this env class from its keywords (the single and the vector env's):
        a ready ``model`` or the model keywords for :attr:`model_cls`, and :func:`sim_config`'s, with
        ``initial_state`` defaulting to :attr:`default_initial_state` and ``prior_mean`` to the
        target where :attr:`prior_at_target`. The keywords of model mismatch and faults (``nominal``,
        ``param_dist`` over :attr:`parameter_names`, ``input_disturbance``, ``dropout``, ``delay``,
        ``outliers``, ``missing_fill``, ``process_noise_scale``, ``meas_noise_scale``), each off by
        default, are documented in docs/robustness.md.

        :raises TypeError: when ``model`` is not an :class:`SDCModel` or is needed and missing.
        :raises ValueError: naming the offending argument."""
        names = ("initial_state_cov", "prior_cov", "integrator", "process_intensity")
        options = {k: kwargs.pop(k) for k in names if k in kwargs}
        if model is not None and kwargs:
            raise ValueError(f"pass either model or model keywords, not both (got model and {sorted(kwargs)})")
        model_cls = cls.model_cls if model is None else None
        if model is None:
            if model_cls is None:
                raise TypeError(f"model must be an SDCModel, got None ({cls.__name__} has no model_cls)")
            if "substeps" in kwargs:
                kwargs["substeps"] = check_int(kwargs["substeps"], "substeps", 1, MAX_SUBSTEPS)
            model = model_cls(**kwargs)
        if not isinstance(model, SDCModel):
            raise TypeError(f"model must be an SDCModel, got {type(model).__name__}")
        nominal_model = build_nominal(nominal, model, model_cls, kwargs)
        space = ParamSpace.build(model, cls.parameter_names, param_dist, model_cls, kwargs)
        faults = Faults.build(model.n_action, input_disturbance=input_disturbance, dropout=dropout, delay=delay,
                              outliers=outliers, missing_fill=missing_fill)
        return sim_config(model, initial_state=cls.default_initial_state if initial_state is None else initial_state,
                          prior_mean=model.x_target if prior_mean is None and cls.prior_at_target else prior_mean,
                          nominal_model=nominal_model, param_space=space, faults=faults,
                          process_noise_scale=process_noise_scale, meas_noise_scale=meas_noise_scale, **options)

    def __init__(self, model: SDCModel | None = None, *, render_mode: str | None = None, **kwargs: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        cfg = type(self).build_config(model, **kwargs)
        _, m, p = cfg.shape
        self._setup(cfg, 1)  # a batch of one
        self.render_mode, self.integrator = render_mode, cfg.integrator
        self.metadata = {**type(self).metadata, "render_fps": max(1, round(1.0 / self.dt))}
        self.initial_state_cov, self.process_intensity = cfg.initial_state_cov.copy(), cfg.process_intensity.copy()
        self.action_space, self.observation_space = cfg.spaces()
        self._Ua, self._Y, self._reward, self._code = np.zeros((1, m)), np.zeros((1, p)), np.zeros(1), np.zeros(
            1, dtype=np.int8)
        self._modes = tuple(np.array([mode], dtype=np.int8) for mode in (STEP, RESET, RESET_EXACT))
        # nothing drawn or changed beyond the noise: the step is the bare kernel call
        self._plain = not (cfg.faults.on or cfg.param_space.random)
        self._k = 0
        self._needs_reset = True
        self._trail: deque[tuple[float, ...]] | None = deque(maxlen=self.trail_length) if render_mode else None
        self._screen: Any = None
        self._clock: Any = None
        self._bind()

    _unpickled = ("_kernel", "_xrow", "_yrow", "_urow")

    def _bind(self) -> None:
        super()._bind()
        self._xrow, self._yrow, self._urow = self._X[0], self._Y[0], self._Ua[0]

    @property
    def t(self) -> float:
        """Time of ``self.state`` in seconds since the last reset."""
        return self._k * self.dt

    state = state_property("_xrow", "The true state ``(n,)`` (a copy); assigning an ``(n,)`` array sets it.")

    def _info(self, reason: str | None, y: np.ndarray) -> dict[str, Any]:
        return {"state": self._xrow.copy(), "action": self._urow.copy(), "measurement": y.copy(),
                "t": self._k * self.dt, "termination_reason": reason, **self._pert.info(True)}

    # --------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        :param seed: seeds ``self.np_random`` (and with it every noise draw); a Python or numpy integer.
        :param options: ``{"initial_state": (n,)}`` sets the initial state exactly (no
            randomisation; it must be finite and in the safe region); ``{"params": {name: value}}``
            sets the truth's parameters for this episode (over ``param_dist``'s draws).
        :returns: ``(observation (p,), info)``; the observation is ``h(x0) + v0`` (missing, with
            ``delay > 0``, until the measurement arrives).
        """
        cfg = self.config
        x_fixed = initial_states(cfg.model, options, (cfg.model.n_state,))
        if options and "reset_mask" in options:
            raise ValueError("options['reset_mask'] is a vector env's partial reset; a single env resets whole")
        fixed = cfg.param_space.check_fixed(options["params"]) if options and "params" in options else None
        super().reset(seed=int(seed) if isinstance(seed, np.integer) else seed)
        if x_fixed is not None:
            self._xrow[:] = x_fixed
        pert = self._pert
        pert.seed(None if seed is None else int(seed), self.np_random)
        if self._plain and fixed is None and not pert.changed:
            self.np_random.standard_normal(out=self._Z)
        else:
            pert.draw(self.np_random, self._Z, _RESETTING, fixed)
            self.model = pert.models[0] or cfg.model
        self._kernel(self._modes[1 if x_fixed is None else 2], self._X, self._Ua, pert.D, self._Z, pert.P,
                     self._consts, self._Ua, self._Y, self._reward, self._code)
        y = self._yrow if self._plain else pert.deliver(self._Y, _ZERO_STEPS, _RESETTING)[0]
        if self.config.prior_follows_initial:
            self.prior_mean = (x_fixed if x_fixed is not None else self.initial_state).copy()
        self._k = 0
        self._needs_reset = False
        if self._trail is not None:
            self._trail.clear()
            self._trail.append(tuple(self._xrow.tolist()))
        if self.render_mode == "human":
            self.render()
        return y.copy(), self._info(None, y)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` over one sample interval ``dt``.

        :param action: ``(m,)`` in the model's action units (a scalar when ``m == 1``), clipped to
            the action box; NaN, inf or complex values raise ValueError.
        :returns: ``(observation (p,), reward, terminated, truncated=False, info)``; ``terminated``
            when the new state leaves the safe region or is not finite (then call :meth:`reset`).
        """
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and again after a non-finite state ended the episode)")
        a = check_actions(action, self._urow.shape)
        pert = self._pert
        if self._plain:
            self.np_random.standard_normal(out=self._Z)
        else:
            pert.draw(self.np_random, self._Z, None)
            pert.disturb(np.array([self._k]), self._X, self.dt)
        ended = self._kernel(self._modes[0], self._X, a.reshape(1, -1), pert.D, self._Z, pert.P, self._consts,
                             self._Ua, self._Y, self._reward, self._code)
        self._k += 1
        y = self._yrow if self._plain else pert.deliver(self._Y, np.array([self._k]), None)[0]
        reason = None
        if ended:
            reason = TERMINATION_REASONS[self._code[0]]
            self._needs_reset = reason == "non_finite_state"
        elif self.config.custom_region and not bool(self.model.in_safe_region(self._xrow)):
            reason = "left_safe_region"
        if self._trail is not None:
            self._trail.append(tuple(self._xrow.tolist()))
            if self.render_mode == "human":
                self.render()
        return y.copy(), self._reward.item(), reason is not None, False, self._info(reason, y)

    # -------------------------------------------------------------- rendering
    def render(self) -> np.ndarray | None:
        """Draw the current state: an ``(H, W, 3)`` uint8 frame in ``"rgb_array"`` mode, a window
        in ``"human"`` mode (``None`` returned)."""
        if self.render_mode is None:
            gym.logger.warn("You are calling render method without specifying any render mode. You can specify the "
                            "render_mode at initialization, "
                            f'e.g. gym.make("{self.spec.id if self.spec else "..."}", render_mode="rgb_array")')
            return None
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        try:
            import pygame
        except ImportError as exc:
            raise gym.error.DependencyNotInstalled(
                'pygame is not installed, run `pip install "gymnasium[classic_control]"`') from exc
        size = self.screen_size
        if self._screen is None:
            pygame.display.init()
            human = self.render_mode == "human"
            self._screen = pygame.display.set_mode((size, size)) if human else pygame.Surface((size, size))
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

    def _phase_view(self) -> tuple[tuple[float, float], tuple[float, float]]:
        if self.phase_extent is not None:
            return self.phase_extent
        model, view = self.model, []
        half = 3.0 * max(1.0, float(np.max(np.abs(self.initial_state - model.x_target))))
        for i in range(2):
            c = float(model.x_target[i]) if i < model.n_state else 0.0
            lo, hi = c - half, c + half
            if i < model.n_state:
                lo, hi = max(lo, float(model.state_low[i])), min(hi, float(model.state_high[i]))
            view.append((lo, hi))
        return view[0], view[1]

    def _draw(self, surface: Any) -> None:
        """Subclass hook: draw the current state on the pygame ``surface`` (y axis down).

        Default: the phase plane of the first two state components (the second is 0 when
        ``n == 1``) with the target as a cross and a fading trail of the last ``trail_length`` states.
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
        for i in range(1, len(pts)):
            w = i / len(pts)  # 0: oldest (faded to white), 1: newest
            pygame.draw.line(surface, tuple(int(255 + (c - 255) * w) for c in (51, 102, 204)), pts[i - 1], pts[i], 2)
        if pts:
            pygame.draw.circle(surface, point, pts[-1], 7)

    def close(self) -> None:
        """Close the pygame window or surface (safe to call more than once)."""
        if self._screen is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self._screen = self._clock = None
