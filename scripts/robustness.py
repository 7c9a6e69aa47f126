"""Robustness study: which estimator degrades least when the paper's assumptions fail.

For both paper systems and every estimator (SDRE-KF, EKF, PF, UKF), SDRE control acts on the
estimate, as in the paper, while one assumption at a time is broken:

=============  ==========================================================================  ====================
fault          what changes                                                                levels
=============  ==========================================================================  ====================
``param``      the nominal model given to the filter *and* the controller: pendulum m and  -40 % ... +40 %
               l both scaled by (1 + e) (so ``1/(m l^2)`` by ``(1 + e)^-3``), Van der Pol
               mu by (1 + e); the truth keeps the paper's values
``noise``      the truth's process and measurement noise standard deviations x s; the      x1, x3, x10
               filters still assume the paper's covariances
``dropout``    each measurement is missing with probability p (the filters only predict)    0, 10, 30, 50 %
``delay``      every measurement arrives k steps late (the filters treat it as current)     0, 1, 3, 5 steps
``outliers``   with probability r a measurement's noise standard deviation is x10           0, 1, 5 %
=============  ==========================================================================  ====================

Every cell (system x fault x level x filter) is one batch of ``--runs`` closed-loop runs of
``--duration`` s on the native vector env (``rng="per-env"``: run ``i`` is the single env seeded
``--seed + i``). All cells use the same seeds, and the faults draw from their own stream, so every
filter and every level meets the same noise realisations (common random numbers): differences
between filters are reported paired, run by run, against the SDRE-KF. The filters use the paper's
tuning (:func:`sdre_gym.estimators.paper_tuning`); the PF is the library's default (regularised)
filter with 500 particles.

Per cell: the estimation MSE per state (time average over the run, the prior estimate excluded),
the cost J (the paper's quadratic cost over the run), the success rate (the run did not leave
the safe region and ends with ``||x_T - x*|| <= 0.2``), and the lost runs (left the safe region,
or an RMS estimation error over the last second above ``LOST_TOL``), each with its standard
error over runs.

Outputs in ``--out`` (default ``results/robustness``), written into a temporary folder beside it
and moved into place only when complete: ``results.json``::

    results[system][fault][level][filter] -> {"mse": [per state], "mse_se": [...], "J": ..., "J_se": ...,
                                             "success": fraction, "lost": count,
                                             "dJ_vs_sdre_kf": ..., "dJ_vs_sdre_kf_se": ...,
                                             "dmse_vs_sdre_kf": [per state], "dmse_vs_sdre_kf_se": [...],
                                             "diagnostics": {the estimator's counters, summed over runs}}
    results["settings"] -> every setting used; results["wall_time_s"] -> the study's run time

with ``system`` ``"pendulum"``/``"vanderpol"``, ``fault`` one of the table's, ``level`` the
level as printed (``"-40%"``, ``"x3"``, ``"10%"``, ``"3"``, ``"5%"``); ``results.csv`` (one row
per cell), ``report.md`` (the tables, and which filter degrades least per fault), and one figure
per fault, ``<fault>.png`` (``--format``): J and the MSE of each state against the level, a line
per filter, with +- SE bands.

Usage::

    python scripts/robustness.py            # the full study (30 runs per cell)
    python scripts/robustness.py --quick    # 10 runs, three levels per fault
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import re
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import sdre_gym  # noqa: F401 - registers the envs
from agents.evaluation import evaluate, json_safe
from agents.sdre import SDREAgent
from sdre_gym.estimators import paper_tuning
from sdre_gym.scripting import int_at_least, out_problem, staged

__all__ = ["FAULTS", "FILTERS", "SYSTEMS", "LOST_TOL", "SUCCESS_TOL", "build_parser", "fault_kwargs",
           "levels_for", "run_cell", "run_study", "main"]

SYSTEMS = {"pendulum": "SDREPendulum-v0", "vanderpol": "SDREVanDerPol-v0"}
FILTERS = ("sdre-kf", "ekf", "pf", "ukf")
REFERENCE = "sdre-kf"
#: the levels of each fault, in the order they are swept
FAULTS: dict[str, tuple[float, ...]] = {
    "param": (-0.4, -0.2, -0.1, 0.0, 0.1, 0.2, 0.4),
    "noise": (1.0, 3.0, 10.0),
    "dropout": (0.0, 0.1, 0.3, 0.5),
    "delay": (0, 1, 3, 5),
    "outliers": (0.0, 0.01, 0.05),
}
OUTLIER_SCALE = 10.0
#: success: the run stayed in the safe region and ends within this Euclidean distance of the target
SUCCESS_TOL = 0.2
#: a run has lost track when its RMS estimation error (Euclidean, state units) over the last second exceeds this
LOST_TOL = 0.5
#: the names of the files a run writes (``--out`` may hold only these: a run replaces the folder whole)
OUTPUT_NAME = re.compile(r"(results\.json|results\.csv|report\.md|(" + "|".join(FAULTS) + r")\.(png|pdf|svg))")
#: the paper systems' nominal parameters swept by ``param``
PARAMS = {"pendulum": {"m": 0.5, "l": 1.5}, "vanderpol": {"mu": 0.7}}


def level_name(fault: str, level: float) -> str:
    """The level as printed: ``"-40%"``, ``"x3"``, ``"10%"``, ``"3"``, ``"5%"``."""
    if fault == "param":
        return f"{level * 100:+.0f}%" if level else "0%"
    if fault == "noise":
        return f"x{level:g}"
    if fault == "delay":
        return str(int(level))
    return f"{level * 100:g}%"


def levels_for(fault: str, quick: bool) -> tuple[float, ...]:
    """The levels swept: all, or with ``quick`` the first, the middle and the last."""
    levels = FAULTS[fault]
    if not quick or len(levels) <= 3:
        return levels
    return levels[0], levels[len(levels) // 2], levels[-1]


def fault_kwargs(system: str, fault: str, level: float) -> dict[str, Any]:
    """The env keywords of one level of one fault."""
    if fault == "param":
        return {"nominal": {k: v * (1.0 + level) for k, v in PARAMS[system].items()}} if level else {}
    if fault == "noise":
        return {"process_noise_scale": level, "meas_noise_scale": level}
    if fault == "dropout":
        return {"dropout": level}
    if fault == "delay":
        return {"delay": int(level)}
    if fault == "outliers":
        return {"outliers": (level, OUTLIER_SCALE)} if level else {}
    raise ValueError(f"unknown fault {fault!r}")


def run_cell(system: str, fault: str, level: float, filt: str, *, runs: int, seed: int, steps: int,
             n_particles: int) -> dict[str, Any]:
    """``runs`` closed-loop runs of one cell as one batch; per-run metrics.

    :returns: ``{"mse": (runs, n), "J": (runs,), "success": (runs,) bool, "lost": (runs,) bool,
        "diagnostics": {counter: total}}``.
    """
    kwargs = paper_tuning(system, filt, n_particles=n_particles)
    env = gym.make_vec(SYSTEMS[system], num_envs=runs, rng="per-env", max_episode_steps=steps, estimator=filt,
                       estimator_kwargs=kwargs, **fault_kwargs(system, fault, level))
    agent = SDREAgent.for_env(env)
    metrics = evaluate(agent, env, n_episodes=runs, seed=seed, record=True)
    dt = env.unwrapped.dt
    last = max(1, round(1.0 / dt))
    out = {"mse": [], "J": [], "success": [], "lost": []}
    for m in metrics:
        tr = m.trajectory
        err = tr["x"][1:] - tr["obs"][1:]  # after each update; the prior at t = 0 is the same for every cell
        tail = err[-last:]
        rms = float(np.sqrt(np.mean(np.sum(tail**2, axis=1)))) if np.all(np.isfinite(tail)) else math.inf
        out["mse"].append(np.mean(err**2, axis=0))
        out["J"].append(m.cost)
        out["success"].append(not m.terminated and m.final_error <= SUCCESS_TOL)
        out["lost"].append(m.terminated or not rms <= LOST_TOL)
    diag = {k: v for k, v in env.estimator.totals().items() if k != "steps"}
    env.close()
    return {"mse": np.array(out["mse"]), "J": np.array(out["J"], dtype=float), "success": np.array(out["success"]),
            "lost": np.array(out["lost"]), "diagnostics": diag}


def _se(x: np.ndarray) -> Any:
    x = np.asarray(x, dtype=float)
    return np.std(x, axis=0, ddof=1) / math.sqrt(x.shape[0]) if x.shape[0] > 1 else np.zeros(x.shape[1:])


def summarize_cell(cell: dict[str, Any], ref: dict[str, Any]) -> dict[str, Any]:
    """The reported entry of one cell; paired differences against the reference cell ``ref``
    (the SDRE-KF on the same seeds)."""
    dJ = cell["J"] - ref["J"]
    dmse = cell["mse"] - ref["mse"]
    return {"mse": cell["mse"].mean(axis=0).tolist(), "mse_se": np.atleast_1d(_se(cell["mse"])).tolist(),
            "J": float(cell["J"].mean()), "J_se": float(_se(cell["J"])),
            "success": float(cell["success"].mean()), "lost": int(cell["lost"].sum()),
            "dJ_vs_sdre_kf": float(dJ.mean()), "dJ_vs_sdre_kf_se": float(_se(dJ)),
            "dmse_vs_sdre_kf": dmse.mean(axis=0).tolist(), "dmse_vs_sdre_kf_se": np.atleast_1d(_se(dmse)).tolist(),
            "diagnostics": cell["diagnostics"]}


def run_study(args: argparse.Namespace, log: Any = None) -> dict[str, Any]:
    """Every cell of the study; the ``results.json`` dict (module docstring)."""
    t0 = time.perf_counter()
    steps = round(args.duration / 0.01)
    results: dict[str, Any] = {}
    total = len(args.systems) * sum(len(levels_for(f, args.quick)) for f in args.faults) * len(args.filters)
    done = 0
    cache: dict[str, dict[str, Any]] = {}  # the fault-free level of every fault is one and the same cell
    for system in args.systems:
        results[system] = {}
        for fault in args.faults:
            results[system][fault] = {}
            for level in levels_for(fault, args.quick):
                name = level_name(fault, level)
                cells = {}
                for filt in dict.fromkeys((REFERENCE, *args.filters)):
                    key = json.dumps([system, filt, json_safe(fault_kwargs(system, fault, level))])
                    if key not in cache:
                        cache[key] = run_cell(system, fault, level, filt, runs=args.runs, seed=args.seed,
                                              steps=steps, n_particles=args.particles)
                    cells[filt] = cache[key]
                    if filt in args.filters:
                        done += 1
                        if log is not None:
                            log(f"[{done}/{total}] {system} {fault} {name} {filt}: J {cells[filt]['J'].mean():.3g}")
                results[system][fault][name] = {f: summarize_cell(cells[f], cells[REFERENCE]) for f in args.filters}
    results["settings"] = {
        "systems": {s: SYSTEMS[s] for s in args.systems}, "filters": list(args.filters), "faults": {
            f: [level_name(f, v) for v in levels_for(f, args.quick)] for f in args.faults},
        "runs": args.runs, "seed": args.seed, "seeds": f"{args.seed}..{args.seed + args.runs - 1}",
        "duration_s": args.duration, "particles": args.particles, "outlier_scale": OUTLIER_SCALE,
        "success_tol": SUCCESS_TOL, "lost_tol": LOST_TOL, "quick": args.quick, "reference": REFERENCE,
        "param_sweep": {s: PARAMS[s] for s in args.systems},
        "filter_tuning": "sdre_gym.estimators.paper_tuning (process_cov 0.1 I, meas_cov 0.1)",
        "python": platform.python_version(), "sdre_gym": sdre_gym.__version__,
        "command": " ".join(["robustness.py", *sys.argv[1:]]),
    }
    results["wall_time_s"] = time.perf_counter() - t0
    return results


# ------------------------------------------------------------------------------ outputs
def write_csv(results: dict[str, Any], path: Path) -> None:
    """One row per cell."""
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["system", "fault", "level", "filter", "J", "J_se", "success", "lost", "dJ_vs_sdre_kf",
                    "dJ_vs_sdre_kf_se", "mse_x1", "mse_x1_se", "mse_x2", "mse_x2_se"])
        for system, faults in _systems(results):
            for fault, levels in faults.items():
                for level, cells in levels.items():
                    for filt, c in cells.items():
                        w.writerow([system, fault, level, filt, c["J"], c["J_se"], c["success"], c["lost"],
                                    c["dJ_vs_sdre_kf"], c["dJ_vs_sdre_kf_se"], c["mse"][0], c["mse_se"][0],
                                    c["mse"][1], c["mse_se"][1]])


def _systems(results: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    return [(k, v) for k, v in results.items() if k in SYSTEMS]


def least_degraded(fault: str, levels: dict[str, dict[str, Any]]) -> tuple[str, dict[str, float]]:
    """The filter whose mean cost rises least from the fault-free level to its worst level, and
    each filter's rise ``max_level J - J_fault_free``."""
    clean = level_name(fault, 1.0 if fault == "noise" else 0.0)
    base = levels.get(clean, next(iter(levels.values())))
    rise = {f: max(cells[f]["J"] for cells in levels.values()) - base[f]["J"] for f in base}
    return min(rise, key=rise.__getitem__), rise


def write_report(results: dict[str, Any], path: Path) -> None:
    """The tables of every system and fault, and the least-degraded filter per fault."""
    s = results["settings"]
    lines = ["# Robustness study", "",
             f"{s['runs']} closed-loop runs per cell (seeds {s['seeds']}, common to every cell), {s['duration_s']} s "
             f"each; SDRE control on each filter's estimate. J: the paper's quadratic cost; success: final "
             f"||x - x*|| <= {s['success_tol']} without leaving the safe region; lost: left the safe region or RMS "
             f"estimation error over the last second > {s['lost_tol']}. dJ: paired difference against the SDRE-KF "
             f"on the same seeds. +- values are standard errors over runs. Wall time {results['wall_time_s']:.0f} s.",
             ""]
    for system, faults in _systems(results):
        lines += [f"## {system}", ""]
        for fault, levels in faults.items():
            best, rise = least_degraded(fault, levels)
            lines += [f"### {fault}", "",
                      f"Least degraded (smallest rise of J from the fault-free level to the worst level): **{best}** "
                      f"({', '.join(f'{f} {r:+.3g}' for f, r in rise.items())}).", "",
                      "| level | filter | J | dJ vs SDRE-KF | success | lost | MSE x1 | MSE x2 |",
                      "|---|---|---|---|---|---|---|---|"]
            for level, cells in levels.items():
                for filt, c in cells.items():
                    lines.append(f"| {level} | {filt} | {c['J']:.4g} +- {c['J_se']:.2g} | "
                                 f"{c['dJ_vs_sdre_kf']:+.3g} +- {c['dJ_vs_sdre_kf_se']:.2g} | {c['success']:.0%} | "
                                 f"{c['lost']} | {c['mse'][0]:.3g} +- {c['mse_se'][0]:.1g} | "
                                 f"{c['mse'][1]:.3g} +- {c['mse_se'][1]:.1g} |")
            lines.append("")
    lines += ["## Settings", "", "```json", json.dumps(json_safe(s), indent=2), "```", ""]
    path.write_text("\n".join(lines))


def write_figures(results: dict[str, Any], folder: Path, fmt: str) -> list[str]:
    """One figure per fault: J and the MSE of each state against the level, a line per filter, +- SE bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    units = {"pendulum": ("rad$^2$", "(rad/s)$^2$"), "vanderpol": ("", "")}
    state = {"pendulum": (r"$\theta$", r"$\dot\theta$"), "vanderpol": (r"$x_1$", r"$x_2$")}
    styles = {"sdre-kf": ("C0", "-", "o"), "ekf": ("C1", "--", "s"), "pf": ("C2", "-.", "^"), "ukf": ("C3", ":", "D")}
    xlabel = {"param": "error of the nominal m and l (pendulum), mu (Van der Pol)",
              "noise": "truth noise / assumed noise (standard deviation)",
              "dropout": "measurement dropout probability", "delay": "measurement delay (steps of 0.01 s)",
              "outliers": f"outlier rate (noise x{OUTLIER_SCALE:g})"}
    systems = _systems(results)
    written = []
    for fault in results["settings"]["faults"]:
        fig, axes = plt.subplots(len(systems), 3, figsize=(13, 3.6 * len(systems)), squeeze=False)
        for r, (system, faults) in enumerate(systems):
            levels = faults[fault]
            names = list(levels)
            x = np.arange(len(names))
            for filt in results["settings"]["filters"]:
                color, ls, mk = styles.get(filt, ("k", "-", "x"))
                for c, (key, j) in enumerate((("J", None), ("mse", 0), ("mse", 1))):
                    ax = axes[r, c]
                    y = np.array([levels[n][filt][key] if j is None else levels[n][filt][key][j] for n in names])
                    se = np.array([levels[n][filt][key + "_se"] if j is None else levels[n][filt][key + "_se"][j]
                                   for n in names])
                    ax.plot(x, y, color=color, ls=ls, marker=mk, ms=4, label=filt)
                    ax.fill_between(x, y - se, y + se, color=color, alpha=0.15)
            for c, title in enumerate(("cost J", f"MSE of {state[system][0]}", f"MSE of {state[system][1]}")):
                ax = axes[r, c]
                ax.set_xticks(x, names)
                ax.set_yscale("log")
                ax.set_xlabel(xlabel[fault])
                unit = "" if c == 0 else units[system][c - 1]
                ax.set_ylabel(f"{title}" + (f" [{unit}]" if unit else ""))
                ax.set_title(f"{system}: {title}")
                ax.grid(alpha=0.3)
            axes[r, 0].legend(fontsize=8)
        s = results["settings"]
        fig.suptitle(f"Robustness to {fault}: mean +- SE over {s['runs']} runs (seeds {s['seeds']}), "
                     "SDRE control on each estimate", fontsize=11)
        fig.tight_layout()
        name = f"{fault}.{fmt}"
        fig.savefig(folder / name, dpi=110)
        plt.close(fig)
        written.append(name)
    return written


def write_outputs(results: dict[str, Any], out: Path, fmt: str, figures: bool = True) -> None:
    """Write every output into a temporary folder beside ``out``, then move it into place whole."""
    with staged(out) as tmp:
        (tmp / "results.json").write_text(json.dumps(json_safe(results), indent=1))
        write_csv(results, tmp / "results.csv")
        write_report(results, tmp / "report.md")
        if figures:
            write_figures(results, tmp, fmt)


# ------------------------------------------------------------------------------ command line
def _duration(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not (math.isfinite(v) and 0.05 <= v <= 3600):
        raise argparse.ArgumentTypeError(f"must be finite, in [0.05, 3600] s, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    """The command line (every default stated once, in ``--help``)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("results/robustness"), help="output folder")
    p.add_argument("--quick", action="store_true", help="10 runs per cell, three levels per fault")
    p.add_argument("--runs", type=int_at_least(2), default=None,
                   help="closed-loop runs per cell (default: 30, or 10 with --quick)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="run i uses env seed SEED + i")
    p.add_argument("--duration", type=_duration, default=10.0, help="seconds per run (dt = 0.01 s)")
    p.add_argument("--particles", type=int_at_least(2), default=500, help="PF particles")
    p.add_argument("--systems", nargs="+", choices=list(SYSTEMS), default=list(SYSTEMS), help="systems")
    p.add_argument("--filters", nargs="+", choices=list(FILTERS), default=list(FILTERS), help="filters")
    p.add_argument("--faults", nargs="+", choices=list(FAULTS), default=list(FAULTS), help="faults")
    p.add_argument("--format", choices=("png", "pdf", "svg"), default="png", help="figure format")
    p.add_argument("--no-figures", action="store_true", help="skip the figures (no matplotlib needed)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the study from the command line; returns the exit status."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.runs is None:
        args.runs = 10 if args.quick else 30
    problem = out_problem(args.out, OUTPUT_NAME)
    if problem:
        p.error(problem)
    if not args.no_figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            p.error("the figures need matplotlib (pip install -e '.[plots]'), or pass --no-figures")
    log = None if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
    results = run_study(args, log)
    write_outputs(results, args.out, args.format, figures=not args.no_figures)
    if not args.quiet:
        print(f"wrote {args.out} ({results['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
