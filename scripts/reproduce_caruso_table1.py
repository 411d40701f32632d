"""Caruso et al. (CDC 2019) Table I: final drift of the MI-MSCKF variants at a small and a large initial heading sigma.

Five analogues of the paper's Traj1-5 (its real recordings are not public):
the built-in ``circle``, ``figure8`` and ``sine3d`` (60 s) and the
``udel_gore`` and ``euroc_V1_01_easy`` trajectory files (whole), each in the
simulated ``dipoles`` scene.  Every filter starts at the true state (so at
the true heading) with an initial heading sigma of 0.1 deg, and again of
30 deg (the paper's LCOV rows).  Reported: the final translational drift
(% of the path length) and the final angular drift (deg), unaligned.

Checked (the issue's must-shows):

* for ``mvins:ri`` (and ``mvins:oc`` once registered) the LCOV rows equal the
  normal rows to 1e-6;
* for ``mvins:std`` the LCOV angular drift is larger on most trajectories;
* ``smoother:invariant`` with the magnetometer has an ATE no larger than
  ``mvins:ri``'s on every trajectory (at the small sigma), and its LCOV run
  ends within 1 mm of the normal one.

The paper's numbers (data/caruso_mimsckf_table1.csv) are printed beside
ours; they come from other trajectories and sensors, so only their pattern
compares.  The paper also finds RI no better than MI-MSCKF at the small sigma.

Then Fig. 4's analogue: ``--fig4-runs`` runs (10) of Traj1 at the small
sigma, seeds SEED..; the final-time NEES of position and heading averaged
over the runs, and the spread of the final positions (the paper: RI slightly
more consistent than OC, std's final positions more scattered).

    python scripts/reproduce_caruso_table1.py --out caruso_table1 [--trajectories ...] [--jobs 2]
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread per process)
from vins_graph.study.reproduce import map_jobs, simulated  # noqa: E402

TRAJECTORIES = ("circle", "figure8", "sine3d", "udel_gore", "euroc_V1_01_easy")
METHODS = ("mvins:std", "mvins:ri", "mvins:oc", "smoother:invariant[magnetometer=true]")
SMOOTHER = "smoother:invariant[magnetometer=true]"
PAPER_FILTERS = {"mvins:std": "mi-msckf", "mvins:ri": "ri-mi-msckf", "mvins:oc": "oc-mi-msckf"}
SIGMAS = (0.1, 30.0)
PUBLISHED = REPO / "data" / "caruso_mimsckf_table1.csv"
DEFAULT_DIR = REPO.parent / "shared" / "data" / "trajectories"


def one_run(label, spec, duration, seed, method, sigma):
    import numpy as np
    from vins_graph.estimators import RunConfig, run_method
    from vins_graph.eval.metrics import path_length
    ds = simulated(trajectory=spec, duration=duration, seed=seed, mag_scene="dipoles")
    est = run_method(method, ds, RunConfig(init="truth", init_yaw_sigma_deg=sigma)).estimate
    gt = ds.groundtruth.at(est.t)
    from scipy.spatial.transform import Rotation
    from vins_graph.eval.evaluate import evaluate
    ev = evaluate(est, ds.groundtruth)
    R_err = Rotation.from_quat(gt.q_GI[-1]) * Rotation.from_quat(est.q_GI[-1]).inv()
    length = float(path_length(gt.p_GI)[-1])
    return {"trajectory": label, "method": method, "sigma_deg": sigma, "path_m": length,
            "duration_s": float(est.t[-1] - est.t[0]),
            "drift_pct": float(100 * np.linalg.norm(est.p_GI[-1] - gt.p_GI[-1]) / length),
            "drift_deg": float(np.degrees(R_err.magnitude())), "p_end": est.p_GI[-1].tolist(),
            "ate_m": ev.ate_m, "ate_deg": ev.ate_deg}


def fig4_run(spec, duration, seed, method, sigma):
    """Final-time errors and covariance of one run (Fig. 4)."""
    import numpy as np
    from vins_graph.estimators import RunConfig, run_method
    from vins_graph.eval.metrics import pose_errors
    from scipy.spatial.transform import Rotation
    ds = simulated(trajectory=spec, duration=duration, seed=seed, mag_scene="dipoles")
    est = run_method(method, ds, RunConfig(init="truth", init_yaw_sigma_deg=sigma)).estimate
    gt = ds.groundtruth.at(est.t[-1:])
    theta, dp = pose_errors(Rotation.from_quat(gt.q_GI), gt.p_GI, Rotation.from_quat(est.q_GI[-1:]), est.p_GI[-1:])
    P = est.cov[-1]
    return {"method": method, "seed": seed, "p_end": est.p_GI[-1].tolist(),
            "nees_pos": float(dp[0] @ np.linalg.solve(P[3:6, 3:6], dp[0])),
            "nees_heading": float(theta[0, 2] ** 2 / P[2, 2])}


def fig4(label, spec, duration, seed, methods, runs, jobs):
    """Caruso Fig. 4: ``runs`` runs of Traj1 at the small sigma; final NEES and the final positions' spread."""
    import numpy as np
    methods = [m for m in methods if m != SMOOTHER]
    tasks = [(spec, duration, seed + i, m, SIGMAS[0]) for i in range(runs) for m in methods]   # a seed's together
    rows = map_jobs(fig4_run, tasks, jobs)
    out = {}
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        ends = np.array([r["p_end"] for r in mine])
        out[m] = {"nees_pos_final": float(np.mean([r["nees_pos"] for r in mine])),
                  "nees_heading_final": float(np.mean([r["nees_heading"] for r in mine])),
                  "final_position_spread_m": float(np.sqrt(np.trace(np.cov(ends.T))))}
    lines = [f"### Fig. 4 analogue: {runs} runs of Traj1 ({label}), initial heading sigma {SIGMAS[0]:g} deg", "",
             "| filter | final NEES position (3 dof) | final NEES heading (1 dof) | spread of the final positions (m) |",
             "|---|---|---|---|"]
    lines += [f"| `{m}` | {v['nees_pos_final']:.2f} | {v['nees_heading_final']:.2f} | {v['final_position_spread_m']:.3f} |"
              for m, v in out.items()]
    return out, lines


def read_published(path=PUBLISHED):
    rows = [r for r in csv.reader(line for line in path.read_text().splitlines() if not line.startswith("#"))]
    head, body = rows[0], rows[1:]
    out = {}
    for r in body:
        d = dict(zip(head, r))
        out[(d["filter"], d["lcov"] == "1")] = [(float(d[f"traj{i}_pct"]), float(d[f"traj{i}_deg"]))
                                                for i in range(1, 6)]
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default="caruso_table1")
    p.add_argument("--trajectories", default=",".join(TRAJECTORIES),
                   help="built-in names, names of files in --trajectory-dir, or paths (Traj1-5 in this order)")
    p.add_argument("--trajectory-dir", default=str(DEFAULT_DIR))
    p.add_argument("--duration", type=float, default=60.0, help="seconds of the built-ins (files run whole)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--fig4-runs", type=int, default=10, help="runs of the Fig. 4 analogue (0: skip it)")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def main(argv=None):
    from vins_graph.cli.common import script_main
    return script_main("reproduce_caruso_table1", parse_args, _run, argv)


def _run(args):
    import numpy as np
    from vins_graph.estimators import split_method_list, split_registered
    from vins_graph.io import write_json
    from vins_graph.study.reproduce import BUILTIN_TRAJECTORIES, resolve_trajectories
    trajectories = resolve_trajectories(args.trajectories, args.trajectory_dir)
    methods, missing = split_registered(split_method_list(args.methods))
    jobs = [(label, spec, args.duration if label in BUILTIN_TRAJECTORIES else None, args.seed, m, s)
            for label, spec in trajectories for m in methods for s in SIGMAS]
    rows = map_jobs(one_run, jobs, args.jobs)
    res = {(r["trajectory"], r["method"], r["sigma_deg"]): r for r in rows}
    published = read_published()
    labels = [lab for lab, _ in trajectories]
    lines = ["## Caruso Table I analogue: final drift, % of path length / deg, unaligned, dipoles scene, "
             f"seed {args.seed}", "",
             "| filter | " + " | ".join(f"Traj{i + 1} {lab} ({res[(lab, methods[0], SIGMAS[0])]['path_m']:.0f} m)"
                                       for i, lab in enumerate(labels)) + " |",
             "|---|" + "---|" * len(labels)]
    for m in methods:
        for s in SIGMAS:
            name = f"`{m}`".replace("[magnetometer=true]", " + magnetometer") + (" LCOV" if s > 1 else "")
            cells = [f"{res[(lab, m, s)]['drift_pct']:.3f} / {res[(lab, m, s)]['drift_deg']:.3f}" for lab in labels]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
            paper = published.get((PAPER_FILTERS.get(m), s > 1))
            if paper:
                lines.append(f"| paper {PAPER_FILTERS[m]}" + (" LCOV" if s > 1 else "") + " | "
                             + " | ".join(f"{a:.2f} / {b:.2f}" for a, b in paper[:len(labels)]) + " |")
    checks = []
    if SMOOTHER in methods and "mvins:ri" in methods:
        wins = [lab for lab in labels
                if res[(lab, SMOOTHER, SIGMAS[0])]["ate_m"] <= res[(lab, "mvins:ri", SIGMAS[0])]["ate_m"]]
        lines += ["", "ATE (m, posyaw-aligned) at the small sigma: " + ", ".join(
            f"{lab} smoother {res[(lab, SMOOTHER, SIGMAS[0])]['ate_m']:.3f} / mvins:ri "
            f"{res[(lab, 'mvins:ri', SIGMAS[0])]['ate_m']:.3f}" for lab in labels)]
        checks.append((SMOOTHER, f"ATE <= mvins:ri's on {len(wins)} of {len(labels)} trajectories",
                       len(wins) == len(labels)))
    for m in methods:
        if m == SMOOTHER:
            diff = max(float(np.abs(np.subtract(res[(lab, m, SIGMAS[1])]["p_end"], res[(lab, m, SIGMAS[0])]["p_end"]))
                             .max()) for lab in labels)
            checks.append((m, f"LCOV final position within 1 mm of the normal one ({diff:.2g} m)", diff < 1e-3))
        elif m.endswith(":std"):
            larger = sum(res[(lab, m, SIGMAS[1])]["drift_deg"] > res[(lab, m, SIGMAS[0])]["drift_deg"]
                         for lab in labels)
            checks.append((m, f"LCOV angular drift larger on most trajectories ({larger} of {len(labels)})",
                           larger > len(labels) / 2))
        else:
            diff = max(float(np.abs(np.subtract(res[(lab, m, SIGMAS[1])]["p_end"], res[(lab, m, SIGMAS[0])]["p_end"]))
                             .max()) for lab in labels)
            ddeg = max(abs(res[(lab, m, SIGMAS[1])]["drift_deg"] - res[(lab, m, SIGMAS[0])]["drift_deg"])
                       for lab in labels)
            checks.append((m, f"LCOV rows equal the normal rows to 1e-6 (final position {diff:.2g} m, "
                              f"angle {ddeg:.2g} deg)", diff < 1e-6 and ddeg < 1e-6))
    lines += ["", f"{sum(c[2] for c in checks)} of {len(checks)} checks pass"]
    lines += [f"- [{'x' if ok else ' '}] {m}: {what}" for m, what, ok in checks]
    if missing:
        lines.append(f"not registered here (skipped): {', '.join(missing)}")
    lines.append("Ours: simulated trajectories, 8-sensor array in a simulated field, no calibration online; the "
                 "paper's: real recordings.  Compare the pattern, not the values.")
    fig4_out = None
    if args.fig4_runs > 0:
        label, spec = trajectories[0]
        fig4_out, fig4_lines = fig4(label, spec, args.duration if label in BUILTIN_TRAJECTORIES else None,
                                    args.seed, methods, args.fig4_runs, args.jobs)
        lines += ["", *fig4_lines]
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(text)
    write_json(out / "table1.json", {"rows": rows, "checks": [list(c) for c in checks], "fig4": fig4_out})
    return 0


if __name__ == "__main__":
    sys.exit(main())
