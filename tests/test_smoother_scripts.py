"""The smoother's scripts on tiny inputs: their numbers, not only their words."""
import re

import numpy as np
from helpers_scripts import load_script as _load


def test_bench_smoother_prints_consistent_timings_and_ratios(capsys):
    assert _load("bench_smoother").main(["--duration", "0.6", "--lag", "3",
                                         "--methods", "smoother:std,gtsam:batch"]) == 0
    out = capsys.readouterr().out
    per_kf = {m: float(ms) for m, ms in re.findall(r"^(\S+)\s+RTF\s+[\d.]+x\s+per keyframe\s+([\d.]+) ms", out, re.M)}
    assert set(per_kf) == {"smoother:std", "gtsam:batch"} and all(v > 0 for v in per_kf.values()), out
    parts = re.search(r"build ([\d.]+), optimize ([\d.]+), marginalize ([\d.]+)", out)
    assert parts and abs(sum(map(float, parts.groups())) - per_kf["smoother:std"]) < 0.02, out
    ratio = float(re.search(r"smoother:std / gtsam:batch: ([\d.]+)", out).group(1))
    assert abs(ratio - per_kf["smoother:std"] / per_kf["gtsam:batch"]) < 0.01, (ratio, per_kf)


def test_bench_smoother_repeats_interleaved_and_takes_the_best_runs(capsys):
    assert _load("bench_smoother").main(["--duration", "0.6", "--lag", "3", "--repeat", "3",
                                         "--methods", "smoother:std,gtsam:batch"]) == 0
    out = capsys.readouterr().out
    runs = re.findall(r"^(\S+) \[(\d)/3\]\s+RTF\s+[\d.]+x\s+per keyframe\s+([\d.]+) ms", out, re.M)
    assert [(m, int(r)) for m, r, _ in runs] == [(m, r) for r in (1, 2, 3) for m in ("smoother:std", "gtsam:batch")]
    best = {m: (float(b), float(md)) for m, b, md in
            re.findall(r"^(\S+)\s+best per keyframe\s+([\d.]+) ms, median\s+([\d.]+) ms over 3 runs", out, re.M)}
    assert set(best) == {"smoother:std", "gtsam:batch"}, out
    for m, (b, md) in best.items():
        times = [float(ms) for mm, _, ms in runs if mm == m]
        assert abs(b - min(times)) < 0.01 and abs(md - np.median(times)) < 0.01, (m, out)
    ratio = float(re.search(r"smoother:std / gtsam:batch: ([\d.]+)", out).group(1))
    assert abs(ratio - best["smoother:std"][0] / best["gtsam:batch"][0]) < 0.01, (ratio, best)


def test_smoother_consistency_numbers(tmp_path):
    out = tmp_path / "mc.json"
    assert _load("smoother_consistency").main(["--runs", "1", "--duration", "1.0", "--methods",
                                               "smoother:invariant", "--out", str(out)]) == 0
    import json
    summary = json.loads(out.read_text())["summary"]["smoother:invariant"]
    assert set(summary) == {"ate_deg", "ate_m", "nees_ori", "nees_pos"}
    # one second of the circle from a drawn initial state: centimetres (measured 1.5 cm); the posyaw
    # alignment of a 0.6 m path fits yaw poorly, so degrees (measured 2.5)
    assert 0 < summary["ate_m"] < 0.1 and 0 < summary["ate_deg"] < 5.0, summary
    assert all(np.isfinite(summary[k]) and summary[k] > 0 for k in ("nees_ori", "nees_pos")), summary
