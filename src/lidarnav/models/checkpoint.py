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

The shipped checkpoints live in the repository's checkpoints/ (`CHECKPOINTS_DIR`), listed in its
index.json (`INDEX_FILE`; scripts/checkpoint_index.py refreshes its file list and hashes):

    format "lidarnav-checkpoint-index", format_version, about
    checkpoints      one entry per .pt file in the folder:
        file         its name in the folder
        sha256       the file's SHA-256 (hex)
        role         the name commands take for it (`--checkpoint nav`), or null; one file a role
        description  one line: what it is and what it is for
        recipe       null: no one recipe makes it yet
        lineage      the shipped checkpoints it was fine-tuned or averaged from; the commands of
                     each step are in checkpoints/README.md ("How they were made")
        figures      {"test": ..., "dev": ...}: its headline figures as checkpoints/README.md gives
                     them, null where it gives none

`resolve_checkpoint` turns a command's checkpoint argument, a path or a role, into the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from functools import lru_cache
from pathlib import Path

import torch

from .policy import Policy, PolicyConfig

FORMAT = "lidarnav-policy"
FORMAT_VERSION = 1
# an installed copy of the package without the repository beside it has no checkpoints/
CHECKPOINTS_DIR = Path(__file__).resolve().parents[3] / "checkpoints"
INDEX_FILE = CHECKPOINTS_DIR / "index.json"
INDEX_FORMAT = "lidarnav-checkpoint-index"
INDEX_FORMAT_VERSION = 1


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


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of the file at `path` (hex), as the checkpoint index records it."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_index(index: str | os.PathLike = INDEX_FILE) -> dict:
    """The checkpoint index at `index` (module docstring), after checking its format and that no
    role names two files (ValueError)."""
    data = json.loads(Path(index).read_text())
    if data.get("format") != INDEX_FORMAT or data.get("format_version") != INDEX_FORMAT_VERSION:
        raise ValueError(f"{index} is not a version {INDEX_FORMAT_VERSION} {INDEX_FORMAT} file")
    roles = [entry["role"] for entry in data["checkpoints"] if entry["role"] is not None]
    if twice := sorted({role for role in roles if roles.count(role) > 1}):
        raise ValueError(f"{index} gives the role(s) {', '.join(twice)} to more than one file")
    return data


def resolve_checkpoint(checkpoint: str | os.PathLike, index: str | os.PathLike = INDEX_FILE) -> Path:
    """The checkpoint file a command's argument names: an existing path as it is, else a role of
    the checkpoint index (`nav`, `lidar`, ...) as the file it names, beside the index.

    A role's file is checked against the index's SHA-256 (a few ms), so a shipped checkpoint
    retrained or replaced without refreshing the index is refused (ValueError) rather than driven
    under another's name. Anything else is a FileNotFoundError that names the roles."""
    path = Path(checkpoint)
    if path.exists():
        return path
    index = Path(index)
    if not index.is_file():
        raise FileNotFoundError(f"checkpoint {checkpoint} does not exist, and there is no checkpoint "
                                f"index ({index}) to read roles from")
    entries = {entry["role"]: entry for entry in read_index(index)["checkpoints"] if entry["role"] is not None}
    if str(checkpoint) not in entries:
        raise FileNotFoundError(f"checkpoint {checkpoint} does not exist and is no role of {index.name}: "
                                f"give a checkpoint file or one of the roles {', '.join(sorted(entries))}")
    entry = entries[str(checkpoint)]
    path = index.parent / entry["file"]
    if not path.is_file():
        raise FileNotFoundError(f"role {checkpoint}: {path} does not exist")
    if file_sha256(path) != entry["sha256"]:
        raise ValueError(f"role {checkpoint}: {path} does not match the sha256 of {index.name}; if it was "
                         "replaced on purpose, refresh the index with scripts/checkpoint_index.py")
    return path
