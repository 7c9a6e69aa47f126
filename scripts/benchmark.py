"""Benchmark: every figure beside its baseline from the same run, as a ratio; results as JSON.

Baselines (measured in the same run, on the same machine):

* ``gym.make("Pendulum-v1").step`` with pre-generated actions (``pendulum_v1_step_us``);
* ``gym.make_vec("Pendulum-v1", 16, vectorization_mode="sync")`` (Gymnasium's
  ``SyncVectorEnv``) with pre-generated actions, in env-steps per second
  (``sync_vector_steps_per_s``).

Figures, per system (``SDREPendulum-v0``, ``SDREVanDerPol-v0``), all on the
paper's scenario (a recorded closed loop: SDRE control on the SDRE-KF estimate,
the paper's tuning and prior, transient included):

* ``env_step_us``: ``step`` of ``gym.make(<id>)`` replaying the recorded actions;
* per estimator, ``update_us`` (``estimator.update`` replaying the recorded
  ``(u, y)``) and ``wrapped_step_us`` (``step`` of ``gym.make(<id>, estimator=...)``);
* ``agent_predict_us``: ``SDREAgent.predict`` on the recorded estimates;
* ``closed_loop_us``: one full closed-loop step, ``EstimatedObservation(sdre-kf)``
  step plus ``SDREAgent.predict`` (two Riccati solves);
* ``vector``: the native vector env at ``N = 1, 16, 256, 1024`` in env-steps per
  second, raw (pre-generated actions) and with the SDRE-KF estimate and SDRE
  actions for every copy (``gym.make_vec(<id>, N, estimator="sdre-kf")`` plus
  the batched ``SDREAgent.predict``);
* ``riccati``: ``scipy.linalg.solve_continuous_are`` against ``solve_care``'s
  closed form (with and without its input validation) and the array closed form
  ``companion_care`` (per state, 1024 at once), on the pendulum's SDC pair;
* ``compile``: the wall time of each kernel's first use in a fresh process (numba
  compiles each kernel once per process);
* ``targets``: the speed targets of the project, each a ratio to a baseline of the same run.

Each time is the best of ``--repeats`` timed passes (the least disturbed pass), and the
passes are interleaved: round ``r`` runs pass ``r`` of every figure and of its baseline in
turn (:func:`interleaved`; the baselines' passes are in the JSON), all on one CPU. On a shared
machine a slow spell then costs every figure, the baselines included, a pass or two, rather
than all passes of one figure, which a best-of over back-to-back passes cannot undo; and a
figure and its baseline never run on cores of different speed. BLAS
threads are pinned to 1 before numpy is imported: 2 x 2 algebra only loses time
to threading (the default OpenBLAS threading made 2 x 2 solves 5x slower on 2
cores). Results go to ``--out`` as JSON; ``scripts/soak.py`` merges a ``"soak"``
entry into the same file. ``--docs`` (default ``docs/benchmarks.md``) receives the
same figures as a generated Markdown page; both writes are atomic.

Run: ``python scripts/benchmark.py [--steps 2000] [--repeats 5] [--out results/benchmark.json]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numba  # noqa: E402
import numpy as np  # noqa: E402

if not __package__:  # run as a file (python scripts/x.py): import the checkout's packages
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import sdre_gym  # noqa: E402,F401  (registers the envs)
from agents import SDREAgent  # noqa: E402
from agents.evaluation import evaluate  # noqa: E402
from sdre_gym.estimators import ESTIMATORS, make_estimator, paper_tuning  # noqa: E402
from sdre_gym.riccati import companion_care, solve_care  # noqa: E402
from sdre_gym.wrappers import EstimatedObservation  # noqa: E402

SYSTEMS = {"pendulum": "SDREPendulum-v0", "vanderpol": "SDREVanDerPol-v0"}
VECTOR_SIZES = (1, 16, 256, 1024)
#: copies of the ``SyncVectorEnv(Pendulum-v1)`` baseline
SYNC_ENVS = 16


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform.processor()``; ``""`` if neither says):
    speed ratios move with it, so the page names it."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def best_of(fn: Callable[[int], float], repeats: int) -> float:
    """The smallest of ``fn(r)`` over ``r = 0 .. repeats - 1`` (each returns seconds per item), back to back:
    for the Riccati micro-timings, whose passes (about 50 us for ``companion_care``) would time cold caches
    if interleaved with the other solvers' (0.2-0.3 against 0.03-0.05 us per state)."""
    return min(fn(r) for r in range(repeats))


#: a timed pass: ``one(r)`` runs pass ``r`` and returns seconds per item
Pass = Callable[[int], float]


def timing_cpu() -> int | None:
    """The CPU that :func:`interleaved` runs on: the first this process may use (``None`` without affinity)."""
    return min(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None


def interleaved(passes: dict[Any, Pass], repeats: int) -> dict[Any, list[float]]:
    """Every figure's ``repeats`` passes, interleaved: round ``r`` runs pass ``r`` of each figure in turn.
    Returns each figure's passes (seconds per item) and then closes the env of each pass that has one.

    The rounds run on one CPU (:func:`timing_cpu`; the affinity is restored after): the cores of a shared
    machine can differ in speed (1.7x seen on this project's 2-core machine), so a figure and its
    baseline must share one."""
    before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if before is not None:
        os.sched_setaffinity(0, {min(before)})  # timing_cpu()
    runs: dict[Any, list[float]] = {key: [] for key in passes}
    try:
        for r in range(repeats):
            for key, one in passes.items():
                runs[key].append(one(r))
    finally:
        if before is not None:
            os.sched_setaffinity(0, before)
    for one in passes.values():
        getattr(one, "close", lambda: None)()
    return runs


def with_close(one: Pass, env: Any) -> Pass:
    """``one``, closing ``env`` when :func:`interleaved` is done with it."""
    one.close = env.close  # type: ignore[attr-defined]
    return one


# --------------------------------------------------------------------------- baselines
def pendulum_v1_pass(steps: int, seed: int) -> Pass:
    """A pass of ``gym.make("Pendulum-v1").step`` with pre-generated actions (seconds per step)."""
    env = gym.make("Pendulum-v1", max_episode_steps=steps + 1)
    rng = np.random.default_rng(seed)
    actions = [rng.uniform(-2.0, 2.0, (1,)).astype(np.float32) for _ in range(steps)]

    def one(r: int) -> float:
        env.reset(seed=seed + r)
        step = env.step
        t0 = time.perf_counter()
        for a in actions:
            step(a)
        return (time.perf_counter() - t0) / steps

    return with_close(one, env)


def vector_pass(venv: Any, actions: list[np.ndarray], seed: int) -> Pass:
    """A pass of ``venv.step`` over pre-generated ``actions`` (seconds per vector step)."""

    def one(r: int) -> float:
        venv.reset(seed=seed + r)
        step = venv.step
        t0 = time.perf_counter()
        for a in actions:
            step(a)
        return (time.perf_counter() - t0) / len(actions)

    return with_close(one, venv)


def sync_pendulum_v1_pass(steps: int, seed: int, num_envs: int = SYNC_ENVS) -> Pass:
    """A pass of Gymnasium's ``SyncVectorEnv`` over ``Pendulum-v1`` (seconds per vector step)."""
    venv = gym.make_vec("Pendulum-v1", num_envs, vectorization_mode="sync")
    rng = np.random.default_rng(seed)
    actions = [rng.uniform(-2.0, 2.0, (num_envs, 1)).astype(np.float32) for _ in range(steps)]
    return vector_pass(venv, actions, seed)


# ------------------------------------------------------------------------ single env
def record_run(env_id: str, steps: int, seed: int) -> dict[str, list[np.ndarray]]:
    """The paper's closed loop (SDRE on the SDRE-KF estimate, paper tuning), recorded by ``agents.evaluate``:
    the applied actions, the measurements after them and the estimates the agent acted on."""
    system = env_id_system(env_id)
    env = EstimatedObservation(gym.make(env_id, max_episode_steps=steps), "sdre-kf",
                               estimator_kwargs=paper_tuning(system, "sdre-kf"))
    tr = evaluate(SDREAgent.for_env(env), env, n_episodes=1, seed=seed, record=True)[0].trajectory
    env.close()
    return {"u": list(tr["action"]), "y": list(tr["measurement"][1:]), "obs": list(tr["obs"][:-1])}


def env_id_system(env_id: str) -> str:
    return next(k for k, v in SYSTEMS.items() if v == env_id)


def env_step_pass(env_id: str, actions: list[np.ndarray], seed: int, **make_kwargs: Any) -> Pass:
    """A pass of ``step`` of ``gym.make(env_id, **make_kwargs)`` over ``actions`` (seconds per step)."""
    env = gym.make(env_id, max_episode_steps=len(actions) + 1, **make_kwargs)

    def one(r: int) -> float:
        env.reset(seed=seed + r)
        step = env.step
        t0 = time.perf_counter()
        for a in actions:
            if step(a)[2]:
                env.reset()
        return (time.perf_counter() - t0) / len(actions)

    return with_close(one, env)


def updates_pass(estimator: Any, prior: tuple[np.ndarray, np.ndarray], us: list, ys: list) -> Pass:
    """A pass of ``estimator.update`` over the recorded ``(u, y)`` (seconds per update)."""

    def one(r: int) -> float:
        estimator.reset(prior[0], prior[1], seed=r)
        update = estimator.update
        t0 = time.perf_counter()
        for u, y in zip(us, ys, strict=True):
            update(u, y)
        return (time.perf_counter() - t0) / len(us)

    return one


def predict_pass(agent: SDREAgent, observations: list[np.ndarray]) -> Pass:
    """A pass of ``agent.predict`` over recorded ``observations`` (seconds per call)."""

    def one(r: int) -> float:
        predict = agent.predict
        t0 = time.perf_counter()
        for o in observations:
            predict(o)
        return (time.perf_counter() - t0) / len(observations)

    return one


def closed_loop_pass(env_id: str, steps: int, seed: int) -> Pass:
    """A pass of the closed loop ``EstimatedObservation(sdre-kf)`` + ``SDREAgent`` (seconds per step)."""
    system = env_id_system(env_id)
    env = EstimatedObservation(gym.make(env_id, max_episode_steps=steps + 1), "sdre-kf",
                               estimator_kwargs=paper_tuning(system, "sdre-kf"))
    agent = SDREAgent.for_env(env)

    def one(r: int) -> float:
        obs, _ = env.reset(seed=seed + r)
        step, predict = env.step, agent.predict
        t0 = time.perf_counter()
        for _ in range(steps):
            obs, _, terminated, _, _ = step(predict(obs)[0])
            if terminated:
                obs, _ = env.reset()
        return (time.perf_counter() - t0) / steps

    return with_close(one, env)


# ---------------------------------------------------------------------------- vector
def vector_closed_loop_pass(env_id: str, num_envs: int, steps: int, seed: int) -> Pass:
    """A pass of the batched loop, SDRE-KF estimates and SDRE actions for every copy (seconds per vector step)."""
    system = env_id_system(env_id)
    venv = gym.make_vec(env_id, num_envs=num_envs, estimator="sdre-kf",
                        estimator_kwargs=paper_tuning(system, "sdre-kf"))
    agent = SDREAgent.for_env(venv)

    def one(r: int) -> float:
        obs, _ = venv.reset(seed=seed + r)
        step, predict = venv.step, agent.predict
        t0 = time.perf_counter()
        for _ in range(steps):
            obs = step(predict(obs)[0])[0]
        return (time.perf_counter() - t0) / steps

    return with_close(one, venv)


def vector_raw_pass(env_id: str, num_envs: int, steps: int, seed: int) -> Pass:
    """A pass of the native vector env with pre-generated actions (seconds per vector step)."""
    rng = np.random.default_rng(seed)
    actions = [rng.uniform(-2.0, 2.0, (num_envs, 1)) for _ in range(steps)]
    return vector_pass(gym.make_vec(env_id, num_envs=num_envs), actions, seed)


# --------------------------------------------------------------------------- riccati
def riccati_rows(repeats: int, n: int = 2000) -> dict[str, Any]:
    """``solve_continuous_are`` against the closed forms on the pendulum's SDC pair at ``n`` states."""
    from scipy.linalg import solve_continuous_are

    from sdre_gym.models import PendulumModel

    model = PendulumModel()
    rng = np.random.default_rng(0)
    xs = model.x_target + rng.uniform(-1.0, 1.0, (n, 2))
    As, Bs = model.A(xs), model.B(xs)
    Q, R = model.Q, model.R
    a, c, b = As[:, 1, 0].copy(), As[:, 1, 1].copy(), Bs[:, 1, 0].copy()
    s = b * b / float(R[0, 0])
    q = (float(Q[0, 0]), float(Q[0, 1]), float(Q[1, 1]))
    k = min(n, 200)

    def per_item(fn: Callable[[], Any], items: int) -> float:
        def one(r: int) -> float:
            t0 = time.perf_counter()
            fn()
            return (time.perf_counter() - t0) / items

        return best_of(one, repeats) * 1e6

    scipy_us = per_item(lambda: [solve_continuous_are(As[i], Bs[i], Q, R) for i in range(k)], k)
    auto_us = per_item(lambda: [solve_care(As[i], Bs[i], Q, R) for i in range(n)], n)
    raw_us = per_item(lambda: [solve_care(As[i], Bs[i], Q, R, validate=False) for i in range(n)], n)
    m = min(n, 1024)
    batch_us = per_item(lambda: companion_care(a[:m], c[:m], s[:m], *q), m)
    err = max(float(np.abs(solve_care(As[i], Bs[i], Q, R) - solve_continuous_are(As[i], Bs[i], Q, R)).max())
              for i in range(0, n, max(1, n // 20)))
    return {
        "scipy_care_us": scipy_us,
        "solve_care_us": auto_us, "solve_care_speedup": scipy_us / auto_us,
        "solve_care_unvalidated_us": raw_us, "solve_care_unvalidated_speedup": scipy_us / raw_us,
        "companion_care_us_per_state": batch_us, "companion_care_speedup": scipy_us / batch_us,
        "batch_size": m, "max_abs_difference_to_scipy": err,
    }


def ppo_throughput(env_id: str, num_envs: int, timesteps: int, seed: int) -> dict[str, Any]:
    """PPO's training throughput on ``NativeVecEnv`` against ``DummyVecEnv``, same N, same run.

    Both run stable-baselines3's PPO (``MlpPolicy``, its defaults but ``n_steps = timesteps //
    (2 num_envs)``, so each ``learn`` is two rollouts and two updates) on the SDRE-KF estimate: one
    :class:`agents.baselines.NativeVecEnv` over ``gym.make_vec(env_id, num_envs, estimator="sdre-kf")``
    against a ``DummyVecEnv`` of ``num_envs`` ``RescaleAction(gym.make(env_id, estimator="sdre-kf"))``.
    Each is timed twice (native, dummy, native, dummy; the faster pass of each counts), after one
    untimed native pass (compilation).

    :returns: env-steps/s of the whole ``learn`` and of its rollouts alone (collection incl. the
        policy's forward pass), per vec env, and their ratios native / dummy.
    """
    import torch
    from gymnasium.wrappers import RescaleAction
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.baselines.vec_env import NativeVecEnv

    torch.set_num_threads(1)
    n_steps = max(2, timesteps // (2 * num_envs))

    class RolloutTimer(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rollout_s, self._t0 = 0.0, 0.0

        def _on_rollout_start(self) -> None:
            self._t0 = time.perf_counter()

        def _on_rollout_end(self) -> None:
            self.rollout_s += time.perf_counter() - self._t0

        def _on_step(self) -> bool:
            return True

    def make(kind: str) -> Any:
        if kind == "native":
            return NativeVecEnv(gym.make_vec(env_id, num_envs=num_envs, estimator="sdre-kf"))
        return DummyVecEnv([lambda: RescaleAction(gym.make(env_id, estimator="sdre-kf"), -1.0, 1.0)
                            for _ in range(num_envs)])

    def one(kind: str) -> tuple[float, float]:
        venv = make(kind)
        model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=64, seed=seed, device="cpu")
        timer = RolloutTimer()
        t0 = time.perf_counter()
        model.learn(total_timesteps=n_steps * num_envs * 2, callback=timer)
        learn_s = time.perf_counter() - t0
        steps = model.num_timesteps
        venv.close()
        return steps / learn_s, steps / timer.rollout_s

    one("native")
    runs: dict[str, list[tuple[float, float]]] = {"native": [], "dummy": []}
    for _ in range(2):
        for kind in ("native", "dummy"):
            runs[kind].append(one(kind))
    out: dict[str, Any] = {"env_id": env_id, "num_envs": num_envs, "n_steps": n_steps,
                           "timesteps_per_learn": n_steps * num_envs * 2}
    for kind, rs in runs.items():
        out[f"{kind}_learn_steps_per_s"] = max(r[0] for r in rs)
        out[f"{kind}_rollout_steps_per_s"] = max(r[1] for r in rs)
    out["learn_ratio"] = out["native_learn_steps_per_s"] / out["dummy_learn_steps_per_s"]
    out["rollout_ratio"] = out["native_rollout_steps_per_s"] / out["dummy_rollout_steps_per_s"]
    return out


# ------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    """Run the benchmark from the command line (:func:`run`); returns the exit status, 0.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``).
    """
    run(argv)
    return 0


def run(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print the tables, write JSON; returns the results dict.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2000, help="steps per timed pass (default 2000)")
    parser.add_argument("--repeats", type=int, default=5, help="timed passes; the best counts (default 5)")
    parser.add_argument("--systems", nargs="+", choices=sorted(SYSTEMS), default=sorted(SYSTEMS))
    parser.add_argument("--estimators", nargs="+", choices=sorted(ESTIMATORS), default=list(ESTIMATORS))
    parser.add_argument("--n-particles", type=int, default=500, help="PF particles (default: the paper's 500)")
    parser.add_argument("--vector-sizes", nargs="*", type=int, default=list(VECTOR_SIZES),
                        help="vector env sizes (default 1 16 256 1024; none: skip the vector section)")
    parser.add_argument("--vector-steps", type=int, default=300, help="steps per timed vector pass (default 300)")
    parser.add_argument("--ppo-timesteps", type=int, default=4096,
                        help="env steps per timed PPO learn, NativeVecEnv vs DummyVecEnv at N=64 (default 4096; "
                             "0: skip)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("results/benchmark.json"))
    parser.add_argument("--docs", type=str, default="docs/benchmarks.md",
                        help="generated Markdown page (default docs/benchmarks.md; '' to skip)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or args.vector_steps < 1:
        parser.error("--steps, --vector-steps and --repeats must be >= 1")
    if args.ppo_timesteps < 0:
        parser.error(f"--ppo-timesteps must be >= 0, got {args.ppo_timesteps}")

    results: dict[str, Any] = {
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_model": cpu_model(),
            "cpu_count": os.cpu_count(),
            "timing_cpu": timing_cpu(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "numba": numba.__version__,
            "gymnasium": gym.__version__,
            "threads": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
        },
        "baseline": {},
        "systems": {},
        "vector": {},
    }
    # every figure and its baseline are timed in interleaved passes; each keeps its fastest pass
    passes: dict[Any, Pass] = {"pendulum-v1": pendulum_v1_pass(args.steps, args.seed)}
    for system in args.systems:
        env_id = SYSTEMS[system]
        rec = record_run(env_id, args.steps, args.seed)
        base = gym.make(env_id).unwrapped
        prior = (base.prior_mean, base.prior_cov)
        passes[system, "env"] = env_step_pass(env_id, rec["u"], args.seed)
        for name in args.estimators:
            kwargs = paper_tuning(system, name, n_particles=args.n_particles)
            passes[system, name, "update"] = updates_pass(make_estimator(name, base.model, **kwargs), prior,
                                                          rec["u"], rec["y"])
            passes[system, name, "wrapped"] = env_step_pass(env_id, rec["u"], args.seed, estimator=name,
                                                            estimator_kwargs=kwargs)
        passes[system, "predict"] = predict_pass(SDREAgent.for_env(gym.make(env_id)), rec["obs"])
        passes[system, "loop"] = closed_loop_pass(env_id, args.steps, args.seed)
    runs = interleaved(passes, args.repeats)
    us = {key: min(t) * 1e6 for key, t in runs.items()}
    measured = {system: {
        "env_id": SYSTEMS[system], "env_step_us": us[system, "env"],
        "estimators": {name: (us[system, name, "update"], us[system, name, "wrapped"]) for name in args.estimators},
        "agent_predict_us": us[system, "predict"], "closed_loop_us": us[system, "loop"]} for system in args.systems}
    base_us = us["pendulum-v1"]
    results["baseline"]["pendulum_v1_step_us"] = base_us
    results["baseline"]["pendulum_v1_step_us_runs"] = [t * 1e6 for t in runs["pendulum-v1"]]
    print(f"baseline: gym.make('Pendulum-v1').step {base_us:.2f} us (pre-generated actions; the fastest of "
          f"{args.repeats} passes, interleaved with the single-env figures' passes)")
    for system, m in measured.items():
        env_us = m["env_step_us"]
        row: dict[str, Any] = {"env_id": m["env_id"], "env_step_us": env_us,
                               "env_step_ratio_to_pendulum_v1": env_us / base_us, "estimators": {}}
        print(f"\n{system} ({m['env_id']}); ratios: x env.step of this env, and x Pendulum-v1's step")
        print(f"  {'':24s} {'us':>9s} {'x env':>7s} {'x Pv1':>7s}")
        print(f"  {'env.step (raw)':24s} {env_us:9.2f} {1.0:7.2f} {env_us / base_us:7.2f}")
        for name, (upd_us, wrapped_us) in m["estimators"].items():
            row["estimators"][name] = {
                "update_us": upd_us,
                "update_ratio_to_env_step": upd_us / env_us,
                "wrapped_step_us": wrapped_us,
                "wrapped_ratio_to_env_step": wrapped_us / env_us,
                "wrapped_ratio_to_pendulum_v1": wrapped_us / base_us,
            }
            print(f"  {name + ' update':24s} {upd_us:9.2f} {upd_us / env_us:7.2f} {upd_us / base_us:7.2f}")
            print(f"  {name + ' wrapped step':24s} {wrapped_us:9.2f} {wrapped_us / env_us:7.2f} "
                  f"{wrapped_us / base_us:7.2f}")
        pred_us, loop_us = m["agent_predict_us"], m["closed_loop_us"]
        row.update(agent_predict_us=pred_us, agent_ratio_to_pendulum_v1=pred_us / base_us,
                   closed_loop_us=loop_us, closed_loop_ratio_to_pendulum_v1=loop_us / base_us)
        print(f"  {'SDREAgent.predict':24s} {pred_us:9.2f} {pred_us / env_us:7.2f} {pred_us / base_us:7.2f}")
        print(f"  {'closed loop (sdre-kf)':24s} {loop_us:9.2f} {loop_us / env_us:7.2f} {loop_us / base_us:7.2f}")
        results["systems"][system] = row

    if args.vector_sizes:
        passes = {"sync16": sync_pendulum_v1_pass(args.vector_steps, args.seed)}
        for system in args.systems:
            for N in args.vector_sizes:
                passes[system, N, "raw"] = vector_raw_pass(SYSTEMS[system], N, args.vector_steps, args.seed)
                passes[system, N, "loop"] = vector_closed_loop_pass(SYSTEMS[system], N, args.vector_steps, args.seed)
        runs = interleaved(passes, args.repeats)
        raw_rows = {system: [{"num_envs": N, "raw_steps_per_s": N / min(runs[system, N, "raw"]),
                              "sdre_kf_sdre_steps_per_s": N / min(runs[system, N, "loop"])}
                             for N in args.vector_sizes] for system in args.systems}
        sync_runs = [SYNC_ENVS / t for t in runs["sync16"]]
        sync = max(sync_runs)
        results["baseline"]["sync_vector_steps_per_s"] = sync
        results["baseline"]["sync_vector_steps_per_s_runs"] = sync_runs
        print(f"\nbaseline: SyncVectorEnv(Pendulum-v1, N=16) {sync:,.0f} env-steps/s (the fastest of "
              f"{args.repeats} passes, interleaved with the vector figures' passes)")
        print(f"  {'':22s} {'N':>5s} {'raw steps/s':>13s} {'x sync16':>8s} {'sdre-kf+sdre /s':>16s} {'x sync16':>8s}")
        for system, rows in raw_rows.items():
            for r in rows:
                r["raw_ratio_to_sync16"] = r["raw_steps_per_s"] / sync
                r["sdre_kf_sdre_ratio_to_sync16"] = r["sdre_kf_sdre_steps_per_s"] / sync
                print(f"  {SYSTEMS[system]:22s} {r['num_envs']:5d} {r['raw_steps_per_s']:13,.0f} "
                      f"{r['raw_ratio_to_sync16']:8.1f} {r['sdre_kf_sdre_steps_per_s']:16,.0f} "
                      f"{r['sdre_kf_sdre_ratio_to_sync16']:8.1f}")
            results["vector"][system] = rows

    if args.ppo_timesteps:
        ppo = ppo_throughput(SYSTEMS[args.systems[0]], 64, args.ppo_timesteps, args.seed)
        results["ppo_throughput"] = ppo
        print(f"\nPPO training on {ppo['env_id']} (sdre-kf), N=64, env-steps/s: NativeVecEnv "
              f"{ppo['native_learn_steps_per_s']:,.0f} vs DummyVecEnv {ppo['dummy_learn_steps_per_s']:,.0f} "
              f"(x{ppo['learn_ratio']:.2f}); rollouts alone {ppo['native_rollout_steps_per_s']:,.0f} vs "
              f"{ppo['dummy_rollout_steps_per_s']:,.0f} (x{ppo['rollout_ratio']:.2f})")

    ric = riccati_rows(args.repeats, n=max(20, min(2000, args.steps)))
    results["riccati"] = ric
    print("\nRiccati (pendulum SDC pair), us per solve; speed-up against scipy.linalg.solve_continuous_are")
    print(f"  {'scipy solve_continuous_are':34s} {ric['scipy_care_us']:9.2f} {1.0:7.1f}")
    for key, label in (("solve_care", "solve_care (closed form)"),
                       ("solve_care_unvalidated", "solve_care(validate=False)"),
                       ("companion_care", f"companion_care (/{ric['batch_size']})")):
        us = ric[f"{key}_us"] if key != "companion_care" else ric["companion_care_us_per_state"]
        print(f"  {label:34s} {us:9.2f} {ric[f'{key}_speedup']:7.1f}")
    print(f"  max |P - P_scipy| = {ric['max_abs_difference_to_scipy']:.2e}")

    results["compile"] = compile_times()
    print("\nfirst use in a fresh process (compilation included), s: "
          + ", ".join(f"{k} {v:.2f}" for k, v in results["compile"].items()))
    results["targets"] = targets(results)
    print("\ntargets:")
    for t in results["targets"]:
        print(f"  {t['name']:58s} {t['measured']:8.2f} (bound {t['op']} {t['bound']:g}): "
              f"{'met' if t['met'] else 'MISSED'}")
    save(results, args.out, args.docs)
    return results


def save(results: dict[str, Any], out: Path, docs: str | Path) -> None:
    """Write ``results`` as JSON to ``out``, keeping the soak summary that ``scripts/soak.py`` wrote there
    (it becomes ``results["soak"]``), and, unless ``docs`` is empty, the page to ``docs``; both atomically."""
    if out.exists():
        try:
            previous = json.loads(out.read_text())
        except (OSError, ValueError):
            previous = {}
        if "soak" in previous:
            results["soak"] = previous["soak"]
    atomic_write(out, json.dumps(results, indent=2))
    print(f"\nwrote {out}")
    if docs:
        atomic_write(Path(docs), markdown(results))
        print(f"wrote {docs}")


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and ``os.replace`` (no half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


_COMPILE_SNIPPET = """
import json, time, numpy as np
t0 = time.perf_counter()
import sdre_gym, gymnasium as gym
from agents import SDREAgent
from sdre_gym.estimators import make_estimator
from sdre_gym.models import PendulumModel
out = {"import": time.perf_counter() - t0}
m = PendulumModel()
for name in ("sdre-kf", "ekf", "dekf", "ukf", "pf"):
    t0 = time.perf_counter()
    f = make_estimator(name, m)
    f.reset(m.x_target, np.eye(2), seed=0)
    f.update(np.zeros(1), np.array([m.x_target[0]]))
    out[name] = time.perf_counter() - t0
t0 = time.perf_counter()
SDREAgent(m).predict(m.x_target + 0.1)
out["sdre-agent"] = time.perf_counter() - t0
t0 = time.perf_counter()
env = gym.make("SDREPendulum-v0"); env.reset(seed=0); env.step(np.zeros(1))
out["env-step"] = time.perf_counter() - t0
print(json.dumps(out))
"""


def compile_times() -> dict[str, float]:
    """Seconds to first use of each kernel in a fresh interpreter (import, compilation, one call)."""
    import subprocess

    proc = subprocess.run([sys.executable, "-c", _COMPILE_SNIPPET], capture_output=True, text=True, check=True,
                          cwd=str(Path(__file__).resolve().parents[1]))
    return json.loads(proc.stdout.strip().splitlines()[-1])


def targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The project's speed targets, each a ratio to a baseline measured in this run."""
    out: list[dict[str, Any]] = []

    def add(name: str, measured: float, op: str, bound: float) -> None:
        met = measured <= bound if op == "<=" else measured >= bound
        out.append({"name": name, "measured": measured, "op": op, "bound": bound, "met": bool(met)})

    for system, row in results["systems"].items():
        add(f"{system}: raw env step / Pendulum-v1 step", row["env_step_ratio_to_pendulum_v1"], "<=", 1.0)
        add(f"{system}: SDRE-KF wrapper + SDREAgent.predict / Pendulum-v1", row["closed_loop_ratio_to_pendulum_v1"],
            "<=", 2.0)
        pf = row["estimators"].get("pf")
        if pf is not None:
            add(f"{system}: PF wrapped step / Pendulum-v1", pf["wrapped_ratio_to_pendulum_v1"], "<=", 5.0)
    for system, rows in results.get("vector", {}).items():
        for r in rows:
            if r["num_envs"] == 1024:
                add(f"{system}: N=1024 SDRE-KF+SDRE / SyncVectorEnv(Pendulum-v1, 16)",
                    r["sdre_kf_sdre_ratio_to_sync16"], ">=", 40.0)
    return out


def markdown(results: dict[str, Any]) -> str:
    """The benchmark page (``docs/benchmarks.md``), generated from ``results``."""
    mach = results["machine"]
    base = results["baseline"]
    lines = [
        "# Benchmarks",
        "",
        "Generated by `python scripts/benchmark.py`; do not edit by hand. Every figure is a ratio to a",
        "baseline measured in the same run on the same machine.",
        "",
        f"Machine: {mach['platform']}, {mach['cpu_model'] or 'CPU model unknown'}, {mach['cpu_count']} cores, "
        f"Python {mach['python']}, numpy {mach['numpy']}, numba {mach['numba']}, gymnasium {mach['gymnasium']}.",
        "",
        f"Baselines: `gym.make('Pendulum-v1').step` {base['pendulum_v1_step_us']:.2f} µs",
    ]
    if "sync_vector_steps_per_s" in base:
        lines[-1] += f"; `SyncVectorEnv(Pendulum-v1, 16)` {base['sync_vector_steps_per_s']:,.0f} env-steps/s."
    lines += ["", "## Targets", "", "| target | measured | bound | status |", "|---|---|---|---|"]
    for t in results["targets"]:
        lines.append(f"| {t['name']} | {t['measured']:.2f} | {t['op']} {t['bound']:g} | "
                     f"{'met' if t['met'] else 'missed'} |")
    for row in results["systems"].values():
        lines += ["", f"## {row['env_id']}: one env", "", "| step | µs | × Pendulum-v1 |", "|---|---|---|",
                  f"| env.step (raw) | {row['env_step_us']:.2f} | {row['env_step_ratio_to_pendulum_v1']:.2f} |"]
        base_us = base["pendulum_v1_step_us"]
        for name, e in row["estimators"].items():
            lines.append(f"| {name} update | {e['update_us']:.2f} | {e['update_us'] / base_us:.2f} |")
            lines.append(f"| {name} wrapped step | {e['wrapped_step_us']:.2f} | "
                         f"{e['wrapped_ratio_to_pendulum_v1']:.2f} |")
        lines.append(f"| SDREAgent.predict | {row['agent_predict_us']:.2f} | {row['agent_ratio_to_pendulum_v1']:.2f} |")
        lines.append(f"| closed loop (SDRE-KF wrapper + SDRE) | {row['closed_loop_us']:.2f} | "
                     f"{row['closed_loop_ratio_to_pendulum_v1']:.2f} |")
    for system, rows in results.get("vector", {}).items():
        lines += ["", f"## {SYSTEMS[system]}: native vector env", "",
                  "| N | raw env-steps/s | × sync16 | SDRE-KF + SDRE env-steps/s | × sync16 |", "|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r['num_envs']} | {r['raw_steps_per_s']:,.0f} | {r['raw_ratio_to_sync16']:.1f} | "
                         f"{r['sdre_kf_sdre_steps_per_s']:,.0f} | {r['sdre_kf_sdre_ratio_to_sync16']:.1f} |")
    ppo = results.get("ppo_throughput")
    if ppo is not None:
        lines += ["", f"## PPO training throughput: {ppo['env_id']} (SDRE-KF estimate), N = {ppo['num_envs']}", "",
                  f"stable-baselines3 PPO (`n_steps={ppo['n_steps']}`, otherwise its defaults), "
                  f"`learn({ppo['timesteps_per_learn']})`, on `agents.baselines.NativeVecEnv` and on a `DummyVecEnv` "
                  "of single envs, same run.", "",
                  "| | NativeVecEnv env-steps/s | DummyVecEnv env-steps/s | native / dummy |", "|---|---|---|---|",
                  f"| whole `learn` (rollouts + updates) | {ppo['native_learn_steps_per_s']:,.0f} | "
                  f"{ppo['dummy_learn_steps_per_s']:,.0f} | {ppo['learn_ratio']:.2f} |",
                  f"| rollouts alone (env + policy forward) | {ppo['native_rollout_steps_per_s']:,.0f} | "
                  f"{ppo['dummy_rollout_steps_per_s']:,.0f} | {ppo['rollout_ratio']:.2f} |"]
    ric = results["riccati"]
    lines += ["", "## Riccati (pendulum SDC pair)", "", "| solver | µs per solve | speed-up over scipy |",
              "|---|---|---|",
              f"| scipy solve_continuous_are | {ric['scipy_care_us']:.2f} | 1.0 |",
              f"| solve_care | {ric['solve_care_us']:.2f} | {ric['solve_care_speedup']:.1f} |",
              f"| solve_care(validate=False) | {ric['solve_care_unvalidated_us']:.2f} | "
              f"{ric['solve_care_unvalidated_speedup']:.1f} |",
              f"| companion_care (per state, {ric['batch_size']} at once) | {ric['companion_care_us_per_state']:.3f} | "
              f"{ric['companion_care_speedup']:.0f} |",
              "", f"Largest difference from scipy: {ric['max_abs_difference_to_scipy']:.1e}."]
    lines += ["", "## Compilation", "", "Seconds to the first use of each part in a fresh process "
              "(numba compiles each kernel once per process):", "", "| part | s |", "|---|---|"]
    for k, v in results["compile"].items():
        lines.append(f"| {k} | {v:.2f} |")
    if "soak" in results:
        lines += ["", "## Soak", "", "```", json.dumps(results["soak"], indent=2), "```"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
