"""vins-graph montecarlo: a resumable Monte-Carlo study of several methods."""
import argparse

from ..eval.align import METHODS as ALIGN_METHODS


def add_study_args(p, *, runs=10, duration=60.0, trajectory="circle"):
    """Options shared by ``montecarlo`` and the scripts built on it."""
    g = p.add_argument_group("scenario (simulated once per run, shared by every method)")
    g.add_argument("--trajectory", default=trajectory, help="built-in trajectory name or trajectory file")
    g.add_argument("--duration", type=float, default=duration, metavar="S", help="seconds per run")
    g.add_argument("--runs", type=int, default=runs, metavar="N", help="runs; run i uses seed SEED + i")
    g.add_argument("--seed", type=int, default=0, help="seed of run 0")
    g.add_argument("--pixel-noise", type=float, default=1.0, metavar="PX", help="pixel noise sigma")
    g.add_argument("--max-features", type=int, default=100, metavar="N", help="tracked features per frame")
    g.add_argument("--fov-deg", type=float, default=None, metavar="DEG", help="camera field of view")
    g.add_argument("--sim", action="append", metavar="KEY=VALUE",
                   help="further simulator option, repeatable (e.g. gyro_random_walk=1.9393e-4)")
    e = p.add_argument_group("estimators")
    e.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="estimator option, repeatable; FAMILY.KEY=VALUE for one family (e.g. ekf.clones=11)")
    e.add_argument("--init", choices=["draw", "truth"], default="draw",
                   help="initial state: a seeded draw from P0 around the truth, or the truth")
    e.add_argument("--init-yaw-sigma-deg", type=float, default=1.0, metavar="DEG",
                   help="initial yaw sigma added along the yaw direction")
    e.add_argument("--import", dest="imports", action="append", metavar="MODULE",
                   help="import MODULE in every worker first (registers extra estimator families)")
    m = p.add_argument_group("metrics")
    m.add_argument("--align", choices=ALIGN_METHODS, default="posyaw",
                   help="ATE/RPE alignment (NEES is never aligned)")
    m.add_argument("--warmup", type=float, default=0.0, metavar="S", help="seconds left out of the NEES mean")
    m.add_argument("--divergence-m", type=float, default=100.0, metavar="M",
                   help="a run whose aligned position error exceeds M metres counts as failed")
    x = p.add_argument_group("execution")
    x.add_argument("--jobs", type=int, default=1, metavar="J",
                   help="local worker processes (0: run in this process, without crash isolation)")
    x.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="dask.distributed scheduler address (tcp://host:8786); overrides --jobs")
    x.add_argument("--quiet", action="store_true", help="no progress bar")


def study_config(args, methods):
    from ..study import StudyConfig
    from .common import parse_options
    return StudyConfig(trajectory=args.trajectory, duration=args.duration, runs=args.runs,
                       pixel_noise_px=args.pixel_noise, methods=methods, seed=args.seed,
                       max_features=args.max_features, fov_deg=args.fov_deg,
                       sim_options=parse_options(args.sim), init=args.init,
                       init_yaw_sigma_deg=args.init_yaw_sigma_deg, options=parse_options(args.set),
                       align=args.align, warmup_s=args.warmup, divergence_m=args.divergence_m,
                       imports=list(args.imports or []))


def parse_methods(text):
    from ..estimators import split_method_list
    return split_method_list(text)


def add_parser(sub):
    p = sub.add_parser(
        "montecarlo", help="Monte-Carlo study: N seeded runs of several methods, tables and plots",
        description="Simulate N runs (seed SEED+i), run every method on the same data from the same initial "
                    "estimate, evaluate, and write DIR/run_XXX/METHOD/{estimate.csv,metrics.json,run.json}, "
                    "summary.csv, summary.md and plots. Re-running the same command resumes: finished "
                    "(run, method) pairs are skipped.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--methods", required=True, help="comma-separated family:variant list, e.g. ekf:std,ekf:fej; options of one method go in "
                        "brackets: 'ekf:fej,ekf:dri_sw[slam_features=40]'")
    p.add_argument("--out", required=True, metavar="DIR", help="study folder")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    add_study_args(p)
    return p


def main(args):
    from ..study import run_study, write_report
    config = study_config(args, parse_methods(args.methods))
    counts = run_study(config, args.out, jobs=args.jobs, scheduler=args.scheduler, quiet=args.quiet)
    _, markdown = write_report(args.out, plots=not args.no_plots)
    print(markdown, end="")
    print(f"{counts['done']} pairs run ({counts['failed']} failed), {counts['skipped']} already finished; "
          f"results in {args.out}")
    return 0
