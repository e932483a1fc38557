"""Policy checkpoints: one file format for training, deployment and evaluation.

A checkpoint is a dict of plain types and tensors (so `torch.load(weights_only=True)` reads it):

    format "lidarnav-policy", format_version   checked on load
    code_version     lidarnav version (and git commit when run from a checkout)
    policy_config    PolicyConfig.to_dict()
    state_dict       the policy's weights
    prepare_config   the training cache's PrepareConfig.to_json() (voxel size, labels, map), or None
    train_config     the TrainConfig as a dict, or None
    ... training state (optimizer, epoch, metrics) in a trainer's resume file
    averaged_from    in an average of checkpoints (`lidarnav average`): their paths and code versions

Files are written to a temporary name and renamed, so a killed writer never leaves half a file.
"""

from __future__ import annotations

import os
import subprocess
from functools import lru_cache
from pathlib import Path

import torch

from .policy import Policy, PolicyConfig

FORMAT = "lidarnav-policy"
FORMAT_VERSION = 1


@lru_cache(maxsize=1)
def code_version() -> str:
    """`lidarnav <version>`, plus `+g<commit>` (and `-dirty`) when the package runs from a git checkout."""
    from lidarnav import __version__

    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=here, capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    return f"{__version__}+g{commit}{'-dirty' if dirty else ''}"


def policy_record(policy: Policy, prepare_config: dict | None = None, train_config: dict | None = None,
                  **extra) -> dict:
    """The checkpoint dict of `policy` (module docstring); `extra` entries are stored alongside."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "code_version": code_version(),
        "policy_config": policy.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
        "prepare_config": prepare_config,
        "train_config": train_config,
        **extra,
    }


def save_checkpoint(record: dict, path: str | os.PathLike) -> Path:
    """Write `record` to `path` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(record, tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(path: str | os.PathLike) -> dict:
    """The checkpoint dict at `path`, after checking its format and version (ValueError if wrong)."""
    try:
        record = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as err:  # truncated files, foreign pickles: torch raises many kinds
        raise ValueError(f"{path} is not a readable checkpoint: {err}") from err
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise ValueError(f"{path} is not a lidarnav policy checkpoint")
    if record.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path} has checkpoint format version {record.get('format_version')}, "
                         f"this lidarnav reads version {FORMAT_VERSION}")
    return record


def load_policy(path: str | os.PathLike) -> tuple[Policy, dict]:
    """The policy stored at `path` (in eval mode) and the checkpoint dict (configs, metrics)."""
    record = read_checkpoint(path)
    policy = Policy(PolicyConfig.from_dict(record["policy_config"]))
    policy.load_state_dict(record["state_dict"])
    return policy.eval(), record
