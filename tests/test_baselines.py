"""GTSAM baselines: the leaving keyframe's observations are dropped, never counted twice; runs stay sane."""
import numpy as np
import pytest

from vins_graph.estimators import RunConfig, resolve_initial, run_method
from vins_graph.eval.evaluate import evaluate
from vins_graph.io import Estimate
from vins_graph.sim import SimConfig, simulate
from vins_graph.smoother.problem import Options, TrackBook, keyframe_schedule


@pytest.fixture(scope="module")
def ten_seconds():
    return simulate(SimConfig(trajectory="circle", duration=10.0, seed=1))


def _views(book):
    return {(tr.feature_id, k) for tr in book.tracks.values() for k in tr.keyframes}


def test_drop_keyframe_removes_exactly_the_leaving_observations():
    ds = simulate(SimConfig(trajectory="circle", duration=1.5, seed=1))
    book = TrackBook(ds.calibration, Options())
    schedule = keyframe_schedule(ds, ds.frame_times[0])
    lag, dropped = 4, set()
    for k, (_, ids, uv) in enumerate(schedule):
        before = _views(book)
        leaving = k - lag if k >= lag else None
        changed = book.drop_keyframe(leaving) if leaving is not None else []
        after_drop = _views(book)
        # the only views that go are those at the leaving keyframe, and they never come back
        assert before - after_drop == {v for v in before if v[1] == leaving}
        dropped |= before - after_drop
        for tr, _ in changed:
            if tr.factor is not None:
                assert len(tr.factor.keys()) == len(tr.keyframes) >= 2
                assert min(tr.keyframes) > leaving
        book.add_frame(k, ids, uv)
        book.end_tracks(k)
    assert dropped and not (dropped & _views(book))
    assert book.dropped_observations == len(dropped)
    # every smart factor alive holds each of its views once
    for tr in book.tracks.values():
        assert len(set(tr.keyframes)) == len(tr.keyframes)


def test_batch_baseline_10s_does_not_diverge(ten_seconds):
    """Measured (seed 1): ATE 0.47 deg / 0.25 m, NEES 1.2 / 1.75 (smoother:std 1.53 deg / 0.21 m).

    Bounds are about twice the measured ATE and three times the NEES; a diverging run
    (before the fix: > 100 deg, NEES in the thousands) is far outside them.
    """
    ds = ten_seconds
    init = resolve_initial(ds, RunConfig(init="draw"))
    r = run_method("gtsam:batch", ds, RunConfig(initial=init))
    assert len(r.estimate.t) == len(ds.frame_times)
    res = evaluate(r.estimate, Estimate.from_groundtruth(ds.groundtruth), align="posyaw")
    assert res.ate_deg < 1.0 and res.ate_m < 0.5
    assert res.nees_ori < 5.0 and res.nees_pos < 5.0
    assert np.all(np.isfinite(r.estimate.cov))
    assert r.info["counters"]["gtsam_exceptions"] == 0


@pytest.mark.xfail(strict=True, reason="gtsam 4.3's Cholesky pivot test (R_ii^2 >= 2^-24 A_ii) rejects the "
                                       "undamped iSAM2 window: positions the IMU pins to ~30 um")
def test_isam2_baseline_10s_does_not_diverge(ten_seconds):
    ds = ten_seconds
    init = resolve_initial(ds, RunConfig(init="draw"))
    r = run_method("gtsam:isam2", ds, RunConfig(initial=init))
    res = evaluate(r.estimate, Estimate.from_groundtruth(ds.groundtruth), align="posyaw")
    assert res.ate_deg < 1.0 and res.ate_m < 0.5
