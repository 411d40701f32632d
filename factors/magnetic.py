"""Magnetic factors: the world field M(k) at each keyframe, seen by the array and carried along the path.

``M(k)`` is a 3-vector variable (world frame, microtesla).  Both factors are
``gtsam.CustomFactor``s with analytic Jacobians under Pose3's body-side
retraction (``R Exp(w)``, ``p + R rho``, tangent order (w, rho)); the tests
check them against numerical derivatives through gtsam's own ``retract``.

``mag_field_factor(X(k), M(k), z, cov)``: the array's fitted body field,
``r = R_k^T M_k - z``, so ``dr/dw = [R^T M]x``, ``dr/drho = 0``, ``dr/dM = R^T``.

``mag_gradient_factor(X(k), M(k), X(k+1), M(k+1), G_k, G_k1, cov)``: the field
change along the path, eq. (12) integrated by the trapezoid rule,

    r = R_k^T [(M_k+1 - M_k) - 1/2 (R_k G_k R_k^T + R_k+1 G_k+1 R_k+1^T)(p_k+1 - p_k)]

with ``G`` the body gradients of the two keyframes.  Written in body frame k,
it is unchanged by a rotation of the world about gravity and a translation, at
any linearization point.  With ``a = R_k^T dM``, ``b = R_k^T dp``,
``S = R_k^T R_k+1`` and ``c = R_k+1^T dp``, ``r = a - G_k b / 2 - S G_k+1 c / 2`` and

    dr/dw_k    = [a]x - G_k [b]x / 2 - [S G_k+1 c]x / 2
    dr/drho_k  = (G_k + S G_k+1 S^T) / 2
    dr/dw_k+1  = S ([G_k+1 c]x - G_k+1 [c]x) / 2
    dr/drho_k+1 = -(G_k S + S G_k+1) / 2
    dr/dM_k = -R_k^T,   dr/dM_k+1 = R_k^T

:func:`gradient_factor_covariance` gives its noise from the fits' gradient
covariances along the keyframes' displacement, each fit counted once per
factor as if held over the interval.
"""
import gtsam
import numpy as np

from .zero_velocity import body_vector_factor
from vins_graph.io.mag import gradient_design
from vins_graph.lie import SO3


def mag_field_factor(pose_key, field_key, z_I, cov):
    """The fitted body field ``z_I`` (3,) with its 3x3 covariance."""
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=float))
    return body_vector_factor(noise, pose_key, field_key, z_I)


def mag_gradient_residual(R0, p0, M0, R1, p1, M1, G0, G1, jacobians=False):
    """The gradient factor's residual (and its six 3x3 Jacobian blocks: w0, rho0, M0, w1, rho1, M1)."""
    dM, dp = M1 - M0, p1 - p0
    a, b = R0.T @ dM, R0.T @ dp
    S = R0.T @ R1
    c = R1.T @ dp
    SGc = S @ G1 @ c
    r = a - 0.5 * G0 @ b - 0.5 * SGc
    if not jacobians:
        return r
    J_w0 = SO3.hat(a) - 0.5 * G0 @ SO3.hat(b) - 0.5 * SO3.hat(SGc)
    J_r0 = 0.5 * (G0 + S @ G1 @ S.T)
    J_w1 = 0.5 * S @ (SO3.hat(G1 @ c) - G1 @ SO3.hat(c))
    J_r1 = -0.5 * (G0 @ S + S @ G1)
    return r, (J_w0, J_r0, -R0.T, J_w1, J_r1, R0.T)


def mag_gradient_factor(pose0, field0, pose1, field1, G0, G1, cov):
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=float))
    G0, G1 = np.asarray(G0, dtype=float), np.asarray(G1, dtype=float)

    def error(this, values, jacobians):
        T0, T1 = values.atPose3(pose0), values.atPose3(pose1)
        args = (T0.rotation().matrix(), T0.translation(), values.atVector(field0),
                T1.rotation().matrix(), T1.translation(), values.atVector(field1), G0, G1)
        if jacobians is None:
            return mag_gradient_residual(*args)
        r, (J_w0, J_r0, J_M0, J_w1, J_r1, J_M1) = mag_gradient_residual(*args, jacobians=True)
        jacobians[0] = np.hstack([J_w0, J_r0])
        jacobians[1] = J_M0
        jacobians[2] = np.hstack([J_w1, J_r1])
        jacobians[3] = J_M1
        return r

    return gtsam.CustomFactor(noise, [pose0, field0, pose1, field1], error)


def gradient_factor_covariance(R0, R1, dp_G, C_g0, C_g1, floor_uT=1e-4):
    """Covariance of the gradient factor's residual from the two fits' gradient noise (5x5 each).

    ``r`` holds ``-1/2 (D(b) g0 + S D(c) g1)`` with ``b = R0^T dp``, ``c = R1^T dp`` and ``D`` the
    array model's design block.  Each keyframe's fit enters the factors on both its sides, so the
    factors are not independent; counting one gradient noise per factor, as if held over the
    interval (``g0 = g1``, covariance the mean of the two), gives the summed field change its
    right long-run variance, as the filter does (:mod:`vins_graph.magnav.filter`).  A small floor
    keeps it positive definite at rest."""
    b, c = R0.T @ dp_G, R1.T @ dp_G
    S = R0.T @ R1
    D = 0.5 * (gradient_design(b)[:, 3:] + S @ gradient_design(c)[:, 3:])
    return D @ (0.5 * (C_g0 + C_g1)) @ D.T + floor_uT ** 2 * np.eye(3)


def keyframe_magnetic_factors(fit, k, t, T, prev=None):
    """What keyframe k (time t, pose T) adds: M(k)'s start value R z, its field factor and, with
    ``prev = (kp, t_p, T_p)``, the gradient factor from keyframe kp.

    ``fit`` is the array's :class:`vins_graph.magnetic.FieldFit`; returns (M_start, [(oldest keyframe,
    factor), ...]), the oldest keyframe being where a fixed-lag window absorbs the factor.
    """
    from gtsam.symbol_shorthand import M, X
    z, G, C = fit.at(t)
    R = T.rotation().matrix()
    added = [(k, mag_field_factor(X(k), M(k), z, C[:3, :3]))]
    if prev is not None:
        kp, t_p, T_p = prev
        zp, Gp, Cp = fit.at(t_p)
        cov = gradient_factor_covariance(T_p.rotation().matrix(), R, T.translation() - T_p.translation(),
                                         Cp[3:, 3:], C[3:, 3:])
        added.append((kp, mag_gradient_factor(X(kp), M(kp), X(k), M(k), Gp, G, cov)))
    return R @ z, added

