"""Benchmark: microseconds per step of each estimator's update, beside the raw env step.

For each system the script measures, in one run on one machine:

* ``env_step_us``: ``env.step`` of ``gym.make(<id>)`` (the bare env with its
  Gymnasium wrappers), with a zero action;
* per estimator, ``update_us``: ``estimator.update(u, y)`` replayed on a
  recorded closed-loop run (full-state SDRE control, the paper's scenario and
  noise), from the paper's prior with the paper's tuning, transient included;
  ``wrapped_step_us``: ``step`` of ``gym.make(<id>, estimator=<name>)``;
* the ratios of both to ``env_step_us``.

Each figure is the best of ``--repeats`` passes over ``--steps`` steps (the
least disturbed pass). BLAS threads are pinned to 1 before numpy is imported:
2 x 2 algebra only loses time to threading. Results go to ``--out`` as JSON.

Run: ``python scripts/benchmark.py [--steps 1000] [--repeats 5] [--out results/benchmark.json]``.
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
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import sdre_gym  # noqa: E402,F401  (registers the envs)
from sdre_gym.estimators import ESTIMATORS, make_estimator, paper_tuning  # noqa: E402
from sdre_gym.riccati import lqr_gain  # noqa: E402

SYSTEMS = {"pendulum": "SDREPendulum-v0", "vanderpol": "SDREVanDerPol-v0"}


def record_run(env_id: str, steps: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Actions ``u_k`` and measurements ``y_{k+1}`` of a full-state SDRE closed loop, ``steps`` long."""
    env = gym.make(env_id, max_episode_steps=steps + 1)
    model = env.unwrapped.model
    _, info = env.reset(seed=seed)
    us, ys = [], []
    x = info["state"]
    for _ in range(steps):
        K, _ = lqr_gain(model.A(x), model.B(x), model.Q, model.R, validate=False)
        y, _, terminated, _, info = env.step(-K @ (x - model.x_target))
        us.append(info["action"])
        ys.append(y)
        x = info["state"]
        if terminated:
            break
    env.close()
    return us, ys


def time_env_step(env_id: str, steps: int, repeats: int, seed: int, **make_kwargs: Any) -> float:
    """Best-of-``repeats`` microseconds per ``env.step`` (zero action) of ``gym.make(env_id, **make_kwargs)``."""
    env = gym.make(env_id, max_episode_steps=steps + 1, **make_kwargs)
    action = np.zeros(env.action_space.shape)
    best = float("inf")
    for r in range(repeats):
        env.reset(seed=seed + r)
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, _, _ = env.step(action)
            if terminated:
                env.reset()
        best = min(best, (time.perf_counter() - t0) / steps)
    env.close()
    return best * 1e6


def time_updates(estimator: Any, prior: tuple[np.ndarray, np.ndarray], us: list, ys: list, repeats: int) -> float:
    """Best-of-``repeats`` microseconds per ``estimator.update`` over the recorded ``(u, y)``."""
    best = float("inf")
    for r in range(repeats):
        estimator.reset(prior[0], prior[1], seed=r)
        update = estimator.update
        t0 = time.perf_counter()
        for u, y in zip(us, ys, strict=True):
            update(u, y)
        best = min(best, (time.perf_counter() - t0) / len(us))
    return best * 1e6


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print a table, write JSON; returns the results dict.

    :param argv: command-line arguments (``None``: ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1000, help="steps per timed pass (default 1000)")
    parser.add_argument("--repeats", type=int, default=5, help="timed passes; the best counts (default 5)")
    parser.add_argument("--systems", nargs="+", choices=sorted(SYSTEMS), default=sorted(SYSTEMS))
    parser.add_argument("--estimators", nargs="+", choices=sorted(ESTIMATORS), default=list(ESTIMATORS))
    parser.add_argument("--n-particles", type=int, default=500, help="PF particles (default: the paper's 500)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("results/benchmark.json"))
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        parser.error("--steps and --repeats must be >= 1")

    results: dict[str, Any] = {
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "threads": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
        },
        "systems": {},
    }
    for system in args.systems:
        env_id = SYSTEMS[system]
        env_us = time_env_step(env_id, args.steps, args.repeats, args.seed)
        us, ys = record_run(env_id, args.steps, args.seed)
        base = gym.make(env_id).unwrapped
        prior = (base.prior_mean, base.prior_cov)
        row: dict[str, Any] = {"env_id": env_id, "env_step_us": env_us, "estimators": {}}
        print(f"\n{system} ({env_id}): env.step {env_us:8.1f} us")
        print(f"  {'estimator':9s} {'update us':>10s} {'x env.step':>10s} {'wrapped step us':>16s} {'x env.step':>10s}")
        for name in args.estimators:
            kwargs = paper_tuning(system, name, n_particles=args.n_particles)
            upd_us = time_updates(make_estimator(name, base.model, **kwargs), prior, us, ys, args.repeats)
            wrapped_us = time_env_step(env_id, args.steps, args.repeats, args.seed, estimator=name,
                                       estimator_kwargs=kwargs)
            row["estimators"][name] = {
                "update_us": upd_us,
                "update_ratio_to_env_step": upd_us / env_us,
                "wrapped_step_us": wrapped_us,
                "wrapped_ratio_to_env_step": wrapped_us / env_us,
            }
            print(f"  {name:9s} {upd_us:10.1f} {upd_us / env_us:10.2f} {wrapped_us:16.1f} {wrapped_us / env_us:10.2f}")
        results["systems"][system] = row

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2))
    print(f"\nwrote {args.out}")
    return results


if __name__ == "__main__":
    main()
