"""The study's figures (matplotlib, Agg, PNG), all drawn from saved results.

* ``rmse.png``: orientation and position RMSE over runs, against time;
* ``nees.png``: run-averaged orientation and position NEES with the chi^2 95% band;
* ``yaw.png``: one run's yaw error with its +-3 sigma bounds, per method;
* ``trajectories.png``: one run's estimates against the ground truth, seen from above.

Errors are unaligned (the ones the NEES uses); time is from the first estimate.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .config import method_dirname, run_dirname
from .summary import Results, chi2_band, runs_average


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path):
    """Write ``fig`` as PNG atomically, without the matplotlib version stamp (byte-stable files)."""
    from ..io import atomic_path
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, metadata={"Software": None})
    pyplot().close(fig)
    return Path(path)


def _legend(ax, **kw):
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def _styles(methods):
    import matplotlib
    cmap = matplotlib.colormaps["tab10"]
    return {m: {"color": cmap(i % 10), "lw": 1.3} for i, m in enumerate(methods)}


def _plot_run_averages(results: Results, axes, fields):
    """One curve per method and axis: the run average of ``fields`` (one per axis) over time."""
    style = _styles(results.methods)
    for m in results.methods:
        ok = results.valid(m)
        if not ok:
            continue
        avg = runs_average(ok)
        for ax, name in zip(axes, fields):
            ax.plot(avg.t - avg.t[0], getattr(avg, name), label=f"{m} ({len(ok)})", **style[m])


def plot_rmse(results: Results, path):
    plt = pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    _plot_run_averages(results, axes, ("rmse_ori_deg", "rmse_pos_m"))
    axes[0].set_ylabel("orientation RMSE (deg)")
    axes[1].set_ylabel("position RMSE (m)")
    axes[1].set_xlabel("time (s)")
    _legend(axes[0], fontsize=8, ncol=2)
    axes[0].set_title("RMSE over runs (no alignment)")
    for ax in axes:
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_nees(results: Results, path):
    plt = pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    n_max = max((len(results.valid(m)) for m in results.methods), default=0)
    _plot_run_averages(results, axes, ("anees_ori", "anees_pos"))
    if n_max:
        lo, hi = chi2_band(n_max)
        for ax in axes:
            ax.axhspan(lo, hi, color="0.85", zorder=0, label=f"chi2 95% band, {n_max} runs")
            ax.axhline(3.0, color="0.4", lw=0.8, ls="--")
    for ax, what in zip(axes, ("orientation", "position")):
        ax.set_ylabel(f"{what} NEES")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
    axes[1].set_xlabel("time (s)")
    _legend(axes[0], fontsize=8, ncol=2)
    axes[0].set_title("run-averaged NEES (3 is consistent)")
    return save_figure(fig, path)


def plot_nees_rmse(results: Results, path, title):
    """Hesch's figure layout (thesis Figs. 3.2, 3.3): NEES (top, log, chi^2 95% band) and RMSE (bottom),
    orientation (left) and position (right), run averages over time."""
    fig, axes = pyplot().subplots(2, 2, figsize=(11, 7), sharex=True)
    n_max = 0
    for i, m in enumerate(results.methods):
        ok = results.valid(m)
        if not ok:
            continue
        n_max = max(n_max, len(ok))
        avg = runs_average(ok)
        t = avg.t - avg.t[0]
        for ax, y in zip(axes.ravel(), (avg.anees_ori, avg.anees_pos, avg.rmse_ori_deg, avg.rmse_pos_m)):
            ax.plot(t, y, color=f"C{i}", lw=1.2, label=m)
    if n_max:
        lo, hi = chi2_band(n_max)
        for ax in axes[0]:
            ax.axhspan(lo, hi, color="0.85", zorder=0)
            ax.set_yscale("log")
    for ax, label in zip(axes.ravel(), ("orientation NEES", "position NEES", "orientation RMSE (deg)",
                                        "position RMSE (m)")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title.format(runs=n_max))
    return save_figure(fig, path)


def example_run(results: Results):
    """The first run that most methods finished."""
    counts = {}
    for m in results.methods:
        for p in results.valid(m):
            counts[p.run] = counts.get(p.run, 0) + 1
    if not counts:
        return None
    best = max(counts.values())
    return min(r for r, c in counts.items() if c == best)


def plot_yaw(results: Results, path, run=None, t_max=None):
    """One run's yaw error and its +-3 sigma bounds per method (the first ``t_max`` seconds, if given)."""
    plt = pyplot()
    run = example_run(results) if run is None else run
    methods = [m for m in results.methods if any(p.run == run for p in results.valid(m))]
    fig, axes = plt.subplots(max(len(methods), 1), 1, figsize=(8, 1.8 + 1.6 * len(methods)),
                             sharex=True, squeeze=False)
    for ax, m in zip(axes[:, 0], methods):
        pt = next(p for p in results.valid(m) if p.run == run).metrics["per_time"]
        t = np.asarray(pt["t"], dtype=float)
        err, sigma = np.asarray(pt["yaw_err_deg"]), np.asarray(pt["yaw_sigma_deg"])
        if t_max is not None:
            keep = t - t[0] <= t_max
            t, err, sigma = t[keep], err[keep], sigma[keep]
        ax.plot(t - t[0], err, color="C0", lw=1.2, label="yaw error")
        ax.plot(t - t[0], 3 * sigma, color="C3", lw=1.0, ls="--", label="+-3 sigma")
        ax.plot(t - t[0], -3 * sigma, color="C3", lw=1.0, ls="--")
        ax.set_ylabel(f"{m}\n(deg)", fontsize=8)
        ax.grid(alpha=0.3)
    _legend(axes[0, 0], fontsize=8, loc="upper left")
    axes[0, 0].set_title(f"yaw error and 3-sigma bounds, {run_dirname(run) if run is not None else 'no run'}")
    axes[-1, 0].set_xlabel("time (s)")
    return save_figure(fig, path)


def plot_trajectories(results: Results, path, run=None):
    from ..io import read_trajectory
    plt = pyplot()
    run = example_run(results) if run is None else run
    fig, ax = plt.subplots(figsize=(7, 6))
    if run is not None:
        run_dir = results.out / run_dirname(run)
        truth = run_dir / "groundtruth.csv"
        if truth.is_file():
            gt = read_trajectory(truth)
            ax.plot(gt.p_GI[:, 0], gt.p_GI[:, 1], color="k", lw=2.0, label="ground truth")
        style = _styles(results.methods)
        for m in results.methods:
            if not any(p.run == run for p in results.valid(m)):
                continue
            est = read_trajectory(run_dir / method_dirname(m) / "estimate.csv")
            ax.plot(est.p_GI[:, 0], est.p_GI[:, 1], label=m, **style[m])
        ax.set_title(f"top view, {run_dirname(run)} (no alignment)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8)
    return save_figure(fig, path)


PLOTS = {"rmse.png": plot_rmse, "nees.png": plot_nees, "yaw.png": plot_yaw,
         "trajectories.png": plot_trajectories}


def write_plots(results: Results, folder):
    folder = Path(folder)
    return [fn(results, folder / name) for name, fn in PLOTS.items()]
