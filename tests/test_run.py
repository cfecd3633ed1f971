"""`coperc run` end to end: real agent processes on a real Zenoh bus, on a tiny scenario.

The checkpoint is an untrained TVB of the tiny grid: these tests check the system (processes,
bus, channel, fusion, scoring, report, faults), not what the model has learned.
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import signal
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from coperc.comm import keys
from coperc.comm.bus import Bus
from coperc.comm.bus_config import BusConfig, free_port
from coperc.comm.codecs import CodecSpec, ValueCodec, encode
from coperc.comm.keys import OWN_LEVEL
from coperc.comm.wire import PayloadKind, decode_message, encode_message
from coperc.config import FEATURE_LEVEL, load_scenario
from coperc.eval.metrics import confusion
from coperc.models.checkpoint import CheckpointError, build_model, load, save
from coperc.models.coop import CooperativeTVB
from coperc.models.config import PRESETS
from coperc.runtime.ego import EgoNode, _SamePayloads
from coperc.runtime.run import RESOLVED_SCENARIO, RunError, build_run_strategies, run, write_resolved_scenario
from coperc.runtime.sweep import LinkSweep
from coperc.runtime.vehicle import VehicleNode
from coperc.sim.state import StateError, decode_frame, encode_frame
from coperc.sim.world import World

ROOT = Path(__file__).resolve().parents[1]
WALL_CLOCK_FIELDS = ("wall_clock", "timing", "fusion_cost")


def tiny_scenario(tmp_path: Path, cavs: int) -> Path:
    """The intersection with `cavs` CAVs, 64x48 cameras, a 32x32 grid of 2 m and a tiny TVB."""
    torch.manual_seed(0)
    config = dataclasses.replace(PRESETS["tvb"], bev_height=32, bev_width=32, bev_resolution=2.0,
                                 backbone_widths=(8, 8, 16, 16), embed_dim=16, heads=2,
                                 latent_channels=(8, 8, 8), decoder_channels=(8, 8), head_channels=8)
    checkpoint = tmp_path / "tiny.pt"
    tvb = build_model("tvb", config).eval()
    save(checkpoint, tvb, config)
    doc = yaml.safe_load((ROOT / "scenarios" / "intersection.yaml").read_text())
    # the default scenario's feature-level strategies, each a cooperative TVB over the tiny TVB
    coop = {}
    for name in doc["fusion"]["strategies"]:
        if name in FEATURE_LEVEL:
            coop[name] = str(tmp_path / f"coop-{name}.pt")
            save(coop[name], CooperativeTVB.from_tvb(tvb, name), config)
    doc["env"]["config"]["controlled_vehicles"] = cavs
    doc["cavs"]["count"] = cavs
    doc["cameras"].update(width=64, height=48)
    doc["bev"] = {"cells": 32, "resolution": 2.0}
    doc["comm"].update(bandwidth_mbps=[0.1, None], latency_ms=[0, 100], loss=[0, 0.5])
    doc["model"] = {"checkpoint": str(checkpoint), "samples": 4, "coop": coop}
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _without_wall_clock(results: dict) -> dict:
    out = {k: v for k, v in results.items() if k not in WALL_CLOCK_FIELDS}
    out["bus"] = {k: v for k, v in results["bus"].items() if k != "latency_ms"}
    return out


def test_world_state_round_trips_and_rejects_garbage():
    scn = load_scenario(ROOT / "scenarios" / "intersection.yaml")
    world = World(scn)
    frame = next(world.frames(1))
    world.close()
    back = decode_frame(encode_frame(frame))
    assert back.vehicles == frame.vehicles and back.cav_ids == frame.cav_ids and back.occluders == frame.occluders
    assert all(np.array_equal(a, b) for a, b in zip(back.road.drivable, frame.road.drivable))
    for junk in (b"\xff\x00", b"[]", b'{"format": "coperc.world/1"}', encode_frame(frame)[:-10]):
        with pytest.raises(StateError, match="world state"):
            decode_frame(junk)


def test_sweep_settings_cover_every_list():
    scn = load_scenario(ROOT / "scenarios" / "intersection.yaml")
    sweep = LinkSweep.of(scn)
    settings = sweep.settings
    assert [s.bandwidth_mbps for s in settings if s.sweep == "bandwidth"] == list(scn.comm.bandwidth_mbps)
    assert [s.latency_ms for s in settings if s.sweep == "latency"] == list(scn.comm.latency_ms)
    assert [s.loss for s in settings if s.sweep == "loss"] == list(scn.comm.loss)
    assert len({s.id for s in settings}) == len(settings)
    # one level per distinct bandwidth, unlimited included; each setting carries its level's messages
    assert [level.name for level in sweep.levels] == [f"L{i}" for i in range(len(sweep.levels))]
    assert len({level.bandwidth_mbps for level in sweep.levels}) == len(sweep.levels)
    bandwidth_of = {level.name: level.bandwidth_mbps for level in sweep.levels}
    assert all(bandwidth_of[s.level] == s.bandwidth_mbps for s in settings)
    assert keys.parse_payload(keys.payload("r1", 7, PayloadKind.CONFIDENCE, "L3")) == (7, "confidence", "L3")


def test_the_resolved_scenario_loads_back_equal(tmp_path, monkeypatch):
    scenario = tiny_scenario(tmp_path, cavs=2)   # its checkpoints are absolute paths
    scn = dataclasses.replace(load_scenario(scenario), seed=1234)
    path = write_resolved_scenario(scn, tmp_path / "run" / RESOLVED_SCENARIO, str(scenario))
    assert load_scenario(path) == dataclasses.replace(scn, source=path)
    # a path relative to the given file names the same file read from the run folder
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "s.yaml").write_text("name: rel\nmodel: {checkpoint: ../tiny.pt}\n")
    scn = load_scenario("sub/s.yaml")
    back = load_scenario(write_resolved_scenario(scn, Path("elsewhere") / RESOLVED_SCENARIO, "sub/s.yaml"))
    assert not scn.model.checkpoint.is_absolute()
    assert back.model.checkpoint.samefile(scn.model.checkpoint)
    assert dataclasses.replace(back, source=None, model=scn.model) == dataclasses.replace(scn, source=None)


def test_run_is_deterministic_and_writes_the_report(tmp_path):
    scenario = tiny_scenario(tmp_path, cavs=2)
    scn = load_scenario(scenario)
    outs = []
    for k in range(2):
        report = run(scn, str(scenario), tmp_path / f"run{k}", frames=4)
        outs.append(json.loads((report.parent / "results.json").read_text()))
        assert report.read_text().startswith("# ")
        assert (report.parent / "results.csv").is_file()
        assert (report.parent / "plots" / "iou_vs_bandwidth.png").is_file()
    first, second = outs
    names = list(scn.fusion.strategies)
    assert len(first["results"]) == len(LinkSweep.of(scn).settings) * len(names)
    assert {r["strategy"] for r in first["results"]} == set(names)
    assert _without_wall_clock(first) == _without_wall_clock(second)
    by = {(r["setting"], r["strategy"]): r for r in first["results"]}
    # One peer over 4 frames: losing half the messages at loss=0.5 loses some, lossless none.
    assert by[("loss=0", "mean")]["lost"] == 0 and by[("loss=0.5", "mean")]["lost"] > 0
    # At 0.1 Mbps (1250 bytes a frame at 10 Hz) nothing larger is ever sent.
    assert by[("bw=0.1", "mean")]["bytes_per_frame"] <= 1250
    # feature-level strategies run on BEV features, sent through the same budget
    features = [n for n in names if n in FEATURE_LEVEL]
    assert features, "the default scenario lists feature-level strategies"
    for name in features:
        assert by[("bw=0.1", name)]["payload"] == "features" and by[("bw=0.1", name)]["bytes_per_frame"] <= 1250
        grid = load(scn.model.checkpoint).config.query_grid            # unlimited: dense float32 + header
        assert by[("bw=inf", name)]["bytes_per_frame"] == 16 * grid.height * grid.width * 4 + 96
        assert by[("bw=inf", name)]["delivered"] == by[("bw=inf", "mean")]["delivered"] > 0
    assert by[("bw=inf", "mean")]["payload"] == "confidence" and by[("bw=inf", "ego")]["payload"] is None
    assert "| features |" in report.read_text()


def test_payloads_are_named_alike_exactly_when_their_bits_are_equal():
    same = _SamePayloads()
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    first = same.name(("features", 1, 0.1), a)
    assert same.name(("features", 1, 0.1), a.copy()) == first                       # equal bits, another array
    assert same.name(("features", 1, 0.1), a.reshape(4, 3).copy()) != first        # same values, other shape
    signed_zero = a.copy()
    signed_zero[0, 0] = -0.0                                                         # equal as floats, not as bits
    assert same.name(("features", 1, 0.1), signed_zero) not in (first, same.name(("features", 1, 0.1), a))
    candidates = np.zeros((2, 3, 4), np.float32)
    assert same.name(("candidates", 1, 0.1), candidates) != same.name(("candidates", 1, 0.1), candidates[:1].copy())
    assert same.name(("candidates", 1, 0.1), candidates[:1].copy()) == same.name(("candidates", 1, 0.1),
                                                                                 np.zeros((1, 3, 4), np.float32))


def test_the_ego_scores_every_setting_as_if_it_scored_each_alone(tmp_path):
    """Settings that deliver a strategy the same payloads share one fused map and one scoring:
    each (setting, strategy) still adds exactly the counts of its own map against the target."""
    scn = load_scenario(tiny_scenario(tmp_path, cavs=3))
    checkpoint = load(scn.model.checkpoint)
    world = World(scn)
    ego_slot = scn.cavs.ego
    vehicles = [VehicleNode(scn, checkpoint, "t", slot, send_own=slot == ego_slot, send_levels=slot != ego_slot)
                for slot in range(scn.cavs.count)]
    ego = EgoNode(scn, build_run_strategies(scn, checkpoint.model), LinkSweep.of(scn))
    for index in range(3):
        frame = world.step()
        received, own = {}, {}
        for vehicle in vehicles:
            out = vehicle.step(frame)
            messages = {f"{level}/{kind.name.lower()}": decode_message(data, expected_run="t", max_body_bytes=1 << 24)
                        for kind, level, data in out.messages}
            if vehicle.slot == ego_slot:
                own = messages
            else:
                received[out.cav_id] = messages
        target, fused = ego.step(frame, frame.cav_ids[ego_slot], own[f"{OWN_LEVEL}/candidates"].array,
                                 own[f"{OWN_LEVEL}/confidence"].array, received, own[f"{OWN_LEVEL}/features"].array)
        for (setting, name), score in ego.scores.items():
            assert len(score.frame_counts) == index + 1
            assert np.array_equal(score.frame_counts[-1], confusion(fused[setting][name], target)), (setting, name)
    assert sum(ego.fuse_calls.values()) < 3 * len(ego.settings) * len(ego.strategies)   # some were shared


def test_every_cav_as_ego_in_turn_pools_both_egos(tmp_path):
    scenario = tiny_scenario(tmp_path, cavs=2)
    scn = load_scenario(scenario)
    one = json.loads((run(scn, str(scenario), tmp_path / "one", frames=3).parent / "results.json").read_text())
    both = json.loads((run(scn, str(scenario), tmp_path / "both", frames=3, every_ego=True).parent
                       / "results.json").read_text())
    assert both["every_ego"] and not one["every_ego"]
    row = lambda r: next(x for x in r["results"] if x["setting"] == "loss=0" and x["strategy"] == "mean")
    # Each of the two CAVs receives the other's 3 messages: twice the single ego's count.
    assert row(one)["delivered"] == 3 and row(both)["delivered"] == 6


def _pid_of(run_id: str, slot: int) -> int | None:
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"agents.vehicle" in argv and run_id.encode() in argv and argv[argv.index(b"--slot") + 1] == str(slot).encode():
            return int(entry.name)
    return None


def _junk(run_id: str) -> list[bytes]:
    """Random bytes, a cut header, a wrong run, and a valid-checksum header declaring a huge shape."""
    rng = np.random.default_rng(0)
    array = np.full((3, 32, 32), 0.5, np.float32)
    good = encode_message(run=run_id, sender=1, frame=0, capture_time=0.0, pose=(0.0, 0.0, 0.0),
                          kind=PayloadKind.CONFIDENCE, codec=CodecSpec(ValueCodec.FLOAT32), shape=array.shape,
                          body=encode(array, CodecSpec(ValueCodec.FLOAT32)))
    huge = bytearray(good[:96])
    struct.pack_into("<4I", huge, 72, 3, 60000, 60000, 0)
    struct.pack_into("<I", huge, 92, zlib.crc32(bytes(huge[:92])))
    wrong_run = encode_message(run="other", sender=1, frame=0, capture_time=0.0, pose=(0.0, 0.0, 0.0),
                               kind=PayloadKind.CONFIDENCE, codec=CodecSpec(ValueCodec.FLOAT32), shape=array.shape,
                               body=encode(array, CodecSpec(ValueCodec.FLOAT32)))
    return [rng.bytes(500), good[:50], good[:-7], bytes(huge) + good[96:], wrong_run]


def test_killed_vehicle_and_fuzzed_messages_do_not_stop_the_run(tmp_path):
    scenario = tiny_scenario(tmp_path, cavs=3)
    scn = load_scenario(scenario)
    run_id, port = secrets.token_hex(4), free_port()
    outcome: dict[str, object] = {}

    def go() -> None:
        try:
            outcome["report"] = run(scn, str(scenario), tmp_path / "run", frames=12, run_id=run_id, port=port)
        except RunError as exc:
            outcome["error"] = exc

    thread = threading.Thread(target=go)
    thread.start()
    junk = _junk(run_id)
    # The world agent may take a while to listen on a loaded machine: dial patiently.
    member = dataclasses.replace(BusConfig.member(run_id, f"tcp/127.0.0.1:{port}"), connect_timeout_s=120)
    with Bus(member) as bus:
        progress = bus.subscribe(keys.progress(run_id), maxsize=256)
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and thread.is_alive():
            item = progress.get(timeout=0.5)
            if item is not None and json.loads(item.payload)["frame"] >= 2:
                break
        for data in junk:
            bus.put(keys.payload(run_id, 1, PayloadKind.CONFIDENCE, "L0"), data)
        pid = _pid_of(run_id, 2)
        assert pid is not None, "vehicle 2 is not running"
        os.kill(pid, signal.SIGKILL)
    thread.join(timeout=300)
    assert "error" not in outcome, outcome.get("error")
    results = json.loads((outcome["report"].parent / "results.json").read_text())
    assert [f["slot"] for f in results["faults"]] == [2]
    assert 2 <= results["faults"][0]["frame"] < 12
    assert results["bus"]["malformed"] >= len(junk)
    assert "vehicle" in outcome["report"].read_text().split("## Faults")[1].split("##")[0]


def test_bad_checkpoint_is_reported_before_any_process_starts(tmp_path):
    scenario = tiny_scenario(tmp_path, cavs=2)
    scn = load_scenario(scenario)
    other = dataclasses.replace(scn, bev=dataclasses.replace(scn.bev, cells=64))
    with pytest.raises(RunError, match="grid"):
        run(other, str(scenario), tmp_path / "never", frames=2)
    assert not (tmp_path / "never").exists()
    # a feature-level strategy whose model decodes another encoder's features
    torch.manual_seed(1)
    stranger = tmp_path / "stranger.pt"
    model = CooperativeTVB.from_config(load(scn.model.checkpoint).config, "attfuse")
    save(stranger, model, model.config)
    other = dataclasses.replace(scn, fusion=dataclasses.replace(scn.fusion, strategies=("ego", "attfuse")),
                                model=dataclasses.replace(scn.model, coop=dataclasses.replace(scn.model.coop,
                                                                                               attfuse=stranger)))
    with pytest.raises(CheckpointError, match="stranger.pt: 'attfuse' was trained on the features of another "
                                              "encoder than the vehicles' TVB's"):
        run(other, str(scenario), tmp_path / "never", frames=2)
    assert not (tmp_path / "never").exists()


def test_a_run_through_coperc_router_equals_the_embedded_bus(tmp_path):
    """Two client sessions (the run's agents all join as clients) meet only through `coperc router`."""
    import subprocess
    import sys

    scenario = tiny_scenario(tmp_path, cavs=2)
    scn = load_scenario(scenario)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "coperc.cli", "router", "--listen", endpoint],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert "listening on " + endpoint in router.stdout.readline()
        routed = run(scn, str(scenario), tmp_path / "routed", frames=3, connect=endpoint)
        embedded = run(scn, str(scenario), tmp_path / "embedded", frames=3)
    finally:
        router.terminate()
        router.wait(timeout=30)
    first, second = (json.loads((r.parent / "results.json").read_text()) for r in (routed, embedded))
    assert _without_wall_clock(first)["results"] == _without_wall_clock(second)["results"]


def test_router_refuses_bad_endpoints_and_config_files(tmp_path, capsys):
    from coperc.cli import main

    assert main(["router", "--listen", "127.0.0.1:7447"]) == 2
    assert "must look like tcp/HOST:PORT" in capsys.readouterr().err
    assert main(["router", "--listen", "tcp/127.0.0.1:0", "--zenoh-config", str(tmp_path / "none.json5")]) == 2
    assert "no such Zenoh config file" in capsys.readouterr().err
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    assert main(["router", "--listen", "tcp/127.0.0.1:0", "--zenoh-config", str(bad)]) == 2
    assert "not a valid Zenoh config" in capsys.readouterr().err


def test_forged_maps_on_an_authenticated_run_are_dropped_and_counted(tmp_path):
    """A process on the bus republishes every CAV's map as all ones with a valid header and CRC:
    the run's secret makes the ego drop each, so its figures equal those of an undisturbed run."""
    scenario = tiny_scenario(tmp_path, cavs=2)
    scn = load_scenario(scenario)
    frames, run_id, port = 6, secrets.token_hex(4), free_port()
    outcome: dict[str, object] = {}
    thread = threading.Thread(target=lambda: outcome.setdefault(
        "report", run(scn, str(scenario), tmp_path / "forged", frames=frames, run_id=run_id, port=port)))
    thread.start()
    ones = np.ones((3, 32, 32), np.float32)
    forged = 0
    member = dataclasses.replace(BusConfig.member(run_id, f"tcp/127.0.0.1:{port}"), connect_timeout_s=120)
    with Bus(member) as bus:     # no secret: it hears everything, and signs nothing
        world = bus.subscribe(keys.world(run_id), maxsize=64)
        seen, deadline = set(), time.monotonic() + 240
        while len(seen) < frames and thread.is_alive() and time.monotonic() < deadline:
            item = world.get(timeout=0.5)
            if item is None:
                continue
            frame = decode_frame(item.payload)
            seen.add(frame.index)
            for cav in frame.cav_ids:
                for level in ("L0", "L1"):
                    msg = encode_message(run=run_id, sender=cav, frame=frame.index, capture_time=frame.time,
                                         pose=(0.0, 0.0, 0.0), kind=PayloadKind.CONFIDENCE,
                                         codec=CodecSpec(ValueCodec.FLOAT32), shape=ones.shape,
                                         body=encode(ones, CodecSpec(ValueCodec.FLOAT32)))
                    bus.put(keys.payload(run_id, cav, PayloadKind.CONFIDENCE, level), msg)
                    forged += 1
    thread.join(timeout=300)
    clean = run(scn, str(scenario), tmp_path / "clean", frames=frames)
    attacked, calm = (json.loads((r.parent / "results.json").read_text()) for r in (outcome["report"], clean))
    assert forged >= 2 * frames
    assert attacked["bus"]["authenticated"] and attacked["bus"]["malformed_by_reason"]["unauthenticated"] > 0
    assert attacked["results"] == calm["results"]


def test_a_closed_terminal_stops_every_agent_and_keeps_the_frames_scored(tmp_path):
    """SIGHUP to `coperc run`: its agents stop (none is left running), results.json holds the
    frames scored so far, marked incomplete, and the report says so."""
    import subprocess
    import sys

    scenario = tiny_scenario(tmp_path, cavs=2)
    out = tmp_path / "hup"
    cli = subprocess.Popen([sys.executable, "-m", "coperc.cli", "run", str(scenario), "--frames", "200",
                            "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                           start_new_session=True)
    results, deadline = out / "results.json", time.monotonic() + 240
    while time.monotonic() < deadline and cli.poll() is None:
        if results.is_file() and json.loads(results.read_text())["frames_done"] >= 2:
            break
        time.sleep(0.2)
    cli.send_signal(signal.SIGHUP)
    assert cli.wait(timeout=60) == 130, cli.stderr.read()

    def agents_left() -> list[int]:
        left = []
        for entry in Path("/proc").iterdir():
            try:
                argv = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if entry.name.isdigit() and b"agents." in argv and str(out / RESOLVED_SCENARIO).encode() in argv:
                left.append(int(entry.name))
        return left

    deadline = time.monotonic() + 10
    while agents_left() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert agents_left() == []
    partial = json.loads(results.read_text())
    assert partial["complete"] is False and 2 <= partial["frames_done"] < 200
    assert {r["strategy"] for r in partial["results"]} == set(load_scenario(scenario).fusion.strategies)
    assert "Incomplete run" in (out / "report.md").read_text()


def test_a_used_run_folder_is_refused_unless_forced(tmp_path):
    from coperc.runtime.run import prepare_out

    out = tmp_path / "used"
    prepare_out(out, force=False)                       # absent: fine
    (out / "plots").mkdir(parents=True)
    (out / "report.md").write_text("# an earlier run\n")
    (out / "plots" / "iou_vs_bandwidth.png").write_bytes(b"png")
    (out / "notes.txt").write_text("mine")
    with pytest.raises(RunError, match="not empty.*--force"):
        prepare_out(out, force=False)
    prepare_out(out, force=True)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]   # only the run's own files go
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunError, match="not a folder"):
        prepare_out(tmp_path / "file", force=True)


def test_lower_priority_lowers_every_thread_and_the_session_group():
    """In a child process of its own session (as `coperc run` starts agents): every thread's nice
    value, and on Linux with autogroup the session group's, goes up by the amount asked."""
    if not Path("/proc/self/task").is_dir():
        pytest.skip("per-thread priorities are read from /proc (Linux)")
    code = """
import json, os, threading
from pathlib import Path
from coperc.runtime.protocol import lower_priority

def state():
    group = Path("/proc/self/autogroup")
    return {"threads": [os.getpriority(os.PRIO_PROCESS, int(t.name)) for t in Path("/proc/self/task").iterdir()],
            "group": int(group.read_text().split("nice")[1]) if group.exists() else None}

stop = threading.Event()
threading.Thread(target=stop.wait).start()
before = state()
lower_priority(3)
print(json.dumps([before, state()]))
stop.set()
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         start_new_session=True).stdout
    before, after = json.loads(out)
    assert len(before["threads"]) >= 2
    assert after["threads"] == [min(19, n + 3) for n in before["threads"]]
    enabled = Path("/proc/sys/kernel/sched_autogroup_enabled")
    if before["group"] is not None and enabled.exists() and enabled.read_text().strip() == "1":
        assert after["group"] == min(19, before["group"] + 3)   # raising a nice value needs no privilege
