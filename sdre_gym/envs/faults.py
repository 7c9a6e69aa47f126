"""Model mismatch, randomised parameters and faults: one implementation for the single and the vector env.

The envs simulate a *truth* and hand their estimators and controllers a *nominal* model
(``nominal=``; the truth itself by default). Everything here works on a batch of ``N`` copies;
the single env is a batch of one (``docs/design.md``, "Robustness: mismatch, randomised parameters
and faults"). The order of the random draws is in docs/robustness.md, "Seeding".
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sdre_gym.models.base import SDCModel
from sdre_gym.validation import as_finite_array, check_int

__all__ = ["Disturbance", "Faults", "ParamSpace", "Perturbations", "DISTRIBUTIONS", "MISSING_FILLS", "FAULT_SPAWN_KEY",
           "build_nominal"]

#: spawn key of the measurement faults' generator: ``SeedSequence(seed, spawn_key=(FAULT_SPAWN_KEY,))``
FAULT_SPAWN_KEY = 0xFA17
#: the parameter distributions of ``param_dist``: ``(name, a, b)``
DISTRIBUTIONS = ("uniform", "normal", "loguniform")
#: what the observation holds while the measurement is missing: NaN, or the last measurement received
MISSING_FILLS = ("nan", "hold")
_KINDS = ("constant", "step", "impulse", "sine")


def check_number(value: Any, name: str, low: float = -math.inf, high: float = math.inf, *,
                 low_open: bool = False) -> float:
    """``value`` (not a bool) as a finite float in ``[low, high]`` (``(low, high]`` with ``low_open``).
    :raises ValueError: naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < low or v > high or (low_open and v == low):
        span = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high == math.inf else ']'}"
        raise ValueError(f"{name} must be a finite number in {span}, got {value!r}")
    return v


# ------------------------------------------------------------------------------ disturbance
@dataclass(frozen=True, eq=False)
class Disturbance:
    """An input disturbance ``d(t, x)`` ``(m,)`` in action units, added to the applied (clipped) action.

    Built by :meth:`parse` from the env keyword ``input_disturbance``: a number or an ``(m,)``
    sequence (a constant), ``("step", t0, value)``, ``("impulse", t0, value)``, ``("sine",
    amplitude, frequency, phase=0)`` or a callable ``(t, x) -> (m,)``; what each means, with
    units: docs/robustness.md, "The keywords".
    """

    kind: str
    value: np.ndarray
    t0: float = 0.0
    frequency: float = 0.0
    phase: float = 0.0
    fn: Callable[[float, np.ndarray], Any] | None = None

    @classmethod
    def parse(cls, spec: Any, m: int) -> Disturbance | None:
        """The disturbance of ``spec`` for ``m`` actions (``None`` for ``spec=None``).
        :raises ValueError: naming ``input_disturbance`` on a malformed spec."""
        name = "input_disturbance"
        if spec is None:
            return None
        if callable(spec):
            return cls("callable", np.zeros(m), fn=spec)

        def vec(v: Any, label: str = name) -> np.ndarray:
            return as_finite_array(np.broadcast_to(v, (m,)), label, (m,))

        if isinstance(spec, tuple | list) and spec and isinstance(spec[0], str):
            kind, args = spec[0], tuple(spec[1:])
            if kind not in _KINDS:
                raise ValueError(f"{name} kind must be one of {_KINDS}, got {kind!r}")
            if kind == "constant" and len(args) == 1:
                return cls("constant", vec(args[0]))
            if kind in ("step", "impulse") and len(args) == 2:
                t0 = check_number(args[0], f"{name} time", 0.0)
                return cls(kind, vec(args[1]), t0=t0)
            if kind == "sine" and len(args) in (2, 3):
                amp, freq = vec(args[0], f"{name} amplitude"), check_number(args[1], f"{name} frequency", 0.0)
                phase = check_number(args[2], f"{name} phase") if len(args) == 3 else 0.0
                return cls("sine", amp, frequency=freq, phase=phase)
            raise ValueError(f"{name}=({kind!r}, ...) takes the arguments documented in Disturbance, got {spec!r}")
        try:
            value = np.broadcast_to(np.asarray(spec, dtype=np.float64), (m,))
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a number, an ({m},) array, a (kind, ...) tuple or a callable, "
                             f"got {spec!r}") from None
        return cls("constant", as_finite_array(value, name, (m,)))

    def __call__(self, t: np.ndarray, X: np.ndarray, dt: float, out: np.ndarray) -> None:
        """Write ``d(t_i, X[i])`` into ``out (N, m)`` for the times ``t (N,)`` (s) and states ``X (N, n)``.
        :raises ValueError: when a callable returns a wrong shape or a non-finite value."""
        if self.kind == "constant":
            out[:] = self.value
        elif self.kind == "step":
            out[:] = np.where((t >= self.t0)[:, None], self.value, 0.0)
        elif self.kind == "impulse":
            out[:] = np.where(((t <= self.t0) & (self.t0 < t + dt))[:, None], self.value, 0.0)
        elif self.kind == "sine":
            out[:] = self.value * np.sin(2.0 * math.pi * self.frequency * t + self.phase)[:, None]
        else:
            m = out.shape[1]
            for i in range(out.shape[0]):
                d = np.asarray(self.fn(float(t[i]), X[i].copy()), dtype=np.float64)  # type: ignore[misc]
                if d.size != m or not np.all(np.isfinite(d)):
                    raise ValueError(f"input_disturbance(t, x) must return {m} finite values, got {d!r}")
                out[i] = d.reshape(m)


# ------------------------------------------------------------------------------ parameters
def build_nominal(nominal: Any, truth: SDCModel, model_cls: type | None, model_kwargs: dict[str, Any]) -> SDCModel:
    """The nominal model: the truth (``nominal=None``), a ready :class:`SDCModel`, or the truth's
    model keywords updated by a dict (envs built from model keywords only).

    :raises ValueError: naming ``nominal`` on an unknown keyword, an invalid value, or a model
        whose dimensions or sample time differ from the truth's.
    """
    if nominal is None:
        return truth
    if isinstance(nominal, dict):
        if model_cls is None:
            raise ValueError("nominal as a dict needs an env built from model keywords; pass an SDCModel instead")
        allowed = tuple(p.name for p in inspect.signature(model_cls.__init__).parameters.values()
                        if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD) and p.name != "self")
        unknown = sorted(set(nominal) - set(allowed))
        if unknown:
            raise ValueError(f"nominal: {unknown} are not keywords of {model_cls.__name__} (allowed: {list(allowed)})")
        try:
            model = model_cls(**{**model_kwargs, **nominal})
        except (TypeError, ValueError) as err:
            raise ValueError(f"nominal: {err}") from None
    elif isinstance(nominal, SDCModel):
        model = nominal
    else:
        raise ValueError(f"nominal must be None, a dict of model keywords or an SDCModel, got {type(nominal).__name__}")
    shape, want = ((mdl.n_state, mdl.n_action, mdl.n_obs) for mdl in (model, truth))
    if shape != want or float(model.dt) != float(truth.dt):
        raise ValueError(f"nominal must have the truth's dimensions (n, m, p) = {want} and dt = {truth.dt}, got "
                         f"{shape} and dt = {model.dt}")
    return model


@dataclass(frozen=True, eq=False)
class ParamSpace:
    """The truth's physical parameters: their values, and how an episode draws them.

    :param names: the parameters reported in ``info["params"]`` (the env class's
        ``parameter_names``), in order.
    :param base: their values in the env's truth model.
    :param dist: ``{name: (kind, a, b)}``: ``("uniform", low, high)``, ``("normal", mean, sd)``,
        ``("loguniform", low, high)``, drawn at each reset in this order.
    :param model_cls: the model class the env builds from ``model_kwargs``.
    """

    names: tuple[str, ...]
    base: tuple[float, ...]
    dist: tuple[tuple[str, str, float, float], ...]
    model_cls: type | None
    model_kwargs: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def build(cls, truth: SDCModel, names: tuple[str, ...], param_dist: Any, model_cls: type | None,
              model_kwargs: dict[str, Any]) -> ParamSpace:
        """Validate ``param_dist`` against the truth's parameters ``names``.
        :raises ValueError: naming ``param_dist`` on an unknown parameter or distribution, or bad bounds."""
        base = tuple(float(getattr(truth, k)) for k in names)
        dist: list[tuple[str, str, float, float]] = []
        if param_dist is not None:
            if not isinstance(param_dist, dict):
                raise ValueError(f"param_dist must be a dict {{name: (kind, a, b)}}, got {type(param_dist).__name__}")
            if param_dist and model_cls is None:
                raise ValueError("param_dist needs an env built from model keywords (it rebuilds the model)")
            for key, spec in param_dist.items():
                if key not in names:
                    raise ValueError(f"param_dist: {key!r} is not a parameter of {type(truth).__name__} "
                                     f"(parameters: {list(names)})")
                if not isinstance(spec, tuple | list) or len(spec) != 3 or spec[0] not in DISTRIBUTIONS:
                    raise ValueError(f"param_dist[{key!r}] must be (kind, a, b) with kind one of {DISTRIBUTIONS}, "
                                     f"got {spec!r}")
                kind = spec[0]
                a = check_number(spec[1], f"param_dist[{key!r}] a", 0.0 if kind == "loguniform" else -math.inf,
                            low_open=kind == "loguniform")
                b = check_number(spec[2], f"param_dist[{key!r}] b", 0.0 if kind == "normal" else a)
                if kind != "normal" and not a <= b:
                    raise ValueError(f"param_dist[{key!r}] needs low <= high, got {spec!r}")
                dist.append((key, kind, a, b))
        return cls(tuple(names), base, tuple(dist), model_cls, dict(model_kwargs))

    @property
    def random(self) -> bool:
        """Whether an episode draws its parameters."""
        return bool(self.dist)

    def draw(self, rng: np.random.Generator) -> dict[str, float]:
        """One draw of every parameter of ``dist`` from ``rng``, in order."""
        out: dict[str, float] = {}
        for key, kind, a, b in self.dist:
            if kind == "uniform":
                out[key] = float(rng.uniform(a, b))
            elif kind == "normal":
                out[key] = float(rng.normal(a, b))
            else:
                out[key] = float(math.exp(rng.uniform(math.log(a), math.log(b))))
        return out

    def check_fixed(self, params: Any) -> dict[str, Any]:
        """Validate ``reset(options={"params": ...})``. :raises ValueError: naming ``options['params']``."""
        if not isinstance(params, dict):
            raise ValueError(f"options['params'] must be a dict {{name: value}}, got {type(params).__name__}")
        if params and self.model_cls is None:
            raise ValueError("options['params'] needs an env built from model keywords")
        for key, v in params.items():
            if key not in self.names:
                raise ValueError(f"options['params']: {key!r} is not a parameter (parameters: {list(self.names)})")
            arr = np.asarray(v)
            if arr.dtype.kind not in "iuf" or arr.ndim > 1 or not np.all(np.isfinite(arr)):
                raise ValueError(f"options['params'][{key!r}] must be a finite number (or one per copy), got {v!r}")
        return dict(params)

    def model(self, values: dict[str, float]) -> SDCModel:
        """The truth with ``values`` in place of its parameters.
        :raises ValueError: naming ``param_dist`` when the model rejects a value."""
        assert self.model_cls is not None
        try:
            return self.model_cls(**{**self.model_kwargs, **values})
        except (TypeError, ValueError) as err:
            raise ValueError(f"param_dist/options['params'] gave an invalid model ({values}): {err}") from None


# ----------------------------------------------------------------------------- the faults
@dataclass(frozen=True, eq=False)
class Faults:
    """The env's fault keywords, validated (each off by default; their meaning: docs/robustness.md):
    ``disturbance`` (the parsed ``input_disturbance`` or ``None``), ``dropout``, ``delay``,
    ``outlier_rate`` and ``outlier_scale`` (``outliers``), ``missing_fill``."""

    disturbance: Disturbance | None = None
    dropout: float = 0.0
    delay: int = 0
    outlier_rate: float = 0.0
    outlier_scale: float = 1.0
    missing_fill: str = "nan"

    @classmethod
    def build(cls, m: int, *, input_disturbance: Any = None, dropout: Any = 0.0, delay: Any = 0,
              outliers: Any = None, missing_fill: str = "nan") -> Faults:
        """Validate the fault keywords. :raises ValueError: naming the keyword."""
        p = check_number(dropout, "dropout", 0.0, 1.0)
        k = check_int(delay, "delay", 0, 10**6, integral_float=False)
        rate, scale = 0.0, 1.0
        if outliers is not None:
            if not isinstance(outliers, tuple | list) or len(outliers) != 2:
                raise ValueError(f"outliers must be (rate, scale), got {outliers!r}")
            rate = check_number(outliers[0], "outliers rate", 0.0, 1.0)
            scale = check_number(outliers[1], "outliers scale", 1.0)
        if not isinstance(missing_fill, str) or missing_fill not in MISSING_FILLS:
            raise ValueError(f"missing_fill must be one of {MISSING_FILLS}, got {missing_fill!r}")
        return cls(Disturbance.parse(input_disturbance, m), p, k, rate, scale, missing_fill)

    @property
    def n_uniforms(self) -> int:
        """Uniforms each copy draws per reset or step: one per switched-on measurement fault."""
        return int(self.dropout > 0.0) + int(self.outlier_rate > 0.0)

    @property
    def on(self) -> bool:
        """Whether any fault is switched on."""
        return self.disturbance is not None or self.dropout > 0.0 or self.delay > 0 or self.outlier_rate > 0.0


def _fill(rng: np.random.Generator | list[np.random.Generator], method: Callable[..., Any], out: np.ndarray,
          idx: np.ndarray, every: bool) -> None:
    """Fill the rows ``idx`` of ``out`` by ``method`` (a :class:`numpy.random.Generator` method) of one
    generator per row (a list), or of one generator as one block (the whole of ``out`` when ``every``)."""
    if isinstance(rng, list):
        for i in idx:
            method(rng[i], out=out[i])
    elif every:
        method(rng, out=out)
    else:
        out[idx] = method(rng, (idx.size, out.shape[1]))


class Perturbations:
    """The per-copy state of the parameter draws and the faults of an env's ``N`` copies, built from
    the truth's :class:`ParamSpace`, the env's :class:`Faults`, the truth's parameter row ``params
    (1, k)`` (the kernel's ``P``), ``N``, ``shape = (n, m, p)`` and ``y_hold (p,)``, the measurement
    held before any arrives (``missing_fill="hold"``).

    Attributes: ``P`` (``(N, k)`` parameter rows when the env can change them, else ``(1, k)``),
    ``D`` (``(N, m)`` disturbances, ``(1, m)`` zeros without one), ``values`` (``(N, q)``: each
    copy's parameters in force, in the order of ``space.names``), ``models`` (a copy's truth
    where its parameters differ from the env's, else ``None``), ``missing``, ``outlier`` ``(N,)``.
    """

    def __init__(self, space: ParamSpace, faults: Faults, params: np.ndarray, N: int, shape: tuple[int, int, int],
                 y_hold: np.ndarray) -> None:
        n, m, p = shape
        self.space, self.faults, self.n = space, faults, n
        self.P = np.tile(params, (N, 1)) if space.model_cls is not None else np.array(params)
        self._base_row = np.array(params[0])
        self.D = np.zeros((N if faults.disturbance is not None else 1, m))
        self.values = np.tile(np.array(space.base, dtype=np.float64), (N, 1))
        self.models: list[SDCModel | None] = [None] * N
        self.changed = False  # some copy runs on parameters other than the env's
        self._base = dict(zip(space.names, space.base, strict=True))
        self._params0 = self._base.copy()  # copy 0's, as info reports them
        self._reports = faults.on  # info carries fault keys
        self.F = np.zeros((N, faults.n_uniforms)) if faults.n_uniforms else None
        self._fault_rng: np.random.Generator | list[np.random.Generator] | None = None
        # the delay line: the last delay + 1 measurements of each copy, and whether each is missing
        self._line, self._line_missing = np.zeros((N, faults.delay + 1, p)), np.ones((N, faults.delay + 1), dtype=bool)
        self._y_hold = np.array(y_hold, dtype=np.float64)
        self._held = np.tile(self._y_hold, (N, 1))
        self.missing, self.outlier = np.zeros(N, dtype=bool), np.zeros(N, dtype=bool)

    def seed(self, seeds: int | list[int] | None, rng: np.random.Generator) -> None:
        """Seed the faults' generator(s) at a seeded reset: one from ``seeds`` (an int), one per
        copy (a list), or, for ``None`` before any seed, one from ``rng`` (the env's generator)."""
        if self.F is None:
            return
        if seeds is None:
            if self._fault_rng is None:
                self._fault_rng = np.random.default_rng(rng.integers(2**63))
            return

        def spawn(s: int) -> np.random.Generator:
            return np.random.default_rng(np.random.SeedSequence(int(s), spawn_key=(FAULT_SPAWN_KEY,)))

        self._fault_rng = [spawn(s) for s in seeds] if isinstance(seeds, list) else spawn(seeds)

    def draw(self, rng: np.random.Generator | list[np.random.Generator], Z: np.ndarray,
             resetting: np.ndarray | None, fixed: dict[str, Any] | None = None,
             active: np.ndarray | None = None) -> None:
        """Draw a reset or step's randomness in the module's order, and apply it: the resetting
        copies' parameters (``fixed`` overrides the draws), the noise ``Z (N, n + p)`` (outliers
        scale their measurement part) and the fault uniforms.

        :param rng: one generator for every copy (drawn block by block), or one per copy ``(N,)``.
        :param resetting: ``(N,)`` copies starting an episode, or ``None`` (a step).
        :param fixed: ``{name: value or (N,) values}`` from ``reset(options={"params": ...})``.
        :param active: ``(N,)`` the copies that draw (``None``: all); the others keep their rows.
        :raises ValueError: when the drawn or fixed parameters give an invalid model.
        """
        space, F = self.space, self.F
        idx = np.arange(Z.shape[0]) if active is None else np.flatnonzero(active)
        draw = space.random and resetting is not None
        # each copy's parameters before its noise (with per-copy generators, as in a single env)
        draws = {int(i): space.draw(rng[i] if isinstance(rng, list) else rng)
                 for i in idx if resetting[i]} if draw else {}  # type: ignore[index]
        _fill(rng, np.random.Generator.standard_normal, Z, idx, active is None)
        if F is not None:
            if self._fault_rng is None:
                self.seed(None, rng[int(idx[0])] if isinstance(rng, list) else rng)
            _fill(self._fault_rng, np.random.Generator.random, F, idx, active is None)  # type: ignore[arg-type]
        if resetting is not None and (draw or fixed or self.changed):
            self._set_params(np.flatnonzero(resetting), draws, fixed or {})
        if self.faults.outlier_rate > 0.0:
            hit = F[idx, -1] < self.faults.outlier_rate  # type: ignore[index]
            self.outlier[idx] = hit
            Z[idx[hit], self.n:] *= self.faults.outlier_scale

    def _set_params(self, rows: np.ndarray, draws: dict[int, dict[str, float]], fixed: dict[str, Any]) -> None:
        space, base = self.space, self._base
        for i in rows:
            values = {**base, **draws.get(int(i), {})}
            for key, v in fixed.items():
                values[key] = float(np.broadcast_to(v, (self.values.shape[0],))[i]) if np.ndim(v) else float(v)
            if all(values[k] == b for k, b in base.items()):
                self.models[i], self.P[i] = None, self._base_row
            else:
                model = space.model(values)
                self.models[i], self.P[i] = model, model.rows().params
            self.values[i] = [values[k] for k in space.names]
        self.changed = any(m is not None for m in self.models)
        self._params0 = dict(zip(space.names, self.values[0].tolist(), strict=True))

    def disturb(self, steps: np.ndarray, X: np.ndarray, dt: float) -> None:
        """Before a step: the disturbances ``D`` at the times ``steps * dt`` (``steps (N,)`` since each
        copy's reset, ``dt`` s) and the states ``X (N, n)``."""
        if self.faults.disturbance is not None:
            self.faults.disturbance(steps * dt, X, dt, self.D)

    def deliver(self, Y: np.ndarray, steps: np.ndarray, resetting: np.ndarray | None,
                active: np.ndarray | None = None) -> np.ndarray:
        """The observations ``(N, p)`` from this call's measurements ``Y (N, p)``: dropped ones
        and those still under way (``delay``) are missing; sets :attr:`missing`.

        :param steps: ``(N,)`` steps since each copy's reset, counting this one (0 at a reset).
        :param resetting: ``(N,)`` copies reset at this call (their delay lines restart), or ``None``.
        :param active: ``(N,)`` the copies this call stepped or reset (``None``: all); the
            others' rows of ``Y`` are returned as they are.
        """
        f = self.faults
        if not (f.dropout > 0.0 or f.delay > 0):
            return Y
        rows = np.arange(Y.shape[0]) if active is None else np.flatnonzero(active)
        dropped = self.F[rows, 0] < f.dropout if f.dropout > 0.0 else np.zeros(rows.size, dtype=bool)  # type: ignore[index]
        if resetting is not None and resetting.any():
            self._line_missing[resetting] = True
            self._held[resetting] = self._y_hold
        k, s = f.delay, steps[rows]
        self._line[rows, s % (k + 1)] = Y[rows]
        self._line_missing[rows, s % (k + 1)] = dropped
        obs = Y.copy()
        obs[rows] = self._line[rows, (s - k) % (k + 1)]
        missing = self._line_missing[rows, (s - k) % (k + 1)] | (s < k)
        self.missing[rows] = missing
        gone, got = rows[missing], rows[~missing]
        obs[gone] = np.nan if f.missing_fill == "nan" else self._held[gone]
        self._held[got] = obs[got]
        return obs

    def info(self, single: bool) -> dict[str, Any]:
        """The keys this module adds to ``info``: ``"params"`` always; ``"measurement_missing"``
        (dropout or delay), ``"outlier"``, ``"disturbance"`` where switched on. Scalars and ``(m,)``
        for a single env, ``(N,)`` and ``(N, m)`` arrays for a vector env."""
        f = self.faults
        out: dict[str, Any] = {"params": self._params0.copy() if single else dict(
            zip(self.space.names, self.values.T.copy(), strict=True))}
        if not self._reports:
            return out
        if f.dropout > 0.0 or f.delay > 0:
            out["measurement_missing"] = bool(self.missing[0]) if single else self.missing.copy()
        if f.outlier_rate > 0.0:
            out["outlier"] = bool(self.outlier[0]) if single else self.outlier.copy()
        if f.disturbance is not None:
            out["disturbance"] = self.D[0].copy() if single else self.D.copy()
        return out
