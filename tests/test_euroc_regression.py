"""Regression: one fast method on the first 10 s of the built-in EuRoC data, through scripts/euroc_table.py.

Measured on 2026-12-14 with ``ekf:fej`` (static initialization at 5.0 s,
evaluated 5-10 s, posyaw, 1.0 px pixel noise): ATE 0.0280 m and 1.23 deg.  The bounds are the
measured values plus 50 %; the run is deterministic, so a change beyond that
means the estimator or the data path changed behaviour.
"""
import json

import pytest
from helpers_scripts import load_script

from vins_graph.estimators import available_methods

METHOD = "ekf:fej"
MEASURED_ATE_M, MEASURED_ATE_DEG = 0.0280, 1.23
MARGIN = 1.5

def _script():
    return load_script("euroc_table")

@pytest.mark.skipif(METHOD not in available_methods(), reason=f"{METHOD} is not registered")
def test_first_10_s_within_measured_bound(tmp_path, capsys):
    out = tmp_path / "table.json"
    assert _script().main(["--methods", METHOD, "--duration", "10", "--json", str(out),
                           "--markdown", str(tmp_path / "table.md")]) == 0
    res = json.loads(out.read_text())
    row = res["rows"][0]
    assert row["status"] == "ok", row
    assert 4.5 <= res["initial_t_rel_s"] <= 5.2
    assert row["ate_m"] <= MARGIN * MEASURED_ATE_M, row["ate_m"]
    assert row["ate_deg"] <= MARGIN * MEASURED_ATE_DEG, row["ate_deg"]
    # the estimates start at the static initialization, not at the first frame
    assert row["t_first"] >= res["initial_t_s"] - 1e-6, (row["t_first"], res["initial_t_s"])
    assert f"`{METHOD}`" in (tmp_path / "table.md").read_text()
    assert METHOD in capsys.readouterr().out


@pytest.mark.skipif(METHOD not in available_methods(), reason=f"{METHOD} is not registered")
def test_run_and_evaluate_commands_on_the_builtin_dataset(tmp_path, capsys):
    from vins_graph.cli import main as cli
    from vins_graph.io import read_trajectory
    from vins_graph.io.eqvio import GT_EXCERPT, load_builtin

    out = tmp_path / "run"
    assert cli(["run", "--data", "euroc-v1-01-30s", "--method", METHOD, "--out", str(out)]) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["initial_state"]["source"] == "data"
    est = read_trajectory(out / "estimate.csv")
    t0 = load_builtin().imu.t[0]
    # estimation starts at the end of the static window (5.0 s) and runs to the end (30 s)
    assert est.t[0] == pytest.approx(info["initial_state"]["t"], abs=1e-6)
    assert 4.5 <= est.t[0] - t0 <= 5.2 and est.t[-1] - t0 == pytest.approx(30.0, abs=0.06)
    capsys.readouterr()
    assert cli(["evaluate", "--estimate", str(out / "estimate.csv"), "--groundtruth", str(GT_EXCERPT),
                "--segments", "1,2,4,8", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["counts"]["associated"] == len(est.t)
    # measured 0.050 m over 5-30 s on 2026-12-14; twice that guards against divergence
    assert res["ate_m"] < 0.1, res["ate_m"]


def test_heading_invariance_of_smoother_invariant_on_real_data():
    """Issue 6, must-show 3: yaw sigma 0.1 vs 30 deg gives the same estimate (within 1 mm).

    The first 15 s at the defaults (lag 2 s, a keyframe every 0.1 s): this window covers the start of
    motion, where a two-view track with almost no parallax once made the estimate jump
    by 2.2 mm (the default rank tolerance now treats such tracks as degenerate).
    Measured: 0.004 mm over the full 30 s (rank tolerance 2 px, outlier threshold 5 px).
    """
    import numpy as np

    from vins_graph.io.eqvio import load_builtin
    from vins_graph.static_init import static_initialization

    script = _script()
    ds = load_builtin(duration=15.0)
    initial = static_initialization(ds, yaw_sigma_deg=1.0)
    _, a = script.evaluate_run(ds, initial, "smoother:invariant", {}, yaw_sigma_deg=0.1)
    _, b = script.evaluate_run(ds, initial, "smoother:invariant", {}, yaw_sigma_deg=30.0)
    assert a is not None and b is not None and len(a.t) == len(b.t) > 90
    assert np.max(np.linalg.norm(a.p_GI - b.p_GI, axis=1)) < 1e-3


def test_heading_check_runs_and_is_within_1_mm(tmp_path, capsys):
    """--heading-check on a short excerpt: smoother:invariant from yaw sigma 0.1 and 30 deg agrees."""
    out = tmp_path / "table.json"
    assert _script().main(["--methods", "ekf:std", "--duration", "8", "--lag", "10", "--heading-check",
                           "--json", str(out)]) == 0
    dp = json.loads(out.read_text())["heading_check_max_dp_m"]
    assert dp is not None and dp < 1e-3, dp
    assert "heading invariance" in capsys.readouterr().out


def test_the_table_leaves_out_the_methods_that_need_a_magnetometer():
    from vins_graph.io.eqvio import load_builtin
    from vins_graph.sim import SimConfig, simulate
    euroc = load_builtin(duration=1.0)
    here = available_methods(euroc)
    assert "ekf:fej" in here and "smoother:invariant" in here and "offline:batch" in here
    assert not [m for m in here if m.split(":")[0] in ("mi", "mvins")]
    with_mag = simulate(SimConfig(trajectory="circle", duration=1.0, seed=3, mag_scene="earth"))
    assert set(available_methods(with_mag)) == set(available_methods())
