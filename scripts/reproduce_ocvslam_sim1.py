#!/usr/bin/env python3
"""Reproduce the OC-V-SLAM simulation (Hesch, PhD thesis, Sec. 3.7.1, Fig. 3.2).

EKF V-SLAM (``msckf=false``: every track that spans the clone window is a
feature of the state, no MSCKF update) with the std, oc and ideal variants
(the thesis') and fej, ri and dri_sw:
20 runs of the built-in ``circle`` (radius 5 m, 0.6 m/s) inside the cylinder
wall of the ``structure`` scene (radius 6 m, height 2 m), 45 deg field of view,
1 px pixel noise.  The thesis gives neither the run length nor the map size:
300 s, and the report states the map size (the wall points seen, and the
tracks they give; 50 tracked per image).  Writes ``fig_3_2.png`` (NEES and RMSE over time),
``yaw_100s.png`` (one run's yaw error and 3-sigma bounds over its first 100 s),
the study's tables and plots, and ``report.md``.

    python scripts/reproduce_ocvslam_sim1.py --out ocvslam_out [--runs 20] [--duration 300] [--jobs 2]
"""
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vins_graph import _threads  # noqa: E402,F401  (one BLAS thread per process)

METHODS = ["ekf:std", "ekf:oc", "ekf:ideal", "ekf:fej", "ekf:ri", "ekf:dri_sw"]
SETUP = dict(trajectory="circle", pixel_noise_px=1.0, max_features=50, fov_deg=45.0,
             sim_options={"landmarks": "structure"})
OPTIONS = {"ekf.msckf": False}


def parse_args(argv=None):
    from vins_graph.study.reproduce import reproduction_parser
    return reproduction_parser(__doc__.split("\n\n")[0], out="ocvslam_out", runs=(20, 20), duration=300.0,
                               methods=METHODS).parse_args(argv)


def map_size(args):
    """(map points seen, tracks) of the first run's scene: a point that leaves the view and comes
    back starts a new track."""
    import numpy as np
    from vins_graph.sim import SimConfig, simulate
    cfg = dict(SETUP)
    sim = SimConfig(trajectory=cfg.pop("trajectory"), duration=args.duration, seed=args.seed,
                    **cfg.pop("sim_options"), **cfg)
    lm = simulate(sim).landmarks
    return len(np.unique(lm["point"])), len(lm["id"])


def run(args):
    from vins_graph.study.reproduce import reproduce
    n_map, n_tracks = map_size(args)
    return reproduce(args, SETUP, options=OPTIONS, title="OC-V-SLAM simulation (Hesch, Sec. 3.7.1)",
                     figure="fig_3_2.png", yaw_figure="yaw_100s.png", yaw_seconds=100.0,
                     figure_title="EKF V-SLAM, {runs} runs: circle r = 5 m, 0.6 m/s, cylinder wall r = 6 m, "
                                  "45 deg FoV, 1 px",
                     heading="OC-V-SLAM simulation (Fig. 3.2), reproduced",
                     notes=f"Map: {n_map} points on the cylinder wall seen in the first run ({n_tracks} "
                           "tracks: a point that comes back into view starts a new one), 50 tracked per "
                           "image; a track enters the state "
                           "once it spans the 11-clone window and leaves it when it ends. "
                           "Figures: fig_3_2.png (NEES and RMSE over time, as the thesis' Fig. 3.2) and "
                           "yaw_100s.png (one run's yaw error and 3-sigma bounds, first 100 s).")


def main(argv=None):
    from vins_graph.cli.common import script_main
    return script_main("reproduce_ocvslam_sim1", parse_args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
