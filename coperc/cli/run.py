"""`coperc run` and `coperc agent`: a scenario's agents as processes on a Zenoh bus."""

from __future__ import annotations

import argparse
import signal
from pathlib import Path

from coperc.cli.common import non_negative, positive


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `run` and `agent` to the command line."""
    p = subparsers.add_parser("run", help="the main job: vehicles as processes on a Zenoh bus, fusion, report",
                              description="Run SCENARIO: a world process steps the traffic, one process per CAV "
                                          "renders its cameras and runs its TVB, and an ego process fuses what "
                                          "arrives with every strategy under every link setting of the scenario "
                                          "and scores it. Writes OUT/report.md, results.json, results.csv, "
                                          "plots/ and pictures/.")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--out", default=None, help="run folder (default runs/<scenario>-<time>)")
    p.add_argument("--frames", type=positive, default=100, help="frames to simulate (default 100, 10 s of traffic)")
    p.add_argument("--seed", type=non_negative, default=None, help="override the scenario's seed")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="join a Zenoh router at ENDPOINT (tcp/HOST:PORT) instead of the embedded loopback bus")
    p.add_argument("--threads", type=positive, default=1,
                   help="torch threads per agent process (default 1: the agents outnumber the cores)")
    p.add_argument("--every-ego", action="store_true",
                   help="score every CAV as ego in turn, figures pooled (default: only the scenario's cavs.ego)")
    p.add_argument("--force", action="store_true",
                   help="reuse a non-empty --out folder, replacing the files of the run that was there")
    p.add_argument("--no-auth", action="store_true",
                   help="do not sign messages with a per-run secret (by default every agent drops, and the "
                        "ego counts, messages not from the run's own agents: docs/security.md)")
    p.set_defaults(run=cmd_run)

    p = subparsers.add_parser("agent", help="start one agent (world, vehicle or ego) by hand",
                              description="Start one agent of a run, e.g. on another machine joined through a "
                                          "Zenoh router. `coperc agent ROLE --help` lists its options.",
                              add_help=True)
    p.add_argument("role", choices=("world", "vehicle", "ego"), help="which agent")
    p.add_argument("agent_args", nargs=argparse.REMAINDER, help="the agent's own arguments")
    p.set_defaults(run=cmd_agent)


def cmd_run(args: argparse.Namespace) -> int:
    """Run a scenario end to end: world, vehicles and ego as processes on a Zenoh bus; write the report."""
    import dataclasses
    import time

    from coperc.config import load_scenario
    from coperc.progress import ProgressBar
    from coperc.runtime.run import run

    scn = load_scenario(args.scenario)
    if args.seed is not None:
        scn = dataclasses.replace(scn, seed=args.seed)
    # a terminated `coperc run`, or one whose terminal closed (SIGHUP), stops its agents as Ctrl-C does
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGHUP, _interrupt)
    out = Path(args.out) if args.out else Path("runs") / f"{scn.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    bar = ProgressBar(args.frames, f"run {scn.name}", unit="frames")
    try:
        report = run(scn, args.scenario, out, args.frames, connect=args.connect, threads=args.threads,
                     every_ego=args.every_ego, on_progress=lambda done, total: bar.update(done), force=args.force,
                     authenticate=not args.no_auth)
    finally:
        bar.close()
    print(f"report: {report}")
    return 0


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def cmd_agent(args: argparse.Namespace) -> int:
    """Start one agent by hand (several machines: see the README)."""
    import importlib

    module = importlib.import_module(f"agents.{args.role}")
    return module.main(args.agent_args)
