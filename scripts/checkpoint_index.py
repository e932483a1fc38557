"""Refresh checkpoints/index.json: every .pt file in checkpoints/, each with its sha256.

    python scripts/checkpoint_index.py

Run it after adding, retraining or removing a shipped checkpoint (tests/test_checkpoint_index.py
fails until then). The entries' roles, descriptions, lineage and figures are written by hand and
kept as they are; a new file gets an entry without them, to be filled in, and the entry of a file
no longer there is dropped. The format is in the docstring of lidarnav.models.checkpoint.
"""

from __future__ import annotations

import json
import sys

from lidarnav.models.checkpoint import (CHECKPOINTS_DIR, INDEX_FILE, INDEX_FORMAT, INDEX_FORMAT_VERSION, file_sha256,
                                        read_index)


def refreshed(index: dict) -> dict:
    """`index` with the folder's files today: hashes updated, new files added, missing ones dropped."""
    files = {path.name for path in CHECKPOINTS_DIR.glob("*.pt")}
    entries = [entry for entry in index["checkpoints"] if entry["file"] in files]
    for entry in entries:
        entry["sha256"] = file_sha256(CHECKPOINTS_DIR / entry["file"])
    listed = {entry["file"] for entry in entries}
    for name in sorted(files - listed):
        entries.append({"file": name, "sha256": file_sha256(CHECKPOINTS_DIR / name), "role": None,
                        "description": None, "recipe": None, "lineage": [], "figures": {"test": None, "dev": None}})
        print(f"added {name}: write its description (and role, lineage, figures) in {INDEX_FILE.name}")
    for entry in index["checkpoints"]:
        if entry["file"] not in files:
            print(f"dropped {entry['file']}: no longer in {CHECKPOINTS_DIR.name}/")
    return index | {"checkpoints": entries}


def main() -> int:
    index = (read_index() if INDEX_FILE.is_file() else
             {"format": INDEX_FORMAT, "format_version": INDEX_FORMAT_VERSION,
              "about": "the shipped checkpoints; see checkpoints/README.md", "checkpoints": []})
    INDEX_FILE.write_text(json.dumps(refreshed(index), indent=2, ensure_ascii=False) + "\n")
    print(f"wrote {CHECKPOINTS_DIR.name}/{INDEX_FILE.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
