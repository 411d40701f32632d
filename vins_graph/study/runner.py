"""Run a Monte-Carlo study: every (run, method) pair once, resumable, local or on dask.

A task is one (run, method) pair.  The worker simulates the run (cached per
process, so that the methods of one run share a simulation), draws the run's
initial state, runs the method, evaluates it and returns the files' bytes.
Only the client writes into the study folder, each pair's folder atomically
(:func:`vins_graph.io.atomic_dir`), so a killed study loses only the pairs in
flight and dask workers need no shared file system.

A pair is *finished* when its folder holds a readable ``run.json`` with a
status, and, for ``ok`` pairs, ``estimate.csv`` and ``metrics.json``.  A failed
pair (an exception or a divergence) is finished too: it is recorded with its
reason and left out of the averages.
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from .config import StudyConfig, pair_dir, run_dirname, save_study
from .scenario import import_plugins, make_dataset, sim_config

OK, FAILED = "ok", "failed"
GROUNDTRUTH_FILE = "groundtruth.csv"


# ---------------------------------------------------------------- worker side

def run_pair(spec: dict, run: int, method: str) -> dict:
    """Worker: one (run, method) pair -> {"run", "method", "status", "files": {name: bytes}, ...}.

    Exceptions from the estimator or the metrics make a failed pair; exceptions
    from the simulation (bad trajectory, bad option) propagate and stop the study.
    """
    from ..estimators import RunConfig, resolve_initial, run_method
    from ..io import provenance, write_estimate_csv, write_groundtruth
    from .metrics import evaluate_run

    config = StudyConfig.from_dict(spec)
    import_plugins(config.imports)
    seed = config.seed_of(run)
    dataset = make_dataset(config, seed)
    run_config = RunConfig(init=config.init, init_yaw_sigma_deg=config.init_yaw_sigma_deg,
                           options=config.options_for(method), seed=seed)
    run_config.initial = resolve_initial(dataset, run_config)
    head = {"method": method, "run": int(run), "seed": seed}
    files, info, status, reason, metrics = {}, {}, OK, None, {}
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="vins-graph-pair-") as tmp:
        tmp = Path(tmp)
        try:
            cpu = time.process_time()
            result = run_method(method, dataset, run_config)
            info = dict(result.info)
            # CPU seconds do not depend on how busy the machine is; wall seconds do
            info["cpu_time_s"] = time.process_time() - cpu
            estimate = result.estimate
            write_estimate_csv(tmp / "estimate.csv", estimate)
            files["estimate.csv"] = (tmp / "estimate.csv").read_bytes()
            metrics = evaluate_run(estimate, dataset.groundtruth, config)
            reason = divergence_reason(metrics, config)
            if reason:
                status = FAILED
        except Exception as exc:  # noqa: BLE001  (any estimator failure is recorded, never fatal)
            status, reason = FAILED, f"{type(exc).__name__}: {exc}"
            info["traceback"] = traceback.format_exc(limit=8)
        wall = time.perf_counter() - start
        # the truth at the frame times, for the report's trajectory plots
        write_groundtruth(tmp / GROUNDTRUTH_FILE, dataset.groundtruth.at(dataset.frame_times))
        truth = (tmp / GROUNDTRUTH_FILE).read_bytes()
    files["metrics.json"] = _json_bytes({**head, "status": status, "reason": reason, **metrics})
    run_info = provenance(**head, status=status, reason=reason, study_seed=config.seed,
                          initial_state=run_config.initial.to_dict(), options=run_config.options,
                          simulation=dataclasses.asdict(sim_config(config, seed)))
    run_info.update(info)
    run_info.setdefault("wall_time_s", wall)
    run_info["pair_wall_time_s"] = wall
    files["run.json"] = _json_bytes(run_info)
    return {**head, "status": status, "reason": reason, "files": files, "groundtruth": truth,
            "nees_ori": metrics.get("nees_ori"), "nees_pos": metrics.get("nees_pos")}


def divergence_reason(metrics, config):
    """Why a finished run counts as diverged, or None."""
    err = np.asarray(metrics.get("per_time", {}).get("pos_err_m", []), dtype=float)
    if err.size and not np.all(np.isfinite(err)):
        return "diverged: non-finite estimate"
    for key in ("ate_deg", "ate_m", "nees_ori", "nees_pos"):
        value = metrics.get(key)
        if value is not None and not np.isfinite(value):
            return f"diverged: {key} is {value}"
    if err.size and np.max(err) > config.divergence_m:
        return f"diverged: position error {err.max():.3g} m > {config.divergence_m:g} m"
    return None


def _json_bytes(obj):
    from ..io.atomic import _jsonable
    return (json.dumps(obj, indent=2, sort_keys=True, default=_jsonable) + "\n").encode()


# ---------------------------------------------------------------- client side

def pair_status(out, run, method):
    """``ok`` / ``failed`` for a finished pair, ``None`` if missing or broken."""
    d = pair_dir(out, run, method)
    try:
        info = json.loads((d / "run.json").read_text())
        status = info.get("status")
        if status == FAILED:
            return FAILED
        if status == OK and (d / "estimate.csv").is_file():
            metrics = json.loads((d / "metrics.json").read_text())
            return OK if metrics.get("status") == OK else None
    except (OSError, ValueError, AttributeError):
        return None
    return None


def write_pair(out, record):
    """Write one pair's files into its folder, atomically as a whole."""
    from ..io import atomic_dir, atomic_path
    run_dir = Path(out) / run_dirname(record["run"])
    truth = run_dir / GROUNDTRUTH_FILE
    if record.get("groundtruth") and not truth.is_file():
        with atomic_path(truth) as tmp:
            tmp.write_bytes(record["groundtruth"])
    files = dict(record["files"])
    # the worker's own argv means nothing (a fork server, a dask worker): name the study's command
    info = json.loads(files["run.json"])
    info["command"] = " ".join(sys.argv)
    files["run.json"] = _json_bytes(info)
    with atomic_dir(pair_dir(out, record["run"], record["method"])) as tmp:
        for name, data in files.items():
            (tmp / name).write_bytes(data)


def _clean_leftovers(out):
    """Remove temporary files and folders left by a killed study."""
    import shutil
    for p in [*Path(out).glob("run_*/.*.tmp"), *Path(out).glob("run_*/.*.old")]:
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def preflight(config: StudyConfig):
    """Fail early, in the client, on an unknown method or a bad simulator option."""
    from ..estimators import make_estimator
    import_plugins(config.imports)
    for method in config.methods:
        make_estimator(method)
    sim_config(config, config.seed).check()
    traj = config.trajectory
    if any(c in traj for c in "/\\.") and not Path(traj).is_file():
        raise ConfigError(f"--trajectory {traj}: no such file")


def run_study(config: StudyConfig, out, *, jobs=0, scheduler=None, quiet=False, stream=None):
    """Run every missing (run, method) pair of ``config`` into ``out``.

    Args:
        jobs: local worker processes; 0 runs the pairs in this process.
        scheduler: a dask.distributed scheduler address or ``Client``; overrides ``jobs``.
        quiet: no progress output.
    Returns:
        ``{"done": pairs run now, "skipped": pairs already finished, "failed": failed pairs run now}``.
    """
    out = Path(out)
    preflight(config)
    out.mkdir(parents=True, exist_ok=True)
    _clean_leftovers(out)
    save_study(out, config)
    pairs = [(r, m) for r in range(config.runs) for m in config.methods]
    todo = [(r, m) for r, m in pairs if pair_status(out, r, m) is None]
    from .progress import Progress
    progress = Progress(config, out, total_runs=config.runs, todo=todo, quiet=quiet, stream=stream)
    spec = config.to_dict()
    counts = {"done": 0, "skipped": len(pairs) - len(todo), "failed": 0}
    try:
        for record in execute(spec, todo, jobs=jobs, scheduler=scheduler):
            write_pair(out, record)
            counts["done"] += 1
            counts["failed"] += record["status"] == FAILED
            progress.update(record)
    finally:
        progress.close()
    return counts


def execute(spec, tasks, *, jobs=1, scheduler=None):
    """Yield the records of ``tasks`` [(run, method)] as they finish.

    ``jobs >= 1`` runs them in that many worker processes, ``jobs = 0`` in
    this process (no isolation from a crash in native code, handy to debug).
    """
    if not tasks:
        return
    if scheduler is not None:
        yield from _execute_dask(spec, tasks, scheduler)
    elif jobs <= 0:
        for run, method in tasks:
            yield run_pair(spec, run, method)
    else:
        yield from _execute_processes(spec, tasks, jobs)


def _execute_processes(spec, tasks, jobs):
    """Worker processes; a pair whose worker dies is retried alone, then recorded as failed.

    A crash in native code (an abort inside GTSAM, say) kills the worker and
    breaks the whole pool, and the pool does not say which pair did it.  The
    pairs in flight at that moment are rerun one at a time in a fresh
    single-worker pool: the innocent ones finish, the guilty one is recorded
    as failed, and the study goes on.
    """
    pending = list(tasks)
    while pending:
        in_flight, pending = yield from _pool_pass(spec, pending, jobs)
        for task in in_flight:
            lost, _ = yield from _pool_pass(spec, [task], 1)
            if lost:
                yield crashed_record(spec, *task)


def _pool_pass(spec, tasks, jobs):
    """Run ``tasks`` in one pool; if it breaks, return (tasks in flight, tasks not started)."""
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool
    # workers see the same thread pinning and import path as this process
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=_context(), initializer=_watch_client,
                               initargs=(os.getpid(),))
    queue = list(tasks)
    running = {}

    def top_up():
        """Submit up to a bounded queue (finished pairs are written while the rest still run); False
        once the pool is broken, which a worker's death can make it between two submissions."""
        while queue and len(running) < 2 * jobs:
            try:
                fut = pool.submit(run_pair, spec, *queue[0])
            except BrokenProcessPool:
                return False
            running[fut] = queue.pop(0)
        return True

    def broken():
        # the pairs that finished before the break keep their records; the others were in flight
        lost = []
        for fut, task in running.items():
            if fut.done() and not fut.cancelled() and fut.exception() is None:
                yield fut.result()
            else:
                lost.append(task)
        return lost, queue
    try:
        while top_up():
            if not running:
                return [], []
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                try:
                    record = fut.result()
                except BrokenProcessPool:
                    return (yield from broken())
                del running[fut]
                yield record
        return (yield from broken())
    finally:
        # on an error or Ctrl-C, do not start the queued pairs
        pool.shutdown(wait=True, cancel_futures=True)


def _watch_client(client_pid, period_s=1.0):
    """Worker initializer: exit when the client is gone.

    A pool's workers wait on a queue that only the client feeds; if the client
    is killed (SIGKILL, OOM) nobody tells them, and they would wait forever.
    """
    import threading

    def watch():
        while True:
            time.sleep(period_s)
            try:
                os.kill(client_pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:     # a different process reuses the pid: the client is gone
                os._exit(1)
    threading.Thread(target=watch, name="client-watch", daemon=True).start()


def _context():
    """forkserver where there is one (no fork of a threaded parent), else spawn.

    The fork server imports the study's pure-Python modules once, so that a
    new pool's workers start without importing them again.
    """
    import multiprocessing
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["vins_graph.study.runner", "vins_graph.study.metrics", "vins_graph.eval",
                                "vins_graph.sim", "scipy.stats"])
    return ctx


def crashed_record(spec, run, method):
    """The failed record of a pair whose worker process died."""
    from ..io import provenance
    config = StudyConfig.from_dict(spec)
    head = {"method": method, "run": int(run), "seed": config.seed_of(run)}
    reason = "worker process died while running this pair (a crash in native code?), twice"
    files = {"metrics.json": _json_bytes({**head, "status": FAILED, "reason": reason}),
             "run.json": _json_bytes(provenance(**head, status=FAILED, reason=reason, study_seed=config.seed))}
    return {**head, "status": FAILED, "reason": reason, "files": files, "groundtruth": None,
            "nees_ori": None, "nees_pos": None}


def _execute_dask(spec, tasks, scheduler):
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise ConfigError("--scheduler needs dask.distributed (pip install 'vins-graph[study]')") from None
    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    try:
        futures = [client.submit(run_pair, spec, run, method, pure=False) for run, method in tasks]
        for fut in as_completed(futures):
            yield fut.result()
            fut.release()
    finally:
        if own:
            client.close()

