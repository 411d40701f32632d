"""The magnetometer in the MSCKF (``mvins:*``, Caruso et al., CDC 2019): the world field B in the state.

With ``magnetometer=true`` the IMU block grows from 15 to 18 error states,
(theta, p, v, b_g, b_a, B), before the clones.  Between camera frames the
filter stops at every array sample: it propagates the IMU state and B by the
magneto-inertial model of :mod:`vins_graph.magnav.filter` (``dB/dt = R G^I R^T v``,
the array's gradient an input) and updates with the fitted body field,
``h = R^T B``.  The visual MSCKF update is unchanged: its rows have zeros in
the B columns.

Error coordinates follow the variant: world-frame (``std``: additive B) or
right-invariant (``ri``: SE_3(3) on (R, v, p, B), ``xi_B = dB + [B]x theta``),
so the yaw direction's B block is ``g x B`` or zero.  The variants that
rewrite Phi's theta column from first estimates or the truth (fej, oc,
ideal) do not yet cover the B rows, and SLAM features, whose coupled
propagation assumes a 15-state IMU block, are not combined with it.
"""
from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..lie import SO3
from ..magnav.filter import FB, N_STATE, interval
from ..magnetic import fit_field
from .imu import TH

SUPPORTED = ("std", "ri")


class FieldState:
    """The field estimate, its array fit and the B rows of propagation and update."""

    def __init__(self, filt, dataset):
        if dataset.mag is None or dataset.calibration.magnetometer is None:
            raise ConfigError(f"the magnetometer option (mvins:{filt.variant.name}) needs magnetometer data "
                              "(mag.csv and the calibration's array); simulate with --mag-scene")
        if filt.variant.name not in SUPPORTED:
            raise ConfigError(f"the magnetometer is supported with the variants {', '.join(SUPPORTED)}, "
                              f"not {filt.variant.name!r}")
        self.f = filt
        self.fit = fit_field(dataset.mag, dataset.calibration.magnetometer)
        self.invariant = filt.coords.name == "right-invariant"
        self.B = None
        self.counts = {"mag_updates": 0, "mag_skipped_saturated": self.fit.skipped_saturated,
                       "mag_skipped_ill_conditioned": self.fit.skipped_ill_conditioned}
        self.warnings = list(self.fit.warnings)

    # ------------------------------------------------------------ coordinates

    def state_map(self, p, v, B):
        """d(own)/d(world) of the 18-state IMU block."""
        M = np.eye(N_STATE)
        M[:15, :15] = self.f.coords.imu_map(p, v)
        if self.invariant:
            M[FB, TH] = SO3.hat(B)
        return M

    def inject(self, dx):
        th, dB = dx[TH], dx[FB]
        if self.invariant:
            self.B = SO3.exp(th) @ self.B + SO3.Jl(th) @ dB
        else:
            self.B = self.B + dB

    # ------------------------------------------------------------ start

    def _interp(self, t, values):
        f = self.fit
        k = int(np.clip(np.searchsorted(f.t, t), 1, len(f.t) - 1))
        a = float(np.clip((t - f.t[k - 1]) / (f.t[k] - f.t[k - 1]), 0.0, 1.0))
        return (1 - a) * values[k - 1] + a * values[k]

    def initial_covariance(self, init):
        """B from the fit at the start, ``B = R B^I``; its errors from the rotation's and the fit's."""
        self.B = init.R_GI @ self._interp(init.t, self.fit.B_I)
        J = np.eye(N_STATE)[:, :15].copy()
        J[FB, TH] = -SO3.hat(self.B)             # dB = -[B]x theta + R n_B
        Pw = J @ init.P0 @ J.T
        Pw[FB, FB] += init.R_GI @ self._interp(init.t, self.fit.cov[:, :3, :3]) @ init.R_GI.T
        M = self.state_map(init.p_GI, init.v_GI, self.B)
        return M @ Pw @ M.T

    # ------------------------------------------------------------ propagation and update

    def sample_times(self, t0, t1):
        """Array sample indices in (t0, t1]."""
        f = self.fit
        return range(int(np.searchsorted(f.t, t0 + 1e-9)), int(np.searchsorted(f.t, t1 + 1e-9)))

    def interval(self, ts, gyro, accel):
        """Propagate (R, p, v, B) over ``ts``: the end state and Phi, Q in the filter's coordinates."""
        f, filt = self.fit, self.f
        G_a, G_b = self._interp(ts[0], f.G_I), self._interp(ts[-1], f.G_I)
        C_g = self._interp(0.5 * (ts[0] + ts[-1]), f.cov[:, 3:, 3:])
        M0 = self.state_map(filt.p, filt.v, self.B)
        R, p, v, B, Phi_w, Q_w = interval((filt.R, filt.p, filt.v, filt.bg, filt.ba, self.B), ts, gyro, accel,
                                          G_a, G_b, C_g, filt.gravity, filt.noise)
        self.B = B
        M1 = self.state_map(p, v, B)
        return R, p, v, M1 @ Phi_w @ np.linalg.inv(M0), M1 @ Q_w @ M1.T

    def update_rows(self, k):
        """Whitened (H, r) of array sample k over the full state."""
        filt = self.f
        C = self.fit.cov[k, :3, :3]
        L = np.linalg.cholesky(C)
        H_w = np.zeros((3, N_STATE))
        H_w[:, TH] = filt.R.T @ SO3.hat(self.B)
        H_w[:, FB] = filt.R.T
        H = np.zeros((3, len(filt.P)))
        H[:, :N_STATE] = H_w @ np.linalg.inv(self.state_map(filt.p, filt.v, self.B))
        r = self.fit.B_I[k] - filt.R.T @ self.B
        self.counts["mag_updates"] += 1
        return np.linalg.solve(L, H), np.linalg.solve(L, r)

    def basis_block(self, p, v):
        """The B rows (3x4) of the unobservable directions (yaw, x, y, z) in the filter's coordinates."""
        N = np.zeros((3, 4))
        if not self.invariant:
            N[:, 0] = np.cross([0.0, 0.0, 1.0], self.B)
        return N
