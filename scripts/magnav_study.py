"""Pure magneto-inertial navigation (mi:std, mi:ri): consistency, heading invariance, the uniform field.

For each trajectory (default: circle, then figure8 and sine3d, which the
filter was not developed on), in the ``dipoles`` scene:

1. a Monte-Carlo study of mi:std and mi:ri (20 runs x 60 s): ATE, NEES and the
   chi-square band of the run count; mi:ri's NEES must lie inside it;
2. heading invariance on the first run (Caruso et al., Definition 2): initial
   yaw sigma 0.1 and 30 deg; the invariant filter's estimate must not change
   (1e-6 m), and its yaw sigma must never fall below the 30 deg inflation.
   (It may dip below its initial value by a little: P0's base part, 0.5 deg of
   yaw, is correlated with the velocity through the invariant coordinates and
   shrinks when velocity is observed; at most by that part, 1.4e-4 relative.
   The inflation itself receives no information, since H N = 0 and Phi N = N.)
3. in the ``earth`` scene (grad B = 0) the velocity is not observable: the
   filter must say so (a run.json warning) and its velocity sigma must grow.

    python scripts/magnav_study.py --out magnav_out [--runs 20] [--trajectories circle,figure8,sine3d] [--jobs 2]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread per process)

METHODS = ["mi:std", "mi:ri"]


def heading_check(trajectory, duration, seed):
    import numpy as np
    from vins_graph.estimators import RunConfig, run_method
    from vins_graph.sim import SimConfig, simulate
    ds = simulate(SimConfig(trajectory=trajectory, duration=duration, seed=seed, mag_scene="dipoles"))
    out = {}
    for m in METHODS:
        a, b = (run_method(m, ds, RunConfig(init="draw", init_yaw_sigma_deg=s)).estimate for s in (0.1, 30.0))
        sigma = np.sqrt(b.cov[:, 2, 2])
        out[m] = {"max_position_difference_m": float(np.abs(a.p_GI - b.p_GI).max()),
                  "yaw_sigma_min_over_initial": float(sigma.min() / sigma[0]),
                  "yaw_sigma_min_over_inflation": float(sigma.min() / np.deg2rad(30.0))}
    return out


def uniform_check(trajectory, duration, seed):
    import numpy as np
    from vins_graph.estimators import RunConfig
    from vins_graph.magnav import MagInertialFilter
    from vins_graph.sim import SimConfig, simulate
    out = {}
    for scene in ("earth", "dipoles"):
        ds = simulate(SimConfig(trajectory=trajectory, duration=duration, seed=seed, mag_scene=scene))
        filt = MagInertialFilter(ds, RunConfig(), "ri")
        res = filt.run()
        out[scene] = {"velocity_sigma_end_mps": float(np.sqrt(np.trace(filt.world_covariance()[6:9, 6:9]))),
                      "position_sigma_end_m": float(np.sqrt(np.trace(res.estimate.cov[-1, 3:6, 3:6]))),
                      "warnings": res.info["warnings"]}
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default="magnav_out", help="output folder (one study per trajectory)")
    p.add_argument("--trajectories", default="circle,figure8,sine3d")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--seed", type=int, default=3000)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def main(argv=None):
    from vins_graph.cli.common import script_main
    return script_main("magnav_study", parse_args, _run, argv)


def _run(args):
    from vins_graph.io import write_json
    from vins_graph.study import StudyConfig, run_study
    from vins_graph.study.summary import load_results, summarize
    out = Path(args.out)
    start = time.perf_counter()
    table, heading, uniform, checks = {}, {}, {}, []
    for traj in [t for t in args.trajectories.split(",") if t]:
        config = StudyConfig(trajectory=traj, duration=args.duration, runs=args.runs, seed=args.seed,
                             methods=METHODS, sim_options={"mag_scene": "dipoles"})
        run_study(config, out / traj, jobs=args.jobs, quiet=args.quiet)
        rows = {r["method"]: r for r in summarize(load_results(out / traj))}
        table[traj] = rows
        heading[traj] = heading_check(traj, args.duration, args.seed)
        uniform[traj] = uniform_check(traj, min(args.duration, 30.0), args.seed)
        ri = rows["mi:ri"]
        band = (ri["nees_band_lo"], ri["nees_band_hi"])
        checks += [
            (traj, "mi:ri orientation NEES in the chi2 band", band[0] <= ri["nees_ori"] <= band[1]),
            (traj, "mi:ri position NEES in the chi2 band", band[0] <= ri["nees_pos"] <= band[1]),
            (traj, "mi:ri heading invariant (1e-6 m)", heading[traj]["mi:ri"]["max_position_difference_m"] < 1e-6),
            (traj, "mi:ri yaw sigma never below the initial yaw inflation",
             heading[traj]["mi:ri"]["yaw_sigma_min_over_inflation"] >= 1 - 1e-9),
            (traj, "earth: velocity reported unobservable",
             any("not observable" in w for w in uniform[traj]["earth"]["warnings"])),
            (traj, "earth: velocity sigma grows beyond the dipoles' ",
             uniform[traj]["earth"]["velocity_sigma_end_mps"] > 2 * uniform[traj]["dipoles"]["velocity_sigma_end_mps"]),
        ]
    wall = time.perf_counter() - start
    lines = [f"## Magneto-inertial navigation, {args.runs} runs x {args.duration:g} s, dipoles scene, "
             f"seeds {args.seed}..{args.seed + args.runs - 1}", "",
             "| trajectory | method | ATE deg | ATE m | NEES ori | NEES pos | chi2 band | heading diff (m) | "
             "yaw sigma min/initial |", "|---|---|---|---|---|---|---|---|---|"]
    for traj, rows in table.items():
        for m, r in rows.items():
            h = heading[traj][m]
            lines.append(f"| {traj} | `{m}` | {r['ate_ori_deg']:.3f} | {r['ate_pos_m']:.3f} | {r['nees_ori']:.2f} | "
                         f"{r['nees_pos']:.2f} | [{r['nees_band_lo']:.2f}, {r['nees_band_hi']:.2f}] | "
                         f"{h['max_position_difference_m']:.2g} | {h['yaw_sigma_min_over_initial']:.4f} |")
    lines += ["", "Uniform field (`earth`, mi:ri, 30 s): velocity sigma at the end, against `dipoles`:", ""]
    for traj, u in uniform.items():
        lines.append(f"- {traj}: {u['earth']['velocity_sigma_end_mps']:.3f} m/s (dipoles "
                     f"{u['dipoles']['velocity_sigma_end_mps']:.3f}); position sigma "
                     f"{u['earth']['position_sigma_end_m']:.2f} m (dipoles {u['dipoles']['position_sigma_end_m']:.3f})")
    lines += ["", f"{sum(c[2] for c in checks)} of {len(checks)} checks pass; wall time {wall / 60:.1f} min", ""]
    lines += [f"- [{'x' if ok else ' '}] {traj}: {what}" for traj, what, ok in checks]
    text = "\n".join(lines) + "\n"
    print(text)
    write_json(out / "magnav.json", {"table": table, "heading": heading, "uniform": uniform,
                                     "checks": [list(c) for c in checks], "wall_s": wall})
    (out / "report.md").write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
