"""IMU propagation of the EKF: the discrete model, its Jacobian and noise.

Discrete model (midpoint rule, samples ``k`` and ``k+1`` at ``t_k``, ``t_k+1``)::

    w_k   = (gyro_k + gyro_k+1) / 2 - b_g
    R'    = R Exp(w_k dt)
    a_G   = (R (accel_k - b_a) + R' (accel_k+1 - b_a)) / 2          (mean specific force, world)
    v'    = v + (a_G + g) dt
    p'    = p + v dt + (a_G + g) dt^2 / 2

The midpoint rule matters: holding the first sample over the step delays the
acceleration by dt/2 and biases the velocity by about a dt / 2 (1 cm/s at
400 Hz on a 10 m/s^2 manoeuvre), which the filter would report as noise.

Error coordinates (world frame, the project's P0 convention), order
(theta, p, v, b_g, b_a): ``R_true = Exp(theta) R``, ``p_true = p + dp``,
``v_true = v + dv``, additive biases.  In these coordinates one step has::

    Phi_theta,theta = I                     Phi_theta,bg = -R' Jr(w dt) dt
    Phi_v,theta     = -[a_G]x dt            Phi_p,theta  = -[a_G]x dt^2 / 2
    Phi_p,v         = I dt
    d a_G / d b_g   = [R' a'_k+1]x R' Jr(w dt) dt / 2      d a_G / d b_a = -(R + R') / 2

Over an interval the theta column telescopes (Phi_theta,theta = I at every
step), so the interval's ``Phi_v,theta = -[v_end - v_start - g T]x`` and
``Phi_p,theta = -[p_end - p_start - v_start T - g T^2/2]x`` exactly.  The FEJ,
OC and ideal variants rewrite just these two blocks.

Noise: white gyro/accel densities sigma_g, sigma_a and bias random walks, as
in the simulator (``n ~ N(0, sigma^2/dt)`` per sample).  Averaging two samples
halves the per-step variance but correlates neighbouring steps; summed over an
interval the integrated noise is the same as one sample per step, so the
per-step covariance is sigma_g^2 dt on theta and the usual white-acceleration
block sigma_a^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]] on (p, v).
"""
from __future__ import annotations

import numpy as np

from ..lie import SO3

TH, P, V, BG, BA = (slice(3 * i, 3 * i + 3) for i in range(5))


def _exp_jr_batch(phi):
    """Exp(phi) and Jr(phi) for (n, 3) rotation vectors."""
    th = np.linalg.norm(phi, axis=1)
    small = th < 1e-5
    ts = np.where(small, 1.0, th)
    t2 = th * th
    A = np.where(small, 1 - t2 / 6, np.sin(ts) / ts)
    B = np.where(small, 0.5 - t2 / 24, (1 - np.cos(ts)) / ts**2)
    C = np.where(small, 1 / 6 - t2 / 120, (ts - np.sin(ts)) / ts**3)
    W = SO3.hat_batch(phi)
    W2 = W @ W
    eye = np.eye(3)
    R = eye + A[:, None, None] * W + B[:, None, None] * W2
    Jr = eye - B[:, None, None] * W + C[:, None, None] * W2
    return R, Jr


class ImuNoise:
    """Continuous noise densities (calibration units) and the per-step covariance."""

    def __init__(self, calibration):
        c = calibration
        self.sg2, self.sa2 = c.gyro_noise_density**2, c.accel_noise_density**2
        self.sbg2, self.sba2 = c.gyro_random_walk**2, c.accel_random_walk**2

    def step(self, dt):
        Q = np.zeros((15, 15))
        eye = np.eye(3)
        Q[TH, TH] = self.sg2 * dt * eye
        Q[V, V] = self.sa2 * dt * eye
        Q[P, P] = self.sa2 * dt**3 / 3 * eye
        Q[P, V] = Q[V, P] = self.sa2 * dt**2 / 2 * eye
        Q[BG, BG] = self.sbg2 * dt * eye
        Q[BA, BA] = self.sba2 * dt * eye
        return Q


def integrate(R0, p0, v0, bg, ba, t, gyro, accel, gravity):
    """Propagate the mean through samples ``t[0..n]``.

    Returns (R (n+1,3,3), p (n+1,3), v (n+1,3), per-step Phi (n,15,15)), the
    Phi in world-frame error coordinates at the propagated estimates.
    """
    dt = np.diff(t)
    n = len(dt)
    w = 0.5 * (gyro[:-1] + gyro[1:]) - bg
    dR, Jr = _exp_jr_batch(w * dt[:, None])
    R = np.empty((n + 1, 3, 3))
    R[0] = R0
    for k in range(n):
        R[k + 1] = R[k] @ dR[k]
    a_I = accel - ba
    a_G = np.einsum("kij,kj->ki", R, a_I)
    a_mid = 0.5 * (a_G[:-1] + a_G[1:])
    acc = a_mid + gravity
    v = np.empty((n + 1, 3))
    p = np.empty((n + 1, 3))
    v[0], p[0] = v0, p0
    v[1:] = v0 + np.cumsum(acc * dt[:, None], axis=0)
    p[1:] = p0 + np.cumsum(v[:-1] * dt[:, None] + 0.5 * acc * (dt**2)[:, None], axis=0)

    R1Jr = R[1:] @ Jr * dt[:, None, None]                  # d theta' / d(-b_g)
    da_dbg = 0.5 * SO3.hat_batch(a_G[1:]) @ R1Jr
    da_dba = -0.5 * (R[:-1] + R[1:])
    ha = SO3.hat_batch(a_mid)
    dt1, dt2 = dt[:, None, None], 0.5 * (dt**2)[:, None, None]
    Phi = np.zeros((n, 15, 15))
    Phi[:, range(15), range(15)] = 1.0
    Phi[:, TH, BG] = -R1Jr
    Phi[:, V, TH] = -ha * dt1
    Phi[:, V, BG] = da_dbg * dt1
    Phi[:, V, BA] = da_dba * dt1
    Phi[:, P, TH] = -ha * dt2
    Phi[:, P, V] = np.eye(3) * dt1
    Phi[:, P, BG] = da_dbg * dt2
    Phi[:, P, BA] = da_dba * dt2
    return R, p, v, Phi


def interval(R0, p0, v0, bg, ba, t, gyro, accel, gravity, noise: ImuNoise):
    """Propagate over one interval: end state, interval Phi and Q (world error coordinates)."""
    R, p, v, Phis = integrate(R0, p0, v0, bg, ba, t, gyro, accel, gravity)
    Phi = np.eye(15)
    Q = np.zeros((15, 15))
    dts = np.diff(t)
    Qk = noise.step(dts[0]) if len(dts) else None
    uniform = len(dts) and np.ptp(dts) < 1e-12
    for k in range(len(dts)):
        F = Phis[k]
        Phi = F @ Phi
        Q = F @ Q @ F.T + (Qk if uniform else noise.step(dts[k]))
    return R[-1], p[-1], v[-1], Phi, Q


def theta_column(p_start, v_start, p_end, v_end, T, gravity):
    """The interval's (Phi_p,theta, Phi_v,theta) blocks written from the two ends' states."""
    dv = v_end - v_start - gravity * T
    dp = p_end - p_start - v_start * T - 0.5 * gravity * T * T
    return -SO3.hat(dp), -SO3.hat(dv)
