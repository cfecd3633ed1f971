"""One hostile message must never kill or bloat a run (issue 13, "What does not", items 2 and 3).

Each test feeds what a neighbour on the bus could publish straight to the handler of the agent
that receives it (the ego's inbox, the world's pacing, the vehicle's checks, `coperc run`'s
progress watcher) and checks that it becomes a counted, named drop and that the handler keeps
going. No processes, no bus: each runs in well under a second.
"""

from __future__ import annotations

import json
import math
import tracemalloc
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import zstandard

import agents.vehicle as vehicle_agent
import agents.world as world_agent
from coperc.comm import keys, wire
from coperc.comm.codecs import CodecError, CodecSpec, ValueCodec, decode, encode
from coperc.comm.keys import OWN_LEVEL
from coperc.comm.pubsub import Received
from coperc.comm.wire import DType, PayloadKind, WireError, decode_message, encode_message
from coperc.config import load_scenario
from coperc.models.config import PRESETS
from coperc.runtime import protocol, run as run_module
from coperc.runtime.inbox import Inbox, expected
from coperc.runtime.sweep import LinkSweep
from coperc.sim.road import RoadGeometry
from coperc.sim.state import StateError, decode_frame, encode_frame
from coperc.sim.world import Appearance, VehicleState, WorldFrame

ROOT = Path(__file__).resolve().parents[1]
RUN = "hostile"
FRAMES = 10
NESTED = b"[" * 100_000


# --- a run's ego inbox, without a bus -------------------------------------------------------

class _Queue:
    def drain(self) -> list:
        return []


class _Once:
    """A subscription that delivers `payloads` on its first drain."""

    def __init__(self, payloads: list[bytes]) -> None:
        self.payloads = payloads

    def drain(self) -> list:
        out, self.payloads = self.payloads, []
        return [SimpleNamespace(payload=p) for p in out]


class _FakeBus:
    def subscribe(self, key, callback=None, **kwargs):
        return _Queue()

    def watch_liveliness(self, callback, role=None):
        return _Queue()


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(ROOT / "scenarios" / "intersection.yaml")


@pytest.fixture()
def inbox(scenario):
    expect = expected(scenario, LinkSweep.of(scenario), PRESETS["tvb"], FRAMES, [scenario.cavs.ego])
    return Inbox(_FakeBus(), RUN, expect)


def _frame(index: int) -> WorldFrame:
    car = VehicleState(0.0, 0.0, 0.0, 4.5, 1.8, 1.5, vehicle_id=1, speed=0.0, colour=(200, 0, 0))
    return WorldFrame(index=index, time=0.1 * index, episode=0, vehicles=(car,), cav_ids=(1,),
                      road=RoadGeometry((np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]),), ()),
                      occluders=(), appearance=Appearance(lighting="day", rain=0.0))


def _message(kind: PayloadKind, shape: tuple[int, ...], *, frame: int = 0, sender: int = 1,
             codec: CodecSpec = CodecSpec(ValueCodec.FLOAT32), dtype: DType = DType.FLOAT32) -> bytes:
    array = np.full(shape, 0.5, np.float32)
    return encode_message(run=RUN, sender=sender, frame=frame, capture_time=0.1 * frame, pose=(0.0, 0.0, 0.0),
                          kind=kind, codec=codec, shape=shape, body=encode(array, codec), dtype=dtype)


def _received(key: str, payload: bytes) -> Received:
    return Received(key=key, payload=payload, recv_time=0.0, recv_monotonic=0.0)


def _payload(inbox, kind: PayloadKind, shape: tuple[int, ...], level: str = "L0", **kw) -> None:
    sender = kw.get("sender", 1)
    inbox.take_payload(_received(keys.payload(RUN, sender, kind, level), _message(kind, shape, **kw)))


def _report(**fields) -> bytes:
    doc = {"frame": 0, "slot": 1, "cav": 1, "messages": 1, **fields}
    return json.dumps(doc).encode()


# --- 1. deeply nested JSON ------------------------------------------------------------------

def test_deeply_nested_world_state_raises_only_state_error():
    with pytest.raises(StateError, match="nested too deeply"):
        decode_frame(NESTED)
    good = json.loads(encode_frame(_frame(0)))
    huge = json.dumps({**good, "index": 0}).replace('"index": 0', '"index": ' + "9" * 5000)
    with pytest.raises(StateError, match="world state"):   # Python refuses integers of > 4300 digits
        decode_frame(huge.encode())
    for name, value in (("index", -1), ("index", True), ("index", 1 << 40), ("time", float("nan")),
                        ("episode", "0")):
        with pytest.raises(StateError, match="world state"):
            decode_frame(json.dumps({**good, name: value}).encode())
    bad_line = {**good, "road": {**good["road"], "lane_lines": [{"kind": [1], "points": [[0, 0], [1, 1]]}]}}
    with pytest.raises(StateError, match="lane_lines"):
        decode_frame(json.dumps(bad_line).encode())


def test_deeply_nested_control_message_raises_only_protocol_error():
    for required in ((), ("frame",)):
        with pytest.raises(protocol.ProtocolError, match="nests too deeply"):
            protocol.load(NESTED, required)
    with pytest.raises(protocol.ProtocolError):
        protocol.load(b'{"frame": ' + b"9" * 5000 + b"}", ("frame",))


def test_ego_counts_a_nested_world_message_and_goes_on(inbox):
    inbox.take_world(NESTED)
    inbox.take_world(encode_frame(_frame(0)))
    assert inbox.malformed == {"world_state": 1}
    assert list(inbox.world) == [0]


def test_ego_counts_nested_and_broken_vehicle_reports_and_goes_on(inbox):
    for data in (NESTED, b"\xff", b"[]", _report(messages="3"), _report(slot=99), _report(cav="x"),
                 _report(frame=1.5), _report(timing_ms="fast"), _report(timing_ms={"x": float("inf")}),
                 _report(dropped={"a": -1}), _report(messages=10 ** 6)):
        inbox.take_report(data)
    assert inbox.malformed == {"report": 11} and not inbox.report
    inbox.take_world(encode_frame(_frame(0)))
    assert not inbox.complete(0, 2)  # before the fix: TypeError comparing an int with "3"


# --- 2. progress ----------------------------------------------------------------------------

@pytest.mark.parametrize("doc", [{"frame": "x"}, {"frame": None}, {"frame": True}, {"frame": 1.5},
                                 {"frame": -1}, {"frame": FRAMES + 1}, {"frame": 2, "frames": "x"}, {}])
def test_bad_progress_is_refused_by_name(doc):
    with pytest.raises(protocol.ProtocolError) as info:
        protocol.parse_progress(json.dumps(doc).encode(), FRAMES)
    assert info.value.code == "progress"


def test_watch_drops_bad_progress_and_follows_the_good(monkeypatch, capsys):
    items = [json.dumps(d).encode() for d in ({"frame": "x"}, {"frame": 0, "frames": FRAMES}, {"frame": 10 ** 9},
                                              {"frame": [1]})] + [NESTED]

    class Bus:
        def __init__(self, config, secret=None):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def subscribe(self, key, **kwargs):
            return _Once(items)

    polls = iter([None, None, 0])
    ego = SimpleNamespace(name="ego", process=SimpleNamespace(poll=lambda: next(polls, 0), returncode=0),
                          log=Path("ego.log"))
    world = SimpleNamespace(name="world", process=SimpleNamespace(poll=lambda: None, returncode=None),
                            log=Path("world.log"))
    seen = []
    monkeypatch.setattr(run_module, "Bus", Bus)
    run_module._watch(None, RUN, [world, ego], ego, FRAMES, lambda done, total: seen.append(done), None)
    assert seen == [1]
    assert "dropped 4 malformed progress messages" in capsys.readouterr().err


# --- 3. shapes off the run's grid -----------------------------------------------------------

@pytest.mark.parametrize("kind, shape, code", [
    (PayloadKind.CONFIDENCE, (3, 8, 8), "wrong_shape"),
    (PayloadKind.CONFIDENCE, (3, 128, 64), "wrong_shape"),
    (PayloadKind.CANDIDATES, (31, 3, 128, 128), "wrong_shape"),   # more candidates than samples
    (PayloadKind.CANDIDATES, (2, 3, 8, 8), "wrong_shape"),
    (PayloadKind.FEATURES, (64, 32, 16), "wrong_shape"),
    (PayloadKind.FEATURES, (8, 32, 32), "wrong_shape"),
])
def test_payload_off_the_grid_is_refused_from_the_header(kind, shape, code, scenario):
    limits = protocol.payload_limits(scenario, PRESETS["tvb"])
    with pytest.raises(WireError) as info:
        decode_message(_message(kind, shape), expected_run=RUN, max_body_bytes=1 << 26, limits=limits)
    assert info.value.code == code and code in wire.ERROR_CODES


def test_run_shapes_pass_and_float16_payloads_do_not(scenario):
    limits = protocol.payload_limits(scenario, PRESETS["tvb"])
    for kind, shape in ((PayloadKind.CONFIDENCE, (3, 128, 128)), (PayloadKind.CANDIDATES, (30, 3, 128, 128)),
                        (PayloadKind.CANDIDATES, (1, 3, 128, 128)), (PayloadKind.FEATURES, (64, 32, 32))):
        msg = decode_message(_message(kind, shape), expected_run=RUN, max_body_bytes=1 << 26, limits=limits)
        assert msg.shape == shape
    with pytest.raises(WireError) as info:
        decode_message(_message(PayloadKind.CONFIDENCE, (3, 128, 128), dtype=DType.FLOAT16), expected_run=RUN,
                       max_body_bytes=1 << 26, limits=limits)
    assert info.value.code == "wrong_dtype"


def test_ego_counts_a_map_off_the_grid_and_keeps_the_good_one(inbox):
    _payload(inbox, PayloadKind.CONFIDENCE, (3, 8, 8))
    _payload(inbox, PayloadKind.CONFIDENCE, (3, 128, 128))
    assert inbox.malformed == {"wrong_shape": 1}
    assert [m.shape for m in inbox.messages[(0, 1)].values()] == [(3, 128, 128)]


# --- 4. forged acks and end signals ---------------------------------------------------------

def test_world_drops_implausible_acks_by_reason(capsys):
    pacing = world_agent.Pacing()
    pacing.published = 2
    for data in (json.dumps({"frame": 1_000_000, "role": "ego"}).encode(),   # far ahead of the world
                 json.dumps({"frame": 1, "role": "vehicle"}).encode(),      # not the ego
                 json.dumps({"frame": 1}).encode(),                         # no role
                 json.dumps({"frame": "1", "role": "ego"}).encode(),
                 NESTED):
        pacing.on_ack(data)   # a Zenoh callback: never raises
    assert pacing.acked == -1
    assert pacing.dropped == {"ack_frame": 2, "ack_role": 1, "ack": 2}
    pacing.on_ack(protocol.ack_message(1))
    pacing.on_ack(protocol.ack_message(1))   # a replay
    assert pacing.acked == 1 and pacing.dropped["ack_frame"] == 3
    assert "ack_frame" in capsys.readouterr().err


def test_forged_end_signals_are_dropped_and_the_real_one_taken():
    real = protocol.end_message(FRAMES, {"ack_frame": 2})
    forged = [json.dumps({"frames": FRAMES, "role": "ego"}).encode(),
              json.dumps({"frames": 10 ** 6, "role": "world"}).encode(),
              json.dumps({"frames": FRAMES}).encode(), NESTED]
    dropped = vehicle_agent.Counter()
    items = [SimpleNamespace(payload=p) for p in forged]
    assert not vehicle_agent._ended(items, FRAMES, FRAMES - 1, dropped)
    assert dropped == {"end_role": 1, "end_frame": 1, "end": 2}
    assert not vehicle_agent._ended([SimpleNamespace(payload=real)], FRAMES, 0, dropped)   # far too early
    assert dropped["end_frame"] == 2
    assert vehicle_agent._ended([SimpleNamespace(payload=real)], FRAMES, FRAMES - 2, dropped)
    assert protocol.parse_end(real, frames=FRAMES, done=FRAMES - 1) == {"ack_frame": 2}


def test_vehicle_takes_world_frames_only_in_its_window():
    assert vehicle_agent.in_window(0, -1, FRAMES) and vehicle_agent.in_window(3, 2, FRAMES)
    for index, done in ((1_000_000, 2), (2, 2), (1, 2), (FRAMES, FRAMES - 2), (2 + protocol.FRAME_WINDOW + 1, 2)):
        assert not vehicle_agent.in_window(index, done, FRAMES)


def test_ego_report_lists_world_and_vehicle_drops_by_reason(inbox):
    inbox.take_report(_report(dropped={"world_state": 3}))
    inbox.next_frame = FRAMES - 1
    inbox.take_end(protocol.end_message(FRAMES, {"ack_frame": 1}))
    inbox.take_end(json.dumps({"frames": FRAMES, "role": "vehicle"}).encode())
    inbox.take_world(NESTED)
    assert inbox.drops() == {"world_state": 1, "end_role": 1, "vehicle:world_state": 3, "world:ack_frame": 1}


# --- 6. amplification -----------------------------------------------------------------------

def _bomb() -> bytes:
    """A few kB of uint4+zstd declaring 1 x 3 x 2048 x 5461: 2^25 elements less a few, 128 MiB decoded."""
    shape = (1, 3, 2048, 5461)
    codec = CodecSpec(ValueCodec.UINT4, zstd=True)
    body = zstandard.ZstdCompressor(level=19).compress(bytes(8 + (math.prod(shape) + 1) // 2))
    assert len(body) < 20_000 and math.prod(shape) <= wire.MAX_ELEMENTS
    return encode_message(run=RUN, sender=1, frame=0, capture_time=0.0, pose=(0.0, 0.0, 0.0),
                          kind=PayloadKind.CANDIDATES, codec=codec, shape=shape, body=body)


def test_amplification_is_refused_before_decompression(scenario, monkeypatch):
    data = _bomb()
    limits = protocol.payload_limits(scenario, PRESETS["tvb"])

    def never(*args, **kwargs):
        raise AssertionError("the body was decoded")

    monkeypatch.setattr(wire, "decode", never)
    tracemalloc.start()
    try:
        with pytest.raises(WireError) as info:
            decode_message(data, expected_run=RUN, max_body_bytes=1 << 26, limits=limits)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert info.value.code == "wrong_shape" and peak < 1 << 20
    assert limits.max_elements == 30 * 3 * 128 * 128 < wire.MAX_ELEMENTS


def test_ego_counts_the_amplification_message(inbox, monkeypatch):
    monkeypatch.setattr(wire, "decode", lambda *a, **k: pytest.fail("the body was decoded"))
    inbox.take_payload(_received(keys.payload(RUN, 1, PayloadKind.CANDIDATES, "L0"), _bomb()))
    assert inbox.malformed == {"unknown_level": 1}   # a confidence run: no candidates on L0
    inbox.take_payload(_received(keys.payload(RUN, 1, PayloadKind.CANDIDATES, OWN_LEVEL), _bomb()))
    assert inbox.malformed == {"unknown_level": 1, "wrong_shape": 1} and not inbox.messages


def test_ego_counts_a_payload_key_of_the_wrong_shape(inbox):
    data = _message(PayloadKind.CONFIDENCE, (3, 128, 128))
    for key in (f"coperc/{RUN}/payload/1/confidence", f"coperc/{RUN}/payload/one/confidence/L0",
                f"coperc/{RUN}/payload/\u00b2/confidence/L0", f"coperc/{RUN}/payload/{'9' * 5000}/confidence/L0"):
        inbox.take_payload(_received(key, data))
    assert inbox.malformed == {"bad_key": 4} and not inbox.messages


def test_zstd_body_is_decompressed_with_a_bound():
    spec, shape = CodecSpec(ValueCodec.FLOAT32, zstd=True), (3, 32, 32)   # 12 kB decompressed at most
    declared = zstandard.ZstdCompressor(level=19).compress(bytes(8 << 20))   # 8 MiB of zeros, size in the header
    stream = zstandard.ZstdCompressor(level=19).compressobj()                 # and with no size
    undeclared = stream.compress(bytes(8 << 20)) + stream.flush()
    good = encode(np.zeros(shape, np.float32), spec)
    tracemalloc.start()
    try:
        with pytest.raises(CodecError, match="declares 8388608 bytes, more than the 12288"):
            decode(declared, spec, shape)
        with pytest.raises(CodecError, match="does not declare its size"):
            decode(undeclared, spec, shape)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    with pytest.raises(CodecError, match="truncated or followed by extra bytes"):
        decode(good + b"\0", spec, shape)
    with pytest.raises(CodecError, match="truncated or followed by extra bytes"):
        decode(good[:-2], spec, shape)


# --- 7. bounded buffers ---------------------------------------------------------------------

def test_ego_buffers_only_its_window_and_known_levels(inbox):
    _payload(inbox, PayloadKind.CONFIDENCE, (3, 128, 128), frame=1_000_000)
    _payload(inbox, PayloadKind.CONFIDENCE, (3, 128, 128), level="free-form")
    _payload(inbox, PayloadKind.FEATURES, (64, 32, 32), level="L999")
    inbox.take_world(encode_frame(_frame(1_000_000)))
    inbox.take_report(_report(frame=1_000_000))
    assert inbox.malformed == {"frame_window": 3, "unknown_level": 2}
    assert not inbox.messages and not inbox.world and not inbox.report
    last = protocol.FRAME_WINDOW
    _payload(inbox, PayloadKind.CONFIDENCE, (3, 128, 128), frame=last)
    _payload(inbox, PayloadKind.CONFIDENCE, (3, 128, 128), frame=last + 1)
    assert list(inbox.messages) == [(last, 1)] and inbox.malformed["frame_window"] == 4
    inbox.forget(0)   # the window moves on with the ego
    _payload(inbox, PayloadKind.CONFIDENCE, (3, 128, 128), frame=last + 1)
    _payload(inbox, PayloadKind.CONFIDENCE, (3, 128, 128), frame=0)   # already done
    assert sorted(inbox.messages) == [(last, 1), (last + 1, 1)] and inbox.malformed["frame_window"] == 5


def test_ego_waits_for_its_own_messages_not_a_forged_count(inbox):
    inbox.take_world(encode_frame(_frame(0)))
    inbox.take_report(_report(slot=0, messages=0))   # the ego's own slot claims to have sent nothing
    assert not inbox.complete(0, 1)
    for kind, shape in ((PayloadKind.CANDIDATES, (2, 3, 128, 128)), (PayloadKind.CONFIDENCE, (3, 128, 128)),
                        (PayloadKind.FEATURES, (64, 32, 32))):
        _payload(inbox, kind, shape, level=OWN_LEVEL)
    assert inbox.complete(0, 1) and not inbox.malformed
