"""The `coperc` command line: one subcommand per job, each with its own --help.

Each module of this package registers its subcommands (`register`) beside their handlers, and a
handler only reads its arguments and calls into coperc. Every problem a user can fix is a
`CopercError`: `main` catches it, prints one line `coperc: error: ...` and exits 2; only bugs
show a traceback.
"""

from __future__ import annotations

import argparse
import sys

from coperc.allocator import keep_freed_memory
from coperc.cli import bench, dataset, evaluate, router, run, train, validate
from coperc.errors import CopercError

# in the order `coperc --help` lists their subcommands
COMMAND_MODULES = (validate, dataset, train, evaluate, run, router, bench)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="coperc",
        description="V2V collaborative perception: highway-env traffic, per-vehicle cameras, "
                    "BEV segmentation and fusion.",
        epilog="Run `coperc COMMAND --help` for the options of one command.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMAND_MODULES:
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `coperc` console script."""
    args = build_parser().parse_args(argv)
    keep_freed_memory()  # every command runs models frame after frame or batch after batch
    try:
        return args.run(args)
    except CopercError as exc:
        print(f"coperc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("coperc: interrupted", file=sys.stderr)
        return 130
