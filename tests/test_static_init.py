"""Static initialization: zero-velocity detection, gravity direction, gyro bias."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vins_graph.errors import DatasetError
from vins_graph.initial import initial_state, make_P0
from vins_graph.io.dataset import Calibration, Dataset, Features, ImuData
from vins_graph.lie import SO3
from vins_graph.static_init import StaticConfig, detect_static, gravity_aligned_rotation, static_initialization

RATE = 200.0
G = 9.81


def make_imu(static_s, moving_s, R0, bg, *, vibration=(0.0, 0.0), seed=1, omega=0.4):
    """IMU at rest with attitude R0 for static_s, then a rotation about body x at ``omega``.

    Rotation about the IMU's own origin: the specific force stays R^T (0, 0, g).
    """
    rng = np.random.default_rng(seed)
    calib = Calibration(imu_rate_hz=RATE)
    t = np.arange(int((static_s + moving_s) * RATE)) / RATE
    tau = np.clip(t - static_s, 0.0, None)
    w_true = np.where((t > static_s)[:, None], [omega, 0.0, 0.0], 0.0)
    R = np.array([R0 @ SO3.exp(np.array([omega * s, 0.0, 0.0])) for s in tau])
    f_true = np.einsum("nji,j->ni", R, [0.0, 0.0, G])
    sg = calib.gyro_noise_density * np.sqrt(RATE) + vibration[0]
    sa = calib.accel_noise_density * np.sqrt(RATE) + vibration[1]
    gyro = w_true + bg + sg * rng.standard_normal((len(t), 3))
    accel = f_true + sa * rng.standard_normal((len(t), 3))
    return ImuData(t, gyro, accel), calib


def dataset(imu, calib, frame_rate=20.0):
    frames = np.arange(imu.t[0], imu.t[-1], 1.0 / frame_rate)
    feats = Features(np.zeros(0), np.zeros(0, int), np.zeros(0, np.int64), np.zeros((0, 2)))
    return Dataset(calib, imu, feats, camera_times=frames, meta={"name": "synthetic"})


R0 = Rotation.from_euler("ZYX", [40.0, -25.0, 160.0], degrees=True).as_matrix()
BG = np.array([0.004, -0.011, 0.02])


def test_gravity_aligned_rotation_matches_scipy_zyx_without_yaw():
    rng = np.random.default_rng(3)
    for _ in range(50):
        yaw, pitch, roll = rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)
        R_true = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        a_rest = R_true.T @ [0.0, 0.0, G]
        R = gravity_aligned_rotation(a_rest)
        expected = Rotation.from_euler("ZYX", [0.0, pitch, roll]).as_matrix()
        np.testing.assert_allclose(R, expected, atol=1e-12)


def test_detects_end_of_rest_and_recovers_tilt_and_gyro_bias():
    imu, calib = make_imu(3.0, 3.0, R0, BG, vibration=(3e-3, 0.3))
    win = detect_static(imu, calib)
    assert win.t_start == pytest.approx(0.0)
    # the rotation starts at 3.0 s; one 0.1 s block of motion may hide in the noise
    assert 2.8 <= win.t_end <= 3.1, win.t_end
    init = static_initialization(dataset(imu, calib), yaw_sigma_deg=5.0)
    assert init.t <= win.t_end and init.t > win.t_end - 0.05 - 1e-9
    tilt = np.degrees(np.arccos(np.clip((init.R_GI.T @ [0, 0, 1]) @ (R0.T @ [0, 0, 1]), -1, 1)))
    # the specific-force mean over ~600 samples has ~0.3/sqrt(600) = 0.012 m/s^2 noise: 0.07 deg
    assert tilt < 0.2, tilt
    np.testing.assert_allclose(init.bg, BG, atol=1e-3)
    assert np.degrees(np.arctan2(init.R_GI[1, 0], init.R_GI[0, 0])) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_array_equal(init.v_GI, 0.0)
    np.testing.assert_array_equal(init.p_GI, 0.0)
    np.testing.assert_allclose(init.P0, make_P0(np.zeros(3), np.zeros(3), 5.0))
    assert init.source == "data"


def test_static_interval_may_follow_motion():
    moving, _ = make_imu(0.0, 2.0, R0, BG, seed=4)
    rest, calib = make_imu(3.0, 0.0, R0 @ SO3.exp(np.array([0.8, 0, 0])), BG, seed=5)
    imu = ImuData(np.concatenate([moving.t, rest.t + 2.0]), np.vstack([moving.gyro, rest.gyro]),
                  np.vstack([moving.accel, rest.accel]))
    win = detect_static(imu, calib)
    assert 1.9 <= win.t_start <= 2.2 and win.t_end == pytest.approx(imu.t[-1], abs=0.1)


def test_no_static_interval_is_a_clear_error():
    imu, calib = make_imu(0.0, 4.0, R0, BG)
    with pytest.raises(DatasetError, match="no static interval"):
        static_initialization(dataset(imu, calib))


def test_too_short_rest_is_an_error():
    imu, calib = make_imu(3.0, 3.0, R0, BG)
    with pytest.raises(DatasetError, match="shorter than"):
        detect_static(imu, calib, StaticConfig(min_static_s=5.0))


def test_accelerometer_in_g_units_is_an_error():
    imu, calib = make_imu(3.0, 1.0, R0, BG)
    imu = ImuData(imu.t, imu.gyro, imu.accel / G)
    with pytest.raises(DatasetError, match="accelerometer units"):
        detect_static(imu, calib)


def test_too_little_imu_data_is_an_error():
    imu, calib = make_imu(0.5, 0.0, R0, BG)
    with pytest.raises(DatasetError, match="at least"):
        detect_static(imu, calib)


# ------------------------------------------------------------ real data

@pytest.fixture(scope="module")
def euroc():
    from vins_graph.io.eqvio import load_builtin
    return load_builtin()


def test_euroc_static_window_ends_at_take_off(euroc):
    init = initial_state(euroc, mode="auto", yaw_sigma_deg=1.0)
    assert init.source == "data"
    t_rel = init.t - euroc.imu.t[0]
    # the ground truth (not used by the detector) starts moving at about 5.1 s
    assert 4.5 <= t_rel <= 5.2, t_rel
    assert init.t in set(euroc.frame_times)
    R, p, v, bg, ba = euroc.groundtruth.state(init.t)
    assert np.linalg.norm(v) < 0.01, v
    # tilt error ~ |b_a| / g with EuRoC's b_a ~ 0.1 m/s^2
    tilt = np.degrees(np.arccos(np.clip((init.R_GI.T @ [0, 0, 1]) @ (R.T @ [0, 0, 1]), -1, 1)))
    assert tilt < 1.0, tilt
    np.testing.assert_allclose(init.bg, bg, atol=2e-3)


def test_start_inside_the_static_interval_uses_only_earlier_imu():
    imu, calib = make_imu(3.0, 2.0, R0, BG, vibration=(3e-3, 0.3))
    ds = dataset(imu, calib)
    end = static_initialization(ds)
    early = static_initialization(ds, config=StaticConfig(start_before_end_s=1.0))
    assert early.t == pytest.approx(end.t - 1.0, abs=0.051)
    m = imu.t <= early.t
    np.testing.assert_allclose(early.bg, imu.gyro[m].mean(axis=0))
    np.testing.assert_allclose(early.R_GI, gravity_aligned_rotation(imu.accel[m].mean(axis=0)))
    with pytest.raises(DatasetError, match="no camera frame"):
        static_initialization(ds, config=StaticConfig(start_before_end_s=10.0))
