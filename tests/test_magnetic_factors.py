"""The smoother's magnetic factors: Jacobians through gtsam's retractions, invariance, residual at the truth."""
import gtsam
import numpy as np
from gtsam.symbol_shorthand import M, X
from scipy.spatial.transform import Rotation

from factors.magnetic import gradient_factor_covariance, mag_field_factor, mag_gradient_factor
from helpers_smoother import retraction
from vins_graph.lie import SO3, numerical_jacobian
from vins_graph.magnetic import fit_field
from vins_graph.sim import SimConfig, simulate
from vins_graph.smoother.problem import key_dim


def _values(rng):
    v = gtsam.Values()
    for k in (0, 1):
        v.insert(X(k), gtsam.Pose3(gtsam.Rot3(SO3.exp(rng.normal(size=3))), rng.normal(size=3)))
        v.insert(M(k), rng.normal(0, 30, 3))
    return v


def _check_jacobians(factor, values, keys, h=1e-6):
    """Each analytic column against central differences of the whitened error under values.retract."""
    A, _ = factor.linearize(values).jacobian()      # whitened, columns in the order of the keys
    n = sum(key_dim(k) for k in keys)
    num = numerical_jacobian(factor.whitenedError, values, dim=n, eps=h, plus=retraction(keys))
    for col in range(n):
        assert np.allclose(A[:, col], num[:, col], atol=1e-6 * max(1.0, np.abs(num[:, col]).max())), col


def test_field_factor_jacobians():
    rng = np.random.default_rng(1)
    values = _values(rng)
    f = mag_field_factor(X(0), M(0), rng.normal(0, 30, 3), np.diag([0.02, 0.03, 0.025]) ** 2)
    _check_jacobians(f, values, [X(0), M(0)])


def test_gradient_factor_jacobians():
    rng = np.random.default_rng(2)
    values = _values(rng)
    G0, G1 = (np.array(g) for g in _sym_traceless(rng, 2))
    f = mag_gradient_factor(X(0), M(0), X(1), M(1), G0, G1, np.eye(3) * 0.01)
    _check_jacobians(f, values, [X(0), M(0), X(1), M(1)])


def _sym_traceless(rng, n):
    out = []
    for _ in range(n):
        A = rng.normal(0, 10, (3, 3))
        A = 0.5 * (A + A.T)
        out.append(A - np.trace(A) / 3 * np.eye(3))
    return out


def test_residuals_are_invariant_to_a_world_yaw_and_translation():
    rng = np.random.default_rng(3)
    values = _values(rng)
    G0, G1 = _sym_traceless(rng, 2)
    R_w, t_w = SO3.exp([0, 0, 0.9]), np.array([5.0, -3.0, 1.0])
    moved = gtsam.Values()
    for k in (0, 1):
        T = values.atPose3(X(k))
        moved.insert(X(k), gtsam.Pose3(gtsam.Rot3(R_w @ T.rotation().matrix()), R_w @ T.translation() + t_w))
        moved.insert(M(k), R_w @ values.atVector(M(k)))
    for f in (mag_field_factor(X(0), M(0), np.ones(3), np.eye(3)),
              mag_gradient_factor(X(0), M(0), X(1), M(1), G0, G1, np.eye(3))):
        assert np.abs(f.unwhitenedError(values) - f.unwhitenedError(moved)).max() < 1e-12


def test_residuals_at_the_ground_truth_lie_within_their_noise():
    """Keyframes 0.1 s apart on the dipole scene: with the true poses and the true field the whitened
    residuals stay within their noise (3-dof chi-square mean at most about 3) given the fits' covariances,
    which the residual variance factor inflates where the array's first-order model misfits; with the
    sensor noise alone the gradient factor would be far outside it."""
    ds = simulate(SimConfig(duration=30.0, seed=4, mag_scene="dipoles"))
    fit = fit_field(ds.mag, ds.calibration.magnetometer)
    keys = np.arange(0, len(fit.t), 10)                      # 10 Hz keyframes on the array's samples
    gt = ds.groundtruth.at(fit.t[keys])
    R = Rotation.from_quat(gt.q_GI).as_matrix()
    B_true = ds.magfield.B_G[np.searchsorted(ds.magfield.t, fit.t[keys] - 1e-9)]
    values = gtsam.Values()
    chi_field, chi_grad, chi_grad_sigma = [], [], []
    for i, k in enumerate(keys):
        values.insert(X(i), gtsam.Pose3(gtsam.Rot3(R[i]), gt.p_GI[i]))
        values.insert(M(i), B_true[i])
    for i, k in enumerate(keys):
        f = mag_field_factor(X(i), M(i), fit.B_I[k], fit.cov[k, :3, :3])
        chi_field.append(2 * f.error(values))
        if i + 1 < len(keys):
            j = keys[i + 1]
            cov = gradient_factor_covariance(R[i], R[i + 1], gt.p_GI[i + 1] - gt.p_GI[i], fit.cov[k, 3:, 3:],
                                             fit.cov[j, 3:, 3:])
            g = mag_gradient_factor(X(i), M(i), X(i + 1), M(i + 1), fit.G_I[k], fit.G_I[j], cov)
            chi_grad.append(2 * g.error(values))
            raw = gradient_factor_covariance(R[i], R[i + 1], gt.p_GI[i + 1] - gt.p_GI[i],
                                             fit.cov[k, 3:, 3:] / fit.variance_factor[k],
                                             fit.cov[j, 3:, 3:] / fit.variance_factor[j])
            g = mag_gradient_factor(X(i), M(i), X(i + 1), M(i + 1), fit.G_I[k], fit.G_I[j], raw)
            chi_grad_sigma.append(2 * g.error(values))
    assert 0.2 < np.mean(chi_grad) < 4.0, np.mean(chi_grad)
    assert np.mean(chi_grad_sigma) > 10 * np.mean(chi_grad), np.mean(chi_grad_sigma)
    # the field's covariance is conservative (the residual variance factor, vins_graph.magnetic)
    assert np.mean(chi_field) < 6.0, np.mean(chi_field)
