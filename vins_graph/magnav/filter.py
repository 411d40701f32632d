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
from ..ekf.imu import ImuNoise, integrate
from ..errors import ConfigError, DatasetError
from ..estimators import RunResult, resolve_initial
from ..io import Estimate
from ..io.mag import gradient_design
from ..lie import SO3
from ..magnetic import vec_of_free, fit_field

TH, P, V, BG, BA, FB = (slice(3 * i, 3 * i + 3) for i in range(6))
N_STATE = 18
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
    def basis(p, v, Bw):
        """The four unobservable directions (18x4: yaw, x, y, z) at an estimate, in world-frame error."""
        N = np.zeros((N_STATE, 4))
        N[TH, 0] = UP_G
        N[P, 0], N[V, 0], N[FB, 0] = np.cross(UP_G, p), np.cross(UP_G, v), np.cross(UP_G, Bw)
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


def step_jacobians(R, p, v, Phis, G_I, dts):
    """The B rows of each IMU step's 18x18 Phi and the noise map, in world-frame error.

    ``R, v`` (n+1) the propagated samples, ``Phis`` (n, 15, 15) their IMU Jacobians,
    ``G_I`` (n+1, 3, 3) the body gradient at each sample.  Returns ``(Phi18 (n, 18, 18),
    Gam (n, 18, 15), W (n+1, 3), Gw (n+1, 3, 3))``: ``Gam`` maps a step's IMU noise,
    added after the step, into the full state.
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
    return Phi, Gam, W, Gw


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
    Phi18, Gam, W, _ = step_jacobians(R, p, v, Phis, G_I, dts)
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
        if dataset.mag is None or dataset.calibration.magnetometer is None:
            raise ConfigError(f"mi:{variant} needs magnetometer data (mag.csv and the calibration's magnetometer "
                              "array); simulate with --mag-scene earth|dipoles|FILE")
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
        self.fit = fit_field(dataset.mag, self.calib.magnetometer)
        if len(self.fit.t) < 2:
            raise DatasetError("mag.csv", "fewer than two usable magnetometer samples")
        self.init = resolve_initial(dataset, config)
        self.warnings = list(self.fit.warnings)
        self.counters = {"mag_updates": 0, "mag_skipped_saturated": self.fit.skipped_saturated,
                         "mag_skipped_ill_conditioned": self.fit.skipped_ill_conditioned}

    def _initialize(self, k0):
        """State and P at fit sample ``k0``: B from the first fit, its errors from the rotation's and the fit's."""
        s = self.init
        self.R, self.p, self.v, self.bg, self.ba = s.R_GI, s.p_GI, s.v_GI, s.bg, s.ba
        self.B = self.R @ self.fit.B_I[k0]
        # B = R B^I: dB = -[FB]x theta + R n_B (world-frame error)
        J = np.zeros((N_STATE, 15))
        J[:15, :15] = np.eye(15)
        J[FB, TH] = -SO3.hat(self.B)
        Pw = J @ s.P0 @ J.T
        Pw[FB, FB] += self.R @ self.fit.B_cov(k0) @ self.R.T
        M = self.coords.state_map(self.p, self.v, self.B)
        self.P = M @ Pw @ M.T

    def _propagate(self, k):
        """From fit sample k to k+1."""
        f = self.fit
        ts, gyro, accel = self.ds.imu.segment(f.t[k], f.t[k + 1])
        C_g = 0.5 * (f.cov[k, 3:, 3:] + f.cov[k + 1, 3:, 3:])
        M0 = self.coords.state_map(self.p, self.v, self.B)
        self.R, self.p, self.v, self.B, Phi, Q = interval(
            (self.R, self.p, self.v, self.bg, self.ba, self.B), ts, gyro, accel, f.G_I[k], f.G_I[k + 1], C_g,
            self.gravity, self.noise)
        M1 = self.coords.state_map(self.p, self.v, self.B)
        Phi_c = M1 @ Phi @ np.linalg.inv(M0)
        self.P = Phi_c @ self.P @ Phi_c.T + M1 @ Q @ M1.T

    def H_world(self):
        H = np.zeros((3, N_STATE))
        H[:, TH] = self.R.T @ SO3.hat(self.B)
        H[:, FB] = self.R.T
        return H

    def _update(self, k):
        y = self.fit.B_I[k]
        C = self.fit.B_cov(k)
        M = self.coords.state_map(self.p, self.v, self.B)
        H = self.H_world() @ np.linalg.inv(M)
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

    def pose_covariance(self):
        Minv = np.linalg.inv(self.coords.state_map(self.p, self.v, self.B))[0:6]
        return Minv @ self.P @ Minv.T

    def run(self):
        f = self.fit
        k0 = int(np.searchsorted(f.t, self.init.t - 1e-9))
        if k0 >= len(f.t) - 1:
            raise DatasetError("mag.csv", f"no magnetometer sample after the initial time {self.init.t:.3f} s")
        t_imu = self.ds.imu.t
        self._initialize(k0)
        out_t = set(np.round(np.asarray(self.ds.frame_times), 9).tolist())
        rows = [self._row(f.t[k0])]
        for k in range(k0, len(f.t) - 1):
            if f.t[k + 1] > t_imu[-1] + 1e-9:
                break
            self._propagate(k)
            self._update(k + 1)
            if round(float(f.t[k + 1]), 9) in out_t:
                rows.append(self._row(f.t[k + 1]))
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
