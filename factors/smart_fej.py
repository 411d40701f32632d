"""First-estimate Jacobians for smart projection factors (point eliminated by Schur complement).

A smart factor's whitened residual for view a of a track is
``r_a = (pi(K, T_WC_a^-1 P) - z_a) / sigma`` with ``T_WC_a = X_a * T_BC``.  With
the body-side pose perturbation of ``Pose3.retract`` (``R Exp(w), t + R rho``)
and the point in the body frame ``q = R^T (P - t)``::

    p_C     = R_BC^T (q - t_BC)
    dp_C/dw = R_BC^T [q]x        dp_C/drho = -R_BC^T        dp_C/dP = R_BC^T R^T

so ``F_a = d pi/dp_C [dp_C/dw, dp_C/drho] / sigma`` and ``E_a = d pi/dp_C dp_C/dP / sigma``.
Eliminating the point gives, per track with ``M = (E^T E)^-1``::

    H_ab = delta_ab F_a^T F_a - F_a^T E_a M E_b^T F_b
    g_a  = F_a^T r_a - F_a^T E_a M sum_b E_b^T r_b

FEJ: F and E are evaluated with the frozen poses at x_lin and the point at its
current estimate P (triangulated at the current poses), r at the current
estimate.  The point is a variable of its own that is in no prior, so, as every
other such variable, it keeps its current value: this is Basalt's FEJ, where a
landmark's Jacobians use its current estimate.  Triangulating the point afresh
from the x_lin poses instead mixes poses frozen at different times into a point
that fits none of them; its lever arms ``q`` then bias every Jacobian, and the
smoother drifts along the weakly observable yaw-rate / gyro-bias direction
(three 30 s circle runs: ATE 2.0-2.8 m with that point, 0.95-1.8 m with this one).
Because a yaw or a translation of the whole world moves every pose and the
point together, ``F n_pose + E n_point = 0`` at x_lin for any point, so
``H n = 0`` and ``n^T g = 0`` exactly, whatever the current estimate.
"""
import numpy as np

from .triangulation import VALID, _starts, _sum, triangulate


def _poses(values, keys, unique=None):
    """(R (n, 3, 3), t (n, 3)) of the pose keys, each looked up once (``unique``: np.unique's
    (values, inverse) of the keys, when the caller has it)."""
    uniq, inv = unique if unique is not None else np.unique(np.asarray(keys, dtype=np.uint64), return_inverse=True)
    poses = [values.atPose3(int(k)) for k in uniq]
    R = np.array([p.rotation().matrix() for p in poses])
    t = np.array([p.translation() for p in poses])
    return R[inv], t[inv]


def triangulate_tracks(tracks, values, calib, triangulation):
    """(points (nt, 3), statuses (nt,)) of the tracks' points at ``values``, all at once
    (:func:`factors.triangulation.triangulate`)."""
    K, R_BC, t_BC, _ = calib
    if not tracks:
        return np.zeros((0, 3)), np.zeros(0, dtype=int)
    keys = [k for _, ks, _ in tracks for k in ks]
    track = np.repeat(np.arange(len(tracks)), [len(ks) for _, ks, _ in tracks])
    R, t = _poses(values, keys)
    return triangulate(track, len(tracks), R @ R_BC, t + R @ t_BC, np.concatenate([uv for _, _, uv in tracks]), K,
                       triangulation)


def smart_fej_system(tracks, lin, cur, calib, layout, triangulation):
    """Dense (H, g) over ``layout`` of smart factors linearized FEJ-style, and each track's status.

    ``tracks``: list of (factor, keys, uv) with ``uv`` (m, 2) undistorted pixels;
    ``calib`` = (K5, R_BC, t_BC, sigma) with K5 = (fx, fy, skew, cx, cy);
    ``triangulation``: :class:`factors.triangulation.TriangulationParams`.
    Each point is triangulated afresh at ``cur`` (:func:`triangulate_tracks`, GTSAM's
    ``triangulateSafe`` for all tracks at once).
    ``lin`` may be ``cur`` (no frozen variable), and then (H, g) is what GTSAM's smart
    factors give there.  Degenerate, outlier or behind-camera tracks contribute nothing
    (ZERO_ON_DEGENERACY), as in gtsam, nor do tracks behind a camera at the frozen poses.
    The statuses are the triangulation's :data:`factors.triangulation.STATUS_NAMES` codes.
    """
    K, R_BC, t_BC, sigma = calib
    H = np.zeros((layout.dim, layout.dim))
    g = np.zeros(layout.dim)
    if not tracks:
        return H, g, np.zeros(0, dtype=int)
    points, status = triangulate_tracks(tracks, cur, calib, triangulation)
    rows = np.flatnonzero(status == VALID)
    if not len(rows):
        return H, g, status
    keys = [k for i in rows for k in tracks[i][1]]
    track = np.repeat(np.arange(len(rows)), [len(tracks[i][1]) for i in rows])
    z_meas = np.concatenate([tracks[i][2] for i in rows])
    uniq, inv = np.unique(np.asarray(keys, dtype=np.uint64), return_inverse=True)
    R_c, t_c = _poses(cur, keys, (uniq, inv))
    R_l, t_l = (R_c, t_c) if lin is cur else _poses(lin, keys, (uniq, inv))
    offsets = np.array([layout.offset[int(k)] for k in uniq])[inv]
    # tracks behind a frozen pose or ill-conditioned there are left out of (H, g); their status stays
    # the triangulation's, as gtsam's factors report it (the smoother's health check reads it)
    Hk, gk, blk = _schur(K, R_BC, t_BC, sigma, track, len(rows), offsets, R_l, t_l,
                         R_c, t_c, points[rows][track], z_meas, lin is cur)
    if len(blk):
        H[np.ix_(blk, blk)] += Hk
        g[blk] += gk
    return H, g, status


def _cm(x):
    """Component-major copy: (n, ...) -> (..., n), contiguous."""
    return np.ascontiguousarray(np.moveaxis(x, 0, -1))


def _schur(K, R_BC, t_BC, sigma, track, nt, offsets, R_l, t_l, R_c, t_c, P, z_meas, same):
    """The point-eliminated system of ``nt`` tracks (views consecutive per track) on their pose blocks.

    Returns (Hk, gk, blk): Hk, gk over the rows ``blk`` of the layout.  A track behind a camera (at
    either set of poses), with a non-finite Jacobian or residual, or with an ill-conditioned point
    block is left out.  Component-major arrays throughout (numpy is slow on stacks of tiny
    matrices); per-track and per-key sums are one ``reduceat`` each.
    """
    fx, fy, sk, cx, cy = K
    n = len(track)
    Rl, tl, Pc = _cm(R_l), _cm(t_l), _cm(P)                   # (3, 3, n), (3, n), (3, n)
    d = Pc - tl
    q = np.stack([Rl[0, i] * d[0] + Rl[1, i] * d[1] + Rl[2, i] * d[2] for i in range(3)])   # R^T (P - t)
    qc = q - t_BC[:, None]
    pc = [R_BC[0, i] * qc[0] + R_BC[1, i] * qc[1] + R_BC[2, i] * qc[2] for i in range(3)]   # R_BC^T (q - t_BC)
    z_l = pc[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = 1.0 / z_l
        a = fx * pc[0] + sk * pc[1]
        if same:                                   # the residual's pixels: at the current poses
            z_c = z_l
            u = np.stack([a * iz + cx, fy * pc[1] * iz + cy])
        else:
            Rc, tc = _cm(R_c), _cm(t_c)
            dc = Pc - tc
            qq = np.stack([Rc[0, i] * dc[0] + Rc[1, i] * dc[1] + Rc[2, i] * dc[2] for i in range(3)]) - t_BC[:, None]
            pcc = [R_BC[0, i] * qq[0] + R_BC[1, i] * qq[1] + R_BC[2, i] * qq[2] for i in range(3)]
            z_c = pcc[2]
            u = np.stack([(fx * pcc[0] + sk * pcc[1]) / z_c + cx, fy * pcc[1] / z_c + cy])
        r = (u - z_meas.T) / sigma                                                    # (2, n)
        # d pi / d p_C (2 x 3) times R_BC^T: the derivative by the body-frame point q, whitened
        D0 = np.stack([fx * iz, sk * iz, -a * iz * iz])
        D1 = np.stack([np.zeros(n), fy * iz, -fy * pc[1] * iz * iz])
        C = np.stack([np.stack([(D[0] * R_BC[j, 0] + D[1] * R_BC[j, 1] + D[2] * R_BC[j, 2]) for j in range(3)])
                      for D in (D0, D1)]) / sigma                                     # (2, 3, n)
    # F = C [[q]x, -I] (pose: body-side rotation, then translation), E = C R^T (point)
    Cq = np.stack([C[:, 1] * q[2] - C[:, 2] * q[1], C[:, 2] * q[0] - C[:, 0] * q[2],
                   C[:, 0] * q[1] - C[:, 1] * q[0]], axis=1)                           # C [q]x, (2, 3, n)
    F = np.concatenate([Cq, -C], axis=1)                                              # (2, 6, n)
    E = np.stack([C[:, 0] * Rl[j, 0] + C[:, 1] * Rl[j, 1] + C[:, 2] * Rl[j, 2] for j in range(3)], axis=1)
    starts = _starts(track)
    behind = _sum(((z_l <= 0) | (z_c <= 0)).astype(float), starts) > 0
    finite = np.isfinite(F).all(axis=(0, 1)) & np.isfinite(E).all(axis=(0, 1)) & np.isfinite(r).all(axis=0)
    bad = behind | (_sum((~finite).astype(float), starts) > 0)
    # a dropped track's views are zeroed, not just masked: the sums below would carry an inf or NaN
    keep = ~bad[track]
    F[:, :, ~keep] = 0.0
    E[:, :, ~keep] = 0.0
    r[:, ~keep] = 0.0
    # per-track sums: E^T E and E^T r
    EtE = (E[:, :, None] * E[:, None, :]).sum(axis=0).reshape(9, n)
    Etr = (E * r[:, None]).sum(axis=0)
    tsum = _sum(np.concatenate([EtE, Etr]), starts)                 # (12, nt)
    A = np.moveaxis(tsum[:9].reshape(3, 3, nt), 2, 0)
    ev = np.linalg.eigvalsh(A)
    good = ~bad & (ev[:, 0] > 1e-12 * ev[:, 2])                  # condition number below 1e12
    M = np.zeros_like(A)
    M[good] = np.linalg.inv(A[good])
    use = good[track]
    v = np.einsum("nij,jn->in", M, tsum[9:])[:, track]                                # M_t E_t^T r_t per view, (3, n)
    W = (F[:, :, None] * E[:, None, :]).sum(axis=0)                                   # F^T E, (6, 3, n)
    FtF = (F[:, :, None] * F[:, None, :]).sum(axis=0).reshape(36, n)
    ga = (F * r[:, None]).sum(axis=0) - (W * v[None]).sum(axis=1)                     # (6, n)
    # per-key sums of F^T F and of the gradient
    ukeys, kpos = np.unique(offsets, return_inverse=True)
    order = np.argsort(kpos, kind="stable")
    kst = np.flatnonzero(np.r_[True, np.diff(kpos[order]) != 0])
    ksum = np.add.reduceat(np.concatenate([FtF, ga])[:, order] * use[order], kst, axis=1)   # (42, nk)
    nk = len(ukeys)
    Hk = np.zeros((6 * nk, 6 * nk))
    d6 = 6 * np.arange(nk)
    for i in range(6):
        Hk[d6 + i, (d6[:, None] + np.arange(6)).T] = ksum[6 * i:6 * i + 6]
    gk = ksum[36:].T.ravel()
    # the point elimination: -sum over tracks of (sum_a W_a) M (sum_b W_b)^T, the views at their keys
    # G (track, point axis, key rows) holds each view's W^T at its track and key (summed, should a
    # track see a key twice)
    obs = np.flatnonzero(use)
    at = ((track[obs] * 3)[None, :, None] + np.arange(3)[:, None, None]) * (6 * nk) \
        + (6 * kpos[obs])[None, :, None] + np.arange(6)[None, None, :]               # (3, m, 6)
    G = np.bincount(at.ravel(), weights=np.transpose(W[:, :, obs], (1, 2, 0)).ravel(),
                    minlength=nt * 3 * 6 * nk).reshape(nt, 3, 6 * nk)
    Hk -= G.reshape(3 * nt, 6 * nk).T @ (M @ G).reshape(3 * nt, 6 * nk)
    blk = (ukeys[:, None] + np.arange(6)).ravel()            # the rows/columns the keys occupy
    return Hk, gk, blk
