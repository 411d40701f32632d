"""Covariance propagation with SLAM features: O(l) for decoupled errors, O(l^2) for ri (DRI Sec. II-E).

For each variant and number of SLAM features l the filter's own propagation
(``MsckfFilter._propagate_covariance``, which touches only the blocks that change)
is timed on one core, in place, on a state of 15 + 6 x clones + 3 l, as in one
camera interval.  The log-log slope of time against l is fitted for l >= 40: the
decoupled variants move only P_II and P_IX (slope about 1), ri moves every
feature row as well (Phi_fb != 0, slope about 2).  "frame" adds what the rest of
a frame costs at that size: a clone augmentation and one update with 20
observations (40 rows), which is O(n^2) in every variant.

    python scripts/bench_slam_propagation.py [--sizes 0,10,20,40,80,160,320] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread: the benchmark is for one core)

VARIANTS = ["std", "fej", "dri_naive", "dri_fej", "dri_sw", "ri"]
DECOUPLED = ["std", "fej", "dri_naive", "dri_fej", "dri_sw"]


def make_state(name, l, clones, seed=0):
    """A filter with a full clone window, l SLAM features and a random SPD covariance."""
    import numpy as np
    from vins_graph.ekf import MsckfFilter, make_variant
    from vins_graph.ekf.slam import SlamFeature
    from vins_graph.estimators import RunConfig
    from vins_graph.sim import SimConfig, simulate

    ds = simulate(SimConfig(trajectory="circle", duration=0.1 * (clones + 3), seed=seed + 1, max_features=30))
    f = MsckfFilter(ds, RunConfig(init="draw", options={"clones": clones, "slam_features": max(l, 1)}),
                    make_variant(name))
    for t, ids, uv in f.frames[:clones + 1]:
        f.step(t, *f._clean(t, ids, uv))
    f.slam.marginalize(f.slam.ids())
    rng = np.random.default_rng(seed)
    for j in range(l):
        f.slam.features.append(SlamFeature(10**6 + j, rng.normal(size=3) * 4, rng.normal(size=3),
                                           f.clones[-1].id, np.full(3, np.nan)))
    n = 15 + 6 * len(f.clones) + 3 * l
    A = rng.normal(size=(n, n)) / np.sqrt(n)
    f.P = A @ A.T + np.eye(n)
    f.P = 0.5 * (f.P + f.P.T)
    return f


def interval_phi_q(seed=0):
    import numpy as np
    from vins_graph.ekf.imu import ImuNoise, interval
    from vins_graph.io import Calibration
    from vins_graph.lie import SO3

    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 0.1, 41)                # one camera interval at 400 Hz
    gyro = 0.3 * rng.normal(size=(41, 3))
    accel = rng.normal(size=(41, 3)) + [0, 0, 9.81]
    _, _, _, Phi, Q = interval(SO3.exp(rng.normal(size=3)), rng.normal(size=3), rng.normal(size=3),
                               np.zeros(3), np.zeros(3), t, gyro, accel, np.array([0, 0, -9.81]),
                               ImuNoise(Calibration()))
    return Phi, Q


def time_per_call(fn, min_time=0.2, min_calls=5):
    calls, start = 0, time.perf_counter()
    best = float("inf")
    while calls < min_calls or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
        calls += 1
    return best


def slope(ls, ms):
    import numpy as np
    x, y = np.log(ls), np.log(ms)
    return float(np.polyfit(x, y, 1)[0])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="0,10,20,40,80,160,320", help="numbers of SLAM features l")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--clones", type=int, default=11)
    p.add_argument("--json", action="store_true", help="end with one JSON line: slopes and times")
    args = p.parse_args(argv)
    import numpy as np
    from tqdm import tqdm

    sizes = [int(s) for s in args.sizes.split(",") if s]
    variants = [v for v in args.variants.split(",") if v]
    Phi, Q = interval_phi_q()
    prop, frame = {}, {}
    for name in tqdm(variants, desc="variants", disable=not sys.stderr.isatty()):
        prop[name], frame[name] = {}, {}
        for l in sizes:
            f = make_state(name, l, args.clones)
            state = {"P": f.P.copy()}

            def propagate():
                state["P"] = f._propagate_covariance(state["P"], Phi, Q)

            t_prop = time_per_call(propagate)
            rng = np.random.default_rng(1)
            H = rng.normal(size=(40, len(f.P) + 6))
            r = rng.normal(size=40)

            def rest():
                f.P = state["P"].copy()
                f.augment()
                f._gain(H, r)
                f.clones.pop()

            t_rest = time_per_call(rest)
            prop[name][l] = 1e3 * t_prop
            frame[name][l] = 1e3 * (t_prop + t_rest)
    big = [l for l in sizes if l >= 40]
    slopes = {v: slope(big, [prop[v][l] for l in big]) if len(big) >= 2 else None for v in variants}
    print(f"covariance propagation per camera interval, ms (one core, {args.clones} clones; "
          f"'frame' adds a clone and a 40-row update)")
    print(f"{'variant':10s} " + " ".join(f"{'l=' + str(l):>9s}" for l in sizes) + f" {'slope l>=40':>12s}")
    for v in variants:
        print(f"{v:10s} " + " ".join(f"{prop[v][l]:9.3f}" for l in sizes)
              + (f" {slopes[v]:12.2f}" if slopes[v] is not None else ""))
    print(f"{'frame':10s}")
    for v in variants:
        print(f"{v:10s} " + " ".join(f"{frame[v][l]:9.3f}" for l in sizes))
    if args.json:
        print(json.dumps({"slopes": slopes, "ms": prop, "frame_ms": frame}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
