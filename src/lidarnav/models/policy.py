"""The policy: a LiDAR encoder, optionally a route-map encoder, and the control head.

One class, built from a `PolicyConfig`, serves training, deployment and evaluation:

    policy = Policy(PolicyConfig(backbone="fastlidarnet", map=True, head="hybrid"))
    out = policy(lidar, route_map)        # SparseTensor, float [B, 2, H, W] in [0, 1]
    out = policy(lidar, route_map, route) # with route_points > 0 also the route ahead [B, P, 2]
    out.x                                  # [B, K] curvature (1/m) at k * spacing metres ahead
    out.nig.gamma, out.nig.nu, ...         # [B, K] each (hybrid head), for hybrid_loss and fusion

The LiDAR features (pooled), the map features and the route points' features are concatenated before the fully connected
layers. `policy.config.to_dict()` is a plain dict for checkpoints; `PolicyConfig.from_dict`
reads it back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from lidarnav import sparse
from lidarnav.plain import PlainConfig

from .fastlidarnet import FastLiDARNetBackbone
from .heads import HEAD_KINDS, ControlHead, HeadKind, PolicyOutput
from .mapnet import GRID, MapEncoder, RouteEncoder
from .minknet import MinkNetBackbone
from .pointnet import PointNetEncoder

BackboneKind = Literal["fastlidarnet", "pointnet", "minknet"]
BACKBONES = {"fastlidarnet": FastLiDARNetBackbone, "pointnet": PointNetEncoder, "minknet": MinkNetBackbone}


@dataclass(frozen=True)
class PolicyConfig(PlainConfig):
    """What a policy is: encoder kind, map input or not, head kind, K lookaheads `spacing` m apart.

    `in_channels` are the per-voxel features (mean x y z reflectance: 4); `map_channels` those of
    the route image (roads, route: 2); `hidden` the fully connected widths of the head;
    `max_points` > 0 caps the points of each scan PointNet reads (see `PointNetEncoder`);
    `map_coords` gives the map encoder its pixels' coordinates as two more channels (see `MapEncoder`);
    `map_grid` the cells a side of the map encoder's pooled features (see `MapEncoder`);
    `route_points` > 0 also reads the route ahead as that many points (see `RouteEncoder`; the
    cache's MapConfig.route_points).
    """

    backbone: BackboneKind = "fastlidarnet"
    map: bool = True
    head: HeadKind = "hybrid"
    k: int = 10
    spacing: float = 1.0
    in_channels: int = 4
    map_channels: int = 2
    hidden: tuple[int, ...] = (256, 256)
    max_points: int = 0
    map_coords: bool = False
    map_grid: int = GRID
    route_points: int = 0

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {tuple(BACKBONES)}, got {self.backbone!r}")
        if self.head not in HEAD_KINDS:
            raise ValueError(f"head must be one of {HEAD_KINDS}, got {self.head!r}")
        if self.k < 1 or not self.spacing > 0 or self.in_channels < 1 or self.map_channels < 1:
            raise ValueError(f"PolicyConfig needs k >= 1, spacing > 0 and positive channel counts: {self}")
        if self.max_points and self.backbone != "pointnet" or self.max_points < 0:
            raise ValueError(f"max_points (>= 0) applies to the pointnet backbone only, got {self.max_points} "
                             f"for {self.backbone!r}")
        if (self.map_coords or self.route_points or self.map_grid != GRID) and not self.map:
            raise ValueError("map_coords, map_grid and route_points need a policy with a map (map=True)")
        if self.route_points < 0:
            raise ValueError(f"route_points must be >= 0, got {self.route_points}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))


class Policy(nn.Module):
    """LiDAR scan (and route map) -> PolicyOutput (x [B, K], NIG [B, K] each or None)."""

    def __init__(self, config: PolicyConfig = PolicyConfig()):
        super().__init__()
        self.config = config
        options = {"max_points": config.max_points} if config.max_points else {}
        self.encoder = BACKBONES[config.backbone](in_channels=config.in_channels, **options)
        self.map_encoder = MapEncoder(config.map_channels, coords=config.map_coords, grid=config.map_grid) if config.map else None
        self.route_encoder = RouteEncoder(config.route_points) if config.route_points else None
        features = sum(m.out_channels for m in (self.encoder, self.map_encoder, self.route_encoder) if m is not None)
        self.head = ControlHead(features, config.k, config.head, config.hidden)

    @property
    def uses_map(self) -> bool:
        """Whether forward takes a route map (the deployment runtime renders one only then)."""
        return self.config.map

    def forward(self, lidar: sparse.SparseTensor, route_map: torch.Tensor | None = None,
                route: torch.Tensor | None = None) -> PolicyOutput:
        if not isinstance(lidar, sparse.SparseTensor):
            raise ValueError(f"lidar must be a SparseTensor, got {type(lidar).__name__}")
        if lidar.feats.shape[1] != self.config.in_channels:
            raise ValueError(f"lidar has {lidar.feats.shape[1]} feature channels, the policy takes {self.config.in_channels}")
        features = self.encoder(lidar)
        if self.map_encoder is not None:
            if route_map is None:
                raise ValueError("this policy takes a route map: pass route_map [B, 2, H, W]")
            if route_map.shape[0] != lidar.batch_size:
                raise ValueError(f"{route_map.shape[0]} route maps for a batch of {lidar.batch_size} scans")
            features = torch.cat([features, self.map_encoder(route_map)], 1)
        elif route_map is not None:
            raise ValueError("this policy is LiDAR-only (config.map=False) but was given a route map")
        if self.route_encoder is not None:
            if route is None or route.shape[0] != lidar.batch_size:
                raise ValueError(f"this policy takes the route ahead: pass route [{lidar.batch_size}, "
                                 f"{self.config.route_points}, 2]")
            features = torch.cat([features, self.route_encoder(route)], 1)
        elif route is not None:
            raise ValueError("this policy takes no route points (config.route_points=0) but was given some")
        return self.head(features)

    def widen_for_route(self, state: dict) -> dict:
        """`state` (a state dict of this policy without route points) with this policy's route
        encoder and zero head weights for its features: the same function as before, which
        training can then learn to use."""
        key = "head.hidden.0.weight" if self.config.hidden else "head.out.weight"
        weight, extra = state[key], self.route_encoder.out_channels if self.route_encoder else 0
        if not extra or weight.shape[1] + extra != self.head.hidden[0].in_features:
            raise ValueError(f"{key} of {tuple(weight.shape)} is not a route-free head of this policy")
        own = {k: v for k, v in self.state_dict().items() if k.startswith("route_encoder.")}
        return {**state, **own, key: torch.cat([weight, weight.new_zeros(weight.shape[0], extra)], 1)}


class FastLiDARNet(Policy):
    """The paper's network: the Fast-LiDARNet encoder and the control head (LiDAR-only by default)."""

    def __init__(self, **options):
        super().__init__(PolicyConfig(**{"map": False, **options, "backbone": "fastlidarnet"}))


class PointNet(Policy):
    """The paper's PointNet baseline with the same head (LiDAR-only by default)."""

    def __init__(self, **options):
        super().__init__(PolicyConfig(**{"map": False, **options, "backbone": "pointnet"}))


class MinkNet(Policy):
    """The MinkowskiNet-style encoder of the model-design ablation with the same head (LiDAR-only by default)."""

    def __init__(self, **options):
        super().__init__(PolicyConfig(**{"map": False, **options, "backbone": "minknet"}))
