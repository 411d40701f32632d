"""Every smart factor's triangulation at once, as GTSAM's ``triangulateSafe`` does it for one.

GTSAM's smart projection factors triangulate their landmark inside
``linearize``, one factor at a time: a DLT (Eigen's Jacobi SVD of the 2m x 4
system), then, with ``enableEPI``, Levenberg-Marquardt on the point alone
(``triangulation.cpp``'s ``optimize``: lambda 1, factor 10, absolute error
tolerance 1, relative 1e-5, at most 100 iterations), then the checks of
``triangulateSafe``.  On a window of the 60 s circle (102 tracks, 1300 views)
that is 3.6 ms of the smart factors' 6 ms.  This module runs the same steps
for all tracks in numpy:

* DLT on the zero-padded stack of every track's system (padding rows add no
  singular value); rank = singular values above ``rank_tolerance``; rank < 3 is
  degenerate;
* the same Levenberg-Marquardt, one state machine per track (lambda, error,
  iteration count; a step is taken when its model fidelity exceeds 1e-3; a
  point behind a camera gets GTSAM's constant ``2 fx`` residual there);
* the checks in GTSAM's order: behind a camera (any view), farther than
  ``landmark_distance`` from a camera, worst reprojection error above
  ``outlier_px``.

It always triangulates afresh, where GTSAM reuses a factor's last point
while no camera moved by more than 1e-5 (an element-wise test that a world
rotation can flip).  tests/test_triangulation.py checks it against GTSAM's
factors on simulated windows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VALID, DEGENERATE, BEHIND_CAMERA, FAR_POINT, OUTLIER = range(5)
STATUS_NAMES = ("valid", "degenerate", "behind_camera", "far_point", "outlier")


def status_of(result):
    """The status code of a gtsam TriangulationResult (its five states are exclusive)."""
    if result.valid():
        return VALID
    if result.degenerate():
        return DEGENERATE
    if result.behindCamera():
        return BEHIND_CAMERA
    return FAR_POINT if result.farPoint() else OUTLIER

# triangulation.cpp's optimize() and LevenbergMarquardtParams' legacy defaults
_LAMBDA0, _LAMBDA_FACTOR, _LAMBDA_MAX = 1.0, 10.0, 1e5
_ABS_TOL, _REL_TOL, _MAX_ITER, _MIN_FIDELITY = 1.0, 1e-5, 100, 1e-3


@dataclass(frozen=True)
class TriangulationParams:
    rank_tolerance: float
    refine: bool                   # GTSAM's enableEPI
    landmark_distance: float       # <= 0: no test
    outlier_px: float              # <= 0: no test


def _residuals(K, R, t, uv, P):
    """Residuals (2, n) in pixels, d residual / d P (2, 3, n) and depths (n,), all in component-major layout.

    ``R`` (3, 3, n) is R_CW, ``t`` (3, n) t_WC, ``uv`` (2, n), ``P`` (3, n): every operation is on
    contiguous length-n rows (numpy is slow on stacks of 3-vectors).
    """
    fx, fy, s, cx, cy = K
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):   # a corrupted pose: NaN, not warnings
        d = P - t
        x, y, z = (R[i, 0] * d[0] + R[i, 1] * d[1] + R[i, 2] * d[2] for i in range(3))
        iz = 1.0 / z
        a = fx * x + s * y
        r = np.stack([a * iz + cx - uv[0], fy * y * iz + cy - uv[1]])
        # d pi / d p_C = [[fx, s, -(fx x + s y) / z], [0, fy, -fy y / z]] / z, times R_CW
        c0, c1, c2 = fx * iz, s * iz, -a * iz * iz
        e1, e2 = fy * iz, -fy * y * iz * iz
        J = np.stack([c0 * R[0] + c1 * R[1] + c2 * R[2], e1 * R[1] + e2 * R[2]])
    behind = z <= 0
    if behind.any():
        # TriangulationFactor: a point behind the camera costs a constant 2 fx per axis, with a zero Jacobian
        r[:, behind] = 2.0 * fx
        J[:, :, behind] = 0.0
    return r, J, z


def _starts(track):
    return np.flatnonzero(np.r_[True, track[1:] != track[:-1]])


def _sum(x, starts):
    """Per-track sums along the last axis (a track's views are consecutive, one at least)."""
    return np.add.reduceat(x, starts, axis=-1)


def triangulate(track, nt, R_WC, t_WC, uv, K, params: TriangulationParams):
    """Points (nt, 3) and statuses (nt,) of ``nt`` tracks.

    ``track`` (n,) is each view's track (the views of a track consecutive, in
    the factor's order), ``R_WC`` (n, 3, 3), ``t_WC`` (n, 3) the camera poses,
    ``uv`` (n, 2) the (undistorted) pixels, ``K = (fx, fy, skew, cx, cy)``.
    """
    track = np.asarray(track)
    n = len(track)
    status = np.full(nt, VALID)
    points = np.full((nt, 3), np.nan)
    if nt == 0:
        return points, status
    counts = np.bincount(track, minlength=nt)
    if counts.min() < 1 or np.any(np.diff(track) < 0):
        raise ValueError("every track needs a view, and a track's views must be consecutive")
    fx, fy, s, cx, cy = K
    R = np.ascontiguousarray(np.transpose(R_WC, (1, 2, 0)).transpose(1, 0, 2))    # R_CW, (3, 3, n)
    t = np.ascontiguousarray(t_WC.T)
    u = np.ascontiguousarray(uv.T)
    # each view's two DLT rows u P_2 - P_0 and v P_2 - P_1, P = K [R_CW | -R_CW t_WC]
    Rt = -(R[:, 0] * t[0] + R[:, 1] * t[1] + R[:, 2] * t[2])                     # (3, n)
    M = np.concatenate([R, Rt[:, None]], axis=1)                                    # (3, 4, n)
    a1 = u[0] * M[2] - (fx * M[0] + s * M[1] + cx * M[2])
    a2 = u[1] * M[2] - (fy * M[1] + cy * M[2])
    status[counts < 2] = DEGENERATE
    st = _starts(track)
    finite = np.isfinite(a1).all(axis=0) & np.isfinite(a2).all(axis=0)
    if not finite.all():             # a corrupted pixel or pose: that track is degenerate, the others go on
        status[_sum((~finite).astype(float), st) > 0] = DEGENERATE
        a1[:, ~finite] = 0.0
        a2[:, ~finite] = 0.0
    # A^T A per track (4 x 4): its eigenvectors are A's right singular vectors, its eigenvalues the
    # squared singular values (the 2m x 4 SVD of GTSAM's DLT, for every track in one call)
    AtA = _sum((a1[:, None] * a1[None] + a2[:, None] * a2[None]).reshape(16, n), st)
    lam, V = np.linalg.eigh(np.moveaxis(AtA.reshape(4, 4, nt), 2, 0))
    sv = np.sqrt(np.maximum(lam[:, ::-1], 0.0))
    status[(sv > params.rank_tolerance).sum(axis=1) < 3] = DEGENERATE
    h = V[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        points = h[:, :3] / h[:, 3:]
    status[~np.isfinite(points).all(axis=1) & (status == VALID)] = DEGENERATE
    ok = status == VALID
    Pt = np.ascontiguousarray(points.T)
    if params.refine and ok.any():
        sub = ok[track]                                   # the views of the tracks to refine
        renum = np.cumsum(ok) - 1
        Pt[:, ok] = _refine(renum[track[sub]], R[:, :, sub], t[:, sub], u[:, sub], K, Pt[:, ok])
    # triangulateSafe's checks, in its order
    r, _, z = _residuals(K, R, t, u, Pt[:, track])
    behind = _sum((z <= 0).astype(float), st) > 0
    far = np.zeros(nt, bool)
    if params.landmark_distance > 0:
        with np.errstate(invalid="ignore", over="ignore"):
            dist = np.sqrt(((Pt[:, track] - t) ** 2).sum(axis=0))
        far = _sum((dist > params.landmark_distance).astype(float), st) > 0
    outlier = np.zeros(nt, bool)
    if params.outlier_px > 0:
        outlier = np.maximum.reduceat(np.sqrt((r * r).sum(axis=0)), st) > params.outlier_px
    for bad, code in ((behind, BEHIND_CAMERA), (far, FAR_POINT), (outlier, OUTLIER)):
        status[ok & bad & (status == VALID)] = code
    points = np.ascontiguousarray(Pt.T)
    points[status != VALID] = np.nan          # no point where the triangulation failed
    return points, status


_PIVOT_RATIO = 2.0 ** -24       # gtsam 4.3's Cholesky: every pivot R_ii^2 >= 2^-24 A_ii


def _solve(A, b):
    """x (3, m) with A x = b for each of m 3 x 3 systems; NaN where GTSAM's Cholesky would refuse it.

    GTSAM's Levenberg-Marquardt factors JtJ + lambda I by Cholesky and throws
    when a pivot falls below 2^-24 of its diagonal entry (a short-baseline
    two-view track at lambda = 1 does); it takes that as a rejected step and
    raises lambda.  The same test here, on all the systems at once.
    """
    a00, a01, a02 = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    a11, a12, a22 = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        l00 = np.sqrt(a00)
        l10, l20 = a01 / l00, a02 / l00
        d1 = a11 - l10 * l10
        l11 = np.sqrt(d1)
        l21 = (a12 - l20 * l10) / l11
        d2 = a22 - l20 * l20 - l21 * l21
        l22 = np.sqrt(d2)
        ok = (a00 > 0) & (d1 >= _PIVOT_RATIO * a11) & (d1 > 0) & (d2 >= _PIVOT_RATIO * a22) & (d2 > 0)
        # L y = b, then L^T x = y
        y0 = b[:, 0] / l00
        y1 = (b[:, 1] - l10 * y0) / l11
        y2 = (b[:, 2] - l20 * y0 - l21 * y1) / l22
        x2 = y2 / l22
        x1 = (y1 - l21 * x2) / l11
        x0 = (y0 - l10 * x1 - l20 * x2) / l00
    x = np.stack([x0, x1, x2])
    x[:, ~(ok & np.isfinite(x).all(axis=0))] = np.nan
    return x


def _refine(track, R, t, u, K, P):
    """GTSAM's Levenberg-Marquardt on each point alone, all tracks stepping together.

    One pass is one ``tryLambda`` for every track still optimizing; a track
    relinearizes when its iteration ends (a step taken, a negligible cost
    change, or lambda at its bound) and the convergence test says go on.
    Component-major arrays: ``P`` (3, nt).
    """
    nt = P.shape[1]
    st = _starts(track)
    P = P.copy()
    lam = np.full(nt, _LAMBDA0)
    iters = np.zeros(nt, int)

    def error(P):
        r, D, _ = _residuals(K, R, t, u, P[:, track])
        return 0.5 * _sum((r * r).sum(axis=0), st), r, D

    def normal(D, r):
        JtJ = _sum(D[0][:, None] * D[0][None] + D[1][:, None] * D[1][None], st)      # (3, 3, nt)
        return np.moveaxis(JtJ, 2, 0), _sum(D[0] * r[0] + D[1] * r[1], st).T     # (nt, 3, 3), (nt, 3)

    err, r, D = error(P)                     # r, D: at the current P of each track
    active = err > 0.0                       # errorTol 0
    outer_err = err.copy()                   # the error when the current iteration started
    J_lin, r_lin = D.copy(), r.copy()        # the current iteration's linearization
    JtJ, Jtr = normal(D, r)
    eye = np.eye(3)
    while active.any():
        step = np.zeros((3, nt))
        step[:, active] = _solve(JtJ[active] + lam[active, None, None] * eye, -Jtr[active])
        sv = step[:, track]
        lin = r_lin + (J_lin * sv[None]).sum(axis=1)
        lin_change = err - 0.5 * _sum((lin * lin).sum(axis=0), st)   # the old linearized error is err
        cand = P + step
        new_err, r_new, D_new = error(cand)
        cost_change = err - new_err
        valid = active & (lin_change >= 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            success = valid & (lin_change > np.finfo(float).eps * err) & (cost_change / lin_change > _MIN_FIDELITY)
        stop_search = valid & ~success & (np.abs(cost_change) < _REL_TOL * err)
        P[:, success] = cand[:, success]
        err = np.where(success, new_err, err)
        took = success[track]
        r = np.where(took, r_new, r)
        D = np.where(took, D_new, D)
        lam[success] /= _LAMBDA_FACTOR
        iters[success] += 1
        raise_lam = active & ~success & ~stop_search
        lam[raise_lam] *= _LAMBDA_FACTOR
        ended = success | stop_search | (raise_lam & (lam >= _LAMBDA_MAX))
        # NonlinearOptimizer's loop test on the errors before and after the iteration
        dec = outer_err - err
        with np.errstate(divide="ignore", invalid="ignore"):
            converged = (err <= 0.0) | (dec / outer_err <= _REL_TOL) | (dec <= _ABS_TOL)
        finished = ended & (converged | (iters >= _MAX_ITER) | ~np.isfinite(outer_err))
        active &= ~finished
        relin = ended & active
        if relin.any():
            outer_err = np.where(relin, err, outer_err)
            sel = relin[track]
            J_lin = np.where(sel, D, J_lin)
            r_lin = np.where(sel, r, r_lin)
            nJ, nr = normal(D, r)
            JtJ[relin], Jtr[relin] = nJ[relin], nr[relin]
    return P
