"""The report's summary figures: the ROC computation against scipy's Mann-Whitney U, and every
figure written and non-empty for a small hand-made results file."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from lidarnav.eval.figures import roc_curve, summary_figures  # noqa: E402


def test_auroc_is_the_mann_whitney_probability():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(1)
    scores = np.round(rng.normal(size=300), 1)  # with ties
    positive = rng.random(300) < 0.3
    scores[positive] += 0.8
    fpr, tpr, area = roc_curve(scores, positive)
    u = stats.mannwhitneyu(scores[positive], scores[~positive]).statistic
    assert area == pytest.approx(u / (positive.sum() * (~positive).sum()), abs=1e-12)
    assert fpr[0] == tpr[0] == 0 and fpr[-1] == tpr[-1] == 1 and np.all(np.diff(fpr) >= 0)
    with pytest.raises(ValueError):
        roc_curve(scores, np.ones(300, bool))


def _lane(ctrl, fusion, failures, n, seed):
    rng = np.random.default_rng(seed)
    fault = rng.random(n) < 0.2
    variance = np.where(fault, 10.0, 1.0) * rng.random(n)
    return {"suite": "lane", "controller": f"{ctrl} / {fusion}", "fusion": fusion, "failures": failures,
            "interventions": [[1.0, 10.0]] * seed, "metrics": {"distance_m": 500.0},
            "trace": {"variance": variance.tolist(), "fault": fault.tolist()}}


def test_every_figure_is_written_for_small_results(tmp_path):
    results = [_lane("nav", f, fl, 50, s) for s, (f, fl) in enumerate([("none", "every50m"), ("evidential", "every50m"),
                                                                        ("evidential", "none")])]
    results += [{"suite": "recovery", "controller": "nav / evidential", "fusion": "evidential", "direction": d,
                 "angle_deg": a, "recovery": {"success": (a + i) % 20 != 0}, "trace": {"variance": [], "fault": []}}
                for d in ("cw", "ccw") for a in (10, 20, 30) for i in range(3)]
    results += [{"suite": "intersections", "controller": "nav / none", "fusion": "none", "town": t,
                 "junctions": [{"maneuver": m, "success": m != "left" or t == "a"} for m in ("left", "right", "straight")],
                 "trace": {"variance": [], "fault": []}} for t in ("a", "b")]
    written = summary_figures(results, tmp_path)
    assert sorted(written) == ["failure-roc", "intersections", "lane", "recovery"]
    assert all(p.stat().st_size > 5000 for p in written.values())
    assert summary_figures([r for r in results if r["suite"] == "recovery"], tmp_path / "r").keys() == {"recovery"}
