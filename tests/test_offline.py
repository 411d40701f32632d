"""offline:batch: every keyframe and every factor at once, GTSAM's LM, gtsam.Marginals."""
import numpy as np
import pytest

from vins_graph.errors import ConfigError
from vins_graph.estimators import RunConfig, resolve_initial, run_method
from vins_graph.eval import evaluate
from vins_graph.io import Estimate
from vins_graph.sim import SimConfig, simulate


@pytest.fixture(scope="module")
def circle():
    ds = simulate(SimConfig(trajectory="circle", duration=8.0, seed=5))
    init = resolve_initial(ds, RunConfig(init="draw"))
    return ds, init, run_method("offline:batch", ds, RunConfig(initial=init))


def test_batch_optimizes_the_whole_graph_and_writes_covariances(circle):
    """The batch's cost falls from its fixed-lag start to its optimum (no further decrease), within
    centimetres of the truth; on a single 8 s run its ATE need not beat the smoothed start's
    (0.070 against 0.054 m here, 0.38 against 0.54 deg), the comparisons over runs are in make validate."""
    ds, init, r = circle
    truth = Estimate.from_groundtruth(ds.groundtruth)
    batch = evaluate(r.estimate, truth, align="posyaw")
    assert batch.ate_m < 0.2 and batch.ate_deg < 1.0, batch
    assert len(r.estimate.t) == len(ds.frame_times)
    assert np.all(np.isfinite(r.estimate.cov))
    assert np.all(np.linalg.eigvalsh(r.estimate.cov) > 0)
    assert np.isfinite(batch.nees_ori) and np.isfinite(batch.nees_pos)
    c = r.info["counters"]
    assert c["final_error"] < 0.01 * c["initial_error"] and 1 <= c["iterations"] < 100
    # at the optimum: more Levenberg-Marquardt does not lower the cost
    from vins_graph.smoother import offline
    from vins_graph.smoother.problem import Options
    start = run_method("smoother:invariant", ds, RunConfig(initial=init))
    graph, values, _, _ = offline.build_graph(ds, init, Options(), start, "explicit")
    result, info = offline.optimize(graph, values, 100, 1e-6)
    _, again = offline.optimize(graph, result, 100, 1e-9)
    assert again["final_error"] > info["final_error"] * (1 - 1e-5)
    # and the cost there is what the noise explains: about half a chi-square per residual row
    rows = sum(graph.at(i).dim() for i in range(graph.size()))
    assert info["final_error"] < 0.75 * rows, (info["final_error"], rows)


def test_smart_factor_variant_runs(circle):
    ds, init, _ = circle
    r = run_method("offline:batch", ds, RunConfig(initial=init, options={"offline_landmarks": "smart"}))
    assert np.all(np.isfinite(r.estimate.p_GI))


@pytest.mark.parametrize("options, message", [({"offline_landmarks": "both"}, "offline_landmarks"),
                                              ({"init_method": "ekf:ri"}, "init_method"),
                                              ({"offline_iterations": "many"}, "bad offline option")])
def test_bad_options(circle, options, message):
    ds, init, _ = circle
    with pytest.raises(ConfigError, match=message):
        run_method("offline:batch", ds, RunConfig(initial=init, options=options))


def test_sparse_marginals_equal_gtsams_and_serve_where_gtsam_refuses(circle, monkeypatch):
    """gtsam 4.3's Cholesky refuses some whole graphs (2 of 10 30 s circle runs, seeds 6001 and 6007);
    the sparse LU of the scaled information gives the same blocks (measured 4.7e-7 relative here)."""
    from gtsam.symbol_shorthand import X
    from vins_graph.smoother import offline
    from vins_graph.smoother.problem import Options
    ds, init, r = circle
    assert r.info["counters"]["marginals_sparse_fallback"] == 0
    start = run_method("smoother:invariant", ds, RunConfig(initial=init))
    graph, values, times, _ = offline.build_graph(ds, init, Options(), start, "explicit")
    result, _ = offline.optimize(graph, values, 100, 1e-6)
    keys = [X(k) for k in range(len(times))]
    a = offline.gtsam_pose_covariances(graph, result, keys)
    b = offline.sparse_pose_covariances(graph, result, keys)
    assert max(np.abs(a[k] - b[k]).max() / np.abs(a[k]).max() for k in keys) < 1e-5

    def refuse(*args):
        raise RuntimeError("Indeterminant linear system detected")
    monkeypatch.setattr(offline, "gtsam_pose_covariances", refuse)
    again = run_method("offline:batch", ds, RunConfig(initial=init))
    assert again.info["counters"]["marginals_sparse_fallback"] == 1
    np.testing.assert_allclose(again.estimate.cov, r.estimate.cov, rtol=1e-4, atol=1e-12)
