"""Speed of the smoothers on one factor stream (issue 4, must-show 6).

Runs ``smoother:*`` and the GTSAM baselines one after the other in this
process on the same data, the simulated circle (default; ~100 features per
frame) or, with ``--data euroc``, EuRoC V1_01_easy, at the estimators'
default lag (``--lag N`` keyframes to change it), and
prints the real-time factor, the mean wall time per keyframe (build /
optimize / marginalize) and the ratios against gtsam:batch and gtsam:isam2.
``--profile METHOD`` adds a cProfile summary of that method's (first) run,
which with ``--repeat`` is left out of its statistics.
``--repeat N`` runs every method N times, interleaved, and takes the ratios
from each method's best run (as timeit does: the time of one run varies by
10-50 % on a shared machine, and a busy spell only ever adds time).

    python scripts/bench_smoother.py --duration 60
    python scripts/bench_smoother.py --data euroc --repeat 3
"""
import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread: the benchmark is on one core)


def run_one(m, ds, init, args, profile, label):
    """One run of method m; prints its line and returns its mean wall time per keyframe (ms)."""
    from vins_graph.errors import VinsGraphError
    from vins_graph.estimators import RunConfig, run_method
    # on EuRoC the table's settings (gtsam:isam2 only runs there with gtsam marginalizing the smart
    # factors itself; with the views dropped it stops at keyframe 95)
    if args.data == "euroc":
        from euroc_table import method_options as euroc_options
        options = euroc_options(m, args.lag)
    else:
        options = {"lag": args.lag} if args.lag else {}
    cfg = RunConfig(initial=init, options=options)
    prof = cProfile.Profile() if profile else None
    start = time.perf_counter()
    if prof:
        prof.enable()
    try:
        r = run_method(m, ds, cfg)
    except VinsGraphError as exc:
        print(f"{label:20s} failed: {' '.join(str(exc).split())}", flush=True)
        return None
    finally:
        if prof:
            prof.disable()
    wall = time.perf_counter() - start
    tm = r.info["timing"]
    print(f"{label:20s} RTF {args.duration / wall:6.2f}x  per keyframe {tm['per_keyframe_mean_ms']:7.2f} ms "
          f"(build {tm['build']['mean_ms']:.2f}, optimize {tm['optimize']['mean_ms']:.2f}, "
          f"marginalize {tm['marginalize']['mean_ms']:.2f})", flush=True)
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats(args.profile_sort).print_stats(args.profile_lines)
        print(s.getvalue())
    return tm["per_keyframe_mean_ms"]


def main(argv=None):
    from vins_graph.estimators import RunConfig, resolve_initial, split_method_list
    from vins_graph.sim import SimConfig, simulate

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--lag", type=int, default=None, help="lag in keyframes (default: the estimators' lag_s)")
    ap.add_argument("--methods", default="smoother:std,smoother:fej,smoother:fejt,smoother:oc,smoother:invariant,gtsam:batch,gtsam:isam2")
    ap.add_argument("--profile", default=None, help="method to profile")
    ap.add_argument("--profile-sort", default="tottime", help="cProfile sort key (tottime, cumtime)")
    ap.add_argument("--profile-lines", type=int, default=15, help="lines of the profile to print")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs of every method, interleaved; the ratios use each method's best run (default 1)")
    ap.add_argument("--data", choices=("circle", "euroc"), default="circle",
                    help="the simulated circle (seed 1), or the built-in 30 s of EuRoC V1_01_easy from its "
                         "static initialization at 5 s, where gtsam:isam2 runs (it stops on the circle)")
    args = ap.parse_args(argv)
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    if args.data == "euroc":
        from vins_graph.io.eqvio import load_builtin
        from vins_graph.static_init import static_initialization
        ds = load_builtin(duration=min(args.duration, 30.0))
        init = static_initialization(ds)
        args.duration = float(ds.imu.t[-1] - init.t)
    else:
        ds = simulate(SimConfig(trajectory="circle", duration=args.duration, seed=1, max_features=100))
        init = resolve_initial(ds, RunConfig(init="draw"))
    times = {}                           # method -> ms per keyframe of each counted run
    methods = split_method_list(args.methods)
    for rep in range(args.repeat):
        # interleaved repeats: a slow spell of the machine then costs every method alike
        for m in methods:
            if rep and m not in times:
                continue                 # failed the first time
            profiled = m == args.profile and rep == 0
            ms = run_one(m, ds, init, args, profile=profiled,
                         label=m if args.repeat == 1 else f"{m} [{rep + 1}/{args.repeat}]")
            if ms is None:
                continue
            times.setdefault(m, [])
            if not (profiled and args.repeat > 1):      # the profiler's overhead stays out of the statistics
                times[m].append(ms)
    # the least disturbed run of each method (as timeit does): a busy spell of the machine only ever
    # adds time
    per_kf = {m: min(v) for m, v in times.items() if v}
    if args.repeat > 1:
        for m, best in per_kf.items():
            print(f"{m:20s} best per keyframe {best:7.2f} ms, median {np.median(times[m]):7.2f} ms over "
                  f"{len(times[m])} runs")
    for base in ("gtsam:batch", "gtsam:isam2"):
        if base in per_kf:
            for m, v in per_kf.items():
                if m.startswith("smoother:"):
                    print(f"{m} / {base}: {v / per_kf[base]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
