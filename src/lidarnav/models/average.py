"""Weight averaging: `average_checkpoints` and the `lidarnav average` command."""

from __future__ import annotations

import argparse
import os

import torch

from .checkpoint import policy_record, read_checkpoint, resolve_checkpoint, save_checkpoint
from .policy import Policy, PolicyConfig


def average_checkpoints(paths: list[str | os.PathLike]) -> dict:
    """One checkpoint whose weights are the mean of those at `paths` (a weight-space ensemble).

    Meant for policies fine-tuned from one another, which lie in one basin of the loss, so that
    their mean is a policy too: their predictions' errors that differ from run to run (where a
    turn begins, say) partly cancel. All must be the same policy on the same sample preparation
    (ValueError otherwise). Batch-norm statistics are averaged like the weights, not recomputed;
    integer buffers (batch counts) come from the last checkpoint, as do the configs. Training state
    is dropped: the result deploys and fine-tunes (`init=`) but does not resume."""
    if len(paths) < 2:
        raise ValueError("averaging needs at least two checkpoints")
    records = [read_checkpoint(p) for p in paths]
    last = records[-1]
    for path, record in zip(paths, records):
        for key in ("policy_config", "prepare_config"):
            if record[key] != last[key]:
                raise ValueError(f"{path} has another {key} than {paths[-1]}: only the same policy on the "
                                 "same sample preparation can be averaged")
    policy = Policy(PolicyConfig.from_dict(last["policy_config"]))
    policy.load_state_dict({k: torch.stack([r["state_dict"][k] for r in records]).mean(0) if v.is_floating_point() else v
                            for k, v in last["state_dict"].items()})
    return policy_record(policy, last["prepare_config"], last["train_config"],
                         averaged_from=[{"path": str(p), "code_version": r["code_version"]} for p, r in zip(paths, records)])


def _average_command(args: argparse.Namespace) -> int:
    save_checkpoint(average_checkpoints([resolve_checkpoint(c) for c in args.checkpoints]), args.out)
    print(f"wrote {args.out}: the mean of {len(args.checkpoints)} checkpoints")
    return 0


def add_average(sub: argparse._SubParsersAction) -> None:
    """The `lidarnav average` sub-command."""
    p = sub.add_parser("average", help="average the weights of policies fine-tuned from one another")
    p.add_argument("checkpoints", nargs="+", metavar="CKPT",
                   help="policy checkpoints of one policy config: files or roles of checkpoints/index.json")
    p.add_argument("--out", required=True, metavar="CKPT", help="the averaged checkpoint")
    p.set_defaults(func=_average_command)
