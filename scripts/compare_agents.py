"""Compare the SDRE agent with learned baselines (SAC, TD3, PPO) on the same observations and the same noise.

For every agent x observation variant (x training seed, for learned agents) the
script trains the agent with a budget of ``--budget`` env steps, or loads it from
the cache ``<out>/models/<env>/<algo>-<variant>-seed<s>-budget<b>.zip``, then
evaluates it on the same ``--episodes`` episodes, seeded ``--eval-seed + i``.
sdre-gym draws its noise independently of the actions, so every agent meets the
same noise realisations, and cost differences are reported paired, episode by
episode, against a reference (default: SDRE on the SDRE-KF estimate, the paper's
nonlinear LQG).

Observation variants (:mod:`agents.variants`): ``raw`` (the noisy measurement),
``stack-k`` (the last k measurements), ``sdre-kf``/``ekf``/``pf``/``ukf``
(a state estimate), ``oracle`` (the true state: an upper bound). SDRE and LQR
run on the estimate and oracle variants only.

Outputs in ``--out`` (default ``results/compare``): ``results.md``, ``results.csv``,
``results.json`` and ``compare.png`` (episode returns per agent x variant, and
trajectories of a few of them).

Jobs run in parallel through joblib's local processes (``--n-jobs``, default 2),
or on a Ray cluster with ``--backend ray [--address ADDRESS]`` (core ``ray`` only:
``ray[rllib]`` pins an older Gymnasium than sdre-gym needs).

Usage::

    python scripts/compare_agents.py                  # the defaults (34 min measured on 2 busy cores)
    python scripts/compare_agents.py --quick          # a smoke run (98-149 s measured on 2 cores)
    python scripts/compare_agents.py --budget 50000 --seeds 0 1 2 --backend ray --address auto
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents.baselines.jobs import BACKENDS, Job, run_jobs
from agents.evaluation import EpisodeMetrics, json_safe, summarize
from agents.variants import ESTIMATOR_VARIANTS, is_state_variant, parse_variant, variants_for

__all__ = ["DEFAULTS", "QUICK", "SUCCESS_TOL", "build_jobs", "build_parser", "main", "summarize_results"]

#: success: not terminated and ``||x_T - x*|| <= SUCCESS_TOL`` at the last step (state units,
#: Euclidean over the state: rad and rad/s for the pendulum). The SDRE agent on any of the
#: paper's estimators ends within 0.13 of the target in every one of 30 noise seeds; a policy
#: that loses the target, oscillates or spins is far outside.
SUCCESS_TOL = 0.2

#: the default run: all agents on all variants (2010 s measured with --n-jobs 2 on 2 shared cores)
DEFAULTS: dict[str, Any] = {
    "agents": ["sdre", "lqr", "sac", "td3", "ppo"],
    "variants": ["raw", "stack-4", "sdre-kf", "ekf", "pf", "oracle"],
    "budget": 20_000,  # rl-baselines3-zoo's n_timesteps for SAC and TD3 on Pendulum-v1
    "seeds": [0],
    "episodes": 30,  # the paper's runs per table
}

#: --quick: a smoke run of every stage (98-149 s measured with --n-jobs 2 on 2 cores)
QUICK: dict[str, Any] = {
    "agents": ["sdre", "lqr", "sac", "td3", "ppo"],
    "variants": ["stack-4", "sdre-kf", "oracle"],
    "budget": 2_000,
    "seeds": [0],
    "episodes": 5,
}

# heavier training first, so the pool packs well
_ORDER = {"sac": 0, "td3": 1, "recurrent-ppo": 2, "ppo": 3, "sdre": 4, "lqr": 5}


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface (``python scripts/compare_agents.py --help``)."""
    p = argparse.ArgumentParser(
        prog="compare_agents.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--env", default="SDREPendulum-v0", help="registered env id")
    p.add_argument("--agents", nargs="+", default=None,
                   help=f"agents: sdre, lqr, sac, td3, ppo, recurrent-ppo (default {DEFAULTS['agents']})")
    p.add_argument("--variants", nargs="+", default=None,
                   help=f"observation variants: raw, stack-k, {', '.join(ESTIMATOR_VARIANTS)}, oracle "
                        f"(default {DEFAULTS['variants']})")
    p.add_argument("--budget", type=int, default=None,
                   help=f"training env steps per learned agent (default {DEFAULTS['budget']})")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default [0])")
    p.add_argument("--episodes", type=int, default=None,
                   help=f"evaluation episodes per agent x variant x seed (default {DEFAULTS['episodes']})")
    p.add_argument("--eval-seed", type=int, default=1000, help="evaluation episode i is reset with eval_seed + i")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke run: {QUICK['agents']} on {QUICK['variants']}, budget {QUICK['budget']}, "
                        f"{QUICK['episodes']} episodes (explicit flags still win)")
    p.add_argument("--estimator-tuning", choices=("paper", "matched"), default="paper",
                   help="filter noise settings: the paper's (sdre_gym.estimators.paper_tuning: Q = 0.1 I, R = 0.1, "
                        "500 particles) or the library defaults matched to the env's true noise")
    p.add_argument("--hyperparams", type=json.loads, default=None,
                   help='JSON overrides per algorithm, e.g. \'{"sac": {"learning_rate": 3e-4}}\'')
    p.add_argument("--reference", default="sdre/sdre-kf", help="AGENT/VARIANT the paired cost differences refer to")
    p.add_argument("--success-tol", type=float, default=SUCCESS_TOL,
                   help="success band on the final state error ||x_T - x*|| (state units)")
    p.add_argument("--n-jobs", type=int, default=2, help="parallel jobs (local processes, or CPUs of a local Ray)")
    p.add_argument("--backend", choices=BACKENDS, default="loky",
                   help="loky: joblib local processes; ray: a Ray cluster; sequential: this process")
    p.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray instance)")
    p.add_argument("--out", type=Path, default=Path("results/compare"), help="output folder")
    p.add_argument("--cache-dir", type=Path, default=None, help="trained-model cache (default <out>/models)")
    p.add_argument("--no-cache", action="store_true", help="train afresh and do not save models")
    p.add_argument("--no-plot", action="store_true", help="skip compare.png")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _resolve(args: argparse.Namespace) -> argparse.Namespace:
    base = QUICK if args.quick else DEFAULTS
    for key in ("agents", "variants", "budget", "seeds", "episodes"):
        if getattr(args, key) is None:
            setattr(args, key, base[key])
    args.agents = [a.lower() for a in args.agents]
    for v in args.variants:
        parse_variant(v)
    if args.budget < 1 or args.episodes < 1:
        raise SystemExit("--budget and --episodes must be >= 1")
    if args.cache_dir is None:
        args.cache_dir = args.out / "models"
    return args


def _estimator_kwargs(env_id: str, variant: str, tuning: str) -> dict[str, Any]:
    kind, _ = parse_variant(variant)
    if tuning != "paper" or kind not in ESTIMATOR_VARIANTS:
        return {}
    from sdre_gym.estimators import paper_tuning

    kw = paper_tuning(env_id, kind)
    return {"estimator_kwargs": {k: np.asarray(v).tolist() if np.ndim(v) else v for k, v in kw.items()}}


def build_jobs(args: argparse.Namespace) -> list[Job]:
    """One :class:`~agents.baselines.jobs.Job` per agent x variant (x seed for learned agents).

    :param args: parsed and resolved arguments (see :func:`build_parser`).
    :returns: the jobs, heaviest first.
    """
    jobs: list[Job] = []
    for agent in args.agents:
        for variant in variants_for(agent, args.variants):
            common = dict(
                agent=agent, variant=variant, env_id=args.env, n_episodes=args.episodes, eval_seed=args.eval_seed,
                variant_kwargs=_estimator_kwargs(args.env, variant, args.estimator_tuning), n_trajectories=1,
            )
            if agent in ("sdre", "lqr"):
                jobs.append(Job(**common))
                continue
            for seed in args.seeds:
                jobs.append(Job(
                    **common, seed=seed, budget=args.budget,
                    hyperparams=(args.hyperparams or {}).get(agent),
                    cache_dir=None if args.no_cache else str(args.cache_dir),
                    progress_bar=args.n_jobs == 1 and args.backend != "ray" and not args.no_progress,
                ))
    jobs.sort(key=lambda j: _ORDER.get(j.agent, 9))
    return jobs


def _stats(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    n = v.size
    mean = float(v.mean())
    se = float(v.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    return {"mean": mean, "se": se, "ci_lo": mean - 1.96 * se, "ci_hi": mean + 1.96 * se, "n": n}


def summarize_results(
    results: list[dict[str, Any]], *, reference: str = "sdre/sdre-kf", success_tol: float = SUCCESS_TOL
) -> list[dict[str, Any]]:
    """One row per agent x variant, pooled over training seeds.

    Intervals are 95% normal intervals ``mean +- 1.96 se`` over all pooled episodes
    (:func:`agents.evaluation.summarize`). ``dJ`` is the paired cost difference
    ``J(row) - J(reference)`` on the same evaluation seeds (common random numbers).

    :param results: :func:`agents.baselines.jobs.run_job` dicts.
    :param reference: ``"agent/variant"`` of the reference row (no ``dJ`` without it).
    :param success_tol: success band on ``final_error`` (state units).
    :returns: rows (dicts of plain floats), sorted by mean cost.
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for res in results:
        groups.setdefault((res["agent"], res["variant"]), []).append(res)
    ref_cost: dict[int, float] = {}
    ref_agent, _, ref_variant = reference.partition("/")
    for res in groups.get((ref_agent, ref_variant), []):
        for ep in res["episodes"]:
            ref_cost.setdefault(int(ep["seed"]), float(ep["cost"]))
    fields = set(EpisodeMetrics.__dataclass_fields__)
    rows = []
    for (agent, variant), jobs in groups.items():
        eps = [ep for res in jobs for ep in res["episodes"]]
        metrics = [EpisodeMetrics(**{k: v for k, v in ep.items() if k in fields}) for ep in eps]
        with np.errstate(invalid="ignore"):  # inf - inf in summarize() when no episode settled
            s = summarize(metrics)
        final = np.array([m.final_error for m in metrics])
        term = np.array([m.terminated for m in metrics])
        success = (~term) & (final <= success_tol)
        diffs = np.array([m.cost - ref_cost[m.seed] for m in metrics if m.seed in ref_cost])
        learned = agent not in ("sdre", "lqr")
        mse = np.array([m.est_mse for m in metrics], dtype=np.float64)
        row: dict[str, Any] = {
            "agent": agent,
            "variant": variant,
            "n_seeds": len(jobs),
            "n_episodes": len(metrics),
            "return": _ci_of(s["episode_return"]),
            "cost": _ci_of(s["cost"]),
            "dcost": _stats(diffs) if diffs.size else None,
            "success_rate": float(success.mean()),
            "terminated": int(term.sum()),
            "final_error": _ci_of(s["final_error"]),
            "rms_control": float(s["rms_control"]["mean"]),
            "peak_control": float(s["peak_control"]["mean"]),
            "est_mse": np.nanmean(mse, axis=0).tolist() if np.isfinite(mse).any() else None,
            "policy_time_us": 1e6 * float(s["policy_time"]["mean"]),
            "step_time_us": 1e6 * float(np.mean([r["step_time"] for r in jobs])),
            "train_time_s": float(np.mean([r["train_time"] for r in jobs])) if learned else 0.0,
            "budget": int(jobs[0]["budget"]) if learned else 0,
            "cached": learned and all(bool(r.get("cached")) for r in jobs),
        }
        rows.append(row)
    rows.sort(key=lambda r: (not math.isfinite(r["cost"]["mean"]), r["cost"]["mean"]))
    return rows


def _ci_of(s: dict[str, Any]) -> dict[str, float]:
    lo, hi = s["ci95"]
    return {"mean": float(s["mean"]), "se": float(s["se"]), "ci_lo": float(lo), "ci_hi": float(hi), "n": int(s["n"])}


def _pm(d: dict[str, float] | None, fmt: str = "{:.3g}") -> str:
    if d is None or not math.isfinite(d["mean"]):
        return "—"
    half = d["mean"] - d["ci_lo"]
    if not math.isfinite(half):
        return fmt.format(d["mean"])
    return f"{fmt.format(d['mean'])} ± {fmt.format(half)}"


def _markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    head = ("| agent | variant | n | return | cost J | ΔJ vs " + meta["reference"] + " | success | final error "
            "| rms u | est. MSE | policy µs/step | env+est. µs/step | train s |")
    lines = [
        "# Agent comparison",
        "",
        f"Command: `{meta['command']}`",
        "",
        f"Env `{meta['env']}`, training budget {meta['budget']} env steps per learned agent, training seeds "
        f"{meta['seeds']}, {meta['episodes']} evaluation episodes (seeds {meta['eval_seed']}–"
        f"{meta['eval_seed'] + meta['episodes'] - 1}, the same noise for every agent), estimator tuning "
        f"`{meta['estimator_tuning']}`. Wall time {meta['wall_time_s']:.0f} s with backend `{meta['backend']}`, "
        f"`--n-jobs {meta['n_jobs']}` ({meta['machine']}).",
        "",
        head,
        "|" + "---|" * (head.count("|") - 1),
    ]
    for r in rows:
        mse = "—" if r["est_mse"] is None else " / ".join(f"{v:.2g}" for v in r["est_mse"])
        train = "—"
        if r["agent"] not in ("sdre", "lqr"):
            train = f"{r['train_time_s']:.0f}" + (" (cached)" if r["cached"] else "")
        lines.append(
            f"| {r['agent']} | {r['variant']} | {r['n_episodes']} | {_pm(r['return'])} | {_pm(r['cost'])} "
            f"| {_pm(r['dcost'])} | {100 * r['success_rate']:.0f}% | {_pm(r['final_error'], '{:.2g}')} "
            f"| {r['rms_control']:.3g} | {mse} | {r['policy_time_us']:.0f} | {r['step_time_us']:.0f} | {train} |"
        )
    lines += [
        "",
        "- Values are mean ± half-width of the 95% normal interval (1.96 standard errors) over the episodes "
        "(pooled over training seeds).",
        f"- ΔJ is the paired difference J(row) − J({meta['reference']}) on the same evaluation seeds "
        "(common random numbers); an interval excluding 0 is a significant difference.",
        f"- Cost J = Σ (e'Qe + u'Ru) dt with the env's weights (= −return). Success: not terminated and final "
        f"state error ‖x_T − x*‖ ≤ {meta['success_tol']} (state units).",
        "- rms u in the env's physical action units; est. MSE per state component (estimate variants only).",
        "- policy µs/step: one `predict` call; env+est. µs/step: one `env.step`, including the estimator.",
        "- oracle observes the true state: an upper bound, not a realisable controller.",
        "",
    ]
    return "\n".join(lines)


_CSV_FIELDS = [
    "agent", "variant", "n_seeds", "n_episodes", "return_mean", "return_ci_lo", "return_ci_hi", "cost_mean",
    "cost_ci_lo", "cost_ci_hi", "dcost_mean", "dcost_ci_lo", "dcost_ci_hi", "success_rate", "terminated",
    "final_error_mean", "final_error_ci_lo", "final_error_ci_hi", "rms_control", "peak_control", "est_mse",
    "policy_time_us", "step_time_us", "train_time_s", "budget", "cached",
]


def _csv_row(r: dict[str, Any]) -> dict[str, Any]:
    out = {k: r[k] for k in ("agent", "variant", "n_seeds", "n_episodes", "success_rate", "terminated",
                             "rms_control", "peak_control", "policy_time_us", "step_time_us", "train_time_s",
                             "budget", "cached")}
    for key in ("return", "cost", "dcost", "final_error"):
        d = r[key] or {"mean": math.nan, "ci_lo": math.nan, "ci_hi": math.nan}
        out.update({f"{key}_mean": d["mean"], f"{key}_ci_lo": d["ci_lo"], f"{key}_ci_hi": d["ci_hi"]})
    out["est_mse"] = "" if r["est_mse"] is None else " ".join(f"{v:.6g}" for v in r["est_mse"])
    return out


def _plot(results: list[dict[str, Any]], rows: list[dict[str, Any]], path: Path, reference: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0_target = float((results[0].get("x_target") or [0.0])[0])
    by_key = {}
    for res in results:
        by_key.setdefault(f"{res['agent']}/{res['variant']}", []).append(res)
    labels = [f"{r['agent']}/{r['variant']}" for r in rows]
    returns = [[ep["episode_return"] for res in by_key[k] for ep in res["episodes"]] for k in labels]

    # a few trajectories: the reference, SDRE on the true state, and the best variant of each learned agent
    chosen = [k for k in (reference, "sdre/oracle") if k in by_key]
    for agent in dict.fromkeys(r["agent"] for r in rows):
        if agent in ("sdre", "lqr"):
            continue
        best = next(f"{r['agent']}/{r['variant']}" for r in rows if r["agent"] == agent)
        if best not in chosen:
            chosen.append(best)

    fig = plt.figure(figsize=(13, max(4.5, 0.32 * len(labels) + 1.5)))
    ax_r = fig.add_subplot(1, 2, 1)
    ax_e = fig.add_subplot(2, 2, 2)
    ax_u = fig.add_subplot(2, 2, 4, sharex=ax_e)
    ypos = np.arange(len(labels))[::-1]
    costs = [[-v for v in vals] for vals in returns]  # J = -return > 0: a log axis shows decades
    try:
        ax_r.boxplot(costs, positions=ypos, orientation="horizontal", widths=0.6, showfliers=False)
    except TypeError:  # matplotlib < 3.10
        ax_r.boxplot(costs, positions=ypos, vert=False, widths=0.6, showfliers=False)
    rng = np.random.default_rng(0)
    for y, vals in zip(ypos, costs, strict=True):
        ax_r.scatter(vals, y + rng.uniform(-0.2, 0.2, len(vals)), s=8, alpha=0.6)
    ax_r.set_yticks(ypos, labels)
    flat = np.array([v for vals in costs for v in vals])
    if flat.size and flat.min() > 0 and flat.max() / flat.min() > 20:
        ax_r.set_xscale("log")
    ax_r.set_xlabel("episode cost J = −return (lower is better)")
    ax_r.set_title("episode cost J (= −return) per agent / variant, same noise seeds")
    for key in chosen:
        traj = by_key[key][0]["trajectories"]
        if not traj:
            continue
        tr = traj[0]
        X = np.asarray(tr["state"], dtype=np.float64)
        U = np.asarray(tr["action"], dtype=np.float64)
        t = np.asarray(tr["t"], dtype=np.float64)
        ax_e.plot(t[: len(X)], X[:, 0] - x0_target, lw=1, label=key)
        ax_u.plot(t[: len(U)], U[:, 0], lw=1, drawstyle="steps-post", label=key)  # u_k held over [t_k, t_k+1)
    ax_e.axhline(0.0, color="0.6", lw=0.5)
    ax_e.set_ylabel("x0 − x0* (first state error)")
    ax_e.set_title(f"first evaluation episode (seed {results[0]['eval_seed']})")
    ax_e.legend(fontsize=7)
    ax_u.set_ylabel("applied action u")
    ax_u.set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the comparison and write ``results.{md,csv,json}`` and ``compare.png`` into ``--out``.

    :param argv: command-line arguments (default ``sys.argv[1:]``).
    :returns: ``{"config", "rows", "jobs", "paths", "markdown"}``: the configuration, the summary rows
        (:func:`summarize_results`), every job's result (per-episode metrics and trajectories),
        the written file paths and the Markdown table.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _resolve(build_parser().parse_args(argv))
    jobs = build_jobs(args)
    if not jobs:
        raise SystemExit("no jobs: SDRE/LQR need a state variant (an estimator or oracle)")
    for agent in args.agents:
        if agent in ("sdre", "lqr") and not any(is_state_variant(v) for v in args.variants):
            print(f"note: {agent} skipped, it needs a state variant", file=sys.stderr)
    t0 = time.perf_counter()
    results = run_jobs(jobs, backend=args.backend, n_jobs=args.n_jobs, address=args.address,
                       progress=not args.no_progress)
    wall = time.perf_counter() - t0
    rows = summarize_results(results, reference=args.reference, success_tol=args.success_tol)
    config = {
        "command": "python scripts/compare_agents.py " + shlex.join(argv),
        "env": args.env, "agents": args.agents, "variants": args.variants, "budget": args.budget,
        "seeds": args.seeds, "episodes": args.episodes, "eval_seed": args.eval_seed,
        "estimator_tuning": args.estimator_tuning, "hyperparams": args.hyperparams, "reference": args.reference,
        "success_tol": args.success_tol, "backend": args.backend, "n_jobs": args.n_jobs, "address": args.address,
        "wall_time_s": wall,
        "machine": f"{platform.machine()}, {_cpu_count()} CPUs, Python {platform.python_version()}",
    }
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    md = _markdown(rows, config)
    paths = {"md": out / "results.md", "csv": out / "results.csv", "json": out / "results.json"}
    paths["md"].write_text(md)
    with paths["csv"].open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=_CSV_FIELDS)
        writer.writeheader()
        for r in rows:
            writer.writerow(_csv_row(r))
    slim_jobs = [{k: v for k, v in res.items() if k != "trajectories"} for res in results]
    payload = json.loads(json.dumps({"config": config, "rows": rows, "jobs": slim_jobs}, default=repr))
    paths["json"].write_text(json.dumps(json_safe(payload), indent=1, allow_nan=False))
    if not args.no_plot:
        paths["png"] = out / "compare.png"
        _plot(results, rows, paths["png"], args.reference)
    print(md)
    return {"config": config, "rows": rows, "jobs": results, "paths": {k: str(v) for k, v in paths.items()},
            "markdown": md}


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


if __name__ == "__main__":
    main()
