"""The one trajectory interpolator, against the simulator's spline at fast rotation."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vins_graph.errors import ConfigError
from vins_graph.io import GroundTruth
from vins_graph.io.interpolate import interpolate_states
from vins_graph.lie import SO3
from vins_graph.sim.bspline import SE3Spline


@pytest.fixture(scope="module")
def spinning():
    """A spline turning at up to 3.5 rad/s about a wandering axis while moving at up to 1.8 m/s."""
    tau = np.arange(-1, 40) * 0.1
    axis = np.column_stack([0.3 * np.sin(3 * tau), np.full_like(tau, 0.2), np.ones_like(tau)])
    R = np.array([SO3.exp(a / np.linalg.norm(a) * 3.0 * t) for a, t in zip(axis, tau)])
    p = np.column_stack([1.5 * tau, 0.5 * np.sin(2 * tau), 0.1 * np.cos(3 * tau)])
    return SE3Spline(R, p, 0.0, 0.1)


def sampled(spline, rate):
    st = spline.evaluate(np.arange(0.0, 3.5, 1.0 / rate))
    return st, Rotation.from_matrix(st.R_GI).as_quat()


@pytest.mark.parametrize("rate,pos_mm,rot_deg,vel", [(20, 0.01, 0.1, 0.004), (400, 2e-3, 3e-4, 1e-5)])
def test_against_the_spline_at_3_rad_per_s(spinning, rate, pos_mm, rot_deg, vel):
    st, q = sampled(spinning, rate)
    assert np.linalg.norm(st.omega_I, axis=1).max() > 3.0
    t = np.sort(np.random.default_rng(0).uniform(0.05, 3.4, 2000))
    exact = spinning.evaluate(t)
    p, qi, v = interpolate_states(st.t, t, st.p_GI, q, st.v_G)
    ori = (Rotation.from_quat(qi) * Rotation.from_matrix(exact.R_GI).inv()).magnitude()
    assert np.linalg.norm(p - exact.p_GI, axis=1).max() < pos_mm * 1e-3
    assert np.degrees(ori.max()) < rot_deg
    assert np.linalg.norm(v - exact.v_G, axis=1).max() < vel
    if rate == 20:   # without velocities the position is linear, and much worse
        p_lin = interpolate_states(st.t, t, st.p_GI, q)[0]
        assert np.linalg.norm(p_lin - exact.p_GI, axis=1).max() > 0.5e-3


def test_exact_at_the_samples_and_clipped_outside(spinning):
    st, q = sampled(spinning, 50)
    p, qi, v, w = interpolate_states(st.t, st.t, st.p_GI, q, st.v_G, (st.omega_I,))
    assert np.array_equal(p, st.p_GI) and np.array_equal(v, st.v_G) and np.array_equal(w, st.omega_I)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", qi, q)), 1.0, atol=1e-15)
    p_out = interpolate_states(st.t, [-1.0, 99.0], st.p_GI, q, st.v_G)[0]
    np.testing.assert_array_equal(p_out, st.p_GI[[0, -1]])


def test_groundtruth_at_and_state(spinning):
    st, q = sampled(spinning, 100)
    z = np.zeros_like(st.p_GI)
    gt = GroundTruth(st.t, st.p_GI, q, st.v_G, z + 1e-3, z - 1e-2)
    rows = gt.at([0.5, 1.234])
    R, p, v, bg, ba = gt.state(1.234)
    np.testing.assert_allclose(p, rows.p_GI[1])
    np.testing.assert_allclose(R, Rotation.from_quat(rows.q_GI[1]).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(bg, 1e-3)
    with pytest.raises(ConfigError, match="outside the ground truth"):
        gt.state(10.0)
