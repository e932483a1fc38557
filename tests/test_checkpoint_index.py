"""checkpoints/index.json lists the shipped checkpoints with their hashes, and roles resolve through it."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest

from lidarnav.cli import build_parser
from lidarnav.eval import commands
from lidarnav.eval.scenarios import suite_scenarios
from lidarnav.models.checkpoint import CHECKPOINTS_DIR, INDEX_FILE, read_index, resolve_checkpoint

ROOT = Path(__file__).resolve().parents[1]
INDEX = read_index()
ENTRIES = {entry["file"]: entry for entry in INDEX["checkpoints"]}
ROLES = {entry["role"]: entry["file"] for entry in INDEX["checkpoints"] if entry["role"] is not None}


def test_the_index_lists_every_shipped_checkpoint_and_its_sha256():
    assert CHECKPOINTS_DIR == ROOT / "checkpoints"
    assert len(ENTRIES) == len(INDEX["checkpoints"]), "a file listed twice"
    assert set(ENTRIES) == {path.name for path in CHECKPOINTS_DIR.glob("*.pt")}, \
        "checkpoints/index.json is stale: run python scripts/checkpoint_index.py"
    for name, entry in ENTRIES.items():
        assert entry["sha256"] == hashlib.sha256((CHECKPOINTS_DIR / name).read_bytes()).hexdigest(), \
            f"{name} changed: run python scripts/checkpoint_index.py"
        assert isinstance(entry["description"], str) and entry["description"], f"{name} has no description"
        assert entry["recipe"] is None  # made by the chain of commands in checkpoints/README.md
        assert set(entry["lineage"]) <= set(ENTRIES) and name not in entry["lineage"]
        assert set(entry["figures"]) == {"test", "dev"}


def test_the_roles_name_one_file_each_and_the_readme_says_the_figures():
    assert ROLES == {"lidar": "lidar_hybrid.pt", "recovery": "lidar_hybrid_drift.pt", "nav": "nav_hybrid_fan.pt",
                     "ablation-deterministic": "lidar_deterministic.pt", "ablation-norot": "lidar_norot.pt",
                     "ablation-pointnet": "pointnet.pt", "ablation-baseline": "lidar_hybrid_6ep.pt"}
    readme = (CHECKPOINTS_DIR / "README.md").read_text()
    for entry in INDEX["checkpoints"]:
        for figure in filter(None, entry["figures"].values()):
            assert figure in readme, f"{entry['file']}: {figure!r} is not what checkpoints/README.md says"
    assert all(ENTRIES[f]["figures"]["test"] for f in ("lidar_hybrid.pt", "lidar_hybrid_drift.pt", "nav_hybrid_fan.pt"))


def test_a_role_named_twice_is_refused(tmp_path):
    twice = INDEX | {"checkpoints": [e | {"role": "nav"} for e in INDEX["checkpoints"][:2]]}
    (tmp_path / "index.json").write_text(json.dumps(twice))
    with pytest.raises(ValueError, match="role.* nav to more than one file"):
        read_index(tmp_path / "index.json")


def test_every_role_the_code_and_docs_name_is_in_the_index():
    # `--checkpoint nav`, "--checkpoint", "nav", resolve_checkpoint("nav"), Runtime("nav")
    pattern = re.compile(r"""--checkpoint[ =]([\w./-]+)|--checkpoint["'],\s*["']([\w./-]+)["']"""
                         r"""|(?:resolve_checkpoint|Runtime)\(["']([\w./-]+)["']""")
    named = {}
    for path in [*ROOT.glob("src/**/*.py"), *ROOT.glob("tests/*.py"), *ROOT.glob("benchmarks/*.py"),
                 *ROOT.glob("scripts/*.py"), *ROOT.glob("*.md"), *ROOT.glob("docs/*.md"), ROOT / "Makefile"]:
        if path == Path(__file__).resolve():
            continue  # this file names unknown roles on purpose
        for value in ("".join(groups) for groups in pattern.findall(path.read_text())):
            if "/" not in value and "." not in value and not value.isupper():  # a role, not a file or a metavar
                named.setdefault(value, path.relative_to(ROOT))
    named[commands.DEMO_CHECKPOINT] = "lidarnav demo's default"
    assert {"nav", "lidar"} <= set(named)  # the scan found the roles in use
    unknown = {role: str(where) for role, where in named.items() if role not in ROLES}
    assert not unknown, f"roles not in checkpoints/index.json: {unknown}"


def test_a_role_resolves_to_its_file_through_the_index_and_a_path_as_it_is(tmp_path):
    assert resolve_checkpoint("nav") == CHECKPOINTS_DIR / "nav_hybrid_fan.pt"
    assert resolve_checkpoint("lidar") == CHECKPOINTS_DIR / "lidar_hybrid.pt"
    mine = tmp_path / "nav"  # a file wins over the role of its name
    mine.write_bytes(b"")
    assert resolve_checkpoint(mine) == mine and resolve_checkpoint(str(mine)) == mine
    relative = Path("checkpoints") / "pointnet.pt"
    assert resolve_checkpoint(ROOT / relative) == ROOT / relative


def test_an_unknown_name_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError,
                       match=r"checkpoint navv does not exist and is no role of index.json: .* roles .*\bnav\b"):
        resolve_checkpoint("navv")
    with pytest.raises(FileNotFoundError, match="no checkpoint index"):
        resolve_checkpoint("nav", tmp_path / "index.json")  # an installed package: no checkpoints/


def test_a_role_whose_file_changed_is_refused(tmp_path):
    (tmp_path / "policy.pt").write_bytes(b"retrained")
    entry = ENTRIES["nav_hybrid_fan.pt"] | {"file": "policy.pt"}
    (tmp_path / "index.json").write_text(json.dumps(INDEX | {"checkpoints": [entry]}))
    with pytest.raises(ValueError, match="does not match the sha256"):
        resolve_checkpoint("nav", tmp_path / "index.json")


def test_drive_takes_a_role_and_names_the_file_in_its_tables():
    args = build_parser().parse_args(["drive", "--checkpoint", "nav", "--checkpoint", "lidar", "--fusion", "none",
                                      "--no-expert", "--suite", "lane", "--seeds", "1"])
    scenario = next(iter(suite_scenarios("lane", 1, None, 50.0)))
    jobs = commands.drive_jobs([scenario], args.checkpoint, args.fusion, expert=args.expert)
    assert [(job.checkpoint, job.name) for job in jobs] == [
        (str(INDEX_FILE.parent / "nav_hybrid_fan.pt"), "nav_hybrid_fan"),
        (str(INDEX_FILE.parent / "lidar_hybrid.pt"), "lidar_hybrid")]
    args = build_parser().parse_args(["drive", "--checkpoint", "navv", "--lane-m", "50", "--seeds", "1"])
    with pytest.raises(SystemExit, match="lidarnav drive: error: checkpoint navv does not exist"):
        args.func(args)
