"""Magneto-inertial EKF: IMU propagation with the world field B^G in the state, array updates.

State ``(R, p, v, b_g, b_a, B)``: the IMU state of :mod:`vins_graph.ekf` and
``B = B^G(p)``, the world field at the IMU (Caruso et al., CDC 2019).  Error
order (theta, p, v, b_g, b_a, B), 18 states.

Propagation (eq. 12 of the paper): ``dB/dt = grad B^G v = R G^I R^T v``, with
``G^I`` the array's gradient fit (an input, like the gyro).  Between two
array samples at t_a, t_b the IMU is integrated as in :mod:`vins_graph.ekf.imu`
(midpoint rule) and, with ``W_j = R_j G_j R_j^T v_j`` at each IMU sample and
``G_j`` interpolated linearly between the fits at t_a and t_b,

    B_j+1 = B_j + dt/2 (W_j + W_j+1)                   (trapezoid, second order like the IMU rule)

Its Jacobian, in world-frame error (``R = Exp(theta) R_est``, additive B):
``dW = A_th theta + A_v dv`` with ``A_th = Gw [v]x - [Gw v]x`` and ``A_v = Gw``
(``Gw = R G R^T``), so the B row of one step's Phi is
``dt/2 (A_th,j S_th + A_v,j S_v + (A_th,j+1 Phi_th + A_v,j+1 Phi_v))``, the
last two through that step's IMU Phi.  So the field's increments on the
velocity, the gyro bias and the accelerometer bias (the paper's ``Delta B_v``,
``Delta B_g``, ``Delta B_a``) are integrated with the same trapezoid: each
step adds ``dt/2`` times ``A_v`` (and ``A_th``) applied to the velocity (and
rotation) Jacobians of its two ends, and the bias columns of those come from
the IMU's own discrete model.  The paper's footnote 3 holds here too:
the model is not log-linear, so tests/test_magnav.py checks every Phi
against finite differences of this discrete model.

Noise: the IMU's, plus the gradient fit's.  ``G`` enters B as
``R D(v^I) g`` (g its 5 free entries, ``D`` the array model's design block);
over one interval its sensitivity is ``Gamma = sum dt/2 (R_j D(v_j^I) + R_j+1 D(v_j+1^I))``
and ``Q_BB += Gamma C_g Gamma^T`` with C_g the fit's covariance.  (Each fit
enters two intervals through the interpolation; counting it once per
interval, as if held, gives the same long-run variance.)

Update at every array sample: ``y = B^I_fit``, ``h = R^T B``; world-frame
``H = [R^T [B]x, 0, 0, 0, 0, R^T]``, R the fit's B covariance (for the cube
its B and G estimates are uncorrelated, so the update and the next
interval's input noise are independent).

Variants (``mi:VARIANT``, error coordinates as strategies)
    std   world-frame error (MI-EKF of the paper's ref. [3]): the yaw direction's
          B block, ``g x B``, moves with the estimate.
    ri    right-invariant error on SE_3(3): ``R = Exp(xi_th) R_est``,
          ``v = Exp(xi_th) v_est + Jl xi_v`` and likewise p and B (eq. 34);
          to first order ``xi_B = dB + [FB]x theta``.  The unobservable
          directions, yaw ``(g, 0, 0, 0, 0, 0)`` and the translations, do not
          depend on the estimate, and ``H = [0, 0, 0, 0, 0, R^T]``.
"""
from __future__ import annotations

import numpy as np

from ..conventions import UP_G
from ..ekf.field import FB, N_STATE
from ..ekf.imu import BA, BG, TH, ImuNoise, P, V, integrate
from ..errors import ConfigError, DatasetError
from ..estimators import RunResult, resolve_initial
from ..io import Estimate
from ..io.mag import gradient_design
from ..lie import SO3
from ..magnetic import field_fit_for, vec_of_free

DEFAULTS = {"gradient_warn_uT_per_m": None}   # None: 3x the norm of each fit's gradient noise


def _design_block(v_I):
    """d(G v_I)/d(g) for the 5 free gradient entries: (n, 3, 5)."""
    return gradient_design(v_I)[:, 3:].reshape(-1, 3, 5)


class WorldError:
    name = "world"

    @staticmethod
    def state_map(p, v, Bw):
        """d(own error)/d(world error), 18x18."""
        return np.eye(N_STATE)

    @staticmethod
    def inject(R, p, v, Bw, dx):
        return SO3.exp(dx[TH]) @ R, p + dx[P], v + dx[V], Bw + dx[FB]

    @staticmethod
    def yaw_direction(p, v, Bw):
        """The yaw direction (18,) at an estimate, in world-frame error: g x (p, v, B), and g on theta."""
        n = np.zeros(N_STATE)
        n[TH] = UP_G
        n[P], n[V], n[FB] = np.cross(UP_G, p), np.cross(UP_G, v), np.cross(UP_G, Bw)
        return n

    @staticmethod
    def basis(p, v, Bw):
        """The four unobservable directions (18x4: yaw, x, y, z) at an estimate, in world-frame error."""
        N = np.zeros((N_STATE, 4))
        N[:, 0] = WorldError.yaw_direction(p, v, Bw)
        N[P, 1:4] = np.eye(3)
        return N


class RightInvariantError(WorldError):
    name = "right-invariant SE_3(3)"

    @staticmethod
    def state_map(p, v, Bw):
        M = np.eye(N_STATE)
        M[P, TH], M[V, TH], M[FB, TH] = SO3.hat(p), SO3.hat(v), SO3.hat(Bw)
        return M

    @staticmethod
    def inject(R, p, v, Bw, dx):
        E, J = SO3.exp(dx[TH]), SO3.Jl(dx[TH])
        return E @ R, E @ p + J @ dx[P], E @ v + J @ dx[V], E @ Bw + J @ dx[FB]


VARIANTS = {"std": WorldError, "ri": RightInvariantError}


def field_jacobian_world(R, Bw):
    """d(R^T B)/d(world-frame error) over the 18-state block: ``[R^T [B]x, 0, 0, 0, 0, R^T]``."""
    H = np.zeros((3, N_STATE))
    H[:, TH] = R.T @ SO3.hat(Bw)
    H[:, FB] = R.T
    return H


def initial_covariance_world(P0, R, B_I, C_B):
    """The 18-state world-frame P at the start: ``B = R B^I``, so ``dB = -[B]x theta + R n_B``."""
    Bw = R @ B_I
    J = np.eye(N_STATE)[:, :15].copy()
    J[FB, TH] = -SO3.hat(Bw)
    P = J @ P0 @ J.T
    P[FB, FB] += R @ C_B @ R.T
    return Bw, P


def step_jacobians(R, v, Phis, G_I, dts):
    """The B rows of each IMU step's 18x18 Phi and the noise map, in world-frame error.

    ``R, v`` (n+1) the propagated samples, ``Phis`` (n, 15, 15) their IMU Jacobians,
    ``G_I`` (n+1, 3, 3) the body gradient at each sample.  Returns ``(Phi18 (n, 18, 18),
    Gam (n, 18, 15), W (n+1, 3))``: ``Gam`` maps a step's IMU noise, added after the step,
    into the full state.
    """
    n = len(dts)
    Gw = R @ G_I @ np.transpose(R, (0, 2, 1))
    W = np.einsum("kij,kj->ki", Gw, v)
    A_th = Gw @ SO3.hat_batch(v) - SO3.hat_batch(W)
    A_v = Gw
    h = 0.5 * dts[:, None, None]
    Phi = np.zeros((n, N_STATE, N_STATE))
    Phi[:, :15, :15] = Phis
    Phi[:, FB, FB] = np.eye(3)
    Phi[:, FB, TH] += h * A_th[:-1]
    Phi[:, FB, V] += h * A_v[:-1]
    Phi[:, FB, :15] += h * (A_th[1:] @ Phis[:, TH, :] + A_v[1:] @ Phis[:, V, :])
    Gam = np.zeros((n, N_STATE, 15))
    Gam[:, :15, :15] = np.eye(15)
    Gam[:, FB, TH] = h * A_th[1:]
    Gam[:, FB, V] = h * A_v[1:]
    return Phi, Gam, W


def interval(state, ts, gyro, accel, G_a, G_b, C_g, gravity, noise: ImuNoise):
    """One array interval: ``(R, p, v, B, Phi, Q)`` at its end, Phi and Q in world-frame error (18x18).

    ``state = (R, p, v, b_g, b_a, B)`` at ``ts[0]``; the body gradient is interpolated
    linearly from ``G_a`` (at ts[0]) to ``G_b`` (at ts[-1]); ``C_g`` is the 5x5 covariance of
    its free entries.
    """
    R0, p0, v0, bg, ba, B0 = state
    R, p, v, Phis = integrate(R0, p0, v0, bg, ba, ts, gyro, accel, gravity)
    a = ((ts - ts[0]) / (ts[-1] - ts[0]))[:, None, None]
    G_I = (1 - a) * G_a + a * G_b
    dts = np.diff(ts)
    Phi18, Gam, W = step_jacobians(R, v, Phis, G_I, dts)
    B1 = B0 + np.sum(0.5 * dts[:, None] * (W[:-1] + W[1:]), axis=0)
    Phi = np.eye(N_STATE)
    Q = np.zeros((N_STATE, N_STATE))
    for j in range(len(dts)):
        Phi = Phi18[j] @ Phi
        Q = Phi18[j] @ Q @ Phi18[j].T + Gam[j] @ noise.step(dts[j]) @ Gam[j].T
    v_I = np.einsum("kji,kj->ki", R, v)
    RD = R @ _design_block(v_I)
    Gamma = np.einsum("k,kij->ij", 0.5 * dts, RD[:-1] + RD[1:])
    Q[FB, FB] += Gamma @ C_g @ Gamma.T
    return R[-1], p[-1], v[-1], B1, Phi, Q


class MagInertialFilter:
    def __init__(self, dataset, config, variant):
        if variant not in VARIANTS:
            raise ConfigError(f"unknown mi variant {variant!r} ({', '.join(VARIANTS)})")
        unknown = set(config.options) - set(DEFAULTS)
        if unknown:
            raise ConfigError(f"unknown mi option(s) {', '.join(sorted(unknown))}; known: {', '.join(DEFAULTS)}")
        self.opts = {**DEFAULTS, **config.options}
        self.variant = variant
        self.coords = VARIANTS[variant]
        self.ds = dataset
        self.calib = dataset.calibration
        self.gravity = np.asarray(self.calib.gravity, dtype=float)
        self.noise = ImuNoise(self.calib)
        self.fit = field_fit_for(dataset, f"mi:{variant}")
        self.init = resolve_initial(dataset, config)
        self.warnings = list(self.fit.warnings)
        self.counters = {"mag_updates": 0, **self.fit.counters}

    def _initialize(self):
        """State and P at the initial time, B from the fit interpolated there."""
        s = self.init
        self.R, self.p, self.v, self.bg, self.ba = s.R_GI, s.p_GI, s.v_GI, s.bg, s.ba
        B_I, _, C = self.fit.at(s.t)
        self.B, Pw = initial_covariance_world(s.P0, self.R, B_I, C[:3, :3])
        M = self.coords.state_map(self.p, self.v, self.B)
        self.P = M @ Pw @ M.T
        self.t = float(s.t)

    def _propagate(self, t):
        """To time t, the gradient interpolated between the fits around the interval."""
        ts, gyro, accel = self.ds.imu.segment(self.t, t)
        (_, G_a, C_a), (_, G_b, C_b) = self.fit.at(self.t), self.fit.at(t)
        M0 = self.coords.state_map(self.p, self.v, self.B)
        self.R, self.p, self.v, self.B, Phi, Q = interval(
            (self.R, self.p, self.v, self.bg, self.ba, self.B), ts, gyro, accel, G_a, G_b,
            0.5 * (C_a[3:, 3:] + C_b[3:, 3:]), self.gravity, self.noise)
        M1 = self.coords.state_map(self.p, self.v, self.B)
        Phi_c = M1 @ Phi @ np.linalg.inv(M0)
        self.P = Phi_c @ self.P @ Phi_c.T + M1 @ Q @ M1.T
        self.t = float(t)

    def _update(self, k):
        y = self.fit.B_I[k]
        C = self.fit.cov[k, :3, :3]
        M = self.coords.state_map(self.p, self.v, self.B)
        H = field_jacobian_world(self.R, self.B) @ np.linalg.inv(M)
        res = y - self.R.T @ self.B
        PHt = self.P @ H.T
        S = H @ PHt + C
        K = np.linalg.solve(S, PHt.T).T
        dx = K @ res
        self.R, self.p, self.v, self.B = self.coords.inject(self.R, self.p, self.v, self.B, dx)
        self.bg = self.bg + dx[BG]
        self.ba = self.ba + dx[BA]
        IKH = np.eye(N_STATE) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ C @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        self.counters["mag_updates"] += 1

    def world_covariance(self, rows=slice(None)):
        """P in world-frame error (theta, p, v, b_g, b_a, B), whatever the variant's coordinates."""
        Minv = np.linalg.inv(self.coords.state_map(self.p, self.v, self.B))[rows]
        return Minv @ self.P @ Minv.T

    def pose_covariance(self):
        return self.world_covariance(slice(0, 6))

    def run(self):
        """Every array sample after the start is an update, every camera frame an output row (the
        state propagated to it when it falls between samples)."""
        f = self.fit
        self._initialize()
        end = float(self.ds.imu.t[-1]) + 1e-9
        frames = np.asarray(self.ds.frame_times, dtype=float)
        events = sorted([(float(t), 0, k) for k, t in enumerate(f.t) if self.t + 1e-9 < t <= end]
                        + [(float(t), 1, -1) for t in frames if self.t + 1e-9 < t <= end])
        if not any(kind == 0 for _, kind, _ in events):
            raise DatasetError("mag.csv", f"no magnetometer sample after the initial time {self.t:.3f} s")
        rows = [self._row(self.t)]
        for t, kind, k in events:
            if t > self.t + 1e-12:
                self._propagate(t)
            if kind == 0:
                self._update(k)
            else:
                rows.append(self._row(t))
        self._check_gradient()
        cols = list(zip(*rows))
        est = Estimate(np.array(cols[0]), np.array(cols[1]), np.array(cols[2]), np.array(cols[3]),
                       np.array(cols[4]), np.array(cols[5]), np.array(cols[6]))
        info = {"counters": dict(self.counters), "variant": self.variant, "warnings": self.warnings,
                "error_coordinates": self.coords.name, "options": dict(self.opts),
                "field_B_G_final": self.B.tolist()}
        return RunResult(estimate=est, info=info)

    def _row(self, t):
        return (float(t), self.p.copy(), SO3.to_quat(self.R), self.v.copy(), self.bg.copy(), self.ba.copy(),
                self.pose_covariance())

    def _check_gradient(self):
        """A uniform field leaves velocity unobservable: say so instead of failing quietly.

        A sample's gradient is weak when its norm is below the limit, by default three times
        the norm its own fit noise alone would give."""
        L = vec_of_free()
        noise_norm = np.sqrt(np.einsum("ij,kji->k", L.T @ L, self.fit.cov[:, 3:, 3:]))
        limit = self.opts["gradient_warn_uT_per_m"]
        limit = 3 * noise_norm if limit is None else np.full(len(noise_norm), float(limit))
        share = float(np.mean(np.linalg.norm(self.fit.G_I, axis=(1, 2)) < limit))
        self.counters["mag_weak_gradient_share"] = share
        if share > 0.5:
            self.warnings.append(f"the field gradient is within its noise on {100 * share:.0f}% of the "
                                 "samples: velocity (and so position) is not observable from the field")
