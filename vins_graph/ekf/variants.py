"""The EKF variants: where the Jacobians are evaluated and in which error coordinates.

One filter (:mod:`vins_graph.ekf.filter`) asks its variant these questions:

* ``coords``: the error coordinates (world-frame, right-invariant, left-invariant),
  and ``coord_rotation`` for the left-invariant ones: at which rotation the body
  frame is taken;
* ``feature_coords``, ``slam_point``, ``correct_H_slam``, ``feature_basis``: the same
  for SLAM features (:mod:`vins_graph.ekf.slam`);
* ``map_point``, ``coupling_point``: where the error coordinates' lever arms are taken
  (in H, and in the propagation of features in the IMU state's group): the estimate, for
  every variant here; diagnostics move them;
* ``phi(Phi_w, Q_w, ends)``: the interval's transition and noise in those
  coordinates, given the propagation's own Jacobian ``Phi_w`` (world-frame
  error, at the current estimate) and the states at the interval's ends;
* ``clone_point`` / ``feature_point``: where the measurement Jacobian is evaluated;
* ``correct_H``: a last correction of the world-frame measurement blocks (OC, fej2).

World-frame error (std, fej, oc, ideal): ``R_true = Exp(theta) R``,
``p_true = p + dp``, ``v_true = v + dv``.  The four unobservable directions of
an IMU state at (p, v) are yaw ``(g, g x p, g x v, 0, 0)`` (``g`` the unit up
vector) and the translations ``(0, e_i, 0, 0, 0)``; a clone at p carries
``(g, g x p)`` and ``(0, e_i)``.

Right-invariant error (ri): IMU ``X_true = Exp(xi) X`` on SE_2(3), clones
``T_true = Exp(xi) T`` on SE(3), biases additive, stored in the order
(theta, rho, nu, b_g, b_a) = (rotation, position, velocity, ...).  To first
order ``rho = dp + [p]x theta`` and ``nu = dv + [v]x theta``, so the yaw
direction becomes ``(g, 0, 0, 0, 0)`` at every estimate.

Variants
    std    Jacobians at the current estimates.
    fej    Phi's theta column from the first estimates of the IMU state at the
           interval's two ends (Li and Mourikis 2013); H at the clones' first
           estimates (their value when cloned), with the triangulated feature
           carried over in its anchor clone's frame (as OpenVINS does).
           Its nullspace is exact, but on the built-in trajectories it is
           overconfident in position (60 s circle, 20 runs: NEES 33, 35 and 24
           at an initial yaw sigma of 1, 0 and 10 deg).  The spurious
           information is along the weakly observable scale (along-track
           speed NEES 15 against 1.4 for std, ``scripts/fej_scale_check.py``)
           and comes from the first-estimate positions alone: consecutive
           clones' first estimates (pre-update priors) get the 6 cm baseline
           wrong by about a quarter.  The first-estimate rotations are harmless.
    fejt   fej, with every first estimate (clones' and the IMU state's) moved
           after each update by the update's correction of the IMU position,
           a common translation and therefore unobservable (see :class:`FejT`).
           Consistent on the circle (20 runs: NEES 2.75 / 3.13) and figure8
           (3.70 position), not on sine3d (7.6 against fej's 122 and fej2's 3.3).
    fej2   fej's Phi; H at the current estimates (clones and triangulated point),
           its theta blocks mapped into the first-estimate chain's yaw
           direction: ``H_theta -= H_p [p - p_first]x`` (see :class:`Fej2`).
    oc     Hesch et al. (2014) OC-VINS: the basis N is kept from the
           propagated estimates and cloned with each clone; Phi_v,theta and
           Phi_p,theta get the minimal Frobenius correction
           ``A* = A - (A u - w)(u^T u)^-1 u^T`` so that ``Phi N_k = N_k+1``
           (``Phi_theta,theta = I`` in world-frame error, so ``u = g``); each
           observation's ``[H_theta H_p]`` gets the same correction with
           ``w = 0`` and then ``H_f = -H_p``, so ``H N = 0``.
    ri     Right-invariant error; Jacobians at the current estimates.  Its
           unobservable subspace does not depend on the estimate.
    dri_naive, dri_fej, dri_sw
           Yang et al. (2022): ri's IMU state and clones with SLAM features
           additive (naive), additive with every p_f term of H at the feature's
           first estimate (fej), or anchored to a clone (sw, re-anchored before
           the clone leaves).  Without SLAM features each is ri.
    dli_naive, dli_fej
           Left-invariant IMU state and clones (body-frame errors), additive
           features; at the current estimates, or fej with the body frames at the
           first-estimate rotations (:class:`DliFej`).
    ideal  Jacobians at the ground truth (benchmark only; needs ground truth).
           Phi's theta column is written from the true states at the two ends;
           the bias columns stay at the current estimate (they never touch
           the unobservable directions).  H at the true clone poses and
           landmarks, and P0's yaw inflation along the yaw direction at the
           true initial state.
"""
from __future__ import annotations

import numpy as np

from ..conventions import UP_G
from ..initial import yaw_direction
from ..lie import SE3, SO3
from .imu import P, TH, V, theta_column


# ------------------------------------------------------------ coordinates

class WorldError:
    """(theta, p, v, bg, ba) with R_true = Exp(theta) R, additive p, v, biases.

    ``R_c`` arguments: the rotation that defines body-frame (left-invariant) coordinates;
    world-frame and right-invariant errors do not use it.
    """
    name = "world"

    @staticmethod
    def imu_map(p, v, R_c=None):
        """d(own)/d(world) for an IMU state (15x15)."""
        return np.eye(15)

    def inject_imu(self, R, p, v, dx, R_c=None):
        return SO3.exp(dx[TH]) @ R, p + dx[P], v + dx[V]

    def inject_clone(self, R, p, dx, R_c=None):
        return SO3.exp(dx[0:3]) @ R, p + dx[3:6]

    def H_blocks(self, H_th, H_p, p_clone, R_c=None):
        """World-frame clone blocks (m, 2, 3) -> this error's blocks, clones at p_clone (m, 3)."""
        return H_th, H_p

    def basis(self, p, v, up=UP_G, R_c=None):
        """The four unobservable directions of one IMU state (15x4: yaw, x, y, z)."""
        N = np.zeros((15, 4))
        N[:, 0] = yaw_direction(p, v, up)
        N[P, 1:4] = np.eye(3)
        return N



class RightInvariantError(WorldError):
    """(theta, rho, nu, bg, ba): X_true = Exp(xi) X on SE_2(3), clones on SE(3)."""
    name = "right-invariant"

    @staticmethod
    def imu_map(p, v, R_c=None):
        M = np.eye(15)
        M[P, TH] = SO3.hat(p)
        M[V, TH] = SO3.hat(v)
        return M

    def inject_imu(self, R, p, v, dx, R_c=None):
        E = SO3.exp(dx[TH])
        J = SO3.Jl(dx[TH])
        return E @ R, E @ p + J @ dx[P], E @ v + J @ dx[V]

    def inject_clone(self, R, p, dx, R_c=None):
        T = SE3.exp(dx[0:6])
        return T[:3, :3] @ R, T[:3, :3] @ p + T[:3, 3]

    def H_blocks(self, H_th, H_p, p_clone, R_c=None):
        # H_w [theta; dp] with dp = rho - [p]x theta
        return H_th - H_p @ SO3.hat_batch(p_clone), H_p

    def basis(self, p, v, up=UP_G, R_c=None):
        N = np.zeros((15, 4))
        N[TH, 0] = up
        N[P, 1:4] = np.eye(3)
        return N


class LeftInvariantError(WorldError):
    """(theta, rho, nu, bg, ba): X_true = X Exp(xi) on SE_2(3), clones T_true = T Exp(xi) on SE(3).

    To first order the errors are the world-frame ones seen in the body frame of ``R_c``:
    ``theta_w = R_c theta``, ``dp = R_c rho``, ``dv = R_c nu`` (biases additive), so the map is
    ``M = diag(R_c^T, R_c^T, R_c^T, I, I)``.  The yaw direction ``(R_c^T g, R_c^T g x p, R_c^T g x v)``
    depends on the estimate (through R_c, p, v): a left-invariant filter keeps it unobservable only
    if every Jacobian, and ``R_c`` itself, is taken at first estimates (``dli_fej``).
    """
    name = "left-invariant"

    @staticmethod
    def imu_map(p, v, R_c=None):
        M = np.eye(15)
        M[TH, TH] = M[P, P] = M[V, V] = R_c.T
        return M

    def inject_imu(self, R, p, v, dx, R_c=None):
        J = R_c @ SO3.Jl(dx[TH])
        return SO3.exp(R_c @ dx[TH]) @ R, p + J @ dx[P], v + J @ dx[V]

    def inject_clone(self, R, p, dx, R_c=None):
        return SO3.exp(R_c @ dx[0:3]) @ R, p + R_c @ SO3.Jl(dx[0:3]) @ dx[3:6]

    def H_blocks(self, H_th, H_p, p_clone, R_c=None):
        return H_th @ R_c, H_p @ R_c

    def basis(self, p, v, up=UP_G, R_c=None):
        return self.imu_map(p, v, R_c) @ WorldError.basis(self, p, v, up)



# ------------------------------------------------------------ SLAM feature coordinates

class WorldFeature:
    """Additive world-frame feature error ``p_true = p_f + dp_f`` (DRI Table I, "GLOBAL")."""
    name = "world"
    couples_imu = False        # does propagation move the feature's error (Phi_fb != 0)?
    anchored = False           # is the error tied to a clone (re-anchored when the clone leaves)?

    def theta_owner(self, feature):
        """Whose rotation error enters the feature's error: 'imu', a clone id, or None."""
        return None

    def inject(self, p_f, dp_f, theta):
        return p_f + dp_f

    def basis(self, p_f, up=UP_G):
        """The four unobservable directions of the feature's error (3x4: yaw, x, y, z)."""
        N = np.zeros((3, 4))
        N[:, 0] = np.cross(up, p_f)
        N[:, 1:4] = np.eye(3)
        return N


class ImuGroupFeature(WorldFeature):
    """The feature in the current IMU state's group SE_(2+l)(3): ``p_true = Exp(theta) p_f + Jl(theta) rho_f``.

    To first order ``rho_f = dp_f + [p_f]x theta`` with theta the IMU's rotation error, so
    propagation, which moves theta through the gyro bias and noise, moves rho_f too
    (DRI eq. 18: ``Phi_fb = -[p_f]x R Jr dt``) and the feature blocks of P change with every
    step: O(l^2) per propagation.  Along yaw ``rho_f = g x p_f + p_f x g = 0``: the basis is
    free of the estimate.
    """
    name = "imu-group"
    couples_imu = True

    def theta_owner(self, feature):
        return "imu"

    def inject(self, p_f, dp_f, theta):
        return SO3.exp(theta) @ p_f + SO3.Jl(theta) @ dp_f

    def basis(self, p_f, up=UP_G):
        N = np.zeros((3, 4))
        N[:, 1:4] = np.eye(3)
        return N


class AnchoredFeature(ImuGroupFeature):
    """The feature in its anchor clone's group (DRI Sec. IV, eq. 39): ``p_true = Exp(theta_c) p_f + Jl(theta_c) dp_f``.

    Clones do not propagate, so neither does the feature's error (O(l)); the yaw direction is
    still estimate-free.  Before the anchor clone leaves the window the feature is re-anchored
    to the newest clone (eq. 41), a linear map of the error: ``P <- J P J^T``.
    """
    name = "anchored"
    couples_imu = False
    anchored = True

    def theta_owner(self, feature):
        return feature.anchor


# ------------------------------------------------------------ linearization

class Ends:
    """States at an interval's two ends: current (after update) and first estimates."""

    def __init__(self, T, gravity, start, first, end, truth_start=None, truth_end=None):
        self.T, self.gravity = T, gravity
        self.start, self.first, self.end = start, first, end      # each (R, p, v)
        self.truth_start, self.truth_end = truth_start, truth_end


class Std:
    name = "std"
    coords = WorldError()
    feature_coords = WorldFeature()
    needs_truth = False
    needs_slam_features = False      # without them the variant is the MSCKF form of another

    def phi(self, Phi_w, Q_w, ends: Ends):
        return Phi_w, Q_w

    def clone_point(self, clone):
        return clone.R, clone.p

    def feature_point(self, p_f, feature_ids, truth, anchors):
        """(F, 3) feature positions for the Jacobians; NaN rows fall back to the triangulation.

        ``anchors`` are the clones that first saw each feature.
        """
        return p_f

    def correct_H(self, H_th, H_p, H_f, p_N, p_f, p_lin=None):
        """Last correction of the (m, 2, 3) blocks; clones' first estimates p_N, Jacobians taken at p_lin."""
        return H_th, H_p, H_f

    def slam_point(self, clone, feature, truth_p_f):
        """(R_c, p_c, p_f) at which a SLAM feature's observation Jacobian is taken."""
        return clone.R, clone.p, feature.p

    def coord_rotation(self, current, first):
        """The rotation that defines body-frame error coordinates (left-invariant errors only)."""
        return current

    def map_point(self, current, linearized):
        """Where the error coordinates' maps of H (the clones' and features' lever arms) are taken:
        the estimate, about which the error is defined (``linearized``: where the world-frame blocks
        were; diagnostics that move those move the maps with them)."""
        return current

    def coupling_point(self, feature):
        """Where a SLAM feature's propagation coupling ``[p_f]x`` is taken (features in the IMU state's
        group): its estimate, about which its error is defined."""
        return feature.p

    def correct_H_slam(self, H_th, H_p, H_f, p_N, p_f_N, p_lin, p_f_lin):
        """Last correction of a SLAM observation's world-frame (m, 2, 3) blocks.

        ``p_N``: the observing clones' first estimates, ``p_f_N``: the feature's first estimate
        (at its initialization), ``p_lin``, ``p_f_lin``: where the blocks were taken.
        """
        return H_th, H_p, H_f

    def feature_basis(self, p_f_first, p_f_true):
        """The feature's block of the unobservable basis, at its initialization."""
        return self.feature_coords.basis(p_f_first)

    def first_estimate_shift(self, dx):
        """World translation that moves every first estimate after an update with ``dx`` (None: none)."""
        return None

    def imu_point(self, current, first, truth):
        """(R, p, v) at which Jacobians of the IMU state itself are taken (the zero-velocity update).

        ``current`` is the estimate, ``first`` the propagated estimate the transition chain
        started from (its unobservable basis), ``truth`` the true state or None.
        """
        return current

    def start_basis(self, first, truth):
        """Unobservable basis of the initial IMU state in this variant's chain."""
        return self.coords.basis(first[1], first[2], R_c=first[0])

    def initial_covariance(self, init, truth):
        """P0 (world-frame error) mapped into this variant's error coordinates."""
        M = self.coords.imu_map(init.p_GI, init.v_GI, R_c=init.R_GI)
        return M @ init.P0 @ M.T


class Fej(Std):
    name = "fej"

    def phi(self, Phi_w, Q_w, ends):
        Phi = Phi_w.copy()
        Phi[P, TH], Phi[V, TH] = theta_column(ends.first[1], ends.first[2], ends.end[1], ends.end[2],
                                              ends.T, ends.gravity)
        return Phi, Q_w

    def clone_point(self, clone):
        return clone.R_first, clone.p_first

    def imu_point(self, current, first, truth):
        return first

    def slam_point(self, clone, feature, truth_p_f):
        return clone.R_first, clone.p_first, feature.p_first

    def feature_point(self, p_f, feature_ids, truth, anchors):
        # the triangulated point, kept where it is in its anchor clone's frame but placed with the
        # anchor's first estimate, so it sits consistently among the first-estimate poses
        R_a = np.stack([a.R for a in anchors])
        p_a = np.stack([a.p for a in anchors])
        R_a0 = np.stack([a.R_first for a in anchors])
        p_a0 = np.stack([a.p_first for a in anchors])
        p_A = np.einsum("fji,fj->fi", R_a, p_f - p_a)
        return np.einsum("fij,fj->fi", R_a0, p_A) + p_a0


class FejT(Fej):
    """FEJ whose first estimates follow each update's translation of the IMU position.

    A translation of every linearization point together (the IMU state's first
    estimate and every clone's) is itself an unobservable transformation: the
    yaw direction at ``p + d`` is ``(g, g x p + g x d)``, the yaw direction at
    ``p`` plus a translation, so the four-dimensional unobservable subspace,
    and with it ``O N = 0``, is unchanged.  What changes is the geometry: the
    update's correction is mostly a shift of the whole window, which ``fej``
    bakes into the baseline between the last clone (frozen before the update)
    and the next (propagated after it).  Moving all first estimates by the
    IMU's correction keeps the first-estimate baselines as good as the
    propagation between two frames.
    """
    name = "fejt"

    def first_estimate_shift(self, dx):
        return dx[P]


class Fej2(Fej):
    """FEJ's Phi chain, with H at the current estimates mapped into that chain's yaw direction.

    The first-estimate chain carries a clone's yaw direction as ``(g, g x p_first)``; the
    current-estimate H annihilates ``(g, g x p)``.  The map
    ``Lambda = [[I, 0], [-[p - p_first]x, I]]`` takes the first onto the second (and leaves
    the translations alone), so ``H Lambda`` keeps ``O N = 0`` exactly while its geometry,
    the feature Jacobian used for the nullspace projection and the residual all agree at
    the current estimate.  In the spirit of FEJ2 (Chen, Geneva and Huang 2022).
    """
    name = "fej2"

    def clone_point(self, clone):
        return clone.R, clone.p

    def feature_point(self, p_f, feature_ids, truth, anchors):
        return p_f

    def correct_H(self, H_th, H_p, H_f, p_N, p_f, p_lin):
        return H_th - H_p @ SO3.hat_batch(p_lin - p_N), H_p, H_f

    def slam_point(self, clone, feature, truth_p_f):
        return clone.R, clone.p, feature.p

    def correct_H_slam(self, H_th, H_p, H_f, p_N, p_f_N, p_lin, p_f_lin):
        # the feature's chain direction is g x p_f_first; the observing clone's theta carries the yaw
        return H_th - H_p @ SO3.hat_batch(p_lin - p_N) - H_f @ SO3.hat_batch(p_f_lin - p_f_N), H_p, H_f


class Ideal(Std):
    name = "ideal"
    needs_truth = True

    def phi(self, Phi_w, Q_w, ends):
        Phi = Phi_w.copy()
        ts, te = ends.truth_start, ends.truth_end
        Phi[P, TH], Phi[V, TH] = theta_column(ts[1], ts[2], te[1], te[2], ends.T, ends.gravity)
        return Phi, Q_w

    def clone_point(self, clone):
        return clone.R_true, clone.p_true

    def imu_point(self, current, first, truth):
        return truth

    def feature_point(self, p_f, feature_ids, truth, anchors):
        return truth.landmarks(feature_ids)

    def slam_point(self, clone, feature, truth_p_f):
        return clone.R_true, clone.p_true, truth_p_f if np.isfinite(truth_p_f).all() else feature.p

    def feature_basis(self, p_f_first, p_f_true):
        return self.feature_coords.basis(p_f_true if np.isfinite(p_f_true).all() else p_f_first)

    def start_basis(self, first, truth):
        return self.coords.basis(truth.initial[1], truth.initial[2], R_c=truth.initial[0])

    @staticmethod
    def yaw_inflation(init, truth):
        """(s^2, n, n_true) of P0's yaw inflation, or None without one.

        P0 = P_base + s^2 n n^T with P_base diagonal and n the yaw direction at the initial estimate
        (about whichever vertical axis the world's P0 was built for; its theta_z entry is 1).  Like every
        other Jacobian of this variant, n is moved to the truth: n + (0, g x (p_true - p), g x (v_true - v)).
        """
        s2 = np.deg2rad(init.yaw_sigma_deg) ** 2
        if s2 == 0:
            return None
        n = init.P0[:, 2] / s2
        n[2] = 1.0
        n_true = n.copy()
        n_true[P] += np.cross(UP_G, truth.initial[1] - init.p_GI)
        n_true[V] += np.cross(UP_G, truth.initial[2] - init.v_GI)
        return s2, n, n_true

    def initial_covariance(self, init, truth):
        yaw = self.yaw_inflation(init, truth)
        if yaw is None:
            return init.P0.copy()
        s2, n, n_true = yaw
        return init.P0 + s2 * (np.outer(n_true, n_true) - np.outer(n, n))


def _min_frobenius(A, u, w):
    """argmin ||A* - A||_F subject to A* u = w (rows of A independent)."""
    return A - np.outer(A @ u - w, u) / (u @ u)


class Oc(Std):
    name = "oc"

    def imu_point(self, current, first, truth):
        return first      # the basis N is the one of the last propagated estimate

    def phi(self, Phi_w, Q_w, ends):
        # N_k from the previous propagated estimate (first), N_k+1 from this one (end)
        up = UP_G
        (_, p0, v0), (_, p1, v1) = ends.first, ends.end
        Phi = Phi_w.copy()
        Phi[V, TH] = _min_frobenius(Phi_w[V, TH], up, np.cross(up, v1 - v0))
        Phi[P, TH] = _min_frobenius(Phi_w[P, TH], up, np.cross(up, p1 - p0 - ends.T * v0))
        return Phi, Q_w

    def correct_H(self, H_th, H_p, H_f, p_N, p_f, p_lin=None):
        """Per observation (m, 2, 3) blocks; u = [g; g x (p_N - p_f)], w = 0, then H_f = -H_p."""
        up = UP_G
        A = np.concatenate([H_th, H_p], axis=2)                       # (m, 2, 6)
        u = np.concatenate([np.broadcast_to(up, p_N.shape), np.cross(up, p_N - p_f)], axis=1)  # (m, 6)
        Au = np.einsum("mij,mj->mi", A, u)
        A = A - Au[:, :, None] * u[:, None, :] / np.einsum("mj,mj->m", u, u)[:, None, None]
        return A[:, :, 0:3], A[:, :, 3:6], -A[:, :, 3:6]

    def correct_H_slam(self, H_th, H_p, H_f, p_N, p_f_N, p_lin, p_f_lin):
        # OC-V-SLAM (Hesch 3.84-3.87): the feature's basis is taken at its initialization
        return self.correct_H(H_th, H_p, H_f, p_N, np.broadcast_to(p_f_N, p_N.shape))


class Ri(Std):
    name = "ri"
    coords = RightInvariantError()

    def phi(self, Phi_w, Q_w, ends):
        M0 = self.coords.imu_map(ends.start[1], ends.start[2])
        M1 = self.coords.imu_map(ends.end[1], ends.end[2])
        Phi = M1 @ Phi_w @ np.linalg.inv(M0)
        return Phi, M1 @ Q_w @ M1.T

    feature_coords = ImuGroupFeature()


class DriNaive(Ri):
    """DRI Sec. III-A: the IMU state and clones right-invariant, the features additive (eq. 27).

    The feature's yaw direction ``g x p_f`` (eq. 31) depends on the estimate, and H is taken at
    the current one: spurious yaw information, as in std.
    """
    name = "dri_naive"
    feature_coords = WorldFeature()
    needs_slam_features = True


class DriFej(DriNaive):
    """DRI Sec. III-B: every p_f term of the Jacobians at the feature's first estimate.

    In right-invariant clone coordinates the clone's rotation block of an observation is
    ``H_f [p_f]x``; with ``p_f`` frozen at its first estimate it annihilates the chain's yaw
    direction (clone ``(g, 0)``, feature ``g x p_f_first``) whatever the current estimates.
    """
    name = "dri_fej"

    def correct_H_slam(self, H_th, H_p, H_f, p_N, p_f_N, p_lin, p_f_lin):
        # world-frame rotation block H_f [p_f - p_c]x with p_f at its first estimate
        return H_f @ SO3.hat_batch(np.broadcast_to(p_f_N, p_lin.shape) - p_lin), H_p, H_f


class DriSw(DriNaive):
    """DRI Sec. IV: each feature anchored to a clone's frame, re-anchored before that clone leaves."""
    name = "dri_sw"
    feature_coords = AnchoredFeature()


class DliNaive(Std):
    """Left-invariant IMU state and clones (X_true = X Exp(xi)), additive features, Jacobians at the
    current estimates: the left-invariant counterpart of ``dri_naive`` (DRI Sec. VI, ref. [33])."""
    name = "dli_naive"
    coords = LeftInvariantError()
    needs_slam_features = True

    def phi(self, Phi_w, Q_w, ends):
        M0 = self.coords.imu_map(None, None, R_c=self.coord_rotation(ends.start[0], ends.first[0]))
        M1 = self.coords.imu_map(None, None, R_c=ends.end[0])
        return M1 @ Phi_w @ M0.T, M1 @ Q_w @ M1.T          # M is orthogonal


class DliFej(Fej):
    """``dli_naive`` with first estimates everywhere: fej's Jacobians (Phi's theta column, the clones'
    and the features' H) and the body-frame coordinates themselves at first-estimate rotations.

    With ``M_k = diag(R_k^T, ...)`` at the propagated (first) rotation, the chain
    ``M_k+1 Phi_fej M_k^-1`` telescopes, so ``Phi N_k = N_k+1`` with ``N_k = M_k N_w(first_k)`` and
    ``H N = H_w,fej N_w = 0``: the nullspace is fej's, seen in first-estimate body frames.  Taking M at
    the updated rotation instead would insert ``diag(R_post R_prop^T, ...)`` between two intervals, a
    small rotation of the world-frame yaw direction that is not about gravity, and lose it.
    """
    name = "dli_fej"
    coords = LeftInvariantError()
    needs_slam_features = True

    def coord_rotation(self, current, first):
        return first

    def phi(self, Phi_w, Q_w, ends):
        Phi, Q = Fej.phi(self, Phi_w, Q_w, ends)
        M0 = self.coords.imu_map(None, None, R_c=ends.first[0])
        M1 = self.coords.imu_map(None, None, R_c=ends.end[0])
        return M1 @ Phi @ M0.T, M1 @ Q @ M1.T


VARIANTS = {cls.name: cls for cls in (Std, Fej, FejT, Fej2, Oc, Ri, Ideal, DriNaive, DriFej, DriSw, DliNaive,
                                      DliFej)}


def make_variant(name):
    return VARIANTS[name]()
