"""Soak test (not a unit test): ~10^6 env-steps per estimator through the batched path, with the SDRE agent.

For each system and each estimator, ``--num-envs`` copies of the native vector
env (``gym.make_vec(<id>, N, estimator=<name>)``: the batched estimator in
:class:`~sdre_gym.vector_wrappers.EstimatedVectorObservation`) run the closed loop
``action = SDREAgent.predict(estimate)`` through :func:`agents.evaluate`, the
project's one rollout loop: rounds of ``N`` seeded episodes of ``--episode-steps``
steps with randomised initial states (``--steps`` steps in all, rounded up to whole
rounds). A vector wrapper watches every step of the loop and reports:

* non-finite values: any observation (estimate), estimate covariance or action
  that is NaN or inf (there must be none), and any ``FloatingPointError``;
* fallbacks: the batched estimator's counters summed over copies and episodes
  (held gains, Riccati failures, degenerate steps, ...), the agent's
  ``fallback_steps``, terminations and truncations;
* memory, over the first ``--window`` steps of the first and of the last round (the
  same point of a round, so both hold the same per-episode records of the loop): the
  resident set size (``VmRSS``, which the allocator moves by a MiB or two either way)
  before and after each window (the growth between the two "after" figures is the leak
  figure: the first window also holds the one-time allocations, such as the batched
  particle filter's work arrays), and from ``tracemalloc`` the peak of the traced
  Python/numpy allocations (the working set) and what the window allocated and still
  holds (a leak shows there as growth; there must be none);
* wall time and env-steps per second.

The particle filter runs with ``--pf-particles`` particles (default 100: 1024 x
500 particles would take minutes; the algorithm is the same). A one-line
summary per run and an overall line are printed and merged as the ``"soak"``
entry into ``--out`` (default ``results/benchmark.json``, the benchmark's file;
written atomically).

Run: ``python scripts/soak.py [--num-envs 1024] [--steps 1000] [--systems pendulum vanderpol]``;
the exit status is 0 when every run is clean, 1 otherwise.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

if not __package__:  # run as a file (python scripts/x.py): import the checkout's packages
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import sdre_gym  # noqa: E402,F401  (registers the envs)
from agents import SDREAgent, evaluate  # noqa: E402
from agents.evaluation import json_safe  # noqa: E402
from sdre_gym.estimators import ESTIMATORS, paper_tuning  # noqa: E402

SYSTEMS = {"pendulum": "SDREPendulum-v0", "vanderpol": "SDREVanDerPol-v0"}


def rss_mib() -> float:
    """Current resident set size of this process in MiB (``VmRSS``; ``ru_maxrss`` where /proc is missing)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Watch(gym.vector.VectorWrapper):
    """Counts what the soak measures on every step of the vector env it wraps.

    :param window: steps of each memory window, from the first step of round 0 (``"start"``)
        and of round ``last_round`` (``"end"``); a round begins at each ``reset``.
    """

    def __init__(self, env: gym.vector.VectorEnv, window: int, last_round: int) -> None:
        super().__init__(env)
        self.window, self.last_round = window, last_round
        self.rounds, self.steps, self.in_round = -1, 0, 0
        self.bad = {"observation": 0, "estimate_cov": 0, "action": 0}
        self.ends = {"terminated": 0, "truncated": 0}
        self.memory: dict[str, Any] = {}

    def _name(self) -> str | None:
        return {0: "start", self.last_round: "end"}.get(self.rounds) if self.in_round < self.window else None

    def reset(self, **kwargs: Any) -> Any:
        self.rounds += 1
        self.in_round = 0
        return self.env.reset(**kwargs)

    def step(self, actions: np.ndarray) -> Any:
        name = self._name()
        if name is not None and self.in_round == 0:
            self.memory[name] = {"rss_mib": rss_mib()}
            tracemalloc.start()
            tracemalloc.reset_peak()
        obs, reward, terminated, truncated, info = self.env.step(actions)
        self.steps += 1
        self.in_round += 1
        self.bad["observation"] += int((~np.isfinite(obs)).any(axis=1).sum())
        self.bad["estimate_cov"] += int((~np.isfinite(info["estimate_cov"])).any(axis=(1, 2)).sum())
        self.bad["action"] += int((~np.isfinite(np.asarray(actions, dtype=np.float64))).reshape(self.num_envs, -1)
                                  .any(axis=1).sum())
        self.ends["terminated"] += int(terminated.sum())
        self.ends["truncated"] += int(truncated.sum())
        if name is not None and self.in_round == self.window:
            current, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            m = self.memory[name]
            m["traced_peak_mib"] = peak / 2**20  # the largest working set within the window
            m["traced_retained_mib"] = current / 2**20  # allocated in the window and still held
            m["rss_after_mib"] = rss_mib()  # after the window (the first: past the one-time allocations)
        return obs, reward, terminated, truncated, info


def soak_one(system: str, name: str, num_envs: int, rounds: int, episode_steps: int, window: int,
             pf_particles: int, seed: int) -> dict[str, Any]:
    """One system x estimator soak of ``rounds`` rounds of ``num_envs`` episodes through
    :func:`agents.evaluate`; returns its counters, memory figures and timing."""
    kwargs = paper_tuning(system, name, n_particles=pf_particles)
    venv = gym.make_vec(SYSTEMS[system], num_envs=num_envs, max_episode_steps=episode_steps,
                        initial_state_cov=0.05, estimator=name, estimator_kwargs=kwargs)
    agent = SDREAgent.for_env(venv)
    est = venv.estimator
    watch = _Watch(venv, window, rounds - 1)
    error = None
    t0 = time.perf_counter()
    try:
        evaluate(agent, watch, n_episodes=rounds * num_envs, seed=seed)
    except FloatingPointError as exc:  # reported, not raised: the soak's job is to find it
        error = str(exc)
        if tracemalloc.is_tracing():
            tracemalloc.stop()
    wall = time.perf_counter() - t0
    venv.close()
    counters = {k: int(v) for k, v in est.totals().items()}
    out = {
        "system": system, "estimator": name, "num_envs": num_envs, "steps": watch.steps,
        "env_steps": watch.steps * num_envs, "episode_steps": episode_steps, "rounds": rounds,
        "particles": pf_particles if name == "pf" else None,
        "non_finite": watch.bad, "floating_point_error": error, "episode_ends": watch.ends,
        "estimator_counters": counters, "agent_fallback_steps": int(agent.diagnostics["fallback_steps"]),
        "memory": watch.memory, "wall_s": wall, "env_steps_per_s": watch.steps * num_envs / wall,
    }
    out["ok"] = error is None and not any(watch.bad.values())
    return out


def one_line(r: dict[str, Any]) -> str:
    c = r["estimator_counters"]
    routine = ("steps", "missing_measurements", "substeps", "resamples")
    fallbacks = {k: v for k, v in c.items() if k not in routine and v}
    m = r["memory"]
    nan = float("nan")
    mem = (f"rss {m['start']['rss_mib']:.1f}->{m['start'].get('rss_after_mib', nan):.1f}->"
           f"{m['end'].get('rss_after_mib', nan):.1f} MiB, traced peak "
           f"{m['start'].get('traced_peak_mib', nan):.2f}->{m['end'].get('traced_peak_mib', nan):.2f} MiB, retained "
           f"{m['start'].get('traced_retained_mib', nan):.2f}->{m['end'].get('traced_retained_mib', nan):.2f} MiB"
           ) if "end" in m else "memory: incomplete"
    pf = f" ({r['particles']} particles)" if r["particles"] else ""
    return (f"{r['system']}/{r['estimator']}{pf}: {r['env_steps']:,} env-steps, "
            f"{'OK' if r['ok'] else 'FAIL'}, non-finite {sum(r['non_finite'].values())}, "
            f"fallbacks {fallbacks or 0}, agent fallbacks {r['agent_fallback_steps']}, "
            f"ends {r['episode_ends']}, {mem}, {r['env_steps_per_s']:,.0f} steps/s")


def main(argv: list[str] | None = None) -> int:
    """Run the soak, print one line per run, merge the summary into ``--out``.

    :param argv: command-line arguments (default ``sys.argv[1:]``).
    :returns: the exit status: 0 when every run is clean, 1 otherwise (2 for bad arguments, from argparse).
    """
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=1000, help="steps per run (default 1000: ~10^6 env-steps)")
    p.add_argument("--episode-steps", type=int, default=250, help="steps per episode (one round of N episodes)")
    p.add_argument("--window", type=int, default=50, help="steps of each memory window")
    p.add_argument("--pf-particles", type=int, default=100, help="particles of the PF soak (default 100)")
    p.add_argument("--systems", nargs="+", choices=sorted(SYSTEMS), default=sorted(SYSTEMS))
    p.add_argument("--estimators", nargs="+", choices=sorted(ESTIMATORS), default=list(ESTIMATORS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results/benchmark.json"))
    args = p.parse_args(argv)
    if min(args.num_envs, args.steps, args.episode_steps, args.window, args.pf_particles - 1) < 1 \
            or 2 * args.window > args.steps:
        p.error("--num-envs, --steps, --episode-steps, --window must be in [1, inf), --pf-particles in [2, inf), "
                "and --steps >= 2 --window")
    episode = min(args.episode_steps, max(1, args.steps // 2))  # a short run still has two rounds
    rounds = -(-args.steps // episode)
    window = min(args.window, episode)
    runs = []
    for system in args.systems:
        for name in args.estimators:
            r = soak_one(system, name, args.num_envs, rounds, episode, window, args.pf_particles, args.seed)
            runs.append(r)
            print(one_line(r), flush=True)
    total = sum(r["env_steps"] for r in runs)
    ok = all(r["ok"] for r in runs)
    # growth after warm-up: from the end of the first window (work arrays and caches of the first steps
    # are in place by then) to the end of the last; a leak grows it, one-time allocations do not
    growth = max((r["memory"]["end"]["rss_after_mib"] - r["memory"]["start"]["rss_after_mib"]) for r in runs
                 if "rss_after_mib" in r["memory"].get("end", {})) if runs else 0.0
    summary_line = (f"soak {'OK' if ok else 'FAIL'}: {total:,} env-steps over {len(runs)} runs "
                    f"({args.num_envs} copies x {rounds} rounds of {episode} steps); "
                    f"non-finite {sum(sum(r['non_finite'].values()) for r in runs)}; "
                    f"max RSS growth after the first window {growth:+.1f} MiB")
    print(summary_line)
    summary = {"summary": summary_line, "ok": ok, "settings": {k: (str(v) if isinstance(v, Path) else v)
                                                                for k, v in vars(args).items()},
               "runs": runs, "lines": [one_line(r) for r in runs]}
    try:
        data = json.loads(args.out.read_text()) if args.out.exists() else {}
    except (OSError, ValueError):
        data = {}
    data["soak"] = summary
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=args.out.parent, prefix=args.out.name, suffix=".tmp",
                                     delete=False) as fh:
        json.dump(json_safe(data), fh, indent=2)
    os.replace(fh.name, args.out)
    print(f"merged the soak summary into {args.out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
