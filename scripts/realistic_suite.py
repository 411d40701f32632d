#!/usr/bin/env python3
"""The realistic suite: every EKF and smoother method on six trajectories, on seeds no study tunes on.

Trajectories: the built-in ``circle``, ``sine3d``, ``figure8`` and ``handheld``,
and ``euroc_V1_01_easy`` (it starts at rest) and ``udel_gore`` (the DRI-VINS
paper's hand-held path) read from ``--trajectory-dir`` (by default
``../shared/data/trajectories`` beside the repository; they are GPL-3.0 data
and are not copied here).  Each trajectory is one Monte-Carlo study
(``vins-graph montecarlo``; resumable) of ``--runs`` runs of ``--duration``
seconds at 1 px from seed ``--seed`` on, every method on the same data from the
same drawn initial state.

It writes ``OUT/TRAJECTORY/`` (the studies), ``OUT/summary.md`` (one table of
every trajectory, the per-trajectory tables and the checks below),
``OUT/summary.json`` and ``OUT/suite.png`` (ATE and NEES per trajectory).

Checks (``--check`` makes a failed one exit 1):

* EKF: ``ekf:fej2``, ``ekf:oc``, ``ekf:ri``, ``ekf:ideal`` and, with 40 SLAM
  features, ``ekf:dri_fej``, ``ekf:dri_sw`` and ``ekf:ri`` have no failed run,
  no run above 1.5 m ATE, and time-averaged NEES (orientation and position) in
  the chi-square band of their runs; ``ekf:ideal``'s ATE is at most 1.2 times
  the best other MSCKF's; ``ekf:std`` and ``ekf:fej`` have no failed run.
* Smoother: ``smoother:invariant``, ``smoother:oc`` and ``smoother:fejt`` have no
  failed run and NEES in the band; ``smoother:invariant``'s ATE is at most 1.1
  times the best EKF's (``ekf:oc``, ``ekf:ri``, ``ekf:fej2``).
* GTSAM (when asked for with ``--methods``): ``gtsam:batch`` and ``gtsam:isam2``
  have no failed run and an ATE at most 1.3 times ``smoother:std``'s.

    python scripts/realistic_suite.py --out suite_out --jobs 2 [--runs 10] [--check]
    python scripts/realistic_suite.py --out gtsam_out --methods smoother:std,gtsam:batch,gtsam:isam2 \
        --trajectories circle,sine3d,figure8,handheld
"""
import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vins_graph import _threads  # noqa: E402,F401  (one BLAS thread per process)

from vins_graph.study.reproduce import BUILTIN_TRAJECTORIES as BUILTINS  # noqa: E402
from vins_graph.study.reproduce import TRAJECTORY_FILES as FILES  # noqa: E402
from vins_graph.study.reproduce import resolve_trajectories  # noqa: E402
DEFAULT_DIR = REPO.parent / "shared" / "data" / "trajectories"
SLAM_METHODS = ("ekf:dri_fej[slam_features=40]", "ekf:dri_sw[slam_features=40]", "ekf:ri[slam_features=40]")
EKF_BOUNDED = ("ekf:fej2", "ekf:oc", "ekf:ri", "ekf:ideal") + SLAM_METHODS
EKF_REPORTED = ("ekf:std", "ekf:fej")
BEST_EKF = ("ekf:fej2", "ekf:oc", "ekf:ri")
SMOOTHER_BOUNDED = ("smoother:invariant", "smoother:oc", "smoother:fejt")
GTSAM_BOUNDED = ("gtsam:batch", "gtsam:isam2")
MAX_ATE_M = 1.5
IDEAL_RATIO = 1.2
SMOOTHER_RATIO = 1.1
GTSAM_RATIO = 1.3


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default="suite_out", help="output folder (one study per trajectory)")
    p.add_argument("--runs", type=int, default=10, help="runs per trajectory")
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds per run")
    p.add_argument("--seed", type=int, default=1000, help="seed of run 0 (run i uses seed + i)")
    p.add_argument("--trajectories", default=",".join(BUILTINS + FILES),
                   help="comma-separated: built-in names, names of files in --trajectory-dir, or paths")
    p.add_argument("--trajectory-dir", default=str(DEFAULT_DIR),
                   help="folder holding euroc_V1_01_easy.txt and udel_gore.txt")
    p.add_argument("--methods", default=None,
                   help="comma-separated family:variant list (default: every ekf:* and smoother:* method)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="estimator option, repeatable; FAMILY.KEY=VALUE for one family")
    p.add_argument("--jobs", type=int, default=2, help="worker processes")
    p.add_argument("--check", action="store_true", help="exit 1 when a check fails")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def default_methods():
    """Every ekf:* and smoother:* method (the decoupled ekf variants only with their SLAM features)."""
    from vins_graph.ekf.variants import VARIANTS
    from vins_graph.estimators import available_methods
    plain = [m for m in available_methods() if m.split(":")[0] in ("ekf", "smoother")
             and not (m.startswith("ekf:") and VARIANTS[m.split(":")[1]].needs_slam_features)]
    return plain + list(SLAM_METHODS)


def run_suite(args):
    from vins_graph.cli.common import parse_options
    from vins_graph.cli.montecarlo import parse_methods
    from vins_graph.study import StudyConfig, run_study
    methods = parse_methods(args.methods) if args.methods else default_methods()
    trajectories = resolve_trajectories(args.trajectories, args.trajectory_dir)
    out = Path(args.out)
    studies = {}
    for label, spec in trajectories:
        config = StudyConfig(trajectory=spec, duration=args.duration, runs=args.runs, seed=args.seed,
                             methods=methods, options=parse_options(args.set))
        if not args.quiet:
            print(f"realistic_suite: {label}: {args.runs} runs x {len(methods)} methods", flush=True)
        run_study(config, out / label, jobs=args.jobs, quiet=args.quiet)
        studies[label] = out / label
    return methods, studies


def collect(studies):
    """{trajectory: {method: row}} with the per-run ATE and failure reasons added to each row."""
    from vins_graph.study.summary import load_results, summarize
    table = {}
    for label, folder in studies.items():
        results = load_results(folder)
        rows = {}
        for r in summarize(results):
            m = r["method"]
            r["ate_runs_m"] = [p.metrics.get("ate_m") for p in results.valid(m)]
            r["failures"] = [f"run {p.run}: {p.reason}" for p in results.failed(m)]
            rows[m] = r
        table[label] = (rows, results)
    return table


def _failures(reasons, keep=2):
    """The first failure reasons and a count of the rest (ten identical stops are one line)."""
    if not reasons:
        return "none"
    more = f"; {len(reasons) - keep} more" if len(reasons) > keep else ""
    return "; ".join(reasons[:keep]) + more


def in_band(r, key):
    v = r.get(key)
    return v is not None and r["nees_band_lo"] is not None and r["nees_band_lo"] <= v <= r["nees_band_hi"]


def checks(table):
    """[(trajectory, check, passed, detail)] for the bounds of the module docstring."""
    out = []
    for label, (rows, _) in table.items():
        def have(ms):
            return [m for m in ms if m in rows]

        for m in have(EKF_BOUNDED) + have(SMOOTHER_BOUNDED):
            r = rows[m]
            worst = max(r["ate_runs_m"]) if r["ate_runs_m"] else float("nan")
            out.append((label, f"{m}: no failed run", not r["failures"], _failures(r["failures"])))
            if m.startswith("ekf:"):
                out.append((label, f"{m}: every run ATE <= {MAX_ATE_M} m", worst <= MAX_ATE_M,
                            f"worst {worst:.3f} m"))
            band = f"[{r['nees_band_lo']:.2f}, {r['nees_band_hi']:.2f}]" if r["nees_band_lo"] else "-"
            for key, what in (("nees_ori", "orientation"), ("nees_pos", "position")):
                v = r.get(key)
                out.append((label, f"{m}: {what} NEES in the band", in_band(r, key),
                            f"{v:.2f} in {band}" if v is not None else "no valid run"))
        for m in have(EKF_REPORTED):
            out.append((label, f"{m}: no failed run (reported)", not rows[m]["failures"],
                        _failures(rows[m]["failures"])))
        # ideal is an MSCKF: it is compared with the other MSCKFs, not with the SLAM-feature filters
        others = [rows[m]["ate_pos_m"] for m in rows if m.startswith("ekf:") and m != "ekf:ideal"
                  and "slam_features" not in m and rows[m]["ate_pos_m"] is not None]
        if "ekf:ideal" in rows and others and rows["ekf:ideal"]["ate_pos_m"] is not None:
            ratio = rows["ekf:ideal"]["ate_pos_m"] / min(others)
            out.append((label, f"ekf:ideal ATE <= {IDEAL_RATIO} x best other EKF", ratio <= IDEAL_RATIO,
                        f"ratio {ratio:.2f}"))
        for m in have(GTSAM_BOUNDED):
            r = rows[m]
            out.append((label, f"{m}: no failed run", not r["failures"], _failures(r["failures"])))
            ref = rows.get("smoother:std", {}).get("ate_pos_m")
            if ref is not None and r["ate_pos_m"] is not None:
                ratio = r["ate_pos_m"] / ref
                out.append((label, f"{m} ATE <= {GTSAM_RATIO} x smoother:std", ratio <= GTSAM_RATIO,
                            f"ratio {ratio:.2f} ({r['ate_pos_m']:.3f} m against {ref:.3f} m)"))
        best = [rows[m]["ate_pos_m"] for m in have(BEST_EKF) if rows[m]["ate_pos_m"] is not None]
        inv = rows.get("smoother:invariant", {}).get("ate_pos_m")
        if best and inv is not None:
            ratio = inv / min(best)
            out.append((label, f"smoother:invariant ATE <= {SMOOTHER_RATIO} x best EKF", ratio <= SMOOTHER_RATIO,
                        f"ratio {ratio:.2f} ({inv:.3f} m against {min(best):.3f} m)"))
    return out


def _f(v, digits=3):
    from vins_graph.study.summary import _fmt
    return _fmt(v, digits)


def overview_markdown(table, methods):
    labels = list(table)
    head = ["method"] + [f"{label}: ATE m / NEES ori, pos" for label in labels]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        cells = [m]
        for label in labels:
            r = table[label][0].get(m)
            if r is None:
                cells.append("-")
                continue
            cell = f"{_f(r['ate_pos_m'])} / {_f(r['nees_ori'], 2)}, {_f(r['nees_pos'], 2)}"
            if r["runs_failed"]:
                cell += f" ({r['runs_failed']} failed)"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    bands = sorted({(r["nees_band_lo"], r["nees_band_hi"]) for rows, _ in table.values() for r in rows.values()
                    if r["nees_band_lo"] is not None})
    note = ", ".join(f"[{lo:.2f}, {hi:.2f}]" for lo, hi in bands)
    lines += ["", f"ATE: mean over runs of the posyaw-aligned position RMSE. NEES: time-averaged run-averaged "
                  f"NEES (3 when consistent); chi-square 95% band {note}."]
    return "\n".join(lines)


def plot(table, methods, path):
    import numpy as np
    from vins_graph.study.plots import pyplot, save_figure
    plt = pyplot()
    labels = list(table)
    fig, axes = plt.subplots(3, 1, figsize=(12, 10), sharex=True)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(labels))
    colors = plt.get_cmap("tab20")           # one colour per method (tab10 repeats after ten)
    for i, m in enumerate(methods):
        for ax, key in zip(axes, ("ate_pos_m", "nees_ori", "nees_pos")):
            vals = [table[label][0].get(m, {}).get(key) for label in labels]
            vals = [np.nan if v is None else v for v in vals]
            ax.bar(x + (i - len(methods) / 2 + 0.5) * width, vals, width, label=m, color=colors(i % 20))
    for ax, title in zip(axes, ("ATE position (m, posyaw)", "NEES orientation", "NEES position")):
        ax.set_ylabel(title)
        ax.grid(axis="y", alpha=0.3)
    lo = min(r["nees_band_lo"] for rows, _ in table.values() for r in rows.values() if r["nees_band_lo"])
    hi = max(r["nees_band_hi"] for rows, _ in table.values() for r in rows.values() if r["nees_band_hi"])
    for ax in axes[1:]:
        ax.axhspan(lo, hi, color="green", alpha=0.1, label="chi2 95% band")
        ax.set_yscale("log")
    axes[0].set_yscale("log")
    axes[-1].set_xticks(x, labels)
    axes[0].legend(ncol=4, fontsize=7)
    fig.suptitle("realistic suite")
    save_figure(fig, path)


def report(args, methods, table, results_checks, wall):
    from vins_graph.study.summary import summary_markdown
    passed = sum(c[2] for c in results_checks)
    lines = ["# Realistic suite", "",
             f"{args.runs} runs x {args.duration:g} s per trajectory, seeds {args.seed}..{args.seed + args.runs - 1}, "
             f"1 px, 100 features per frame, every method from the same drawn initial state; "
             f"wall time {wall / 60:.1f} min with {args.jobs} jobs.", "",
             overview_markdown(table, methods), "", f"## Checks: {passed} of {len(results_checks)} pass", "",
             "| trajectory | check | result | detail |", "|---|---|---|---|"]
    lines += [f"| {t} | {name} | {'pass' if ok else 'FAIL'} | {detail} |" for t, name, ok, detail in results_checks]
    for label, (rows, results) in table.items():
        lines += ["", summary_markdown(results, list(rows.values()), title=label)]
    return "\n".join(lines) + "\n"


def main(argv=None):
    from vins_graph.cli.common import script_main
    return script_main("realistic_suite", lambda a: parse_args(a), _run, argv)


def _run(args):
    from vins_graph.io import write_json, write_text
    start = time.perf_counter()
    methods, studies = run_suite(args)
    table = collect(studies)
    results_checks = checks(table)
    wall = time.perf_counter() - start
    out = Path(args.out)
    text = report(args, methods, table, results_checks, wall)
    write_text(out / "summary.md", text)
    write_json(out / "summary.json", {
        "trajectories": {label: {m: {k: v for k, v in r.items()} for m, r in rows.items()}
                         for label, (rows, _) in table.items()},
        "checks": [{"trajectory": t, "check": c, "pass": bool(ok), "detail": d} for t, c, ok, d in results_checks],
        "wall_s": wall, "runs": args.runs, "seed": args.seed, "duration_s": args.duration})
    if not args.no_plots:
        plot(table, methods, out / "suite.png")
    print(text, end="")
    failed = [c for c in results_checks if not c[2]]
    print(f"realistic_suite: {len(results_checks) - len(failed)} of {len(results_checks)} checks pass; "
          f"{wall / 60:.1f} min; results in {out}")
    return 1 if (failed and args.check) else 0


if __name__ == "__main__":
    sys.exit(main())
