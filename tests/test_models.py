import json
from dataclasses import replace

import pytest
import torch

from lidarnav import sparse
from lidarnav.models import (
    BACKBONES, FastLiDARNet, MapEncoder, MinkNet, PointNet, Policy, PolicyConfig, epistemic_var, hybrid_loss,
)
from lidarnav.models.evidential import DEFAULT_EPS
from lidarnav.models.pointnet import subsample_points

K = 3


def _scan(seed: int, n: int = 300, extent: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique voxel coords [M, 3] in a small cube and features (x y z reflectance in metres)."""
    g = torch.Generator().manual_seed(seed)
    coords = torch.randint(-extent, extent, (n, 3), generator=g).unique(dim=0).to(torch.int32)
    feats = torch.cat([coords * 0.2 + 0.1, torch.rand(len(coords), 1, generator=g)], 1)
    return coords, feats


def _empty() -> tuple[torch.Tensor, torch.Tensor]:
    return torch.zeros(0, 3, dtype=torch.int32), torch.zeros(0, 4)


def _batch(*scans) -> sparse.SparseTensor:
    return sparse.sparse_collate([c for c, _ in scans], [f for _, f in scans])


def _maps(b: int, seed: int = 0, size: int = 32) -> torch.Tensor:
    return (torch.rand(b, 2, size, size, generator=torch.Generator().manual_seed(seed)) > 0.8).float()


def _policy(backbone: str, map: bool, head: str = "hybrid") -> Policy:
    torch.manual_seed(0)
    return Policy(PolicyConfig(backbone=backbone, map=map, head=head, k=K))


def _params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


# ---- sizes --------------------------------------------------------------------------------------


def test_fastlidarnet_parameters_match_the_paper_and_the_architecture():
    net = FastLiDARNet()  # LiDAR branch + hybrid head, K = 10
    # closed form: stem 3^3 x 4 x 16; per block two 3^3 x w x w convs; 2^3 x w x w' stride-2 convs;
    # BatchNorm weight + bias per channel; head 128 -> 256 -> 256 -> 10 x (1 + 4) with biases
    widths, outs = (16, 16, 32, 64), (16, 32, 64, 64)
    convs = 27 * 4 * 16 + sum(2 * 27 * w * w for w in widths) + sum(8 * w * o for w, o in zip(widths, outs))
    norms = 2 * (16 + sum(2 * w for w in widths) + sum(outs))
    head = (128 * 256 + 256) + (256 * 256 + 256) + (256 * 50 + 50)
    assert _params(net.encoder) == convs + norms
    assert _params(net.head) == head
    assert abs(_params(net) - 0.48e6) <= 0.25 * 0.48e6


def test_pointnet_parameters_match_the_paper():
    assert abs(_params(PointNet()) - 0.87e6) <= 0.25 * 0.87e6


def test_minknet_is_wider_and_deeper():
    fast, mink = FastLiDARNet(), MinkNet()
    assert mink.encoder.out_channels == 4 * fast.encoder.out_channels
    count = lambda m: sum(isinstance(x, sparse.SubMConv3d) for x in m.modules())  # noqa: E731
    assert count(mink) == 2 * count(fast)


# ---- forward --------------------------------------------------------------------------------------


@pytest.mark.parametrize("backbone", sorted(BACKBONES))
@pytest.mark.parametrize("map", [False, True])
@pytest.mark.parametrize("head", ["deterministic", "hybrid"])
def test_forward_shapes(backbone, map, head):
    policy = _policy(backbone, map, head)
    out = policy(_batch(_scan(1), _scan(2)), _maps(2) if map else None)
    assert out.x.shape == (2, K)
    if head == "deterministic":
        assert out.nig is None
    else:
        assert all(p.shape == (2, K) for p in out.nig)
    assert torch.isfinite(out.x).all()


@pytest.mark.parametrize("backbone", sorted(BACKBONES))
def test_empty_scan_is_finite_and_does_not_leak_into_other_items(backbone):
    policy = _policy(backbone, map=True).eval()
    scan, maps = _scan(3), _maps(2)
    with torch.no_grad():
        alone_empty = policy(_batch(_empty()), maps[:1])
        alone = policy(_batch(scan), maps[1:])
        mixed = policy(_batch(_empty(), scan), maps)
    for out in (alone_empty, mixed):
        assert torch.isfinite(out.x).all() and all(torch.isfinite(p).all() for p in out.nig)
    # items are independent: the empty one is what it is alone, the other as if alone
    torch.testing.assert_close(mixed.x[:1], alone_empty.x, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(mixed.x[1:], alone.x, rtol=1e-4, atol=1e-6)
    policy.train()  # training batches may hold a blackout too
    out = policy(_batch(_empty(), scan), maps)
    assert torch.isfinite(out.x).all()


def test_pointnet_is_invariant_to_point_order():
    policy = _policy("pointnet", map=False).eval()
    coords, feats = _scan(4)
    perm = torch.randperm(len(coords), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a = policy(_batch((coords, feats))).x
        b = policy(_batch((coords[perm], feats[perm]))).x
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_pointnet_max_points_keeps_a_subset_of_each_scan():
    big, small = _scan(8, n=400), _scan(9, n=40)
    x = _batch(big, _empty(), small)
    n_big = len(big[0])
    rows = {tuple(r) for r in torch.cat([x.coords.float(), x.feats], 1).tolist()}
    for random in (False, True):
        torch.manual_seed(1)
        kept = subsample_points(x, 100, random=random)
        items = kept.coords[:, 0]
        assert torch.bincount(items, minlength=3).tolist() == [100, 0, len(small[0])]
        assert {tuple(r) for r in torch.cat([kept.coords.float(), kept.feats], 1).tolist()} <= rows
        assert len(torch.unique(kept.coords, dim=0)) == len(kept.coords)  # no row twice
    # eval: evenly spaced over the scan's rows (row j * n / m), the same every call
    first = subsample_points(x, 100, random=False)
    torch.testing.assert_close(first.coords[:100], x.coords[(torch.arange(100) * n_big) // 100])
    torch.testing.assert_close(subsample_points(x, 100, random=False).feats, first.feats)
    # training: a different subset at each call
    torch.manual_seed(2)
    a = subsample_points(x, 100, random=True).coords
    b = subsample_points(x, 100, random=True).coords
    assert not torch.equal(a, b)
    assert subsample_points(x, 400, random=True) is x  # under the cap: untouched


def test_pointnet_with_max_points_reads_that_many_points_in_eval():
    policy = Policy(PolicyConfig(backbone="pointnet", map=False, k=K, hidden=(32,), max_points=50)).eval()
    coords, feats = _scan(10)
    evenly = (torch.arange(50) * len(coords)) // 50
    with torch.no_grad():
        torch.testing.assert_close(policy(_batch((coords, feats))).x, policy(_batch((coords[evenly], feats[evenly]))).x)
    with pytest.raises(ValueError, match="pointnet backbone only"):
        PolicyConfig(backbone="fastlidarnet", max_points=50)


def test_nig_outputs_respect_the_floors():
    policy = _policy("fastlidarnet", map=False).eval()
    with torch.no_grad():  # drive every raw NIG output far below zero: softplus underflows to 0
        policy.head.out.bias[K:] = -1e4
        out = policy(_batch(_scan(5)))
    nig = out.nig
    assert (nig.nu >= DEFAULT_EPS).all() and (nig.beta >= DEFAULT_EPS).all()
    assert (nig.alpha > 1.0).all()
    assert torch.isfinite(epistemic_var(nig.nu, nig.alpha, nig.beta)).all()


@pytest.mark.parametrize("backbone", sorted(BACKBONES))
def test_gradients_reach_every_parameter_through_hybrid_loss(backbone):
    policy = _policy(backbone, map=True).train()
    out = policy(_batch(_scan(6), _scan(7)), _maps(2))
    y = torch.tensor([[0.01, 0.0, -0.02], [0.0, 0.03, 0.0]])
    hybrid_loss(out.x, out.nig, y).backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or not (p.grad.abs().sum() > 0)]
    assert not missing
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters())


# ---- config and input checks ----------------------------------------------------------------------


def test_config_round_trips_through_json():
    config = PolicyConfig(backbone="pointnet", map=False, head="deterministic", k=5, spacing=2.0, hidden=(128,))
    data = json.loads(json.dumps(Policy(config).config.to_dict()))
    assert PolicyConfig.from_dict(data) == config
    with pytest.raises(ValueError, match="unknown"):
        PolicyConfig.from_dict({**data, "voxels": 1})
    for bad in (dict(backbone="resnet"), dict(head="gaussian"), dict(k=0), dict(spacing=0.0)):
        with pytest.raises(ValueError):
            replace(config, **bad)


def test_state_dict_loads_into_a_policy_built_from_its_config():
    policy = FastLiDARNet(k=K)
    again = Policy(PolicyConfig.from_dict(policy.config.to_dict()))
    again.load_state_dict(policy.state_dict())
    x = _batch(_scan(8))
    with torch.no_grad():
        torch.testing.assert_close(policy.eval()(x).x, again.eval()(x).x)


def test_map_grid_keeps_the_convs_resolution_in_the_pooled_features():
    image = torch.zeros(2, 2, 64, 64)
    image[0, 1, 8:16, 40:48] = 1.0  # a route patch in one 10 m cell of an 80 m map
    for grid, size in ((4, 4), (8, 8), (16, 16)):
        encoder = MapEncoder(grid=grid).eval()
        assert encoder.convs(image).shape[-2:] == (size, size)  # the pool averages no cells together
        assert encoder(image).shape == (2, 64) and encoder.fc[0].in_features == 32 * grid * grid
    coarse, fine = MapEncoder(grid=4), MapEncoder(grid=8)
    assert sum(c.stride == (2, 2) for c in coarse.convs if isinstance(c, torch.nn.Conv2d)) == 4
    assert [c.stride for c in fine.convs if isinstance(c, torch.nn.Conv2d)][-1] == (1, 1)
    policy = Policy(PolicyConfig(map=True, map_grid=8)).eval()
    with torch.no_grad():
        assert policy(_batch(_scan(9)), _maps(1)).x.shape == (1, 10)
    for grid in (2, 6, 64):
        with pytest.raises(ValueError, match="grid must be"):
            MapEncoder(grid=grid)
    with pytest.raises(ValueError, match="need a policy with a map"):
        PolicyConfig(map=False, map_grid=8)


def test_bad_inputs_raise():
    with_map, lidar_only = _policy("fastlidarnet", map=True), _policy("fastlidarnet", map=False)
    x = _batch(_scan(9))
    with pytest.raises(ValueError, match="route map"):
        with_map(x)
    with pytest.raises(ValueError, match="LiDAR-only"):
        lidar_only(x, _maps(1))
    with pytest.raises(ValueError, match="route maps for a batch"):
        with_map(x, _maps(2))
    with pytest.raises(ValueError, match="feature channels"):
        lidar_only(sparse.sparse_collate([_scan(9)[0]], [_scan(9)[1][:, :3]]))
    with pytest.raises(ValueError, match="too small"):
        MapEncoder()(torch.zeros(1, 2, 8, 8))
    with pytest.raises(ValueError, match=r"\[B, 2, H, W\]"):
        MapEncoder()(torch.zeros(1, 3, 32, 32))
