"""Compare SDRE and LQR with learned policies (SAC, TD3, PPO, RecurrentPPO) on both systems, with RL statistics.

Protocol, per system (``--env-ids``, default ``SDREPendulum-v0`` and ``SDREVanDerPol-v0``):

- **Settings** of :mod:`agents.baselines.tasks` for every agent: the matched action bound (SDRE and
  LQR clip to it too), one action every ``action_repeat`` env steps (SDRE and LQR act at that rate
  too), the discount from the 2.5 s horizon; learned agents train on rewards x ``reward_scale`` from
  randomised starts and are evaluated, like SDRE and LQR, from the env's default start on unscaled
  rewards (``J = -return``). Hyperparameters: the shipped zoo YAML of
  ``agents/baselines/hyperparams/`` (written by ``scripts/tune_baselines.py``); RecurrentPPO uses
  PPO's with ``MlpLstmPolicy``.
- **Variants** raw, stack-4, sdre-kf, ekf, pf, ukf, oracle (:mod:`agents.variants`); SDRE and LQR
  run on the state variants, RecurrentPPO (the memory baseline) on raw and stack-4.
- **Seeds**: every learned agent x variant is trained with each of ``--seeds`` (default 0-4) and
  evaluated on the same ``--episodes`` episodes, seeded ``--eval-seed + i`` (default from 1000; the
  tuning used seeds from 500, the learning curves seeds from 2000). sdre-gym draws its noise
  independently of the actions, so every agent meets the same noise realisations.
- **Statistics** per agent x variant: the interquartile mean (IQM) over seeds of the per-seed mean
  cost J, with a 95% percentile bootstrap CI over seeds (stratified: seeds resampled within the
  agent x variant; ``scipy.stats.bootstrap`` with a seeded generator); the success rate (not
  terminated and ``||x_T - x*|| <= --success-tol``); the paired per-episode cost difference against
  SDRE on the same estimate (``--reference same``; SDRE on ``sdre-kf`` for the measurement variants
  raw and stack-k), averaged over seeds per episode, with its standard error over the episodes.
- **Learning curves**: J against env steps (mean and 95% CI over seeds) with SDRE and LQR as lines,
  one PNG per system.

Outputs under ``--out/<env-id>/`` (default ``docs/results/compare``): ``results.json`` (``"rows"`` and
``"settings"``), ``results.md``, ``curves.png``, and ``models/<algo>-<variant>.zip`` + ``.json``: the
best-seed SAC/TD3/PPO model on oracle and sdre-kf with the keywords of
``agents.variants.make_variant_env`` that build its evaluation env; the verification step reloads
each with ``agents.baselines.load_agent`` and re-evaluates it (the reported seeds must give the
reported J again; fresh seeds give the figure in ``verification``).

Trained models are cached (``--cache-dir``, default ``results/compare-cache``), keyed by the library
version, a digest of the env/estimator sources and every setting; saves are atomic, and a damaged
cached file is reported and retrained. An interrupted run resumes from the cache.

Usage::

    python scripts/compare_agents.py                 # the full protocol
    python scripts/compare_agents.py --quick         # a smoke run of every stage
    python scripts/compare_agents.py --env-ids SDREPendulum-v0 --agents sdre lqr td3 --variants oracle sdre-kf
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if not __package__ and str(ROOT) not in sys.path:  # run as a file from a checkout
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from agents.baselines.jobs import BACKENDS, Job, run_jobs  # noqa: E402
from agents.variants import ESTIMATOR_VARIANTS, is_state_variant, parse_variant, variants_for  # noqa: E402
from sdre_gym.scripting import int_at_least, staged  # noqa: E402

__all__ = ["DEFAULTS", "QUICK", "SUCCESS_TOL", "build_jobs", "build_parser", "iqm", "iqm_ci", "main",
           "readme_table", "summarize_results", "write_readme_table"]

#: success: not terminated and ``||x_T - x*|| <= SUCCESS_TOL`` at the last step (state units)
SUCCESS_TOL = 0.2
#: learned agents
LEARNED = ("sac", "td3", "ppo", "recurrent-ppo")
AGENTS = ("sdre", "lqr", *LEARNED)
#: memory baseline: RecurrentPPO runs on the measurement variants only
MEMORY_VARIANT_KINDS = ("raw", "stack")
#: models committed per system: these algorithms on these variants (best seed)
SHIPPED_ALGOS, SHIPPED_VARIANTS = ("sac", "td3", "ppo"), ("oracle", "sdre-kf")

#: the full protocol
DEFAULTS: dict[str, Any] = {
    "env_ids": ["SDREPendulum-v0", "SDREVanDerPol-v0"],
    "agents": list(AGENTS),
    "variants": ["raw", "stack-4", "sdre-kf", "ekf", "pf", "ukf", "oracle"],
    "budget": 8_000,  # agent steps (40 000 env steps at action repeat 5)
    "seeds": [0, 1, 2, 3, 4],
    "episodes": 30,
    "curve_points": 5,
    "curve_episodes": 5,
}
#: --quick: every stage once, small
QUICK: dict[str, Any] = {
    "env_ids": ["SDREPendulum-v0"],
    "agents": ["sdre", "lqr", "td3", "ppo"],
    "variants": ["sdre-kf", "oracle"],
    "budget": 600,
    "seeds": [0, 1],
    "episodes": 3,
    "curve_points": 2,
    "curve_episodes": 2,
}
_ORDER = {"sac": 0, "td3": 1, "recurrent-ppo": 2, "ppo": 3, "sdre": 4, "lqr": 5}


# ----------------------------------------------------------------------------- command line
def _tolerance(text: str) -> float:
    try:
        v = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--success-tol must be a finite number > 0, got {text!r}") from exc
    if not (0 < v < math.inf):
        raise argparse.ArgumentTypeError(f"--success-tol must be a finite number > 0, got {text!r}")
    return v


def _hyperparams(text: str) -> dict[str, dict[str, Any]]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"--hyperparams must be a JSON object, got {text!r}: {exc}") from exc
    if not isinstance(value, dict) or not all(k in LEARNED and isinstance(v, dict) for k, v in value.items()):
        raise argparse.ArgumentTypeError(
            f"--hyperparams must map algorithms {list(LEARNED)} to objects of overrides, got {text!r}")
    return value


def _variant(text: str) -> str:
    try:
        parse_variant(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc
    return text


def _env_id(text: str) -> str:
    import gymnasium as gym

    import sdre_gym  # noqa: F401
    from agents.baselines.tasks import TASKS
    from sdre_gym.models.base import SDCModel

    try:
        env = gym.make(text)
    except gym.error.Error as exc:
        raise argparse.ArgumentTypeError(f"unknown env id {text!r}: {exc}") from exc
    model = getattr(env.unwrapped, "model", None)
    env.close()
    if not isinstance(model, SDCModel):
        raise argparse.ArgumentTypeError(f"env id {text!r} has no SDC model (env.unwrapped.model); SDRE needs one")
    if text not in TASKS:
        raise argparse.ArgumentTypeError(f"env id {text!r} has no task settings; known: {sorted(TASKS)}")
    return text


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface; every default is stated once, in its help line."""
    d = DEFAULTS
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env-ids", nargs="+", type=_env_id, default=None,
                   help=f"systems (default {' '.join(d['env_ids'])})")
    p.add_argument("--agents", nargs="+", choices=AGENTS, default=None,
                   help=f"agents (default {' '.join(d['agents'])})")
    p.add_argument("--variants", nargs="+", type=_variant, default=None,
                   help=f"observation variants: raw, stack-k, {', '.join(ESTIMATOR_VARIANTS)}, oracle "
                        f"(default {' '.join(d['variants'])})")
    p.add_argument("--learned-variants", nargs="+", type=_variant, default=None,
                   help="variants of the learned agents, if fewer than --variants (default: --variants)")
    p.add_argument("--budget", type=int_at_least(1, "--budget"), default=None,
                   help=f"training agent steps per learned agent x variant x seed (default {d['budget']})")
    p.add_argument("--seeds", type=int_at_least(0, "--seeds"), nargs="+", default=None,
                   help=f"training seeds, >= 0 (default {' '.join(map(str, d['seeds']))})")
    p.add_argument("--episodes", type=int_at_least(1, "--episodes"), default=None,
                   help=f"evaluation episodes per job (default {d['episodes']})")
    p.add_argument("--eval-seed", type=int_at_least(0, "--eval-seed"), default=1000,
                   help="evaluation episode i is reset with eval_seed + i (default 1000)")
    p.add_argument("--curve-points", type=int_at_least(0, "--curve-points"), default=None,
                   help=f"learning-curve evaluations per training run, 0: none (default {d['curve_points']})")
    p.add_argument("--curve-episodes", type=int_at_least(1, "--curve-episodes"), default=None,
                   help=f"episodes per learning-curve point, seeded from 2000 (default {d['curve_episodes']})")
    p.add_argument("--quick", action="store_true",
                   help=f"smoke run: {' '.join(QUICK['agents'])} on {' '.join(QUICK['variants'])} of "
                        f"{' '.join(QUICK['env_ids'])}, budget {QUICK['budget']}, seeds "
                        f"{' '.join(map(str, QUICK['seeds']))}, {QUICK['episodes']} episodes "
                        "(explicit flags still win)")
    p.add_argument("--estimator-tuning", choices=("paper", "matched"), default="paper",
                   help="filter noise settings: the paper's (sdre_gym.estimators.paper_tuning) or the library "
                        "defaults matched to the env's noise (default paper)")
    p.add_argument("--hyperparams", type=_hyperparams, default=None,
                   help='JSON overrides per algorithm on top of the shipped YAML, e.g. \'{"sac": '
                        '{"learning_rate": 3e-4}}\' (default none)')
    p.add_argument("--reference", choices=("same", "sdre-kf", "ekf", "pf", "ukf", "oracle"), default="same",
                   help="SDRE variant of the paired cost differences: 'same' (the row's own estimate; sdre-kf "
                        "for raw and stack-k) or a fixed one (default same)")
    p.add_argument("--success-tol", type=_tolerance, default=SUCCESS_TOL,
                   help=f"success band on ||x_T - x*|| in state units (default {SUCCESS_TOL})")
    p.add_argument("--n-jobs", type=int_at_least(1, "--n-jobs"), default=2,
                   help="parallel jobs, >= 1 (default 2)")
    p.add_argument("--backend", choices=BACKENDS, default="loky",
                   help="loky: joblib processes; ray: a Ray cluster; sequential: this process (default loky)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray instance)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder, one subfolder per env id (default docs/results/compare; with --quick "
                        "results/compare-quick)")
    p.add_argument("--cache-dir", type=Path, default=Path("results/compare-cache"),
                   help="trained-model cache (default results/compare-cache)")
    p.add_argument("--no-cache", action="store_true", help="train afresh and save nothing in the cache")
    p.add_argument("--no-plot", action="store_true", help="skip the learning-curve PNGs")
    p.add_argument("--no-verify", action="store_true", help="skip reloading the shipped models")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--write-readme", action="store_true",
                   help="only rewrite the README's comparison table from the results.json files under --out, "
                        "then exit")
    return p


def _resolve(args: argparse.Namespace) -> argparse.Namespace:
    base = QUICK if args.quick else DEFAULTS
    for key in ("env_ids", "agents", "variants", "budget", "seeds", "episodes", "curve_points", "curve_episodes"):
        if getattr(args, key) is None:
            setattr(args, key, base[key])
    if args.learned_variants is None:
        args.learned_variants = list(args.variants)
    if args.out is None:
        args.out = Path("results/compare-quick" if args.quick else "docs/results/compare")
    return args


# ----------------------------------------------------------------------------- jobs
def _estimator_kwargs(env_id: str, variant: str, tuning: str) -> dict[str, Any]:
    kind, _ = parse_variant(variant)
    if tuning != "paper" or kind not in ESTIMATOR_VARIANTS:
        return {}
    from sdre_gym.estimators import paper_tuning

    kw = paper_tuning(env_id, kind)
    return {"estimator_kwargs": {k: np.asarray(v).tolist() if np.ndim(v) else v for k, v in kw.items()}}


def agent_variants(agent: str, variants: list[str]) -> list[str]:
    """The variants ``agent`` runs on: SDRE/LQR the state variants, RecurrentPPO the measurement ones."""
    if agent == "recurrent-ppo":
        return [v for v in variants if parse_variant(v)[0] in MEMORY_VARIANT_KINDS]
    return variants_for(agent, variants)


def hyperparams_for(agent: str, env_id: str, overrides: dict[str, dict[str, Any]] | None) -> dict[str, Any]:
    """The shipped settings of ``agent`` on ``env_id`` (RecurrentPPO: PPO's, ``MlpLstmPolicy``) plus overrides."""
    from agents.baselines.hyperparams import task_hyperparams

    if agent == "recurrent-ppo":
        hp = task_hyperparams("ppo", env_id)
        hp["policy"] = "MlpLstmPolicy"
        hp.pop("use_sde", None)  # RecurrentPPO's LSTM policy: plain Gaussian exploration
        hp.pop("sde_sample_freq", None)
    else:
        hp = task_hyperparams(agent, env_id)
    hp.pop("n_timesteps", None)
    hp.update((overrides or {}).get(agent, {}))
    return hp


def build_jobs(args: argparse.Namespace) -> list[Job]:
    """One job per env x agent x variant (x seed for learned agents), heaviest first."""
    from agents.baselines.tasks import task_settings

    jobs: list[Job] = []
    for env_id in args.env_ids:
        ts = task_settings(env_id)
        train = ts.train_kwargs()
        train_kwargs = {"reward_scale": train["reward_scale"], "initial_state_cov": train["initial_state_cov"]}
        every = max(1, args.budget // args.curve_points) if args.curve_points else 0
        for agent in args.agents:
            for variant in agent_variants(agent, args.variants if agent in ("sdre", "lqr") else args.learned_variants):
                common = dict(agent=agent, variant=variant, env_id=env_id, n_episodes=args.episodes,
                              eval_seed=args.eval_seed, n_trajectories=0, success_tol=args.success_tol,
                              variant_kwargs={**_estimator_kwargs(env_id, variant, args.estimator_tuning),
                                              **ts.eval_kwargs()})
                if agent in ("sdre", "lqr"):
                    jobs.append(Job(**common))
                    continue
                for seed in args.seeds:
                    jobs.append(Job(**common, seed=seed, budget=args.budget,
                                    hyperparams=hyperparams_for(agent, env_id, args.hyperparams),
                                    train_kwargs=train_kwargs, curve_every=every,
                                    curve_episodes=args.curve_episodes,
                                    cache_dir=None if args.no_cache else str(args.cache_dir),
                                    progress_bar=args.n_jobs == 1 and not args.no_progress))
    jobs.sort(key=lambda j: _ORDER.get(j.agent, 9))
    return jobs


# ----------------------------------------------------------------------------- statistics
def iqm(values: Any) -> float:
    """Interquartile mean: the mean of the middle 50% (``scipy.stats.trim_mean(values, 0.25)``)."""
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(values, dtype=np.float64), 0.25))


def iqm_ci(values: Any, seed: int = 0, n_resamples: int = 2000) -> tuple[float, float]:
    """95% percentile bootstrap CI of the IQM of ``values`` (one per training seed), resampling seeds.

    ``scipy.stats.bootstrap`` with a seeded ``numpy.random.Generator``; one value gives ``(v, v)``, and
    resamples that are all equal give that value.
    """
    from scipy.stats import bootstrap

    v = np.asarray(values, dtype=np.float64)
    if v.size < 2 or np.all(v == v[0]):
        return float(v[0]), float(v[0])
    res = bootstrap((v,), lambda x, axis=-1: _trim_mean(x, axis), n_resamples=n_resamples, confidence_level=0.95,
                    method="percentile", rng=np.random.default_rng(seed), vectorized=True)
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def _trim_mean(x: np.ndarray, axis: int) -> np.ndarray:
    from scipy.stats import trim_mean

    return trim_mean(x, 0.25, axis=axis)


def _episode_J(res: dict[str, Any]) -> dict[int, float]:
    return {int(ep["seed"]): -float(ep["episode_return"]) for ep in res["episodes"]}


def _episode_success(res: dict[str, Any], tol: float) -> list[bool]:
    return [not ep["terminated"] and ep["final_error"] is not None and float(ep["final_error"]) <= tol
            for ep in res["episodes"]]


def reference_variant(variant: str, reference: str) -> str:
    """The SDRE variant a row's paired differences refer to (``reference='same'``: its own estimate)."""
    if reference != "same":
        return reference
    return variant if is_state_variant(variant) else "sdre-kf"


def summarize_results(results: list[dict[str, Any]], *, reference: str = "same", success_tol: float = SUCCESS_TOL,
                      bootstrap_seed: int = 0) -> list[dict[str, Any]]:
    """One row per agent x variant (results of one env id).

    ``J_iqm``: IQM over training seeds of the per-seed mean cost; ``J_ci95``: :func:`iqm_ci`;
    ``success``: the fraction of successful episodes over all seeds; ``dJ_paired``: the mean over
    episodes of the per-episode cost difference to SDRE on :func:`reference_variant` (each episode's
    difference averaged over the seeds), ``dJ_paired_se`` its standard error over episodes (``None``
    without that SDRE row).
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for res in results:
        groups.setdefault((res["agent"], res["variant"]), []).append(res)
    rows = []
    for (agent, variant), rs in groups.items():
        rs = sorted(rs, key=lambda r: int(r["seed"]))
        per_seed = [float(np.mean(list(_episode_J(r).values()))) for r in rs]
        lo, hi = iqm_ci(per_seed, seed=bootstrap_seed)
        success = [s for r in rs for s in _episode_success(r, success_tol)]
        ref_v = reference_variant(variant, reference)
        ref = groups.get(("sdre", ref_v))
        dj = dj_se = None
        if ref is not None:
            ref_J = _episode_J(ref[0])
            seeds = sorted(set.intersection(*(set(_episode_J(r)) for r in rs)) & set(ref_J))
            if seeds:
                diffs = np.array([np.mean([_episode_J(r)[s] for r in rs]) - ref_J[s] for s in seeds])
                dj = float(diffs.mean())
                dj_se = float(diffs.std(ddof=1) / math.sqrt(diffs.size)) if diffs.size > 1 else None
        rows.append({
            "agent": agent, "variant": variant, "n_seeds": len(rs), "J_iqm": iqm(per_seed), "J_ci95": [lo, hi],
            "success": float(np.mean(success)), "dJ_paired": dj, "dJ_paired_se": dj_se,
            "reference": f"sdre/{ref_v}", "J_per_seed": per_seed, "seeds": [int(r["seed"]) for r in rs],
            "train_time_s": float(sum(float(r.get("train_time") or 0.0) for r in rs)),
            "cached": int(sum(bool(r.get("cached")) for r in rs)),
        })
    rows.sort(key=lambda r: (AGENTS.index(r["agent"]) if r["agent"] in AGENTS else 99, r["variant"]))
    return rows


# ----------------------------------------------------------------------------- outputs
def _atomic_write(path: Path, data: str | bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    if isinstance(data, bytes):
        tmp.write_bytes(data)
    else:
        tmp.write_text(data)
    os.replace(tmp, path)


def _fmt(x: Any, f: str = "{:.3f}") -> str:
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f.format(x)


def _markdown(env_id: str, rows: list[dict[str, Any]], settings: dict[str, Any], verification: list[dict[str, Any]],
              goals: list[dict[str, Any]]) -> str:
    task = settings["task"]
    lines = [f"# {env_id}: SDRE, LQR and learned policies", "",
             "Generated by `python scripts/compare_agents.py`; do not edit by hand.", "",
             f"Command: `{settings['command']}`", "",
             f"Run: {settings['wall_time_s']:.0f} s wall time on {settings['machine']['cpu_count']} cores "
             f"({settings['machine']['platform']}); training compute of this run's fresh models "
             f"{settings['train_compute_s']:.0f} s, of all the models in the tables (cached ones included) "
             f"{settings['models_train_compute_s']:.0f} s.", "",
             f"Settings: action bound ±{task['max_action']:g}, one action per "
             f"{task['action_repeat']} env steps ({task['dt_agent']:g} s) for every agent, "
             f"γ = exp(−{task['dt_agent']:g}/{task['tau']:g}) = {task['gamma']:.4f}, "
             f"training rewards × {task['reward_scale']:g} from starts with covariance "
             f"{task['train_initial_state_cov']:g} I; {settings['budget']} agent steps per run; seeds "
             f"{settings['seeds']}; {settings['episodes']} evaluation episodes (seeds {settings['eval_seed']}.."
             f"{settings['eval_seed'] + settings['episodes'] - 1}) from the default start.", "",
             "J: the episode's quadratic cost (−return, unscaled). IQM over seeds of the per-seed mean J, 95% "
             "percentile bootstrap CI over seeds; success: not terminated and ‖x_T − x*‖ ≤ "
             f"{settings['success_tol']:g}; ΔJ: paired per-episode difference to SDRE on the same estimate "
             "(sdre-kf for raw/stack), ± its standard error over episodes.", "",
             "| agent | variant | seeds | J (IQM) | 95% CI | success | ΔJ vs SDRE | SE |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['agent']} | {r['variant']} | {r['n_seeds']} | {_fmt(r['J_iqm'])} | "
                     f"[{_fmt(r['J_ci95'][0])}, {_fmt(r['J_ci95'][1])}] | {r['success']:.0%} | "
                     f"{_fmt(r['dJ_paired'], '{:+.3f}')} | {_fmt(r['dJ_paired_se'])} |")
    if goals:
        lines += ["", "## Goals", "", "| goal | measured | bound | status |", "|---|---|---|---|"]
        for g in goals:
            lines.append(f"| {g['goal']} | {_fmt(g['measured'])} | {g['bound']} | {g['status']} |")
    if verification:
        lines += ["", "## Shipped models (best seed) and their verification", "",
                  "| model | seed | reported J | reloaded J, same seeds | reloaded J, fresh seeds |",
                  "|---|---|---|---|---|"]
        for v in verification:
            lines.append(f"| {v['model']} | {v['seed']} | {_fmt(v['J_reported'])} | {_fmt(v['J_same_seeds'])} | "
                         f"{_fmt(v['J_fresh'])} (seeds {v['fresh_seeds'][0]}..{v['fresh_seeds'][1]}) |")
    lines += ["", "![learning curves](curves.png)", ""]
    return "\n".join(lines)


def _plot(env_id: str, results: list[dict[str, Any]], rows: list[dict[str, Any]], path: Path) -> None:
    """Learning curves: J vs env steps per variant (mean and 95% t-interval over seeds), SDRE/LQR as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    learned = [r for r in results if r["agent"] in LEARNED and r.get("curve")]
    variants = sorted({r["variant"] for r in learned}, key=lambda v: DEFAULTS["variants"].index(v)
                      if v in DEFAULTS["variants"] else 99)
    if not variants:
        return
    ref = {(r["agent"], r["variant"]): r["J_iqm"] for r in rows if r["agent"] in ("sdre", "lqr")}
    cols = min(4, len(variants))
    nrows = math.ceil(len(variants) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.4 * nrows), squeeze=False)
    colors = {"sac": "C0", "td3": "C1", "ppo": "C2", "recurrent-ppo": "C3"}
    for ax, variant in zip(axes.flat, variants, strict=False):
        for algo in LEARNED:
            curves = [r["curve"] for r in learned if r["agent"] == algo and r["variant"] == variant]
            if not curves:
                continue
            n = min(len(c) for c in curves)
            x = np.array([p["env_steps"] for p in curves[0][:n]])
            J = np.array([[p["J"] for p in c[:n]] for c in curves])
            mean = J.mean(axis=0)
            ax.plot(x, mean, "-o", ms=3, color=colors[algo], label=f"{algo} ({len(curves)} seeds)")
            if len(curves) > 1:
                from scipy.stats import t as student_t

                half = student_t.ppf(0.975, len(curves) - 1) * J.std(axis=0, ddof=1) / math.sqrt(len(curves))
                ax.fill_between(x, mean - half, mean + half, color=colors[algo], alpha=0.2)
        ref_v = reference_variant(variant, "same")
        for agent, style in (("sdre", "k--"), ("lqr", "k:")):
            if (agent, ref_v) in ref:
                ax.axhline(ref[(agent, ref_v)], color="k", ls=style[1:], lw=1, label=f"{agent} ({ref_v})")
        ax.set_yscale("log")
        ax.set_title(variant)
        ax.set_xlabel("env steps")
        ax.set_ylabel("J (curve seeds)")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(variants):]:
        ax.axis("off")
    fig.suptitle(f"{env_id}: learning curves (mean, 95% CI over seeds)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def ship_models(env_id: str, results: list[dict[str, Any]], rows: list[dict[str, Any]], out: Path,
                args: argparse.Namespace) -> list[dict[str, Any]]:
    """Copy the best-seed SAC/TD3/PPO model on oracle and sdre-kf to ``out/models`` with a sidecar."""
    shipped = []
    for algo in SHIPPED_ALGOS:
        for variant in SHIPPED_VARIANTS:
            rs = [r for r in results if r["agent"] == algo and r["variant"] == variant and r.get("model_path")]
            rs = [r for r in rs if Path(r["model_path"]).exists()]
            if not rs:
                continue
            best = min(rs, key=lambda r: float(np.mean(list(_episode_J(r).values()))))
            dest = out / "models" / f"{algo}-{variant}.zip"
            _atomic_write(dest, Path(best["model_path"]).read_bytes())
            kwargs = dict(best["variant_kwargs"])
            side = {"algo": algo, "env_id": env_id, "variant": variant, "seed": int(best["seed"]),
                    "budget": int(best["budget"]), "hyperparams": best["hyperparams"],
                    "train_kwargs": best["train_kwargs"], "make_variant_env": kwargs,
                    "J": float(np.mean(list(_episode_J(best).values()))), "eval_seed": int(best["eval_seed"]),
                    "episodes": int(best["n_episodes"]),
                    "usage": "agents.baselines.load_agent(zip); env = agents.variants.make_variant_env(env_id, "
                             "variant, **make_variant_env); J = -return"}
            _atomic_write(dest.with_suffix(".json"), json.dumps(side, indent=2))
            shipped.append(side | {"path": str(dest)})
    return shipped


def verify_models(shipped: list[dict[str, Any]], fresh_seed: int = 5000) -> list[dict[str, Any]]:
    """Reload each shipped model and evaluate it on the reported seeds (must match) and on fresh ones.

    The evaluation runs on one torch thread, as the jobs' did: with more threads the policy's float32 sums
    are taken in another order, and J moves in its eighth digit.

    :raises RuntimeError: when a reloaded model does not reproduce its reported J on the reported seeds.
    """
    import warnings

    from agents.baselines.training import load_agent, torch_threads
    from agents.evaluation import evaluate
    from agents.variants import make_variant_env

    out = []
    with torch_threads(1):
        for s in shipped:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                model = load_agent(s["path"])
            env = make_variant_env(s["env_id"], s["variant"], **s["make_variant_env"])
            same = float(np.mean([-m.episode_return for m in evaluate(model, env, s["episodes"], s["eval_seed"])]))
            fresh = float(np.mean([-m.episode_return for m in evaluate(model, env, s["episodes"], fresh_seed)]))
            if not math.isclose(same, s["J"], rel_tol=1e-9, abs_tol=1e-12):
                raise RuntimeError(f"{s['path']}: reloaded J {same} differs from the reported {s['J']}")
            out.append({"model": Path(s["path"]).name, "seed": s["seed"], "J_reported": s["J"],
                        "J_same_seeds": same, "J_fresh": fresh,
                        "fresh_seeds": [fresh_seed, fresh_seed + s["episodes"] - 1]})
    return out


def goals(env_id: str, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's goals on this system, measured: best learned IQM J / SDRE's J (oracle; sdre-kf) and success."""
    by = {(r["agent"], r["variant"]): r for r in rows}
    out = []
    for variant, bound in (("oracle", 1.5), ("sdre-kf", 2.0)):
        sdre = by.get(("sdre", variant))
        learned = [by[(a, variant)] for a in ("sac", "td3", "ppo") if (a, variant) in by]
        if sdre is None or not learned:
            continue
        best = min(learned, key=lambda r: r["J_iqm"])
        ratio = best["J_iqm"] / sdre["J_iqm"]
        out.append({"goal": f"{variant}: best learned ({best['agent']}) IQM J / SDRE J", "measured": ratio,
                    "bound": f"<= {bound}", "status": "met" if ratio <= bound else "missed"})
        if variant == "oracle":
            for r in learned:
                out.append({"goal": f"oracle: {r['agent']} success rate", "measured": r["success"],
                            "bound": ">= 0.9", "status": "met" if r["success"] >= 0.9 else "missed"})
    return out


def _code_state() -> dict[str, Any]:
    """The code that produced the results: the git commit, the files changed against it, the source digest."""
    import subprocess

    from agents.baselines.jobs import code_digest

    def git(*cmd: str) -> str:
        try:
            return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, timeout=30).stdout.rstrip()
        except (OSError, subprocess.SubprocessError):
            return ""

    changed = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()]
    return {"git_commit": git("rev-parse", "HEAD").strip() or None, "changed_files": changed,
            "code_digest": code_digest()}


README_MARKERS = ("<!-- compare-table:start -->", "<!-- compare-table:end -->")


def readme_table(out: Path, variants: tuple[str, ...] = SHIPPED_VARIANTS) -> str:
    """The README's comparison table, from ``<out>/<env-id>/results.json`` of each system that has one:
    every agent on ``variants`` (IQM J with its 95% CI over seeds, success, seeds), then the goals."""
    lines = ["| system | variant | agent | seeds | J (IQM) | 95% CI | success |", "|---|---|---|---|---|---|---|"]
    goal_lines: list[str] = []
    settings_lines: list[str] = []
    for env_id in DEFAULTS["env_ids"]:
        path = out / env_id / "results.json"
        if not path.exists():
            continue
        data = json.loads(path.read_text())
        system = env_id.removeprefix("SDRE").removesuffix("-v0")
        for variant in variants:
            for r in (r for r in data["rows"] if r["variant"] == variant):
                lo, hi = r["J_ci95"]
                lines.append(f"| {system} | {variant} | {r['agent']} | {r['n_seeds']} | {r['J_iqm']:.3f} | "
                             f"[{lo:.3f}, {hi:.3f}] | {r['success']:.0%} |")
        goal_lines += [f"- {system}, {g['goal']}: {g['measured']:.3f} (goal {g['bound']}): {g['status']}"
                       for g in data["goals"]]
        used = data["settings"].get("hyperparams", {})
        current = all(json.loads(json.dumps(hyperparams_for(a, env_id, None), default=repr)) == used[a]
                      for a in used)
        seeds = data["settings"]["seeds"]
        settings_lines.append(
            f"- {system}: {len(seeds)} training seed{'s' if len(seeds) > 1 else ''} per learned agent x variant, "
            + ("with the shipped (tuned) settings" if current else
               "with earlier settings than the shipped YAML (in its results.json; a rerun refreshes it)"))
    return "\n".join(lines + [""] + settings_lines + goal_lines) + "\n"


def write_readme_table(out: Path, readme: Path = ROOT / "README.md") -> None:
    """Replace the text between :data:`README_MARKERS` in ``readme`` with :func:`readme_table` (atomically).

    :raises ValueError: when ``readme`` lacks the markers.
    """
    text = readme.read_text()
    start, end = README_MARKERS
    if start not in text or end not in text:
        raise ValueError(f"{readme} has no {start} ... {end} block")
    head, rest = text.split(start, 1)
    tail = rest.split(end, 1)[1]
    _atomic_write(readme, f"{head}{start}\n{readme_table(out)}{end}{tail}")


def main(argv: list[str] | None = None) -> int:
    """Run the comparison; returns the exit status (argparse errors exit with 2 before any job)."""
    parser = build_parser()
    args = _resolve(parser.parse_args(argv))
    if args.write_readme:
        write_readme_table(args.out)
        print(f"rewrote the comparison table of {ROOT / 'README.md'} from {args.out}")
        return 0
    if args.backend != "ray" and args.address is not None:
        parser.error("--address applies to --backend ray only")
    t0 = time.perf_counter()
    jobs = build_jobs(args)
    results = run_jobs(jobs, backend=args.backend, n_jobs=args.n_jobs, address=args.address,
                       progress=not args.no_progress)
    wall = time.perf_counter() - t0

    command = "python scripts/compare_agents.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None
                                                                                      else sys.argv[1:]))
    for env_id in args.env_ids:
        res = [r for r in results if r["env_id"] == env_id]
        rows = summarize_results(res, reference=args.reference, success_tol=args.success_tol)
        # every output goes into a temporary folder beside <out>/<env-id>, which takes that folder's place only
        # when complete and verified: a stopped or failed run leaves the earlier results as they were
        final = args.out / env_id
        with staged(final) as out:
            _write_env_results(env_id, res, rows, out, args, command, wall)
        print(f"\n{env_id}: wrote {final / 'results.md'}")
        for r in rows:
            print(f"  {r['agent']:14s} {r['variant']:8s} seeds {r['n_seeds']} J {r['J_iqm']:.3f} "
                  f"[{r['J_ci95'][0]:.3f}, {r['J_ci95'][1]:.3f}] success {r['success']:.0%} "
                  f"dJ {_fmt(r['dJ_paired'], '{:+.3f}')}")
    print(f"total {wall:.0f} s")
    return 0


def _write_env_results(env_id: str, res: list[dict[str, Any]], rows: list[dict[str, Any]], out: Path,
                       args: argparse.Namespace, command: str, wall: float) -> None:
    """Ship and verify the models of one system and write its results.json, results.md and curves into ``out``."""
    from agents.baselines.tasks import task_settings

    shipped = [] if args.no_cache else ship_models(env_id, res, rows, out, args)
    verification = [] if args.no_verify else verify_models(shipped)
    settings = {
        "command": command.strip(), "env_id": env_id, "agents": args.agents, "variants": args.variants,
        "learned_variants": args.learned_variants,
        "budget": args.budget, "budget_unit": "agent steps", "seeds": args.seeds, "episodes": args.episodes,
        "eval_seed": args.eval_seed, "curve_points": args.curve_points, "curve_episodes": args.curve_episodes,
        "curve_seed": 2000, "reference": args.reference, "success_tol": args.success_tol,
        "estimator_tuning": args.estimator_tuning, "task": task_settings(env_id).as_dict(),
        "hyperparams": {a: hyperparams_for(a, env_id, args.hyperparams) for a in args.agents if a in LEARNED},
        "quick": bool(args.quick), "wall_time_s": wall,
        "train_compute_s": float(sum(float(r.get("train_time") or 0) for r in res if not r.get("cached"))),
        # what the table's models cost to train, cached ones included (their sidecars keep their training time)
        "models_train_compute_s": float(sum(float(r.get("train_time") or 0) for r in res)),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                    "python": platform.python_version()},
        "n_jobs": args.n_jobs, "backend": args.backend, "code": _code_state(),
    }
    goal_rows = goals(env_id, rows)
    payload = {"rows": rows, "settings": settings, "goals": goal_rows, "verification": verification,
               "curves": {f"{r['agent']}/{r['variant']}/seed{r['seed']}": r.get("curve", []) for r in res
                          if r["agent"] in LEARNED}}
    _atomic_write(out / "results.json", json.dumps(payload, indent=2, default=repr))
    _atomic_write(out / "results.md", _markdown(env_id, rows, settings, verification, goal_rows))
    if not args.no_plot:
        _plot(env_id, res, rows, out / "curves.png")


if __name__ == "__main__":
    sys.exit(main())
