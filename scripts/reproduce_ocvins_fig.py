#!/usr/bin/env python3
"""Reproduce the OC-MSC-KF simulation figure (Hesch, PhD thesis, Sec. 3.7.2, Fig. 3.3).

30 runs on a circle of 5 m radius at 0.6 m/s (the built-in ``circle``), 50
random features per image, 45 deg field of view, 1 px pixel noise; the MSCKF's
std, oc, fej, ri and ideal variants from the same initial estimate.  Writes
``fig_3_3.png`` (orientation and position NEES and RMSE over time), the study's
tables and plots, and ``report.md``.

    python scripts/reproduce_ocvins_fig.py --out ocvins_out [--runs 30] [--duration 120] [--jobs 2]
"""
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vins_graph import _threads  # noqa: E402,F401  (one BLAS thread per process)

METHODS = ["ekf:std", "ekf:oc", "ekf:fej", "ekf:ri", "ekf:ideal"]
SETUP = dict(trajectory="circle", pixel_noise_px=1.0, max_features=50, fov_deg=45.0,
             sim_options={"landmarks": "generated"})


def parse_args(argv=None):
    from vins_graph.study.reproduce import reproduction_parser
    return reproduction_parser(__doc__.split("\n\n")[0], out="ocvins_out", runs=(30, 30), duration=120.0,
                               methods=METHODS).parse_args(argv)


def run(args):
    from vins_graph.study.reproduce import reproduce
    return reproduce(args, SETUP, title="OC-MSC-KF simulation (Hesch, Sec. 3.7.2)", figure="fig_3_3.png",
                     figure_title="MSCKF variants, {runs} runs: circle r = 5 m, 0.6 m/s, 50 features, "
                                  "45 deg FoV, 1 px",
                     heading="OC-MSC-KF simulation figure, reproduced",
                     notes="Figure: fig_3_3.png (NEES and RMSE over time, as the thesis' Fig. 3.3).\n\n"
                           "Differences from the thesis: our simulator places landmarks at random depths "
                           "along random pixels when fewer than 50 are visible, and the run length is "
                           "--duration.")


def main(argv=None):
    from vins_graph.cli.common import script_main
    return script_main("reproduce_ocvins_fig", parse_args, run, argv)


if __name__ == "__main__":
    sys.exit(main())
