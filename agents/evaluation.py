"""One evaluation for every agent: per-episode control and estimation metrics.

:func:`evaluate` runs any object with the stable-baselines3 ``predict()``
signature (an :class:`~agents.SDREAgent`, an :class:`~agents.LQRAgent`, a trained
stable-baselines3 model) on an env for ``n_episodes`` seeded episodes. Episode
``i`` is reset with seed ``seed + i``; sdre-gym envs draw their noise in a fixed
order independent of the actions, so two agents evaluated with the same seed see
the same noise realisation (common random numbers) and their metrics can be
compared pairwise.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

__all__ = ["EpisodeMetrics", "Predictor", "evaluate", "summarize", "json_safe", "DEFAULT_SETTLE_TOL"]

#: Settling band on the Euclidean state-error norm ``||x - x*||`` (state units). It sits
#: above the noise floor of both paper systems under full-state SDRE control with the
#: default noise (stationary error norm over 5 seeds: pendulum at most 0.025, Van der
#: Pol at most 0.15), so a settled run stays settled.
DEFAULT_SETTLE_TOL = 0.2


class Predictor(Protocol):
    """Anything with stable-baselines3's ``predict`` signature."""

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]: ...


@dataclass
class EpisodeMetrics:
    """Metrics of one episode. Times in s, errors in state units.

    :ivar seed: the reset seed.
    :ivar episode_return: sum of rewards.
    :ivar cost: quadratic cost ``J = sum_k (e_k' Q e_k + u_k' R u_k) dt`` with the model's
        weights (``-return`` for sdre-gym envs; ``nan`` without a model).
    :ivar length: steps taken.
    :ivar terminated: the episode ended by termination (left the safe region), not truncation.
    :ivar final_error: ``||x_T - x*||`` at the last step.
    :ivar settling_time: first time after which ``||x - x*|| <= settle_tol`` for the
        rest of the episode (``inf`` if never).
    :ivar peak_control: ``max_k |u_k|``; ``rms_control``: ``sqrt(mean_k |u_k|^2)``.
    :ivar est_mse: per-state mean squared estimation error over the episode (``nan`` when
        the env reports no ``estimation_error``).
    :ivar est_mae: per-state mean absolute estimation error over the episode (``nan`` when
        the env reports no ``estimation_error``).
    :ivar policy_time: mean wall time of one ``predict`` call, in s.
    :ivar trajectory: with ``evaluate(..., record=True)``: ``"t" (T+1,)`` in s, ``"x" (T+1, n)`` the true
        state, ``"obs" (T+1, d)`` the observations (the estimates, under an estimator wrapper),
        ``"measurement" (T+1, p)`` where the env reports them, and ``"action" (T, m)`` the applied
        actions; ``None`` otherwise.
    """

    seed: int
    episode_return: float
    cost: float
    length: int
    terminated: bool
    final_error: float
    settling_time: float
    peak_control: float
    rms_control: float
    est_mse: list[float] = field(default_factory=list)
    est_mae: list[float] = field(default_factory=list)
    policy_time: float = 0.0
    trajectory: dict[str, np.ndarray] | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _settling_time(err_norm: np.ndarray, dt: float, tol: float) -> float:
    outside = np.flatnonzero(err_norm > tol)
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    if last == err_norm.size - 1:
        return math.inf
    return (last + 1) * dt


def evaluate(
    agent: Predictor,
    env: gym.Env | gym.vector.VectorEnv,
    n_episodes: int = 10,
    seed: int = 0,
    *,
    deterministic: bool = True,
    settle_tol: float = DEFAULT_SETTLE_TOL,
    max_steps: int | None = None,
    include_initial: bool = False,
    record: bool = False,
) -> list[EpisodeMetrics]:
    """Run ``n_episodes`` seeded episodes and return their metrics: the one rollout loop.

    A single env runs its episodes one after the other; a vector env (Gymnasium's
    ``VectorEnv`` with ``NEXT_STEP`` autoreset, e.g. ``gym.make_vec("SDREPendulum-v0",
    num_envs=N, rng="per-env")``) runs them ``N`` at a time, as stable-baselines3's
    ``evaluate_policy`` does with a ``VecEnv``: round ``r`` resets with seed
    ``seed + r N``, so copy ``i`` runs the episode of seed ``seed + r N + i``, and each
    copy's first episode of the round is recorded (the steps after its end are ignored).
    With the per-env seeding of the native vector envs both give the same episodes.

    :param agent: any object with ``predict(obs, state, episode_start, deterministic)``;
        with a vector env it receives the batch of observations ``(N, ...)``.
    :param env: a single env or a vector env; the true state is read from
        ``info["state"]`` and the applied action from ``info["action"]`` when present.
    :param n_episodes: episodes to run, >= 1.
    :param seed: episode ``i`` is reset with ``seed + i``.
    :param deterministic: passed to ``predict``.
    :param settle_tol: settling band on ``||x - x*||``, in state units (> 0).
    :param max_steps: optional cap on steps per episode (the env's own limit applies anyway).
    :param include_initial: the estimation metrics also average the error of the estimate at the
        reset (``info["estimation_error"]`` of ``reset``), so over ``T + 1`` samples.
    :param record: keep each episode's trajectory (:attr:`EpisodeMetrics.trajectory`).
    :returns: one :class:`EpisodeMetrics` per episode, in seed order.
    """
    if isinstance(n_episodes, bool) or int(n_episodes) != n_episodes or n_episodes < 1:
        raise ValueError(f"n_episodes must be an integer in [1, inf), got {n_episodes!r}")
    if not settle_tol > 0:
        raise ValueError(f"settle_tol must be in (0, inf), got {settle_tol!r}")
    if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
        raise ValueError(f"max_steps must be None or an integer in [1, inf), got {max_steps!r}")
    vector = isinstance(env, gym.vector.VectorEnv)
    N = int(env.num_envs) if vector else 1
    results: list[EpisodeMetrics] = []
    first = int(seed)
    while len(results) < n_episodes:
        batch = _rollout(agent, env, vector, N, first, deterministic, max_steps, include_initial, record)
        results.extend(_metrics(env, ep, settle_tol, record) for ep in batch[: n_episodes - len(results)])
        first += N
    return results


@dataclass
class _Episode:
    seed: int
    states: np.ndarray
    actions: np.ndarray
    est_err: np.ndarray
    obs: np.ndarray
    meas: np.ndarray
    ret: float
    steps: int
    terminated: bool
    policy_time: float


def _block(info: dict[str, Any], key: str, N: int, vector: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """``info[key]`` as an ``(N, ...)`` float64 block with its ``(N,)`` mask (the rows present), or ``None``."""
    if key not in info:
        return None
    if not vector:
        return np.array(info[key], dtype=np.float64)[None], np.ones(1, dtype=bool)
    mask = np.array(info.get("_" + key, np.ones(N, dtype=bool)), dtype=bool)
    try:
        return np.array(info[key], dtype=np.float64), mask
    except (TypeError, ValueError):  # an object array, rows missing: keep the present ones
        rows = {int(i): np.asarray(info[key][i], dtype=np.float64) for i in np.flatnonzero(mask)}
        if not rows:
            return None
        out = np.full((N, *next(iter(rows.values())).shape), np.nan)
        for i, row in rows.items():
            out[i] = row
        return out, mask


def _stacked(blocks: list[tuple[np.ndarray, np.ndarray] | None]) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-step ``(N, ...)`` blocks and masks as one ``(T, N, ...)`` array and its ``(T, N)`` mask (``None``
    where no step has the key; a step without it is masked out)."""
    shown = [b for b in blocks if b is not None]
    if not shown:
        return None
    empty = (np.full_like(shown[0][0], np.nan), np.zeros_like(shown[0][1]))
    full = [empty if b is None else b for b in blocks]
    return np.stack([b[0] for b in full]), np.stack([b[1] for b in full])


def _cut(stack: tuple[np.ndarray, np.ndarray] | None, i: int, stop: int) -> np.ndarray:
    """Copy ``i``'s present rows among the first ``stop`` steps of a :func:`_stacked` ``stack``."""
    if stack is None:
        return np.zeros((0,))
    return stack[0][:stop, i][stack[1][:stop, i]]


def _rollout(
    agent: Predictor, env: Any, vector: bool, N: int, seed: int, deterministic: bool, max_steps: int | None,
    include_initial: bool = False, record: bool = False,
) -> list[_Episode]:
    """One episode per copy (one for a single env), starting from ``seed + i``. Each step is kept as
    ``(N, ...)`` blocks, cut into the episodes at the end (the steps after a copy's end are dropped)."""
    obs, info = env.reset(seed=seed)
    ones = np.ones(N, dtype=bool)
    states, meas = [_block(info, "state", N, vector)], [_block(info, "measurement", N, vector) if record else None]
    errs = [_block(info, "estimation_error", N, vector) if include_initial else None]
    observations = [(np.array(obs if vector else [obs], dtype=np.float64), ones)] if record else []
    actions: list[tuple[np.ndarray, np.ndarray] | None] = []
    ret, policy_time = np.zeros(N), np.zeros(N)
    length, terminated = np.zeros(N, dtype=np.int64), np.zeros(N, dtype=bool)
    live = ones.copy()
    rnn_state, episode_start = None, ones.copy()
    while live.any():
        t0 = time.perf_counter()
        action, rnn_state = agent.predict(obs, state=rnn_state, episode_start=episode_start,
                                          deterministic=deterministic)
        dt_policy = time.perf_counter() - t0
        episode_start = np.zeros((N,), dtype=bool)
        obs, reward, term, trunc, info = env.step(action)
        policy_time[live] += dt_policy
        ret[live] += np.atleast_1d(np.asarray(reward, dtype=np.float64))[live]
        length[live] += 1
        applied = _block(info, "action", N, vector)
        act = np.asarray(action, dtype=np.float64).reshape(N, -1)
        if applied is not None:
            act = np.where(applied[1][:, None], applied[0].reshape(N, -1), act)
        actions.append((act, ones))
        states.append(_block(info, "state", N, vector))
        errs.append(_block(info, "estimation_error", N, vector))
        if record:
            meas.append(_block(info, "measurement", N, vector))
            observations.append((np.array(obs if vector else [obs], dtype=np.float64), ones))
        term = np.atleast_1d(np.asarray(term, dtype=bool))
        end = live & (term | np.atleast_1d(np.asarray(trunc, dtype=bool)))
        if max_steps is not None:
            end |= live & (length >= max_steps)
        terminated |= end & term
        live &= ~end
    S, A, E, O, M = (_stacked(b) for b in (states, actions, errs, observations, meas))
    return [
        _Episode(seed=seed + i, states=_cut(S, i, k + 1), actions=_cut(A, i, k), est_err=_cut(E, i, k + 1),
                 obs=_cut(O, i, k + 1), meas=_cut(M, i, k + 1),
                 ret=float(ret[i]), steps=k, terminated=bool(terminated[i]), policy_time=float(policy_time[i]))
        for i, k in enumerate(length.tolist())
    ]


def _metrics(env: Any, ep: _Episode, settle_tol: float, record: bool = False) -> EpisodeMetrics:
    model = getattr(env.unwrapped, "model", None)
    dt = float(getattr(env.unwrapped, "dt", getattr(model, "dt", 1.0)))
    U = np.array(ep.actions)
    u_norm = np.linalg.norm(U, axis=-1)
    if model is not None and len(ep.states) == ep.steps + 1:
        X = np.array(ep.states)
        E = X - model.x_target
        stage = np.einsum("ki,ij,kj->k", E[:-1], model.Q, E[:-1]) + np.einsum("ki,ij,kj->k", U, model.R, U)
        cost = float(stage.sum() * dt)
        err_norm = np.linalg.norm(E, axis=-1)
        final_error, settle = float(err_norm[-1]), _settling_time(err_norm, dt, settle_tol)
    else:
        cost, final_error, settle = math.nan, math.nan, math.nan
    if len(ep.est_err):
        err = ep.est_err
        mse, mae = (err**2).mean(axis=0).tolist(), np.abs(err).mean(axis=0).tolist()
    else:
        n = model.n_state if model is not None else 1
        mse, mae = [math.nan] * n, [math.nan] * n
    return EpisodeMetrics(
        seed=ep.seed, episode_return=ep.ret, cost=cost, length=ep.steps, terminated=ep.terminated,
        final_error=final_error, settling_time=settle, peak_control=float(u_norm.max()),
        rms_control=float(np.sqrt(np.mean(u_norm**2))), est_mse=mse, est_mae=mae,
        policy_time=ep.policy_time / ep.steps,
        trajectory=None if not record else {
            "t": np.arange(len(ep.obs)) * dt, "x": np.array(ep.states), "obs": np.array(ep.obs),
            "measurement": np.array(ep.meas), "action": U},
    )


def summarize(metrics: list[EpisodeMetrics]) -> dict[str, dict[str, Any]]:
    """Mean, standard error (``std / sqrt(n)``, ddof=1) and 95% normal interval of every metric.

    :returns: ``{metric: {"mean": ..., "se": ..., "ci95": (lo, hi), "n": ...}}``;
        per-state metrics give lists. ``settling_time`` also reports the fraction settled; it is
        summarised over the settled episodes, and is ``inf`` (standard error NaN) when none settled.
    """
    if not metrics:
        raise ValueError("metrics must be a non-empty list")
    out: dict[str, dict[str, Any]] = {}
    keys = [k for k in metrics[0].as_dict() if k not in ("seed", "trajectory")]
    for key in keys:
        vals = np.array([getattr(m, key) for m in metrics], dtype=np.float64)
        if key == "settling_time":
            settled = np.isfinite(vals)
            out["settled_fraction"] = {"mean": float(settled.mean()), "se": math.nan, "n": len(vals)}
            vals = vals[settled] if settled.any() else vals
        n = vals.shape[0]
        mean = vals.mean(axis=0)
        finite = bool(np.isfinite(vals).all())
        se = vals.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 and finite else np.full_like(mean, math.nan)
        tolist = (lambda a: a.tolist()) if np.ndim(mean) else float
        ci = (tolist(mean - 1.96 * se), tolist(mean + 1.96 * se))
        out[key] = {"mean": tolist(mean), "se": tolist(se), "ci95": ci, "n": n}
    return out


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by ``None`` and numpy values made plain.

    ``json.dumps`` writes NaN and infinity as the non-standard tokens ``NaN`` and
    ``Infinity``, which strict JSON parsers reject; results files go through this first
    (a never-settled episode's ``settling_time`` becomes ``null``).
    """
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
