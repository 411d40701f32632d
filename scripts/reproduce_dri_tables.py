#!/usr/bin/env python3
"""Reproduce the DRI-VINS simulation tables (Yang et al., RA-L 2022, Tables II and III).

Runs the paper's Table I setup on its own trajectory (udel_gore, read from
``../shared/data/trajectories/udel_gore.txt`` beside the repository or from
``--trajectory FILE``; the file is GPL-3.0 data from OpenVINS and is never
copied here) at 1 px and 3 px, one Monte-Carlo study per pixel noise, and
prints our Table II (ATE) and Table III (NEES) next to the published numbers
of ``data/dri_vins_published.csv`` for the methods we have, then the paper's
claims checked on our numbers (CHECKS below), without tuning.

    python scripts/reproduce_dri_tables.py --out dri_out [--runs 50] [--jobs 2]

Table I settings used: IMU 400 Hz, camera 10 Hz, 100 features per frame,
40 SLAM features, 11 clones, pixel noise 1 and 3 px, gyro/accel white noise
1.6968e-04 / 2.0e-03, gyro bias random walk 1.9393e-04 (as Table I prints it,
ten times the simulator's default), accel bias random walk 3.0e-03.  What
differs from the paper is printed with the tables (DIFFERENCES below).
"""
import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vins_graph import _threads  # noqa: E402,F401  (one BLAS thread per process)

DEFAULT_TRAJECTORY = REPO.parent / "shared" / "data" / "trajectories" / "udel_gore.txt"
PUBLISHED = REPO / "data" / "dri_vins_published.csv"
PAPER_METHODS = ["ekf:dli_fej", "ekf:dri_fej", "ekf:dri_sw", "ekf:fej", "ekf:dli_naive", "ekf:dri_naive",
                 "ekf:std"]
CONSISTENT = ["ekf:dli_fej", "ekf:dri_fej", "ekf:dri_sw", "ekf:fej"]
NAIVE = ["ekf:dli_naive", "ekf:dri_naive", "ekf:std"]
TABLE_I = {
    "sim": {"imu_rate_hz": 400.0, "camera_rate_hz": 10.0, "gyro_noise_density": 1.6968e-04,
            "accel_noise_density": 2.0e-03, "gyro_random_walk": 1.9393e-04, "accel_random_walk": 3.0e-03},
    "max_features": 100,
    "options": {"ekf.clones": 11},
    "slam_features": 40,
}
ATE_TOLERANCE = 0.35
DIFFERENCES = [
    "The paper calibrates the camera extrinsics, intrinsics and time offset online; we use the known "
    "calibration.",
    "The paper averages 50 runs; we average --runs runs (given below).",
    "The paper uses g = 9.8 m/s^2; our simulator and estimators use 9.81 m/s^2.",
    "Table III's NEES is on the paper's sim_rpng trajectory, which we do not have; our NEES is on the "
    "trajectory run here (udel_gore by default), so the NEES comparison is of magnitude, not of value.",
    "Every run starts from an initial state drawn from P0 (vins_graph.initial: 0.5 deg per rotation axis "
    "plus --init-yaw-sigma-deg in yaw, 2 cm, 5 cm/s, and bias errors), the same for every method; "
    "--init truth starts at the ground truth instead.",
    "Our simulator generates its own landmarks and feature tracks (and initial-state draw), so single "
    "runs are not comparable; only the statistics are.",
]


def parse_args(argv=None):
    from vins_graph.cli.montecarlo import parse_methods
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--trajectory", default=str(DEFAULT_TRAJECTORY), help="trajectory file (TUM format)")
    p.add_argument("--out", default="dri_out", help="output folder (one study per pixel noise)")
    p.add_argument("--runs", type=int, default=50, help="runs per study (the paper: 50)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds per run (default: the whole trajectory file)")
    p.add_argument("--pixel-noise", type=float, nargs="+", default=[1.0, 3.0], metavar="PX")
    p.add_argument("--methods", default=",".join(PAPER_METHODS), type=parse_methods,
                   help="methods; the paper's std/fej are compared with ekf:std/ekf:fej")
    p.add_argument("--max-features", type=int, default=TABLE_I["max_features"])
    p.add_argument("--slam-features", type=int, default=TABLE_I["slam_features"], metavar="L",
                   help="SLAM features of every ekf method (Table I: 40)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init", choices=["draw", "truth"], default="draw",
                   help="initial state: a seeded draw from P0 around the truth, or the truth itself")
    p.add_argument("--init-yaw-sigma-deg", type=float, default=1.0, metavar="DEG")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--scheduler", default=None, help="dask.distributed scheduler address")
    p.add_argument("--published", default=str(PUBLISHED), help="published numbers (CSV)")
    p.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                   help="import MODULE first (registers extra estimator families)")
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def run(args):
    from vins_graph.errors import ConfigError
    from vins_graph.estimators import split_registered
    from vins_graph.io import write_text
    from vins_graph.study import StudyConfig, run_study, write_report
    from vins_graph.study.published import compare, read_published, source_note

    trajectory = Path(args.trajectory)
    if not trajectory.is_file():
        raise ConfigError(f"trajectory file {trajectory} not found; the DRI tables use udel_gore.txt from "
                          "OpenVINS' ov_data/sim (GPL-3.0): give its path with --trajectory FILE")
    published = read_published(args.published)
    from vins_graph.study.scenario import import_plugins
    import_plugins(args.imports)
    methods, missing = split_registered(args.methods)
    if not methods:
        raise ConfigError(f"none of {', '.join(args.methods)} is registered")
    out = Path(args.out)
    sections, checks, ours_by_px = [], [], {}
    start = time.perf_counter()
    for px in args.pixel_noise:
        config = StudyConfig(trajectory=str(trajectory), duration=args.duration, runs=args.runs,
                             pixel_noise_px=px, methods=methods, seed=args.seed,
                             max_features=args.max_features, imports=args.imports, sim_options=dict(TABLE_I["sim"]),
                             options={**TABLE_I["options"], "ekf.slam_features": args.slam_features},
                             init=args.init,
                             init_yaw_sigma_deg=args.init_yaw_sigma_deg)
        folder = out / f"px{px:g}"
        run_study(config, folder, jobs=args.jobs, scheduler=args.scheduler, quiet=args.quiet)
        rows, markdown = write_report(folder, title=f"{trajectory.stem}, {px:g} px")
        ate_lines, ate_checks = compare(rows, [r for r in published if r["table"] == "II"],
                                        {"ate_ori_deg": "ate_ori_deg", "ate_pos_m": "ate_pos_m"},
                                        tolerance=ATE_TOLERANCE, pixel_noise_px=px)
        nees_lines, _ = compare(rows, [r for r in published if r["table"] == "III"],
                                {"nees_ori": "nees_ori", "nees_pos": "nees_pos"}, pixel_noise_px=px)
        checks += [(px, *c) for c in ate_checks]
        ours_by_px[px] = {r["method"]: r for r in rows}
        sections.append(markdown)
        if len(ate_lines) > 2:
            sections.append(f"### Table II (ATE) at {px:g} px: ours on {trajectory.stem} vs published\n\n"
                            + "\n".join(ate_lines) + "\n")
        if len(nees_lines) > 2:
            sections.append(f"### Table III (NEES) at {px:g} px: ours on {trajectory.stem} vs published "
                            "(paper: sim_rpng)\n\n" + "\n".join(nees_lines) + "\n")
    wall = time.perf_counter() - start
    head = ["# DRI-VINS simulation tables, reproduced", "",
            f"Trajectory {trajectory.name}, {args.runs} runs per pixel noise, seeds {args.seed}.."
            f"{args.seed + args.runs - 1}, initial state: {args.init}, methods {', '.join(methods)}"
            + (f" (not registered, left out: {', '.join(missing)})" if missing else "") + f"; {wall:.0f} s.",
            "", "Table I settings: " + ", ".join(f"{k}={v:g}" for k, v in TABLE_I["sim"].items())
            + f", max_features={args.max_features}, slam_features={args.slam_features}, clones=11.", "",
            "Published numbers: " + source_note(args.published), "",
            "## What differs from the paper", ""] + [f"- {d}" for d in DIFFERENCES] + [""]
    if checks:
        ok = [c for c in checks if c[4]]
        head += [f"ATE within +-{ATE_TOLERANCE:.0%} of the paper: {len(ok)} of {len(checks)} comparisons.", ""]
    head += ["## The paper's claims on our numbers", ""] + claim_lines(ours_by_px, checks) + [""]
    text = "\n".join(head) + "\n" + "\n".join(sections)
    write_text(out / "report.md", text)
    print(text, end="")
    return 0


def _mean(rows, methods, key):
    vals = [rows[m][key] for m in methods if m in rows and rows[m].get(key) is not None]
    return sum(vals) / len(vals) if vals else None


def claim_lines(ours_by_px, ate_checks):
    """The paper's claims (a)-(e), each with our numbers and whether it holds ("not run" without data)."""
    def verdict(ok):
        return "not run" if ok is None else ("holds" if ok else "does not hold")

    out = []
    one = [c for c in ate_checks if c[0] == 1.0 and c[3] is not None]
    ok = None if not one else all(c[4] for c in one)
    misses = ", ".join(f"{c[1]} {c[2]} {c[3]:.2f}x" for c in one if not c[4])
    out.append(f"- (a) every 1 px ATE within +-{ATE_TOLERANCE:.0%} of the paper's: {verdict(ok)}"
               + (f" ({len(one) - len(misses.split(', ')) if misses else len(one)} of {len(one)}; "
                  f"outside: {misses})" if one else ""))
    rows = ours_by_px.get(1.0, {})
    naive = [m for m in NAIVE if m in rows]
    cons = _mean(rows, CONSISTENT, "ate_ori_deg")
    parts, ok = [], None
    for m in naive:
        r = rows[m]
        ratio = None if cons in (None, 0) or r.get("ate_ori_deg") is None else r["ate_ori_deg"] / cons
        good = r.get("nees_ori") is not None and r["nees_ori"] > 10 and ratio is not None and ratio >= 1.5
        ok = good if ok is None else ok and good
        parts.append(f"{m} orientation NEES {r.get('nees_ori', float('nan')):.1f}, orientation ATE "
                     + ("-" if ratio is None else f"{ratio:.2f}x") + " the consistent ones' mean")
    out.append("- (b) the naive variants and std have orientation NEES > 10 and about twice the orientation ATE "
               f"of the consistent ones (taken as >= 1.5x), 1 px: {verdict(ok)}" + (f" ({'; '.join(parts)})"
                                                                                    if parts else ""))
    for px in sorted(ours_by_px):
        rows = ours_by_px[px]
        fej = rows.get("ekf:fej")
        parts, ok = [], None
        for m in ("ekf:dri_fej", "ekf:dri_sw", "ekf:dli_fej"):
            if m in rows and fej:
                good = rows[m]["ate_ori_deg"] <= fej["ate_ori_deg"] and rows[m]["ate_pos_m"] <= fej["ate_pos_m"]
                ok = good if ok is None else ok and good
                parts.append(f"{m} {rows[m]['ate_ori_deg']:.3f} deg / {rows[m]['ate_pos_m']:.3f} m")
        fej_text = f"; ekf:fej {fej['ate_ori_deg']:.3f} deg / {fej['ate_pos_m']:.3f} m" if fej else ""
        out.append(f"- (c) dri_fej, dri_sw and dli_fej are no worse than fej in ATE, {px:g} px: {verdict(ok)}"
                   + (f" ({', '.join(parts)}{fej_text})" if parts else ""))
    rows = ours_by_px.get(3.0, {})
    ok = None
    if "ekf:dri_sw" in rows:
        best = min(rows, key=lambda m: rows[m]["ate_ori_deg"] if rows[m].get("ate_ori_deg") is not None else 1e9)
        ok = best == "ekf:dri_sw"
        out.append(f"- (d) at 3 px dri_sw has the best orientation ATE: {verdict(ok)} (best: {best}, "
                   f"{rows[best]['ate_ori_deg']:.3f} deg; ekf:dri_sw {rows['ekf:dri_sw']['ate_ori_deg']:.3f} deg)")
    else:
        out.append("- (d) at 3 px dri_sw has the best orientation ATE: not run")
    r = ours_by_px.get(1.0, {}).get("ekf:dri_naive")
    if r and r.get("nees_ori") is not None:
        again = r["nees_ori"] > 10 and 2.0 <= r["nees_pos"] <= 4.5
        out.append(f"- (e) dri_naive repeats the paper's pattern (orientation NEES 37, position NEES 3.6: "
                   f"inconsistent in orientation only), 1 px: {'yes' if again else 'no'} (ours "
                   f"{r['nees_ori']:.1f} / {r['nees_pos']:.1f})")
    else:
        out.append("- (e) dri_naive's orientation-only inconsistency: not run")
    return out


def main(argv=None):
    from vins_graph.cli.common import script_main
    return script_main("reproduce_dri_tables", parse_args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
