"""Every registered method on the built-in EuRoC V1_01_easy 30 s dataset.

All methods start from the same static initialization (no ground truth) at
the end of the detected static window and are evaluated from there to the
end: ATE (posyaw alignment) in degrees and metres, RPE over 1, 2, 4 and 8 m,
and the real-time factor (data seconds per wall second).  The windowed
methods (``smoother:*``, ``gtsam:*``) run at their own window, ``lag_s`` 2 s
with keyframes 0.1 s apart (``--lag N`` sets N keyframes instead), and ``gtsam:*`` let gtsam
marginalize the smart factors itself (``drop_leaving_views=0``), as a plain
GTSAM smoother does.  A method that
fails or diverges (ATE above ``--diverged-m``) is listed as such, not hidden.

    python scripts/euroc_table.py [--methods ekf:fej,smoother:invariant] [--duration 30] [--lag N]
                                  [--start-before-end 1] [--heading-check] [--set KEY=VALUE]
                                  [--json table.json] [--markdown table.md]

``--start-before-end 1`` starts at 4 s instead, inside the static window,
where the plain-GTSAM reference numbers of the issue start (evaluated 4-30 s).

``--heading-check`` also runs ``smoother:invariant`` with an initial yaw sigma
of 0.1 and 30 degrees and reports the largest position difference between
the two estimates (the heading-invariance claim: below 1 mm).
"""
import argparse
import sys
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread, before numpy)

import numpy as np  # noqa: E402

SEGMENTS_M = [1.0, 2.0, 4.0, 8.0]


def method_options(method, lag, options=None):
    """Options of ``method`` on these data: ``lag`` keyframes for the windowed methods (0 keeps their
    default), and gtsam marginalizing the smart factors itself, the plain-GTSAM reference's setting
    (better at lag 30, and the one under which gtsam:isam2 runs here); ``options`` come last."""
    family = method.partition(":")[0]
    out = {"lag": lag} if family in ("smoother", "gtsam") and lag else {}
    if family == "gtsam":
        out["drop_leaving_views"] = False
    return {**out, **(options or {})}


def evaluate_run(ds, initial, method, options=None, yaw_sigma_deg=None, diverged_m=1.0):
    """Run ``method`` from ``initial`` and evaluate it from ``initial.t`` on; a row of the table."""
    from vins_graph.estimators import RunConfig, run_method
    from vins_graph.eval import evaluate
    from vins_graph.initial import make_P0
    from vins_graph.io import Estimate

    if yaw_sigma_deg is not None:
        initial = _with_yaw_sigma(initial, yaw_sigma_deg, make_P0)
    config = RunConfig(init="data", initial=initial, options=dict(options or {}))
    row = {"method": method}
    try:
        result = run_method(method, ds, config)
    except Exception as exc:  # a failing method is a result of the table, not a reason to stop
        row.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                   where=traceback.format_exc(limit=-2).strip().splitlines()[-3:])
        return row, None
    est = result.estimate
    res = evaluate(est, Estimate.from_groundtruth(ds.groundtruth), align="posyaw", segments=SEGMENTS_M,
                   t_start=initial.t).to_dict()
    row.update(ate_deg=res["ate_deg"], ate_m=res["ate_m"],
               rpe_m={f"{r['segment_m']:g}": r["pos_m"] for r in res["rpe"]},
               rpe_deg={f"{r['segment_m']:g}": r["ori_deg"] for r in res["rpe"]},
               real_time_factor=result.info.get("real_time_factor"), wall_time_s=result.info.get("wall_time_s"),
               estimates=len(est.t), t_first=float(est.t[0]) if len(est.t) else None)
    finite = np.all(np.isfinite(est.p_GI))
    row["status"] = "ok" if finite and res["ate_m"] is not None and res["ate_m"] < diverged_m else "diverged"
    return row, est


def _with_yaw_sigma(initial, yaw_sigma_deg, make_P0):
    import dataclasses
    return dataclasses.replace(initial, yaw_sigma_deg=yaw_sigma_deg,
                               P0=make_P0(initial.p_GI, initial.v_GI, yaw_sigma_deg))


def _fmt(x, f):
    return "-" if x is None else format(x, f)


def markdown(rows, t0, initial_t, duration, lag_text):
    head = ("| method | ATE deg | ATE m | RPE 1 m | RPE 2 m | RPE 4 m | RPE 8 m | real-time factor | status |\n"
            "|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        rp = r.get("rpe_m", {})
        lines.append(f"| `{r['method']}` | {_fmt(r.get('ate_deg'), '.3f')} | {_fmt(r.get('ate_m'), '.3f')} | "
                     + " | ".join(_fmt(rp.get(f"{s:g}"), ".3f") for s in SEGMENTS_M)
                     + f" | {_fmt(r.get('real_time_factor'), '.1f')} | {r['status']} |")
    note = (f"EuRoC V1_01_easy, first {duration:.0f} s (gtsam's eqvio_processed_30s.csv), {lag_text}, static "
            f"initialization at t = {initial_t - t0:.2f} s, evaluated from there to the end; ATE after posyaw "
            "alignment, RPE "
            "position RMSE (m) over 1/2/4/8 m segments; real-time factor = data seconds / wall seconds.")
    return note + "\n\n" + "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", default=None, help="comma-separated methods (default: every registered one that runs without a "
                        "magnetometer, which these data lack)")
    p.add_argument("--duration", type=float, default=None, help="use only the first S seconds")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="estimator option for every method")
    p.add_argument("--lag", type=int, default=0, metavar="N",
                   help="keyframes in the window of smoother:* and gtsam:* (0, the default: the estimators' own "
                        "lag_s of 2 s, with keyframes 0.1 s apart)")
    p.add_argument("--yaw-sigma-deg", type=float, default=1.0)
    p.add_argument("--start-before-end", type=float, default=0.0, metavar="S",
                   help="start S seconds before the end of the static window (1.0 gives t = 4 s on V1_01, "
                        "the start of the plain-GTSAM reference numbers)")
    p.add_argument("--diverged-m", type=float, default=1.0, help="ATE above this is reported as diverged")
    p.add_argument("--heading-check", action="store_true", help="also run the heading-invariance check")
    p.add_argument("--json", default=None, help="write the rows as JSON")
    p.add_argument("--markdown", default=None, help="write the table as Markdown")
    args = p.parse_args(argv)

    from vins_graph.cli.common import parse_options
    from vins_graph.estimators import available_methods, split_method_list
    from vins_graph.io.atomic import write_json, write_text
    from vins_graph.io.eqvio import load_builtin
    from vins_graph.static_init import StaticConfig, static_initialization

    ds = load_builtin(duration=args.duration)
    duration = float(ds.imu.t[-1] - ds.imu.t[0])
    initial = static_initialization(ds, yaw_sigma_deg=args.yaw_sigma_deg,
                                    config=StaticConfig(start_before_end_s=args.start_before_end))
    t0 = float(ds.imu.t[0])
    methods = split_method_list(args.methods) if args.methods else available_methods(ds)
    options = parse_options(args.set)
    rows = []
    for m in methods:
        row, _ = evaluate_run(ds, initial, m, method_options(m, args.lag, options), diverged_m=args.diverged_m)
        rows.append(row)
        print(f"{m:22s} {row['status']:9s} ATE {_fmt(row.get('ate_deg'), '.3f')} deg "
              f"{_fmt(row.get('ate_m'), '.4f')} m  RTF {_fmt(row.get('real_time_factor'), '.1f')}"
              + (f"  {row['error']}" if "error" in row else ""), flush=True)
    lag_text = f"smoother/gtsam lag {args.lag} keyframes" if args.lag else "estimators' default lag"
    table = markdown(rows, t0, initial.t, duration, lag_text)
    print()
    print(table)
    out = {"rows": rows, "initial_t_s": initial.t, "initial_t_rel_s": initial.t - t0, "duration_s": duration}
    if args.heading_check:
        opts = method_options("smoother:invariant", args.lag, options)
        _, a = evaluate_run(ds, initial, "smoother:invariant", opts, yaw_sigma_deg=0.1)
        _, b = evaluate_run(ds, initial, "smoother:invariant", opts, yaw_sigma_deg=30.0)
        if a is None or b is None or len(a.t) != len(b.t):
            print("heading check: smoother:invariant failed or returned different lengths")
            out["heading_check_max_dp_m"] = None
        else:
            dp = float(np.max(np.linalg.norm(a.p_GI - b.p_GI, axis=1)))
            out["heading_check_max_dp_m"] = dp
            print(f"\nheading invariance (smoother:invariant, yaw sigma 0.1 vs 30 deg): max position "
                  f"difference {1e3 * dp:.4f} mm ({'within' if dp < 1e-3 else 'NOT within'} 1 mm)")
    if args.json:
        write_json(args.json, out)
    if args.markdown:
        write_text(args.markdown, table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
