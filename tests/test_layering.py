"""The package's layering, read from the import statements of every file under src/lidarnav.

The rooms of the package stand in layers, bottom to top (`LAYERS`, the one table of them):

    shared utilities   lidarnav/__init__.py, files.py, plain.py, car.py
    sparse             the sparse-convolution engine
    models, data       the policy's networks and checkpoints; drive logs to training samples
    train, deploy, sim training; the runtime that drives a car; the LiDAR driving simulator
    eval               closed-loop evaluation and its commands
    recipe             recipes and `lidarnav reproduce`, which runs every stage's command
    command            cli.py, commands.py, __main__.py: the `lidarnav` command

A module imports from its own room and from the rooms of lower layers only: never from a higher
layer, and never from another room of its own layer (models and data know nothing of each other,
nor do train, deploy and sim), so each room can be read, tested and replaced with only what lies
below it. Imports at any depth count, those inside functions too. A file outside every room fails
as well: a new room takes its place in the table first.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# bottom to top; each layer's rooms, each room the names it holds directly under lidarnav/
# (a module's file stem or a package's folder; "__init__" is lidarnav/__init__.py itself)
LAYERS = (
    {"shared utilities": {"__init__", "files", "plain", "car"}},
    {"sparse": {"sparse"}},
    {"models": {"models"}, "data": {"data"}},
    {"train": {"train"}, "deploy": {"deploy"}, "sim": {"sim"}},
    {"eval": {"eval"}},
    {"recipe": {"recipe"}},
    {"command": {"cli", "commands", "__main__"}},
)


def room_of(module: str) -> tuple[int, str] | None:
    """(layer, room) of a dotted module name under lidarnav, or None when no room holds it."""
    parts = module.split(".")
    top = parts[1] if len(parts) > 1 else "__init__"
    for layer, rooms in enumerate(LAYERS):
        for room, names in rooms.items():
            if top in names:
                return layer, room
    return None


def _is_module(name: str, src: Path) -> bool:
    path = src.joinpath(*name.split("."))
    return path.is_dir() or path.with_suffix(".py").is_file()


def imported(tree: ast.AST, module: str, is_package: bool, src: Path = SRC):
    """(line, statement, target module) of every import of lidarnav in `tree`, at any depth.

    Relative imports are resolved against `module`; `from package import name` names the
    submodule package.name where there is one (`from lidarnav import sparse` imports sparse).
    """
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, ast.unparse(node), alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module
            for alias in node.names:
                sub = f"{origin}.{alias.name}"
                yield node.lineno, ast.unparse(node), sub if _is_module(sub, src) else origin


def violations(source: str, module: str, is_package: bool = False, path: str = "<source>",
               src: Path = SRC) -> list[str]:
    """What in `source` (the text of `module`) breaks the layering, one line each: file, line, import."""
    own = room_of(module)
    if own is None:
        return [f"{path}: {module} is in no room of the layer table (tests/test_layering.py LAYERS)"]
    found = []
    for line, statement, target in imported(ast.parse(source), module, is_package, src):
        if target != "lidarnav" and not target.startswith("lidarnav."):
            continue
        theirs = room_of(target)
        if theirs is None:
            found.append(f"{path}:{line}: `{statement}` imports {target}, which is in no room of the layer table")
        elif theirs[0] > own[0]:
            found.append(f"{path}:{line}: `{statement}`: {own[1]} imports {theirs[1]}, a higher layer")
        elif theirs[0] == own[0] and theirs[1] != own[1]:
            found.append(f"{path}:{line}: `{statement}`: {own[1]} imports {theirs[1]}, another room of its layer")
    return found


def test_every_import_under_src_follows_the_layers():
    files = sorted((SRC / "lidarnav").rglob("*.py"))
    assert len(files) > 50  # the tree was found
    found = []
    for path in files:
        parts = path.relative_to(SRC).with_suffix("").parts
        is_package = parts[-1] == "__init__"
        module = ".".join(parts[:-1] if is_package else parts)
        found += violations(path.read_text(), module, is_package, str(path.relative_to(SRC.parent)))
    assert not found, "imports against the layering (tests/test_layering.py):\n" + "\n".join(found)


def test_the_checker_catches_imports_against_the_layers():
    source = '''
from lidarnav.files import write_json
from lidarnav.sparse import SparseTensor
from lidarnav.data.drive import Drive
from . import labels
from ..sparse import conv
import numpy


def late():
    from lidarnav.eval.metrics import summary
    import lidarnav.sim.world
    from ..models import policy
    from lidarnav import train
'''
    found = violations(source, "lidarnav.data.made_up", path="data/made_up.py")
    assert found == [
        "data/made_up.py:11: `from lidarnav.eval.metrics import summary`: data imports eval, a higher layer",
        "data/made_up.py:12: `import lidarnav.sim.world`: data imports sim, a higher layer",
        "data/made_up.py:13: `from ..models import policy`: data imports models, another room of its layer",
        "data/made_up.py:14: `from lidarnav import train`: data imports train, a higher layer",
    ]
    assert violations("import os\n", "lidarnav.unheard_of", path="unheard_of.py") == [
        "unheard_of.py: lidarnav.unheard_of is in no room of the layer table (tests/test_layering.py LAYERS)"]
    # the command sits on top: it may import every room
    assert violations("from lidarnav.eval import commands\nfrom lidarnav import sparse\n", "lidarnav.cli") == []
