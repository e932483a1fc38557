"""Open-loop evaluation: the calibration figures against hand-computed and sampled cases, and
`lidarnav evaluate` on a simulated drive and on its cache with the shipped LiDAR model."""

from __future__ import annotations

import numpy as np
import pytest

from lidarnav.eval.figures import calibration
from lidarnav.eval.openloop import LEVELS, coverage, evaluate_open_loop, reliability, tables

stats = pytest.importorskip("scipy.stats")


def test_reliability_bins_by_predicted_variance():
    bins = reliability(np.array([4.0, 1.0, 3.0, 2.0]), np.array([40.0, 10.0, 30.0, 20.0]), bins=2)
    assert bins == [{"n": 2, "predicted_var": 1.5, "squared_error": 15.0}, {"n": 2, "predicted_var": 3.5, "squared_error": 35.0}]


def test_coverage_of_labels_at_the_mean_far_away_and_drawn_from_the_prediction():
    n = 20000
    ones = np.ones(n)
    nu, alpha, beta = 2.0 * ones, 3.0 * ones, 0.5 * ones
    inside, ece = coverage(np.zeros(n), np.zeros(n), nu, alpha, beta)
    assert set(inside.values()) == {1.0} and ece == pytest.approx(np.mean([1 - p for p in LEVELS]))
    _, ece = coverage(np.full(n, 1e6), np.zeros(n), nu, alpha, beta)
    assert ece == pytest.approx(np.mean(LEVELS))
    scale = np.sqrt(0.5 * 3.0 / (2.0 * 3.0))
    y = stats.t.rvs(df=6.0, loc=0.25, scale=scale, size=n, random_state=np.random.default_rng(0))
    shares, ece = coverage(y, np.full(n, 0.25), nu, alpha, beta)
    assert ece < 0.01 and all(abs(shares[p] - p) < 0.015 for p in LEVELS)


@pytest.mark.slow
def test_evaluate_a_simulated_drive_and_its_cache(tmp_path):
    pytest.importorskip("open3d", reason="the simulator's ray caster (open3d) is not installed")
    from lidarnav.data.prepare import PrepareConfig, prepare
    from lidarnav.sim.simulate import simulate_drive

    simulate_drive("dev-0", tmp_path / "drive", km=0.08, seed=5, progress=False)
    from_drive = evaluate_open_loop("lidar", [str(tmp_path / "drive")], max_frames=40)
    prepare([tmp_path / "drive"], tmp_path / "cache", PrepareConfig(voxel_size=0.4, localise=False))
    from_cache = evaluate_open_loop("lidar", [str(tmp_path / "cache")], max_frames=40)
    lane = from_cache["all"]["lane_stable"]
    assert lane["frames"] > 10 and 0 < lane["mae_x0"] < 0.05 and 0 <= lane["ece"] <= 0.5
    assert from_drive["all"]["lane_stable"]["mae_x0"] == pytest.approx(lane["mae_x0"], rel=1e-5)
    assert set(from_cache["auroc"]) == {"all", "blackout", "noise", "sector"}
    assert from_cache["auroc"]["blackout"] > 0.9  # a scan with no returns is told from clean ones
    assert "| cache | lane_stable |" in tables(from_cache)
    assert calibration(from_cache, tmp_path / "calibration.png").stat().st_size > 5000
