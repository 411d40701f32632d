"""Where FEJ loses consistency: spurious information along the trajectory's scale.

The four unobservable directions are exactly in the nullspace of ``ekf:fej``
and ``smoother:fej`` (the observability and nullspace tests show it), yet both
are overconfident in position on the simulated trajectories.  This script
measures the direction that takes the information: the speed along the track,
which sets the trajectory's scale and is only weakly observable at low
acceleration.  For every method it reports the 1-DoF NEES of the along-track
velocity (consistent = 1), its RMS error and the RMS of the estimator's own
sigma, at each camera frame (the online estimate) averaged over runs and time.

For the EKF it also splits FEJ's measurement Jacobian in two, with the same
Phi chain (both splits keep the four directions in the nullspace: the yaw
direction only involves positions, and ``fej2``'s correction handles the
current position):

* ``fej_p`` -- positions at the clones' first estimates, rotations current;
* ``fej_R`` -- rotations at the first estimates, positions current (with
  ``fej2``'s correction of the rotation blocks).

and the median error of the clone-to-clone (keyframe-to-keyframe) baseline
at the first estimates and at the current estimates, relative to the true
baseline, when a clone (keyframe) leaves the window.

``ekf:fejt`` and ``smoother:fejt`` move every first estimate with the
translation of each update (step); a common translation is unobservable, so
their nullspace is FEJ's, and the table shows whether the baselines, and the
along-track consistency, recover.

    python scripts/fej_scale_check.py --runs 6 --duration 60 --jobs 2
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import vins_graph._threads  # noqa: E402,F401  (one BLAS thread per process)

METHODS = ("ekf:std", "ekf:fej", "ekf:fej_p", "ekf:fej_R", "ekf:fejt", "ekf:fej2", "ekf:ideal",
           "smoother:std", "smoother:fej", "smoother:fejt", "smoother:oc", "smoother:invariant")


def _ekf_split(name):
    from vins_graph.ekf import variants as ev

    class FejPositions(ev.Fej):
        """FEJ's Phi; H with the clones' first-estimate positions and current rotations."""
        def clone_point(self, clone):
            return clone.R, clone.p_first

    class FejRotations(ev.Fej2):
        """FEJ's Phi; H with the clones' first-estimate rotations, current positions (fej2's map)."""
        def clone_point(self, clone):
            return clone.R_first, clone.p

    cls = {"fej_p": FejPositions, "fej_R": FejRotations}.get(name) or ev.VARIANTS[name]
    return cls()


def _ekf(dataset, config, variant):
    from vins_graph.ekf.filter import MsckfFilter
    from vins_graph.ekf.imu import V

    class Recording(MsckfFilter):
        def step(self, t, ids, uv):
            super().step(t, ids, uv)
            log.append((self.t, self.v.copy(), self.P[V, V].copy()))

        def marginalize_oldest(self):
            gone, nxt = self.clones[0], self.clones[1]
            b_first, b_cur = nxt.p_first - gone.p_first, nxt.p - gone.p
            baselines.append((b_first, b_cur, nxt.t, gone.t))
            super().marginalize_oldest()

    log, baselines = [], []
    Recording(dataset, config, _ekf_split(variant)).run()
    return log, baselines


def _smoother(dataset, config, mode):
    import numpy as np
    from vins_graph.estimators import resolve_initial
    from vins_graph.smoother.problem import Options, V, X
    from vins_graph.smoother.window import FixedLagSmoother

    class Recording(FixedLagSmoother):
        def _row(self, k):
            row = super()._row(k)
            if k != self.window[-1] or (log and log[-1][0] >= self.times[k]):
                return row            # a smoothed row, or the newest one again at the end
            log.append((self.times[k], np.asarray(row[3], dtype=float), self.marginal(V(k))))
            return row

        def marginalize_oldest(self):
            k, k1 = self.window[0], self.window[1]
            if self.lin.exists(X(k)) and self.lin.exists(X(k1)):
                baselines.append((self.lin.atPose3(X(k1)).translation() - self.lin.atPose3(X(k)).translation(),
                                  self.values.atPose3(X(k1)).translation() - self.values.atPose3(X(k)).translation(),
                                  self.times[k1], self.times[k]))
            super().marginalize_oldest()

    log, baselines = [], []
    sm = Recording(dataset, resolve_initial(dataset, config), mode, Options.from_dict(dict(config.options)))
    sm.run()
    return log, baselines


def one_run(seed, duration, methods, trajectory, lag=None):
    import numpy as np
    from vins_graph.estimators import RunConfig
    from vins_graph.sim import SimConfig, simulate

    ds = simulate(SimConfig(trajectory=trajectory, duration=duration, seed=seed, pixel_noise_px=1.0,
                            max_features=100, imu_noise=True))
    gt = ds.groundtruth
    out = {}
    for m in methods:
        family, name = m.split(":")
        options = {"lag": lag} if lag and family == "smoother" else {}
        config = RunConfig(init="draw", init_yaw_sigma_deg=1.0, options=options)
        log, baselines = (_ekf if family == "ekf" else _smoother)(ds, config, name)
        t = np.array([r[0] for r in log])
        v = np.array([r[1] for r in log])
        Pv = np.array([r[2] for r in log])
        v_true = gt.at(t).v_GI
        u = v_true / np.linalg.norm(v_true, axis=1, keepdims=True)
        err = np.einsum("ti,ti->t", v - v_true, u)
        var = np.einsum("ti,tij,tj->t", u, Pv, u)
        res = {"t": t.tolist(), "err": err.tolist(), "var": var.tolist()}
        if baselines:
            b_first = np.array([b[0] for b in baselines])
            b_cur = np.array([b[1] for b in baselines])
            b_true = gt.at([b[2] for b in baselines]).p_GI - gt.at([b[3] for b in baselines]).p_GI
            size = np.linalg.norm(b_true, axis=1)
            res["baseline_first"] = float(np.median(np.linalg.norm(b_first - b_true, axis=1) / size))
            res["baseline_current"] = float(np.median(np.linalg.norm(b_cur - b_true, axis=1) / size))
            res["baseline_m"] = float(np.median(size))
        out[m] = res
    return seed, out


def summarize(results, methods):
    import numpy as np
    rows = {}
    for m in methods:
        n = min(len(r[m]["t"]) for r in results)
        err = np.array([r[m]["err"][:n] for r in results])
        var = np.array([r[m]["var"][:n] for r in results])
        row = {"nees": float(np.nanmean(np.nanmean(err ** 2 / var, axis=0))),
               "rms_err": float(np.sqrt(np.mean(err ** 2))), "rms_sigma": float(np.sqrt(np.nanmean(var)))}
        for k in ("baseline_first", "baseline_current", "baseline_m"):
            if k in results[0][m]:
                row[k] = float(np.median([r[m][k] for r in results]))
        rows[m] = row
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=6)
    p.add_argument("--duration", type=float, default=60.0, help="seconds of simulated trajectory per run")
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--seed0", type=int, default=0, help="seeds are seed0 .. seed0+runs-1")
    p.add_argument("--lag", type=int, default=None, help="smoother lag in keyframes (default: its lag_s)")
    p.add_argument("--out", help="write the summary as JSON")
    args = p.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        p.error(f"unknown method(s) {', '.join(bad)}; known: {', '.join(METHODS)}")
    seeds = list(range(args.seed0, args.seed0 + args.runs))
    jobs = (seeds, [args.duration] * args.runs, [methods] * args.runs, [args.trajectory] * args.runs,
            [args.lag] * args.runs)
    from vins_graph.study.reproduce import map_jobs
    results = dict(map_jobs(one_run, list(zip(*jobs)), args.jobs))
    summary = summarize([results[s] for s in seeds], methods)
    from scipy.stats import chi2
    lo, hi = chi2.ppf([0.025, 0.975], args.runs) / args.runs
    print(f"{args.runs} runs, {args.duration:g} s {args.trajectory}, 1 px, sigma_yaw 1 deg; along-track velocity "
          f"NEES (1 DoF, consistent = 1, 95% band [{lo:.2f}, {hi:.2f}])")
    print(f"{'method':20s} {'NEES':>7s} {'rms err':>9s} {'rms sigma':>9s}   first-estimate / current baseline error")
    for m, r in summary.items():
        extra = (f"   {100 * r['baseline_first']:.0f} % / {100 * r['baseline_current']:.0f} % "
                 f"of {100 * r['baseline_m']:.1f} cm") if "baseline_first" in r else ""
        print(f"{m:20s} {r['nees']:7.2f} {r['rms_err']:9.4f} {r['rms_sigma']:9.4f}{extra}")
    if args.out:
        from vins_graph.io import write_json
        write_json(args.out, {"args": vars(args), "summary": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
