"""Curvature labels and distance lookahead: real OXTS of KITTI drive 0001 and hand computations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidarnav.data.drive import Drive
from lidarnav.data.labels import LabelConfig, curvature, lookahead_labels, travelled_distance

DRIVE_0001 = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti_raw_2011_09_26" / "2011_09_26_drive_0001_sync"


def test_real_curvature_is_wz_over_vf_and_small():
    if not DRIVE_0001.exists():
        pytest.skip(f"real KITTI data not present: {DRIVE_0001}")
    drive = Drive(DRIVE_0001)
    ox = drive.oxts
    labels = lookahead_labels(drive.oxts_timestamps, ox["wz"], ox["vf"], LabelConfig(k=10, spacing=1.0))
    # vf stays above 4.6 m/s, so only the last ~10 m (no full lookahead) are dropped
    assert 90 < len(labels.frames) < 108
    assert labels.frames[0] == 0 and np.all(np.diff(labels.frames) == 1)
    np.testing.assert_allclose(labels.y[:, 0], ox["wz"][labels.frames] / ox["vf"][labels.frames], rtol=1e-12)
    assert np.abs(labels.y).max() <= 0.004
    # the last labelled frame is the last one with 9 m of drive left
    distance = travelled_distance(drive.oxts_timestamps, ox["vf"])
    last = labels.frames[-1]
    assert distance[last] + 9.0 <= distance[-1] < distance[last + 1] + 9.0


def test_lookahead_against_hand_computation():
    # times 0..4 s, speeds 2, 2, 4, 4, 2 m/s -> distances 0, 2, 5, 9, 12 m
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    vf = np.array([2.0, 2.0, 4.0, 4.0, 2.0])
    wz = np.array([0.02, 0.04, 0.0, -0.04, 0.02])  # curvature 0.01, 0.02, 0, -0.01, 0.01
    np.testing.assert_allclose(travelled_distance(t, vf), [0, 2, 5, 9, 12])
    labels = lookahead_labels(t, wz, vf, LabelConfig(k=3, spacing=3.0))  # 0, 3, 6 m ahead
    np.testing.assert_array_equal(labels.frames, [0, 1, 2])  # frame 3 at 9 m would need 15 m
    expected = [
        [0.01, 0.02 + (3 - 2) / 3 * (0.0 - 0.02), 0.0 + (6 - 5) / 4 * (-0.01 - 0.0)],
        [0.02, 0.0, 0.0 + (8 - 5) / 4 * (-0.01 - 0.0)],
        [0.0, 0.0 + (8 - 5) / 4 * (-0.01 - 0.0), -0.01 + (11 - 9) / 3 * (0.01 + 0.01)],
    ]
    np.testing.assert_allclose(labels.y, expected, atol=1e-15)
    np.testing.assert_allclose(labels.distance, [0, 2, 5])


def test_slow_and_bad_frames_are_removed():
    t = np.arange(8, dtype=float)
    vf = np.array([3.0, 0.5, 0.2, 3.0, 3.0, 3.0, 3.0, 3.0])
    wz = np.array([0.3, 9.0, 9.0, 0.3, np.nan, 0.6, 0.6, 0.6])
    labels = lookahead_labels(t, wz, vf, LabelConfig(k=2, spacing=1.0))
    # frames 1, 2 are too slow and 4 has no yaw rate; the distance still counts the time they span
    assert 1 not in labels.frames and 2 not in labels.frames and 4 not in labels.frames
    np.testing.assert_allclose(labels.distance[:2], [0.0, 1.75 + 0.35 + 1.6])
    np.testing.assert_allclose(labels.y[0], [0.1, 0.1])  # 1 m ahead, before frame 3, still 0.1 1/m
    np.testing.assert_allclose(curvature(wz[3], vf[3]), 0.1)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="increase"):
        travelled_distance(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        lookahead_labels(np.zeros(3), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError):
        LabelConfig(k=0)
