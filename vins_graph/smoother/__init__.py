"""Fixed-lag smoothers on GTSAM: ``smoother:{std,fej,fejt,oc,invariant}`` and ``gtsam:{batch,isam2}``.

``smoother:*`` is vins-graph's own window with its own marginalization
(:mod:`.window`); the prior modes are strategies (:mod:`.modes`).
``gtsam:*`` runs GTSAM's BatchFixedLagSmoother / IncrementalFixedLagSmoother
on the same factor stream (:mod:`.baselines`).  Options (``--set KEY=VALUE``)
are listed in :class:`.problem.Options`.
"""
from __future__ import annotations

import numpy as np

from ..estimators import RunResult, register, resolve_initial
from ..io import Estimate
from .modes import MODES
from .problem import Options

__all__ = ["SmootherEstimator", "GtsamEstimator", "rows_to_estimate", "Options"]


def rows_to_estimate(rows, info=None):
    """[(t, p, q(Rot3 quaternion), v, bg, ba, cov6)] -> Estimate (quaternions x, y, z, w)."""
    t = np.array([r[0] for r in rows])
    p = np.array([r[1] for r in rows])
    q = np.array([[r[2].x(), r[2].y(), r[2].z(), r[2].w()] for r in rows])
    v = np.array([r[3] for r in rows])
    bg = np.array([r[4] for r in rows])
    ba = np.array([r[5] for r in rows])
    cov = np.array([r[6] for r in rows])
    return Estimate(t, p, q, v, bg, ba, cov, info or {})


def _timing_summary(timing):
    out = {}
    for name, vals in timing.items():
        a = np.asarray(vals, dtype=float)
        out[name] = {"mean_ms": float(a.mean() * 1e3) if len(a) else 0.0,
                     "max_ms": float(a.max() * 1e3) if len(a) else 0.0, "total_s": float(a.sum())}
    total = sum(np.asarray(v, dtype=float) for v in timing.values()) if timing else np.zeros(0)
    out["per_keyframe_mean_ms"] = float(np.mean(total) * 1e3) if len(total) else 0.0
    return out


def _result(sm, opts, **extra_info):
    opts = sm.opts              # with the lag resolved to keyframes
    counters = dict(sm.counters)
    detector = getattr(sm, "detector", None)
    if detector is not None:
        counters.update(detector.counts)
    options = {k: v for k, v in vars(opts).items() if k not in ("extra", "zupt")}
    options.update(opts.zupt.as_dict())
    info = {"options": options, "counters": counters, "warnings": list(getattr(sm, "warnings", [])),
            "timing": _timing_summary(sm.timing), "keyframes": len(sm.online), **extra_info}
    smoothed = rows_to_estimate([sm.smoothed[k] for k in sorted(sm.smoothed)])
    return RunResult(rows_to_estimate(sm.online), info, extra={"estimate_smoothed": smoothed})


class _WindowEstimator:
    """One window estimator run: options, the shared initial state, the engine, the outputs."""

    def __init__(self, variant):
        self.variant = variant

    def run(self, dataset, config):
        opts = Options.from_dict(dict(config.options))
        sm = self.engine()(dataset, resolve_initial(dataset, config), self.variant, opts).run()
        return _result(sm, opts, **self.extra_info(sm))


@register("smoother", list(MODES))
class SmootherEstimator(_WindowEstimator):
    """``smoother:MODE``: :class:`.window.FixedLagSmoother` with the named prior mode."""

    @staticmethod
    def engine():
        from .window import FixedLagSmoother
        return FixedLagSmoother

    @staticmethod
    def extra_info(sm):
        return {"single_view_tracks": sm.tracks.single_view_tracks,
                "absorbed_smart_factors": sm.tracks.absorbed_factors, "static_keyframes": sm.static_keyframes}


@register("gtsam", ["batch", "isam2"])
class GtsamEstimator(_WindowEstimator):
    """``gtsam:batch`` / ``gtsam:isam2`` on the same factor stream (:mod:`.baselines`)."""

    @staticmethod
    def engine():
        from .baselines import GtsamFixedLag
        return GtsamFixedLag

    @staticmethod
    def extra_info(sm):
        return {"lag_s": sm.lag_s}
