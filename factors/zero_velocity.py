"""Zero-motion factors for static keyframes.

``body_velocity_factor(X(k), V(k), sigma)``: the body-frame velocity is zero,
``r = R^T v / sigma``.  A body-frame quantity is unchanged by a rotation of
the world about gravity and by a translation, so the factor's Jacobian at any
point annihilates the four unobservable directions at that point, which a
world-frame ``v = 0`` prior does only where ``v = 0`` exactly.  With Pose3's
body-side retraction ``R Exp(w)`` and a world-frame velocity ``v + dv``::

    r(w, dv) = Exp(-w) R^T (v + dv) = u + [u]x w + R^T dv,   u = R^T v

so ``dr/dw = [u]x``, ``dr/drho = 0`` and ``dr/dv = R^T`` (checked against
numerical derivatives in ``tests/test_zupt.py``).

``zero_motion_factor(X(a), X(b), sigma_rot, sigma_pos)``: the pose did not
change between two keyframes, gtsam's ``BetweenFactorPose3`` with the identity.
"""
import gtsam
import numpy as np

from vins_graph.lie import SO3


def body_vector_factor(noise, pose_key, vec_key, z_I=None):
    """A world-frame vector seen in the body frame, ``r = R^T u_G - z_I`` (``z_I`` None: zero).

    The derivation above, with ``v`` any world vector (the velocity here, the
    magnetic field in :mod:`factors.magnetic`).
    """
    z_I = np.zeros(3) if z_I is None else np.asarray(z_I, dtype=float)

    def error(this, values, jacobians):
        R = values.atPose3(pose_key).rotation().matrix()
        u = R.T @ values.atVector(vec_key)
        if jacobians is not None:
            jacobians[0] = np.hstack([SO3.hat(u), np.zeros((3, 3))])
            jacobians[1] = R.T
        return u - z_I

    return gtsam.CustomFactor(noise, [pose_key, vec_key], error)


def body_velocity_factor(pose_key, vel_key, sigma):
    return body_vector_factor(gtsam.noiseModel.Isotropic.Sigma(3, float(sigma)), pose_key, vel_key)


def zero_motion_factor(key_a, key_b, sigma_rot, sigma_pos):
    sigmas = np.r_[np.full(3, float(sigma_rot)), np.full(3, float(sigma_pos))]
    return gtsam.BetweenFactorPose3(key_a, key_b, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sigmas))
