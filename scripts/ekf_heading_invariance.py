"""Heading invariance of the EKF variants (Caruso et al., Definition 2), with or without SLAM features.

For each variant: the same data and initial estimate with an initial yaw sigma of
0.1 and 30 degrees; an invariant filter's estimate does not depend on it (the
largest position difference is rounding).  Then the yaw sigma at an initial 10
degrees: for a consistent filter it never falls below its initial value (yaw is
unobservable; only gyro noise makes it grow).

    python scripts/ekf_heading_invariance.py [--duration 60] [--set slam_features=20] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread per process)
from vins_graph.study.reproduce import map_jobs  # noqa: E402

VARIANTS = ("std", "fej", "fejt", "fej2", "oc", "ri", "dri_naive", "dri_fej", "dri_sw", "dli_naive", "dli_fej")


def one_variant(name, duration, seed, options, trajectory):
    import numpy as np
    from vins_graph.estimators import RunConfig, run_method
    from vins_graph.sim import SimConfig, simulate

    ds = simulate(SimConfig(trajectory=trajectory, duration=duration, seed=seed))
    runs = {s: run_method(f"ekf:{name}", ds, RunConfig(init="draw", init_yaw_sigma_deg=s, options=dict(options)))
            for s in (0.1, 30.0, 10.0)}
    a, b = runs[0.1].estimate, runs[30.0].estimate
    sigma = np.sqrt(runs[10.0].estimate.cov[:, 2, 2])
    return {"variant": name, "max_position_difference_m": float(np.abs(a.p_GI - b.p_GI).max()),
            "yaw_sigma_min_over_initial": float(sigma.min() / sigma[0]),
            "slam_initialized": runs[10.0].info["counters"].get("slam_initialized", 0)}


def main(argv=None):
    from vins_graph.cli.common import parse_options
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="ekf option, e.g. slam_features=20")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--json", default=None, help="write the rows as JSON")
    args = p.parse_args(argv)
    options = parse_options(args.set)
    names = [v for v in args.variants.split(",") if v]
    jobs = [(n, args.duration, args.seed, options, args.trajectory) for n in names]
    rows = map_jobs(one_variant, jobs, args.jobs)
    opts = ", ".join(f"{k}={v}" for k, v in options.items()) or "MSCKF only"
    print(f"{args.trajectory} {args.duration:g} s, seed {args.seed}, {opts}")
    print(f"{'variant':10s} {'max |p(0.1 deg) - p(30 deg)| m':>31s} {'min yaw sigma / initial (10 deg)':>33s}")
    for r in rows:
        print(f"{r['variant']:10s} {r['max_position_difference_m']:31.3g} {r['yaw_sigma_min_over_initial']:33.6f}")
    if args.json:
        from vins_graph.io.atomic import write_json
        write_json(args.json, {"options": options, "duration": args.duration, "seed": args.seed, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
