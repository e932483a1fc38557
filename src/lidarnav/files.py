"""Atomic file writes: a killed run leaves the old file or the new one, never half of either."""

from __future__ import annotations

import json
import os
from pathlib import Path


def write_atomic(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write `data` next to `path` under a temporary name, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    if isinstance(data, str):
        tmp.write_text(data)
    else:
        tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def write_json(path: str | os.PathLike, obj, indent: int | None = 1) -> Path:
    """`obj` as JSON at `path`, atomically."""
    return write_atomic(path, json.dumps(obj, indent=indent) + "\n")
