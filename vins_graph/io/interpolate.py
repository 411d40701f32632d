"""The one interpolator of sampled trajectories (ground truth, trajectory files, evaluation).

Between the samples ``k`` and ``k+1`` that bracket ``t`` (``s = (t - t_k) / h``):

* orientation: slerp, ``R = R_k Exp(s Log(R_k^T R_k+1))``;
* position: the cubic Hermite spline through ``(p_k, v_k)`` and ``(p_k+1, v_k+1)``
  when velocities are given (and finite), else linear;
* velocity and any other column (biases): linear.

Against the simulator's SE(3) spline turning at up to 3.5 rad/s about a
wandering axis and moving at up to 1.8 m/s (``tests/test_interpolate.py``),
sampled at 20 Hz: position 0.004 mm (linear: 0.67 mm), orientation 0.09 deg,
velocity 3 mm/s; sampled at 400 Hz, as the simulator writes its ground truth:
below 2e-6 m and 2e-4 deg.

Every method is exact at the samples, so data whose times fall on samples
(the simulator's camera frames on its IMU samples) see the samples themselves.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def interpolate_states(t_ref, t, p, q, v=None, linear=()):
    """``(p, q, v, [linear...])`` at times ``t`` inside ``[t_ref[0], t_ref[-1]]`` (clipped to it).

    ``q`` are quaternions x, y, z, w (returned with w >= 0), ``v`` world-frame
    velocities or None (then the returned velocity is None and positions are
    linear), ``linear`` further (N, k) arrays interpolated linearly.
    """
    t_ref = np.asarray(t_ref, dtype=float)
    t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), t_ref[0], t_ref[-1])
    p = np.asarray(p, dtype=float)
    k = np.clip(np.searchsorted(t_ref, t, side="right") - 1, 0, len(t_ref) - 2)
    h = t_ref[k + 1] - t_ref[k]
    s = (t - t_ref[k]) / h
    lerp = lambda a: (np.asarray(a, float)[k] * (1 - s)[:, None]  # noqa: E731
                      + np.asarray(a, float)[k + 1] * s[:, None])
    hermite = v is not None and np.all(np.isfinite(v))
    if hermite:
        v = np.asarray(v, dtype=float)
        s2, s3 = s * s, s * s * s
        h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
        pos = (h00[:, None] * p[k] + (h10 * h)[:, None] * v[k] + h01[:, None] * p[k + 1]
               + (h11 * h)[:, None] * v[k + 1])
    else:
        pos = lerp(p)
    # slerp between the bracketing samples only (a query costs O(1), not a pass over every sample)
    q = np.asarray(q, dtype=float)
    R_k = Rotation.from_quat(q[k])
    step = (R_k.inv() * Rotation.from_quat(q[k + 1])).as_rotvec()
    quat = (R_k * Rotation.from_rotvec(step * s[:, None])).as_quat()
    at_sample = s == 0
    quat[at_sample] = q[k[at_sample]] / np.linalg.norm(q[k[at_sample]], axis=1, keepdims=True)
    quat = np.where(quat[:, 3:4] < 0, -quat, quat)
    vel = lerp(v) if v is not None else None
    return (pos, quat, vel, *[lerp(a) for a in linear])
