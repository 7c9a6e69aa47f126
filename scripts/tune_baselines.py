"""Tune SAC, TD3 and PPO on the ``oracle`` variant of each system with Optuna (TPE + median pruning).

Each trial trains one agent with the task settings of :mod:`agents.baselines.tasks` (action bound,
action repeat, discount from the physical horizon, reward scale, randomised training starts) and a
point of the search space (:func:`sample_params`), for ``--trial-budget`` agent steps, and is scored
by the mean cost ``J`` (lower is better) of ``--eval-episodes`` deterministic episodes from the env's
default start, seeded ``--eval-seed + i``. The tuning seeds (default from 500) are not the seeds the
comparison evaluates on (``scripts/compare_agents.py``: from 1000). The model is also evaluated at
``--n-evaluations`` intermediate points; Optuna's ``MedianPruner`` stops a trial whose intermediate
``J`` is worse than the median of the earlier trials at the same point.

**Budgets.** A trial trains ``--trial-budget`` agent steps (default 6 000, i.e. 30 000 env steps at
action repeat 5), 0.75 of the comparison's final budget of 8 000 agent steps: the trial ranks
settings by how fast they learn, the final run trains 1.33 times longer with the best ones.

**Storage and resumption.** Every study lives in one SQLite file (``--storage``, default
``docs/results/tuning/optuna.db``), one study per algorithm x env (``<algo>-<env>-oracle``); a stopped
run resumes from it (``--n-trials`` counts the finished trials already there). Each finished trial is
appended to ``--log`` (JSON lines, with its wall time); ``tuning.md`` beside it summarises every
study (trials, best value and parameters, total compute); the best parameters of each study are
written, merged with the task settings, as rl-baselines3-zoo YAML into ``--hyperparams-dir``
(default ``agents/baselines/hyperparams``), the defaults of ``scripts/compare_agents.py``.

Usage::

    python scripts/tune_baselines.py --envs SDREPendulum-v0 --algos td3 sac ppo --n-trials 30
    python scripts/tune_baselines.py --summary-only      # rewrite tuning.md and the YAML from the study
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if not __package__ and str(ROOT) not in sys.path:  # run as a file from a checkout
    sys.path.insert(0, str(ROOT))

from agents.baselines.hyperparams import HYPERPARAMS_DIR, fit_to_budget, zoo_file  # noqa: E402
from agents.baselines.tasks import TASKS, task_settings  # noqa: E402

__all__ = ["ALGOS", "build_parser", "main", "sample_params", "study_name", "write_zoo_yaml"]

#: the algorithms tuned
ALGOS: tuple[str, ...] = ("sac", "td3", "ppo")
VARIANT = "oracle"
_NETS = {"small": [64, 64], "medium": [256, 256], "big": [400, 300]}


def study_name(algo: str, env_id: str) -> str:
    """The Optuna study of ``algo`` on ``env_id``'s oracle variant."""
    return f"{algo}-{env_id}-{VARIANT}"


def sample_params(trial: Any, algo: str) -> dict[str, Any]:
    """A point of ``algo``'s search space (the trial's suggestions) as hyperparameter overrides.

    SAC and TD3: ``learning_rate`` log-uniform in [1e-4, 3e-3], ``batch_size`` in {64, 128, 256},
    ``tau`` (target update) in {0.005, 0.01, 0.02}, ``train_freq`` = ``gradient_steps`` in {1, 4, 16},
    ``learning_starts`` in {500, 1000, 2000}, ``net_arch`` small (64, 64) / medium (256, 256) / big
    (400, 300); TD3 also ``noise_std`` (Gaussian action noise) uniform in [0.05, 0.5]; SAC
    ``ent_coef`` in {auto, auto_0.1, 0.01, 0.001} (``auto_0.1``: learned, starting at 0.1).
    PPO: ``learning_rate`` log-uniform in [1e-4, 3e-3], ``n_steps`` in {128, 256, 512} per env (4
    envs), ``batch_size`` in {64, 128, 256}, ``n_epochs`` in {5, 10, 20}, ``gae_lambda`` in {0.9,
    0.95, 0.98}, ``clip_range`` in {0.1, 0.2, 0.3}, ``ent_coef`` log-uniform in [1e-8, 1e-2],
    ``use_sde`` in {true, false}, ``log_std_init`` uniform in [-3, 0], ``net_arch`` small / medium.
    The discount is not searched: it is the task's, from its physical horizon.
    """
    lr = trial.suggest_float("learning_rate", 1e-4, 3e-3, log=True)
    if algo in ("sac", "td3"):
        freq = trial.suggest_categorical("train_freq", [1, 4, 16])
        net = trial.suggest_categorical("net_arch", ["small", "medium", "big"])
        hp: dict[str, Any] = {
            "learning_rate": lr,
            "batch_size": trial.suggest_categorical("batch_size", [64, 128, 256]),
            "tau": trial.suggest_categorical("tau", [0.005, 0.01, 0.02]),
            "train_freq": freq,
            "gradient_steps": freq,
            "learning_starts": trial.suggest_categorical("learning_starts", [500, 1000, 2000]),
            "policy_kwargs": {"net_arch": _NETS[net]},
            "buffer_size": 200_000,
        }
        if algo == "td3":
            hp.update(noise_type="normal", noise_std=trial.suggest_float("noise_std", 0.05, 0.5))
        else:
            hp["ent_coef"] = trial.suggest_categorical("ent_coef", ["auto", "auto_0.1", 0.01, 0.001])
        return hp
    if algo == "ppo":
        net = trial.suggest_categorical("net_arch", ["small", "medium"])
        return {
            "learning_rate": lr,
            "n_envs": 4,
            "n_steps": trial.suggest_categorical("n_steps", [128, 256, 512]),
            "batch_size": trial.suggest_categorical("batch_size", [64, 128, 256]),
            "n_epochs": trial.suggest_categorical("n_epochs", [5, 10, 20]),
            "gae_lambda": trial.suggest_categorical("gae_lambda", [0.9, 0.95, 0.98]),
            "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
            "ent_coef": trial.suggest_float("ent_coef", 1e-8, 1e-2, log=True),
            "use_sde": trial.suggest_categorical("use_sde", [True, False]),
            "sde_sample_freq": 4,
            "policy_kwargs": {"net_arch": _NETS[net],
                              "log_std_init": trial.suggest_float("log_std_init", -3.0, 0.0)},
        }
    raise ValueError(f"no search space for {algo!r}; expected one of {list(ALGOS)}")


def _base_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """The starting point a trial's suggestions override: the zoo's ``Pendulum-v1`` settings with the
    task's discount (not the shipped YAML, which the tuning itself writes)."""
    from agents.baselines.hyperparams import default_hyperparams

    hp = default_hyperparams(algo)
    hp["gamma"] = task_settings(env_id).gamma
    return hp


def _objective(algo: str, env_id: str, args: argparse.Namespace, log: Path) -> Any:
    import optuna

    from agents.baselines.training import EvalCurveCallback, train_agent
    from agents.variants import make_variant_env

    ts = task_settings(env_id)

    def objective(trial: Any) -> float:
        hp = {**_base_hyperparams(algo, env_id), **sample_params(trial, algo)}
        every = max(1, args.trial_budget // args.n_evaluations)
        pruned = {"flag": False}

        def report(point: dict[str, Any]) -> bool:
            step = len(curve.curve)
            value = point["J"]
            trial.report(value if math.isfinite(value) else 1e9, step)
            if step < args.n_evaluations and trial.should_prune():
                pruned["flag"] = True
                return False
            return True

        curve = EvalCurveCallback(
            lambda: make_variant_env(env_id, VARIANT, **ts.eval_kwargs()), every, args.eval_episodes,
            args.eval_seed, action_repeat=ts.action_repeat, on_eval=report)
        train = ts.train_kwargs()
        env_kwargs = {"initial_state_cov": train.pop("initial_state_cov")}
        t0 = time.perf_counter()
        state, value = "complete", math.nan
        try:
            result = train_agent(algo, env_id, VARIANT, args.trial_budget, seed=args.seed + trial.number,
                                 hyperparams=hp, env_kwargs=env_kwargs, variant_kwargs=train,
                                 progress_bar=False, callback=curve.sb3())
            if not pruned["flag"] and (not curve.curve or curve.curve[-1]["steps"] < result.total_timesteps):
                curve.evaluate(result.model, result.total_timesteps)
                report(curve.curve[-1])
            value = curve.curve[-1]["J"]
            if pruned["flag"]:
                state = "pruned"
        except (ValueError, RuntimeError, FloatingPointError) as exc:  # a diverged trial is a failed point
            state, value = f"failed: {type(exc).__name__}: {exc}", math.nan
        wall = time.perf_counter() - t0
        entry = {"study": study_name(algo, env_id), "trial": trial.number, "state": state, "J": value,
                 "params": trial.params, "curve": curve.curve, "wall_s": wall, "trial_budget": args.trial_budget,
                 "seed": args.seed + trial.number, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        with log.open("a") as f:
            f.write(json.dumps(entry) + "\n")
        trial.set_user_attr("wall_s", wall)
        trial.set_user_attr("curve", curve.curve)
        if state == "pruned":
            raise optuna.TrialPruned()
        if state != "complete" or not math.isfinite(value):
            raise optuna.TrialPruned() if state == "complete" else RuntimeError(state)
        return value

    return objective


def _best_overrides(algo: str, params: dict[str, Any]) -> dict[str, Any]:
    """The hyperparameter overrides of a trial's parameters (replays :func:`sample_params`)."""
    import optuna

    return sample_params(optuna.trial.FixedTrial(params), algo)


def zoo_entry(algo: str, env_id: str, overrides: dict[str, Any], final_budget: int) -> dict[str, Any]:
    """An rl-baselines3-zoo entry: the algorithm's settings plus the env of the oracle variant.

    ``env_kwargs`` set the action bound and the randomised start; ``env_wrapper`` lists, in
    :func:`agents.variants.make_variant_env`'s order, the true-state observation, the action repeat,
    the reward scale and the rescaling of the action box to [-1, 1].
    """
    from agents.variants import MAX_ACTION_KEYWORDS

    ts = task_settings(env_id)
    hp = {**_base_hyperparams(algo, env_id), **overrides}
    hp = fit_to_budget(algo, hp, final_budget)
    hp["n_timesteps"] = int(final_budget)
    hp.setdefault("n_envs", 1)
    if isinstance(hp.get("train_freq"), tuple):
        hp["train_freq"] = list(hp["train_freq"])
    entry = {k: hp[k] for k in sorted(hp)}
    entry["env_kwargs"] = {MAX_ACTION_KEYWORDS[env_id]: ts.max_action, "initial_state_cov": ts.train_initial_state_cov}
    entry["env_wrapper"] = [
        "agents.variants.OracleObservation",
        {"agents.variants.ActionRepeat": {"k": ts.action_repeat}},
        {"agents.variants.ScaleReward": {"scale": ts.reward_scale}},
        {"gymnasium.wrappers.RescaleAction": {"min_action": -1.0, "max_action": 1.0}},
    ]
    return entry


def write_zoo_yaml(path: Path, env_id: str, entry: dict[str, Any], provenance: str) -> None:
    """Merge ``entry`` as ``env_id`` into the zoo YAML file ``path`` (atomically; other entries kept).

    The file's header has one comment line ``# <env_id>: <provenance>`` per entry.
    """
    import yaml

    data: dict[str, Any] = {}
    notes: dict[str, str] = {}
    if path.exists():
        text = path.read_text()
        loaded = yaml.safe_load(text)
        data = loaded if isinstance(loaded, dict) else {}
        for line in text.splitlines():
            if line.startswith("# ") and ": " in line:
                key, note = line[2:].split(": ", 1)
                if key in data:
                    notes[key] = note
    data[env_id] = entry
    notes[env_id] = provenance
    header = ("# rl-baselines3-zoo hyperparameters, written by scripts/tune_baselines.py (n_timesteps: the\n"
              "# comparison's final budget; env_kwargs/env_wrapper: the oracle variant with the task settings)\n")
    header += "".join(f"# {key}: {notes[key]}\n" for key in data if key in notes)
    _atomic_write(path, header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def summarize(storage: str, studies: list[tuple[str, str]], args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """Write ``tuning.md`` (and return its facts) from the studies in ``storage``; ship the best as YAML."""
    import optuna

    rows, total = [], 0.0
    for algo, env_id in studies:
        try:
            study = optuna.load_study(study_name=study_name(algo, env_id), storage=storage)
        except KeyError:
            continue
        trials = study.get_trials(deepcopy=False)
        wall = sum(float(t.user_attrs.get("wall_s", 0.0)) for t in trials)
        total += wall
        states = {s.name.lower(): sum(t.state == s for t in trials) for s in optuna.trial.TrialState}
        done = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
        best = min(done, key=lambda t: t.value) if done else None
        row = {"algo": algo, "env_id": env_id, "study": study_name(algo, env_id), "trials": len(trials),
               "states": {k: v for k, v in states.items() if v}, "wall_s": wall,
               "best_J": None if best is None else best.value, "best_trial": None if best is None else best.number,
               "best_params": None if best is None else best.params}
        rows.append(row)
        if best is not None and not args.no_yaml:
            note = (f"tuned, best of {len(done)} finished trials of study {row['study']} (trial {best.number}, "
                    f"J = {best.value:.4f} after {args.trial_budget} agent steps)")
            write_zoo_yaml(zoo_file(algo, args.hyperparams_dir), env_id,
                           zoo_entry(algo, env_id, _best_overrides(algo, best.params), args.final_budget), note)
    lines = ["# Tuning of the learned baselines", "",
             "Generated by `python scripts/tune_baselines.py`; do not edit by hand.", "",
             f"Search: Optuna TPE sampler (seeded {args.seed} + the number of trials already in the study, per "
             "run) with MedianPruner; each trial trains "
             f"{args.trial_budget} agent steps ({args.trial_budget / args.final_budget:.2f} of the final budget "
             f"of {args.final_budget}) on the `oracle` variant and is scored by the mean cost J of "
             f"{args.eval_episodes} episodes (seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}; "
             f"the comparison evaluates on seeds from 1000), with {args.n_evaluations} intermediate evaluations "
             "for the pruner. Storage: the SQLite file beside this page (resumable).", "",
             f"Total compute of all trials: {total:.0f} s ({total / 3600:.2f} h) of wall time on "
             f"{platform.processor() or platform.machine()}, one torch thread per trial.", "",
             "| study | trials | states | best J | best trial | wall time (s) | best parameters |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        best = "—" if r["best_J"] is None else f"{r['best_J']:.4f}"
        lines.append(f"| {r['study']} | {r['trials']} | {r['states']} | {best} | {r['best_trial']} | "
                     f"{r['wall_s']:.0f} | `{json.dumps(r['best_params'])}` |")
    _atomic_write(out, "\n".join(lines) + "\n")
    return {"studies": rows, "total_wall_s": total}


def build_parser() -> argparse.ArgumentParser:
    """The command line (``--help`` states each default once)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--envs", nargs="+", default=list(TASKS), choices=sorted(TASKS), help="systems")
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS), help="algorithms")
    p.add_argument("--n-trials", type=int, default=30, help="finished trials per study (resumes count)")
    p.add_argument("--trial-budget", type=int, default=6000, help="agent steps per trial")
    p.add_argument("--final-budget", type=int, default=8_000, help="the comparison's budget (YAML n_timesteps)")
    p.add_argument("--n-evaluations", type=int, default=3, help="evaluations per trial (pruner reports)")
    p.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    p.add_argument("--eval-seed", type=int, default=500, help="first tuning evaluation seed")
    p.add_argument("--seed", type=int, default=0, help="sampler seed; trial i trains with seed + i")
    p.add_argument("--storage", default="sqlite:///docs/results/tuning/optuna.db", help="Optuna storage URL")
    p.add_argument("--log", type=Path, default=Path("docs/results/tuning/trials.jsonl"), help="trial log")
    p.add_argument("--hyperparams-dir", type=Path, default=HYPERPARAMS_DIR, help="where the zoo YAML goes")
    p.add_argument("--no-yaml", action="store_true", help="do not write the YAML files")
    p.add_argument("--timeout", type=float, default=None, help="stop starting trials after this many s")
    p.add_argument("--summary-only", action="store_true", help="only rewrite tuning.md and the YAML")
    p.add_argument("--transfer", nargs=2, metavar=("FROM", "TO"), default=None,
                   help="write the best settings tuned on env FROM as the YAML entry of env TO (marked as "
                        "transferred, not tuned there) for every --algos, then exit")
    p.add_argument("--write-start", action="store_true",
                   help="write the untuned starting point (zoo Pendulum-v1 settings, task discount) as the YAML "
                        "entry of every --envs x --algos without a tuned one, then exit")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the tuning; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("n_trials", "trial_budget", "final_budget", "n_evaluations", "eval_episodes"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.eval_seed < 0 or args.seed < 0:
        parser.error("--eval-seed and --seed must be >= 0")
    if args.timeout is not None and not (args.timeout > 0):
        parser.error(f"--timeout must be > 0, got {args.timeout}")
    try:
        import optuna
    except ImportError:
        parser.error('tuning needs Optuna: pip install "optuna==5.1.0"')
    import torch

    torch.set_num_threads(1)
    if args.storage.startswith("sqlite:///"):
        Path(args.storage[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    args.log.parent.mkdir(parents=True, exist_ok=True)
    studies = [(a, e) for e in args.envs for a in args.algos]
    if args.transfer is not None:
        src, dst = args.transfer
        if src not in TASKS or dst not in TASKS:
            parser.error(f"--transfer needs two of {sorted(TASKS)}, got {src!r} {dst!r}")
        for algo in args.algos:
            study = optuna.load_study(study_name=study_name(algo, src), storage=args.storage)
            done = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
            if not done:
                continue
            best = min(done, key=lambda t: t.value)
            write_zoo_yaml(zoo_file(algo, args.hyperparams_dir), dst,
                           zoo_entry(algo, dst, _best_overrides(algo, best.params), args.final_budget),
                           f"transferred from the tuning on {src} (study {study_name(algo, src)}, trial "
                           f"{best.number}); not tuned on {dst}")
        return 0
    if args.write_start:
        for algo, env_id in studies:
            path = zoo_file(algo, args.hyperparams_dir)
            if path.exists() and f"# {env_id}: tuned" in path.read_text():
                continue
            write_zoo_yaml(path, env_id, zoo_entry(algo, env_id, {}, args.final_budget),
                           "untuned starting point (rl-baselines3-zoo's Pendulum-v1 settings, the task's discount)")
        return 0
    t_start = time.perf_counter()
    if not args.summary_only:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        storage = optuna.storages.get_storage(args.storage)
        for algo, env_id in studies:
            study = optuna.create_study(
                study_name=study_name(algo, env_id), storage=storage, load_if_exists=True, direction="minimize",
                pruner=optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=1))
            finished = sum(t.state.is_finished() for t in study.get_trials(deepcopy=False))
            # a trial still RUNNING was left by a run that was stopped mid-trial (one run tunes a study at a
            # time): it is failed, and not counted, so the trials owed are still run
            study_id = storage.get_study_id_from_name(study.study_name)
            for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
                trial_id = storage.get_trial_id_from_study_id_trial_number(study_id, t.number)
                storage.set_trial_state_values(trial_id, optuna.trial.TrialState.FAIL)
                print(f"{study.study_name}: trial {t.number} was left running by a stopped run; marked failed",
                      flush=True)
            # a resumed run seeds its sampler by the trials already there: a fresh sampler with the same
            # seed would repeat the first run's random start-up points
            study.sampler = optuna.samplers.TPESampler(seed=args.seed + len(study.trials), n_startup_trials=5)
            todo = args.n_trials - finished
            if todo <= 0:
                continue
            left = None if args.timeout is None else args.timeout - (time.perf_counter() - t_start)
            if left is not None and left <= 0:
                break
            print(f"{study.study_name}: {finished} finished, running {todo}", flush=True)
            study.optimize(_objective(algo, env_id, args, args.log), n_trials=todo, timeout=left,
                           catch=(RuntimeError,), gc_after_trial=True)
    facts = summarize(args.storage, studies, args, args.log.with_name("tuning.md"))
    for r in facts["studies"]:
        print(f"{r['study']}: {r['trials']} trials {r['states']}, best J {r['best_J']} (trial {r['best_trial']})")
    print(f"total compute {facts['total_wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
