"""Smoke tests of scripts/ on tiny inputs, and of the demo command."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

import test_study_plugin  # noqa: F401  (registers the studytest family)
from vins_graph.cli import main as cli_main
from vins_graph.study.published import read_published

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
SCRIPTS = REPO / "scripts"
PLUGIN = "test_study_plugin"


def run_script(name, *args, timeout=300):
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(TESTS), str(REPO), env.get("PYTHONPATH", "")] if p)
    return subprocess.run([sys.executable, str(SCRIPTS / name), *map(str, args)], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def tiny_trajectory(path, duration=8.0, rate=20.0):
    """A smooth hand-held-like path in TUM format: a slow arc with some height and yaw motion."""
    t = np.arange(0, duration + 1e-9, 1 / rate)
    p = np.column_stack([3 * np.cos(0.25 * t), 3 * np.sin(0.25 * t), 1.2 + 0.1 * np.sin(0.8 * t)])
    yaw = 0.25 * t + np.pi
    q = Rotation.from_euler("zyx", np.column_stack([yaw, 0.05 * np.sin(t), 0.05 * np.cos(0.7 * t)])).as_quat()
    np.savetxt(path, np.column_stack([t + 1000.0, p, q]), fmt="%.9f",
               header="timestamp tx ty tz qx qy qz qw")
    return path


def test_published_numbers_come_from_the_data_file():
    rows = {(r["table"], r["pixel_noise_px"], r["method"]): r
            for r in read_published(REPO / "data" / "dri_vins_published.csv")}
    assert len(rows) == 21
    assert (rows["II", 1, "fej"]["ate_ori_deg"], rows["II", 1, "fej"]["ate_pos_m"]) == (0.389, 0.163)
    assert (rows["II", 1, "std"]["ate_ori_deg"], rows["II", 1, "std"]["ate_pos_m"]) == (0.759, 0.189)
    assert (rows["II", 3, "dri_sw"]["ate_ori_deg"], rows["II", 3, "dri_sw"]["ate_pos_m"]) == (0.860, 0.392)
    assert (rows["III", 1, "fej"]["nees_ori"], rows["III", 1, "fej"]["nees_pos"]) == (2.774, 2.587)
    assert (rows["III", 1, "dri_naive"]["nees_ori"], rows["III", 1, "dri_naive"]["nees_pos"]) == (37.046, 3.596)
    assert rows["II", 1, "std"]["ours"] == "ekf:std" and rows["III", 1, "fej"]["trajectory"] == "sim_rpng"


def test_reproduce_dri_tables_on_a_tiny_trajectory(tmp_path):
    traj = tiny_trajectory(tmp_path / "tiny.txt")
    out = tmp_path / "dri"
    proc = run_script("reproduce_dri_tables.py", "--trajectory", traj, "--out", out, "--runs", 2,
                      "--duration", 3, "--pixel-noise", 1, "--max-features", 30, "--quiet", "--jobs", 0,
                      "--methods", "studytest:consistent,ekf:nosuch", "--import", PLUGIN)
    assert proc.returncode == 0, proc.stderr
    text = (out / "report.md").read_text()
    assert text == proc.stdout
    assert "gyro_random_walk=0.00019393" in text and "clones=11" in text and "slam_features=40" in text
    assert "What differs from the paper" in text and "g = 9.8" in text and "online" in text
    assert "(a) every 1 px ATE within +-35% of the paper's" in text and "(d) at 3 px dri_sw" in text
    assert "not registered, left out: ekf:nosuch" in text
    assert "| studytest:consistent |" in text and "| 2/2 |" in text
    # the published ATE sits in the table even where ours was not run
    assert "| fej (Table II) | udel_gore | ekf:fej | ate_ori_deg | not run | 0.389 |" in text
    assert (out / "px1" / "summary.csv").is_file() and (out / "px1" / "run_001" / "studytest-consistent").is_dir()
    missing = run_script("reproduce_dri_tables.py", "--trajectory", tmp_path / "nothing.txt", "--out", out)
    assert missing.returncode == 2 and "--trajectory FILE" in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1, missing.stderr


def test_reproduce_ocvins_fig_writes_the_figure(tmp_path):
    import matplotlib.image
    out = tmp_path / "oc"
    proc = run_script("reproduce_ocvins_fig.py", "--out", out, "--runs", 2, "--duration", 2, "--quiet",
                      "--jobs", 0, "--methods", "studytest:consistent,studytest:overconfident", "--import", PLUGIN)
    assert proc.returncode == 0, proc.stderr
    assert "FoV 45 deg" in proc.stdout and "50 features" in proc.stdout
    assert "| studytest:overconfident |" in proc.stdout and "| 2/2 |" in proc.stdout
    image = matplotlib.image.imread(out / "fig_3_3.png")
    assert image.shape[0] > 400 and image.std() > 0.01


def test_validate_runs_what_exists_and_lists_what_is_missing(tmp_path):
    scripts = tmp_path / "scripts"
    scripts.mkdir()
    (scripts / "bench_ekf.py").write_text(
        "import argparse, pathlib\n"
        "p = argparse.ArgumentParser(); p.add_argument('--out'); p.add_argument('--jobs')\n"
        "a = p.parse_args(); pathlib.Path(a.out).mkdir(parents=True, exist_ok=True)\n"
        "(pathlib.Path(a.out) / 'report.md').write_text('# bench\\n\\nfast enough: 42 Hz\\n')\n")
    (scripts / "bench_smoother.py").write_text("import sys\nprint('about to fail')\nsys.exit('boom')\n")
    # a script that takes --json only: validate passes no option its --help does not list
    (scripts / "bench_frontend.py").write_text(
        "import argparse, pathlib\n"
        "p = argparse.ArgumentParser(); p.add_argument('--json')\n"
        "a = p.parse_args(); pathlib.Path(a.json).write_text('{}')\n"
        "print('| tracker | 300 Hz |')\n")
    out = tmp_path / "validate_out"
    proc = run_script("validate.py", "--out", out, "--scripts-dir", scripts,
                      "--only", "bench_ekf,euroc_table,bench_smoother,bench_frontend")
    assert proc.returncode == 1, proc.stdout + proc.stderr     # one step failed; the missing one does not count
    text = (out / "report.md").read_text()
    assert "| bench_ekf |" in text and "| ok |" in text and "fast enough: 42 Hz" in text
    assert "missing (scripts/euroc_table.py not found)" in text
    assert "failed (exit 1)" in text and "boom" in text
    assert (out / "bench_ekf.log").is_file()
    assert "| tracker | 300 Hz |" in text and (out / "bench_frontend" / "bench_frontend.json").is_file()
    only_missing = run_script("validate.py", "--out", out, "--scripts-dir", scripts, "--only", "euroc_table")
    assert only_missing.returncode == 0, only_missing.stdout


def test_demo_runs_the_registered_methods_and_names_the_missing_ones(tmp_path, capsys):
    out = tmp_path / "demo_out"
    # --jobs 0: the pairs run in this process, where the test family is registered
    code = cli_main(["demo", "--out", str(out), "--runs", "2", "--duration", "2", "--jobs", "0", "--quiet",
                     "--methods", "studytest:consistent,nosuch:variant"])
    assert code == 0
    text = capsys.readouterr().out
    assert "left out: nosuch:variant" in text
    row = next(line for line in text.splitlines() if line.startswith("| studytest:consistent |"))
    assert "| 2/2 |" in row, row
    for name in ("summary.md", "summary.csv", "rmse.png", "nees.png", "yaw.png", "trajectories.png"):
        assert (out / name).is_file(), name
    # a second demo starts over rather than showing stale results
    assert cli_main(["demo", "--out", str(out), "--runs", "1", "--duration", "2", "--jobs", "0", "--quiet",
                     "--methods", "studytest:consistent"]) == 0
    assert sorted(p.name for p in out.glob("run_*")) == ["run_000"]


def _suite_row(method, ate, nees_ori=3.0, nees_pos=3.0, failures=(), runs=None):
    runs = [ate] * 10 if runs is None else runs
    return dict(method=method, ate_pos_m=ate, nees_ori=nees_ori, nees_pos=nees_pos, nees_band_lo=1.68,
                nees_band_hi=4.70, runs_failed=len(failures), ate_runs_m=runs, failures=list(failures))


def test_realistic_suite_checks_catch_each_bound():
    from helpers_scripts import load_script
    suite = load_script("realistic_suite")
    rows = {m: _suite_row(m, a) for m, a in [("ekf:fej2", 0.30), ("ekf:oc", 0.20), ("ekf:ri", 0.25),
                                             ("ekf:ideal", 0.19), ("ekf:std", 0.40), ("smoother:invariant", 0.21),
                                             ("smoother:oc", 0.21), ("smoother:fejt", 0.22),
                                             ("smoother:std", 0.20), ("gtsam:batch", 0.25)]}
    good = suite.checks({"t": (rows, None)})
    assert good and all(ok for _, _, ok, _ in good), [c for c in good if not c[2]]
    names = {c[1] for c in good}
    assert {"ekf:ideal ATE <= 1.2 x best other EKF", "smoother:invariant ATE <= 1.1 x best EKF",
            "gtsam:batch ATE <= 1.3 x smoother:std", "ekf:ri: every run ATE <= 1.5 m"} <= names

    def failing(**changes):
        bad = {m: dict(r) for m, r in rows.items()}
        for m, fields in changes.items():
            bad[m.replace("_", ":", 1)].update(fields)
        return {name for _, name, ok, _ in suite.checks({"t": (bad, None)}) if not ok}

    assert failing(ekf_ri=dict(ate_runs_m=[0.1] * 9 + [1.6])) == {"ekf:ri: every run ATE <= 1.5 m"}
    assert failing(ekf_oc=dict(nees_pos=5.4)) == {"ekf:oc: position NEES in the band"}
    assert failing(smoother_fejt=dict(nees_ori=1.5)) == {"smoother:fejt: orientation NEES in the band"}
    assert failing(ekf_ideal=dict(ate_pos_m=0.25)) == {"ekf:ideal ATE <= 1.2 x best other EKF"}
    assert failing(smoother_invariant=dict(ate_pos_m=0.23)) == {"smoother:invariant ATE <= 1.1 x best EKF"}
    assert failing(gtsam_batch=dict(ate_pos_m=0.27)) == {"gtsam:batch ATE <= 1.3 x smoother:std"}
    assert failing(ekf_std=dict(failures=["run 3: lost the images"])) == {"ekf:std: no failed run (reported)"}
    reasons = [f"run {i}: stopped" for i in range(10)]
    bad = {m: dict(r) for m, r in rows.items()}
    bad["gtsam:batch"].update(failures=reasons)
    detail = next(d for _, name, ok, d in suite.checks({"t": (bad, None)}) if name == "gtsam:batch: no failed run")
    assert detail == "run 0: stopped; run 1: stopped; 8 more"


def test_realistic_suite_runs_a_tiny_study_and_names_a_missing_trajectory(tmp_path, capsys):
    from helpers_scripts import load_script
    suite = load_script("realistic_suite")
    out = tmp_path / "suite"
    code = suite.main(["--out", str(out), "--runs", "1", "--duration", "4", "--trajectories", "circle",
                       "--methods", "ekf:ri,smoother:invariant", "--jobs", "0", "--quiet", "--no-plots"])
    assert code == 0
    text = (out / "summary.md").read_text()
    assert "| ekf:ri |" in text and "| smoother:invariant |" in text and "## Checks:" in text
    import json
    summary = json.loads((out / "summary.json").read_text())
    row = summary["trajectories"]["circle"]["smoother:invariant"]
    assert row["runs_failed"] == 0 and 0 < row["ate_pos_m"] < 0.1
    assert any(c["check"] == "smoother:invariant ATE <= 1.1 x best EKF" for c in summary["checks"])
    capsys.readouterr()
    code = suite.main(["--out", str(tmp_path / "x"), "--trajectories", "nosuch", "--trajectory-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "nosuch.txt not found" in err and "Traceback" not in err
    assert not (tmp_path / "x" / "summary.md").exists()


def test_reproduce_ocvslam_sim1_writes_the_figure_and_the_map_size(tmp_path):
    import matplotlib.image
    out = tmp_path / "vslam"
    proc = run_script("reproduce_ocvslam_sim1.py", "--out", out, "--runs", 2, "--duration", 3, "--quiet",
                      "--jobs", 0, "--methods", "ekf:oc")
    assert proc.returncode == 0, proc.stderr
    assert "points on the cylinder wall" in proc.stdout and "| ekf:oc |" in proc.stdout
    for figure in ("fig_3_2.png", "yaw_100s.png"):
        image = matplotlib.image.imread(out / figure)
        assert image.shape[0] > 300 and image.std() > 0.01


def test_magnav_study_reports_its_checks(tmp_path):
    import json
    out = tmp_path / "magnav"
    proc = run_script("magnav_study.py", "--out", out, "--runs", 2, "--duration", 6, "--trajectories", "circle",
                      "--quiet")
    assert proc.returncode == 0, proc.stderr
    d = json.loads((out / "magnav.json").read_text())
    ri, std = d["table"]["circle"]["mi:ri"], d["table"]["circle"]["mi:std"]
    assert ri["runs_valid"] == 2 and std["runs_valid"] == 2 and 0 < ri["ate_pos_m"] < 1.0
    # the checks are computed, not printed as passed: heading invariance holds for ri, not for std
    assert d["heading"]["circle"]["mi:ri"]["max_position_difference_m"] < 1e-6
    assert d["heading"]["circle"]["mi:std"]["max_position_difference_m"] > 1e-4
    checks = {what: ok for _, what, ok in d["checks"]}
    assert checks["earth: velocity reported unobservable"] and checks["mi:ri heading invariant (1e-6 m)"]
    assert f"{sum(checks.values())} of {len(checks)} checks pass" in proc.stdout


def test_reproduce_caruso_figs_and_table1_check_invariance(tmp_path):
    import json

    import matplotlib.image
    out = tmp_path / "figs"
    proc = run_script("reproduce_caruso_figs.py", "--out", out, "--duration", 8, "--methods", "mvins:std,mvins:ri")
    assert proc.returncode == 0, proc.stderr
    d = json.loads((out / "figs.json").read_text())
    ri, std = d["summary"]["mvins:ri"], d["summary"]["mvins:std"]
    assert max(v["x_difference_to_0.1deg_m"] for v in ri.values()) < 1e-6
    assert max(v["x_difference_to_0.1deg_m"] for v in std.values()) > 1e-3
    assert matplotlib.image.imread(out / "fig_1_2.png").std() > 0.01
    out = tmp_path / "table1"
    proc = run_script("reproduce_caruso_table1.py", "--out", out, "--trajectories", "circle", "--duration", 6,
                      "--fig4-runs", 2, "--methods", "mvins:std,mvins:ri")
    assert proc.returncode == 0, proc.stderr
    d = json.loads((out / "table1.json").read_text())
    rows = {(r["method"], r["sigma_deg"]): r for r in d["rows"]}
    assert abs(rows[("mvins:ri", 30.0)]["drift_pct"] - rows[("mvins:ri", 0.1)]["drift_pct"]) < 1e-6
    assert "| paper mi-msckf LCOV | 0.33 / 2.58 |" in proc.stdout
    assert set(d["fig4"]) == {"mvins:std", "mvins:ri"} and d["fig4"]["mvins:ri"]["final_position_spread_m"] > 0
    assert run_script("reproduce_caruso_table1.py", "--out", out, "--trajectories", "nope").returncode == 2
