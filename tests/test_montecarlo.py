"""The Monte-Carlo runner: layout, failures, resume after a kill, local vs dask."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

import test_study_plugin  # noqa: F401  (registers the studytest family)
from vins_graph.errors import ConfigError
from vins_graph.study import StudyConfig, load_results, pair_dir, pair_status, run_study, summarize

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
PLUGIN = "test_study_plugin"
RESULT_FILES = ("estimate.csv", "metrics.json", "run.json")


def make_config(**kw):
    base = dict(trajectory="circle", duration=2.0, runs=3, pixel_noise_px=1.0, max_features=20,
                methods=["studytest:consistent", "studytest:flaky"], seed=7, imports=[PLUGIN])
    base.update(kw)
    return StudyConfig(**base)


def snapshot(out, names=RESULT_FILES):
    """{relative path: (bytes, mtime_ns)} of the result files."""
    return {str(p.relative_to(out)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(Path(out).glob("run_*/*/*")) if p.is_file() and p.name in names}


def env_with_plugin():
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(TESTS), str(REPO), env.get("PYTHONPATH", "")] if p)
    return env


def cli_args(out, methods, runs, extra=()):
    return [sys.executable, "-m", "vins_graph", "montecarlo", "--trajectory", "circle", "--duration", "2",
            "--runs", str(runs), "--seed", "7", "--max-features", "20", "--methods", methods,
            "--import", PLUGIN, "--out", str(out), "--no-plots", *extra]


def test_every_pair_is_written_and_failures_are_recorded_not_averaged(tmp_path):
    config = make_config()
    counts = run_study(config, tmp_path, quiet=True)
    # seeds 7, 8, 9: the flaky variant fails on 7 and 9
    assert counts == {"done": 6, "skipped": 0, "failed": 2}, counts
    for run in range(3):
        assert (tmp_path / f"run_{run:03d}" / "groundtruth.csv").is_file()
        d = pair_dir(tmp_path, run, "studytest:consistent")
        assert d.name == "studytest-consistent"
        assert sorted(p.name for p in d.iterdir()) == sorted(RESULT_FILES)
        info = json.loads((d / "run.json").read_text())
        assert info["seed"] == 7 + run and info["status"] == "ok" and info["wall_time_s"] >= 0
    bad = json.loads((pair_dir(tmp_path, 2, "studytest:flaky") / "run.json").read_text())
    assert bad["status"] == "failed" and "odd seed 9" in bad["reason"], bad
    assert pair_status(tmp_path, 1, "studytest:flaky") == "ok"
    rows = {r["method"]: r for r in summarize(load_results(tmp_path))}
    assert rows["studytest:flaky"]["runs_valid"] == 1 and rows["studytest:flaky"]["runs_failed"] == 2
    assert rows["studytest:consistent"]["runs_valid"] == 3 and rows["studytest:consistent"]["runs_failed"] == 0
    # the flaky method's one valid run is seed 8, and it equals nothing but itself: its ATE is that run's
    one = json.loads((pair_dir(tmp_path, 1, "studytest:flaky") / "metrics.json").read_text())
    assert rows["studytest:flaky"]["ate_pos_m"] == pytest.approx(one["ate_m"], rel=1e-12)


def test_all_methods_of_a_run_start_from_one_initial_state(tmp_path):
    run_study(make_config(runs=1, methods=["studytest:consistent", "studytest:overconfident"]), tmp_path,
              quiet=True)
    a, b = (json.loads((pair_dir(tmp_path, 0, m) / "run.json").read_text())["initial_state"]
            for m in ("studytest:consistent", "studytest:overconfident"))
    assert a == b and a["source"] == "draw"


def test_resume_skips_finished_pairs_and_redoes_missing_or_broken_ones(tmp_path):
    config = make_config(methods=["studytest:consistent"])
    run_study(config, tmp_path, quiet=True)
    before = snapshot(tmp_path)
    (pair_dir(tmp_path, 0, "studytest:consistent") / "metrics.json").unlink()
    (pair_dir(tmp_path, 1, "studytest:consistent") / "run.json").write_text("{ truncated")
    counts = run_study(config, tmp_path, quiet=True)
    assert counts == {"done": 2, "skipped": 1, "failed": 0}, counts
    after = snapshot(tmp_path)
    assert after.keys() == before.keys()
    for name, (data, mtime) in after.items():
        assert data == before[name][0] or name.endswith("run.json"), name   # redone pairs: same results
        if name.startswith("run_002"):
            assert mtime == before[name][1], f"{name} was rewritten although it was finished"
    # more runs extend the study; the finished ones stay untouched
    counts = run_study(make_config(methods=["studytest:consistent"], runs=4), tmp_path, quiet=True)
    assert counts == {"done": 1, "skipped": 3, "failed": 0}


def test_a_folder_holds_one_study(tmp_path):
    run_study(make_config(runs=1, methods=["studytest:consistent"]), tmp_path, quiet=True)
    with pytest.raises(ConfigError, match="pixel_noise_px"):
        run_study(make_config(runs=1, methods=["studytest:consistent"], pixel_noise_px=3.0), tmp_path,
                  quiet=True)


def test_unknown_method_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(ConfigError, match="unknown method"):
        run_study(make_config(methods=["studytest:consistent", "nosuch:thing"]), tmp_path / "s", quiet=True)
    assert not (tmp_path / "s").exists()
    proc = subprocess.run(cli_args(tmp_path / "c", "nosuch:thing", 1), env=env_with_plugin(), cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "unknown method" in proc.stderr and "Traceback" not in proc.stderr, \
        proc.stderr


def _alive(process):
    try:
        return process.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def test_a_killed_study_loses_no_finished_run(tmp_path):
    """SIGKILL the CLI once some pairs are written; the rerun keeps them and completes the rest."""
    out = tmp_path / "study"
    runs = 6
    proc = subprocess.Popen(cli_args(out, "studytest:slow", runs, ["--quiet"]), env=env_with_plugin(),
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if sum(pair_status(out, r, "studytest:slow") is not None for r in range(runs)) >= 2:
                break
            time.sleep(0.05)
        assert proc.poll() is None, f"the study ended before it could be killed: {proc.stderr.read()}"
        workers = psutil.Process(proc.pid).children(recursive=True)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.stderr.close()
    # the worker processes notice that their client is gone and exit
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert workers and not any(_alive(w) for w in workers), [w.pid for w in workers if _alive(w)]
    finished = [r for r in range(runs) if pair_status(out, r, "studytest:slow") is not None]
    assert 2 <= len(finished) < runs, finished
    kept = snapshot(out)
    assert all(name.split("/")[0] in {f"run_{r:03d}" for r in finished} for name in kept), \
        "a pair in flight left files that look finished"
    done = subprocess.run(cli_args(out, "studytest:slow", runs, ["--quiet"]), env=env_with_plugin(), cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"{runs - len(finished)} pairs run (0 failed), {len(finished)} already finished" in done.stdout
    assert all(pair_status(out, r, "studytest:slow") == "ok" for r in range(runs))
    after = snapshot(out)
    for name, value in kept.items():
        assert after[name] == value, f"{name} changed although it was finished before the kill"
    assert not list(out.glob("run_*/.*")), "temporary files left behind"


@pytest.mark.slow
def test_dask_and_local_processes_give_byte_identical_results(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    config = make_config(runs=2, methods=["studytest:consistent", "studytest:flaky"])
    run_study(config, tmp_path / "local", jobs=2, quiet=True)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        run_study(config, tmp_path / "dask", scheduler=cluster.scheduler_address, quiet=True)
    local = snapshot(tmp_path / "local", ("estimate.csv", "metrics.json"))
    dask = snapshot(tmp_path / "dask", ("estimate.csv", "metrics.json"))
    assert local, "no results"
    assert local.keys() == dask.keys() and len(local) == 3 * 2 + 1   # the failed pair has no estimate
    for name in local:
        assert local[name][0] == dask[name][0], f"{name} differs between local processes and dask"
    serial = tmp_path / "serial"
    run_study(config, serial, jobs=0, quiet=True)
    assert {k: v[0] for k, v in snapshot(serial, ("estimate.csv", "metrics.json")).items()} == \
        {k: v[0] for k, v in local.items()}


def test_progress_shows_runs_eta_and_mean_nees_with_or_without_tqdm(tmp_path, monkeypatch):
    import io
    config = make_config(methods=["studytest:consistent", "studytest:overconfident"])
    bar = io.StringIO()
    run_study(config, tmp_path / "bar", stream=bar)
    text = bar.getvalue()
    assert "3/3" in text and "NEES studytest:consistent" in text and "studytest:overconfident" in text
    monkeypatch.setitem(sys.modules, "tqdm", None)       # as if tqdm were not installed
    plain = io.StringIO()
    run_study(config, tmp_path / "plain", stream=plain)
    lines = plain.getvalue().splitlines()
    assert lines[0].startswith("montecarlo: 6 (run, method) pairs to run")
    assert [line.split(",")[0] for line in lines[1:]] == [f"montecarlo: run {i}/3 done" for i in (1, 2, 3)]
    assert all("ETA" in line and "NEES studytest:consistent " in line for line in lines[1:])
    quiet = io.StringIO()
    run_study(config, tmp_path / "quiet", stream=quiet, quiet=True)
    assert quiet.getvalue() == ""


def test_a_pair_that_kills_its_worker_is_recorded_and_the_study_goes_on(tmp_path):
    config = make_config(runs=4, methods=["studytest:consistent", "studytest:crash"])
    counts = run_study(config, tmp_path, jobs=2, quiet=True)
    # seeds 7..10: the crash variant kills its worker on 8 and 10
    assert counts == {"done": 8, "skipped": 0, "failed": 2}, counts
    for run in range(4):
        assert pair_status(tmp_path, run, "studytest:consistent") == "ok"
        status = pair_status(tmp_path, run, "studytest:crash")
        assert status == ("failed" if run % 2 else "ok"), (run, status)
    reason = json.loads((pair_dir(tmp_path, 1, "studytest:crash") / "run.json").read_text())["reason"]
    assert "worker process died" in reason, reason
    rows = {r["method"]: r for r in summarize(load_results(tmp_path))}
    assert rows["studytest:crash"]["runs_valid"] == 2 and rows["studytest:consistent"]["runs_valid"] == 4


def _finished(run, method):
    from concurrent.futures import Future
    fut = Future()
    fut.set_result({"run": run, "method": method})
    return fut


class _FakePool:
    """Stands in for a ProcessPoolExecutor: the test's ``submit`` decides each future; nothing to shut down."""
    def __init__(self, max_workers, **kwargs):
        self.jobs, self.n = max_workers, 0

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def _every_pair_once_with(monkeypatch, pool_class):
    """Run six pairs through the runner's worker pools, replaced by ``pool_class`` (instant, in this
    process), and check that each gets exactly one record and none is recorded as crashed."""
    import concurrent.futures
    from vins_graph.study import runner
    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", pool_class)
    monkeypatch.setattr(runner, "crashed_record", lambda spec, run, method: {"run": run, "method": method,
                                                                             "crashed": True})
    tasks = [(run, m) for run in range(3) for m in ("a", "b")]
    records = list(runner._execute_processes({}, tasks, jobs=2))
    assert sorted((r["run"], r["method"]) for r in records) == sorted(tasks)
    assert not any(r.get("crashed") for r in records)
    return tasks


def test_a_pool_that_breaks_between_two_submissions_loses_no_pair(monkeypatch):
    """A worker can die after one pair's result came back and before the next submission: then
    ``submit`` itself raises BrokenProcessPool.  Every pair still gets exactly one record, finished
    pairs are not rerun, and the pairs not yet started go to the next pool."""
    from concurrent.futures.process import BrokenProcessPool
    submitted = []

    class BreaksAfterTwo(_FakePool):
        """Runs (instantly) the first two pairs it is given, then reports itself broken."""
        def submit(self, fn, spec, run, method):
            if self.n == 2:
                raise BrokenProcessPool("a child process terminated abruptly")
            self.n += 1
            submitted.append((run, method))
            return _finished(run, method)

    tasks = _every_pair_once_with(monkeypatch, BreaksAfterTwo)
    assert sorted(submitted) == sorted(tasks)          # each pair ran once


def test_pairs_in_flight_when_the_pool_breaks_are_rerun_alone(monkeypatch):
    """The first pool returns one pair, reports a second's worker dead and never finishes a third:
    the first keeps its record, the other two are rerun one at a time, and no pair is lost or
    recorded twice."""
    from concurrent.futures import Future
    from concurrent.futures.process import BrokenProcessPool
    pools, ran = [], []

    class FirstPoolBreaks(_FakePool):
        def __init__(self, max_workers, **kwargs):
            super().__init__(max_workers)
            self.first = not pools
            pools.append(self)

        def submit(self, fn, spec, run, method):
            self.n += 1
            if self.first and self.n in (2, 3):
                fut = Future()            # 2: its worker died; 3: in flight when the pool broke, never done
                if self.n == 2:
                    fut.set_exception(BrokenProcessPool("a child process terminated abruptly"))
                return fut
            ran.append((run, method))
            return _finished(run, method)

    tasks = _every_pair_once_with(monkeypatch, FirstPoolBreaks)
    assert sorted(ran) == sorted(tasks)                   # each pair finished once
    assert [p.jobs for p in pools[1:3]] == [1, 1]         # the two in flight, alone


@pytest.mark.parametrize("args, message", [
    (["--runs", "0"], "--runs must be at least 1"),
    (["--sim", "no_such_option=1"], "unknown simulator option(s) no_such_option"),
    (["--trajectory", "missing/path.txt"], "no such file"),
    (["--methods", "consistent"], "family:variant"),
    (["--sim", "generated_depth=a,b"], "bad simulator option value"),
    (["--sim", "generated_depth=5,1"], "generated_depth must be two depths"),
    (["--sim", "static_start_s=-1"], "static_start_s must be >= 0"),
])
def test_bad_montecarlo_arguments_are_one_line_and_exit_2(tmp_path, capsys, args, message):
    from vins_graph.cli import main
    base = ["montecarlo", "--methods", "studytest:consistent", "--out", str(tmp_path / "s"), "--duration", "1",
            "--import", PLUGIN, "--quiet"]
    assert main(base + args) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "s" / "run_000").exists()


def test_a_scheduler_without_dask_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)   # as if dask were not installed
    with pytest.raises(ConfigError, match=r"pip install 'vins-graph\[study\]'"):
        run_study(make_config(runs=1, methods=["studytest:consistent"]), tmp_path, scheduler="tcp://nowhere:8786",
                  quiet=True)
    assert pair_status(tmp_path, 0, "studytest:consistent") is None
