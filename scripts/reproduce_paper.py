"""Reproduce the paper's experiments: SDRE control fed by SDRE-KF, EKF, PF (and UKF).

For each system (simple pendulum held upright, Van der Pol oscillator) and each
filter, ``--runs`` seeded closed-loop runs of ``--duration`` seconds: the SDRE
controller acts on the filter's estimate, only the first state is measured.
Run ``i`` of every filter uses env seed ``seed + i``: the env draws its process
and measurement noise in a fixed order independent of the actions, so every
filter sees the same noise realisation (common random numbers) and the filters
can be compared run by run.

Outputs (in ``--out``, default ``results/paper``): ``results.json`` (documented
below), ``results.csv`` (one row per system x filter x state), ``report.md``
(the tables beside the paper's, standard errors, paired comparisons, compute
time), and figures (``--format png|pdf|svg``; :func:`make_figures`): the paper's
Figures 1-6, each panel one closed-loop run (run 0, env seed ``--seed``) with its own
truth beside its own estimate, and per system a mean +- SE band of the estimation
error over the runs and a box plot of the per-run MSE per filter and state.

Every invalid option is refused before any work (exit status 2). The run is written
into a temporary folder beside ``--out`` and moved into its place only when complete,
so ``--out`` always holds one whole run: an interrupted run leaves the earlier one as it was.
``sdre-gym reproduce`` runs this file's :func:`main`.

``--backend batched`` (default) runs each filter's ``--runs`` runs as one batch:
a native vector env (``rng="per-env"``, copy ``i`` seeded ``seed + i``), the
estimator class run as one batch and the SDRE agent on the
whole batch, through ``agents.evaluate``. ``--backend sequential`` runs one single env per
run: the same estimator class and kernel, so the same numbers bit for bit.

``results.json``::

    results[system][metric][filter] -> [value per state]     system: "pendulum" | "vanderpol"
                                                             metric: "mse" | "mae"
                                                             filter: "sdre-kf" | "ekf" | "pf" | "ukf"
    results[system]["mse_se"|"mae_se"][filter] -> [standard error per state]
    results[system]["paired"][metric]["A vs B"] -> {"diff": [...], "se": [...], "frac_A_better": [...]}
    results[system]["time_per_step_us"][filter] -> mean wall time of one filter update, in microseconds
                                                   (--backend batched: one batch update / runs)
    results[system]["runs"][filter] -> {"mse": [[per state] per run], "mae": [...], "final_error": [...]}
    results["paper"][system][metric][filter] -> the paper's published values (Tables I-IV; no UKF)
    results["settings"] -> every setting used

Settings the paper leaves open, and the reading used here (docs/design.md, "Reading the
paper's numbers"): the paper's noise "0.1" is a standard deviation (Sigma_w = 0.01 I
on the derivative, per step; Sigma_v = 0.01); the filters get the paper's numbers as
their own covariances (Q = 0.1 I, R = 0.1; R_c = R dt in the continuous-time
SDRE-KF and EKF); the pendulum estimate starts at the true initial state, the Van der
Pol estimate at the target (0, 0), both with P0 = I; duration 10 s at dt = 0.01 s.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import itertools
import json
import math
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # 2x2 linear algebra: BLAS threads only cost time

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

if not __package__:  # run as a file (python scripts/reproduce_paper.py): import the checkout's packages
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import sdre_gym  # noqa: E402,F401  (registers the envs)
from agents import SDREAgent  # noqa: E402
from agents.evaluation import evaluate, json_safe  # noqa: E402
from sdre_gym.estimators import paper_tuning  # noqa: E402
from sdre_gym.scripting import out_problem, staged  # noqa: E402
from sdre_gym.wrappers import EstimatedObservation  # noqa: E402

SYSTEMS = {"pendulum": "SDREPendulum-v0", "vanderpol": "SDREVanDerPol-v0"}
FILTERS = ("sdre-kf", "ekf", "pf", "ukf")
STATE_LABELS = {"pendulum": ("theta", "theta_dot"), "vanderpol": ("x1", "x2")}
STATE_TEX = {"pendulum": (r"$\theta$", r"$\dot\theta$"), "vanderpol": (r"$x_1$", r"$x_2$")}

#: The paper's Tables I-IV (MSE, MAE per state; no UKF in the paper).
PAPER = {
    "pendulum": {
        "mse": {"sdre-kf": [0.00048, 0.00251], "ekf": [0.00051, 0.00257], "pf": [0.00067, 0.00324]},
        "mae": {"sdre-kf": [0.01760, 0.03943], "ekf": [0.01786, 0.03991], "pf": [0.01982, 0.04396]},
    },
    "vanderpol": {
        "mse": {"sdre-kf": [0.00334, 0.01379], "ekf": [0.00231, 0.01160], "pf": [0.00151, 0.01189]},
        "mae": {"sdre-kf": [0.03255, 0.04001], "ekf": [0.03005, 0.03715], "pf": [0.02821, 0.03770]},
    },
}


class _Progress:
    """A small progress bar on stderr (tqdm when available)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.done, self.enabled = total, 0, enabled
        self._bar = None
        if enabled:
            try:
                from tqdm import tqdm

                self._bar = tqdm(total=total, unit="run", file=sys.stderr)
            except ImportError:
                self._bar = None

    def update(self, label: str) -> None:
        self.done += 1
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.set_description(label)
            self._bar.update(1)
        else:
            width = 30
            fill = int(width * self.done / self.total)
            sys.stderr.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} {label:<22}")
            sys.stderr.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self.enabled:
            sys.stderr.write("\n")


def update_time(estimator: Any) -> float:
    """Mean wall time of one ``estimator.update`` call, in s, from the estimator's own counters."""
    return estimator.update_seconds / max(estimator.update_calls, 1)


def filter_kwargs(system: str, filt: str, n_particles: int, pf_regularization: float = 0.0) -> dict[str, Any]:
    """The paper's tuning (:func:`~sdre_gym.estimators.paper_tuning`); the PF is the paper's plain bootstrap
    filter unless ``pf_regularization > 0`` (the library's default PF is regularised with bandwidth factor 1)."""
    kwargs = paper_tuning(system, filt, n_particles=n_particles)
    if filt == "pf":
        kwargs["regularization"] = pf_regularization
    return kwargs


def run_filter(
    system: str, filt: str, seed: int, runs: int, steps: int, n_particles: int, *, backend: str = "batched",
    record: bool = True, pf_regularization: float = 0.0, include_initial: bool = True,
) -> list[dict[str, Any]]:
    """``runs`` closed-loop runs of SDRE control on the filter's estimate, through ``agents.evaluate``.

    Run ``i`` uses env seed ``seed + i``. ``backend="batched"`` runs them as one native vector
    env (``rng="per-env"``: copy ``i`` is seeded as a single env reset with ``seed + i``) with the
    estimator run as one batch; ``"sequential"`` runs one single env after the other. Both run
    the same estimator class and kernel, so they give the same numbers bit for bit. A run that
    terminates stops contributing at that step.

    :param include_initial: average the errors over all ``steps + 1`` samples
        ``t = 0, dt, ..., T``, the prior estimate at ``t = 0`` included (default);
        else over the ``steps`` post-update estimates only.
    :returns: one dict per run: per-state ``mse``/``mae`` of the estimate (time averages),
        ``final_error`` of the true state, ``terminated``; with ``record``, ``err (T, n)``, the
        estimation error (true - estimate) at ``t = 0, dt, ...`` (prior included), and for run 0 the
        trajectories ``t (T,)`` in s, ``x (T, n)``, ``xhat (T, n)``, ``y (T,)``. Every run also
        carries ``update_time`` (s per step and run) and ``diagnostics`` (the estimator's
        counters summed over the runs), which are the same for all runs.
    """
    kwargs = filter_kwargs(system, filt, n_particles, pf_regularization)
    if backend == "batched":
        env = gym.make_vec(SYSTEMS[system], num_envs=runs, rng="per-env", max_episode_steps=steps,
                           estimator=filt, estimator_kwargs=kwargs)
        est, per_step = env.estimator, runs
    else:
        env = EstimatedObservation(gym.make(SYSTEMS[system], max_episode_steps=steps), filt, estimator_kwargs=kwargs)
        est, per_step = env.estimator, 1
    agent = SDREAgent.for_env(env)
    metrics = evaluate(agent, env, n_episodes=runs, seed=seed, include_initial=include_initial, record=record)
    env.close()
    totals = {k: v for k, v in est.totals().items() if k not in ("steps", "missing_measurements", "substeps")}
    out = []
    for i, m in enumerate(metrics):
        r: dict[str, Any] = {"mse": m.est_mse, "mae": m.est_mae, "final_error": m.final_error,
                             "terminated": m.terminated, "update_time": update_time(est) / per_step,
                             "diagnostics": totals}
        if record:
            tr = m.trajectory
            r["err"] = tr["x"] - tr["obs"]
            if i == 0:
                r["t"], r["x"], r["xhat"], r["y"] = tr["t"], tr["x"], tr["obs"], tr["measurement"][:, 0]
        out.append(r)
    return out


def _register_self() -> None:
    """Make this script's functions findable by module name in worker processes, also when it was
    loaded from its file path (as the tests load it) rather than imported."""
    name = run_filter.__module__
    if name not in sys.modules:
        import types

        module = types.ModuleType(name)
        module.__dict__.update(run_filter.__globals__)
        sys.modules[name] = module


def reference_trajectory(system: str, steps: int) -> np.ndarray:
    """Noise-free, full-state SDRE trajectory ``(steps + 1, n)`` from the paper's initial state."""
    env = gym.make(SYSTEMS[system], max_episode_steps=steps)
    model = env.unwrapped.model
    agent = SDREAgent.for_env(env)
    x = np.array(env.unwrapped.initial_state, dtype=np.float64)
    out = [x]
    for _ in range(steps):
        x = model.flow(x, agent.predict(x)[0])
        out.append(x)
    return np.array(out)


def paired(a: np.ndarray, b: np.ndarray) -> dict[str, list[float]]:
    """Paired comparison of two filters' per-run metric arrays ``(runs, n)`` on common noise."""
    d = a - b
    k = d.shape[0]
    se = d.std(axis=0, ddof=1) / math.sqrt(k) if k > 1 else np.full(d.shape[1], math.nan)
    return {"diff": d.mean(axis=0).tolist(), "se": se.tolist(), "frac_A_better": (d < 0).mean(axis=0).tolist()}


def _fmt(v: float) -> str:
    return f"{v:.5f}" if abs(v) >= 1e-5 or v == 0 else f"{v:.2e}"


def write_report(results: dict[str, Any], path: Path) -> str:
    """The Markdown report: tables beside the paper's, SEs, paired comparisons, compute."""
    s = results["settings"]
    lines = [
        "# Reproduction of the paper's tables",
        "",
        f"{s['runs']} closed-loop runs per filter, {s['duration']} s at dt = {s['dt']} s, PF with "
        f"{s['n_particles']} particles ("
        + ("the paper's plain bootstrap filter" if not s["pf_regularization"]
           else f"regularised, bandwidth factor {s['pf_regularization']:g}")
        + f"), env seeds {s['seed']}..{s['seed'] + s['runs'] - 1} "
        "(common random numbers: run i of every filter sees the same noise). Values: mean over runs "
        "± standard error; *paper* is the published value.",
        "",
    ]
    for system in results["systems"]:
        r = results[system]
        labels = STATE_LABELS[system]
        for metric in ("mse", "mae"):
            lines += [f"## {system}: {metric.upper()}", "",
                      "| state | " + " | ".join(f"{f}" for f in s["filters"]) + " |",
                      "|---|" + "---|" * len(s["filters"])]
            for j, lab in enumerate(labels):
                cells = []
                for f in s["filters"]:
                    val, se = r[metric][f][j], r[f"{metric}_se"][f][j]
                    paper = PAPER[system][metric].get(f)
                    ratio = f" (paper {_fmt(paper[j])}, ×{val / paper[j]:.2f})" if paper else ""
                    cells.append(f"{_fmt(val)} ± {_fmt(se)}{ratio}")
                lines.append(f"| {lab} | " + " | ".join(cells) + " |")
            lines.append("")
            ordering_ours = [sorted(s["filters"][:3], key=lambda f: r[metric][f][j]) for j in range(len(labels))]
            ordering_paper = [sorted(PAPER[system][metric], key=lambda f: PAPER[system][metric][f][j])
                              for j in range(len(labels))]
            for j, lab in enumerate(labels):
                lines.append(f"- {lab} ordering (best first): here {' < '.join(ordering_ours[j])}; "
                             f"paper {' < '.join(ordering_paper[j])}")
            lines.append("")
        lines += [f"### {system}: paired differences of MSE (A − B, on common noise)", "",
                  "| A vs B | state | mean diff | SE | diff/SE | A better in |", "|---|---|---|---|---|---|"]
        for key, val in r["paired"]["mse"].items():
            for j, lab in enumerate(labels):
                z = val["diff"][j] / val["se"][j] if val["se"][j] and math.isfinite(val["se"][j]) else math.nan
                lines.append(f"| {key} | {lab} | {_fmt(val['diff'][j])} | {_fmt(val['se'][j])} | {z:+.1f} | "
                             f"{100 * val['frac_A_better'][j]:.0f}% of runs |")
        unit = ("µs per step and run (one batched update over all runs, divided by the runs)"
                if s.get("backend") == "batched" else "µs per step (one run)")
        lines += ["", f"### {system}: compute per filter update (the paper reports none)", "",
                  f"| filter | {unit} |", "|---|---|"]
        for f in s["filters"]:
            lines.append(f"| {f} | {r['time_per_step_us'][f]:.1f} |")
        lines.append("")
        held = {f: r["diagnostics"][f] for f in s["filters"] if any(r["diagnostics"][f].values())}
        if held:
            lines += [f"Estimator diagnostics summed over runs: `{json.dumps(held)}`", ""]
    text = "\n".join(lines) + "\n"
    path.write_text(text)
    return text


#: line style per filter (colour and dash pattern, so that overlapping lines stay apart, also in grey print)
STYLE = {"sdre-kf": ("C0", "-"), "ekf": ("C1", "--"), "pf": ("C2", "-."), "ukf": ("C3", ":")}
SYSTEM_TITLE = {"pendulum": "Pendulum", "vanderpol": "Van der Pol"}
#: per system and state: (symbol, unit, squared unit); the Van der Pol states are dimensionless, x2 = dx1/dt
UNITS = {
    "pendulum": ((r"\theta", "rad", "rad$^2$"), (r"\dot\theta", "rad/s", "(rad/s)$^2$")),
    "vanderpol": (("x_1", "dimensionless", "dimensionless"), ("x_2", "1/s", "1/s$^2$")),
}
FIGURE_FORMATS = ("png", "pdf", "svg")
#: the names this script writes into --out (an existing --out may hold only these)
_OUTPUT_NAME = re.compile(r"(results\.json|results\.csv|report\.md|"
                          r"(fig\d+_|error_band_|mse_box_)[A-Za-z0-9_.-]*\.(png|pdf|svg))")


def _axis(system: str, j: int, what: str = "") -> str:
    sym, unit, _ = UNITS[system][j]
    return f"{what}${sym}$ [{unit}]"


def _panels(k: int, figsize_per: tuple[float, float]) -> tuple[Any, list[Any]]:
    """A grid of ``k`` panels, two per row, sharing both axes; the unused panel (odd ``k``) removed."""
    import matplotlib.pyplot as plt

    cols = min(2, k)
    rows = -(-k // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(figsize_per[0] * cols, figsize_per[1] * rows + 0.6),
                             sharex=True, sharey=True, squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[k:]:
        ax.remove()
    return fig, flat[:k]


def _save(fig: Any, path: Path, fmt: str) -> Path:
    """Save ``fig`` as ``fmt`` without a creation date (the same run gives the same file)."""
    import matplotlib
    import matplotlib.pyplot as plt

    metadata = {"pdf": {"CreationDate": None}, "svg": {"Date": None}}.get(fmt, {})
    with matplotlib.rc_context({"svg.hashsalt": "sdre-gym"}):  # SVG element ids from a fixed salt, not at random
        fig.savefig(path, format=fmt, dpi=120, metadata=metadata)
    plt.close(fig)
    return path


def error_statistics(errors: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per time step, over runs: the mean estimation error and its standard error, the mean squared error
    and its standard error, and the number of runs still going (a terminated run stops contributing).

    :param errors: one array ``(T_i, n)`` per run, row ``k`` the error at ``t = k dt``.
    :returns: ``mean (T, n)``, ``se (T, n)``, ``mse (T, n)``, ``mse_se (T, n)``, ``count (T,)`` with ``T`` the
        longest run; the standard errors are NaN where fewer than two runs remain.
    """
    T, n = max(e.shape[0] for e in errors), errors[0].shape[1]
    E = np.full((len(errors), T, n), np.nan)
    for i, e in enumerate(errors):
        E[i, : e.shape[0]] = e
    count = np.sum(np.isfinite(E[:, :, 0]), axis=0)
    out = []
    for values in (E, E**2):
        mean = np.nansum(values, axis=0) / count[:, None]
        dev = np.where(np.isfinite(values), values - mean, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            se = np.sqrt(np.sum(dev**2, axis=0) / (count[:, None] - 1) / count[:, None])
        se[count < 2] = np.nan
        out += [mean, se]
    return out[0], out[1], out[2], out[3], count


def make_figures(results: dict[str, Any], traces: dict[str, dict[str, Any]], errors: dict[str, dict[str, Any]],
                 refs: dict[str, np.ndarray], out: Path, fmt: str = "png") -> list[Path]:
    """The paper's Figures 1-6 and two views over all runs, per system, as ``fmt`` files in ``out``.

    - ``fig{1,2,4,5}_<system>_<state>``: true and estimated state, one closed-loop run per panel (run 0 of
      each filter, env seed ``seed``: SDRE acts on that filter's estimate, so each panel has its own truth;
      the runs share the noise realisation). Van der Pol panels add the noise-free full-state SDRE run.
    - ``fig{3,6}_<system>_measurement``: the noisy measurement, the truth and the estimate of state 1, same runs.
    - ``error_band_<system>``: mean ± SE over the runs of the estimation error (true − estimate), and of its
      square, per filter and state, against time.
    - ``mse_box_<system>``: box plot of the per-run MSE per filter and state, with the mean and the paper's value.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = results["settings"]
    seed, runs = s["seed"], s["runs"]
    seeds = f"env seeds {seed}..{seed + runs - 1}" if runs > 1 else f"env seed {seed}"
    files = []
    fig_no = 1
    for system in results["systems"]:
        tr, title = traces[system], SYSTEM_TITLE[system]
        filters = list(tr)
        for j in range(2):
            sym = UNITS[system][j][0]
            fig, axes = _panels(len(filters), (5.2, 2.9))
            for ax, f in zip(axes, filters, strict=True):
                colour, dash = STYLE[f]
                ax.plot(tr[f]["t"], tr[f]["x"][:, j], color="k", lw=1.6, label="true")
                ax.plot(tr[f]["t"], tr[f]["xhat"][:, j], color=colour, ls=dash, lw=1.3, label=f"{f} estimate")
                if system == "vanderpol":
                    ax.plot(tr[f]["t"][: len(refs[system])], refs[system][: len(tr[f]["t"]), j], color="0.55",
                            ls=(0, (1, 1.5)), lw=1.0, label="noise-free full-state SDRE")
                ax.set_title(f"{f}: its own closed-loop run, env seed {seed}", fontsize=9)
                ax.legend(fontsize=7, loc="best")
                ax.grid(alpha=0.3)
            for ax in axes:
                ax.set_xlabel("t [s]")
                ax.set_ylabel(_axis(system, j))
                ax.tick_params(labelbottom=True, labelleft=True)
            fig.suptitle(f"{title}: true and estimated ${sym}$, one closed-loop run per panel "
                         f"(SDRE on the panel's estimate; env seed {seed})", fontsize=10)
            fig.tight_layout()
            files.append(_save(fig, out / f"fig{fig_no}_{system}_{STATE_LABELS[system][j]}.{fmt}", fmt))
            fig_no += 1
        sym = UNITS[system][0][0]
        fig, axes = _panels(len(filters), (5.2, 2.9))
        for ax, f in zip(axes, filters, strict=True):
            colour, dash = STYLE[f]
            ax.plot(tr[f]["t"], tr[f]["y"], ".", ms=2.2, color="0.6", label=f"measurement $y = {sym} + v$")
            ax.plot(tr[f]["t"], tr[f]["x"][:, 0], color="k", lw=1.6, label=f"true ${sym}$")
            ax.plot(tr[f]["t"], tr[f]["xhat"][:, 0], color=colour, ls=dash, lw=1.3, label=f"{f} estimate")
            ax.set_title(f"{f}: its own closed-loop run, env seed {seed}", fontsize=9)
            ax.legend(fontsize=7, loc="best")
            ax.grid(alpha=0.3)
        for ax in axes:
            ax.set_xlabel("t [s]")
            ax.set_ylabel(_axis(system, 0))
            ax.tick_params(labelbottom=True, labelleft=True)
        fig.suptitle(f"{title}: measurement, truth and estimate of ${sym}$, one closed-loop run per panel "
                     f"(env seed {seed})", fontsize=10)
        fig.tight_layout()
        files.append(_save(fig, out / f"fig{fig_no}_{system}_measurement.{fmt}", fmt))
        fig_no += 1

        # over all runs: mean +- SE of the error and of its square, per filter
        fig, axes = plt.subplots(2, 2, figsize=(11, 6.6), sharex=True, squeeze=False)
        dt = s["dt"]
        for f in errors[system]:
            colour, dash = STYLE[f]
            mean, se, mse, mse_se, _ = error_statistics(errors[system][f])
            t = np.arange(mean.shape[0]) * dt
            for j in range(2):
                for row, (m, e) in enumerate(((mean[:, j], se[:, j]), (mse[:, j], mse_se[:, j]))):
                    ax = axes[row, j]
                    ax.plot(t, m, color=colour, ls=dash, lw=1.2, label=f)
                    if np.isfinite(e).any():
                        lo = m - e if row == 0 else np.maximum(m - e, m * 1e-3)
                        ax.fill_between(t, lo, m + e, color=colour, alpha=0.18, lw=0)
        for j in range(2):
            sym, _, unit2 = UNITS[system][j]
            axes[0, j].axhline(0.0, color="k", lw=0.6)
            axes[0, j].set_ylabel(f"mean error of ${sym}$ [{UNITS[system][j][1]}]")
            axes[0, j].set_title(f"${sym}$: mean of true $-$ estimate, ± 1 SE", fontsize=9)
            axes[1, j].set_yscale("log")
            axes[1, j].set_ylabel(f"mean squared error of ${sym}$ [{unit2}]")
            axes[1, j].set_title(f"${sym}$: mean squared error, ± 1 SE", fontsize=9)
            axes[1, j].set_xlabel("t [s]")
            for ax in axes[:, j]:
                ax.grid(alpha=0.3)
                ax.legend(fontsize=7, ncol=2, loc="best")
        fig.suptitle(f"{title}: estimation error over {runs} closed-loop runs per filter ({seeds}; t = 0 is the "
                     "prior estimate)", fontsize=10)
        fig.tight_layout()
        files.append(_save(fig, out / f"error_band_{system}.{fmt}", fmt))

        # per-run MSE per filter and state
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.9), squeeze=False)
        r = results[system]
        names = list(r["runs"])
        for j in range(2):
            ax = axes[0, j]
            sym, _, unit2 = UNITS[system][j]
            data = [np.array(r["runs"][f]["mse"])[:, j] for f in names]
            box = ax.boxplot(data, tick_labels=names, widths=0.5, showfliers=False, patch_artist=True,
                             medianprops={"color": "k"})
            for patch, f in zip(box["boxes"], names, strict=True):
                patch.set(facecolor=STYLE[f][0], alpha=0.25)
            labelled_paper = False
            for k, (f, d) in enumerate(zip(names, data, strict=True)):
                # every run as a point, spread sideways in run order (the spread carries no meaning)
                offsets = np.linspace(-0.16, 0.16, len(d)) if len(d) > 1 else np.zeros(1)
                ax.plot(k + 1 + offsets, d, "o", ms=2.5, color=STYLE[f][0], alpha=0.8,
                        label="one run" if k == 0 else None)
                ax.plot(k + 1, r["mse"][f][j], "D", ms=6, mfc="w", mec="k", label="mean" if k == 0 else None)
                paper = PAPER[system]["mse"].get(f)
                if paper:
                    ax.plot(k + 1, paper[j], "x", ms=9, mew=2, color="crimson",
                            label=None if labelled_paper else "paper (Tables I-IV)")
                    labelled_paper = True
            ax.set_yscale("log")
            ax.set_ylabel(f"per-run MSE of ${sym}$ [{unit2}]")
            ax.set_xlabel("filter")
            ax.set_title(f"${sym}$", fontsize=9)
            ax.grid(alpha=0.3, axis="y")
            ax.legend(fontsize=7, loc="best")
        fig.suptitle(f"{title}: per-run MSE of the estimate, {runs} closed-loop runs per filter ({seeds})",
                     fontsize=10)
        fig.tight_layout()
        files.append(_save(fig, out / f"mse_box_{system}.{fmt}", fmt))
    return files


def system_dt(system: str) -> float:
    """Sample time ``dt`` in s of a system's default env (its model's default), without building the env."""
    from sdre_gym.models import PendulumModel, VanDerPolModel

    return float({"pendulum": PendulumModel, "vanderpol": VanDerPolModel}[system]().dt)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line; every invalid value is refused here (argparse error, exit 2), before any work."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=30, help="closed-loop runs per filter (paper: 30)")
    p.add_argument("--duration", type=float, default=10.0,
                   help="seconds per run, at least one sample interval dt = 0.01 s (paper: unstated; 10)")
    p.add_argument("--particles", type=int, default=500, help="PF particles, >= 2 (paper: 500)")
    p.add_argument("--pf-regularization", type=float, default=0.0,
                   help="PF jitter bandwidth factor after resampling (default 0: the paper's plain bootstrap "
                        "filter; the library's default PF uses 1)")
    p.add_argument("--seed", type=int, default=0, help="env seed of run 0, >= 0 (run i uses seed + i)")
    p.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=list(SYSTEMS))
    p.add_argument("--filters", nargs="+", default=list(FILTERS), choices=list(FILTERS))
    p.add_argument("--out", type=Path, default=Path("results/paper"),
                   help="output folder: new, empty, or one of an earlier run, which a complete run replaces "
                        "(the run is written beside it first and moved into place when complete)")
    p.add_argument("--format", choices=FIGURE_FORMATS, default="png", help="figure file format (default png)")
    p.add_argument("--exclude-initial", action="store_true",
                   help="average errors over t = dt..T only (default: t = 0..T, the prior estimate included)")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no report on stdout")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes to share the system x filter runs (default min(2, cores)); each compiles "
                        "the kernels it uses once, so two halve the start-up")
    p.add_argument("--backend", choices=("batched", "sequential"), default="batched",
                   help="batched: each filter's runs as one vector env + batched filter (default, fast); "
                        "sequential: one single env per run (the same numbers; the UKF to ~1e-12)")
    args = p.parse_args(argv)
    if args.runs < 1:
        p.error(f"--runs must be an integer >= 1, got {args.runs}")
    if args.jobs < 1:
        p.error(f"--jobs must be an integer >= 1, got {args.jobs}")
    dt = max(system_dt(s) for s in args.systems)
    if not (math.isfinite(args.duration) and args.duration >= dt):
        p.error(f"--duration must be finite and at least one sample interval ({dt:g} s), got {args.duration!r}")
    if args.particles < 2:
        p.error(f"--particles must be an integer >= 2, got {args.particles}")
    if args.seed < 0:
        p.error(f"--seed must be an integer >= 0, got {args.seed}")
    if not (math.isfinite(args.pf_regularization) and args.pf_regularization >= 0.0):
        p.error(f"--pf-regularization must be in [0, inf), got {args.pf_regularization!r}")
    if not args.no_figures and importlib.util.find_spec("matplotlib") is None:
        p.error('figures need matplotlib (pip install "sdre-gym[plots]"); or pass --no-figures')
    problem = out_problem(args.out, _OUTPUT_NAME)
    if problem:
        p.error(problem)
    return args


def _write_outputs(folder: Path, results: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    """``results.json``, ``results.csv`` and ``report.md`` in ``folder`` (the run's temporary folder, which
    :func:`~sdre_gym.scripting.publish` puts in place as a whole); returns the report."""
    (folder / "results.json").write_text(json.dumps(json_safe(results), indent=1, allow_nan=False))
    with open(folder / "results.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return write_report(results, folder / "report.md")


def reproduce(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the reproduction with the command line ``argv``; returns the ``results.json`` content
    (with ``"figures"``, the paths of the figures written, unless ``--no-figures``)."""
    args = parse_args(argv)
    out = Path(os.path.abspath(args.out.expanduser()))
    dt = system_dt(args.systems[0])
    steps = int(round(args.duration / dt))
    results: dict[str, Any] = {
        "systems": list(args.systems),
        "paper": {s: PAPER[s] for s in args.systems},
        "settings": {
            "runs": args.runs, "duration": args.duration, "dt": dt, "steps": steps,
            "n_particles": args.particles, "pf_regularization": args.pf_regularization,
            "seed": args.seed, "filters": list(args.filters),
            "backend": args.backend,
            "error_samples": "t = dt..T" if args.exclude_initial else "t = 0..T (prior estimate at t = 0 included)",
            "controller": "SDRE on the estimate, model weights (pendulum Q=diag(10,10), R=0.1; "
                          "Van der Pol Q=I, R=0.1)",
            "tuning": {s: {f: {k: np.asarray(v).tolist() for k, v in
                               filter_kwargs(s, f, args.particles, args.pf_regularization).items()}
                           for f in args.filters} for s in args.systems},
            "truth_noise": "Sigma_w = 0.01 I on the derivative per step (x += dt w), Sigma_v = 0.01",
            "prior": {s: {"mean": gym.make(SYSTEMS[s]).unwrapped.prior_mean.tolist(),
                          "cov": gym.make(SYSTEMS[s]).unwrapped.prior_cov.tolist()} for s in args.systems},
            "figures": "none" if args.no_figures else (
                f"{args.format}; single-run figures: run 0 of each filter (env seed {args.seed}), one closed-loop "
                "run per panel, each with its own truth"),
        },
    }
    progress = _Progress(len(args.systems) * len(args.filters) * args.runs, enabled=not args.quiet)
    traces: dict[str, dict[str, Any]] = {}
    errors: dict[str, dict[str, Any]] = {}
    refs: dict[str, np.ndarray] = {}
    t_start = time.perf_counter()
    rows = []
    pairs = [(system, filt) for system in args.systems for filt in args.filters]
    job_kwargs = {"backend": args.backend, "include_initial": not args.exclude_initial,
                  "pf_regularization": args.pf_regularization}
    if args.jobs > 1 and len(pairs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        _register_self()
        with ProcessPoolExecutor(max_workers=min(args.jobs, len(pairs))) as pool:
            futures = {pair: pool.submit(run_filter, *pair, args.seed, args.runs, steps, args.particles,
                                         **job_kwargs) for pair in pairs}
            all_runs = {}
            for pair, fut in futures.items():
                all_runs[pair] = fut.result()
                for _ in range(args.runs):
                    progress.update(f"{pair[0]} {pair[1]}")
    else:
        all_runs = {}
        for pair in pairs:
            all_runs[pair] = run_filter(*pair, args.seed, args.runs, steps, args.particles, **job_kwargs)
            for _ in range(args.runs):
                progress.update(f"{pair[0]} {pair[1]}")
    for system in args.systems:
        per_filter: dict[str, dict[str, Any]] = {}
        traces[system], errors[system] = {}, {}
        for filt in args.filters:
            runs = all_runs[(system, filt)]
            traces[system][filt] = {k: runs[0][k] for k in ("t", "x", "xhat", "y")}
            errors[system][filt] = [r["err"] for r in runs]
            diag = runs[0]["diagnostics"]
            per_filter[filt] = {
                "mse": np.array([r["mse"] for r in runs]), "mae": np.array([r["mae"] for r in runs]),
                "final_error": [r["final_error"] for r in runs],
                "terminated": sum(r["terminated"] for r in runs),
                "time": float(np.mean([r["update_time"] for r in runs])), "diagnostics": diag,
            }
        refs[system] = reference_trajectory(system, steps)
        k = args.runs
        sys_res: dict[str, Any] = {"mse": {}, "mae": {}, "mse_se": {}, "mae_se": {}, "paired": {"mse": {}, "mae": {}},
                                   "time_per_step_us": {}, "runs": {}, "diagnostics": {}, "terminated": {}}
        for filt, pf in per_filter.items():
            for metric in ("mse", "mae"):
                arr = pf[metric]
                sys_res[metric][filt] = arr.mean(axis=0).tolist()
                se = arr.std(axis=0, ddof=1) / math.sqrt(k) if k > 1 else np.full(arr.shape[1], math.nan)
                sys_res[f"{metric}_se"][filt] = se.tolist()
            sys_res["time_per_step_us"][filt] = 1e6 * pf["time"]
            sys_res["runs"][filt] = {"mse": pf["mse"].tolist(), "mae": pf["mae"].tolist(),
                                     "final_error": pf["final_error"]}
            sys_res["diagnostics"][filt] = pf["diagnostics"]
            sys_res["terminated"][filt] = pf["terminated"]
            for j, lab in enumerate(STATE_LABELS[system]):
                paper = PAPER[system]["mse"].get(filt)
                rows.append({
                    "system": system, "filter": filt, "state": lab,
                    "mse": sys_res["mse"][filt][j], "mse_se": sys_res["mse_se"][filt][j],
                    "mae": sys_res["mae"][filt][j], "mae_se": sys_res["mae_se"][filt][j],
                    "paper_mse": paper[j] if paper else "", "paper_mae": PAPER[system]["mae"][filt][j] if paper else "",
                    "time_per_step_us": sys_res["time_per_step_us"][filt],
                })
        for a, b in itertools.combinations(args.filters, 2):
            for metric in ("mse", "mae"):
                sys_res["paired"][metric][f"{a} vs {b}"] = paired(per_filter[a][metric], per_filter[b][metric])
        results[system] = sys_res
    progress.close()
    results["settings"]["wall_time_s"] = time.perf_counter() - t_start
    # everything goes into a temporary folder beside --out and takes its place only when complete
    with staged(out) as tmp:
        report = _write_outputs(tmp, results, rows)
        figures = [] if args.no_figures else make_figures(results, traces, errors, refs, tmp, args.format)
    if not args.no_figures:
        results["figures"] = [str(out / p.name) for p in figures]
    if not args.quiet:
        print(report)
        print(f"wrote {out}/results.json, results.csv, report.md"
              + ("" if args.no_figures else f" and {len(figures)} {args.format} figures")
              + f" in {results['settings']['wall_time_s']:.1f} s")
    return results


def main(argv: list[str] | None = None) -> int:
    """The command line (``python scripts/reproduce_paper.py``, ``sdre-gym reproduce``); returns the exit status
    (0; refused options exit with status 2)."""
    reproduce(argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
