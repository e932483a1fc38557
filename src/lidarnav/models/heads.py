"""The control head: fully connected layers from pooled features to K lookahead outputs.

Every policy, whatever its encoder, ends in this head: per lookahead k a deterministic control
x_k (curvature, 1/m) and, for the hybrid head, Normal-Inverse-Gamma parameters through
`nig_from_raw` (softplus with floors). No BatchNorm here: the features are one row per scan,
and a batch of one (deployment, fine-tuning on a single drive) must train and run alike.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Sequence

import torch
from torch import nn

from .evidential import NIG, nig_from_raw

HeadKind = Literal["deterministic", "hybrid"]
HEAD_KINDS = ("deterministic", "hybrid")


class PolicyOutput(NamedTuple):
    """x [B, K] the controls; nig the NIG parameters, each [B, K] (None for the deterministic head)."""

    x: torch.Tensor
    nig: NIG | None


def mlp(channels: Sequence[int]) -> nn.Sequential:
    """Linear + ReLU for each consecutive pair of `channels`."""
    layers: list[nn.Module] = []
    for cin, cout in zip(channels[:-1], channels[1:]):
        layers += [nn.Linear(cin, cout), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class ControlHead(nn.Module):
    """Features [B, in_features] -> PolicyOutput over `k` lookaheads.

    `hidden` are the widths of the fully connected layers before the output layer; the output
    layer emits K values (deterministic) or 5 K values (x_k and the raw NIG quadruple per k).
    """

    def __init__(self, in_features: int, k: int, kind: HeadKind = "hybrid", hidden: Sequence[int] = (256, 256)):
        super().__init__()
        if kind not in HEAD_KINDS:
            raise ValueError(f"head kind must be one of {HEAD_KINDS}, got {kind!r}")
        if k < 1:
            raise ValueError(f"the head needs k >= 1 lookaheads, got {k}")
        self.k = k
        self.kind = kind
        self.hidden = mlp([in_features, *hidden])
        self.out = nn.Linear(hidden[-1] if hidden else in_features, k * (5 if kind == "hybrid" else 1))

    def forward(self, features: torch.Tensor) -> PolicyOutput:
        out = self.out(self.hidden(features))
        x = out[:, : self.k]
        if self.kind == "deterministic":
            return PolicyOutput(x, None)
        return PolicyOutput(x, nig_from_raw(out[:, self.k:].reshape(-1, self.k, 4)))
