"""Magnetic scene, magnetometer array, its files and the field fit."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vins_graph.cli import main
from vins_graph.errors import DatasetError
from vins_graph.io import read_dataset, write_dataset
from vins_graph.io.mag import MagArray, MagData, cube_offsets, gradient_design
from vins_graph.magnetic import fit_field
from vins_graph.sim import SimConfig, simulate
from vins_graph.sim.magfield import MU0_4PI_UT, MagScene, dipole_scene, earth_field


def random_scene(seed=0, n=6):
    rng = np.random.default_rng(seed)
    return MagScene(earth_field(), rng.uniform(-3, 3, (n, 3)), rng.uniform(-50, 50, (n, 3)), "test")


def query_points(scene, seed=1, n=200, clearance=0.4):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-4, 4, (4 * n, 3))
    d = np.linalg.norm(p[:, None] - scene.dipole_p[None], axis=2).min(axis=1)
    return p[d > clearance][:n]


def test_gradient_is_symmetric_and_traceless():
    scene = random_scene()
    _, G = scene.field_and_gradient(query_points(scene))
    assert np.abs(G).max() > 10.0          # the test points see real gradients
    assert np.abs(G - G.transpose(0, 2, 1)).max() < 1e-12
    assert np.abs(np.trace(G, axis1=1, axis2=2)).max() < 1e-12


def test_analytic_gradient_matches_finite_differences():
    scene = random_scene(3)
    p = query_points(scene, 4, 50)
    _, G = scene.field_and_gradient(p)
    h = 1e-5
    num = np.stack([(scene.field_at(p + h * e) - scene.field_at(p - h * e)) / (2 * h) for e in np.eye(3)], axis=2)
    assert np.abs(num - G).max() < 1e-6 * max(1.0, np.abs(G).max())


def test_field_is_minus_the_gradient_of_the_dipole_potential():
    """An independent formula: B = -c grad(m . r / |r|^3), the scalar potential of a dipole."""
    scene = random_scene(5, n=3)
    p = query_points(scene, 6, 40)

    def potential(x):
        r = x[:, None] - scene.dipole_p[None]
        return MU0_4PI_UT * (np.einsum("nki,ki->nk", r, scene.dipole_m) / np.linalg.norm(r, axis=2) ** 3).sum(1)
    h = 1e-6
    grad = np.stack([(potential(p + h * e) - potential(p - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
    assert np.allclose(scene.field_at(p), earth_field() - grad, atol=1e-6, rtol=1e-6)


def test_earth_scene_is_uniform():
    B, G = MagScene().field_and_gradient(np.random.default_rng(0).uniform(-10, 10, (20, 3)))
    assert np.allclose(B, earth_field()) and np.all(G == 0)
    e = earth_field()
    assert np.isclose(np.linalg.norm(e), 47.0) and np.isclose(np.degrees(np.arctan2(-e[2], e[1])), 64.0)


def test_dipoles_keep_their_distance_from_the_path():
    rng = np.random.default_rng(2)
    s = np.linspace(0, 2 * np.pi, 2000)
    path = np.column_stack([5 * np.cos(s), 5 * np.sin(s), 1 + 0 * s])
    scene = dipole_scene(rng, path)
    d = np.linalg.norm(path[:, None] - scene.dipole_p[None], axis=2)
    assert len(scene.dipole_p) == 30
    assert d.min(axis=0).min() >= 0.5 - 1e-3 and d.min(axis=0).max() <= 3.0
    m = np.linalg.norm(scene.dipole_m, axis=1)
    assert m.min() >= 1.0 and m.max() <= 50.0


@pytest.fixture(scope="module")
def mag_ds():
    return simulate(SimConfig(duration=4.0, seed=3, mag_scene="dipoles"))


def test_simulated_array_reads_the_body_field_at_each_sensor(mag_ds):
    ds = mag_ds
    arr = ds.calibration.magnetometer
    assert len(arr.offsets_m) == 8 and arr.rate_hz == 100.0
    k = 57                                         # one sample time, 8 rows
    rows = slice(8 * k, 8 * k + 8)
    t = ds.mag.t[rows][0]
    gt = ds.groundtruth.at([t])
    R = Rotation.from_quat(gt.q_GI[0]).as_matrix()
    expect = ds.magscene.field_at(gt.p_GI[0] + arr.offsets_m @ R.T) @ R
    resid = (ds.mag.B[rows] - expect) / arr.noise_uT
    assert np.abs(resid).max() < 5.0 and np.abs(resid).max() > 0.05   # noise of the stated sigma is there
    B, G = ds.magscene.field_and_gradient(gt.p_GI)
    i = np.searchsorted(ds.magfield.t, t)
    assert np.allclose(ds.magfield.B_G[i], B[0]) and np.allclose(ds.magfield.G_G[i], G[0])


def test_fit_is_unbiased_with_the_stated_covariance_in_a_linear_field():
    """A field linear in position (earth + a constant symmetric traceless gradient) is the fit's exact
    model: the errors must match sigma^2 (A^T A)^-1 (8-dof chi-square mean over many samples)."""
    rng = np.random.default_rng(7)
    arr = MagArray(cube_offsets(0.2), noise_uT=0.05)
    A = gradient_design(arr.offsets_m)
    n = 4000
    x = rng.normal(0, 20, (n, 8))
    y = x @ A.T + arr.noise_uT * rng.standard_normal((n, 24))
    mag = MagData(np.repeat(np.arange(n) / 100.0, 8), np.tile(np.arange(8), n), y.reshape(-1, 3))
    fit = fit_field(mag, arr)
    est = np.column_stack([fit.B_I, fit.G_I[:, 0, 0], fit.G_I[:, 1, 1], fit.G_I[:, 0, 1], fit.G_I[:, 0, 2],
                           fit.G_I[:, 1, 2]])
    e = est - x
    stated = arr.noise_uT ** 2 * np.linalg.inv(A.T @ A)
    nees = np.einsum("ni,ij,nj->n", e, np.linalg.inv(stated), e)
    assert abs(nees.mean() - 8.0) < 3 * np.sqrt(16.0 / n)       # chi2(8): mean 8, var 16
    # the exact model leaves residuals of the noise: the variance factor is chi2(16)/16 floored at 1
    assert np.allclose(fit.cov, fit.variance_factor[:, None, None] * stated)
    share = np.mean(fit.variance_factor > 1)
    assert 0.4 < share < 0.6 and np.percentile(fit.variance_factor, 95) < 1.7
    assert np.allclose(np.trace(fit.G_I, axis1=1, axis2=2), 0) and np.allclose(fit.G_I, fit.G_I.transpose(0, 2, 1))


def _fit_errors(edge):
    ds = simulate(SimConfig(duration=4.0, seed=3, mag_scene="dipoles", mag_cube_m=edge, imu_noise=False,
                            pixel_noise=False))
    fit = fit_field(ds.mag, ds.calibration.magnetometer)
    R = Rotation.from_quat(ds.groundtruth.at(fit.t).q_GI).as_matrix()
    B_I = np.einsum("nji,nj->ni", R, ds.magfield.B_G)
    G_I = np.einsum("nji,njk,nkl->nil", R, ds.magfield.G_G, R)
    return np.abs(fit.B_I - B_I).max(axis=1), np.linalg.norm(fit.G_I - G_I, axis=(1, 2)), G_I


def test_fit_model_error_is_second_order_in_the_array_size():
    """On the dipole scene the first-order model is not exact.  For the cube, the curvature's bias of B,
    1/2 d2B : <r r> = h^2/2 laplacian(B), is zero (the field is harmonic and the corners' second moment
    isotropic), so B's error is fourth order in the size; G's is second order (third derivatives).
    A wrong design matrix or sign would not scale so."""
    eB2, eG2, G = _fit_errors(0.2)
    eB1, eG1, _ = _fit_errors(0.1)
    assert np.linalg.norm(G, axis=(1, 2)).max() > 10.0
    assert 13.0 < np.median(eB2 / eB1) < 20.0, np.median(eB2 / eB1)
    assert 3.5 < np.median(eG2 / eG1) < 5.0, np.median(eG2 / eG1)
    # and at 0.2 m the error is a small fraction of the gradient on this path near the dipoles
    assert np.median(eG2 / np.linalg.norm(G, axis=(1, 2))) < 0.15


def test_variance_factor_reports_the_model_error():
    """Where the first-order model misfits (close to a dipole) the residuals exceed the noise and the
    fit's covariance grows with them.  The B covariance then covers the B error that sigma alone
    states far too small; for B it is conservative, since B's model error is fourth order in the array
    size and the residuals second order."""
    ds = simulate(SimConfig(duration=4.0, seed=3, mag_scene="dipoles", imu_noise=False, pixel_noise=False))
    fit = fit_field(ds.mag, ds.calibration.magnetometer)
    R = Rotation.from_quat(ds.groundtruth.at(fit.t).q_GI).as_matrix()
    e = fit.B_I - np.einsum("nji,nj->ni", R, ds.magfield.B_G)
    assert np.median(fit.variance_factor) > 10
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(fit.cov[:, :3, :3]), e)
    stated = np.einsum("ni,ij,nj->n", e, np.linalg.inv(fit.cov[0, :3, :3] / fit.variance_factor[0]), e)
    assert np.mean(stated) > 30 and np.mean(nees) < 3.0


def test_saturated_and_ill_conditioned_samples_are_skipped_and_counted():
    arr = MagArray(cube_offsets(0.2), saturation_uT=100.0)
    n = 5
    y = np.tile([10.0, 20.0, -30.0], (8 * n, 1))
    y[8 * 1 + 2, 0] = 100.0                          # one saturated sensor: the other 7 still fit
    y[8 * 3:8 * 3 + 6, 1] = -150.0                   # six saturated: two sensors cannot give 8 unknowns
    mag = MagData(np.repeat(np.arange(n) * 0.01, 8), np.tile(np.arange(8), n), y)
    fit = fit_field(mag, arr)
    assert fit.skipped_saturated == 7 and fit.skipped_ill_conditioned == 1
    assert list(np.round(fit.t, 3)) == [0.0, 0.01, 0.02, 0.04]
    assert np.allclose(fit.B_I, [10, 20, -30]) and len(fit.warnings) == 2
    assert "saturation" in fit.warnings[0] and "ill" not in fit.warnings[0]


def test_simulation_is_deterministic_and_without_the_magnetometer_unchanged(tmp_path):
    for name in ("a", "b"):
        write_dataset(simulate(SimConfig(duration=1.0, seed=4, mag_scene="dipoles")), tmp_path / name)
    for f in ("mag.csv", "magfield.csv", "magscene.yaml", "calibration.yaml", "imu.csv"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    # the magnetometer's streams are appended: everything else is bit-identical with or without it
    plain = simulate(SimConfig(duration=1.0, seed=4))
    with_mag = simulate(SimConfig(duration=1.0, seed=4, mag_scene="dipoles"))
    assert plain.mag is None and plain.calibration.magnetometer is None
    for a, b in ((plain.imu.gyro, with_mag.imu.gyro), (plain.imu.accel, with_mag.imu.accel),
                 (plain.features.uv, with_mag.features.uv), (plain.groundtruth.p_GI, with_mag.groundtruth.p_GI),
                 (plain.groundtruth.bg, with_mag.groundtruth.bg)):
        assert np.array_equal(a, b)


def test_round_trip_and_a_moved_world(tmp_path, mag_ds):
    write_dataset(mag_ds, tmp_path / "d")
    ds = read_dataset(tmp_path / "d")
    assert np.allclose(ds.mag.B, mag_ds.mag.B, atol=1e-6) and np.array_equal(ds.mag.sensor, mag_ds.mag.sensor)
    assert np.allclose(ds.magfield.G_G, mag_ds.magfield.G_G)
    assert np.allclose(ds.magscene.dipole_m, mag_ds.magscene.dipole_m)
    R_w = Rotation.from_euler("z", 70, degrees=True).as_matrix()
    t_w = np.array([3.0, -2.0, 0.5])
    moved = ds.transformed_world(R_w, t_w)
    # the moved scene at the moved path gives the moved field and gradient
    B, G = moved.magscene.field_and_gradient(moved.groundtruth.at(ds.magfield.t).p_GI)
    assert np.allclose(B, moved.magfield.B_G, atol=1e-6) and np.allclose(G, moved.magfield.G_G, atol=1e-6)
    assert np.allclose(moved.magfield.B_G, ds.magfield.B_G @ R_w.T)


def test_simulate_cli_writes_the_array_files(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["simulate", "--duration", "1", "--mag-scene", "earth", "--out", str(out)]) == 0
    assert "magnetometer samples x 8 sensors (earth)" in capsys.readouterr().out
    ds = read_dataset(out)
    assert len(ds.magfield.t) == 100 and np.all(ds.magfield.G_G == 0)
    scene_file = tmp_path / "scene.yaml"
    scene_file.write_text("earth_uT: [0, 20, -40]\ndipoles:\n  - {p: [8, 0, 1], m: [0, 0, 30]}\n")
    assert main(["simulate", "--duration", "1", "--mag-scene", str(scene_file), "--out", str(tmp_path / "f")]) == 0
    assert read_dataset(tmp_path / "f").magscene.dipole_p.tolist() == [[8.0, 0.0, 1.0]]


def _write_mag_folder(tmp_path):
    d = tmp_path / "ds"
    write_dataset(simulate(SimConfig(duration=0.5, seed=1, mag_scene="earth")), d)
    return d


def _set_offsets(folder, offsets):
    import yaml
    cal = yaml.safe_load((folder / "calibration.yaml").read_text())
    if offsets is None:
        del cal["magnetometer"]["offsets_m"]
    else:
        cal["magnetometer"]["offsets_m"] = offsets
    (folder / "calibration.yaml").write_text(yaml.safe_dump(cal))


def _corrupt(path, line, text):
    lines = path.read_text().splitlines()
    lines[line - 1] = text
    path.write_text("\n".join(lines) + "\n")


BAD = [
    ("two sensors", lambda d: _set_offsets(d, [[0, 0, 0], [0.1, 0, 0]]), "calibration.yaml", "at least 3"),
    ("collinear", lambda d: _set_offsets(d, [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]]),
     "calibration.yaml", "collinear"),
    ("no geometry", lambda d: _set_offsets(d, None), "calibration.yaml", "no array geometry"),
    ("nan", lambda d: _corrupt(d / "mag.csv", 5, "0.000000000,3,nan,1,2"), "mag.csv", "line 5: NaN or Inf"),
    ("time order", lambda d: _corrupt(d / "mag.csv", 20, "0.001000000,2,1,1,2"), "mag.csv",
     "line 20: non-monotonic magnetometer timestamp"),
    ("sensor id", lambda d: _corrupt(d / "mag.csv", 4, "0.000000000,9,1,1,2"), "mag.csv", "line 4: sensor 9"),
]


@pytest.mark.parametrize("case,spoil,fname,message", BAD, ids=[b[0] for b in BAD])
def test_bad_magnetometer_input_gives_one_line_and_exit_2(tmp_path, capsys, case, spoil, fname, message):
    folder = _write_mag_folder(tmp_path)
    spoil(folder)
    with pytest.raises(DatasetError) as exc:
        read_dataset(folder)
    assert message in str(exc.value) and fname in str(exc.value), str(exc.value)
    out = tmp_path / "out"
    assert main(["run", "--data", str(folder), "--method", "ekf:std", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fname in err and "Traceback" not in err, err
    assert not (out / "run.json").exists()


def test_mag_csv_without_an_array_in_the_calibration(tmp_path):
    import yaml
    folder = _write_mag_folder(tmp_path)
    cal = yaml.safe_load((folder / "calibration.yaml").read_text())
    del cal["magnetometer"]
    (folder / "calibration.yaml").write_text(yaml.safe_dump(cal))
    with pytest.raises(DatasetError, match="mag.csv: magnetometer samples but no array geometry"):
        read_dataset(folder)


def test_bad_scene_file_and_simulator_options(tmp_path, capsys):
    bad = tmp_path / "scene.yaml"
    bad.write_text("earth_uT: [0, 20]\n")
    assert main(["simulate", "--duration", "1", "--mag-scene", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "earth_uT must hold 3 numbers" in capsys.readouterr().err
    assert main(["simulate", "--duration", "1", "--mag-scene", str(tmp_path / "none.yaml"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "magnetic scene file not found" in capsys.readouterr().err
    assert main(["simulate", "--duration", "1", "--mag-scene", "earth", "--mag-rate", "300",
                 "--out", str(tmp_path / "o")]) == 2
    assert "mag_rate_hz must be a whole number" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
