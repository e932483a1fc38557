"""docs/cli.md is what scripts/cli_docs.py makes of the parsers today, and names every flag."""

from __future__ import annotations

import argparse
import importlib.util
import re
from pathlib import Path

from lidarnav.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "cli.md"


def _generator():
    spec = importlib.util.spec_from_file_location("cli_docs", ROOT / "scripts" / "cli_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_docs_cli_md_is_up_to_date():
    assert DOCS.is_file(), "docs/cli.md is missing: run `make docs` (python scripts/cli_docs.py)"
    assert DOCS.read_text() == _generator().render(), \
        "docs/cli.md is stale: run `make docs` (python scripts/cli_docs.py) and commit it"


def test_docs_cli_md_names_every_command_and_every_flag_of_its_usage():
    docs = DOCS.read_text()
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert len(sub.choices) >= 10
    for name, command in sub.choices.items():
        section = docs.split(f"\n## lidarnav {name}\n", 1)
        assert len(section) == 2, f"no section for `lidarnav {name}`"
        body = section[1].split("\n## ", 1)[0]
        flags = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", command.format_usage())) - {"--help"}
        missing = sorted(f for f in flags if not re.search(rf"`[^`]*{re.escape(f)}(?![\w-])", body))
        assert not missing, f"`lidarnav {name}` section lacks {missing}"
