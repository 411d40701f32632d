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
``H N = 0`` at the propagated B.  ``ideal`` evaluates every Jacobian at the
ground truth, the field's too (``magfield.csv``): Phi's theta column, B row
included, and the field update's ``H = [R^T [B]x, ..., R^T]`` at the true R
and B.  fej does not cover the B rows yet, and SLAM features, whose coupled
propagation assumes a 15-state IMU block, are not combined with the field.
"""
from __future__ import annotations

import numpy as np

from ..conventions import UP_G as UP
from ..errors import ConfigError
from ..lie import SO3
from ..magnetic import field_fit_for
from .imu import TH, V

# the magneto-inertial block (R, p, v, biases, B) shared with vins_graph.magnav.filter, which is
# imported where it runs (that module builds on this package's IMU model)
N_STATE, FB = 18, slice(15, 18)

SUPPORTED = ("std", "ri", "oc", "ideal")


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
        self.ideal = filt.variant.name == "ideal"
        if self.ideal and dataset.magfield is None:
            raise ConfigError("mvins:ideal evaluates its field Jacobians at the true field; this dataset has no "
                              "magfield.csv")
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
        if self.ideal:
            Pw = self._yaw_at_truth(Pw, init)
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
        elif self.ideal:
            Phi_w = self._phi_at_truth(Phi_w, ts, (filt.v, self.B), (R, p, v, B))
        self.B = self.B_first = B
        M1 = self.state_map(p, v, B)
        return R, p, v, M1 @ Phi_w @ np.linalg.inv(M0), M1 @ Q_w @ M1.T

    def update_rows(self, k):
        """Whitened (H, r) of array sample k over the full state."""
        from ..magnav.filter import field_jacobian_world
        filt = self.f
        C = self.fit.cov[k, :3, :3]
        L = np.linalg.cholesky(C)
        if self.ideal:
            H_w = field_jacobian_world(filt.truth.state(self.fit.t[k])[0], filt.truth.field(self.fit.t[k]))
        else:
            H_w = field_jacobian_world(filt.R, self.B)
        if self.oc:
            # H N = 0 with N at the propagated estimate: H_th g = -H_B (g x B_first), minimally
            w = -H_w[:, FB] @ np.cross(UP, self.B_first)
            H_w[:, TH] -= np.outer(H_w[:, TH] @ UP - w, UP)
        H = np.zeros((3, len(filt.P)))
        H[:, :N_STATE] = H_w @ np.linalg.inv(self.state_map(filt.p, filt.v, self.B))
        r = self.fit.B_I[k] - filt.R.T @ self.B
        return np.linalg.solve(L, H), np.linalg.solve(L, r)

    def _phi_at_truth(self, Phi_w, ts, start, end):
        """ideal: Phi's theta column moved to the truth, as ekf:ideal's (P and V rows by the variant; the
        B row by the same shift: ``-[dB]x + Phi_Bv [v_s]x`` is the part that depends on the point)."""
        from .variants import Ends
        filt = self.f
        T0, T1 = filt.truth.state(ts[0]), filt.truth.state(ts[-1])
        ends = Ends(ts[-1] - ts[0], filt.gravity, (filt.R, filt.p, filt.v), filt.first, end[:3], T0, T1)
        Phi, _ = filt.variant.phi(Phi_w, None, ends)
        (v_s, B_s), B_e = start, end[3]
        B0_t, B1_t = filt.truth.field(ts[0]), filt.truth.field(ts[-1])
        Phi_Bv = Phi[FB, V]
        Phi[FB, TH] += (SO3.hat(B_e - B_s) - Phi_Bv @ SO3.hat(v_s)) - (SO3.hat(B1_t - B0_t) - Phi_Bv @ SO3.hat(T0[2]))
        return Phi

    def _yaw_at_truth(self, Pw, init):
        """ideal: P0's yaw inflation moved to the truth (:meth:`.variants.Ideal.yaw_inflation`), its B rows
        ``n_theta x B`` (``B = R B^I``: ``dB = -[B]x theta``) at the true B."""
        yaw = self.f.variant.yaw_inflation(init, self.f.truth)
        if yaw is None:
            return Pw
        s2, n, n_t = yaw
        n = np.concatenate([n, np.cross(n[TH], self.B)])
        n_t = np.concatenate([n_t, np.cross(n_t[TH], self.f.truth.field(init.t))])
        return Pw + s2 * (np.outer(n_t, n_t) - np.outer(n, n))

    def start_basis(self):
        """The B rows (3x4) of the unobservable directions at the start: at the truth for ideal."""
        return self.basis_block(self.f.truth.field(self.f.t) if self.ideal else self.B)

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
