"""Caruso et al. (CDC 2019) Figs. 1-2: heading sigma and x over time for five initial heading sigmas.

One simulated data set (the circle in the ``dipoles`` scene) and one initial
mean; the initial heading sigma is 0.1, 1, 5, 20 and 60 deg (the paper gives
none); the filter uses the magnetometer alone for the first 6.5 s, then the
camera too (``vision_after_s``).

What the paper shows, checked here:

* ``mvins:std``: at a large initial sigma the heading sigma falls below its
  initial value once vision starts, and x depends on the initial sigma;
* ``mvins:ri``: the heading sigma never falls below its initial value (only
  the 0.5 deg base part of P0 may be learnt, see scripts/magnav_study.py),
  and the five x curves agree to 1e-6 m.

``mvins:oc`` is checked as ``mvins:ri``.  Where ours differs from the paper:
``mvins:std`` loses heading sigma already in the magnetometer-only phase
(the yaw direction's B block moves with each field update), not only once
vision starts; the table gives both.

    python scripts/reproduce_caruso_figs.py --out caruso_figs [--duration 60] [--seed 1] [--jobs 2]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread per process)
from vins_graph.study.reproduce import map_jobs, simulated  # noqa: E402

SIGMAS = (0.1, 1.0, 5.0, 20.0, 60.0)
METHODS = ("mvins:std", "mvins:ri", "mvins:oc")
VISION_AFTER_S = 6.5


def one_run(method, sigma, trajectory, duration, seed, vision_after):
    import numpy as np
    from vins_graph.estimators import RunConfig, run_method
    ds = simulated(trajectory=trajectory, duration=duration, seed=seed, mag_scene="dipoles")
    est = run_method(method, ds, RunConfig(init="draw", init_yaw_sigma_deg=sigma,
                                           options={"vision_after_s": vision_after})).estimate
    return method, sigma, np.asarray(est.t), np.asarray(est.p_GI[:, 0]), np.sqrt(est.cov[:, 2, 2])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default="caruso_figs")
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--vision-after", type=float, default=VISION_AFTER_S, metavar="S")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def main(argv=None):
    from vins_graph.cli.common import script_main
    return script_main("reproduce_caruso_figs", parse_args, _run, argv)


def _run(args):
    import numpy as np
    from vins_graph.estimators import split_method_list, split_registered
    from vins_graph.io import write_json
    from vins_graph.study.plots import pyplot, save_figure
    methods, missing = split_registered(split_method_list(args.methods))
    jobs = [(m, s, args.trajectory, args.duration, args.seed, args.vision_after) for m in methods for s in SIGMAS]
    rows = map_jobs(one_run, jobs, args.jobs)
    runs = {(m, s): (t, x, sig) for m, s, t, x, sig in rows}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plt = pyplot()
    fig, axes = plt.subplots(2, len(methods), figsize=(4.5 * len(methods), 6.5), squeeze=False, sharex=True)
    summary, checks = {}, []
    for j, m in enumerate(methods):
        ref_x = runs[(m, SIGMAS[0])][1]
        per = {}
        for s in SIGMAS:
            t, x, sig = runs[(m, s)]
            rel = t - t[0]
            axes[0, j].semilogy(rel, np.degrees(sig), label=f"{s:g} deg")
            axes[1, j].plot(rel, x, label=f"{s:g} deg")
            after = rel >= args.vision_after
            per[s] = {"sigma_min_over_initial_before_vision": float(sig[~after].min() / sig[0]),
                      "sigma_min_over_initial_after_vision": float(sig[after].min() / sig[0]),
                      "sigma_min_over_inflation": float(sig.min() / np.deg2rad(s)),
                      "x_difference_to_0.1deg_m": float(np.abs(x - ref_x).max())}
        summary[m] = per
        axes[0, j].set_title(m)
        axes[0, j].axvline(args.vision_after, color="0.6", lw=0.8, ls="--")
        axes[1, j].axvline(args.vision_after, color="0.6", lw=0.8, ls="--")
        axes[1, j].set_xlabel("t (s)")
        x_spread = max(v["x_difference_to_0.1deg_m"] for v in per.values())
        if m.endswith(":std"):
            checks += [(m, "heading sigma falls below its initial value (60 deg)",
                        per[60.0]["sigma_min_over_initial_after_vision"] < 0.9),
                       (m, "x depends on the initial sigma (> 1 mm)", x_spread > 1e-3)]
        else:
            checks += [(m, "heading sigma never below the initial inflation",
                        min(v["sigma_min_over_inflation"] for v in per.values()) >= 1 - 1e-9),
                       (m, "the five x curves agree to 1e-6 m", x_spread < 1e-6)]
    axes[0, 0].set_ylabel("heading sigma (deg)")
    axes[1, 0].set_ylabel("x (m)")
    axes[0, -1].legend(fontsize=7, title="initial sigma", title_fontsize=7)
    fig.suptitle(f"{args.trajectory}, dipoles scene, seed {args.seed}: magnetometer only for the first "
                 f"{args.vision_after:g} s, then vision too")
    save_figure(fig, out / "fig_1_2.png")
    lines = [f"## Caruso Figs. 1-2: {args.trajectory}, {args.duration:g} s, seed {args.seed}", "",
             "| method | initial sigma (deg) | sigma min / initial, magnetometer only | after vision | "
             "sigma min / inflation | max x difference to 0.1 deg (m) |", "|---|---|---|---|---|---|"]
    for m, per in summary.items():
        for s, v in per.items():
            lines.append(f"| `{m}` | {s:g} | {v['sigma_min_over_initial_before_vision']:.4f} | "
                         f"{v['sigma_min_over_initial_after_vision']:.4f} | "
                         f"{v['sigma_min_over_inflation']:.4f} | {v['x_difference_to_0.1deg_m']:.2g} |")
    lines += ["", f"{sum(c[2] for c in checks)} of {len(checks)} checks pass"]
    lines += [f"- [{'x' if ok else ' '}] {m}: {what}" for m, what, ok in checks]
    if missing:
        lines.append(f"not registered here (skipped): {', '.join(missing)}")
    text = "\n".join(lines) + "\n"
    print(text)
    (out / "report.md").write_text(text)
    write_json(out / "figs.json", {"summary": {m: {str(s): v for s, v in per.items()} for m, per in summary.items()},
                                   "checks": [list(c) for c in checks]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
