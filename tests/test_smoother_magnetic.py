"""The smoother with the magnetometer (``--set magnetometer=true``): M(k) per keyframe, magnetic factors."""
import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from helpers_smoother import all_factors, batch_gap
from vins_graph.cli import main
from vins_graph.estimators import RunConfig, resolve_initial, run_method
from vins_graph.eval.evaluate import evaluate
from vins_graph.sim import SimConfig, simulate
from vins_graph.smoother.window import FixedLagSmoother

MAG = {"magnetometer": True}


@pytest.fixture(scope="module")
def short():
    return simulate(SimConfig(duration=1.5, seed=1, mag_scene="dipoles"))


@pytest.fixture(scope="module")
def medium():
    return simulate(SimConfig(duration=2.5, seed=1, mag_scene="dipoles"))


def _initial(ds, yaw=1.0):
    return resolve_initial(ds, RunConfig(init="draw", init_yaw_sigma_deg=yaw))


@pytest.mark.parametrize("mode,samples", [("std", "all"), ("invariant", "all"), ("invariant", "keyframes")])
def test_marginalization_stays_exact(short, mode, samples):
    """At ground-truth linearization the window's solution and covariance equal a batch solve over every
    factor ever added (the magnetic ones included) with the initial prior."""
    sm = FixedLagSmoother(short, _initial(short), mode,
                          {**MAG, "mag_samples": samples, "ground_truth_linearization": True, "lag": 3,
                           "keep_factors": True}).run()
    assert sum(1 for e in sm.history if e[0] == "marginalize") >= 10
    factors = all_factors(sm)
    magnetic = [f for f in factors if isinstance(f, gtsam.CustomFactor)]
    n = len(sm.schedule)
    # every sample: the first keyframe's field factor, then an interval factor each; the keyframe rule:
    # a field factor each and a gradient factor between
    assert len(magnetic) == (n if samples == "all" else 2 * n - 1)
    rel, rel_cov = batch_gap(sm, factors)
    assert rel < 1e-6 and rel_cov < 1e-6, (rel, rel_cov)
    # and the comparison would see a magnetic factor counted twice
    rel2, rel_cov2 = batch_gap(sm, factors + magnetic[-2:])
    assert rel2 > 1e-3 or rel_cov2 > 1e-3, (rel2, rel_cov2)


@pytest.mark.parametrize("mode", ["fej", "invariant", "oc"])
def test_nullspace_energy_with_magnetic_factors(medium, mode):
    sm = FixedLagSmoother(medium, _initial(medium), mode, {**MAG, "nullspace_free_prior": True}).run()
    assert any(k for k in sm.window_keys() if gtsam.Symbol(k).chr() == ord("m"))
    e = sm.nullspace_energy()
    assert np.all(np.abs(e) <= 1e-12), e
    std = FixedLagSmoother(medium, _initial(medium), "std", {**MAG, "nullspace_free_prior": True}).run()
    assert abs(std.nullspace_energy()[3]) >= 100 * np.abs(e).max()


def test_heading_invariance_and_world_transform(medium):
    a0, b0 = _initial(medium, 0.1), _initial(medium, 30.0)
    a = run_method("smoother:invariant", medium, RunConfig(initial=a0, options=MAG)).estimate
    b = run_method("smoother:invariant", medium, RunConfig(initial=b0, options=MAG)).estimate
    assert np.linalg.norm(a.p_GI - b.p_GI, axis=1).max() < 1e-5         # measured 1.3e-7 m
    R_w, t_w = Rotation.from_rotvec([0, 0, 0.8]).as_matrix(), np.array([2.0, -4.0, 1.0])
    c = run_method("smoother:invariant", medium.transformed_world(R_w, t_w),
                   RunConfig(initial=a0.transformed(R_w, t_w), options=MAG)).estimate
    assert np.abs(c.p_GI - (a.p_GI @ R_w.T + t_w)).max() < 1e-9


def test_the_magnetometer_makes_the_smoother_more_accurate():
    ds = simulate(SimConfig(duration=20.0, seed=8, mag_scene="dipoles"))
    plain = evaluate(run_method("smoother:invariant", ds, RunConfig()).estimate, ds.groundtruth)
    mag = evaluate(run_method("smoother:invariant", ds, RunConfig(options=MAG)).estimate, ds.groundtruth)
    assert mag.ate_m < 0.5 * plain.ate_m, (mag.ate_m, plain.ate_m)
    assert 0.2 < mag.nees_ori < 8 and 0.2 < mag.nees_pos < 8


@pytest.fixture(scope="module")
def twelve_seconds():
    return simulate(SimConfig(duration=12.0, seed=8, mag_scene="dipoles"))


def test_offline_batch_takes_the_magnetometer(twelve_seconds):
    """Every interval's array samples in the whole graph: more than twice as accurate as without."""
    ds = twelve_seconds
    plain = evaluate(run_method("offline:batch", ds, RunConfig()).estimate, ds.groundtruth)
    r = run_method("offline:batch", ds, RunConfig(options=MAG))
    mag = evaluate(r.estimate, ds.groundtruth)
    assert mag.ate_m < 0.5 * plain.ate_m, (mag.ate_m, plain.ate_m)
    assert 0.2 < mag.nees_ori < 8 and 0.2 < mag.nees_pos < 8
    c = r.info["counters"]
    assert c["mag_skipped_saturated"] == 0 and c["mag_skipped_ill_conditioned"] == 0
    # the first keyframe's field factor and one interval factor per interval (every array sample)
    from vins_graph.smoother import offline
    from vins_graph.smoother.problem import Options
    init = resolve_initial(ds, RunConfig())
    start = run_method("smoother:invariant", ds, RunConfig(initial=init, options=MAG))
    graph, values, times, fit = offline.build_graph(ds, init, Options.from_dict(MAG), start, "explicit")
    fields = [k for k in values.keys() if gtsam.Symbol(k).chr() == ord("m")]
    assert fit is not None and len(fields) == len(times)
    custom = sum(isinstance(graph.at(i), gtsam.CustomFactor) for i in range(graph.size()))
    assert custom == len(times) + len(start.info.get("static_keyframes", [])), custom


def test_gtsam_batch_takes_the_magnetometer(twelve_seconds):
    """gtsam's own smoother marginalizes M(k) with its keyframe.  Its fixed damping leaves it short of
    the optimum (the module notes), so only a bound: measured 0.032 m (0.045 without; seed 4: 0.023
    against 0.31)."""
    ds = twelve_seconds
    r = run_method("gtsam:batch", ds, RunConfig(options=MAG))
    mag = evaluate(r.estimate, ds.groundtruth)
    assert mag.ate_m < 0.15 and mag.ate_deg < 1.0, mag
    assert np.all(np.isfinite(r.estimate.cov))
    c = r.info["counters"]
    assert c["gtsam_exceptions"] == 0 and c["mag_skipped_saturated"] == 0


def test_bad_input(tmp_path, capsys):
    from vins_graph.io import write_dataset
    write_dataset(simulate(SimConfig(duration=1.0, seed=1)), tmp_path / "ds")
    for method, message in (("smoother:invariant", "needs magnetometer data"),
                            ("gtsam:batch", "needs magnetometer data"),
                            ("offline:batch", "needs magnetometer data")):
        out = tmp_path / "out"
        assert main(["run", "--data", str(tmp_path / "ds"), "--method", method, "--set", "magnetometer=true",
                     "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, err
        assert not (out / "run.json").exists()
    out = tmp_path / "out"
    assert main(["run", "--data", str(tmp_path / "ds"), "--method", "smoother:invariant", "--set", "magnetometer=true",
                 "--set", "mag_samples=some", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "mag_samples must be all or keyframes" in err, err
    assert not (out / "run.json").exists()
