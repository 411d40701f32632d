"""Monte-Carlo consistency of the MSCKF variants (issue 3, must-show 4).

Each run simulates the circle with its own seed (IMU noise, pixel noise and
initial-state draw all follow the seed), runs every variant from the same
initial estimate and evaluates it against the ground truth: ATE after posyaw
alignment, and the time-averaged NEES of orientation and position (3 DoF each;
a consistent filter gives 3).  The table shows the mean over runs.

    python scripts/ekf_consistency.py --runs 20 --duration 60 --jobs 2
    python scripts/ekf_consistency.py --runs 4 --duration 30 --variants fej,fej2 --sim camera_facing=outward
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread per process)

VARIANTS = ("std", "fej", "fejt", "fej2", "oc", "ri", "ideal")


def one_run(seed, duration, variants, pixel_noise_px, yaw_sigma_deg, trajectory, options, sim_options=()):
    from vins_graph.errors import DivergenceError
    from vins_graph.estimators import RunConfig, run_method
    from vins_graph.eval import evaluate
    from vins_graph.io import Estimate
    from vins_graph.sim import SimConfig, simulate

    ds = simulate(SimConfig(trajectory=trajectory, duration=duration, seed=seed, pixel_noise_px=pixel_noise_px,
                            max_features=100, imu_noise=True, **dict(sim_options)))
    gt = Estimate.from_groundtruth(ds.groundtruth)
    out = {}
    for v in variants:
        try:
            res = run_method(f"ekf:{v}", ds, RunConfig(init="draw", init_yaw_sigma_deg=yaw_sigma_deg,
                                                        options=dict(options)))
        except DivergenceError as exc:
            out[v] = {"diverged": str(exc)}
            continue
        ev = evaluate(res.estimate, gt, align="posyaw")
        out[v] = {"ate_m": ev.ate_m, "ate_deg": ev.ate_deg, "nees_ori": ev.nees_ori, "nees_pos": ev.nees_pos,
                  "rtf": res.info.get("real_time_factor")}
    return seed, out


def summarize(results, variants):
    import numpy as np
    rows = {}
    for v in variants:
        ok = [r[v] for r in results if "diverged" not in r[v]]
        rows[v] = {k: float(np.mean([o[k] for o in ok])) if ok else float("nan")
                   for k in ("ate_m", "ate_deg", "nees_ori", "nees_pos", "rtf")}
        rows[v]["runs"] = len(ok)
        rows[v]["diverged"] = len(results) - len(ok)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--duration", type=float, default=60.0, help="seconds of simulated circle per run")
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--seed0", type=int, default=1, help="seeds are seed0 .. seed0+runs-1")
    p.add_argument("--pixel-noise-px", type=float, default=1.0)
    p.add_argument("--init-yaw-sigma-deg", type=float, default=1.0)
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="ekf option, repeatable (e.g. clones=5)")
    p.add_argument("--sim", action="append", metavar="KEY=VALUE",
                   help="simulator setting, repeatable (e.g. camera_facing=outward)")
    p.add_argument("--out", help="write the per-run numbers and the summary as JSON")
    args = p.parse_args(argv)
    from vins_graph.cli.common import parse_options
    options = parse_options(args.set)
    sim_options = parse_options(args.sim)
    from dataclasses import fields
    from vins_graph.sim import SimConfig
    known = {f.name for f in fields(SimConfig)} - {"trajectory", "duration", "seed", "pixel_noise_px",
                                                   "max_features", "imu_noise"}
    unknown = sorted(set(sim_options) - known)
    if unknown:
        p.error(f"unknown --sim setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    variants = [v for v in args.variants.split(",") if v]
    seeds = range(args.seed0, args.seed0 + args.runs)
    jobs = (seeds, [args.duration] * args.runs, [variants] * args.runs, [args.pixel_noise_px] * args.runs,
            [args.init_yaw_sigma_deg] * args.runs, [args.trajectory] * args.runs, [options] * args.runs,
            [sim_options] * args.runs)
    from vins_graph.study.reproduce import map_jobs
    results = dict(map_jobs(one_run, list(zip(*jobs)), args.jobs))
    ordered = [results[s] for s in seeds]
    summary = summarize(ordered, variants)
    settings = "".join(f", {k}={v}" for k, v in {**sim_options, **options}.items())
    print(f"{args.runs} runs, {args.duration:g} s {args.trajectory}, {args.pixel_noise_px:g} px, "
          f"sigma_yaw {args.init_yaw_sigma_deg:g} deg{settings} "
          f"(NEES: 3 DoF, consistent = 3)")
    print(f"{'variant':8s} {'ATE m':>8s} {'ATE deg':>8s} {'NEES ori':>9s} {'NEES pos':>9s} {'RTF':>6s} diverged")
    for v, r in summary.items():
        print(f"{v:8s} {r['ate_m']:8.4f} {r['ate_deg']:8.4f} {r['nees_ori']:9.3f} {r['nees_pos']:9.3f} "
              f"{r['rtf']:6.1f} {r['diverged']}")
    if args.out:
        from vins_graph.io import write_json
        write_json(args.out, {"args": vars(args), "summary": summary,
                              "runs": {str(s): results[s] for s in seeds}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
