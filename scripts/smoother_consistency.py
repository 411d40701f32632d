"""Monte-Carlo consistency of the smoothers (issue 4, must-show 5).

N runs of the circle at 1 px, each with its own noise seed and initial-state
draw; every method sees the same dataset and initial state per run.  Prints the
mean ATE (posyaw, deg / m) and the time-averaged NEES (orientation, position)
per method and writes them as JSON.

    python scripts/smoother_consistency.py --runs 20 --duration 60 --out smoother_consistency.json

``--heading`` instead runs the heading-invariance check (must-show 3): the same
data from the same initial estimate with an initial yaw sigma of 0.1 and 30
degrees; prints the largest position difference per method.  ``--nullspace``
runs the nullspace-energy check (must-show 2) with an initial prior that has no
information along the four unobservable directions.
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread, before numpy: reproducible rounding)

import numpy as np  # noqa: E402

METHODS = ["smoother:std", "smoother:fej", "smoother:fejt", "smoother:oc", "smoother:invariant", "gtsam:batch", "gtsam:isam2",
           "ekf:std", "ekf:fej", "ekf:oc", "ekf:ri", "ekf:ideal"]


def main(argv=None):
    from vins_graph.errors import VinsGraphError
    from vins_graph.estimators import RunConfig, available_methods, resolve_initial, run_method
    from vins_graph.eval.evaluate import evaluate
    from vins_graph.io import Estimate, write_json
    from vins_graph.sim import SimConfig, simulate

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--out", default=None, help="JSON output file")
    ap.add_argument("--heading", action="store_true", help="heading-invariance check instead of Monte Carlo")
    ap.add_argument("--nullspace", action="store_true", help="nullspace-energy check instead of Monte Carlo")
    args = ap.parse_args(argv)
    known = set(available_methods())
    methods = [m for m in args.methods.split(",") if m in known]
    if args.heading:
        return heading(methods, args.duration, args.out)
    if args.nullspace:
        return nullspace(methods, args.duration, args.out)
    rows = {m: [] for m in methods}
    for seed in range(1, args.runs + 1):
        ds = simulate(SimConfig(trajectory="circle", duration=args.duration, seed=seed, pixel_noise_px=1.0))
        gt = Estimate.from_groundtruth(ds.groundtruth)
        init = resolve_initial(ds, RunConfig(init="draw"))
        for m in methods:
            try:
                est = run_method(m, ds, RunConfig(initial=init)).estimate
            except VinsGraphError as exc:
                print(f"seed {seed} {m:20s} failed: {' '.join(str(exc).split()[:16])}", flush=True)
                rows[m].append([np.nan] * 4)
                continue
            r = evaluate(est, gt, align="posyaw")
            rows[m].append([r.ate_deg, r.ate_m, r.nees_ori, r.nees_pos])
            print(f"seed {seed} {m:20s} ATE {r.ate_deg:.3f} deg {r.ate_m:.3f} m  NEES ori {r.nees_ori:.2f} "
                  f"pos {r.nees_pos:.2f}", flush=True)
    summary = {}
    print(f"\n{'method':20s} {'ATE deg':>8s} {'ATE m':>8s} {'NEES ori':>9s} {'NEES pos':>9s}")
    for m in methods:
        a = np.array(rows[m], dtype=float)
        mean = np.nanmean(a, axis=0)
        summary[m] = dict(zip(["ate_deg", "ate_m", "nees_ori", "nees_pos"], map(float, mean)))
        print(f"{m:20s} {mean[0]:8.3f} {mean[1]:8.3f} {mean[2]:9.2f} {mean[3]:9.2f}")
    if args.out:
        write_json(args.out, {"runs": args.runs, "duration_s": args.duration, "summary": summary})
    return 0


def nullspace(methods, duration, out=None, seed=1):
    """Nullspace energy (x, y, z, yaw) of the final window, initial prior without nullspace information."""
    from vins_graph.errors import VinsGraphError
    from vins_graph.estimators import RunConfig, resolve_initial
    from vins_graph.io import write_json
    from vins_graph.sim import SimConfig, simulate
    from vins_graph.smoother.baselines import GtsamFixedLag
    from vins_graph.smoother.problem import Options
    from vins_graph.smoother.window import FixedLagSmoother

    ds = simulate(SimConfig(trajectory="circle", duration=duration, seed=seed, pixel_noise_px=1.0))
    init = resolve_initial(ds, RunConfig(init="draw"))
    opts = Options(nullspace_free_prior=True)
    result, failed = {}, {}
    for m in methods:
        family, _, variant = m.partition(":")
        if family == "smoother":
            cls = FixedLagSmoother
        elif m == "gtsam:batch":
            cls = GtsamFixedLag
        else:
            continue
        try:
            e = cls(ds, init, variant, opts).run().nullspace_energy()
        except VinsGraphError as exc:
            # Without information along the nullspace a mode that gains spurious information there can
            # drift until its window no longer fits the features: that is a result, not a crash.
            failed[m] = str(exc)
            print(f"{m:20s} failed: {' '.join(str(exc).split()[:24])}", flush=True)
            continue
        result[m] = e.tolist()
        print(f"{m:20s} nullspace energy x {e[0]:.2e} y {e[1]:.2e} z {e[2]:.2e} yaw {e[3]:.2e}", flush=True)
    if out:
        write_json(out, {"duration_s": duration, "nullspace_energy_xyz_yaw": result, "failed": failed})
    return 0


def heading(methods, duration, out=None, seed=1):
    """Max position difference between yaw sigma 0.1 and 30 deg runs from the same initial estimate."""
    from vins_graph.errors import VinsGraphError
    from vins_graph.estimators import RunConfig, resolve_initial, run_method
    from vins_graph.io import write_json
    from vins_graph.sim import SimConfig, simulate

    ds = simulate(SimConfig(trajectory="circle", duration=duration, seed=seed, pixel_noise_px=1.0))
    inits = [resolve_initial(ds, RunConfig(init="draw", init_yaw_sigma_deg=s)) for s in (0.1, 30.0)]
    result = {}
    for m in methods:
        try:
            a, b = (run_method(m, ds, RunConfig(initial=i)).estimate for i in inits)
        except VinsGraphError as exc:
            print(f"{m:20s} failed: {' '.join(str(exc).split()[:16])}", flush=True)
            continue
        d = float(np.linalg.norm(a.p_GI - b.p_GI, axis=1).max())
        result[m] = d
        print(f"{m:20s} max |p(0.1 deg) - p(30 deg)| = {d:.3g} m over {duration:g} s", flush=True)
    if out:
        write_json(out, {"duration_s": duration, "heading_difference_m": result})
    return 0


if __name__ == "__main__":
    sys.exit(main())
