"""`coperc run`: check everything, start the world, one vehicle per CAV and the ego as separate
processes on one Zenoh bus, show progress, and stop every process it started, whatever happens.

Each agent is `python -m agents.<role> ...`, exactly what `coperc agent <role> ...` runs by
hand: a fresh interpreter (spawned, never forked), its own torch threads, its own bus session.
Every agent reads the run's scenario from one file the launcher writes into the run folder
(`write_resolved_scenario`: the seed and any other override applied), so all of them run the
very scenario the launcher checked.
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import yaml

from coperc.comm import keys
from coperc.comm.auth import SECRET_ENV, new_secret
from coperc.comm.bus import Bus
from coperc.comm.bus_config import BusConfig, free_port
from coperc.config import Scenario
from coperc.errors import CopercError
from coperc.files import write_text_atomic
from coperc.fusion import FeatureLevelFusion, FusionStrategy, build_strategies
from coperc.models.baf import BevAttentionFusion
from coperc.models.checkpoint import WEIGHTS_DIR, load, load_cooperative, shipped_coop_checkpoint
from coperc.models.tvb import TVB
from coperc.runtime import protocol

DEFAULT_CHECKPOINT = WEIGHTS_DIR / "tvb.pt"
# what a run writes into its folder: `--force` removes these and nothing else
RESOLVED_SCENARIO = "scenario.yaml"
RUN_FILES = ("report.md", "results.json", "results.csv", "plots", "pictures", "logs", RESOLVED_SCENARIO)
# how long a terminated agent may take to exit before it is killed; the ego gets longer, as it writes
# the report of the frames scored so far, which on a loaded machine (the plots above all) takes more
AGENT_STOP_GRACE_S = 5.0
EGO_STOP_GRACE_S = 30.0


class RunError(CopercError, RuntimeError):
    """The run could not start or could not complete; the message says why."""


@dataclass
class Agent:
    """A started agent process and where its output goes."""

    name: str
    process: subprocess.Popen
    log: Path
    grace_s: float = AGENT_STOP_GRACE_S


def checkpoint_of(scenario: Scenario) -> Path:
    """The TVB checkpoint a scenario runs: its own, or the weights shipped with coperc."""
    return Path(scenario.model.checkpoint) if scenario.model.checkpoint else DEFAULT_CHECKPOINT


def coop_checkpoints_of(scenario: Scenario) -> dict[str, Path]:
    """The cooperative TVB checkpoint of each feature-level strategy the scenario lists."""
    return {name: Path(getattr(scenario.model.coop, name) or shipped_coop_checkpoint(name))
            for name in scenario.fusion.feature_level}


def build_run_strategies(scenario: Scenario, tvb: TVB) -> list[FusionStrategy]:
    """The scenario's strategies, in its order: map-level ones on `tvb` (the vehicles' model, whose
    BAF fuses across vehicles) and feature-level ones from their cooperative checkpoints, each
    checked to decode the features of `tvb`'s encoder (CheckpointError naming the file)."""
    names = scenario.fusion.strategies
    coop = coop_checkpoints_of(scenario)
    maps = iter(build_strategies([n for n in names if n not in coop], tvb.fusion))
    out: list[FusionStrategy] = []
    for name in names:
        if name not in coop:
            out.append(next(maps))
            continue
        model = load_cooperative(coop[name], name, tvb, "the vehicles' TVB")
        out.append(FeatureLevelFusion(model, scenario.fusion.feature_samples, name))
    return out


def preflight(scenario: Scenario, checkpoint: Path, connect: str | None) -> None:
    """Every problem that can be seen before a process starts: the checkpoints, the grid, the bus."""
    loaded = load(checkpoint)   # CheckpointError names the file
    cfg = loaded.config
    if loaded.kind != "tvb":
        raise RunError(f"{checkpoint}: vehicles run TVB, this checkpoint holds a {loaded.kind} model")
    if (cfg.bev_height, cfg.bev_width, cfg.bev_resolution) != (scenario.bev.cells, scenario.bev.cells,
                                                                scenario.bev.resolution):
        raise RunError(f"{checkpoint}: predicts a {cfg.bev_height}x{cfg.bev_width} grid at {cfg.bev_resolution} m, "
                       f"the scenario's bev section asks for {scenario.bev.cells}x{scenario.bev.cells} at "
                       f"{scenario.bev.resolution} m")
    if "baf" in scenario.fusion.strategies and not isinstance(loaded.model.fusion, BevAttentionFusion):
        raise RunError(f"{checkpoint}: fusion strategy 'baf' needs a TVB trained with BAF (use_baf)")
    build_run_strategies(scenario, loaded.model)
    if connect:
        host, _, port = connect.removeprefix("tcp/").rpartition(":")
        try:
            socket.create_connection((host, int(port)), timeout=3).close()
        except (OSError, ValueError) as err:
            raise RunError(f"--connect {connect}: nothing answers there ({err})") from None


def _document(value: Any) -> Any:
    """A scenario's value as its YAML file writes it; file paths absolute, so that they name the
    same files read from the run folder."""
    if dataclasses.is_dataclass(value):
        return {f.name: _document(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_document(v) for v in value]
    if isinstance(value, dict):
        return {k: _document(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value.absolute())
    return value


def write_resolved_scenario(scenario: Scenario, path: Path, given: str) -> Path:
    """Write `scenario` (read from the file `given`, then overridden) as a scenario file every
    agent loads: `load_scenario(path)` gives it back, its `source` aside (the file it was read from)
    and its file paths made absolute."""
    doc = _document(scenario)
    del doc["source"]   # not a key of the file: the loader sets it
    header = f"# The scenario of this run, as every agent reads it: {given} with the run's overrides applied.\n"
    return write_text_atomic(path, header + yaml.safe_dump(doc, sort_keys=False, allow_unicode=True))


def _spawn(name: str, module: str, argv: list[str], logs: Path, secret: bytes | None,
           grace_s: float = AGENT_STOP_GRACE_S) -> Agent:
    log = logs / f"{name}.log"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop(SECRET_ENV, None)
    if secret is not None:   # in the environment, not the command line: `ps` shows arguments to everyone
        env[SECRET_ENV] = secret.hex()
    with log.open("w") as handle:
        process = subprocess.Popen([sys.executable, "-m", module, *argv], stdout=handle, stderr=subprocess.STDOUT,
                                   env=env, start_new_session=True)
    return Agent(name, process, log, grace_s)


def stop_all(agents: list[Agent]) -> None:
    """Terminate every agent still running: SIGTERM, then SIGKILL after its `grace_s`."""
    for agent in agents:
        if agent.process.poll() is None:
            agent.process.terminate()
    started = time.monotonic()
    for agent in agents:
        try:
            agent.process.wait(timeout=max(0.0, started + agent.grace_s - time.monotonic()))
        except subprocess.TimeoutExpired:
            agent.process.kill()
            agent.process.wait()


def _tail(path: Path, lines: int = 15) -> str:
    text = path.read_text(errors="replace").splitlines() if path.exists() else []
    return "\n".join("    " + line for line in text[-lines:])


def prepare_out(out: Path, force: bool) -> None:
    """Refuse a run folder that holds anything unless `force`; with it, remove what an earlier run
    wrote there (and nothing else), so a report never sits beside another run's logs."""
    if not out.exists():
        return
    if not out.is_dir():
        raise RunError(f"--out {out}: exists and is not a folder")
    if not any(out.iterdir()):
        return
    if not force:
        raise RunError(f"--out {out}: the folder is not empty (an earlier run?); give another --out, "
                       f"or --force to replace that run's files")
    for name in RUN_FILES:
        path = out / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def run(scenario: Scenario, scenario_path: str, out: Path, frames: int, connect: str | None = None,
        on_progress: Callable[[int, int], None] | None = None, run_id: str | None = None,
        port: int | None = None, threads: int = 1, every_ego: bool = False, force: bool = False,
        authenticate: bool = True) -> Path:
    """Run the scenario for `frames` frames; returns the report's path (RunError if it failed).

    `scenario` is what every agent runs (written to `out`/scenario.yaml for them to read);
    `scenario_path` is the file it was read from, which results.json and the report name.
    `on_progress(frame, frames)` is called as the ego finishes frames. `run_id` and `port` (of
    the embedded hub on loopback) are chosen freshly unless given. `threads`: torch CPU threads
    of each agent; one each is best when the agents outnumber the cores
    (benchmarks/bench_run.py measures it). `every_ego`: score every CAV as ego in turn.
    `force`: replace an earlier run's files in `out` (else a non-empty `out` is refused).
    `authenticate`: a fresh run secret in every agent's environment; each drops (and the ego
    counts) every message not signed with it (docs/security.md).
    """
    checkpoint = checkpoint_of(scenario)
    preflight(scenario, checkpoint, connect)
    prepare_out(out, force)
    secret = new_secret() if authenticate else None
    run_id = run_id or secrets.token_hex(4)
    if connect:
        world_where, member_where = ["--connect", connect, "--client"], ["--connect", connect, "--client"]
        watcher = dataclasses.replace(BusConfig.joining(run_id, connect), connect_timeout_s=protocol.STARTUP_TIMEOUT_S)
    else:
        port = port or free_port()
        try:
            socket.create_server(("127.0.0.1", port)).close()
        except OSError as err:
            raise RunError(f"port {port} on 127.0.0.1 is not free for the bus ({err})") from None
        hub = BusConfig.hub(run_id, port=port)
        world_where, member_where = ["--listen", hub.hub_endpoint], ["--connect", hub.hub_endpoint]
        watcher = dataclasses.replace(BusConfig.member(run_id, hub.hub_endpoint),
                                      connect_timeout_s=protocol.STARTUP_TIMEOUT_S)
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    resolved = write_resolved_scenario(scenario, out / RESOLVED_SCENARIO, scenario_path)
    common = [str(resolved), "--run", run_id, "--frames", str(frames),
              "--threads", str(threads)] + (["--every-ego"] if every_ego else [])
    agents: list[Agent] = []
    interrupted = False
    try:
        agents.append(_spawn("world", "agents.world", common + world_where, logs, secret))
        time.sleep(0.2)  # let the hub bind before the others dial it (they retry anyway)
        for slot in range(scenario.cavs.count):
            agents.append(_spawn(f"vehicle{slot}", "agents.vehicle",
                                 common + member_where + ["--slot", str(slot), "--checkpoint", str(checkpoint)], logs,
                                 secret))
        ego = _spawn("ego", "agents.ego", common + member_where + ["--checkpoint", str(checkpoint), "--out", str(out),
                                                                  "--scenario-file", scenario_path], logs, secret,
                     grace_s=EGO_STOP_GRACE_S)
        agents.append(ego)
        _watch(watcher, run_id, agents, ego, frames, on_progress, secret)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        stop_all(agents)
        if interrupted:
            print(f"coperc: interrupted; stopped {len(agents)} agents (logs in {logs})", file=sys.stderr)
    report = out / "report.md"
    if not report.exists():
        raise RunError(f"the ego finished without writing {report}; see {ego.log}")
    return report


def _watch(config: BusConfig, run_id: str, agents: list[Agent], ego: Agent, frames: int, on_progress,
           secret: bytes | None) -> None:
    """Follow the ego's progress until it exits; fail fast if the world or the ego dies. A progress
    message that is not one (a frame that is not an integer in 0..frames) is dropped and counted."""
    dropped = 0
    with Bus(config, secret=secret) as bus:
        progress = bus.subscribe(keys.progress(run_id), maxsize=1024, on_full="drop_oldest")
        done = -1
        while ego.process.poll() is None:
            for item in progress.drain():
                try:
                    done = max(done, protocol.parse_progress(item.payload, frames))
                except protocol.ProtocolError:
                    dropped += 1
                    continue
                if on_progress:
                    on_progress(min(done + 1, frames), frames)
            world = agents[0]
            if world.process.poll() not in (None, 0):
                raise RunError(f"the world agent failed (exit {world.process.returncode}):\n{_tail(world.log)}")
            time.sleep(0.05)
    if dropped:
        print(f"coperc: dropped {dropped} malformed progress messages", file=sys.stderr)
    if ego.process.returncode != 0:
        others = "".join(f"\n  {a.name}: exit {a.process.poll()}, log {a.log}" for a in agents if a is not ego)
        raise RunError(f"the ego agent failed (exit {ego.process.returncode}):\n{_tail(ego.log)}{others}")
