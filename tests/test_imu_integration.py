"""Noise-free simulated IMU, integrated from the true initial state, reproduces the ground truth."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vins_graph.sim import SimConfig, integrate_imu, simulate
from vins_graph.sim.trajectories import CIRCLE_RADIUS, CIRCLE_SPEED


def noise_free(trajectory, duration=10.0):
    return simulate(SimConfig(trajectory=trajectory, duration=duration, seed=4, imu_noise=False, pixel_noise=False,
                              max_features=10))


@pytest.mark.parametrize("trajectory", ["circle", "figure8", "sine3d"])
def test_integrated_imu_reproduces_ground_truth_pose(trajectory):
    ds = noise_free(trajectory)
    gt = ds.groundtruth
    assert gt.t[-1] - gt.t[0] >= 10.0 - 1e-2
    R, p, v = integrate_imu(ds.imu.t, ds.imu.gyro, ds.imu.accel, Rotation.from_quat(gt.q_GI[0]).as_matrix(),
                            gt.p_GI[0], gt.v_GI[0], gt.bg, gt.ba, ds.calibration.gravity)
    pos_err = np.linalg.norm(p - gt.p_GI, axis=1).max()
    rot_err = np.rad2deg((Rotation.from_matrix(R).inv() * Rotation.from_quat(gt.q_GI)).magnitude().max())
    assert pos_err < 1e-3, f"{trajectory}: position error {pos_err:.3g} m"
    assert rot_err < 0.01, f"{trajectory}: rotation error {rot_err:.3g} deg"
    assert np.linalg.norm(v - gt.v_GI, axis=1).max() < 1e-3
    # the trajectory must actually move and turn for this to mean anything
    assert np.linalg.norm(gt.p_GI[-1] - gt.p_GI[0]) > 3.0
    assert np.abs(ds.imu.gyro - gt.bg).max() > 0.1


def test_wrong_bias_is_detected():
    """Sanity check of the test above: a 1e-3 m/s^2 vertical bias error shows as 0.5 b t^2 over 10 s."""
    ds = noise_free("circle")  # level body: body z stays world z
    gt = ds.groundtruth
    _, p, _ = integrate_imu(ds.imu.t, ds.imu.gyro, ds.imu.accel, Rotation.from_quat(gt.q_GI[0]).as_matrix(),
                            gt.p_GI[0], gt.v_GI[0], gt.bg, gt.ba + [0, 0, 1e-3], ds.calibration.gravity)
    dt_total = gt.t[-1] - gt.t[0]
    np.testing.assert_allclose(p[-1] - gt.p_GI[-1], [0, 0, -0.5e-3 * dt_total**2], atol=1e-4)


def test_circle_specific_force_matches_closed_form():
    """accel = R^T (a - g) + b_a with a from the analytic circle (centripetal plus the height sine)."""
    ds = noise_free("circle")
    gt, t = ds.groundtruth, ds.groundtruth.t
    w = CIRCLE_SPEED / CIRCLE_RADIUS
    a_G = np.column_stack([-w**2 * CIRCLE_RADIUS * np.cos(w * t), -w**2 * CIRCLE_RADIUS * np.sin(w * t),
                           -0.1 * (2 * np.pi / 10) ** 2 * np.sin(2 * np.pi * t / 10)])
    R = Rotation.from_quat(gt.q_GI)
    expected = R.inv().apply(a_G - ds.calibration.gravity) + gt.ba
    # the spline smooths the analytic curve by O((w dt)^2): < 1e-4 m/s^2 here
    assert np.abs(ds.imu.accel - expected).max() < 1e-4, np.abs(ds.imu.accel - expected).max()
    # level body turning at the circle's rate
    np.testing.assert_allclose(ds.imu.gyro - gt.bg, np.tile([0, 0, w], (len(t), 1)), atol=1e-6)


@pytest.mark.parametrize("trajectory", ["circle", "figure8", "sine3d"])
def test_gtsam_preintegration_agrees_between_frames(trajectory):
    """Independent check of the IMU conventions (body rate, specific force, gravity) with GTSAM.

    Each camera interval is preintegrated with the mean of consecutive samples
    and predicted from the true state; the prediction must land on the truth.
    """
    gtsam = pytest.importorskip("gtsam")
    ds = noise_free(trajectory)
    gt, imu = ds.groundtruth, ds.imu
    params = gtsam.PreintegrationParams.MakeSharedU(-ds.calibration.gravity[2])
    for set_cov in (params.setGyroscopeCovariance, params.setAccelerometerCovariance,
                    params.setIntegrationCovariance):
        set_cov(1e-8 * np.eye(3))
    rot = lambda k: gtsam.Rot3(Rotation.from_quat(gt.q_GI[k]).as_matrix())  # noqa: E731
    frames = np.searchsorted(imu.t, ds.camera_times)
    worst_p = worst_r = 0.0
    for a, b in zip(frames[:-1], frames[1:]):
        bias = gtsam.imuBias.ConstantBias(gt.ba[a], gt.bg[a])
        pim = gtsam.PreintegratedImuMeasurements(params, bias)
        for k in range(a, b):
            pim.integrateMeasurement(0.5 * (imu.accel[k] + imu.accel[k + 1]), 0.5 * (imu.gyro[k] + imu.gyro[k + 1]),
                                     imu.t[k + 1] - imu.t[k])
        pred = pim.predict(gtsam.NavState(rot(a), gt.p_GI[a], gt.v_GI[a]), bias)
        worst_p = max(worst_p, np.linalg.norm(pred.position() - gt.p_GI[b]))
        worst_r = max(worst_r, np.linalg.norm(gtsam.Rot3.Logmap(pred.attitude().between(rot(b)))))
    assert worst_p < 1e-4 and np.rad2deg(worst_r) < 1e-4, (worst_p, np.rad2deg(worst_r))


def test_smoother_preintegration_follows_fast_rotation():
    """The smoother's preintegration (midpoint rule) predicts the handheld truth between keyframes
    (measured: 0.0008 deg at worst); holding each sample over its step, a zero-order hold, is off
    by up to 0.10 deg per 0.1 s during a glance, a bias that made the smoother's orientation NEES
    on handheld 5.9 (2.2 with the midpoint rule)."""
    import gtsam

    from vins_graph.smoother.problem import ImuStream, imu_params
    ds = simulate(SimConfig(trajectory="handheld", duration=20.0, seed=4, imu_noise=False, pixel_noise=False,
                            max_features=10))
    gt, imu = ds.groundtruth, ds.imu
    stream = ImuStream(imu, imu_params(ds.calibration), 0.5)
    bias = gtsam.imuBias.ConstantBias(gt.ba[0], gt.bg[0])
    frames = ds.camera_times
    rate = np.linalg.norm(imu.gyro - gt.bg, axis=1)
    worst_mid, worst_hold = 0.0, 0.0
    for a, b in zip(frames[:-1], frames[1:]):
        ia, ib = np.searchsorted(gt.t, [a, b])
        if rate[ia:ib].max() < 2.5:
            continue
        start = gtsam.NavState(gtsam.Rot3(Rotation.from_quat(gt.q_GI[ia]).as_matrix()), gt.p_GI[ia], gt.v_GI[ia])
        hold = gtsam.PreintegratedCombinedMeasurements(imu_params(ds.calibration), bias)
        for k in range(ia, ib):
            hold.integrateMeasurement(imu.accel[k], imu.gyro[k], gt.t[k + 1] - gt.t[k])
        R_true = Rotation.from_quat(gt.q_GI[ib])
        for pim, name in ((stream.preintegrate(a, b, bias), "mid"), (hold, "hold")):
            R = Rotation.from_matrix(pim.predict(start, bias).pose().rotation().matrix())
            err = np.degrees((R.inv() * R_true).magnitude())
            if name == "mid":
                worst_mid = max(worst_mid, err)
            else:
                worst_hold = max(worst_hold, err)
    assert worst_hold > 0.1, worst_hold                    # the test sees fast rotation
    assert worst_mid < 0.01 * worst_hold, (worst_mid, worst_hold)
