"""Argument helpers shared by sub-commands."""
from ..errors import ConfigError


def add_init_args(p):
    g = p.add_argument_group("initial state (the same for every estimator)")
    g.add_argument("--init", choices=["auto", "truth", "draw", "data"], default="auto",
                   help="truth: start at the ground truth; draw: truth perturbed by a draw from P_base "
                        "(seeded); data: static initialization from the IMU; auto: draw on simulated "
                        "data, data otherwise (default)")
    g.add_argument("--init-yaw-sigma-deg", type=float, default=1.0, metavar="DEG",
                   help="initial yaw standard deviation sigma_yaw added along the yaw direction (default 1)")
    g.add_argument("--seed", type=int, default=None,
                   help="seed of the initial-state draw (default: the dataset's simulation seed)")


def parse_options(pairs):
    """``["lag=10", "clones=11", "depth=1,10"]`` -> {"lag": 10, "clones": 11, "depth": [1, 10]} (numbers parsed)."""
    from ..estimators import parse_value
    out = {}
    for item in pairs or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        out[key.strip().replace("-", "_")] = parse_value(value.strip())
    return out


def run_config(args):
    from ..estimators import RunConfig
    return RunConfig(init=args.init, init_yaw_sigma_deg=args.init_yaw_sigma_deg,
                     options=parse_options(getattr(args, "set", None)), seed=args.seed)


def script_main(name, parse_args, run, argv=None):
    """Entry point of a script in scripts/: a VinsGraphError is one line and exit code 2."""
    import sys

    from ..errors import VinsGraphError
    args = parse_args(argv)
    try:
        return run(args)
    except VinsGraphError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
