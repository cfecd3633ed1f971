"""`coperc router`: a Zenoh router for a run spread over several machines."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `router` to the command line."""
    p = subparsers.add_parser("router", help="open a Zenoh router for a run spread over several machines",
                              description="Open a Zenoh router with the eclipse-zenoh library's router mode (no "
                                          "zenohd needed). Agents on any machine join it with --connect "
                                          "tcp/HOST:PORT --client; runs stay apart by their run id. Runs until "
                                          "Ctrl-C. Authentication and TLS: Zenoh's own keys in --zenoh-config "
                                          "(docs/security.md).")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable (default tcp/0.0.0.0:7447)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh JSON5 config read first (auth, TLS, access control); --listen is set on top")
    p.set_defaults(run=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    """Open a Zenoh router (the library's router mode) for agents on several machines."""
    from coperc.comm.router import serve

    serve(args.listen or ["tcp/0.0.0.0:7447"], args.zenoh_config)
    return 0
