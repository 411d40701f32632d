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


# ------------------------------------------------------------ the interval factor (every array sample)
def _interval_values(rng):
    from gtsam.symbol_shorthand import V
    v = _values(rng)
    v.insert(V(0), rng.normal(0, 1, 3))
    return v


def _random_whitening(rng, q=10):
    return rng.normal(size=(q, 12)), rng.normal(size=q)


def test_interval_factor_jacobians():
    from gtsam.symbol_shorthand import V
    from factors.magnetic import mag_interval_factor
    rng = np.random.default_rng(5)
    values = _interval_values(rng)
    L, b = _random_whitening(rng)
    f = mag_interval_factor(X(0), V(0), M(0), M(1), L, b, np.array([0, 0, -9.81]))
    _check_jacobians(f, values, [X(0), V(0), M(0), M(1)])


def test_interval_factor_is_invariant_to_a_world_yaw_and_translation():
    from gtsam.symbol_shorthand import V
    from factors.magnetic import mag_interval_factor
    rng = np.random.default_rng(6)
    values = _interval_values(rng)
    R_w, t_w = SO3.exp([0, 0, -2.1]), np.array([-4.0, 7.0, 2.0])
    moved = gtsam.Values()
    T = values.atPose3(X(0))
    moved.insert(X(0), gtsam.Pose3(gtsam.Rot3(R_w @ T.rotation().matrix()), R_w @ T.translation() + t_w))
    for key in (V(0), M(0), M(1)):
        moved.insert(key, R_w @ values.atVector(key))
    f = mag_interval_factor(X(0), V(0), M(0), M(1), *_random_whitening(rng), np.array([0, 0, -9.81]))
    assert np.abs(f.unwhitenedError(values) - f.unwhitenedError(moved)).max() < 1e-12


def _interval_in(scene_field, rng, n=11, dt=0.01, span=None):
    """A rotating, accelerating body in a field ``scene_field(p) -> (B, G)`` (world): z, G, dR and dp
    as the array and the IMU give them, and theta computed directly from the states.  ``span``:
    the interval's length (``(n - 1) dt`` by default), sampled at n nodes."""
    g = np.array([0, 0, -9.81])
    tau = np.linspace(0.0, (n - 1) * dt if span is None else span, n)
    w, a_G = rng.normal(0, 1, 3), rng.normal(0, 2, 3)
    R = np.array([SO3.exp(w * t) for t in tau]) @ SO3.exp(rng.normal(size=3))
    v0, p0 = rng.normal(0, 1, 3), rng.normal(0, 0.5, 3)
    p = p0 + v0 * tau[:, None] + 0.5 * a_G * tau[:, None] ** 2
    B_G, G_G = scene_field(p)
    z = np.einsum("nji,nj->ni", R, B_G)                                       # R_i^T B(p_i)
    G = np.swapaxes(R, 1, 2) @ G_G @ R
    dR = R[0].T @ R
    dp = (p - p0 - v0 * tau[:, None] - 0.5 * g * tau[:, None] ** 2) @ R[0]      # R_0^T (...): gtsam's deltaPij
    theta = np.r_[R[0].T @ B_G[0], R[0].T @ v0, R[0].T @ g, R[0].T @ B_G[-1]]
    return tau, dR, dp, z, G, theta, R[0].T @ v0, R[0].T @ g


def _linear_field(rng):
    B0, Gw = rng.normal(0, 30, 3), _sym_traceless(rng, 1)[0]
    return lambda p: (B0 + p @ Gw.T, np.broadcast_to(Gw, (len(p), 3, 3)))


def _dipole_field(rng):
    from vins_graph.sim.magfield import MagScene
    scene = MagScene(dipole_p=np.array([[1.2, -0.4, 0.3]]), dipole_m=np.array([[20.0, -10.0, 5.0]]))
    return scene.field_and_gradient


def _measured(n):
    return np.r_[False, np.ones(n - 1, dtype=bool)]


def test_interval_model_is_exact_in_a_linear_field():
    """In a field linear in position the trapezoid rule is exact, so y = W theta at the true states."""
    from factors.magnetic import interval_model
    rng = np.random.default_rng(7)
    for _ in range(5):
        tau, dR, dp, z, G, theta, u, gamma = _interval_in(_linear_field(rng), rng)
        W, y, Sigma = interval_model(tau, dR, dp, z, G, np.tile(np.eye(8) * 1e-4, (len(tau), 1, 1)),
                                     _measured(len(tau)), u, gamma)
        assert W.shape == (3 * (len(tau) - 1) + 3, 12)
        assert np.abs(y - W @ theta).max() < 1e-9 * np.abs(y).max()


def test_interval_model_converges_at_second_order_in_a_dipole_field():
    """Near a dipole the field is curved: halving the sample step divides the model's error by about
    4 (the trapezoid rule with each node's own gradient), not 2 (one end's gradient per segment)."""
    from factors.magnetic import interval_model
    rng = np.random.default_rng(11)
    field = _dipole_field(rng)
    state = rng.bit_generator.state
    errors = []
    for n in (6, 11, 21, 41):
        rng.bit_generator.state = state                 # the same motion, sampled finer
        tau, dR, dp, z, G, theta, u, gamma = _interval_in(field, rng, n=n, span=0.2)
        W, y, _ = interval_model(tau, dR, dp, z, G, np.tile(np.eye(8), (n, 1, 1)), _measured(n), u, gamma)
        errors.append(np.abs((y - W @ theta)[-3:]).max())      # the field carried to the interval's end
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert errors[0] > 1e-4 and np.all((ratios > 3.3) & (ratios < 4.7)), (errors, ratios)


def test_interval_noise_model_is_the_linear_map_of_the_fit_errors():
    """y - W theta is linear in the nodes' 8 fit errors each (field and gradient): Sigma must be
    J C J^T with J its derivative, taken here by central differences of the model itself."""
    from factors.magnetic import interval_model
    from vins_graph.io.mag import gradient_matrix
    rng = np.random.default_rng(8)
    tau, dR, dp, z, G, theta, u, gamma = _interval_in(_dipole_field(rng), rng, n=7)
    n = len(tau)
    S = rng.normal(size=(n, 8, 8)) * 0.05
    C = S @ np.swapaxes(S, 1, 2) + 1e-4 * np.eye(8)
    measured = _measured(n)
    _, _, Sigma = interval_model(tau, dR, dp, z, G, C, measured, u, gamma, floor_uT=0.0)

    def residual(e):
        e = e.reshape(n, 8)
        W, y, _ = interval_model(tau, dR, dp, z + e[:, :3], G + gradient_matrix(e[:, 3:]), C, measured, u, gamma)
        return y - W @ theta
    h = 1e-3
    J = np.stack([(residual(h * e) - residual(-h * e)) / (2 * h) for e in np.eye(8 * n)], axis=1)
    Cn = np.zeros((8 * n, 8 * n))
    for i in range(n):
        Cn[8 * i:8 * i + 8, 8 * i:8 * i + 8] = C[i]
    np.testing.assert_allclose(Sigma, J @ Cn @ J.T, rtol=0, atol=1e-10 * np.abs(Sigma).max())


def test_whitened_information_keeps_the_cost():
    """Full rank: the cost up to a constant.  A direction the rows do not see (a zero column of W)
    is dropped, and the cost is still kept along every other."""
    from factors.magnetic import whitened_information
    rng = np.random.default_rng(9)
    S = rng.normal(size=(30, 30))
    Sigma = S @ S.T + np.eye(30)
    y = rng.normal(size=30)
    for zero_cols in ((), (7,), (2, 10)):
        W = rng.normal(size=(30, 12))
        W[:, list(zero_cols)] = 0.0
        L, b = whitened_information(W, y, Sigma)
        assert L.shape == (12 - len(zero_cols), 12)

        def full(th):
            r = y - W @ th
            return 0.5 * r @ np.linalg.solve(Sigma, r)
        th = rng.normal(size=(4, 12))
        diffs = [full(t) - 0.5 * np.sum((L @ t - b) ** 2) for t in th]
        assert np.ptp(diffs) < 1e-9 * max(1.0, abs(diffs[0]))


def test_interval_factor_at_the_ground_truth_lies_within_its_noise():
    """Every array sample of 0.1 s intervals on the dipole scene, with the true states, the true
    biases in the IMU deltas and the true field: the whitened residual's chi-square per row is
    at most about 1.  It is well below (0.14-0.35 on seeds 10-12 of three trajectories): the fits'
    residual variance factor makes the model 3-7 times conservative (vins_graph.magnetic)."""
    from gtsam.symbol_shorthand import V
    from factors.magnetic import interval_information, mag_interval_factor
    from vins_graph.smoother.problem import ImuStream, imu_params
    ds = simulate(SimConfig(duration=20.0, seed=10, mag_scene="dipoles"))
    fit = fit_field(ds.mag, ds.calibration.magnetometer)
    imu = ImuStream(ds.imu, imu_params(ds.calibration), 0.5)
    g = ds.calibration.gravity
    times = np.arange(1.0, 19.0, 0.1)
    chi, rows = [], 0
    for t0, t1 in zip(times[:-1], times[1:]):
        values = gtsam.Values()
        for key, t in ((0, t0), (1, t1)):
            R, p, v, bg, ba = ds.groundtruth.state(t)
            values.insert(X(key), gtsam.Pose3(gtsam.Rot3(R), p))
            values.insert(V(key), v)
            values.insert(M(key), ds.magfield.B_at(t))
        R0, _, v0, bg, ba = ds.groundtruth.state(t0)
        L, b = interval_information(fit, t0, t1, R0, v0, gtsam.imuBias.ConstantBias(ba, bg), g, imu.deltas_at)
        f = mag_interval_factor(X(0), V(0), M(0), M(1), L, b, g)
        chi.append(2 * f.error(values))
        rows += len(b)
    per_row = np.sum(chi) / rows
    assert 0.05 < per_row < 1.5, per_row
