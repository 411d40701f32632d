"""Timestamp association: the ground truth interpolated at the estimate's times.

The ground truth is interpolated by :mod:`vins_graph.io.interpolate` (slerp;
positions cubic Hermite with the ground truth's velocities where it has them,
else linear) between the two samples that bracket each estimate time.  Estimate rows outside
the ground truth's time span (or outside an optional ``[t_start, t_end]``
window, absolute times in the files' time base) are dropped and counted, and
so are rows that fall in a ground-truth interval longer than ``max_gap_s``
(interpolating across a dropout would invent the truth).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..io.interpolate import interpolate_states
from .errors import EvalError


@dataclass
class Association:
    """Estimate rows that have a ground-truth pose, with that pose.

    ``index`` holds the kept rows' indices in the estimate; ``R_GI_true``,
    ``p_GI_true`` the interpolated ground truth and ``R_GI_est``, ``p_GI_est``
    the estimate at the same rows.
    """
    t: np.ndarray
    index: np.ndarray
    p_GI_est: np.ndarray
    R_GI_est: Rotation
    p_GI_true: np.ndarray
    R_GI_true: Rotation
    cov: np.ndarray | None
    dropped_before: int
    dropped_after: int
    dropped_window: int
    dropped_gap: int
    max_gt_gap_s: float

    def __len__(self):
        return len(self.t)

    def counts(self):
        return {"associated": int(len(self.t)), "dropped_before_groundtruth": self.dropped_before,
                "dropped_after_groundtruth": self.dropped_after, "dropped_outside_window": self.dropped_window,
                "dropped_in_groundtruth_gaps": self.dropped_gap}


def associate(estimate, groundtruth, *, t_start=None, t_end=None, max_gap_s=None) -> Association:
    """Pair each estimate row with the ground truth interpolated at its time.

    Both arguments are :class:`vins_graph.io.Estimate` (any format the readers
    accept).  Raises :class:`EvalError` when fewer than two rows remain.
    """
    t_est = np.asarray(estimate.t, dtype=float)
    t_gt = np.asarray(groundtruth.t, dtype=float)
    if len(t_gt) < 2:
        raise EvalError(f"the ground truth needs at least 2 poses to interpolate, it has {len(t_gt)}")
    in_window = np.ones(len(t_est), dtype=bool)
    if t_start is not None:
        in_window &= t_est >= t_start
    if t_end is not None:
        in_window &= t_est <= t_end
    before = in_window & (t_est < t_gt[0])
    after = in_window & (t_est > t_gt[-1])
    keep = in_window & ~before & ~after
    # the ground-truth interval each row is interpolated in (zero on a sample)
    k = np.clip(np.searchsorted(t_gt, t_est, side="right"), 1, len(t_gt) - 1)
    gaps = np.where(np.isin(t_est, t_gt), 0.0, t_gt[k] - t_gt[k - 1])
    in_gap = keep & (gaps > max_gap_s) if max_gap_s is not None else np.zeros_like(keep)
    keep &= ~in_gap
    index = np.flatnonzero(keep)
    if len(index) < 2:
        raise EvalError(
            f"only {len(index)} estimate row(s) lie inside the ground truth's time span "
            f"[{t_gt[0]:.9f}, {t_gt[-1]:.9f}] s" + _window_text(t_start, t_end)
            + (f" outside ground-truth gaps longer than {max_gap_s} s" if max_gap_s is not None else "")
            + f"; the estimate spans [{t_est[0]:.9f}, {t_est[-1]:.9f}] s")
    t = t_est[index]
    v_gt = getattr(groundtruth, "v_GI", None)
    p_true, q_true, _ = interpolate_states(t_gt, t, groundtruth.p_GI, groundtruth.q_GI, v_gt)
    R_true = Rotation.from_quat(q_true)
    cov = None if estimate.cov is None else np.asarray(estimate.cov, dtype=float)[index]
    return Association(t=t, index=index, p_GI_est=np.asarray(estimate.p_GI, dtype=float)[index],
                       R_GI_est=Rotation.from_quat(np.asarray(estimate.q_GI)[index]),
                       p_GI_true=p_true, R_GI_true=R_true, cov=cov,
                       dropped_before=int(before.sum()), dropped_after=int(after.sum()),
                       dropped_window=int((~in_window).sum()), dropped_gap=int(in_gap.sum()),
                       max_gt_gap_s=float(gaps[index].max()))


def _window_text(t_start, t_end):
    if t_start is None and t_end is None:
        return ""
    return f" and the window [{'-inf' if t_start is None else t_start}, {'inf' if t_end is None else t_end}] s"
