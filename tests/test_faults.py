import math

import numpy as np
import pytest

from lidarnav.sim.faults import FAULT_KINDS, FaultConfig, FaultInjector


def _scan(rng, n=2000):
    r = rng.uniform(3.0, 60.0, n)
    a = rng.uniform(-math.pi, math.pi, n)
    return np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1.7, 1.0, n), rng.uniform(0, 1, n)],
                    axis=1).astype(np.float32)


def _run(kinds, seed=0, frames=3, metres_per_frame=1.0, n=200):
    rng = np.random.default_rng(99)
    inj = FaultInjector(FaultConfig(kinds=kinds, every_m=50.0, frames=frames), seed=seed)
    out = []
    for i in range(n):
        scan = _scan(rng)
        seen, kind = inj.apply(scan, i * metres_per_frame)
        out.append((scan, seen, kind))
    return out


def test_faults_start_every_50_m_for_the_set_frames():
    out = _run(("blackout",))
    active = [i for i, (_, _, k) in enumerate(out) if k]
    assert active == [50, 51, 52, 100, 101, 102, 150, 151, 152]
    for i, (scan, seen, kind) in enumerate(out):
        if kind:
            assert seen.shape == (0, 4)
        else:
            assert seen is scan or np.array_equal(seen, scan)


def test_frozen_repeats_the_last_clean_scan():
    out = _run(("frozen",))
    for i in (50, 51, 52):
        assert np.array_equal(out[i][1], out[49][0])
        assert not np.array_equal(out[i][1], out[i][0])


def test_sector_dropout_removes_one_wedge_only():
    out = _run(("sector",))
    scan, seen, _ = out[50]
    keep = {tuple(p) for p in seen.tolist()}
    dropped = np.array([p for p in scan.tolist() if tuple(p) not in keep])
    assert len(seen) + len(dropped) == len(scan)
    assert len(dropped) / len(scan) == pytest.approx(90 / 360, abs=0.05)
    az = np.arctan2(dropped[:, 1], dropped[:, 0])
    centre = np.angle(np.mean(np.exp(1j * az)))
    assert np.abs(np.angle(np.exp(1j * (az - centre)))).max() <= math.radians(45) + 1e-6


def test_noise_burst_moves_points_along_rays_and_adds_clutter():
    scan, seen, _ = _run(("noise",))[50]
    assert len(seen) == len(scan) + round(0.2 * len(scan))
    moved = seen[:len(scan)]
    shift = np.linalg.norm(moved[:, :3], axis=1) - np.linalg.norm(scan[:, :3], axis=1)
    assert np.std(shift) == pytest.approx(0.5, rel=0.15)
    u = moved[:, :3] / np.linalg.norm(moved[:, :3], axis=1, keepdims=True)
    w = scan[:, :3] / np.linalg.norm(scan[:, :3], axis=1, keepdims=True)
    assert np.abs(np.cross(u, w)).max() < 1e-5  # each point moved along its own ray


def test_seeded_kinds_and_skipped_marks():
    a = [k for _, _, k in _run(FAULT_KINDS, seed=5, n=400)]
    b = [k for _, _, k in _run(FAULT_KINDS, seed=5, n=400)]
    assert a == b and len({k for k in a if k}) > 1
    fast = _run(("blackout",), metres_per_frame=30.0, frames=1, n=10)  # 0, 30, ..., 270 m
    assert [i for i, (_, _, k) in enumerate(fast) if k] == [2, 4, 5, 7, 9]


def test_bad_input_raises():
    inj = FaultInjector()
    with pytest.raises(ValueError):
        inj.apply(np.zeros((5, 3)), 0.0)
    with pytest.raises(ValueError):
        inj.apply(np.zeros((5, 4)), math.nan)
    with pytest.raises(ValueError):
        FaultConfig(kinds=("rain",))
