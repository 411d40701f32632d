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
so the yaw direction's B block is ``g x B`` or zero.  ``oc`` (OC-MI-MSCKF)
is std with OC-EKF's minimal corrections: Phi's theta column, B row
included, maps the yaw direction at the last propagated estimate onto the
new one, and each field update's theta block is corrected so that
``H N = 0`` at the propagated B.  fej and ideal do not cover the B rows
yet, and SLAM features, whose coupled propagation assumes a 15-state IMU
block, are not combined with the field.
"""
from __future__ import annotations

import numpy as np

from ..conventions import UP_G as UP
from ..errors import ConfigError
from ..lie import SO3
from ..magnetic import field_fit_for
from .imu import TH

# the magneto-inertial block (R, p, v, biases, B) shared with vins_graph.magnav.filter, which is
# imported where it runs (that module builds on this package's IMU model)
N_STATE, FB = 18, slice(15, 18)

SUPPORTED = ("std", "ri", "oc")


class FieldState:
    """The field estimate, its array fit and the B rows of propagation and update."""

    def __init__(self, filt, dataset):
        self.fit = field_fit_for(dataset, f"the magnetometer option (mvins:{filt.variant.name}, or "
                                          "magnetometer=true)", how="--mag-scene")
        if filt.variant.name not in SUPPORTED:
            raise ConfigError(f"the magnetometer is supported with the variants {', '.join(SUPPORTED)}, "
                              f"not {filt.variant.name!r}")
        self.f = filt
        self.invariant = filt.coords.name == "right-invariant"
        self.oc = filt.variant.name == "oc"
        self.B = self.B_first = None          # B_first: the last propagated B (OC's basis)
        self.counts = dict(self.fit.counters)
        self.warnings = list(self.fit.warnings)

    # ------------------------------------------------------------ coordinates

    def state_map(self, p, v, B):
        """d(own)/d(world) of the 18-state IMU block (the magneto-inertial filter's maps)."""
        from ..magnav.filter import RightInvariantError, WorldError
        return (RightInvariantError if self.invariant else WorldError).state_map(p, v, B)

    def inject(self, dx):
        th, dB = dx[TH], dx[FB]
        if self.invariant:
            self.B = SO3.exp(th) @ self.B + SO3.Jl(th) @ dB
        else:
            self.B = self.B + dB

    # ------------------------------------------------------------ start

    def initial_covariance(self, init):
        """B from the fit at the start, ``B = R B^I``; its errors from the rotation's and the fit's."""
        from ..magnav.filter import initial_covariance_world
        B_I, _, C = self.fit.at(init.t)
        self.B, Pw = initial_covariance_world(init.P0, init.R_GI, B_I, C[:3, :3])
        self.B_first = self.B
        self.next_k = int(np.searchsorted(self.fit.t, init.t + 1e-9))    # the next sample to update with
        M = self.state_map(init.p_GI, init.v_GI, self.B)
        return M @ Pw @ M.T

    # ------------------------------------------------------------ propagation and update

    def interval(self, ts, gyro, accel):
        """Propagate (R, p, v, B) over ``ts``: the end state and Phi, Q in the filter's coordinates."""
        filt = self.f
        (_, G_a, C_a), (_, G_b, C_b) = self.fit.at(ts[0]), self.fit.at(ts[-1])
        C_g = 0.5 * (C_a[3:, 3:] + C_b[3:, 3:])
        from ..magnav.filter import interval
        M0 = self.state_map(filt.p, filt.v, self.B)
        R, p, v, B, Phi_w, Q_w = interval((filt.R, filt.p, filt.v, filt.bg, filt.ba, self.B), ts, gyro, accel,
                                          G_a, G_b, C_g, filt.gravity, filt.noise)
        if self.oc:
            Phi_w = _oc_transition(Phi_w, _yaw(filt.first[1], filt.first[2], self.B_first), _yaw(p, v, B))
        self.B = self.B_first = B
        M1 = self.state_map(p, v, B)
        return R, p, v, M1 @ Phi_w @ np.linalg.inv(M0), M1 @ Q_w @ M1.T

    def update_rows(self, k):
        """Whitened (H, r) of array sample k over the full state."""
        from ..magnav.filter import field_jacobian_world
        filt = self.f
        C = self.fit.cov[k, :3, :3]
        L = np.linalg.cholesky(C)
        H_w = field_jacobian_world(filt.R, self.B)
        if self.oc:
            # H N = 0 with N at the propagated estimate: H_th g = -H_B (g x B_first), minimally
            w = -H_w[:, FB] @ np.cross(UP, self.B_first)
            H_w[:, TH] -= np.outer(H_w[:, TH] @ UP - w, UP)
        H = np.zeros((3, len(filt.P)))
        H[:, :N_STATE] = H_w @ np.linalg.inv(self.state_map(filt.p, filt.v, self.B))
        r = self.fit.B_I[k] - filt.R.T @ self.B
        return np.linalg.solve(L, H), np.linalg.solve(L, r)

    def basis_block(self, B):
        """The B rows (3x4) of the unobservable directions (yaw, x, y, z) at the field B, in the filter's
        coordinates."""
        N = np.zeros((3, 4))
        if not self.invariant:
            N[:, 0] = np.cross(UP, B)
        return N


def _yaw(p, v, B):
    """The yaw direction of the 18-state IMU block in world-frame error."""
    from ..magnav.filter import WorldError
    return WorldError.yaw_direction(p, v, B)


def _oc_transition(Phi, n0, n1):
    """OC-EKF's minimal correction of Phi's theta column so that Phi n0 = n1 (Hesch et al.).

    Row block by row block: ``A* = A - (A g - w) g^T / (g^T g)`` with ``w`` what the other columns
    leave for the theta column; the theta rows hold already (Phi_theta,theta = I)."""
    Phi = Phi.copy()
    for rows in (slice(3, 6), slice(6, 9), FB):
        w = n1[rows] - Phi[rows, 3:] @ n0[3:]
        A = Phi[rows, TH]
        Phi[rows, TH] = A - np.outer(A @ UP - w, UP)
    return Phi
