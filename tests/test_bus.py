"""The Zenoh bus, for real: separate processes (spawn), loopback, free ports.

Every child gets a deadline and is killed in a finally, and every Bus is a context manager, so a
failing test cannot leave processes or sessions behind.
"""

import contextlib
import json
import multiprocessing as mp
import os
import signal
import socket
import time
import zlib

import numpy as np
import pytest

from coperc.comm import keys
from coperc.comm.bus import Bus
from coperc.comm.bus_config import BusConfig
from coperc.comm.bus_errors import BusError, BusTimeout
from coperc.comm.codecs import CodecSpec, ValueCodec, encode
from coperc.comm.wire import DType, PayloadKind, WireError, decode_message, encode_message

CTX = mp.get_context("spawn")
DEADLINE = 30.0  # seconds to wait for a child before giving up: a passing test never waits it out, and a
# machine under load has taken more than 8 s to spawn one (import numpy and zenoh) and reach "ready"


@contextlib.contextmanager
def child(target, *args):
    """Start target(*args) in a spawned process; always reap it (kill if still running)."""
    proc = CTX.Process(target=target, args=args, daemon=True)
    proc.start()
    try:
        yield proc
    finally:
        proc.join(3)
        if proc.is_alive():
            proc.kill()
            proc.join(3)


def expect(out, what, timeout=DEADLINE):
    """The next report from a child, which must be `what`; returns its value."""
    tag, value = out.get(timeout=timeout)
    assert tag == what, (tag, value)
    return value


def confidence(seed=0):
    rng = np.random.default_rng(seed)
    return rng.random((3, 128, 128)).astype(np.float16).astype(np.float32)


# --- children (module level: spawn imports them by name) --------------------------------------

def receiver(cfg_json, key_exprs, n, out, decode):
    """Subscribe to key_exprs, say 'ready', then report n samples (decoded if `decode`)."""
    cfg = BusConfig.from_json(cfg_json)
    try:
        with Bus(cfg) as bus:
            subs = [bus.subscribe(k) for k in key_exprs]
            out.put(("ready", bus.zid))
            for _ in range(n):
                r = subs[0].get(timeout=DEADLINE)
                if r is None:
                    out.put(("timeout", None))
                    return
                info = dict(key=r.key, seq=r.seq, latency=r.latency_s, size=len(r.payload),
                            crc=zlib.crc32(r.payload))
                if decode:
                    try:
                        m = decode_message(r.payload, expected_run=cfg.run_id, max_body_bytes=1 << 24)
                        info.update(sender=m.sender, frame=m.frame, kind=int(m.kind), shape=m.shape,
                                    pose=m.pose, array=m.array)
                    except WireError as exc:
                        info.update(error=exc.code)
                out.put(("msg", info))
            t_end = time.monotonic() + 2  # the other subscriptions' callbacks may run a little later
            while time.monotonic() < t_end and any(s.stats.received < n for s in subs):
                time.sleep(0.01)
            out.put(("done", [s.stats.received for s in subs]))
    except Exception as exc:  # report, never hang the parent
        out.put(("error", repr(exc)))


def observer(cfg_json, out, go):
    """Watch everything of this config's run; report what was seen once `go` is set."""
    cfg = BusConfig.from_json(cfg_json)
    seen = []
    with Bus(cfg) as bus:
        bus.subscribe(keys.everything(cfg.run_id), lambda r: seen.append(r.key))
        events = bus.watch_liveliness()
        out.put(("ready", bus.zid))
        go.wait(DEADLINE)
        time.sleep(0.3)
        out.put(("seen", (list(seen), bus.alive_agents(timeout=0.5), len(events.drain()))))


def token_holder(cfg_json, role, agent_id, out):
    """Declare a liveliness token and sleep until killed."""
    with Bus(BusConfig.from_json(cfg_json)) as bus:
        bus.declare_liveliness(role, agent_id)
        out.put(("ready", bus.zid))
        time.sleep(30)


def sender(cfg_json, key, sizes, out):
    """Wait for a subscriber on key, then put one message of each size."""
    with Bus(BusConfig.from_json(cfg_json)) as bus:
        pub = bus.publisher(key)
        try:
            pub.wait_for_subscribers(1, timeout=DEADLINE)
        except BusTimeout as exc:
            out.put(("error", str(exc)))
            return
        for n in sizes:
            pub.put(bytes([n % 251]) * n)
        out.put(("sent", len(sizes)))
        time.sleep(0.5)  # let them drain before the session closes


# --- tests ------------------------------------------------------------------------------------

def test_keys():
    assert keys.world("r1") == "coperc/r1/world"
    assert keys.payload("r1", 3, PayloadKind.CONFIDENCE, "L0") == "coperc/r1/payload/3/confidence/L0"
    assert keys.payload("r1", 3, "features", keys.OWN_LEVEL) == "coperc/r1/payload/3/features/own"
    assert keys.payload("r1") == "coperc/r1/payload/*/*/*"
    assert keys.vehicle_report("r1", 2) == "coperc/r1/results/vehicle/2"
    assert keys.vehicle_report("r1") == "coperc/r1/results/vehicle/*"
    assert keys.progress("r1") == "coperc/r1/results/progress"
    assert keys.ack("r1") == "coperc/r1/control/ack" and keys.end("r1") == "coperc/r1/control/end"
    assert keys.results("r1", "ego", 0) == "coperc/r1/results/ego/0"
    assert keys.results("r1") == "coperc/r1/results/**"
    assert keys.control("r1", "stop") == "coperc/r1/control/stop"
    assert keys.alive("r1", "vehicle", 2) == "coperc/r1/alive/vehicle/2"
    assert keys.everything("r1") == "coperc/r1/**"
    assert keys.parse_payload(keys.payload("r1", 7, PayloadKind.CONFIDENCE, "L3")) == (7, "confidence", "L3")
    for bad in ("coperc/r1/payload/3/confidence", "coperc/r1/payload/x/confidence/L0",
                "coperc/r1/payload/\u00b2/confidence/L0", "coperc/r1/results/3/confidence/L0"):
        with pytest.raises(keys.BadKey, match="not a payload key") as info:
            keys.parse_payload(bad)
        assert info.value.code == "bad_key"
    assert keys.parse_alive("coperc/r1/alive/ego/0") == ("r1", "ego", "0")
    token = keys.subscriber_token("r1", "t_0", keys.payload("r1"))
    assert keys.parse_subscriber_token(token) == ("t_0", "coperc/r1/payload/*/*/*")
    with pytest.raises(keys.BadKey):
        keys.parse_subscriber_token("coperc/r1/sub/t_0/not-hex")
    for bad in ("a/b", "**", "x$", ""):
        with pytest.raises(keys.BadKey, match="vehicle id"):
            keys.payload("r1", bad, "confidence", "L0")
    with pytest.raises(keys.BadKey, match="run_id"):
        keys.world("run/with/slash")
    with pytest.raises(keys.BadKey, match="run_id"):
        keys.world("x" * 17)


def test_level_names_round_trip():
    assert [keys.level_name(i) for i in (0, 3, 12)] == ["L0", "L3", "L12"]
    assert all(keys.level_index(keys.level_name(i)) == i for i in range(20))
    for bad in (keys.OWN_LEVEL, "L", "L03", "L-1", "l3", "3", "L3/x"):
        with pytest.raises(keys.BadKey, match="level name"):
            keys.level_index(bad)


def test_config_checks_and_roundtrip():
    with pytest.raises(BusError, match="run_id"):
        BusConfig("bad run")
    with pytest.raises(BusError, match="mode"):
        BusConfig("r", mode="router")
    with pytest.raises(BusError, match="endpoint"):
        BusConfig("r", connect=["127.0.0.1:7447"])
    with pytest.raises(BusError, match="client"):
        BusConfig("r", mode="client")
    hub = BusConfig.hub("r")
    member = BusConfig.member("r", hub.hub_endpoint)
    assert member.connect == (hub.hub_endpoint,) and member.listen == ("tcp/127.0.0.1:0",)
    assert BusConfig.from_json(member.to_json()) == member
    joined = BusConfig.joining("r", "tcp/10.1.2.3:7447")
    assert joined.mode == "client" and joined.listen == () and joined.connect == ("tcp/10.1.2.3:7447",)
    cfg = hub.zenoh_config()
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_endpoint_errors_name_the_endpoint():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        with pytest.raises(BusError, match=f"cannot listen on {taken}"):
            Bus(BusConfig("r", listen=[taken]))
    with socket.socket() as s:  # bound, not listening: nothing accepts there
        s.bind(("127.0.0.1", 0))
        dead = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        t0 = time.monotonic()
        with pytest.raises(BusError, match=f"cannot reach {dead}"):
            Bus(BusConfig("r", connect=[dead], connect_timeout_s=0.5))
        assert time.monotonic() - t0 < 3


def test_payload_crosses_processes_intact():
    hub = BusConfig.hub("pay")
    out = CTX.Queue()
    x = confidence()
    spec = CodecSpec(ValueCodec.FLOAT16)
    msg = encode_message(run="pay", sender=3, frame=17, capture_time=1.7, pose=(10.5, -2.0, 0.25),
                         kind=PayloadKind.CONFIDENCE, codec=spec, shape=x.shape, body=encode(x, spec),
                         dtype=DType.FLOAT16)
    with Bus(hub) as bus, child(receiver, BusConfig.member("pay", hub.hub_endpoint).to_json(),
                                [keys.payload("pay")], 2, out, True):
        expect(out, "ready")
        pub = bus.publisher(keys.payload("pay", 3, PayloadKind.CONFIDENCE, "L0"))
        assert pub.wait_for_subscribers(1, timeout=DEADLINE) >= 1
        pub.put(msg)
        pub.put(msg[:-1])  # one byte short: the receiver must refuse it
        got = expect(out, "msg")
        assert got["key"] == "coperc/pay/payload/3/confidence/L0" and got["seq"] == 0
        assert got["size"] == len(msg) and got["crc"] == zlib.crc32(msg)
        assert (got["sender"], got["frame"], got["shape"]) == (3, 17, (3, 128, 128))
        assert got["pose"] == (10.5, -2.0, 0.25) and got["kind"] == PayloadKind.CONFIDENCE
        assert got["array"].dtype == np.float16 and np.array_equal(got["array"].astype(np.float32), x)
        assert 0 <= got["latency"] < 2.0
        bad = expect(out, "msg")
        assert bad["error"] == "truncated" and bad["seq"] == 1
        assert expect(out, "done") == [2]


def test_runs_do_not_see_each_other():
    # Even on one connected Zenoh network, run beta sees nothing of run alpha.
    hub = BusConfig.hub("alpha")
    out, go = CTX.Queue(), CTX.Event()
    with Bus(hub) as bus, child(observer, BusConfig.member("beta", hub.hub_endpoint).to_json(), out, go):
        expect(out, "ready")
        bus.declare_liveliness("world", 0)
        alpha_world = bus.publisher(keys.world("alpha"))
        with pytest.raises(BusTimeout, match="coperc/alpha/world"):
            alpha_world.wait_for_subscribers(1, timeout=0.5)
        for _ in range(3):
            alpha_world.put(b"alpha")
        beta_world = bus.publisher(keys.world("beta"))  # positive control: the link works
        beta_world.wait_for_subscribers(1, timeout=DEADLINE)
        beta_world.put(b"beta")
        go.set()
        seen, alive, n_events = expect(out, "seen")
        assert seen == ["coperc/beta/world"]
        assert alive == set() and n_events == 0
        assert bus.alive_agents() == {("world", "0")}


def test_liveliness_sees_a_killed_process_go():
    hub = BusConfig.hub("live")
    out = CTX.Queue()
    with Bus(hub) as bus:
        events = bus.watch_liveliness()
        with child(token_holder, BusConfig.member("live", hub.hub_endpoint).to_json(), "vehicle", 7, out) as proc:
            expect(out, "ready")
            ev = events.get(timeout=DEADLINE)
            assert (ev.role, ev.agent_id, ev.alive) == ("vehicle", "7", True)
            assert bus.alive_agents() == {("vehicle", "7")}
            t0 = time.monotonic()
            os.kill(proc.pid, signal.SIGKILL)
            ev = events.get(timeout=5)
            assert ev is not None and (ev.role, ev.agent_id, ev.alive) == ("vehicle", "7", False)
            assert time.monotonic() - t0 < 5
        assert bus.alive_agents(timeout=0.5) == set()


def test_oversized_messages_are_counted_and_dropped():
    hub = BusConfig.hub("big")
    out = CTX.Queue()
    key = keys.control("big", "blob")
    with Bus(hub, max_message_bytes=10_000) as bus:
        sub = bus.subscribe(key)
        with child(sender, BusConfig.member("big", hub.hub_endpoint).to_json(), key,
                   [100, 200_000, 10_000, 10_001, 300], out):
            assert expect(out, "sent") == 5
            sizes = [sub.get(timeout=DEADLINE).payload for _ in range(3)]
        assert [len(p) for p in sizes] == [100, 10_000, 300] and sizes[0] == bytes([100]) * 100
        assert sub.get(timeout=0.3) is None
        assert sub.stats.oversized == 2 and sub.stats.received == 3 and bus.oversized == 2


def test_wait_for_subscribers_and_first_frame_is_not_lost():
    hub = BusConfig.hub("wait")
    out = CTX.Queue()
    key = keys.world("wait")
    with Bus(hub) as bus:
        pub = bus.publisher(key)
        t0 = time.monotonic()
        with pytest.raises(BusTimeout, match=r"0 of 1 subscriber\(s\) for 'coperc/wait/world'"):
            bus.wait_for_subscribers(pub, 1, timeout=0.4)
        assert 0.4 <= time.monotonic() - t0 < 2
        # a child with two subscriptions matching the key: wait for both, then frame 0 arrives
        member = BusConfig.member("wait", hub.hub_endpoint).to_json()
        with child(receiver, member, [key, keys.everything("wait")], 1, out, False):
            assert bus.wait_for_subscribers(pub, 2, timeout=DEADLINE) == 2
            pub.put(b"frame-0")
            expect(out, "ready")  # sent once its subscriptions were declared
            got = expect(out, "msg")
            assert got["seq"] == 0 and got["size"] == 7
            assert expect(out, "done") == [1, 1]


def test_close_is_idempotent_and_final():
    bus = Bus(BusConfig("solo"))
    bus.declare_liveliness("ego", 0)
    bus.subscribe(keys.everything("solo"))
    bus.close()
    bus.close()
    assert bus.closed
    with pytest.raises(BusError, match="closed"):
        bus.put(keys.world("solo"), b"x")


def test_a_run_secret_drops_forged_and_moved_samples_and_counts_them():
    from coperc.comm.auth import STAMP, auth_tag, new_secret

    secret = new_secret()
    hub = BusConfig.hub("auth")
    key, other = keys.payload("auth", 1, "confidence", "L0"), keys.payload("auth", 2, "confidence", "L0")
    with Bus(hub, secret=secret) as ego, Bus(BusConfig.member("auth", hub.hub_endpoint), secret=secret) as peer, \
            Bus(BusConfig.member("auth", hub.hub_endpoint)) as forger, \
            Bus(BusConfig.member("auth", hub.hub_endpoint), secret=new_secret()) as stranger:
        sub = ego.subscribe(keys.payload("auth"), maxsize=16)
        for bus in (peer, forger, stranger):
            assert bus.publisher(key).wait_for_subscribers(1, timeout=DEADLINE) == 1
        peer.put(key, b"genuine")
        forger.put(key, b"no tag")                       # an open bus's put: stamp only
        stranger.put(key, b"wrong secret")
        # a genuine tag replayed on another key (or with another payload) does not verify
        stamp = STAMP.pack(b"CPT1", 0, time.time())
        zpub = forger._session.declare_publisher(other)
        zpub.put(b"genuine", attachment=stamp + auth_tag(secret, key, stamp, b"genuine"))
        zpub.put(b"changed", attachment=stamp + auth_tag(secret, other, stamp, b"genuine"))
        zpub.put(b"genuine", attachment=stamp + auth_tag(secret, other, stamp, b"genuine"))  # valid: kept
        got, deadline = [], time.monotonic() + DEADLINE
        while len(got) < 2 and time.monotonic() < deadline:
            item = sub.get(timeout=0.2)
            if item is not None:
                got.append((item.key, item.payload))
        time.sleep(0.3)
        got += [(i.key, i.payload) for i in sub.drain()]
        # two publishers' samples: Zenoh orders each publisher's own puts, not one against the other's
        assert sorted(got) == [(key, b"genuine"), (other, b"genuine")]
        assert sub.stats.unauthenticated == 4 and ego.unauthenticated == 4
        zpub.undeclare()


def test_run_secret_from_the_environment():
    from coperc.comm.auth import SECRET_ENV, secret_from_env

    assert secret_from_env({}) is None
    assert secret_from_env({SECRET_ENV: "ab" * 32}) == bytes([0xAB]) * 32
    with pytest.raises(BusError, match="hexadecimal"):
        secret_from_env({SECRET_ENV: "not hex"})
    with pytest.raises(BusError, match="16 to 64 bytes"):
        secret_from_env({SECRET_ENV: "ab" * 4})
    with pytest.raises(BusError, match="16 to 64 bytes"):
        Bus(BusConfig.hub("short"), secret=b"x")
