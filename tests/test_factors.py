"""Jacobians of the smoother's coordinate maps, checked through GTSAM's own retractions."""
import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from factors.fej import fej_jacobian
from factors.invariant_prior import (invariant_error, invariant_jacobian, invariant_jacobian_exact,
                                     pose_tangent_to_world, world_error_to_gtsam, world_error_to_invariant)
from vins_graph.conventions import UP_G
from vins_graph.lie import SO3, numerical_jacobian
from vins_graph.initial import yaw_direction
from vins_graph.smoother.modes import nullspace_gtsam


@pytest.fixture
def state():
    rng = np.random.default_rng(3)
    R = SO3.exp(rng.normal(size=3))
    return R, rng.normal(size=3) * 4, rng.normal(size=3)


def _retract(R, p, v, d):
    T = gtsam.Pose3(gtsam.Rot3(R), p).retract(d[0:6])
    return T.rotation().matrix(), T.translation(), v + d[6:9]


def test_invariant_jacobian_is_the_derivative_at_the_reference(state):
    R, p, v = state
    num = numerical_jacobian(lambda d: invariant_error(*_retract(R, p, v, d), R, p, v), np.zeros(9))
    np.testing.assert_allclose(num, invariant_jacobian(R, p, v), atol=1e-7)


def test_exact_invariant_jacobian_away_from_the_reference(state):
    R, p, v = state
    R_ref, p_ref, v_ref = SO3.exp([0.1, -0.2, 0.3]) @ R, p + [0.3, 0.1, -0.2], v + [0.05, 0.0, 0.1]
    num = numerical_jacobian(lambda d: invariant_error(*_retract(R, p, v, d), R_ref, p_ref, v_ref), np.zeros(9))
    np.testing.assert_allclose(num, invariant_jacobian_exact(R, p, v, R_ref, p_ref, v_ref), atol=1e-7)


def test_unobservable_directions_are_constant_in_invariant_coordinates(state):
    R, p, v = state
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose3(gtsam.Rot3(R), p))
    vals.insert(V(0), v)
    N = nullspace_gtsam(vals, [X(0), V(0)])          # 9 x 4 in gtsam's tangent
    ext = invariant_jacobian(R, p, v) @ N
    expected = np.zeros((9, 4))
    expected[3:6, 0:3] = np.eye(3)
    expected[0:3, 3] = UP_G
    np.testing.assert_allclose(ext, expected, atol=1e-12)
    # and the gtsam-tangent directions really are a world yaw / translation (numerically)
    eps = 1e-6
    Rz = SO3.exp(UP_G * eps)
    R2, p2, v2 = _retract(R, p, v, N[:, 3] * eps)
    np.testing.assert_allclose(R2, Rz @ R, atol=1e-11)
    np.testing.assert_allclose(p2, Rz @ p, atol=1e-10)
    np.testing.assert_allclose(v2, Rz @ v, atol=1e-10)


def _world_perturb(R, p, v, bg, ba, e):
    return SO3.exp(e[0:3]) @ R, p + e[3:6], v + e[6:9], bg + e[9:12], ba + e[12:15]


def test_world_error_to_gtsam_tangent(state):
    R, p, v = state
    bg, ba = np.array([1e-3, 2e-3, 0]), np.array([0.01, 0, -0.02])
    T0 = gtsam.Pose3(gtsam.Rot3(R), p)
    b0 = gtsam.imuBias.ConstantBias(ba, bg)

    def gtsam_local(e):
        R1, p1, v1, bg1, ba1 = _world_perturb(R, p, v, bg, ba, e)
        return np.concatenate([T0.localCoordinates(gtsam.Pose3(gtsam.Rot3(R1), p1)), v1 - v,
                               b0.localCoordinates(gtsam.imuBias.ConstantBias(ba1, bg1))])
    np.testing.assert_allclose(numerical_jacobian(gtsam_local, np.zeros(15)), world_error_to_gtsam(R), atol=1e-7)


def test_world_error_to_invariant(state):
    R, p, v = state

    def inv(e):
        R1, p1, v1, _, _ = _world_perturb(R, p, v, 0, 0, e)
        return np.concatenate([invariant_error(R1, p1, v1, R, p, v), e[12:15], e[9:12]])
    np.testing.assert_allclose(numerical_jacobian(inv, np.zeros(15)), world_error_to_invariant(p, v), atol=1e-7)
    # P0's yaw direction becomes (g, 0, 0)
    n = world_error_to_invariant(p, v) @ yaw_direction(p, v)
    np.testing.assert_allclose(n, np.r_[UP_G, np.zeros(12)], atol=1e-12)


def test_pose_covariance_to_file_convention_sampled(state):
    R, p, _ = state
    T = gtsam.Pose3(gtsam.Rot3(R), p)
    rng = np.random.default_rng(5)
    L = rng.normal(size=(6, 6)) * 1e-3
    Sigma = L @ L.T + np.eye(6) * 1e-6
    d = rng.multivariate_normal(np.zeros(6), Sigma, size=20000)
    out = []
    for di in d:
        Ti = T.retract(di)
        out.append(np.r_[SO3.log(Ti.rotation().matrix() @ R.T), Ti.translation() - p])
    M = pose_tangent_to_world(R)
    expected = M @ Sigma @ M.T
    sample = np.cov(np.array(out).T)
    assert np.abs(sample - expected).max() < 0.05 * np.abs(expected).max(), (sample, expected)
    # first order is exact: the numerical Jacobian of (theta, dp) wrt the retraction is M
    f = lambda dd: np.r_[SO3.log(T.retract(dd).rotation().matrix() @ R.T), T.retract(dd).translation() - p]  # noqa
    np.testing.assert_allclose(numerical_jacobian(f, np.zeros(6)), M, atol=1e-7)


def test_fej_jacobian_uses_lin_point_for_A_and_current_for_b():
    pose_lin, pose_cur = gtsam.Pose3(), gtsam.Pose3(gtsam.Rot3.Rz(0.3), [1.0, 0.0, 0.0])
    f = gtsam.PriorFactorPose3(X(0), gtsam.Pose3(gtsam.Rot3.Rx(0.2), [0, 1.0, 0]), gtsam.noiseModel.Unit.Create(6))
    lin, cur = gtsam.Values(), gtsam.Values()
    lin.insert(X(0), pose_lin)
    cur.insert(X(0), pose_cur)
    A, b = fej_jacobian(f, lin, cur)

    def numerical(at):
        """Central differences of the whitened error under Pose3's retraction at ``at``."""
        eps, cols = 1e-6, []
        for e in np.eye(6):
            plus, minus = gtsam.Values(), gtsam.Values()
            plus.insert(X(0), at.atPose3(X(0)).retract(eps * e))
            minus.insert(X(0), at.atPose3(X(0)).retract(-eps * e))
            cols.append((f.whitenedError(plus) - f.whitenedError(minus)) / (2 * eps))
        return np.column_stack(cols)

    np.testing.assert_allclose(A, numerical(lin), atol=1e-7)          # the Jacobian at the lin point
    np.testing.assert_allclose(b, -f.whitenedError(cur), atol=1e-12)  # the residual at the estimate
    assert np.abs(A - numerical(cur)).max() > 1e-3                    # which is not the Jacobian there


def test_bias_vector_order_is_accelerometer_first():
    b = gtsam.imuBias.ConstantBias(np.array([1.0, 2, 3]), np.array([4.0, 5, 6]))
    np.testing.assert_array_equal(b.vector(), [1, 2, 3, 4, 5, 6])
    assert B(0) != X(0)


@pytest.fixture(scope="module")
def window():
    from vins_graph.estimators import RunConfig, resolve_initial
    from vins_graph.sim import SimConfig, simulate
    from vins_graph.smoother.window import FixedLagSmoother
    ds = simulate(SimConfig(trajectory="circle", duration=1.2, seed=1))
    return FixedLagSmoother(ds, resolve_initial(ds, RunConfig(init="draw")), "std", {"max_iterations": 1}).run()


def test_smart_fej_system_equals_gtsam_smart_factors_at_one_point(window):
    from factors.smart_fej import smart_fej_system
    from vins_graph.smoother.window import Layout
    sm = window
    lay = Layout(sm.window_keys())
    smart = sm.tracks.factors()
    Hs, gs, gkeys = sm._hessian(smart, sm.values, lay)
    H, g = np.zeros((lay.dim, lay.dim)), np.zeros(lay.dim)
    i = lay.idx(gkeys)
    H[np.ix_(i, i)] += Hs
    g[i] += gs
    H2, g2, _ = smart_fej_system(sm.tracks.measurement_rows(smart), sm.values, sm.values, sm.tracks.camera, lay,
                                 sm.tracks.triangulation)
    assert np.linalg.norm(H2 - H) / np.linalg.norm(H) < 1e-9
    assert np.linalg.norm(g2 - g) / np.linalg.norm(g) < 1e-9


def test_smart_fej_system_keeps_the_nullspace_away_from_the_lin_point(window):
    from factors.smart_fej import smart_fej_system
    from vins_graph.smoother.window import Layout
    sm = window
    keys = sm.window_keys()
    lay = Layout(keys)
    cur = gtsam.Values(sm.values)
    rng = np.random.default_rng(1)
    for k in sm.window:                        # the current estimate moves 1 cm / 0.3 deg away
        cur.update(X(k), cur.atPose3(X(k)).retract(np.r_[rng.normal(size=3) * 0.005, rng.normal(size=3) * 0.01]))
    rows = sm.tracks.measurement_rows(sm.tracks.factors())
    H, g, _ = smart_fej_system(rows, sm.values, cur, sm.tracks.camera, lay, sm.tracks.triangulation)
    N = nullspace_gtsam(sm.values, keys)
    lam = np.linalg.eigvalsh(H)[-1]
    for n in N.T:
        # zero to rounding: H n against the size of the terms it sums (measured 1e-14 .. 1.5e-13),
        # and the energy bound (measured 1e-17 .. 6e-14)
        assert np.linalg.norm(H @ n) < 1e-12 * np.linalg.norm(np.abs(H) @ np.abs(n))
        assert abs(n @ H @ n) / (n @ n * lam) < 1e-12
        assert abs(n @ g) / (np.linalg.norm(n) * np.linalg.norm(g)) < 1e-9
    Hc, _, _ = smart_fej_system(rows, cur, cur, sm.tracks.camera, lay, sm.tracks.triangulation)
    # Jacobians at the current poses leak along yaw (measured 1.1e-5)
    assert np.abs(N[:, 3] @ Hc @ N[:, 3]) / (N[:, 3] @ N[:, 3] * lam) > 1e-8


def test_smart_fej_system_is_the_schur_complement_at_lin_poses_and_the_current_point(window):
    """FEJ smart factor = numerical Jacobians with the frozen poses at x_lin and the point at its current
    estimate (the point is in no prior), point eliminated, residual at the current estimate."""
    from factors.smart_fej import smart_fej_system
    from vins_graph.smoother.window import Layout
    sm = window
    lin, cur = sm.values, gtsam.Values(sm.values)
    rng = np.random.default_rng(2)
    for k in sm.window:                        # the estimate moved 1 cm / 0.3 deg away from x_lin
        cur.update(X(k), cur.atPose3(X(k)).retract(np.r_[rng.normal(size=3) * 0.005, rng.normal(size=3) * 0.01]))
    def point_at_cur(f):
        f.point(lin)                           # no cached triangulation
        return f.point(cur)

    rows = [r for r in sm.tracks.measurement_rows(sm.tracks.factors())
            if len(r[1]) >= 3 and point_at_cur(r[0]).valid()]
    factor, keys, uv = rows[0]
    P = point_at_cur(factor).get()
    assert np.linalg.norm(P - factor.point(lin).get()) > 1e-4     # the two points differ
    K, body_P_sensor, sigma = sm.tracks.K, sm.tracks.body_P_sensor, sm.tracks.camera[3]

    def project(T, P):
        return gtsam.PinholeCameraCal3_S2(T.compose(body_P_sensor), K).project(P)

    F = np.zeros((2 * len(keys), 6 * len(keys)))
    E = np.zeros((2 * len(keys), 3))
    r = np.zeros(2 * len(keys))
    for a, key in enumerate(keys):
        T = lin.atPose3(key)
        F[2 * a:2 * a + 2, 6 * a:6 * a + 6] = numerical_jacobian(lambda d: project(T.retract(d), P), np.zeros(6)) / sigma
        E[2 * a:2 * a + 2] = numerical_jacobian(lambda d: project(T, P + d), np.zeros(3)) / sigma
        r[2 * a:2 * a + 2] = (project(cur.atPose3(key), P) - uv[a]) / sigma
    Q = np.eye(len(r)) - E @ np.linalg.solve(E.T @ E, E.T)
    H_ref, g_ref = F.T @ Q @ F, F.T @ Q @ r
    H, g, _ = smart_fej_system([(factor, keys, uv)], lin, cur, sm.tracks.camera, Layout(keys), sm.tracks.triangulation)
    assert np.linalg.norm(H - H_ref) / np.linalg.norm(H_ref) < 1e-5
    assert np.linalg.norm(g - g_ref) / np.linalg.norm(g_ref) < 1e-5


def test_smart_fej_system_drops_a_non_finite_track_and_keeps_the_others(window):
    from factors.smart_fej import smart_fej_system
    from factors.triangulation import DEGENERATE
    from vins_graph.smoother.window import Layout
    sm = window
    lay = Layout(sm.window_keys())
    rows = sm.tracks.measurement_rows(sm.tracks.factors())
    H_ref, g_ref, _ = smart_fej_system(rows[1:], sm.values, sm.values, sm.tracks.camera, lay, sm.tracks.triangulation)
    factor, keys, uv = rows[0]
    bad = uv.copy()
    bad[0] = np.inf                                   # e.g. a corrupted measurement
    H, g, st = smart_fej_system([(factor, keys, bad)] + rows[1:], sm.values, sm.values, sm.tracks.camera, lay,
                             sm.tracks.triangulation)
    assert np.all(np.isfinite(H)) and np.all(np.isfinite(g))
    assert st[0] == DEGENERATE and np.all(st[1:] == smart_fej_system(rows[1:], sm.values, sm.values, sm.tracks.camera,
                                                                     lay, sm.tracks.triangulation)[2])
    assert np.linalg.norm(H - H_ref) <= 1e-12 * np.linalg.norm(H_ref)
    assert np.linalg.norm(g - g_ref) <= 1e-12 * np.linalg.norm(g_ref)
