"""The `lidarnav` command. Each sub-command lives beside the code it drives and registers here."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# Idle OpenMP threads sleep instead of spinning. Spinning threads take the cores from anything
# else running (the ray caster, data workers, another job): with one other busy process on a
# 2-core machine a closed-loop step went from 50 ms to 2 s. Set before torch is imported; an
# explicit OMP_WAIT_POLICY in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# (module, function): each function takes the sub-parsers object and adds its own parser, whose
# `func` default runs it. Imported lazily so that `lidarnav --help` stays fast and a missing
# optional dependency only breaks its own sub-command.
COMMANDS = [
    ("lidarnav.commands", "add_info"),
    ("lidarnav.sim.simulate", "add_simulate"),
    ("lidarnav.data.prepare", "add_prepare"),
    ("lidarnav.data.rosbag", "add_bag"),
    ("lidarnav.data.drive2bag", "add_drive2bag"),
    ("lidarnav.eval.bench", "add_bench"),
    ("lidarnav.eval.commands", "add_drive"),
    ("lidarnav.eval.commands", "add_report"),
    ("lidarnav.eval.commands", "add_demo"),
    ("lidarnav.eval.probe", "add_probe"),
    ("lidarnav.eval.openloop", "add_evaluate"),
    ("lidarnav.eval.recording", "add_view"),
    ("lidarnav.train.trainer", "add_train"),
    ("lidarnav.models.average", "add_average"),
    ("lidarnav.recipe.reproduce", "add_reproduce"),
]


def build_parser() -> argparse.ArgumentParser:
    from lidarnav import __version__

    parser = argparse.ArgumentParser(
        prog="lidarnav",
        description="LiDAR-based end-to-end navigation: simulate, prepare, train, drive and measure.",
    )
    parser.add_argument("--version", action="version", version=f"lidarnav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module, name in COMMANDS:
        getattr(importlib.import_module(module), name)(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
