"""lidarnav.models: the LiDAR encoders, the map encoder, the control head, the policy, and its
checkpoints (`checkpoint`) and their weight averages (`average`)."""

from .evidential import NIG, epistemic_var, hybrid_loss, nig_from_raw, predictive_var
from .fastlidarnet import FastLiDARNetBackbone
from .heads import ControlHead, PolicyOutput
from .mapnet import MapEncoder
from .minknet import MinkNetBackbone
from .pointnet import PointNetEncoder
from .policy import BACKBONES, FastLiDARNet, MinkNet, PointNet, Policy, PolicyConfig

__all__ = [
    "NIG", "nig_from_raw", "hybrid_loss", "epistemic_var", "predictive_var",
    "FastLiDARNetBackbone", "PointNetEncoder", "MinkNetBackbone", "MapEncoder", "ControlHead",
    "PolicyOutput", "Policy", "PolicyConfig", "BACKBONES", "FastLiDARNet", "PointNet", "MinkNet",
]
