"""vins-graph run: one estimator on one dataset."""
import argparse
import sys


def add_parser(sub):
    from .common import add_init_args
    p = sub.add_parser(
        "run", help="run one estimator on a dataset and write estimate.csv, trajectory.txt, run.json",
        description="Run one estimator (family:variant, e.g. ekf:fej, smoother:invariant, gtsam:batch) on a "
                    "dataset folder, an ASL folder or a built-in dataset (euroc-v1-01-30s).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", required=True, help="dataset folder, ASL folder (mav0) or built-in name")
    p.add_argument("--method", required=True, help="family:variant, e.g. ekf:fej or smoother:invariant, with options of its own in brackets, "
                        "e.g. 'ekf:dri_sw[slam_features=40]' (an unknown name lists the available ones)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="estimator option, repeatable (e.g. lag_s=1.5, clones=11, max_iterations=3)")
    add_init_args(p)
    return p


def main(args):
    from ..estimators import resolve_initial, run_method
    from ..io import provenance, write_run_outputs
    from ..io.sources import load_dataset
    from .common import run_config

    ds = load_dataset(args.data)
    config = run_config(args)
    config.initial = resolve_initial(ds, config)
    result = run_method(args.method, ds, config)
    info = provenance(dataset=args.data, method=args.method, seed=ds.meta.get("seed"),
                      initial_state=config.initial.to_dict(), options=config.options)
    info.update(result.info)
    write_run_outputs(args.out, result.estimate, info, result.extra)
    for warning in result.info.get("warnings", []):
        print(f"warning: {warning}", file=sys.stderr)
    rtf = result.info.get("real_time_factor")
    print(f"{args.method}: {len(result.estimate.t)} estimates written to {args.out}"
          + (f" (real-time factor {rtf:.1f}x)" if rtf else ""))
    return 0
