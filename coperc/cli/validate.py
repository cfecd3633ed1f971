"""`coperc validate`: check scenario files."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `validate` to the command line."""
    p = subparsers.add_parser("validate", help="check scenario files and report the first problem in each",
                              description="Check scenario YAML files against the schema. A problem is "
                                          "reported as FILE: KEY.PATH: what was expected; exit code 2.")
    p.add_argument("files", nargs="+", metavar="SCENARIO", help="scenario YAML files")
    p.set_defaults(run=cmd_validate)


def cmd_validate(args: argparse.Namespace) -> int:
    """Check scenario files; print a one-line summary of each."""
    from coperc.config import load_scenario

    for path in args.files:
        scn = load_scenario(path)
        print(f"{path}: ok — {scn.env.id}, {scn.cavs.count} CAVs, {len(scn.cameras.mounts)} cameras "
              f"{scn.cameras.width}x{scn.cameras.height}, BEV {scn.bev.cells}x{scn.bev.cells} "
              f"at {scn.bev.resolution} m, {len(scn.occluders)} occluders, {scn.frame_rate} Hz")
    return 0
