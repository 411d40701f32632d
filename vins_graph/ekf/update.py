"""MSCKF measurement model (Mourikis and Roumeliotis 2007), batched over features.

A feature seen from clones ``i`` (IMU poses ``R_i, p_i``; camera ``T_IC``) is
measured in normalized image coordinates ``z = pi(p_C)`` with
``p_C = R_CI (R_i^T (p_f - p_i)) + p_CI``.  In world-frame error coordinates::

    d p_I / d theta_i = R_i^T [p_f - p_i]x,   d p_I / d p_i = -R_i^T,   d p_I / d p_f = R_i^T

so each observation's blocks are ``H_f = A R_i^T``, ``H_p = -H_f``,
``H_theta = H_f [p_f - p_i]x`` with ``A = dpi/dp_C R_CI``.  Rows are whitened
(pixel sigma over focal length), stacked per feature, projected onto the left
nullspace of ``H_f`` (complete QR), gated with chi-square and, for the filter,
stacked and compressed by QR when they outnumber the state.

Everything here works on all features of one update at once: observations are
concatenated feature by feature, ``starts`` marks where each feature begins.
"""
from __future__ import annotations

import numpy as np

from ..lie import SO3


def _segment_sum(x, starts):
    return np.add.reduceat(x, starts, axis=0)


def _dpi(p_C):
    """d(x/z, y/z)/d p_C for (M, 3) points."""
    x, y, z = p_C[:, 0], p_C[:, 1], p_C[:, 2]
    J = np.zeros((len(p_C), 2, 3))
    iz = 1.0 / z
    J[:, 0, 0] = J[:, 1, 1] = iz
    J[:, 0, 2] = -x * iz * iz
    J[:, 1, 2] = -y * iz * iz
    return J


def camera_poses(R_GI, p_GI, T_IC):
    """(R_GC, p_GC) of camera poses for (C, 3, 3) IMU rotations and (C, 3) positions."""
    R_IC, p_IC = T_IC[:3, :3], T_IC[:3, 3]
    return R_GI @ R_IC, p_GI + R_GI @ p_IC


def project(R_GC, p_GC, p_f):
    """Camera-frame points (M, 3) of world points (M, 3)."""
    return np.einsum("mji,mj->mi", R_GC, p_f - p_GC)


def triangulate(R_GC, p_GC, uv, starts, iterations=10, tol=1e-9):
    """Multi-view Gauss-Newton on the reprojection error, per feature.

    The start is the linear least-squares point closest to all bearing rays.
    Returns (p_f (F, 3), residual (M, 2) at the solution, parallax_rad (F,),
    converged (F,) bool).
    """
    n_obs = len(uv)
    counts = np.diff(np.append(starts, n_obs))
    owner = np.repeat(np.arange(len(starts)), counts)
    bearing = np.einsum("mij,mj->mi", R_GC, np.column_stack([uv, np.ones(n_obs)]))
    bearing /= np.linalg.norm(bearing, axis=1, keepdims=True)
    ends = starts + counts - 1
    parallax = np.arccos(np.clip(np.einsum("fi,fi->f", bearing[starts], bearing[ends]), -1.0, 1.0))
    A = np.eye(3) - bearing[:, :, None] * bearing[:, None, :]
    A_f = _segment_sum(A, starts)
    b_f = _segment_sum(np.einsum("mij,mj->mi", A, p_GC), starts)
    with np.errstate(all="ignore"):
        try:
            p_f = np.linalg.solve(A_f, b_f[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            p_f = np.stack([np.linalg.lstsq(a, b, rcond=None)[0] for a, b in zip(A_f, b_f)])
        converged = np.zeros(len(starts), dtype=bool)
        for _ in range(iterations):
            p_C = project(R_GC, p_GC, p_f[owner])
            r = uv - p_C[:, :2] / p_C[:, 2:3]
            J = _dpi(p_C) @ np.transpose(R_GC, (0, 2, 1))
            JtJ = _segment_sum(np.transpose(J, (0, 2, 1)) @ J, starts)
            Jtr = _segment_sum(np.einsum("mji,mj->mi", J, r), starts)
            JtJ += 1e-12 * np.trace(JtJ, axis1=1, axis2=2)[:, None, None] * np.eye(3)
            try:
                step = np.linalg.solve(JtJ, Jtr[:, :, None])[:, :, 0]
            except np.linalg.LinAlgError:
                break
            p_f = p_f + step
            converged = np.linalg.norm(step, axis=1) <= tol * (1.0 + np.linalg.norm(p_f, axis=1))
            if converged.all():
                break
        p_C = project(R_GC, p_GC, p_f[owner])
        r = uv - p_C[:, :2] / p_C[:, 2:3]
    return p_f, r, parallax, converged, p_C[:, 2]


def screen(p_f, r, parallax, converged, depth, starts, opts):
    """(poor parallax, failed) per track from :func:`triangulate`'s outputs and the filter's options.

    Failed: not converged, a non-finite point or residual, or a depth outside
    [min_depth_m, max_depth_m] in some view.
    """
    poor = parallax < np.deg2rad(opts["min_parallax_deg"])
    depth_ok = np.minimum.reduceat(np.where(np.isfinite(depth), depth, -1.0), starts) >= opts["min_depth_m"]
    depth_ok &= np.maximum.reduceat(np.nan_to_num(depth, nan=np.inf), starts) <= opts["max_depth_m"]
    finite = np.isfinite(p_f).all(axis=1) & np.logical_and.reduceat(np.isfinite(r).all(axis=1), starts)
    failed = ~poor & ~(converged & depth_ok & finite)
    return poor, failed


def observation_blocks(R_lin, p_lin, p_f_lin, T_IC):
    """World-frame (H_theta, H_p, H_f) of each observation, each (M, 2, 3)."""
    R_GC, p_GC = camera_poses(R_lin, p_lin, T_IC)
    p_C = project(R_GC, p_GC, p_f_lin)
    R_CI = T_IC[:3, :3].T
    H_f = _dpi(p_C) @ R_CI @ np.transpose(R_lin, (0, 2, 1))
    H_th = H_f @ SO3.hat_batch(p_f_lin - p_lin)
    return H_th, -H_f, H_f


def left_nullspace_project(H_x, H_f, r):
    """Project stacked rows of equal-length features onto the left nullspace of H_f.

    Shapes (F, 2m, k), (F, 2m, 3), (F, 2m); returns (F, 2m-3, k), (F, 2m-3).
    """
    Q = np.linalg.qr(H_f, mode="complete")[0]
    N = Q[:, :, 3:]
    Nt = np.transpose(N, (0, 2, 1))
    return Nt @ H_x, np.einsum("fij,fj->fi", Nt, r)
