"""The common run of the figure-reproduction scripts: a study, its report, one NEES/RMSE figure."""
from __future__ import annotations

import time
from pathlib import Path


BUILTIN_TRAJECTORIES = ("circle", "sine3d", "figure8", "handheld")
TRAJECTORY_FILES = ("euroc_V1_01_easy", "udel_gore")


def resolve_trajectories(names, folder):
    """(label, trajectory spec) for each comma-separated name: a built-in, a file name in ``folder``
    (``NAME.txt``) or a path; a missing file is a ConfigError naming the option to pass another."""
    from ..errors import ConfigError
    out = []
    for name in [n.strip() for n in names.split(",") if n.strip()]:
        if name in BUILTIN_TRAJECTORIES:
            out.append((name, name))
            continue
        path = Path(name)
        if not path.suffix and not path.exists():
            path = Path(folder) / f"{name}.txt"
        if not path.is_file():
            raise ConfigError(f"trajectory file {path} not found: pass --trajectory-dir DIR (the folder with "
                              f"{', '.join(f + '.txt' for f in TRAJECTORY_FILES)}) or leave {name} out of "
                              "--trajectories")
        out.append((path.stem, str(path)))
    return out


def simulated(**sim):
    """``simulate(SimConfig(**sim))``, kept for this process's next tasks: a reproduction's tasks share
    a few data sets (one per trajectory or seed), ordered so that a data set's tasks come together."""
    import json
    from ..sim import SimConfig, simulate
    key = json.dumps(sim, sort_keys=True, default=str)
    if key not in _SIMULATED:
        while len(_SIMULATED) >= 2:            # memory stays flat: a 172 s trajectory is a few hundred MB
            _SIMULATED.pop(next(iter(_SIMULATED)))
        _SIMULATED[key] = simulate(SimConfig(**sim))
    return _SIMULATED[key]


_SIMULATED: dict = {}


def map_jobs(fn, tasks, jobs=1):
    """``[fn(*t) for t in tasks]``, in worker processes when ``jobs > 1`` (results in task order)."""
    if jobs > 1 and len(tasks) > 1:
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(jobs) as pool:
            return list(pool.map(fn, *zip(*tasks)))
    return [fn(*t) for t in tasks]


def reproduction_parser(description, *, out, runs, duration, methods):
    """The arguments every reproduction script takes; ``runs`` is (default, the thesis' count)."""
    import argparse
    from ..cli.montecarlo import parse_methods
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default=out, help="output folder")
    p.add_argument("--runs", type=int, default=runs[0], help=f"runs (the thesis: {runs[1]})")
    p.add_argument("--duration", type=float, default=duration, metavar="S", help="seconds per run")
    p.add_argument("--methods", default=",".join(methods), type=parse_methods)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--scheduler", default=None, help="dask.distributed scheduler address")
    p.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                   help="import MODULE first (registers extra estimator families)")
    p.add_argument("--quiet", action="store_true")
    return p


def reproduce(args, setup, *, title, figure, figure_title, heading, notes, options=None, yaw_figure=None,
              yaw_seconds=None):
    """Run the study of ``setup`` (StudyConfig fields) for ``args`` (out, runs, duration, methods, seed,
    jobs, scheduler, imports, quiet); write the report, ``figure`` (and ``yaw_figure``: one run's yaw
    error and 3-sigma bounds over the first ``yaw_seconds``) and ``report.md``; print the report."""
    from ..errors import ConfigError
    from ..estimators import split_registered
    from ..io import write_text
    from . import StudyConfig, load_results, run_study, write_report
    from .plots import plot_nees_rmse, plot_yaw
    from .scenario import import_plugins

    import_plugins(args.imports)
    methods, missing = split_registered(args.methods)
    if not methods:
        raise ConfigError(f"none of {', '.join(args.methods)} is registered")
    out = Path(args.out)
    config = StudyConfig(duration=args.duration, runs=args.runs, methods=methods, seed=args.seed,
                         imports=args.imports, options=dict(options or {}), **setup)
    start = time.perf_counter()
    run_study(config, out, jobs=args.jobs, scheduler=args.scheduler, quiet=args.quiet)
    _, markdown = write_report(out, title=title)
    results = load_results(out)
    plot_nees_rmse(results, out / figure, figure_title)
    if yaw_figure:
        plot_yaw(results, out / yaw_figure, t_max=yaw_seconds)
    wall = time.perf_counter() - start
    text = (f"# {heading}\n\n"
            f"{args.runs} runs of {args.duration:g} s, methods {', '.join(methods)}"
            + (f" (not registered, left out: {', '.join(missing)})" if missing else "")
            + f"; {wall:.0f} s. {notes}\n\n" + markdown)
    write_text(out / "report.md", text)
    print(text, end="")
    return 0
