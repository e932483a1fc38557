"""Small sub-commands that belong to no single room of the package."""

from __future__ import annotations

import argparse
import platform


def _info(args: argparse.Namespace) -> int:
    import torch

    from lidarnav import __version__
    from lidarnav.sparse import native

    print(f"lidarnav {__version__}")
    print(f"python   {platform.python_version()}")
    print(f"torch    {torch.__version__} (threads: {torch.get_num_threads()})")
    print(f"cuda     {torch.cuda.is_available() and torch.cuda.get_device_name(0) or 'not available'}")
    library = native.library_path()
    print(f"engine   {'native CPU path: ' + str(library) if library else 'torch ops only (no native CPU path)'}")
    return 0


def add_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="versions and devices this install sees")
    p.set_defaults(func=_info)
