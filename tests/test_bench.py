"""The `bench` command (lidarnav.eval.bench): its report, and its model specs."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lidarnav.cli import main
from lidarnav.eval.bench import ModelSpec
from lidarnav.eval.macs import count_parameters


def _write_scan(path: Path, seed: int, n: int = 1000) -> None:
    """A synthetic KITTI .bin: points in a shell 3-20 m around the sensor."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.concatenate([d * rng.uniform(3.5, 20.0, (n, 1)), rng.uniform(0, 1, (n, 1))], 1)
    pts.astype(np.float32).tofile(path)


def test_bench_command_writes_its_report(tmp_path):
    _write_scan(tmp_path / "headline.bin", 0)
    (tmp_path / "set").mkdir()
    for i in range(2):
        _write_scan(tmp_path / "set" / f"{i:06d}.bin", i + 1, 500)
    out = tmp_path / "bench.json"
    assert main(["bench", "--models", "fastlidarnet,pointnet+map", "--scan", str(tmp_path / "headline.bin"),
                 "--scans", str(tmp_path / "set"), "--repeats", "1", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert set(report["models"]) == {"fastlidarnet", "pointnet+map", "minknet"}
    for name, row in report["models"].items():
        assert row["median_ms"] >= row["min_ms"] > 0 and row["second_set"]["scans"] == 2
    pointnet = report["models"]["pointnet+map"]
    assert pointnet["params"] == count_parameters(ModelSpec.parse("pointnet+map").build(torch.device("cpu")))
    assert pointnet["sparse_macs"] == 0 and pointnet["dense_macs"] > 0
    assert report["kernel_ablation"]["naive"]["forward_ms"] > 0
    assert report["design_ablation"]["params_ratio"] > 1
    assert not list(tmp_path.glob("*.tmp"))


def test_model_spec_rejects_unknown_suffix():
    with pytest.raises(ValueError, match=r"\+map"):
        ModelSpec.parse("fastlidarnet+lidar")
