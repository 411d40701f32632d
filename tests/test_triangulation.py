"""factors.triangulation against GTSAM's own smart-factor triangulation, track by track."""
import gtsam
import numpy as np
import pytest

from factors.smart_fej import triangulate_tracks
from factors.triangulation import (BEHIND_CAMERA, DEGENERATE, FAR_POINT, OUTLIER, STATUS_NAMES, VALID,
                                   TriangulationParams, status_of, triangulate)


@pytest.fixture(scope="module", params=["circle", "sine3d"])
def window(request):
    from vins_graph.estimators import RunConfig, resolve_initial
    from vins_graph.sim import SimConfig, simulate
    from vins_graph.smoother.window import FixedLagSmoother
    ds = simulate(SimConfig(trajectory=request.param, duration=4.0, seed=3, max_features=60))
    return FixedLagSmoother(ds, resolve_initial(ds, RunConfig(init="draw")), "invariant").run()


def test_statuses_and_points_equal_gtsams_on_perturbed_windows(window):
    sm = window
    rows = sm.tracks.measurement_rows(sm.tracks.factors())
    rng = np.random.default_rng(0)
    seen = np.zeros(len(STATUS_NAMES), int)
    worst = 0.0
    for trial in range(12):
        vals = gtsam.Values(sm.values)
        for k in sm.window:              # up to 2.5 cm / 1.4 deg per pose: outliers and points behind cameras
            x = gtsam.symbol("x", k)
            vals.update(x, vals.atPose3(x).retract(rng.normal(size=6) * 0.0025 * (trial % 4)))
        P, status = triangulate_tracks(rows, vals, sm.tracks.camera, sm.tracks.triangulation)
        for i, (f, _, _) in enumerate(rows):
            ref = f.point(vals)          # gtsam triangulates: the cameras moved
            assert status[i] == status_of(ref), (trial, i)
            seen[status[i]] += 1
            if status[i] == VALID:
                p = ref.get()
                depth = np.linalg.norm(p - vals.atPose3(rows[i][1][0]).translation())
                worst = max(worst, np.linalg.norm(P[i] - p) / depth)
    # DLT through A^T A loses half the digits of GTSAM's SVD: measured 1e-8 relative to the depth at most
    assert worst < 1e-6
    assert seen[VALID] > 50 and seen[OUTLIER] > 10 and seen[BEHIND_CAMERA] > 0


def _views(P, n_views, rng, noise=0.0):
    """Cameras looking at P from a 1 m arc (R_WC, t_WC) and their pixels."""
    K = (450.0, 440.0, 0.0, 320.0, 240.0)
    R_WC, t_WC, uv = [], [], []
    for a in np.linspace(-0.5, 0.5, n_views):
        c = np.array([a, 0.1 * a * a, 0.0])
        z = (P - c) / np.linalg.norm(P - c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        pc = R.T @ (P - c)
        R_WC.append(R)
        t_WC.append(c)
        uv.append([K[0] * pc[0] / pc[2] + K[3], K[1] * pc[1] / pc[2] + K[4]] + rng.normal(size=2) * noise)
    return np.array(R_WC), np.array(t_WC), np.array(uv), K


def test_noise_free_tracks_give_the_point_and_lm_refines_noisy_ones_like_gtsam():
    rng = np.random.default_rng(1)
    params = TriangulationParams(rank_tolerance=1.0, refine=True, landmark_distance=100.0, outlier_px=10.0)
    points = [np.array([0.3, -0.2, 4.0]), np.array([-1.0, 0.5, 9.0]), np.array([0.0, 0.0, 2.0])]
    parts = [_views(P, m, rng) for P, m in zip(points, (2, 5, 12))]
    track = np.repeat(np.arange(3), [len(p[0]) for p in parts])
    R_WC, t_WC, uv = (np.concatenate([p[i] for p in parts]) for i in range(3))
    P, status = triangulate(track, 3, R_WC, t_WC, uv, parts[0][3], params)
    assert np.all(status == VALID)
    assert np.allclose(P, points, atol=1e-9)
    # noisy views: the same steps as gtsam's triangulatePoint3 with its Levenberg-Marquardt refinement
    R_WC, t_WC, uv, K = _views(points[1], 8, rng, noise=1.0)
    P, status = triangulate(np.zeros(8, int), 1, R_WC, t_WC, uv, K, params)
    cal = gtsam.Cal3_S2(*K)
    cams = gtsam.CameraSetCal3_S2()
    meas = gtsam.Point2Vector()
    for R, t, z in zip(R_WC, t_WC, uv):
        cams.append(gtsam.PinholeCameraCal3_S2(gtsam.Pose3(gtsam.Rot3(R), t), cal))
        meas.append(z)
    ref = gtsam.triangulatePoint3(cams, meas, rank_tol=1.0, optimize=True)
    assert status[0] == VALID
    assert np.linalg.norm(P[0] - ref) < 1e-6 * np.linalg.norm(ref)


def test_degenerate_behind_and_far_tracks_are_named():
    rng = np.random.default_rng(2)
    R_WC, t_WC, uv, K = _views(np.array([0.2, 0.1, 5.0]), 4, rng)
    params = TriangulationParams(rank_tolerance=1.0, refine=False, landmark_distance=3.0, outlier_px=5.0)
    _, status = triangulate(np.zeros(4, int), 1, R_WC, t_WC, uv, K, params)
    assert status[0] == FAR_POINT
    # one view: under-constrained; the same view twice (no baseline): rank 2
    _, status = triangulate(np.array([0, 1, 1]), 2, R_WC[[0, 1, 1]], t_WC[[0, 1, 1]], uv[[0, 1, 1]], K, params)
    assert list(status) == [DEGENERATE, DEGENERATE]
    # a camera turned around sees the point behind it
    R_back = R_WC.copy()
    R_back[1] = R_back[1] @ np.diag([-1.0, 1.0, -1.0])
    _, status = triangulate(np.zeros(4, int), 1, R_back, t_WC, uv, K, TriangulationParams(1.0, False, 0.0, 0.0))
    assert status[0] == BEHIND_CAMERA


def test_tracks_must_be_consecutive():
    R = np.repeat(np.eye(3)[None], 3, axis=0)
    with pytest.raises(ValueError, match="consecutive"):
        triangulate(np.array([0, 1, 0]), 2, R, np.zeros((3, 3)), np.zeros((3, 2)), (1.0, 1.0, 0.0, 0.0, 0.0),
                    TriangulationParams(1.0, False, 0.0, 0.0))


def test_a_singular_refinement_system_is_a_rejected_step_not_an_error():
    # a point near a camera's plane (the static start) gives a 1e19 JtJ that is singular in double:
    # that track's step fails (NaN: Levenberg-Marquardt raises its lambda), the others are solved
    from factors.triangulation import _solve
    A = np.stack([np.eye(3) * 2.0, np.array([[1e19, 1e19, 0.0], [1e19, 1e19, 0.0], [0.0, 0.0, 1.0]]),
                  np.diag([1.0, 4.0, 5.0])])
    b = np.array([[2.0, 4.0, 6.0], [1.0, 1.0, 1.0], [1.0, 4.0, 5.0]])
    x = _solve(A, b)
    assert np.allclose(x[:, 0], [1.0, 2.0, 3.0]) and np.allclose(x[:, 2], [1.0, 1.0, 1.0])
    assert np.isnan(x[:, 1]).all()


def test_random_tracks_refine_like_gtsam():
    """Tracks of 2-8 views, baselines 0.1 mm to 2 m, points 0.5-200 m, pixel noise 0.5-20 px.

    Some damped systems fail GTSAM's pivot test R_ii^2 >= 2^-24 A_ii (a short
    baseline against a near point): rejected steps there, so the refined
    points agree only where the same test is applied.
    """
    rng = np.random.default_rng(0)
    K = (450.0, 440.0, 0.0, 320.0, 240.0)
    cal = gtsam.Cal3_S2(*K)
    tracks = []
    for _ in range(400):
        P = rng.normal(size=3) * rng.choice([1, 5, 50]) + [0, 0, rng.choice([0.5, 3, 20, 200])]
        base = rng.choice([1e-4, 1e-2, 0.3, 2.0])
        views = []
        for _ in range(rng.integers(2, 9)):
            c = rng.normal(size=3) * base
            R = gtsam.Rot3.Expmap(rng.normal(size=3) * rng.choice([0.01, 0.3, 2.0])).matrix()
            pc = R.T @ (P - c)
            views.append((R, c, np.array([K[0] * pc[0] / pc[2] + K[3], K[1] * pc[1] / pc[2] + K[4]])
                          + rng.normal(size=2) * rng.choice([0.5, 3, 20])))
        tracks.append(views)
    track = np.repeat(np.arange(len(tracks)), [len(v) for v in tracks])
    R_WC, t_WC, uv = (np.array([v[i] for views in tracks for v in views]) for i in range(3))
    params = TriangulationParams(1.0, True, 0.0, 0.0)
    P, status = triangulate(track, len(tracks), R_WC, t_WC, uv, K, params)
    worst, valid = 0.0, 0
    for i, views in enumerate(tracks):
        cams, meas = gtsam.CameraSetCal3_S2(), gtsam.Point2Vector()
        for R, c, z in views:
            cams.append(gtsam.PinholeCameraCal3_S2(gtsam.Pose3(gtsam.Rot3(R), c), cal))
            meas.append(z)
        ref = gtsam.triangulateSafe(cams, meas, gtsam.TriangulationParameters(1.0, True, 0.0, 0.0))
        assert status[i] == status_of(ref), i
        if status[i] == VALID:
            valid += 1
            worst = max(worst, np.linalg.norm(P[i] - ref.get()) / np.linalg.norm(ref.get() - views[0][1]))
    assert valid > 100
    assert worst < 1e-6


def test_failed_tracks_have_no_point():
    rng = np.random.default_rng(2)
    R_WC, t_WC, uv, K = _views(np.array([0.2, 0.1, 5.0]), 4, rng)
    P, status = triangulate(np.array([0, 1, 1, 1]), 2, R_WC, t_WC, uv, K, TriangulationParams(1.0, True, 0.0, 0.0))
    assert status[0] == DEGENERATE and np.isnan(P[0]).all()
    assert status[1] == VALID and np.isfinite(P[1]).all()
